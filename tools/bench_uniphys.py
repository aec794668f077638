"""Benchmark the behaviour model's training step on synthetic tokens: tokens/s and peak memory.

    python tools/bench_uniphys.py --config {small,paper} [--batch 1024] [--steps 50] [--warmup 10]
        [--repeats 3] [--precision {auto,bf16,fp32}] [--compile] [--compile-mode MODE]
        [--seq 32] [--device auto] [--json OUT]

Times :meth:`UniPhysTrainer.train_step <uniphys_rl.behavior.train.UniPhysTrainer.train_step>`
(noise draws, forward under autocast, min-SNR loss, backward, gradient clipping, AdamW, the
scheduler and the EMA update: everything a training step does but the data loader) on batches
already on the device. ``--warmup`` steps first (compilation happens there and is timed
separately), then ``--repeats`` windows of ``--steps`` steps; the median window gives the step
time. Also reported: the model FLOP rate (:func:`train_flops_per_token`), the peak device memory,
and what the rate means for the paper's run (15 k epochs of 15.7 h of 30 fps motion cut into
32-token clips with stride 8, which took 10 GPU-days on one A100). Runs on the CPU too (tiny
``--batch`` and ``--steps``).
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from dataclasses import replace

import torch

from uniphys_rl.behavior import UniPhysModelCfg
from uniphys_rl.behavior.train import (
    DataCfg,
    EvalCfg,
    OptimCfg,
    UniPhysTrainCfg,
    UniPhysTrainer,
    train_flops_per_token,
)
from uniphys_rl.behavior_state import Normalizer
from uniphys_rl.learning.run_cli import write_json

PAPER_RUN = {
    "hours": 15.7,
    "sequences": 4875,
    "fps": 30,
    "clip_len": 32,
    "stride": 8,
    "epochs": 15_000,
    "a100_gpu_days": 10.0,
}


def paper_tokens(run: dict = PAPER_RUN) -> dict:
    """Clips per epoch and tokens of the paper's run (clips of ``clip_len + 1`` frames)."""
    frames_per_seq = run["hours"] * 3600 * run["fps"] / run["sequences"]
    clips_per_seq = math.floor((frames_per_seq - run["clip_len"] - 1) / run["stride"]) + 1
    clips = run["sequences"] * clips_per_seq
    tokens = clips * run["clip_len"] * run["epochs"]
    a100 = tokens / (run["a100_gpu_days"] * 86400)
    return {"clips_per_epoch": clips, "total_tokens": tokens, "a100_tokens_per_s": a100}


