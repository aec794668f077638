"""Benchmark dataset collection: frames per second with 1, 2, ... worker processes.

    python tools/bench_collect.py [--workers 1 2] [--num-envs 4] [--copies 2] [--seconds 6]
        [--model paper|small] [--collector sync] [--device cpu] [--backend mujoco]
        [--json benchmarks/collect_cpu.json] [--keep DIR]

The workload is fixed: the demo clips (``--copies`` variants of each, ``--seconds`` long), every
one tracked to its end (the failure rule is off: an untrained latent model of the paper's size,
``--model paper``, costs what a trained one does but would fall). Each worker count runs the
whole collection (``collectors.collect``: TorchRL collectors, assembly, shards, manifest) into a
temporary folder. Reported per worker count: recorded frames, wall time, the start-up (until the
first batch), frames/s while collecting, the CPU time of this process and of the worker processes
(whole run, start-up included) and frames per CPU second; then the speed-up of each count over the
first. On a machine shared with other work the frames/s ratio reflects the CPU the workers got;
frames per CPU second does not depend on it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import torch

from collectors.config import CollectCfg
from collectors.run import collect
from uniphys_rl import config as config_lib
from uniphys_rl.envs import EnvCfg
from uniphys_rl.learning.checkpoint import save_checkpoint
from uniphys_rl.learning.pulse import PulseModel, PulseModelCfg
from uniphys_rl.motion import DEMO_CLIPS, MotionLib, demo_motion

_WHO = (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)  # worker processes, once joined


def _library(path: Path, copies: int, seconds: float) -> Path:
    motions = []
    for seed in range(copies):
        for name in DEMO_CLIPS:
            m = demo_motion(name, seconds=seconds, seed=seed)
            m.name = f"{name}#{seed}"
            motions.append(m)
    return MotionLib.write(motions, path)


def _checkpoint(path: Path, model: str) -> Path:
    cfg = PulseModelCfg() if model == "paper" else PulseModelCfg.small()
    m = PulseModel(cfg)
    return save_checkpoint(
        path,
        {
            "kind": "pulse",
            "compat": m.compat,
            "config": {},
            "model_cfg": config_lib.to_dict(cfg),
            "model": m.state_dict(),
        },
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--num-envs", type=int, default=4, help="envs per worker")
    ap.add_argument("--copies", type=int, default=2, help="variants of each demo clip")
    ap.add_argument("--seconds", type=float, default=6.0, help="length of each clip")
    ap.add_argument("--model", choices=("paper", "small"), default="paper")
    ap.add_argument("--collector", default="sync")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backend", default="mujoco")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--keep", help="keep the collected datasets in this folder (out_w{N})")
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_collect_") as tmp:
        tmp = Path(tmp)
        lib = _library(tmp / "lib", args.copies, args.seconds)
        ckpt = _checkpoint(tmp / "pulse.pt", args.model)
        for w in args.workers:
            cfg = CollectCfg(
                motions=str(lib),
                checkpoint=str(ckpt),
                out_dir=str(Path(args.keep or tmp) / f"out_w{w}"),
                workers=w,
                num_envs=args.num_envs,
                collector=args.collector,
                success_threshold_m=1e9,  # every clip to its end: the same work for every run
                env=EnvCfg(backend=args.backend, device=args.device),
            )
            load0 = os.getloadavg()[0]
            cpu0 = [resource.getrusage(who) for who in _WHO]
            t = time.perf_counter()
            res = collect(cfg, progress=False)
            wall = time.perf_counter() - t
            cpu1 = [resource.getrusage(who) for who in _WHO]
            main_cpu, child_cpu = (
                (b.ru_utime - a.ru_utime) + (b.ru_stime - a.ru_stime)
                for a, b in zip(cpu0, cpu1, strict=True)
            )
            row = {
                "workers": w,
                "num_envs_per_worker": args.num_envs,
                "frames": res.frames,
                "wall_s": round(wall, 2),
                "startup_s": round(wall - res.collecting_s, 2),
                "collecting_s": round(res.collecting_s, 2),
                "frames_per_s": round(res.frames_per_s, 1),
                "main_process_cpu_s": round(main_cpu, 2),
                "worker_processes_cpu_s": round(child_cpu, 2),
                "frames_per_cpu_s": round(res.frames / max(main_cpu + child_cpu, 1e-9), 1),
                "load_avg_1min_before": round(load0, 2),
            }
            results.append(row)
            print(
                f"workers {w}: {res.frames} frames, wall {wall:.1f} s (start-up "
                f"{row['startup_s']:.1f} s), {res.frames_per_s:,.1f} frames/s collecting, "
                f"CPU: this process {main_cpu:.1f} s, workers {child_cpu:.1f} s",
                flush=True,
            )
    base = results[0]
    for r in results:
        r["speedup_vs_first"] = round(r["frames_per_s"] / base["frames_per_s"], 3)
        r["wall_speedup_vs_first"] = round(base["wall_s"] / r["wall_s"], 3)
    out = {
        "benchmark": "dataset collection (collectors.collect), fixed workload",
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "load_avg_1min_after": round(os.getloadavg()[0], 2),
        },
        "settings": {
            "clips": args.copies * len(DEMO_CLIPS),
            "seconds_per_clip": args.seconds,
            "model": args.model,
            "collector": args.collector,
            "backend": args.backend,
            "device": args.device,
            "threads_per_worker": 1,
        },
        "results": results,
    }
    for r in results[1:]:
        print(
            f"workers {r['workers']} vs {base['workers']}: {r['speedup_vs_first']:.2f}x frames/s, "
            f"{r['wall_speedup_vs_first']:.2f}x wall"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
