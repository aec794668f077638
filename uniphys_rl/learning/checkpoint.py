"""Checkpoints: written atomically, read with a compatibility check before anything runs.

A checkpoint is a ``torch.save`` dict with at least ``"kind"`` (e.g. ``"tracker"``), ``"format"``
(an integer), ``"compat"`` (what a consumer must match: skeleton, observation and action sizes)
and ``"config"`` (the resolved config as a plain dict). Floating-point tensors may be stored in
fp16 (:func:`half_state_dict`) for the shipped small checkpoints.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "restore_run",
    "half_state_dict",
    "float_state_dict",
]

FORMAT = 1


class CheckpointError(ValueError):
    """A missing, corrupt or incompatible checkpoint; the message names the file and the mismatch."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        torch.save({"format": FORMAT, **payload}, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(
    path: str | Path,
    kind: str,
    compat: dict[str, Any] | None = None,
    map_location: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Read a checkpoint of ``kind`` and check that ``compat`` matches what it was made for."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # a truncated or foreign file
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(ckpt, dict) or "kind" not in ckpt:
        raise CheckpointError(f"{path}: not a uniphys-rl checkpoint")
    if ckpt["kind"] != kind:
        raise CheckpointError(f"{path}: is a {ckpt['kind']!r} checkpoint, expected {kind!r}")
    if ckpt.get("format", 0) > FORMAT:
        raise CheckpointError(f"{path}: written by a newer uniphys-rl (format {ckpt['format']})")
    have = ckpt.get("compat", {})
    for k, want in (compat or {}).items():
        if k in have and have[k] != want:
            raise CheckpointError(
                f"{path}: made for {k} = {have[k]!r}, but this setup has {want!r}"
            )
    return ckpt


def restore_run(model, optim, ckpt: dict) -> tuple[int, int]:
    """Load a run checkpoint's ``"model"`` and ``"optim"`` into ``model`` / ``optim``; returns its
    ``(iteration, frames)``. Another network than the checkpoint's is a :class:`CheckpointError`."""
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise CheckpointError(
            "the checkpoint's network does not match this run's config (resume with its own "
            f"config: leave out --recipe, or pass the run's config.yaml): {str(e)[:300]}"
        ) from None
    optim.load_state_dict(ckpt["optim"])
    return int(ckpt["iteration"]), int(ckpt["frames"])


def half_state_dict(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """fp16 copies of floating tensors (statistics buffers stay fp32 for precision)."""
    out = {}
    for k, v in sd.items():
        keep = not v.is_floating_point() or k.endswith(("mean", "var", "m2", "count"))
        out[k] = v.detach().cpu() if keep else v.detach().cpu().half()
    return out


def float_state_dict(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Back to fp32 for loading into a model."""
    return {k: v.float() if v.dtype == torch.float16 else v for k, v in sd.items()}