class SyntheticTokens:
    """A dataset of random normalised tokens with the schema a config needs (the bench feeds
    :meth:`train_step` directly; this only lets the trainer be built)."""

    def __init__(self, model: UniPhysModelCfg, clips: int, seq: int) -> None:
        self.schema = {
            "z_dim": model.z_dim,
            "state_dim": model.state_dim,
            "token_dim": model.token_dim,
            "text_dim": model.text_dim,
            "text_encoder": "synthetic",
            "clip_len": seq,
        }
        self.normalizer = Normalizer(torch.zeros(model.token_dim), torch.ones(model.token_dim))
        self.clips, self.seq, self.model = clips, seq, model

    def __len__(self) -> int:
        return self.clips

    def __getitem__(self, i: int) -> dict:
        g = torch.Generator().manual_seed(i)
        return {
            "tokens": torch.randn(self.seq, self.model.token_dim, generator=g),
            "text_emb": torch.randn(self.model.text_dim, generator=g),
            "has_text": torch.tensor(i % 5 != 0),
        }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench(args) -> dict:
    model = UniPhysModelCfg.paper() if args.config == "paper" else UniPhysModelCfg.small()
    model = replace(model, max_len=max(model.max_len, args.seq))
    total = args.warmup + args.steps * args.repeats
    cfg = UniPhysTrainCfg(
        data=DataCfg(text_encoder="synthetic", num_workers=0),
        model=model,
        optim=OptimCfg(warmup_steps=min(100, total)),
        eval=EvalCfg(every=0),
        batch_size=args.batch,
        steps=total,
        precision=args.precision,
        compile=args.compile,
        compile_mode=args.compile_mode,
        device=args.device,
        out_dir="/tmp/bench_uniphys",
    )
    trainer = UniPhysTrainer(cfg, dataset=SyntheticTokens(model, args.batch, args.seq))
    dev = trainer.device
    g = torch.Generator().manual_seed(0)
    batches = [
        {
            "tokens": torch.randn(args.batch, args.seq, model.token_dim, generator=g).to(dev),
            "text_emb": torch.randn(args.batch, model.text_dim, generator=g).to(dev),
            "has_text": (torch.rand(args.batch, generator=g) > 0.2).to(dev),
        }
        for _ in range(4)
    ]
    trainer.model.train()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    t0 = time.perf_counter()
    for i in range(args.warmup):
        trainer.train_step(batches[i % 4])
    _sync(dev)
    warmup_s = time.perf_counter() - t0
    windows = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        for i in range(args.steps):
            trainer.train_step(batches[i % 4])
        _sync(dev)
        windows.append((time.perf_counter() - t) / args.steps)
    loss = float(trainer._acc[0]) / max(trainer._acc_steps, 1)
    step_s = statistics.median(windows)
    tokens_per_s = args.batch * args.seq / step_s
    flops = train_flops_per_token(model, args.seq)
    paper = paper_tokens()
    out = {
        "config": args.config,
        "params": sum(p.numel() for p in trainer.model.parameters()),
        "batch": args.batch,
        "seq": args.seq,
        "precision": "bf16" if trainer.bf16 else "fp32",
        "compile": args.compile,
        "compile_mode": args.compile_mode if args.compile else None,
        "device": torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else (platform.processor() or platform.machine()),
        "torch": torch.__version__,
        "warmup_steps": args.warmup,
        "warmup_s": warmup_s,
        "window_steps": args.steps,
        "step_ms_windows": [w * 1e3 for w in windows],
        "step_ms": step_s * 1e3,
        "tokens_per_s": tokens_per_s,
        "samples_per_s": args.batch / step_s,
        "model_tflops": flops * tokens_per_s / 1e12,
        "train_flops_per_token": flops,
        "peak_mem_gib": torch.cuda.max_memory_allocated(dev) / 2**30
        if dev.type == "cuda"
        else None,
        "mean_loss": loss,
        "paper_run": {**PAPER_RUN, **paper},
        "paper_run_hours_here": paper["total_tokens"] / tokens_per_s / 3600,
        "speedup_vs_paper_a100": tokens_per_s / paper["a100_tokens_per_s"],
    }
    trainer.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", choices=("small", "paper"), default="small")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--seq", type=int, default=32)
    ap.add_argument("--steps", type=int, default=50, help="steps per timed window")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--precision", choices=("auto", "bf16", "fp32"), default="auto")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--compile-mode", default="default")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    r = bench(args)
    write_json(args.json, r)
    mem = f"{r['peak_mem_gib']:.1f} GiB" if r["peak_mem_gib"] is not None else "n/a"
    print(
        f"{r['config']} ({r['params'] / 1e6:.1f} M), batch {r['batch']} x {r['seq']}, "
        f"{r['precision']}{' compiled' if r['compile'] else ''} on {r['device']}: "
        f"{r['step_ms']:.1f} ms/step, {r['tokens_per_s']:,.0f} tokens/s, "
        f"{r['model_tflops']:.0f} TFLOP/s, peak {mem}, warm-up {r['warmup_s']:.1f} s"
    )
    print(
        f"paper run (15 k epochs of 15.7 h, {r['paper_run']['total_tokens']:.3g} tokens): "
        f"{r['paper_run_hours_here']:.1f} h here; {r['speedup_vs_paper_a100']:.2f}x the "
        f"{r['paper_run']['a100_tokens_per_s']:,.0f} tokens/s of 10 A100-days"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
