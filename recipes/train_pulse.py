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

import argparse
import sys
from pathlib import Path

from uniphys_rl import config as config_lib
from uniphys_rl.learning.checkpoint import CheckpointError
from uniphys_rl.learning.train_pulse import PulseTrainCfg, PulseTrainer
from uniphys_rl.motion import MotionError

DEFAULT_RECIPE = Path(__file__).with_name("pulse.yaml")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--recipe", default=str(DEFAULT_RECIPE), help="YAML recipe (overrides the defaults)"
    )
    ap.add_argument("--teacher", help="tracker checkpoint (sets teacher)")
    ap.add_argument("--motions", help="motion library folder, or 'demo'")
    ap.add_argument("--device", help="cpu / cuda (sets env.device)")
    ap.add_argument("--backend", help="mujoco / warp (sets env.backend)")
    ap.add_argument("--out", help="run folder (sets out_dir)")
    ap.add_argument("--resume", help="checkpoint to continue from")
    ap.add_argument("--iterations", type=int, help="total iterations (sets iterations)")
    ap.add_argument("--no-tensorboard", action="store_true")
    ap.add_argument("overrides", nargs="*", help="key.sub=value")
    args = ap.parse_args(argv)
    extra = [
        f"{k}={v}"
        for k, v in (
            ("teacher", args.teacher),
            ("motions", args.motions),
            ("env.device", args.device),
            ("env.backend", args.backend),
            ("out_dir", args.out),
            ("iterations", args.iterations),
        )
        if v is not None
    ]
    try:
        cfg = config_lib.load(PulseTrainCfg, args.recipe, [*args.overrides, *extra])
        logger = None
        if not args.no_tensorboard:
            from torchrl.record.loggers import TensorboardLogger

            logger = TensorboardLogger(exp_name="tb", log_dir=cfg.out_dir)
        trainer = PulseTrainer(cfg, resume=args.resume, logger=logger)
    except (config_lib.ConfigError, MotionError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        stats = trainer.train()
    finally:
        trainer.close()
    print(
        f"done: iteration {trainer.iteration}, frames {trainer.frames:,}; "
        f"checkpoint {Path(cfg.out_dir) / 'last.pt'}"
    )
    if stats:
        print(
            f"last: action error {stats['loss_action']:.5f}, KL {stats['loss_kl']:.4f}, "
            f"episode length {stats['episode_length']:.0f}, {stats['fps']:,.0f} frames/s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
