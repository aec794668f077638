"""Bare-physics throughput of a physics backend: control steps per second for a sweep of num_envs.

    python tools/bench_physics.py --backend mujoco --num-envs 1 2 8 64 --threads 1 2 --json out.json
    python tools/bench_physics.py --backend warp --device cuda --num-envs 1024 8192 32768

One control step = ``set_targets`` + ``step`` (``substeps`` physics steps) for every env; the
state reads are not included. The humanoid starts at the rest pose on the floor and gets new PD
targets every step (rest pose + N(0, 0.05 rad), pre-generated), so the contact solver works as
it does while tracking a slow motion. Reported per configuration:

* ``control_steps_per_s`` = ``num_envs * steps / wall_s`` (median of ``--repeats`` windows; the
  best window too: on a shared machine other load only slows a window down) (the number the issue's targets use),
  ``physics_steps_per_s`` (times ``substeps``) and the real-time factor;
* ``setup_s`` (construction), and for ``warp`` ``compile_s`` (first uncaptured step and reset:
  kernel compile or cache load) and ``capture_s`` (CUDA graph capture);
* ``nonfinite``: envs that diverged during the run (should be 0).

``--rollout`` (mujoco only) also times ``mujoco.rollout`` stepping the same envs one control step
per call (C++ threads, no state reads), as a reference for the thread pool's overhead.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from uniphys_rl.character import HumanoidCfg
from uniphys_rl.sim import make_backend, rest_state


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def machine_info(device: str) -> dict:
    info = {
        "platform": platform.platform(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "device": device,
    }
    import mujoco

    info["mujoco"] = mujoco.__version__
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def _targets(n: int, steps: int, device) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return (0.05 * torch.randn(steps, n, 69, generator=g)).to(device)


def bench_backend(
    backend: str, n: int, steps: int, warmup: int, device: str, repeats: int = 1, **kw
) -> dict:
    cfg = HumanoidCfg()
    t0 = time.perf_counter()
    sim = make_backend(backend, n, cfg, device=device, **kw)
    setup_s = time.perf_counter() - t0
    sync = torch.cuda.synchronize if sim.device.type == "cuda" else (lambda: None)
    sim.reset(*rest_state(n, 0.94, device=sim.device))
    targets = _targets(n, warmup + steps, sim.device)
    for k in range(warmup):
        sim.set_targets(targets[k])
        sim.step()
    walls = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        for k in range(warmup, warmup + steps):
            sim.set_targets(targets[k])
            sim.step()
        sync()
        walls.append(time.perf_counter() - t0)
    wall = statistics.median(walls)
    res = {
        "num_envs": n,
        "steps": steps,
        "wall_s": wall,
        "control_steps_per_s": n * steps / wall,
        "physics_steps_per_s": n * steps * sim.substeps / wall,
        "realtime_factor": n * steps * sim.control_dt / wall,
        "control_steps_per_s_best": n * steps / min(walls),
        "control_steps_per_s_all": [round(n * steps / w, 1) for w in walls],
        "loadavg_1min_after": os.getloadavg()[0],
        "setup_s": setup_s,
        "nonfinite": int(sim.nonfinite().sum().item()),
    }
    if backend == "mujoco":
        res["num_threads"] = sim.num_threads
        sim.close()
    else:
        res.update(compile_s=sim.compile_s, capture_s=sim.capture_s, use_graph=sim.use_graph)
    return res


def bench_rollout(n: int, threads: int, steps: int, warmup: int, repeats: int = 1) -> dict:
    """``mujoco.rollout`` stepping ``n`` envs one control step per call (a reference)."""
    import mujoco
    from mujoco import rollout

    sim = make_backend("mujoco", n, num_threads=1)
    sim.reset(*rest_state(n, 0.94))
    m, sub = sim.mj_model, sim.substeps
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.stack([_get_state(m, d, spec) for d in sim.datas])
    ctrl = _targets(n, warmup + steps, "cpu").double().numpy()
    datas = [mujoco.MjData(m) for _ in range(max(threads, 1))]
    runner = rollout.Rollout(nthread=threads if threads > 1 else 0)
    warm = np.zeros((n, m.nv))

    def run(ks) -> None:
        nonlocal state
        for k in ks:
            control = np.repeat(ctrl[k][:, None, :], sub, axis=1)
            out, _ = runner.rollout(m, datas, state, control, nstep=sub, initial_warmstart=warm)
            state = out[:, -1]

    walls = []
    try:
        run(range(warmup))
        for _ in range(repeats):
            t0 = time.perf_counter()
            run(range(warmup, warmup + steps))
            walls.append(time.perf_counter() - t0)
    finally:
        runner.close()
    sim.close()
    wall = statistics.median(walls)
    return {
        "num_envs": n,
        "num_threads": threads,
        "steps": steps,
        "wall_s": wall,
        "control_steps_per_s": n * steps / wall,
        "control_steps_per_s_best": n * steps / min(walls),
        "control_steps_per_s_all": [round(n * steps / w, 1) for w in walls],
        "note": "mujoco.rollout, state in and out each control step, warm start reset",
    }


def _get_state(m, d, spec):
    import mujoco

    s = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s, spec)
    return s


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--backend", choices=("mujoco", "warp"), default="mujoco")
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 2, 8, 64])
    ap.add_argument(
        "--threads", type=int, nargs="+", default=[0], help="mujoco threads (0 = cpu count)"
    )
    ap.add_argument("--device", default=None, help="default: cpu (mujoco), cuda if any (warp)")
    ap.add_argument("--steps", type=int, default=100, help="timed control steps")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3, help="timed windows; the median is reported")
    ap.add_argument("--min-env-steps", type=int, default=0, help="raise steps to reach this")
    ap.add_argument("--rollout", action="store_true", help="also time mujoco.rollout")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)

    device = args.device or (
        "cuda" if args.backend == "warp" and torch.cuda.is_available() else "cpu"
    )
    if args.backend == "warp":
        import warp as wp

        wp.config.quiet = True
    out = {
        "tool": "bench_physics",
        "backend": args.backend,
        "machine": machine_info(device),
        "substeps": HumanoidCfg().substeps,
        "results": [],
    }
    for n in args.num_envs:
        steps = max(args.steps, -(-args.min_env_steps // n))
        if args.backend == "mujoco":
            for t in args.threads:
                r = bench_backend(
                    "mujoco", n, steps, args.warmup, device, args.repeats, num_threads=t or None
                )
                out["results"].append(r)
                print(json.dumps(r), flush=True)
                if args.rollout:
                    rr = bench_rollout(n, r["num_threads"], steps, args.warmup, args.repeats)
                    out.setdefault("rollout", []).append(rr)
                    print(json.dumps(rr), flush=True)
        else:
            r = bench_backend("warp", n, steps, args.warmup, device, args.repeats)
            out["results"].append(r)
            print(json.dumps(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
