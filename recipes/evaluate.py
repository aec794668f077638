"""Evaluate a trained stage and write its numbers as JSON.

    python recipes/evaluate.py --stage tracker --checkpoint CKPT --motions LIB|demo --json OUT
        [--device cpu] [--backend mujoco] [--num-envs 64] [--videos K --video-dir DIR]

``--stage tracker``: every clip from its first frame to its end, deterministic actions; per clip
and overall: success (PHC: the mean body error never exceeds 0.5 m), global and local MPJPE (mm),
acceleration error (mm/frame²) and the failure time. A table on stdout, JSON to ``--json``
(``success_rate``, ``mpjpe_global_mm``, ``mpjpe_local_mm``, ``accel_error_mm``, ``clips``).
``--videos K`` renders the K worst clips (highest MPJPE, failures first).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from uniphys_rl import config as config_lib
from uniphys_rl.learning.checkpoint import CheckpointError
from uniphys_rl.motion import MotionError

STAGES = ("tracker",)


def _tracker(args) -> dict:
    from uniphys_rl.learning.eval_tracking import evaluate_tracking, format_table
    from uniphys_rl.learning.ppo_tracker import TrackerTrainCfg, load_motions, load_tracker

    model, ckpt = load_tracker(args.checkpoint, device=args.device)
    cfg = config_lib.from_dict(TrackerTrainCfg, ckpt["config"], where=args.checkpoint)
    lib = load_motions(args.motions or cfg.motions, args.device)
    env_cfg = replace(
        cfg.env,
        num_envs=args.num_envs,
        device=args.device,
        backend=args.backend or ("warp" if args.device.startswith("cuda") else "mujoco"),
        backend_kwargs={},
    )
    res = evaluate_tracking(model.actor(), lib, env_cfg, cfg.task, progress=True)
    print(format_table(res))
    if args.videos:
        _worst_videos(model, lib, cfg, res, args)
    return {
        "stage": "tracker",
        "checkpoint": str(args.checkpoint),
        "motions": args.motions or cfg.motions,
        **res,
    }


def _worst_videos(model, lib, cfg, res, args) -> None:
    from uniphys_rl.envs import HumanoidEnv
    from uniphys_rl.envs.recording import record_env
    from uniphys_rl.tasks import TrackingTask

    worst = sorted(
        range(len(res["clips"])),
        key=lambda i: (res["clips"][i]["success"], -res["clips"][i]["mpjpe_global_mm"]),
    )[: args.videos]
    tcfg = replace(cfg.task, random_start=False, random_heading=False, termination_distance_m=None)
    out = Path(args.video_dir)
    for i in worst:
        name = res["clips"][i]["clip"]
        env = HumanoidEnv(
            TrackingTask(lib.to("cpu"), tcfg),
            replace(cfg.env, num_envs=1, device="cpu", backend="mujoco", backend_kwargs={}),
        )
        import torch

        env.task.set_next_motions(torch.tensor([lib.index(name)]))
        path = record_env(
            env,
            model.actor().to("cpu"),
            out / f"{name.replace('/', '_')}.mp4",
            steps=int(lib.lengths[lib.index(name)]) - 1,
        )
        print(f"video: {path}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--stage", required=True, help=f"one of {', '.join(STAGES)}")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument(
        "--motions", help="motion library folder or 'demo' (default: the training motions)"
    )
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backend", help="mujoco / warp (default: warp on cuda, else mujoco)")
    ap.add_argument("--num-envs", type=int, default=64, help="clips evaluated in parallel")
    ap.add_argument("--videos", type=int, default=0, help="render the K worst clips")
    ap.add_argument("--video-dir", default="runs/eval_videos")
    args = ap.parse_args(argv)
    if args.stage not in STAGES:
        print(
            f"error: unknown stage {args.stage!r}; choose one of {', '.join(STAGES)}",
            file=sys.stderr,
        )
        return 2
    try:
        res = _tracker(args)
    except (config_lib.ConfigError, MotionError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
