"""Distil a trained tracker into the PULSE latent action space (online, DAgger-like).

    python recipes/train_pulse.py [--recipe recipes/pulse.yaml] [--teacher runs/tracker/last.pt]
        [--motions LIB|demo] [--device cuda] [--backend warp] [--resume runs/pulse/last.pt]
        [--iterations N] [key.sub=value ...]

The env is stepped with the student's action (encoder -> decoder); the frozen tracker labels
every visited state. Any config key can be overridden (``lr=1e-4 env.num_envs=4096
model.z_dim=32``); a typo is an error naming the key. The resolved config, checkpoints
(``last.pt``, atomic), TensorBoard scalars and ``summary.json`` go to ``out_dir``; ``--resume``
continues the same run and its curves. Evaluate with
``recipes/evaluate.py --stage pulse --checkpoint OUT/last.pt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from uniphys_rl.learning.run_cli import run_training
from uniphys_rl.learning.train_pulse import PulseTrainCfg, PulseTrainer


def main(argv: list[str] | None = None) -> int:
    return run_training(
        argv,
        doc=__doc__,
        cfg_cls=PulseTrainCfg,
        kind="pulse",
        trainer_cls=PulseTrainer,
        default_recipe=Path(__file__).with_name("pulse.yaml"),
        flags={"teacher": ("teacher", "tracker checkpoint (sets teacher)")},
        summary=lambda s: (
            f"action error {s['loss_action']:.5f}, KL {s['loss_kl']:.4f}, "
            f"episode length {s['episode_length']:.0f}, {s['fps']:,.0f} frames/s"
        ),
    )


if __name__ == "__main__":
    sys.exit(main())
