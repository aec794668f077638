"""How long open-loop PD tracking of the reference stays within the termination band.

    python tools/probe_reference_pd.py LIB [--clips cmu/16_12 cmu/09_01 ...] [--physics-hz 120]
        [--armature-per-kp 2e-4] [--armature 0.02] [--steps 60] [--json OUT]

Every clip starts from its first frame (reference state), and each control step the PD targets
are set to the reference's next hinge angles — no policy. Reported per clip: the first step at
which a non-foot body is farther than 0.25 m from its reference (the tracker's termination rule),
or -1 if it never is within ``--steps``. It tells whether the body and the physics settings
could follow a clip without balance feedback (they cannot for walks and runs: that is what the
tracker learns).
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from uniphys_rl.character import HumanoidCfg
from uniphys_rl.envs import EnvCfg, HumanoidEnv
from uniphys_rl.motion import MotionLib
from uniphys_rl.tasks import TrackingCfg, TrackingTask
from uniphys_rl.tasks.rewards import body_pos_error

DEFAULT_CLIPS = ["cmu/16_12", "cmu/09_01", "cmu/08_04", "motions/humanoid3d_walk", "cmu/16_47"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("lib", help="motion library folder")
    ap.add_argument("--clips", nargs="+", default=DEFAULT_CLIPS)
    ap.add_argument("--physics-hz", type=float, default=120.0)
    ap.add_argument("--armature-per-kp", type=float, default=2e-4)
    ap.add_argument("--armature", type=float, default=0.02)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--band-m", type=float, default=0.25)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    lib = MotionLib.load(args.lib)
    missing = [c for c in args.clips if c not in lib.names]
    if missing:
        print(f"error: {args.lib} has no clip {', '.join(missing)}", file=sys.stderr)
        return 2
    humanoid = HumanoidCfg(
        physics_hz=args.physics_hz, armature_per_kp=args.armature_per_kp, armature=args.armature
    )
    tcfg = TrackingCfg(
        random_start=False, random_heading=False, termination_distance_m=None,
        success_threshold_m=1e9,
    )  # fmt: skip
    task = TrackingTask(lib, tcfg)
    env = HumanoidEnv(task, EnvCfg(num_envs=len(args.clips), humanoid=humanoid))
    task.set_next_motions(torch.tensor([lib.index(c) for c in args.clips]))
    td = env.reset()
    first = torch.full((len(args.clips),), -1)
    for t in range(args.steps):
        td["action"] = ((task.ref_next["qpos"][:, 7:] - env.pd_offset) / env.pd_scale).clamp(-1, 1)
        td = env.step(td)["next"]
        err = body_pos_error(env.state.body_pos, task.ref["body_pos"])[:, task.non_foot_ids]
        out = err.max(-1).values > args.band_m
        first = torch.where((first < 0) & out, torch.full_like(first, t), first)
    res = {
        "lib": args.lib,
        "physics_hz": args.physics_hz,
        "armature_per_kp": args.armature_per_kp,
        "armature": args.armature,
        "band_m": args.band_m,
        "first_step_out_of_band": dict(zip(args.clips, first.tolist(), strict=True)),
        "nonfinite_resets": env.nonfinite_resets,
    }
    for clip, s in res["first_step_out_of_band"].items():
        print(f"{clip:32s} {s if s >= 0 else 'never'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
