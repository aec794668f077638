"""Evaluate a trained stage and write its numbers as JSON.

    python recipes/evaluate.py --stage tracker --checkpoint CKPT --motions LIB|demo --json OUT
        [--device cpu] [--backend mujoco] [--num-envs 64] [--videos K --video-dir DIR]

``--stage tracker``: every clip from its first frame to its end, deterministic actions; per clip
and overall: success (PHC: the mean body error never exceeds 0.5 m), global and local MPJPE (mm),
acceleration error (mm/frame²) and the failure time. A table on stdout, JSON to ``--json``
(``success_rate``, ``mpjpe_global_mm``, ``mpjpe_local_mm``, ``accel_error_mm``, ``clips``).
``--videos K`` renders the K worst clips (highest MPJPE, failures first).

    python recipes/evaluate.py --stage pulse --checkpoint CKPT [--teacher TRACKER|none]
        [--motions LIB|demo] [--prior-episodes 64] [--prior-seconds 30] [--videos K] ...

``--stage pulse``: (a) every clip tracked through the latent space (encoder mean -> decoder)
with the tracker's metrics, next to the teacher's (``--teacher``, default: the one the latent
model was distilled from; ``none`` skips it) on the same clips, and the ratios; (b) prior
rollouts (z drawn from p(z | s) every step, free task, start at random library frames) until a
fall or ``--prior-seconds``: mean and max time before the fall over ``--prior-episodes``.
``--videos K`` renders K prior rollouts. JSON: ``latent``, ``teacher``, ``success_ratio``,
``mpjpe_ratio``, ``prior``.

    python recipes/evaluate.py --stage controller --suite paper|quick --json OUT
        [--checkpoint UNIPHYS] [--pulse PULSE] [--device cuda --backend warp] [--num-envs 64]

``--stage controller``: the guided controller as the paper reports it
(``uniphys_rl.control.evaluation``): robustness (mean / max episode length of 3000 over 150
unconditional episodes, per schedule with and without stabilisation), goal success walk-near /
walk-far / jog, velocity error after 120-step transitions, obstacle success over 50 episodes,
floating (mm) and jerk for each, text control, and FPS at batch 1; tables on stdout, the same
numbers and their formulas in the JSON. ``--suite quick`` runs every part with tiny episode
counts (CPU, CI). Checkpoints default to the shipped ones.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from uniphys_rl import config as config_lib
from uniphys_rl.learning.checkpoint import CheckpointError
from uniphys_rl.learning.run_cli import write_json
from uniphys_rl.motion import MotionError

STAGES = ("tracker", "pulse", "controller")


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


def _env_cfg(cfg_env, args):
    return replace(
        cfg_env,
        num_envs=args.num_envs,
        device=args.device,
        backend=args.backend or ("warp" if args.device.startswith("cuda") else "mujoco"),
        backend_kwargs={},
    )


def _pulse(args) -> dict:
    from uniphys_rl.learning.eval_pulse import (
        evaluate_latent_tracking,
        evaluate_prior,
        format_comparison,
        record_prior_video,
    )
    from uniphys_rl.learning.ppo_tracker import load_motions, load_tracker
    from uniphys_rl.learning.pulse import load_pulse
    from uniphys_rl.learning.train_pulse import PulseTrainCfg

    model, ckpt = load_pulse(args.checkpoint, device=args.device)
    cfg = config_lib.from_dict(PulseTrainCfg, ckpt["config"], where=args.checkpoint)
    teacher_path = args.teacher or cfg.teacher
    teacher = None
    if teacher_path.lower() != "none":
        teacher, _ = load_tracker(teacher_path, device=args.device)
    motions = args.motions or cfg.motions
    lib = load_motions(motions, args.device)
    env_cfg = _env_cfg(cfg.env, args)
    res = evaluate_latent_tracking(model, lib, env_cfg, cfg.task, teacher, progress=True)
    print(format_comparison(res))
    prior = evaluate_prior(
        model, env_cfg, args.prior_episodes, args.prior_seconds, lib=lib, progress=True
    )
    print(
        f"prior rollouts: {prior['episodes']} episodes of up to {prior['max_seconds']:.0f} s; "
        f"time before a fall mean {prior['mean_time_to_fall_s']:.2f} s, "
        f"max {prior['max_time_to_fall_s']:.2f} s; fall rate {prior['fall_rate']:.2f}"
    )
    for i in range(args.videos):
        path = record_prior_video(
            model,
            env_cfg,
            Path(args.video_dir) / f"prior_{i:02d}.mp4",
            seconds=args.prior_seconds,
            lib=lib,
            seed=i,
        )
        print(f"video: {path}")
    return {
        "stage": "pulse",
        "checkpoint": str(args.checkpoint),
        "teacher": None if teacher is None else str(teacher_path),
        "motions": motions,
        **res,
        "prior": prior,
    }


def _controller(args) -> dict:
    from dataclasses import replace as _replace

    from uniphys_rl.control.evaluation import (
        ControllerEvalCfg,
        evaluate_controller,
        format_tables,
    )
    from uniphys_rl.control.play import PlayCfg, load_models

    suite = ControllerEvalCfg.suite(args.suite)
    if args.num_envs is not None:
        suite = _replace(suite, num_envs=args.num_envs)
    base = PlayCfg(
        device=args.device,
        backend=args.backend or ("warp" if args.device.startswith("cuda") else "mujoco"),
        uniphys=args.checkpoint or "shipped",
        pulse=args.pulse or "shipped",
        progress=True,
    )
    models = load_models(base)
    res = evaluate_controller(suite, models, base)
    print(format_tables(res))
    return {
        "stage": "controller",
        "suite_name": args.suite,
        "checkpoint": base.uniphys,
        "pulse": base.pulse,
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
    ap.add_argument(
        "--checkpoint",
        help="the stage's checkpoint (controller: the behaviour model; default shipped)",
    )
    ap.add_argument(
        "--motions", help="motion library folder or 'demo' (default: the training motions)"
    )
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backend", help="mujoco / warp (default: warp on cuda, else mujoco)")
    ap.add_argument(
        "--num-envs", type=int, help="envs in parallel (default 64; controller: the suite's)"
    )
    ap.add_argument("--videos", type=int, default=0, help="render the K worst clips")
    ap.add_argument("--video-dir", default="runs/eval_videos")
    ap.add_argument(
        "--teacher",
        help="pulse: tracker checkpoint to compare with (default: the distilled one; none: skip)",
    )
    ap.add_argument("--prior-episodes", type=int, default=64, help="pulse: prior rollouts")
    ap.add_argument(
        "--prior-seconds", type=float, default=30.0, help="pulse: length of a prior rollout (s)"
    )
    ap.add_argument("--suite", default="paper", help="controller: paper or quick")
    ap.add_argument("--pulse", help="controller: latent model checkpoint (default: shipped)")
    args = ap.parse_args(argv)
    if args.num_envs is None and args.stage != "controller":
        args.num_envs = 64
    if args.stage not in STAGES:
        print(
            f"error: unknown stage {args.stage!r}; choose one of {', '.join(STAGES)}",
            file=sys.stderr,
        )
        return 2
    if args.stage != "controller" and not args.checkpoint:
        print(f"error: --stage {args.stage} needs --checkpoint", file=sys.stderr)
        return 2
    run = {"tracker": _tracker, "pulse": _pulse, "controller": _controller}[args.stage]
    try:
        res = run(args)
    except (
        config_lib.ConfigError,
        MotionError,
        CheckpointError,
        ValueError,
        FileNotFoundError,
    ) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
