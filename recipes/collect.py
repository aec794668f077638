"""Collect the text-state-action-latent dataset: every motion tracked through the latent space.

    python recipes/collect.py --workers 2
    python recipes/collect.py [--recipe recipes/collect.yaml] [--workers N] [--motions LIB|demo]
        [--checkpoint PULSE.pt] [--out DIR] [--device cpu|cuda] [--backend mujoco|warp]
        [--num-envs N] [--collector sync|async|distributed] [--resume] [key.sub=value ...]

Each motion of the library (default: the built-in demo motions) is tracked once from its first
frame by the latent model (default: the shipped ``pulse.pt``): encoder mean -> decoder ->
simulator, recording per frame the simulator state, the executed action, z, the reference frame,
the active text label, the tracking error and whether tracking still holds. ``--workers N`` runs
N TorchRL collector processes (``MultiSyncCollector``; ``--collector async`` for
``MultiAsyncCollector``); ``--collector distributed`` spreads ranks over machines
(``DistributedCollector``, ``recipes/collect_distributed.yaml``). The dataset goes to ``--out``
as memory-mapped shards and a ``manifest.json``; only successfully tracked sequences form the
train split, the failed ones are kept and marked.

A killed run keeps every written shard: ``--resume`` collects what is missing. A worker that
crashes on a motion is reported and the run goes on. Two runs on one ``--out`` are refused.
Inspect the result with ``python tools/inspect_dataset.py DIR``.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from collectors.config import CollectCfg
from collectors.run import CollectionError, collect, format_summary
from uniphys_rl import config as config_lib
from uniphys_rl.dataset import DatasetError
from uniphys_rl.learning.checkpoint import CheckpointError
from uniphys_rl.motion import MotionError

FLAGS = {
    "workers": ("workers", int, "collector processes on this machine (sets workers)"),
    "motions": ("motions", str, "motion library folder, or 'demo' (sets motions)"),
    "checkpoint": ("checkpoint", str, "PULSE checkpoint (default: the shipped pulse.pt)"),
    "out": ("out_dir", str, "dataset folder (sets out_dir)"),
    "device": ("env.device", str, "cpu / cuda (sets env.device)"),
    "backend": ("env.backend", str, "mujoco / warp (default: warp on cuda, else mujoco)"),
    "num_envs": ("num_envs", int, "envs per worker (sets num_envs)"),
    "collector": ("collector", str, "sync / async / distributed (sets collector)"),
}


def _sigterm(signum, frame):  # a scheduler's stop: end like Ctrl-C, keeping what is done
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--recipe", default=str(Path(__file__).with_name("collect.yaml")))
    for name, (_, tp, help_text) in FLAGS.items():
        ap.add_argument(f"--{name.replace('_', '-')}", type=tp, help=help_text)
    ap.add_argument("--resume", action="store_true", help="finish a partly collected --out")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("overrides", nargs="*", help="key.sub=value")
    args = ap.parse_intermixed_args(argv)
    extra = [
        f"{key}={getattr(args, name)}"
        for name, (key, _, _) in FLAGS.items()
        if getattr(args, name) is not None
    ]
    if args.device and args.device.startswith("cuda") and args.backend is None:
        extra.append("env.backend=warp")
    signal.signal(signal.SIGTERM, _sigterm)
    try:
        cfg = config_lib.load(CollectCfg, args.recipe, [*args.overrides, *extra])
        res = collect(cfg, resume=args.resume, progress=not args.no_progress)
    except (
        config_lib.ConfigError,
        DatasetError,
        MotionError,
        CheckpointError,
        FileNotFoundError,
    ) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except CollectionError as e:
        print(f"error: {e}; what was collected is saved (--resume continues)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            "interrupted: the completed sequences are saved; run again with --resume to finish",
            file=sys.stderr,
        )
        return 130
    print(format_summary(res))
    print(f"inspect: python tools/inspect_dataset.py {cfg.out_dir}")
    return 0 if res.status.get("pending", 0) == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
