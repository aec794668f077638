"""Benchmark forward kinematics, motion-library sampling, import speed and library memory.

    python tools/bench_motion.py [--queries 4096] [--bvh ../shared/data/cmu] [--amass-scale-frames 4500000]
                                 [--device cpu] [--json out.json]

Measures (median of repeats, after warm-up):
  * FK (positions + rotations) and velocity FK throughput for a batch of ``--queries`` poses;
  * ``MotionLib.get_state`` throughput (interpolation + FK + velocity FK) for ``--queries``;
  * import time per minute of motion for the BVH folder and for the demo generator;
  * bytes per frame of the device-resident sampling state, and for an AMASS-scale library
    (``--amass-scale-frames`` synthetic frames, memory-mapped): load time and resident memory.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from uniphys_rl.kinematics import forward_kinematics, local_rot_from_dof, velocity_kinematics
from uniphys_rl.learning.run_cli import write_json
from uniphys_rl.motion import FRAME_KEYS, MotionLib, demo_motions, prepare
from uniphys_rl.motion.library import write_index


def _time(fn, repeats=20, warmup=3, sync=None):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        if sync:
            sync()
        t = time.perf_counter()
        fn()
        if sync:
            sync()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def bench_fk(n, device):
    g = torch.Generator().manual_seed(0)
    root_pos = torch.randn(n, 3, generator=g).to(device)
    root_rot = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1).to(device)
    dof = torch.randn(n, 69, generator=g).to(device)
    dof_vel = torch.randn(n, 69, generator=g).to(device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else None

    def fk():
        return forward_kinematics(root_pos, local_rot_from_dof(root_rot, dof))

    bp, br = fk()

    def vfk():
        return velocity_kinematics(bp, br, dof, root_pos, root_pos, dof_vel)

    t_fk = _time(fk, sync=sync)
    t_vfk = _time(vfk, sync=sync)
    return {
        "queries": n,
        "fk_s": t_fk,
        "fk_queries_per_s": n / t_fk,
        "vel_fk_s": t_vfk,
        "vel_fk_queries_per_s": n / t_vfk,
    }


def bench_sampling(lib, n):
    g = torch.Generator(device=lib.device).manual_seed(0)
    ids = lib.sample_motions(n, generator=g)
    times = lib.sample_times(ids, generator=g)
    sync = torch.cuda.synchronize if lib.device.type == "cuda" else None
    t = _time(lambda: lib.get_state(ids, times), sync=sync)
    return {"queries": n, "get_state_s": t, "get_state_queries_per_s": n / t}


def bench_import_bvh(folder):
    from uniphys_rl.motion.importers import find_motion_files, load_motion

    files, _ = find_motion_files([folder])
    t = time.perf_counter()
    minutes = 0.0
    for f in files:
        m = prepare(load_motion(f))
        minutes += m.duration_s / 60
    dt = time.perf_counter() - t
    return {
        "files": len(files),
        "minutes": minutes,
        "seconds": dt,
        "s_per_minute_of_motion": dt / minutes,
    }


def bench_import_demo():
    t = time.perf_counter()
    ms = [prepare(m) for m in demo_motions()]
    dt = time.perf_counter() - t
    minutes = sum(m.duration_s for m in ms) / 60
    return {
        "clips": len(ms),
        "minutes": minutes,
        "seconds": dt,
        "s_per_minute_of_motion": dt / minutes,
    }


def bench_amass_scale(num_frames, device, n_queries):
    """A synthetic library of ``num_frames`` frames (demo frames tiled), written memory-mapped."""
    base = MotionLib.from_motions(demo_motions())
    clip_len = int(base.lengths[0])
    src = base.clip_frames(0)
    n_clips = num_frames // clip_len
    num_frames = n_clips * clip_len
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big"
        frames = TensorDict(
            {k: torch.zeros(1, w).expand(num_frames, w) for k, w in FRAME_KEYS.items()},
            batch_size=[num_frames],
        )
        t = time.perf_counter()
        path.mkdir()
        mm = frames.memmap_like(path / "frames")
        chunk = 200_000 // clip_len * clip_len
        tile = {k: v.repeat(chunk // clip_len, 1) for k, v in src.items()}
        for s in range(0, num_frames, chunk):
            e = min(s + chunk, num_frames)
            mm[s:e] = TensorDict({k: v[: e - s] for k, v in tile.items()}, batch_size=[e - s])
        clips = [
            {
                "name": f"c{i}",
                "start": i * clip_len,
                "num_frames": clip_len,
                "source": "synthetic",
                "labels": [],
                "meta": {},
            }
            for i in range(n_clips)
        ]
        write_index(path, clips, 30.0, base.skeleton, num_frames)
        t_write = time.perf_counter() - t
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        lib = MotionLib.load(path, device=device)
        t_load = time.perf_counter() - t
        out = {
            "frames": num_frames,
            "hours_at_30fps": num_frames / 30 / 3600,
            "clips": n_clips,
            "write_s": t_write,
            "load_s": t_load,
            "device_bytes": lib.device_bytes(),
            "device_gib": lib.device_bytes() / 2**30,
            "bytes_per_frame": lib.device_bytes() / num_frames,
            "max_rss_before_load_mib": rss0 / 1024,
        }
        out.update(bench_sampling(lib, n_queries))
        out["max_rss_after_queries_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return out


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--bvh", default=str(Path(__file__).resolve().parents[1].parent / "shared/data/cmu")
    )
    ap.add_argument("--amass-scale-frames", type=int, default=4_500_000, help="0 to skip")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    res = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "device": args.device,
        }
    }
    res["fk"] = bench_fk(args.queries, args.device)
    lib = MotionLib.from_motions(demo_motions(), device=args.device)
    res["sampling_demo_lib"] = bench_sampling(lib, args.queries)
    res["bytes_per_frame"] = lib.device_bytes() / lib.num_frames
    res["import_demo"] = bench_import_demo()
    if Path(args.bvh).is_dir():
        res["import_bvh"] = bench_import_bvh(args.bvh)
    if args.amass_scale_frames:
        res["amass_scale"] = bench_amass_scale(args.amass_scale_frames, args.device, args.queries)
    print(json.dumps(res, indent=1))
    write_json(args.json, res)


if __name__ == "__main__":
    main()
