"""Evaluate a tracking policy on every clip of a motion library, as PHC reports it.

Each clip runs from its first frame to its end with deterministic actions, no random heading and
no early termination except PHC's failure rule (mean body error above 0.5 m). Per clip: success
(never above 0.5 m), global and root-relative MPJPE (mm, mean over the frames tracked),
acceleration error (mm/frame², mean over frames and bodies of ``|a_sim - a_ref|`` with second
differences of body positions), and the failure time (s) for failed clips.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..envs import EnvCfg, HumanoidEnv
from ..motion import MotionLib
from ..tasks import TrackingCfg, TrackingTask

__all__ = ["evaluate_tracking", "format_table"]


@torch.no_grad()
def evaluate_tracking(
    policy,
    lib: MotionLib,
    env_cfg: EnvCfg,
    task_cfg: TrackingCfg | None = None,
    progress: bool = False,
) -> dict:
    """Run ``policy`` (a TensorDict module writing ``"action"``) on every clip of ``lib``.

    Returns the JSON-able result: ``success_rate``, ``mpjpe_global_mm``, ``mpjpe_local_mm``,
    ``accel_error_mm``, ``num_clips`` and ``clips`` (one entry per clip).
    """
    n_env = max(1, min(env_cfg.num_envs, lib.num_motions))
    tcfg = replace(
        task_cfg or TrackingCfg(),
        random_start=False,
        random_heading=False,
        termination_distance_m=None,
    )
    env = HumanoidEnv(
        TrackingTask(lib, tcfg), replace(env_cfg, num_envs=n_env, episode_length=10**9)
    )
    dev = env.device
    clips = []
    ids_all = torch.arange(lib.num_motions, device=dev)
    for start in range(0, lib.num_motions, n_env):
        ids = ids_all[start : start + n_env]
        k = ids.numel()
        full = torch.cat((ids, ids[:1].expand(n_env - k))) if k < n_env else ids
        env.task.set_next_motions(full)
        td = env.reset()
        alive = torch.ones(n_env, dtype=torch.bool, device=dev)
        ok = torch.zeros(n_env, dtype=torch.bool, device=dev)
        fail_t = torch.full((n_env,), float("nan"), device=dev)
        sums = {key: torch.zeros(n_env, device=dev) for key in ("g", "l", "acc", "n", "n_acc")}
        hist_sim = [env.state.body_pos.clone()]
        hist_ref = [env.task.ref["body_pos"].clone()]
        steps = int(lib.lengths[full].max()) - 1
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(steps):
                td = env.step(policy(td))["next"]
                m = td["metrics"]
                a = alive.float()
                sums["g"] += a * m["mpjpe_global_mm"]
                sums["l"] += a * m["mpjpe_local_mm"]
                sums["n"] += a
                hist_sim = (hist_sim + [env.state.body_pos.clone()])[-3:]
                hist_ref = (hist_ref + [env.task.ref["body_pos"].clone()])[-3:]
                if len(hist_sim) == 3:
                    acc_s = hist_sim[2] - 2 * hist_sim[1] + hist_sim[0]
                    acc_r = hist_ref[2] - 2 * hist_ref[1] + hist_ref[0]
                    sums["acc"] += a * 1000.0 * (acc_s - acc_r).norm(dim=-1).mean(-1)
                    sums["n_acc"] += a
                failed = alive & td["terminated"][:, 0]
                fail_t = torch.where(failed, m["motion_time_s"], fail_t)
                finished = alive & m["clip_finished"] & ~failed
                ok = ok | (finished & m["tracking_success"])
                alive = alive & ~failed & ~finished
                if not alive[:k].any():
                    break
        for j in range(k):
            mid = int(ids[j])
            n = max(float(sums["n"][j]), 1.0)
            clips.append(
                {
                    "clip": lib.names[mid],
                    "frames": int(lib.lengths[mid]),
                    "success": bool(ok[j]),
                    "mpjpe_global_mm": float(sums["g"][j]) / n,
                    "mpjpe_local_mm": float(sums["l"][j]) / n,
                    "accel_error_mm": float(sums["acc"][j]) / max(float(sums["n_acc"][j]), 1.0),
                    "failure_time_s": None
                    if bool(ok[j]) or torch.isnan(fail_t[j])
                    else float(fail_t[j]),
                }
            )
        if progress:
            print(f"  {start + k}/{lib.num_motions} clips", flush=True)
    close = getattr(env.sim, "close", None)
    if close:
        close()
    n = len(clips)
    return {
        "num_clips": n,
        "success_rate": sum(c["success"] for c in clips) / n,
        "mpjpe_global_mm": sum(c["mpjpe_global_mm"] for c in clips) / n,
        "mpjpe_local_mm": sum(c["mpjpe_local_mm"] for c in clips) / n,
        "accel_error_mm": sum(c["accel_error_mm"] for c in clips) / n,
        "clips": clips,
    }


def format_table(result: dict) -> str:
    """A fixed-width table of the per-clip results and the totals."""
    lines = [f"{'clip':34s} {'ok':>3s} {'g-mpjpe':>8s} {'l-mpjpe':>8s} {'acc':>6s} {'fail s':>7s}"]
    for c in result["clips"]:
        ft = "" if c["failure_time_s"] is None else f"{c['failure_time_s']:.2f}"
        lines.append(
            f"{c['clip'][:34]:34s} {'yes' if c['success'] else 'no':>3s} {c['mpjpe_global_mm']:8.1f} "
            f"{c['mpjpe_local_mm']:8.1f} {c['accel_error_mm']:6.1f} {ft:>7s}"
        )
    lines.append(
        f"{'all (' + str(result['num_clips']) + ' clips)':34s} {100 * result['success_rate']:5.1f}% "
        f"{result['mpjpe_global_mm']:6.1f} {result['mpjpe_local_mm']:8.1f} {result['accel_error_mm']:6.1f}"
    )
    return "\n".join(lines)
