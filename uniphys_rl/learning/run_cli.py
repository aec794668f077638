"""What the training recipes share: their command line, config, logger and run loop ending.

A recipe names its config class, its trainer class, its default YAML and the flags that are
shortcuts for config keys; :func:`run_training` does the rest: parse, build the config (typos and
wrong types are errors before anything runs), make the TensorBoard logger, build the trainer
(bad libraries, checkpoints and configs exit with code 2 and one line), train, close, report.
The evaluation, play and benchmark scripts end the same way: :func:`write_json` writes their
``--json`` result.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from .. import config as config_lib
from ..motion import MotionError
from .checkpoint import CheckpointError

__all__ = ["run_training", "log_scalars", "append_metrics", "write_summary", "write_json"]

# flags every training recipe has, as shortcuts for config keys
COMMON_FLAGS: dict[str, tuple[str, str]] = {
    "motions": ("motions", "motion library folder, or 'demo'"),
    "device": ("env.device", "cpu / cuda (sets env.device)"),
    "backend": ("env.backend", "mujoco / warp (sets env.backend)"),
    "out": ("out_dir", "run folder (sets out_dir)"),
}


def run_training(
    argv: list[str] | None,
    *,
    doc: str,
    cfg_cls: type,
    trainer_cls: type,
    default_recipe: Path,
    kind: str,
    flags: dict[str, tuple[str, str]] | None = None,
    summary: Callable[[dict], str] | None = None,
) -> int:
    """The whole ``main`` of a training recipe; returns the process exit code.

    ``--resume CKPT`` without ``--recipe`` continues with the config saved in ``CKPT`` (a
    ``kind`` checkpoint), the command line's overrides on top (``time_limit_s=...``).
    """
    all_flags = {**COMMON_FLAGS, **(flags or {})}
    ap = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--recipe",
        help=f"YAML recipe (overrides the defaults; default {default_recipe.name}, or with "
        "--resume the checkpoint's own config)",
    )
    for name, (_, help_text) in all_flags.items():
        ap.add_argument(f"--{name}", help=help_text)
    ap.add_argument("--iterations", type=int, help="total iterations (sets iterations)")
    ap.add_argument("--resume", help="checkpoint to continue from")
    ap.add_argument("--no-tensorboard", action="store_true")
    ap.add_argument("overrides", nargs="*", help="key.sub=value")
    args = ap.parse_args(argv)
    extra = [
        f"{key}={getattr(args, name)}"
        for name, (key, _) in all_flags.items()
        if getattr(args, name) is not None
    ]
    if args.iterations is not None:
        extra.append(f"iterations={args.iterations}")
    try:
        overrides = [*args.overrides, *extra]
        if args.resume and args.recipe is None:
            from .checkpoint import load_checkpoint

            saved = load_checkpoint(args.resume, kind).get("config")
            if saved is None:  # not a run's checkpoint: the trainer's checks will say why
                cfg = config_lib.load(cfg_cls, default_recipe, overrides)
            else:
                cfg = config_lib.from_dict(cfg_cls, saved, overrides, where=str(args.resume))
        else:
            cfg = config_lib.load(cfg_cls, args.recipe or default_recipe, overrides)
        logger = None
        if not args.no_tensorboard:
            from torchrl.record.loggers import TensorboardLogger

            logger = TensorboardLogger(exp_name="tb", log_dir=cfg.out_dir)
        trainer = trainer_cls(cfg, resume=args.resume, logger=logger)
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
    if stats and summary is not None:
        print(f"last: {summary(stats)}")
    return 0


def log_scalars(logger, stats: dict[str, float], step: int) -> None:
    """Every scalar of ``stats`` to a TorchRL logger (no-op without one)."""
    if logger is None:
        return
    for k, v in stats.items():
        logger.log_scalar(k, v, step=step)


def append_metrics(out: Path, stats: dict[str, float]) -> None:
    """One JSON line of ``stats`` appended to ``out/metrics.jsonl``: the run's curves as plain
    text next to TensorBoard's (what a resumed run appends to, what a benchmark table reads)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "metrics.jsonl", "a") as f:
        f.write(json.dumps({k: round(float(v), 6) for k, v in stats.items()}) + "\n")


def write_summary(out: Path, iteration: int, stats: dict[str, float]) -> None:
    """``out/summary.json``: the last iteration's numbers."""
    (out / "summary.json").write_text(json.dumps({"iteration": iteration, **stats}, indent=1))


def write_json(path: str | Path | None, result: dict) -> None:
    """``result`` as JSON at ``path`` (folders made), then ``wrote <path>``; nothing if no path.

    What a script's ``--json`` flag does with its result (``write_json(args.json, res)``).
    """
    if not path:
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")
