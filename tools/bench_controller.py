"""Benchmark the controller: plan latency and control FPS per schedule and batch, plain vs fast.

    python tools/bench_controller.py --device cuda --json runs/bench/controller.json
    python tools/bench_controller.py --device cpu --batches 1 --plans 3      # a quick CPU look

Planner (no physics): for each schedule (the text-control setting ``h = 4, H = 8, T_a = 8`` for
full-sequence / gradual / autoregressive, and the guided goal setting ``H = 28`` gradual with
Monte-Carlo guidance ``N = 5``), each batch size and each sampler path, the median time of one
plan over ``--plans`` plans after a warm-up, with classifier-free guidance on. Paths: ``plain``
(``Diffusion.sample``, every call on the whole window), ``cached`` (KV cache + truncation + one
CFG batch), ``graph`` (cached, the whole plan replayed as one CUDA graph; CUDA, no guidance).
Control FPS = ``batch * T_a / plan time`` (the planner's share of a control step); per-env FPS =
``T_a / plan time``. Each fast path's plan is compared with the plain path's from the same noise:
``max_abs_diff`` (normalised token units).

Loop (``--loop-batches``): the whole controller in the env (physics, decoder, planning) on the
text task, control steps per second summed over the batch, per schedule.

The network is the shipped default size (``--model small``: 6 x 256) or the paper's (``paper``:
12 x 768), random weights, or a checkpoint (``--model PATH``). JSON: ``device``, ``torch``,
``model``, ``planner`` (rows), ``loop`` (rows).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace

import torch

from uniphys_rl.behavior import Diffusion, UniPhysModelCfg, UniPhysTransformer, num_parameters
from uniphys_rl.behavior.schedules import make_schedule, num_calls
from uniphys_rl.behavior_state import Normalizer, WindowFrame
from uniphys_rl.control.config import GuidanceCfg, task_preset
from uniphys_rl.control.costs import GoalCost
from uniphys_rl.control.guidance import LossGuidance
from uniphys_rl.control.sampler import PlanSampler
from uniphys_rl.learning.run_cli import write_json

SETTINGS = {
    "full_sequence": ("text", "full_sequence"),
    "pyramid": ("text", "pyramid"),
    "autoregressive": ("text", "autoregressive"),
    "goal_mc5": ("goal", "pyramid"),
}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _model(spec: str, device: torch.device):
    if spec in ("small", "paper"):
        torch.manual_seed(0)
        cfg = UniPhysModelCfg.paper() if spec == "paper" else UniPhysModelCfg.small()
        cfg = replace(cfg, dropout=0.0)
        model = UniPhysTransformer(cfg).to(device).eval().requires_grad_(False)
        norm = Normalizer(torch.zeros(cfg.token_dim), torch.ones(cfg.token_dim)).to(device)
        return model, Diffusion().to(device), norm
    from uniphys_rl.behavior.checkpoint import load_uniphys

    b = load_uniphys(spec, device)
    return b.model, b.diffusion, b.normalizer


def _hook_factory(guidance, frame, goal, device):
    def make():
        return guidance.hook(frame, goal, torch.Generator(device=device).manual_seed(1))

    return make


def _time_plans(sampler, sched, hist, cond, x0, make_hook, plans: int):
    """One warm-up plan (and the capture of a graphed sampler), then ``plans`` timed ones."""
    device = hist.device

    def plan():
        hook = None if make_hook is None else make_hook()
        with torch.no_grad():
            return sampler.sample(sched, hist, cond=cond, guide=hook, x_init=x0)

    out = plan()
    _sync(device)
    times = []
    for _ in range(plans):
        t0 = time.perf_counter()
        out = plan()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return out, times


def bench_planner(args, device, model, dif, norm) -> list[dict]:
    rows = []
    text_dim = model.cfg.text_dim
    for name in args.schedules:
        task, sched_name = SETTINGS[name]
        ctrl = task_preset(task)
        sched = make_schedule(sched_name, ctrl.horizon, ctrl.sampling_steps, ctrl.uncertainty)
        guided = task == "goal"
        for batch in args.batches:
            g = torch.Generator(device=device).manual_seed(0)
            hist = torch.randn(batch, ctrl.history, model.cfg.token_dim, device=device, generator=g)
            cond = torch.randn(batch, text_dim, device=device, generator=g)
            x0 = dif.sample_noise((batch, ctrl.horizon, model.cfg.token_dim), device=device,
                                  generator=g)  # fmt: skip
            guidance = frame = goal = None
            if guided:
                guidance = LossGuidance(GoalCost(), GuidanceCfg("mc", 15.0, 5), norm, dif)
                frame = WindowFrame.identity((batch,), like=hist)
                goal = [torch.tensor([[3.0, 1.0, 0.9]], device=device).expand(batch, 3)]
            paths = ["plain", "cached"] + (
                ["graph"] if device.type == "cuda" and not guided else []
            )
            ref = None
            for path in paths:
                sampler = PlanSampler(
                    model, dif, steps=ctrl.sampling_steps,
                    stabilization_level=ctrl.stabilization_level,
                    guidance_scale=ctrl.guidance_scale, kv_cache=path != "plain",
                    cuda_graph=path == "graph",
                )  # fmt: skip

                make_hook = None
                if guided:
                    make_hook = _hook_factory(guidance, frame, goal, device)
                try:
                    out, times = _time_plans(sampler, sched, hist, cond, x0, make_hook, args.plans)
                except torch.OutOfMemoryError:
                    rows.append({"setting": name, "batch": batch, "path": path, "error": "OOM"})
                    torch.cuda.empty_cache()
                    continue
                if path == "plain":
                    ref = out
                diff = None if ref is None else float((out - ref).abs().max())
                t = statistics.median(times)
                row = {
                    "setting": name, "schedule": sched_name, "horizon": ctrl.horizon,
                    "execute": ctrl.execute, "guidance": "mc5" if guided else "none",
                    "cfg_scale": ctrl.guidance_scale, "batch": batch, "path": path,
                    "model_calls": num_calls(sched), "plan_ms": 1000 * t,
                    "control_fps": batch * ctrl.execute / t, "per_env_fps": ctrl.execute / t,
                    "max_abs_diff": diff,
                }  # fmt: skip
                rows.append(row)
                print(
                    f"{name:<15} B={batch:<5} {path:<7} plan {1000 * t:8.2f} ms  "
                    f"control {row['control_fps']:10.1f} FPS  per env {row['per_env_fps']:8.1f}  "
                    f"diff {diff if diff is not None else '-'}",
                    flush=True,
                )
    return rows


def bench_loop(args, device) -> list[dict]:
    """The whole controller in the env on the text task (random weights of ``--model``)."""
    from uniphys_rl.behavior.text import make_text_encoder
    from uniphys_rl.control.play import Models, PlayCfg
    from uniphys_rl.control.play import build_play as _build
    from uniphys_rl.control.rollout import run_episodes
    from uniphys_rl.learning.pulse import PulseModel, PulseModelCfg

    model, dif, norm = _model(args.model, device)
    pulse = PulseModel(PulseModelCfg()).to(device)
    models = Models(model, dif, norm, make_text_encoder("hash", dim=model.cfg.text_dim), pulse)
    rows = []
    for name in ("full_sequence", "pyramid", "autoregressive"):
        for batch in args.loop_batches:
            base = PlayCfg(task="text", num_envs=batch, episodes=batch, device=str(device),
                           backend=args.backend)  # fmt: skip
            sec = replace(base.text, episode_steps=10**6,
                          controller=replace(base.text.controller, schedule=name))  # fmt: skip
            play = _build(replace(base, text=sec), models)
            res = run_episodes(play.env, play.policy, play.actor, batch, play.spec.metrics,
                               max_steps=args.loop_steps)  # fmt: skip
            row = {"schedule": name, "batch": batch, "backend": args.backend,
                   "steps": res.env_steps, "fps": res.fps, "per_env_fps": res.fps / batch}  # fmt: skip
            rows.append(row)
            print(
                f"loop {name:<15} B={batch:<5} {res.fps:10.1f} FPS ({res.fps / batch:.1f} per env)"
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--model", default="small", help="small, paper or a checkpoint path")
    ap.add_argument("--batches", default="1,64,1024")
    ap.add_argument("--schedules", default=",".join(SETTINGS))
    ap.add_argument("--plans", type=int, default=10, help="timed plans per row")
    ap.add_argument("--loop-batches", default="", help="e.g. 1,64 (empty: no loop benchmark)")
    ap.add_argument("--loop-steps", type=int, default=96)
    ap.add_argument("--backend", default="mujoco", help="loop physics: mujoco or warp")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    args.batches = [int(b) for b in args.batches.split(",") if b]
    args.loop_batches = [int(b) for b in args.loop_batches.split(",") if b]
    args.schedules = [s for s in args.schedules.split(",") if s]
    bad = [s for s in args.schedules if s not in SETTINGS]
    if bad:
        print(f"error: unknown setting {bad[0]!r}; known: {', '.join(SETTINGS)}", file=sys.stderr)
        return 2
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False  # equal outputs; the comparison is fp32
    model, dif, norm = _model(args.model, device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"device {name}, torch {torch.__version__}, model {num_parameters(model):,} parameters")
    res = {
        "device": name,
        "torch": torch.__version__,
        "model": {
            "spec": args.model,
            "parameters": num_parameters(model),
            "width": model.cfg.width,
            "depth": model.cfg.depth,
        },  # fmt: skip
        "planner": bench_planner(args, device, model, dif, norm),
        "loop": bench_loop(args, device) if args.loop_batches else [],
    }
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
