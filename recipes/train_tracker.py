"""Train the motion tracker (PHC-style) with TorchRL PPO.

    python recipes/train_tracker.py [--recipe recipes/tracker.yaml] [--motions LIB|demo]
        [--device cuda] [--resume runs/tracker/last.pt] [--iterations N] [key.sub=value ...]

Any config key can be overridden (``ppo.lr=1e-5 env.num_envs=4096 env.backend=warp``); a typo
is an error naming the key. The resolved config, checkpoints (``last.pt`` every
``checkpoint_every`` iterations, atomic), TensorBoard scalars and a ``summary.json`` go to
``out_dir``. ``--resume`` continues the same run (model, optimiser, normaliser, counters, clip
weights) and its curves.
"""

from __future__ import annotations

import sys
from pathlib import Path

from uniphys_rl.learning.ppo_tracker import TrackerTrainCfg, TrackerTrainer
from uniphys_rl.learning.run_cli import run_training


def main(argv: list[str] | None = None) -> int:
    return run_training(
        argv,
        doc=__doc__,
        cfg_cls=TrackerTrainCfg,
        kind="tracker",
        trainer_cls=TrackerTrainer,
        default_recipe=Path(__file__).with_name("tracker.yaml"),
        flags=None,
        summary=lambda s: (
            f"reward {s['reward']:.3f}, episode length {s['episode_length']:.0f}, "
            f"success {s['success_rate']:.2f}, {s['fps']:,.0f} frames/s"
        ),
    )


if __name__ == "__main__":
    sys.exit(main())
