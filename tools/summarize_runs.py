"""Compare training runs from their ``metrics.jsonl`` curves (tracker or PULSE runs).

    python tools/summarize_runs.py RUN_DIR [RUN_DIR ...] [--at-frames 50000 150000 300000]
        [--keys episode_length reward mpjpe_global_mm clip_fraction] [--window 5] [--json OUT]

For every run and every frame count in ``--at-frames`` it reports each key averaged over the
``--window`` logged iterations that end at the last one not past that frame count (the curves are
noisy), and the same at the run's end. A frame count past a run's end reads ``null``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_KEYS = ["episode_length", "reward", "mpjpe_global_mm", "clip_fraction", "lr", "fps"]


def read_curve(run: Path) -> list[dict]:
    path = run / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{run}: no metrics.jsonl (not a training run folder?)")
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{i}: not JSON ({e})") from None
    if not rows or "frames" not in rows[0]:
        raise ValueError(f"{path}: no rows with a 'frames' entry")
    return rows


def window_mean(rows: list[dict], end: int, keys: list[str], window: int) -> dict:
    part = rows[max(0, end - window + 1) : end + 1]
    out = {"frames": int(rows[end]["frames"]), "iteration": int(rows[end]["iteration"])}
    for k in keys:
        vals = [r[k] for r in part if k in r]
        out[k] = sum(vals) / len(vals) if vals else None
    return out


def summarize(run: Path, at_frames: list[int], keys: list[str], window: int) -> dict:
    rows = read_curve(run)
    points = {}
    for f in at_frames:
        idx = [i for i, r in enumerate(rows) if r["frames"] <= f]
        points[str(f)] = (
            window_mean(rows, idx[-1], keys, window) if idx and rows[-1]["frames"] >= f else None
        )
    return {"run": str(run), "at": points, "end": window_mean(rows, len(rows) - 1, keys, window)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--at-frames", nargs="*", type=int, default=[])
    ap.add_argument("--keys", nargs="+", default=DEFAULT_KEYS)
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    try:
        res = [summarize(r, args.at_frames, args.keys, args.window) for r in args.runs]
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cols = ["frames", *args.keys]
    print(f"{'run':24s} {'at':>9s} " + " ".join(f"{c[:14]:>14s}" for c in cols))
    for r in res:
        for label, p in [*r["at"].items(), ("end", r["end"])]:
            if p is None:
                continue
            vals = " ".join(
                f"{p[c]:14.4g}" if isinstance(p[c], (int, float)) else f"{'-':>14s}" for c in cols
            )
            print(f"{Path(r['run']).name[:24]:24s} {label:>9s} {vals}")
    if args.json:
        from uniphys_rl.learning.run_cli import write_json

        write_json(args.json, {"window": args.window, "runs": res})
    return 0


if __name__ == "__main__":
    sys.exit(main())
