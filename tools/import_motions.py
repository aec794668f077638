"""Import motion files and folders into a motion library.

    python tools/import_motions.py SRC... --out LIB [--labels FILE ...] [--fps 30] [--overwrite]

SRC may be files or folders (searched recursively) of AMASS ``.npz``, BVH, poselib ``.npy`` and
DeepMimic ``.txt`` motions; ``demo`` stands for the built-in (synthetic) demo motions. One bad
file never stops the import: it is reported with its path and reason, the rest is imported.

Exit code: 0 if everything imported, 1 if some files failed (the library holds the rest),
2 if nothing could be imported or the arguments are wrong.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tqdm import tqdm

from uniphys_rl.motion import MotionError, MotionLib, demo_motions, foot_metrics, prepare
from uniphys_rl.motion.importers import LabelIndex, find_motion_files, load_labels, load_motion


def _clip_name(path: Path, roots: list[Path]) -> str:
    for r in roots:
        if r.is_dir():
            try:
                rel = path.relative_to(r)
            except ValueError:
                continue
            return f"{r.resolve().name}/{rel.with_suffix('').as_posix()}"
    return f"{path.parent.name}/{path.stem}" if path.parent.name else path.stem


def _unique(name: str, seen: set[str]) -> str:
    out, k = name, 1
    while out in seen:
        k += 1
        out = f"{name}~{k}"
    seen.add(out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("sources", nargs="+", help="motion files or folders, or 'demo'")
    ap.add_argument("--out", required=True, help="motion library folder to write")
    ap.add_argument(
        "--labels", nargs="*", default=[], help="BABEL .json, HumanML3D .txt/folder, CMU index"
    )
    ap.add_argument("--fps", type=float, default=30.0, help="library frame rate (default 30)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing library at --out")
    ap.add_argument("--no-ground", action="store_true", help="skip the ground-height correction")
    ap.add_argument("--json", help="also write the per-clip summary here")
    args = ap.parse_args(argv)

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        print(f"error: {out}: exists (pass --overwrite to replace it)", file=sys.stderr)
        return 2
    try:
        labels = load_labels(args.labels) if args.labels else LabelIndex()
    except MotionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    sources = [s for s in args.sources if s != "demo"]
    files, failures = find_motion_files(sources)
    roots = [Path(s) for s in sources]
    motions, rows, seen = [], [], set()
    t0 = time.perf_counter()
    work = (["demo"] if "demo" in args.sources else []) + files
    for item in tqdm(work, desc="importing", unit="file", disable=None):
        try:
            if item == "demo":
                raw = demo_motions(fps=args.fps)
            else:
                raw = [load_motion(item, labels, name=_clip_name(item, roots))]
            for m in raw:
                m.name = _unique(m.name, seen)
                m = prepare(m, fps=args.fps, fix_ground=not args.no_ground)
                q = foot_metrics(m)
                motions.append(m)
                rows.append(
                    {
                        "clip": m.name,
                        "frames": m.num_frames,
                        "seconds": round(m.duration_s, 2),
                        "label": (m.labels[0].text if m.labels else ""),
                        **q,
                        **{k: v for k, v in m.meta.items() if k.startswith("bone_err")},
                    }
                )
        except MotionError as e:
            failures.append((Path(str(item)), e.problem))
        except Exception as e:  # one bad file never stops the import
            failures.append((Path(str(item)), f"{type(e).__name__}: {e}"))
    elapsed = time.perf_counter() - t0

    if rows:
        print(
            f"\n{'clip':32s} {'frames':>6s} {'sec':>6s} {'m/s':>5s} {'pen cm':>6s} {'stance cm':>9s}  label"
        )
        for r in rows:
            print(
                f"{r['clip'][:32]:32s} {r['frames']:6d} {r['seconds']:6.2f} {r['speed_mps']:5.2f} "
                f"{100 * r['penetration_m']:6.2f} {100 * r['stance_height_p95_m']:9.2f}  {r['label'][:40]}"
            )
    for path, why in failures:
        print(f"FAILED {path}: {why}", file=sys.stderr)
    if not motions:
        print("error: nothing was imported", file=sys.stderr)
        return 2
    MotionLib.write(motions, out, fps=args.fps, process=False, overwrite=args.overwrite)
    minutes = sum(m.duration_s for m in motions) / 60
    print(
        f"\nwrote {out}: {len(motions)} clips, {minutes:.2f} min of motion, {len(failures)} failed, "
        f"{elapsed:.1f} s ({elapsed / max(minutes, 1e-9):.1f} s per minute of motion)"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"clips": rows, "failed": [[str(p), w] for p, w in failures]}, indent=1)
        )
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
