"""Train the behaviour model (UniPhys) on collected clips: one process or ``torchrun``.

    python recipes/train_uniphys.py [--recipe recipes/uniphys.yaml] [--data ROOT] [--device cuda]
        [--out DIR] [--steps N] [--resume OUT/last.pt] [--export OUT/model.pt]
        [--no-tensorboard] [key.sub=value ...]
    torchrun --nproc-per-node 8 recipes/train_uniphys.py --recipe recipes/uniphys_paper.yaml ...

Any config key of :class:`~uniphys_rl.behavior.train.UniPhysTrainCfg` can be overridden
(``batch_size=512 optim.lr=1e-4 model.depth=8 eval.every=5000``); a typo or a value of the wrong
type is an error naming the key before anything runs, and so is a dataset whose schema does not
fit the network. ``batch_size`` is the global batch (all processes). The resolved config,
``last.pt`` (atomic), TensorBoard scalars (``OUT/tb``) and ``summary.json`` go to ``out_dir``;
``--resume`` continues the same run and its curves. ``--export`` writes the fp16 inference copy
(EMA weights, no optimiser) of the final checkpoint, which the controller loads with
:func:`~uniphys_rl.behavior.checkpoint.load_uniphys`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from uniphys_rl import config as config_lib
from uniphys_rl.behavior.checkpoint import export_uniphys
from uniphys_rl.behavior.text import TextEncoderUnavailableError
from uniphys_rl.behavior.train import UniPhysTrainCfg, UniPhysTrainer
from uniphys_rl.learning.checkpoint import CheckpointError

FLAGS = {
    "data": ("data.root", "dataset folder (sets data.root)"),
    "device": ("device", "auto / cpu / cuda (sets device)"),
    "out": ("out_dir", "run folder (sets out_dir)"),
    "steps": ("steps", "total optimiser steps (sets steps; epochs=0)"),
}


def _error(text: str) -> int:
    rank = int(os.environ.get("RANK", "0"))
    prefix = f"[rank {rank}] " if int(os.environ.get("WORLD_SIZE", "1")) > 1 else ""
    print(f"{prefix}error: {text}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--recipe",
        default=str(Path(__file__).with_name("uniphys.yaml")),
        help="YAML recipe (overrides the defaults)",
    )
    for name, (_, help_text) in FLAGS.items():
        ap.add_argument(f"--{name}", help=help_text)
    ap.add_argument("--resume", help="training checkpoint to continue from")
    ap.add_argument("--export", help="after training, write the fp16 inference checkpoint here")
    ap.add_argument("--no-tensorboard", action="store_true")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("overrides", nargs="*", help="key.sub=value")
    args = ap.parse_args(argv)
    extra = [f"{key}={getattr(args, n)}" for n, (key, _) in FLAGS.items() if getattr(args, n)]
    if args.steps:
        extra.append("epochs=0")
    try:
        cfg = config_lib.load(UniPhysTrainCfg, args.recipe, [*args.overrides, *extra])
    except ValueError as e:  # ConfigError, and the configs' own checks
        return _error(str(e))
    try:
        trainer = UniPhysTrainer(cfg, resume=args.resume)
    except (config_lib.ConfigError, CheckpointError, TextEncoderUnavailableError) as e:
        return _error(str(e))
    except (OSError, ValueError) as e:  # the dataset's own refusals (missing files, bad data)
        return _error(f"{type(e).__name__}: {e}")
    main_process = trainer.dist.main
    if main_process and not args.no_tensorboard:
        from torchrl.record.loggers import TensorboardLogger

        trainer.logger = TensorboardLogger(exp_name="tb", log_dir=cfg.out_dir)
    if main_process:
        print(trainer.describe())
    try:
        stats = trainer.train(progress=not args.no_progress)
    finally:
        trainer.close()
    if not main_process:
        return 0
    last = Path(cfg.out_dir) / "last.pt"
    print(f"done: step {trainer.step:,}, {trainer.samples:,} clips; checkpoint {last}")
    if stats:
        print(
            f"last: loss {stats['loss']:.5f}, x0 mse {stats['mse']:.5f}, "
            f"{stats['tokens_per_s']:,.0f} tokens/s"
        )
    if args.export:
        path = export_uniphys(last, args.export, half=True)
        print(f"exported {path} ({path.stat().st_size / 1e6:.1f} MB, fp16)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
