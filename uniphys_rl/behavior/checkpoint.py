"""Behaviour-model checkpoints: what the controller loads, what a training run resumes from.

A ``"uniphys"`` checkpoint is a :func:`~uniphys_rl.learning.checkpoint.save_checkpoint` dict
(written atomically) with these keys:

================ ===========================================================================
key              content
================ ===========================================================================
kind, format     ``"uniphys"``, the format number
compat           what a consumer must match: ``skeleton``, ``state_dim``, ``z_dim``,
                 ``token_dim``, ``text_dim``, ``text_encoder``, ``max_len``
schema           the training dataset's schema (``z_dim``, ``state_dim``, ``token_dim``,
                 ``text_dim``, ``text_encoder``, ``clip_len``, ...)
model_cfg        :class:`~uniphys_rl.behavior.UniPhysModelCfg` as a dict
diffusion_cfg    :class:`~uniphys_rl.behavior.DiffusionCfg` as a dict
config           the resolved training config (a dict; ``{}`` when not trained here)
text_encoder     the name of the text encoder the text embeddings came from
normalizer       ``{"mean", "std"}`` (``(token_dim,)`` fp32): de-normalises the model's tokens
weights          the inference weights (the EMA of a training run), fp32 or fp16
step, samples    optimiser steps and training clips seen when written
train            only in a training checkpoint: raw weights, the EMA's update count (its
                 weights are ``weights``), optimiser, scheduler, data position and RNG states
                 (see :mod:`uniphys_rl.behavior.train`)
================ ===========================================================================

:func:`export_uniphys` keeps everything but ``train`` (fp16 weights by default: the small default
network is about 13 MB). :func:`load_uniphys` reads either kind into a :class:`UniPhysBundle` in
eval mode, refusing with :class:`~uniphys_rl.learning.checkpoint.CheckpointError` a file that is
not a behaviour-model checkpoint or was made for another state, latent, text or body.

Example:
    >>> bundle = load_uniphys("runs/uniphys/last.pt", expect={"text_dim": 384})  # doctest: +SKIP
    >>> plan = bundle.diffusion.sample(bundle.model, schedule, 5, history=h)  # doctest: +SKIP
    >>> states = bundle.normalizer.denormalize(plan)[..., bundle.schema["z_dim"]:]  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .. import config as config_lib
from ..behavior_state import Normalizer
from ..character.skeleton import default_skeleton
from ..learning.checkpoint import (
    CheckpointError,
    float_state_dict,
    half_state_dict,
    load_checkpoint,
    save_checkpoint,
)
from .config import DiffusionCfg, UniPhysModelCfg
from .diffusion import Diffusion
from .model import UniPhysTransformer

__all__ = [
    "KIND",
    "UniPhysBundle",
    "uniphys_compat",
    "save_uniphys",
    "export_uniphys",
    "load_uniphys",
    "CheckpointError",
]

KIND = "uniphys"
COMPAT_KEYS = ("skeleton", "state_dim", "z_dim", "token_dim", "text_dim", "text_encoder", "max_len")


def uniphys_compat(model_cfg: UniPhysModelCfg, schema: dict) -> dict:
    """The ``compat`` dict of a behaviour model trained on a dataset of ``schema``."""
    return {
        "skeleton": schema.get("skeleton") or default_skeleton().name,
        "state_dim": model_cfg.state_dim,
        "z_dim": model_cfg.z_dim,
        "token_dim": model_cfg.token_dim,
        "text_dim": model_cfg.text_dim,
        "text_encoder": schema.get("text_encoder"),
        "max_len": model_cfg.max_len,
    }


@dataclass
class UniPhysBundle:
    """Everything needed to plan with a trained behaviour model.

    Attributes:
        model: the x0 network (the EMA weights of a training run), eval mode when loaded.
        diffusion: its noise process and sampler (on the model's device).
        normalizer: ``(token_dim,)`` statistics; ``normalizer.denormalize(tokens)`` gives
            ``(z, state)`` in the data's units.
        text_encoder: name of the encoder the model's text embeddings come from
            (:func:`~uniphys_rl.behavior.make_text_encoder`).
        schema: the training dataset's schema.
        config: the resolved training config (plain dict).
    """

    model: UniPhysTransformer
    diffusion: Diffusion
    normalizer: Normalizer
    text_encoder: str
    schema: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)

    @property
    def compat(self) -> dict:
        return uniphys_compat(self.model.cfg, {**self.schema, "text_encoder": self.text_encoder})

    @property
    def device(self) -> torch.device:
        return self.model.pos_emb.device

    def to(self, device: str | torch.device) -> UniPhysBundle:
        """Move the model, diffusion and normalizer (in place); returns ``self``."""
        self.model.to(device)
        self.diffusion.to(device)
        self.normalizer.to(device)
        return self

    def payload(self, half: bool = False, step: int = 0, samples: int = 0) -> dict[str, Any]:
        """The checkpoint dict of this bundle (no training state)."""
        weights = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
        return {
            "kind": KIND,
            "compat": self.compat,
            "schema": dict(self.schema),
            "model_cfg": config_lib.to_dict(self.model.cfg),
            "diffusion_cfg": config_lib.to_dict(self.diffusion.cfg),
            "config": dict(self.config),
            "text_encoder": self.text_encoder,
            "normalizer": {
                k: v.detach().cpu().float() for k, v in self.normalizer.state_dict().items()
            },
            "weights": half_state_dict(weights) if half else weights,
            "step": step,
            "samples": samples,
        }


def save_uniphys(
    path: str | Path, bundle_or_trainer_state: UniPhysBundle | dict, half: bool = False
) -> Path:
    """Write a behaviour-model checkpoint atomically.

    Args:
        path: the file.
        bundle_or_trainer_state: a :class:`UniPhysBundle` (an inference checkpoint), or the dict
            of :meth:`UniPhysTrainer.state_dict() <uniphys_rl.behavior.train.UniPhysTrainer>`
            (a training checkpoint, resumable).
        half: store the inference weights in fp16. A training checkpoint keeps fp32 (its
            optimiser state is fp32 anyway): export it with :func:`export_uniphys` instead.
    """
    if isinstance(bundle_or_trainer_state, UniPhysBundle):
        return save_checkpoint(path, bundle_or_trainer_state.payload(half=half))
    state = bundle_or_trainer_state
    if not isinstance(state, dict) or state.get("kind") != KIND or "weights" not in state:
        raise TypeError("save_uniphys() takes a UniPhysBundle or UniPhysTrainer.state_dict()")
    if half:
        raise ValueError(
            "half=True would round a resumable training checkpoint; write it in fp32 and make "
            "the fp16 inference copy with export_uniphys()"
        )
    return save_checkpoint(path, state)


def _read(path: str | Path, expect: dict | None) -> dict:
    ckpt = load_checkpoint(path, KIND)
    have = ckpt.get("compat", {})
    missing = [k for k in ("weights", "model_cfg", "diffusion_cfg", "normalizer") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: a behaviour-model checkpoint without {', '.join(missing)}")
    for k, want in (expect or {}).items():
        if k not in have:
            raise CheckpointError(f"{path}: records no {k}; cannot check that it matches {want!r}")
        if have[k] != want:
            raise CheckpointError(
                f"{path}: the behaviour model was made for {k} = {have[k]!r}, but this setup "
                f"has {want!r}"
            )
    return ckpt


def export_uniphys(src: str | Path, dst: str | Path, half: bool = True) -> Path:
    """Write the inference part of a behaviour-model checkpoint (EMA weights, no optimiser).

    Args:
        src: a training or inference ``"uniphys"`` checkpoint.
        dst: the new file (written atomically).
        half: fp16 weights (about 13 MB for the small default network).
    """
    ckpt = _read(src, None)
    out = {k: v for k, v in ckpt.items() if k not in ("train", "format")}
    weights = float_state_dict(out["weights"])
    out["weights"] = half_state_dict(weights) if half else weights
    return save_checkpoint(dst, out)


def load_uniphys(
    path: str | Path, device: str | torch.device = "cpu", expect: dict | None = None
) -> UniPhysBundle:
    """A trained behaviour model, in eval mode with frozen weights, on ``device``.

    Args:
        path: a ``"uniphys"`` checkpoint (a training run's ``last.pt`` or an export).
        device: where the model, diffusion and normalizer go.
        expect: what the caller's setup has, among :data:`COMPAT_KEYS` (``{"state_dim": 366,
            "z_dim": 32, "token_dim": 398, "text_dim": 384, "skeleton": "smpl_neutral"}``).

    Raises:
        CheckpointError: the file is missing, unreadable, not a behaviour-model checkpoint,
            or made for another ``expect`` value (or records none).
    """
    ckpt = _read(path, expect)
    where = str(path)
    try:
        mcfg = config_lib.from_dict(UniPhysModelCfg, ckpt["model_cfg"], where=where)
        dcfg = config_lib.from_dict(DiffusionCfg, ckpt["diffusion_cfg"], where=where)
    except (config_lib.ConfigError, ValueError) as e:
        raise CheckpointError(f"{path}: its network config does not load here ({e})") from None
    model = UniPhysTransformer(mcfg)
    weights = float_state_dict(ckpt["weights"])
    try:
        model.load_state_dict(weights)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the recorded network ({e})") from None
    normalizer = Normalizer.from_state_dict(ckpt["normalizer"])
    if normalizer.dim != mcfg.token_dim:
        raise CheckpointError(
            f"{path}: normalizer has {normalizer.dim} dims, the network {mcfg.token_dim}"
        )
    bundle = UniPhysBundle(
        model=model.eval().requires_grad_(False),
        diffusion=Diffusion(dcfg),
        normalizer=normalizer.eval(),
        text_encoder=ckpt.get("text_encoder") or ckpt["compat"].get("text_encoder") or "",
        schema=dict(ckpt.get("schema", {})),
        config=dict(ckpt.get("config", {})),
    )
    return bundle.to(device)
