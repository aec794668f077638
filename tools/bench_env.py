"""Benchmark the tracking env against bare physics of the same model and substeps.

    python tools/bench_env.py --backend {mujoco,warp} --num-envs N [N ...] [--steps 200]
                              [--device cuda] [--threads T] [--compile] [--json OUT]

For each ``num_envs``: (a) bare physics: ``backend.step()`` with fixed PD targets; (b) the full
env step: ``env.step_and_maybe_reset`` (physics + reference query + observations + reward +
terminations + metrics + partial resets) driven by open-loop PD targets at the reference (so
episodes end and reset at a realistic rate). Reported as control steps per second
(``num_envs * steps / seconds``), plus construction (compile / graph capture) time.

``--compile``: ``EnvCfg(compile_task=True)``, the task's tensor functions through ``torch.compile``
(compiled during the first reset and steps of each ``num_envs``). ``compile_s`` in the JSON is
all compile time of a row: the backend's (``sim_compile_s``: Warp kernels) plus the task's
(``task_compile_s``: the first reset and two steps, less the same work at the measured rate; it
depends on how warm the inductor cache in ``$TORCHINDUCTOR_CACHE_DIR`` is).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from uniphys_rl.envs import EnvCfg, HumanoidEnv
from uniphys_rl.motion import MotionLib, demo_motions
from uniphys_rl.sim.backends import rest_state


def _sync(device: torch.device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_one(
    backend: str,
    n: int,
    steps: int,
    device: str,
    threads: int | None,
    lib: MotionLib,
    compile_task: bool = False,
) -> dict:
    from uniphys_rl.tasks import TrackingTask

    kw = {"num_threads": threads} if backend == "mujoco" and threads else {}
    t0 = time.perf_counter()
    cfg = EnvCfg(
        num_envs=n, backend=backend, device=device, backend_kwargs=kw, compile_task=compile_task
    )
    env = HumanoidEnv(TrackingTask(lib), cfg)
    dev = env.device
    t1 = time.perf_counter()
    td = env.reset()
    _sync(dev)
    build_s = time.perf_counter() - t0
    first_reset_s = time.perf_counter() - t1
    sim = env.sim

    # (a) bare physics from the rest pose, PD targets at rest
    sim.reset(*rest_state(n, device=dev))
    targets = torch.zeros(n, sim.nu, device=dev)
    sim.set_targets(targets)
    for _ in range(10):
        sim.step()
    _sync(dev)
    t = time.perf_counter()
    for _ in range(steps):
        sim.step()
    _sync(dev)
    bare = n * steps / (time.perf_counter() - t)

    # (b) the full env step with auto partial resets
    t = time.perf_counter()
    td = env.reset()
    _sync(dev)
    reset_s = time.perf_counter() - t

    def act(td):
        td["action"] = ((env.task.ref_next["qpos"][:, 7:] - env.pd_offset) / env.pd_scale).clamp(
            -1, 1
        )
        return td

    # with compile_task, the first reset and steps compile the task's graphs
    t = time.perf_counter()
    for _ in range(2):
        _, td = env.step_and_maybe_reset(act(td))
    _sync(dev)
    first_steps_s = time.perf_counter() - t
    for _ in range(8):
        _, td = env.step_and_maybe_reset(act(td))
    _sync(dev)
    t = time.perf_counter()
    dones = torch.zeros((), device=dev)
    for _ in range(steps):
        out, td = env.step_and_maybe_reset(act(td))
        dones += out["next", "done"].sum()
    _sync(dev)
    elapsed = time.perf_counter() - t
    full = n * steps / elapsed
    sim_compile_s = getattr(sim, "compile_s", None)
    task_compile_s = (
        max(0.0, first_reset_s - reset_s + first_steps_s - 2 * elapsed / steps)
        if compile_task
        else None
    )
    parts = [s for s in (sim_compile_s, task_compile_s) if s is not None]
    return {
        "backend": backend,
        "num_envs": n,
        "steps": steps,
        "compile_task": compile_task,
        "build_s": build_s,
        "bare_steps_per_s": bare,
        "env_steps_per_s": full,
        "env_over_bare": full / bare,
        "bare_over_env": bare / full,
        "episode_ends_per_step": float(dones) / steps,
        "nonfinite_resets": env.nonfinite_resets,
        "compile_s": sum(parts) if parts else None,
        "sim_compile_s": sim_compile_s,
        "task_compile_s": task_compile_s,
        "capture_s": getattr(sim, "capture_s", None),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--backend", default="mujoco", choices=["mujoco", "warp"])
    ap.add_argument("--num-envs", type=int, nargs="+", default=[2, 8, 64])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument(
        "--device", default=None, help="default: cpu for mujoco, cuda if available for warp"
    )
    ap.add_argument(
        "--threads", type=int, default=None, help="MuJoCo worker threads (default: all cores)"
    )
    ap.add_argument(
        "--compile",
        action="store_true",
        help="EnvCfg(compile_task=True): the task's tensor functions through torch.compile",
    )
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    device = args.device or (
        "cuda" if args.backend == "warp" and torch.cuda.is_available() else "cpu"
    )
    lib = MotionLib.from_motions(demo_motions(), device=device)
    machine = {
        "platform": platform.platform(),
        "torch": torch.__version__,
        "device": device,
        "cpu_threads": torch.get_num_threads(),
        "compile_task": args.compile,
    }
    if device.startswith("cuda"):
        machine["gpu"] = torch.cuda.get_device_name()
    rows = []
    for n in args.num_envs:
        r = bench_one(args.backend, n, args.steps, device, args.threads, lib, args.compile)
        rows.append(r)
        print(
            f"{r['backend']:6s} envs={n:6d}  bare {r['bare_steps_per_s']:12,.0f}/s  env {r['env_steps_per_s']:12,.0f}/s"
            f"  env/bare {r['env_over_bare']:.2f}  build {r['build_s']:.1f}s"
            + (f"  task compile {r['task_compile_s']:.1f}s" if args.compile else ""),
            flush=True,
        )
    res = {"machine": machine, "results": rows}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
