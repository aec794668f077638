"""Evaluate a PULSE latent action space: tracking through it, and random behaviour from its prior.

(a) :func:`evaluate_latent_tracking`: every clip tracked by encoder mean -> decoder, with the
tracker's metrics (:func:`~uniphys_rl.learning.eval_tracking.evaluate_tracking`: PHC success,
global / local MPJPE, acceleration error), and the teacher on the same clips for comparison;
the issue's targets are ``success_ratio >= 0.95`` and ``mpjpe_ratio <= 1.2``.

(b) :func:`evaluate_prior`: the latent env (:mod:`uniphys_rl.envs.latent`) on the free task
(:class:`~uniphys_rl.tasks.free.FreeTask`: starts from random frames of the motion library, ends
at a fall), ``z`` drawn from ``p(z | s)`` every step; per episode the time before the fall (s),
censored at ``max_seconds``. Reports the mean and max over the episodes and the fall rate.
:func:`record_prior_video` renders one such rollout.
"""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..envs import EnvCfg, HumanoidEnv
from ..envs.latent import make_latent_env
from ..motion import MotionLib
from ..tasks import TrackingCfg
from ..tasks.free import FreeCfg, FreeTask
from .eval_tracking import evaluate_tracking, format_table
from .pulse import PulseModel
from .tracker import TrackerModel

__all__ = [
    "evaluate_latent_tracking",
    "evaluate_prior",
    "record_prior_video",
    "format_comparison",
]


def evaluate_latent_tracking(
    model: PulseModel,
    lib: MotionLib,
    env_cfg: EnvCfg,
    task_cfg: TrackingCfg | None = None,
    teacher: TrackerModel | None = None,
    progress: bool = False,
) -> dict:
    """Track every clip of ``lib`` through the latent space (and with ``teacher``, if given).

    Returns ``{"latent": result, "teacher": result | None, "success_ratio", "mpjpe_ratio"}``,
    each result as :func:`evaluate_tracking` returns it; the ratios are latent / teacher
    (``None`` without a teacher or when the teacher's value is 0).
    """
    model = model.to(env_cfg.device).eval()
    latent = evaluate_tracking(model.latent_policy(sample=False), lib, env_cfg, task_cfg, progress)
    out = {"latent": latent, "teacher": None, "success_ratio": None, "mpjpe_ratio": None}
    if teacher is not None:
        ref = evaluate_tracking(
            teacher.to(env_cfg.device).eval().actor(), lib, env_cfg, task_cfg, progress
        )
        out["teacher"] = ref
        if ref["success_rate"] > 0:
            out["success_ratio"] = latent["success_rate"] / ref["success_rate"]
        if ref["mpjpe_global_mm"] > 0:
            out["mpjpe_ratio"] = latent["mpjpe_global_mm"] / ref["mpjpe_global_mm"]
    return out


def _free_env(model, env_cfg: EnvCfg, num_envs: int, lib, free_cfg: FreeCfg | None):
    base = HumanoidEnv(
        FreeTask(lib, free_cfg or FreeCfg()),
        replace(env_cfg, num_envs=num_envs, episode_length=10**9),
    )
    return make_latent_env(base, model)


@torch.no_grad()
def evaluate_prior(
    model: PulseModel,
    env_cfg: EnvCfg,
    episodes: int = 64,
    max_seconds: float = 30.0,
    lib: MotionLib | None = None,
    free_cfg: FreeCfg | None = None,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """Roll out ``episodes`` episodes with ``z ~ p(z | s)`` every step until a fall or ``max_seconds``.

    Episodes run ``env_cfg.num_envs`` at a time. Returns ``episodes``, ``max_seconds``,
    ``mean_time_to_fall_s`` and ``max_time_to_fall_s`` (an episode that never falls counts
    ``max_seconds``), ``fall_rate`` and the per-episode ``times_s``.
    """
    n_env = max(1, min(env_cfg.num_envs, episodes))
    model = model.to(env_cfg.device).eval()
    env = _free_env(model, env_cfg, n_env, lib, free_cfg)
    env.set_seed(seed)
    torch.manual_seed(seed)
    policy = model.prior(sample=True)
    dt = env.base_env.control_dt
    steps = max(1, round(max_seconds / dt))
    check_every = max(1, round(1.0 / dt))  # look for "all fallen" once per simulated second
    times: list[float] = []
    dev = env.device
    for start in range(0, episodes, n_env):
        k = min(n_env, episodes - start)
        td = env.reset()
        alive = torch.ones(n_env, dtype=torch.bool, device=dev)
        fall_t = torch.full((n_env,), steps * dt, device=dev)
        with set_exploration_type(ExplorationType.RANDOM):
            for i in range(steps):
                td = env.step(policy(td))["next"]
                fell = alive & td["terminated"][:, 0]
                fall_t = torch.where(fell, (i + 1) * dt, fall_t)
                alive = alive & ~fell
                if (i + 1) % check_every == 0 and not bool(alive[:k].any()):
                    break
        times += fall_t[:k].tolist()
        if progress:
            print(f"  {start + k}/{episodes} prior episodes", flush=True)
    close = getattr(env.base_env.sim, "close", None)
    if close:
        close()
    horizon = steps * dt
    return {
        "episodes": episodes,
        "max_seconds": horizon,
        "mean_time_to_fall_s": sum(times) / len(times),
        "max_time_to_fall_s": max(times),
        "fall_rate": sum(t < horizon - 1e-6 for t in times) / len(times),
        "times_s": times,
    }


def record_prior_video(
    model: PulseModel,
    env_cfg: EnvCfg,
    out: str | Path,
    seconds: float = 30.0,
    lib: MotionLib | None = None,
    free_cfg: FreeCfg | None = None,
    seed: int = 0,
    render_cfg=None,
) -> Path:
    """An MP4 of one prior rollout (one CPU MuJoCo env; a fall resets the episode).

    ``render_cfg``: a :class:`~uniphys_rl.render.RenderCfg` (default: its defaults).
    """
    from ..envs.recording import record_env
    from ..render import RenderCfg

    cfg = replace(env_cfg, device="cpu", backend="mujoco", backend_kwargs={})
    on_cpu = next(model.parameters()).device.type == "cpu"
    model_cpu = model if on_cpu else copy.deepcopy(model).to("cpu")
    env = _free_env(model_cpu, cfg, 1, None if lib is None else lib.to("cpu"), free_cfg)
    env.set_seed(seed)
    torch.manual_seed(seed)
    steps = max(1, round(seconds / env.base_env.control_dt))
    return record_env(
        env, model_cpu.prior(sample=True), out, steps=steps, cfg=render_cfg or RenderCfg()
    )


def format_comparison(res: dict) -> str:
    """The latent-space table, the teacher's totals and the ratios."""
    lines = ["latent space (encoder mean -> decoder):", format_table(res["latent"])]
    t = res.get("teacher")
    if t is not None:
        lines += [
            f"teacher: success {100 * t['success_rate']:.1f}%, g-mpjpe {t['mpjpe_global_mm']:.1f} mm,"
            f" l-mpjpe {t['mpjpe_local_mm']:.1f} mm, acc {t['accel_error_mm']:.1f}",
            "latent / teacher: success "
            + ("n/a" if res["success_ratio"] is None else f"{res['success_ratio']:.3f}")
            + ", g-mpjpe "
            + ("n/a" if res["mpjpe_ratio"] is None else f"{res['mpjpe_ratio']:.3f}"),
        ]
    return "\n".join(lines)
