"""Evaluation hooks of the behaviour-model training (:mod:`.train`).

Every ``eval.every`` steps the main process calls an :data:`EvalHook` on the EMA model and logs
what it returns under ``eval/``. Hooks are built by factories ``factory(dataset, **options)``,
registered by name in :data:`EVAL_HOOKS` (``eval.hook: plan_stats``, the default
:func:`plan_stats_hook`: statistics of unconditional plans, no env needed) or named as
``"package.module:factory"``.

Example:
    >>> from uniphys_rl.behavior.eval_hooks import EVAL_HOOKS, make_eval_hook
    >>> "plan_stats" in EVAL_HOOKS
    True
    >>> hook = make_eval_hook("plan_stats", dataset, {"num_samples": 8})  # doctest: +SKIP
    >>> hook(trainer.bundle(), trainer.step)["in_range_frac"]  # doctest: +SKIP
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from .. import config as config_lib
from ..behavior_state import StateLayout
from .checkpoint import UniPhysBundle
from .schedules import make_schedule

__all__ = [
    "EvalHook",
    "EVAL_HOOKS",
    "register_eval_hook",
    "resolve_eval_hook",
    "make_eval_hook",
    "plan_stats_hook",
]

EvalHook = Callable[[UniPhysBundle, int], dict[str, float]]
"""``hook(bundle, step) -> {name: value}``, called on the main process with the EMA model (eval
mode; do not modify it) every ``eval.every`` steps; the results are logged as ``eval/<name>``."""

EVAL_HOOKS: dict[str, Callable[..., EvalHook]] = {}
"""Hook factories by name: ``factory(dataset, **options) -> EvalHook``."""


def register_eval_hook(name: str, factory: Callable[..., EvalHook]) -> None:
    """Make ``factory`` available as ``eval.hook: name``."""
    EVAL_HOOKS[name] = factory


def resolve_eval_hook(name: str) -> Callable[..., EvalHook]:
    """The factory of hook ``name``: registered in :data:`EVAL_HOOKS`, or ``"module:factory"``."""
    if ":" in name:
        return config_lib.import_object(name, "eval.hook")
    if name in EVAL_HOOKS:
        return EVAL_HOOKS[name]
    known = ", ".join(sorted(EVAL_HOOKS))
    raise config_lib.ConfigError(
        f"eval.hook = {name!r}: unknown (known: {known}, or 'module:factory')"
    )


def make_eval_hook(name: str, dataset, options: Mapping[str, Any] | None = None) -> EvalHook:
    """The hook ``name`` (see :func:`resolve_eval_hook`) built for ``dataset`` with ``options``."""
    factory = resolve_eval_hook(name)
    options = dict(options or {})
    try:
        inspect.signature(factory).bind(dataset, **options)
    except TypeError as e:
        raise config_lib.ConfigError(f"eval.options {options} for hook {name!r}: {e}") from None
    return factory(dataset, **options)


def _layout_of(state_dim: int) -> StateLayout | None:
    bodies, rem = divmod(state_dim + 9 - 15, 15)
    return StateLayout(bodies) if rem == 0 and bodies >= 1 else None


def _reference_tokens(dataset, num: int, seed: int) -> Tensor:
    """``(num, T, D)`` normalised tokens of randomly chosen clips."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(dataset), generator=g)[: min(num, len(dataset))].tolist()
    if hasattr(dataset, "__getitems__"):  # one batched read
        return torch.as_tensor(dataset.__getitems__(idx)["tokens"]).float()
    return torch.stack([torch.as_tensor(dataset[i]["tokens"]).float() for i in idx])


def plan_stats_hook(
    dataset,
    *,
    num_samples: int = 64,
    schedule: str = "pyramid",
    sampling_steps: int = 5,
    uncertainty: float = 1.0,
    horizon: int = 0,
    reference_clips: int = 512,
    margin: float = 0.0,
    tolerance: float = 0.1,
    seed: int = 0,
) -> EvalHook:
    """Default evaluation, no env needed: unconditional plans of the EMA model vs the data.

    The data's per-dimension range (min/max of ``reference_clips`` random clips, de-normalised,
    widened by ``margin`` times its span plus ``tolerance`` times the normaliser's std, so that
    a constant dimension is not missed by rounding) and mean root speed are measured once; each
    call draws
    ``num_samples`` unconditional plans of ``horizon`` tokens (default: the clip length, up to
    the model's ``max_len``) with ``schedule`` and ``sampling_steps`` DDIM steps from a fixed
    seed, and returns:

    * ``in_range_frac``: the fraction of de-normalised numbers inside the data's range, and
      ``in_range_frac_<term>`` for ``z``, ``root_lin_vel``, ``root_ang_vel``, ``joint_rot``,
      ``joint_ang_vel`` (state layout of :mod:`uniphys_rl.behavior_state`);
    * ``root_speed_mps`` / ``data_root_speed_mps``: the mean horizontal root speed of the plans
      and of the data;
    * ``finite_frac``: the fraction of finite numbers.
    """
    ref = _reference_tokens(dataset, reference_clips, seed)
    raw = dataset.normalizer.denormalize(ref)
    lo, hi = raw.amin(dim=(0, 1)), raw.amax(dim=(0, 1))
    widen = margin * (hi - lo) + tolerance * dataset.normalizer.std
    lo, hi = lo - widen, hi + widen
    z_dim = int(dataset.schema["z_dim"])
    layout = _layout_of(raw.shape[-1] - z_dim)
    terms = {"z": slice(0, z_dim)}
    if layout is not None:
        for name in ("root_lin_vel", "root_ang_vel", "joint_rot", "joint_ang_vel"):
            sl = layout.slices[name]
            terms[name] = slice(z_dim + sl.start, z_dim + sl.stop)

    def root_speed(tokens: Tensor) -> float:
        if layout is None:
            return float("nan")
        return float(tokens[..., terms["root_lin_vel"]][..., :2].norm(dim=-1).mean())

    data_speed = root_speed(raw)

    def hook(bundle: UniPhysBundle, step: int) -> dict[str, float]:
        model = bundle.model
        length = horizon or min(model.cfg.max_len, ref.shape[1])
        sched = make_schedule(schedule, length, sampling_steps, uncertainty)
        g = torch.Generator(bundle.device).manual_seed(seed)
        with torch.no_grad():
            plan = bundle.diffusion.sample(
                model, sched, sampling_steps, batch_size=num_samples, generator=g
            )
        x = bundle.normalizer.denormalize(plan.float()).cpu()
        inside = ((x >= lo) & (x <= hi)).float()
        out = {
            "in_range_frac": float(inside.mean()),
            "finite_frac": float(torch.isfinite(x).float().mean()),
            "root_speed_mps": root_speed(x),
            "data_root_speed_mps": data_speed,
        }
        for name, sl in terms.items():
            out[f"in_range_frac_{name}"] = float(inside[..., sl].mean())
        return out

    return hook


register_eval_hook("plan_stats", plan_stats_hook)
