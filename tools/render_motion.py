"""Render one clip of a motion library to MP4 (and a PNG still), headless.

Usage:
    python tools/render_motion.py LIB --clip NAME --out clip.mp4 [--png still.png]
        [--width W --height H] [--fps F] [--start S --end E]

``LIB`` is a motion-library folder (``MotionLib.load``) or the literal ``demo`` for the built-in
demo motions (write ``./demo`` for a folder of that name). Exit codes: 0 done, 2 bad input,
1 rendering unavailable.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

PROG = "render_motion"


def _error(msg: str, code: int = 2) -> int:
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return code


def _load(lib: str):
    from uniphys_rl.motion import MotionError, MotionLib

    if lib == "demo":
        from uniphys_rl.motion import demo_motions

        try:
            return MotionLib.from_motions(demo_motions())
        except NotImplementedError:
            raise MotionError("demo", "the built-in demo motions are not available yet") from None
    return MotionLib.load(lib)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    d = {"width": 640, "height": 480, "fps": 30.0}  # RenderCfg's defaults, see main()
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("lib", metavar="LIB", help="motion-library folder, or 'demo'")
    p.add_argument("--clip", help="clip name or index (default: the first clip)")
    p.add_argument("--out", type=Path, required=True, help="MP4 to write")
    p.add_argument("--png", type=Path, help="also write the middle frame as a PNG")
    p.add_argument("--width", type=int, default=d["width"])
    p.add_argument("--height", type=int, default=d["height"])
    p.add_argument("--fps", type=float, default=d["fps"])
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="seconds into the clip")
    p.add_argument("--end", type=float, default=None, metavar="E", help="seconds (default: end)")
    p.add_argument("--contacts", action="store_true", help="colour feet touching the ground")
    p.add_argument("--no-track", action="store_true", help="fixed camera at the origin")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:  # mujoco picks its GL platform on import and fails on a broken MUJOCO_GL
        from uniphys_rl.motion import MotionError
        from uniphys_rl.render import RenderCfg, clip_not_found_message, render_clip, resolve_clip
    except Exception as e:  # noqa: BLE001 - one line instead of a traceback
        gl = os.environ.get("MUJOCO_GL")
        hint = f" (MUJOCO_GL={gl!r}: is its GL library installed? unset it to auto-select)"
        return _error(f"cannot import mujoco: {type(e).__name__}: {e}{hint if gl else ''}", 1)

    if args.width < 1 or args.height < 1 or not args.fps > 0:
        return _error(f"bad size/rate {args.width}x{args.height} at {args.fps} fps")
    if args.end is not None and args.end <= args.start:
        return _error(f"--end ({args.end}) must be after --start ({args.start})")
    try:
        lib = _load(args.lib)
    except MotionError as e:
        return _error(str(e))
    clip = args.clip if args.clip is not None else 0
    try:
        i = resolve_clip(lib, clip)
    except KeyError:
        return _error(clip_not_found_message(lib, clip))
    duration = float(lib.durations[i])
    if args.start > duration:
        return _error(
            f"--start {args.start:g} s is past the end of {lib.names[i]!r} ({duration:.2f} s)"
        )
    cfg = RenderCfg(width=args.width, height=args.height, fps=args.fps)
    cfg = replace(cfg, contact_markers=args.contacts, track=not args.no_track)
    try:
        res = render_clip(lib, i, args.out, args.png, cfg, start_s=args.start, end_s=args.end)
    except RuntimeError as e:  # no GL backend
        return _error(str(e), code=1)
    except OSError as e:
        return _error(f"{e.filename or args.out}: {e.strerror or e}", code=2)
    print(
        f"wrote {res.video} ({res.num_frames} frames, {res.duration_s:.2f} s of "
        f"{lib.names[i]!r}, {cfg.width}x{cfg.height} at {cfg.fps:g} fps)"
    )
    if res.png is not None:
        print(f"wrote {res.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
