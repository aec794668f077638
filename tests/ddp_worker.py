"""A few behaviour-model training steps on the CPU, for the DDP test.

    python -m torch.distributed.run --standalone --nproc-per-node 2 tests/ddp_worker.py OUT [SEED]

Every process trains its share of the same global batch (gloo); the main process writes
``OUT/losses.json`` (the logged loss of every step) next to ``OUT/last.pt``. The test runs
:func:`run` in its own process as the one-process baseline.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from uniphys_rl import config as config_lib
from uniphys_rl.behavior.train import UniPhysTrainCfg, UniPhysTrainer

STEPS = 6


class LossRecorder:
    """A TorchRL-logger stand-in keeping ``loss`` per step."""

    def __init__(self) -> None:
        self.losses: dict[int, float] = {}

    def log_scalar(self, name: str, value: float, step: int) -> None:
        if name == "loss":
            self.losses[step] = value


def make_cfg(out_dir: str | Path, seed: int = 0) -> UniPhysTrainCfg:
    model = dict(width=32, depth=2, heads=4, ffn=64, dropout=0.0, max_len=8, text_dim=8)
    return config_lib.from_dict(
        UniPhysTrainCfg,
        {
            "data": {"text_encoder": "hash", "num_workers": 0},
            "model": {**model, "cond_drop_prob": 0.3},
            "optim": {"lr": 3e-3, "warmup_steps": 2},
            "ema": {"decay": 0.9},
            "batch_size": 8,
            "steps": STEPS,
            "log_every": 1,
            "checkpoint_every": STEPS,
            "device": "cpu",
            "dist_backend": "gloo",
            "seed": seed,
            "out_dir": str(out_dir),
        },
    )


def run(out_dir: str | Path, seed: int = 0) -> dict[int, float]:
    """Train :data:`STEPS` steps; returns the logged loss per step (main process)."""
    from uniphys_clips import SyntheticClips

    rec = LossRecorder()
    trainer = UniPhysTrainer(make_cfg(out_dir, seed), logger=rec, dataset=SyntheticClips(repeat=3))
    try:
        trainer.train(progress=False)
        if trainer.dist.main:
            Path(out_dir, "losses.json").write_text(
                json.dumps({"world": trainer.dist.world, "losses": rec.losses})
            )
    finally:
        trainer.close()
    return rec.losses


if __name__ == "__main__":
    torch.set_num_threads(1)
    run(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 0)
