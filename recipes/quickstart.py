"""The main job on the built-in defaults (stage 1): build the demo motion library and render a clip.

    python recipes/quickstart.py [--out runs/quickstart] [--clip demo/walk]

Writes ``OUT/demo_lib`` (a motion library of the built-in synthetic demo motions),
``OUT/<clip>.mp4`` (a headless kinematic replay) and ``OUT/<clip>.png`` (a still frame).
Later stages replace this with the trained controller.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from uniphys_rl.motion import MotionLib, demo_motions
from uniphys_rl.render import RenderCfg, render_clip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="runs/quickstart", help="output folder")
    ap.add_argument("--clip", default="demo/walk", help="which demo clip to render")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args(argv)

    out = Path(args.out)
    lib_path = MotionLib.write(demo_motions(), out / "demo_lib", overwrite=True)
    lib = MotionLib.load(lib_path)
    print(f"motion library: {lib_path} ({lib})")
    if args.clip not in lib.names:
        print(f"error: no clip {args.clip!r}; available: {', '.join(lib.names)}", file=sys.stderr)
        return 2
    stem = args.clip.replace("/", "_")
    video, png = out / f"{stem}.mp4", out / f"{stem}.png"
    render_clip(lib, args.clip, video, png=png, cfg=RenderCfg(width=args.width, height=args.height))
    print(f"video: {video}\nstill: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
