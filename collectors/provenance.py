"""Where a dataset comes from: hashes of the checkpoint, the motions and the data settings, and
the manifest header that records them with the schema and the body."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from uniphys_rl import config as config_lib
from uniphys_rl.character import BODY_NAMES, NUM_DOFS
from uniphys_rl.dataset import schema_json
from uniphys_rl.dataset.labels import label_vocabulary
from uniphys_rl.motion import MotionLib

from .config import CollectCfg

__all__ = ["file_sha256", "library_sha256", "data_config", "build_header", "source_motions"]


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def library_sha256(lib: MotionLib) -> str:
    """A hash of a library's clips (names, lengths, labels) and every stored frame."""
    h = hashlib.sha256()
    table = [[c["name"], c["num_frames"], c.get("labels", [])] for c in lib.clips]
    h.update(json.dumps([lib.fps, table], sort_keys=True).encode())
    for k in sorted(lib._frames):
        h.update(lib._frames[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def data_config(cfg: CollectCfg) -> dict:
    """The settings that change the recorded data (the rest -- workers, envs, devices, shard
    sizes -- do not): hashed into the dataset's ``config_hash``."""
    return {
        "success_threshold_m": cfg.success_threshold_m,
        "backend": cfg.env.backend,
        "humanoid": config_lib.to_dict(cfg.env.humanoid),
        "knee_scale": cfg.env.knee_scale,
    }


def source_motions(lib: MotionLib) -> list[dict]:
    return [{"name": n, "index": i, "frames": int(lib.lengths[i])} for i, n in enumerate(lib.names)]


def build_header(
    cfg: CollectCfg,
    lib: MotionLib,
    checkpoint: Path,
    ckpt: dict,
    z_dim: int,
    control_dt: float,
) -> dict:
    """The manifest's fixed part: schema, body, checkpoint, settings and their hash, source,
    label vocabulary."""
    ckpt_sha = file_sha256(checkpoint)
    lib_sha = library_sha256(lib)
    data = data_config(cfg)
    config_hash = hashlib.sha256(
        json.dumps(
            {"data": data, "checkpoint": ckpt_sha, "library": lib_sha, "z_dim": z_dim},
            sort_keys=True,
        ).encode()
    ).hexdigest()
    return {
        "schema": schema_json(z_dim),
        "fps": 1.0 / control_dt,
        "body": {
            "skeleton": lib.skeleton.name,
            "num_bodies": len(BODY_NAMES),
            "body_names": list(BODY_NAMES),
            "num_dofs": NUM_DOFS,
            "nq": 7 + NUM_DOFS,
            "nv": 6 + NUM_DOFS,
            "control_dt": control_dt,
        },
        "checkpoint": {
            "path": str(checkpoint),
            "sha256": ckpt_sha,
            "compat": ckpt.get("compat", {}),
            "iteration": ckpt.get("iteration"),
        },
        "config": data,
        "config_hash": config_hash,
        "run_config": config_lib.to_dict(cfg),
        "source": {
            "motions": cfg.motions,
            "library_sha256": lib_sha,
            "num_motions": lib.num_motions,
            "fps": lib.fps,
            "total_s": lib.total_duration_s(),
        },
        "success_threshold_m": cfg.success_threshold_m,
        "labels": label_vocabulary(lib.labels(i) for i in range(lib.num_motions)),
        "torch": torch.__version__,
    }
