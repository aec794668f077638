"""The main job on the built-in defaults: the shipped controller plays a text-driven episode.

    python recipes/quickstart.py [--out runs/quickstart] [--prompts "walk:0,turn left:150"]
        [--steps 300] [--no-video]

1. Builds ``OUT/demo_lib``, the motion library of the built-in synthetic demo motions, and
   renders one of them (``OUT/demo_walk.mp4`` + ``.png``, a headless kinematic replay).
2. Runs the shipped behaviour model (``uniphys_rl/assets/uniphys.pt``) through the shipped latent
   decoder (``pulse.pt``) in the MuJoCo CPU env: text-driven control with a prompt schedule,
   one env, ``--steps`` control steps at 30 Hz. Writes the episode's metrics to
   ``OUT/play_text.json`` (episode length, floating, jerk, FPS...) and its video to
   ``OUT/play_text.mp4``.

How good the motion is depends on the shipped checkpoints; ``BENCHMARKS.md`` has their numbers
(this release's are early: short training runs).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from uniphys_rl.motion import MotionLib, demo_motions
from uniphys_rl.render import RenderCfg, render_clip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="runs/quickstart", help="output folder")
    ap.add_argument("--clip", default="demo/walk", help="which demo clip to render")
    ap.add_argument("--prompts", default="walk forward:0,turn left:150", help="prompt schedule")
    ap.add_argument("--steps", type=int, default=300, help="control steps of the episode")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--no-video", action="store_true", help="metrics only")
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
    cfg = RenderCfg(width=args.width, height=args.height)
    if not args.no_video:
        render_clip(lib, args.clip, video, png=png, cfg=cfg)
        print(f"demo clip: {video} (still: {png})")

    from uniphys_rl.control.play import PlayCfg, run_play

    play = PlayCfg(
        task="text",
        video="" if args.no_video else str(out / "play_text.mp4"),
        video_steps=args.steps,
        width=args.width,
        height=args.height,
        progress=True,
    )
    try:
        play = replace(
            play, text=replace(play.text, prompts=args.prompts, episode_steps=args.steps)
        )
        res = run_play(play)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    (out / "play_text.json").write_text(json.dumps(res, indent=1))
    ep = res["mean_episode_length"]
    print(
        f"text control ({args.prompts}): episode length {ep:.0f} / {args.steps} steps, "
        f"floating {res['floating_mm']:.1f} mm, jerk {res['jerk']:.1f}, {res['fps']:.1f} steps/s"
    )
    print(
        f"metrics: {out / 'play_text.json'}" + ("" if args.no_video else f"\nvideo: {res['video']}")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
