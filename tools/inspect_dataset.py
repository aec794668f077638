"""Inspect a collected behaviour dataset: counts, hours, labels, per-feature statistics, plots.

    python tools/inspect_dataset.py DIR [--plots OUT_DIR] [--max-frames 200000] [--json OUT]

Prints the source motions by status (and each crash with its error), sequences, frames and hours
(all and the train split), the shards, the tracking error, the labels (sequences and frames
each), and per-feature statistics of the recorded frames (mean, std, min, max per key).
With matplotlib installed (``pip install matplotlib``), writes ``labels.png`` (a histogram of
the frames per label) and ``features.png`` (per-dimension mean +- std of z, the action, the DoF
positions and the DoF velocities) to ``--plots`` (default ``DIR/inspect``); without it, says so
and writes no plot. Statistics are over at most ``--max-frames`` frames, evenly spread.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from uniphys_rl.dataset import DatasetError, DatasetReader, sequence_totals

_FEATURES = {  # plotted: name -> (key, slice of the last dim)
    "z": ("z", slice(None)),
    "action": ("action", slice(None)),
    "DoF position (rad)": (("sim", "qpos"), slice(7, None)),
    "DoF velocity (rad/s)": (("sim", "qvel"), slice(6, None)),
}


def _name(key) -> str:
    return ".".join(key) if isinstance(key, tuple) else key


def summarise(ds: DatasetReader, max_frames: int) -> dict:
    """Everything the report prints, JSON-able (plus ``_per_dim`` tensors for the plots)."""
    man = ds.manifest
    fps = ds.fps
    seqs = ds.sequences
    status: dict[str, int] = {}
    for m in man.get("motions", []):
        status[m["status"]] = status.get(m["status"], 0) + 1
    totals = sequence_totals(seqs, fps)
    frames = totals["frames"]
    vocab = ds.labels
    label_frames = torch.zeros(len(vocab) + 1, dtype=torch.long)  # last: no label
    label_seqs = [set() for _ in range(len(vocab) + 1)]
    for i in range(len(ds.shards)):
        lab = ds.frames(i)["label"].as_subclass(torch.Tensor).long()
        label_frames += torch.bincount(
            torch.where(lab < 0, len(vocab), lab), minlength=len(vocab) + 1
        )
    for r in seqs:
        for _, _, idx in r.get("labels", []):
            label_seqs[idx].add(r["seq"])
        if not r.get("labels"):
            label_seqs[-1].add(r["seq"])
    errs = torch.tensor([r["mean_error_m"] for r in seqs if r.get("mean_error_m") is not None])
    stats, per_dim = _feature_stats(ds, frames, max_frames)
    return {
        "root": str(ds.root),
        "complete": man.get("complete"),
        "checkpoint": man.get("checkpoint", {}),
        "config_hash": man.get("config_hash"),
        "motions": len(man.get("motions", [])),
        "status": status,
        "crashes": [
            {"motion": m["name"], "error": m.get("error")}
            for m in man.get("motions", [])
            if m["status"] == "crashed"
        ],
        **totals,
        "shards": len(ds.shards),
        "fps": fps,
        "tracking_error_m": None
        if errs.numel() == 0
        else {"mean": float(errs.mean()), "median": float(errs.median()), "max": float(errs.max())},
        "labels": [
            {"label": t, "frames": int(label_frames[i]), "sequences": len(label_seqs[i])}
            for i, t in enumerate([*vocab, "(none)"])
        ],
        "features": stats,
        "_per_dim": per_dim,
    }


def _feature_stats(ds: DatasetReader, frames: int, max_frames: int):
    """Per-key mean/std/min/max over evenly spread frames that have an action."""
    if frames == 0:
        return {}, {}
    step = max(1, -(-frames // max_frames))
    parts = []
    for i in range(len(ds.shards)):
        td = ds.frames(i)
        idx = torch.arange(0, td.shape[0], step)
        part = td[idx]
        parts.append(part[part["has_action"].as_subclass(torch.Tensor)])
    data = torch.cat(parts)
    stats, per_dim = {}, {}
    for key in data.keys(include_nested=True, leaves_only=True):
        v = data[key].as_subclass(torch.Tensor)
        if v.dtype == torch.bool or v.numel() == 0:
            continue
        f = v.double().reshape(v.shape[0], -1)
        stats[_name(key)] = {
            "mean": float(f.mean()),
            "std": float(f.std()) if f.numel() > 1 else 0.0,
            "min": float(f.min()),
            "max": float(f.max()),
        }
    for name, (key, sl) in _FEATURES.items():
        f = data[key].as_subclass(torch.Tensor).double()[:, sl]
        if f.shape[0]:
            per_dim[name] = (f.mean(0), f.std(0) if f.shape[0] > 1 else torch.zeros(f.shape[1]))
    return stats, per_dim


def report(s: dict) -> str:
    ck = s["checkpoint"]
    lines = [
        f"dataset {s['root']} ({'complete' if s['complete'] else 'incomplete: --resume to finish'})",
        f"checkpoint {ck.get('path')} (sha256 {str(ck.get('sha256'))[:12]}), "
        f"config {str(s['config_hash'])[:12]}",
        f"motions {s['motions']}: " + ", ".join(f"{k} {v}" for k, v in sorted(s["status"].items())),
    ]
    lines += [f"  crashed: {c['motion']}: {c['error']}" for c in s["crashes"]]
    lines += [
        f"sequences {s['sequences']}, frames {s['frames']:,}, {s['hours']:.3f} h "
        f"in {s['shards']} shard(s)",
        f"train split (successful): {s['train_sequences']} sequences, {s['train_frames']:,} "
        f"frames, {s['train_hours']:.3f} h",
    ]
    e = s["tracking_error_m"]
    if e:
        lines.append(
            f"mean body error per sequence (m): mean {e['mean']:.3f}, median {e['median']:.3f}, "
            f"max {e['max']:.3f}"
        )
    w = max([len(r["label"]) for r in s["labels"]] + [5])
    lines.append(f"{'label':<{w}}  {'sequences':>9}  {'frames':>9}")
    for r in sorted(s["labels"], key=lambda r: -r["frames"]):
        lines.append(f"{r['label']:<{w}}  {r['sequences']:>9}  {r['frames']:>9,}")
    lines.append(f"{'feature':<22} {'mean':>10} {'std':>10} {'min':>10} {'max':>10}")
    for k, v in s["features"].items():
        lines.append(
            f"{k:<22} {v['mean']:>10.4g} {v['std']:>10.4g} {v['min']:>10.4g} {v['max']:>10.4g}"
        )
    return "\n".join(lines)


def plot(s: dict, out: Path) -> list[Path] | None:
    """``labels.png`` and ``features.png`` in ``out``; None without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    out.mkdir(parents=True, exist_ok=True)
    rows = sorted(s["labels"], key=lambda r: r["frames"])
    fig, ax = plt.subplots(figsize=(8, 0.3 * len(rows) + 1.5))
    ax.barh([r["label"] for r in rows], [r["frames"] / s["fps"] / 60.0 for r in rows])
    ax.set_xlabel("minutes")
    ax.set_title(f"labels of {s['root']}")
    fig.tight_layout()
    fig.savefig(out / "labels.png", dpi=100)
    plt.close(fig)
    written = [out / "labels.png"]
    per_dim = s["_per_dim"]
    if per_dim:
        fig, axes = plt.subplots(len(per_dim), 1, figsize=(10, 2.4 * len(per_dim)), squeeze=False)
        for ax, (name, (mean, std)) in zip(axes[:, 0], per_dim.items(), strict=True):
            ax.errorbar(torch.arange(mean.numel()), mean, yerr=std, fmt=".", capsize=2)
            ax.set_ylabel(name)
        axes[-1, 0].set_xlabel("dimension")
        fig.suptitle("per-dimension mean +- std over the recorded frames")
        fig.tight_layout()
        fig.savefig(out / "features.png", dpi=100)
        plt.close(fig)
        written.append(out / "features.png")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("dataset", help="a folder written by recipes/collect.py")
    ap.add_argument("--plots", help="folder of the PNG plots (default: DATASET/inspect)")
    ap.add_argument("--max-frames", type=int, default=200_000)
    ap.add_argument("--json", help="also write the numbers as JSON")
    args = ap.parse_args(argv)
    try:
        ds = DatasetReader(args.dataset)
        s = summarise(ds, args.max_frames)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report(s))
    if args.json:
        Path(args.json).write_text(
            json.dumps({k: v for k, v in s.items() if k != "_per_dim"}, indent=1)
        )
    written = plot(s, Path(args.plots) if args.plots else Path(args.dataset) / "inspect")
    if written is None:
        print(
            "plots: matplotlib is not installed, so no PNG was written (pip install matplotlib); "
            "the numbers above are complete"
        )
    else:
        print("plots: " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
