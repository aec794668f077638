"""Training recipe of the behaviour model: Diffusion Forcing on clips of ``(z, state)`` tokens.

One optimiser step: a global batch of clips (``tokens (B, T, 398)`` normalised, a sentence
embedding per clip or none), a noise level per token uniform in ``[0, K)``, the min-SNR weighted
x0 loss of :meth:`Diffusion.loss <uniphys_rl.behavior.Diffusion.loss>`, AdamW with a linear
warm-up and a cosine decay, gradient clipping, then an EMA update of the weights. Clips without
a label, and a ``cond_drop_prob`` share of the others (classifier-free guidance), get the null
condition. On CUDA the forward runs under bf16 autocast, optionally through ``torch.compile``.

Distributed. Launched by ``torchrun`` (``WORLD_SIZE > 1``), each process takes
``batch_size / world_size`` clips of the global batch through a :class:`DistributedSampler`
and gradients are averaged by :class:`DistributedDataParallel`. The noise levels, the noise and
the condition dropout are drawn for the whole global batch from one seeded generator and each
process takes its own rows, so a run gives the same data, noise and loss curve on any number of
processes (dropout inside the network aside), and a resumed run continues bit for bit.

Checkpoints (``out_dir/last.pt``, atomic, every ``checkpoint_every`` steps and at the end) are
``"uniphys"`` checkpoints (:mod:`.checkpoint`): the EMA weights for inference plus a ``train``
part (weights, EMA, optimiser, scheduler, data position, RNG states) that ``resume`` restores.
Every ``eval.every`` steps the main process calls an evaluation hook on the EMA model
(:data:`~.eval_hooks.EvalHook`, :mod:`.eval_hooks`; by default :func:`plan_stats_hook`:
statistics of unconditional plans) and logs what it returns under ``eval/``.

Example:
    >>> cfg = config_lib.load(UniPhysTrainCfg, "recipes/uniphys.yaml", ["steps=10"])  # doctest: +SKIP
    >>> trainer = UniPhysTrainer(cfg)  # doctest: +SKIP
    >>> trainer.train(); trainer.close()  # doctest: +SKIP
"""

from __future__ import annotations

import functools
import math
import os
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from .. import config as config_lib
from ..behavior_state import Normalizer
from ..learning.checkpoint import CheckpointError, load_checkpoint
from ..learning.run_cli import log_scalars, write_summary
from .checkpoint import KIND, UniPhysBundle, save_uniphys, uniphys_compat
from .config import DiffusionCfg, UniPhysModelCfg
from .data import CLIP_KEYS, EpochSampler, check_dataset, collate_clips, dataset_name, load_dataset
from .diffusion import Diffusion
from .ema import ema_decay, load_ema_state, make_ema
from .eval_hooks import (
    EVAL_HOOKS,
    EvalHook,
    make_eval_hook,
    plan_stats_hook,
    register_eval_hook,
    resolve_eval_hook,
)
from .model import UniPhysTransformer, num_parameters

__all__ = [
    "DataCfg",
    "OptimCfg",
    "EmaCfg",
    "EvalCfg",
    "UniPhysTrainCfg",
    "UniPhysTrainer",
    "EvalHook",
    "EVAL_HOOKS",
    "register_eval_hook",
    "make_eval_hook",
    "resolve_eval_hook",
    "plan_stats_hook",
    "warmup_cosine",
    "check_dataset",
    "load_dataset",
    "collate_clips",
    "train_flops_per_token",
    "CLIP_KEYS",
]


# ----------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class DataCfg:
    """The training clips and how they are read.

    Attributes:
        root: the dataset folder.
        dataset: ``"module:attr"`` of the dataset class (or factory), called as
            ``f(root, clip_len=, stride=, split=, text_encoder=, require_text=)``; it must
            follow :class:`uniphys_rl.dataset.BehaviorClips` (``ds[i]``, ``len``, ``.schema``,
            ``.normalizer``).
        num_workers: DataLoader worker processes per training process.
    """

    root: str = "runs/behavior_data"
    dataset: str = "uniphys_rl.dataset:BehaviorClips"
    clip_len: int = 32
    stride: int = 8
    split: str = "train"
    text_encoder: str = "minilm"
    require_text: bool = False
    num_workers: int = 4
    prefetch_factor: int = 4


@dataclass(frozen=True)
class OptimCfg:
    """AdamW with a linear warm-up and a cosine decay (the paper: 1.5e-4, 10 k warm-up steps).

    Attributes:
        min_lr_ratio: the learning rate at the last step, as a fraction of ``lr``.
        max_grad_norm: clip the global gradient norm to this (``0``: no clipping).
        fused: the fused AdamW kernel on CUDA.
    """

    lr: float = 1.5e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.01
    warmup_steps: int = 10_000
    min_lr_ratio: float = 0.0
    max_grad_norm: float = 1.0
    fused: bool = True


@dataclass(frozen=True)
class EmaCfg:
    """EMA of the weights (:mod:`.ema`); the EMA model is the one evaluated and exported."""

    decay: float = 0.9999
    warmup: bool = True


@dataclass(frozen=True)
class EvalCfg:
    """Periodic evaluation of the EMA model.

    Attributes:
        every: steps between evaluations (``0``: none); also run at the end of training.
        hook: a name of :data:`EVAL_HOOKS` or ``"module:factory"``; the factory is called as
            ``factory(dataset, **options)`` and returns an :data:`EvalHook`.
        options: keyword arguments of the hook's factory (e.g. ``num_samples``).
        best_metric: a key the hook returns; the EMA model is written to ``best.pt`` (inference
            checkpoint) whenever it improves (``""``: no ``best.pt``).
        best_mode: ``"max"`` or ``"min"``.
    """

    every: int = 0
    hook: str = "plan_stats"
    options: dict = field(default_factory=dict)
    best_metric: str = ""
    best_mode: str = "max"


@dataclass(frozen=True)
class UniPhysTrainCfg:
    """A behaviour-model training run; ``recipes/uniphys*.yaml`` override parts of it.

    Attributes:
        batch_size: clips per optimiser step, all processes together (each takes
            ``batch_size / world_size``).
        steps: optimiser steps of the run (``0``: from ``epochs``).
        epochs: when > 0, the run is ``ceil(epochs * floor(clips / batch_size))`` steps.
        precision: ``"bf16"`` (autocast), ``"fp32"``, or ``"auto"`` (bf16 on CUDA, else fp32).
        compile: run the network through ``torch.compile`` (mode ``compile_mode``).
        device: ``"auto"`` (CUDA if there is one), ``"cpu"``, ``"cuda"``; under ``torchrun``
            each process takes ``cuda:LOCAL_RANK``.
        dist_backend: ``"auto"`` (NCCL on CUDA, gloo on the CPU), ``"nccl"``, ``"gloo"``.
        log_every: steps between logged scalars (the only host syncs of the loop).
        level_bins: the x0 error per noise level is logged in this many bins of levels.
        checkpoint_every: steps between writes of ``last.pt``.
        keep_every: also keep ``step_NNNNNNNN.pt`` every this many steps (``0``: never).
        time_limit_s: stop with a checkpoint after this much training (``0``: no limit).
    """

    data: DataCfg = field(default_factory=DataCfg)
    model: UniPhysModelCfg = field(default_factory=UniPhysModelCfg)
    diffusion: DiffusionCfg = field(default_factory=DiffusionCfg)
    optim: OptimCfg = field(default_factory=OptimCfg)
    ema: EmaCfg = field(default_factory=EmaCfg)
    eval: EvalCfg = field(default_factory=EvalCfg)
    batch_size: int = 1024
    steps: int = 200_000
    epochs: float = 0.0
    precision: str = "auto"
    compile: bool = False
    compile_mode: str = "default"
    device: str = "auto"
    dist_backend: str = "auto"
    dist_timeout_min: float = 60.0
    seed: int = 0
    out_dir: str = "runs/uniphys"
    log_every: int = 50
    level_bins: int = 10
    checkpoint_every: int = 2000
    keep_every: int = 0
    time_limit_s: float = 0.0

    def __post_init__(self) -> None:
        choices = {
            "precision": ("auto", "bf16", "fp32"),
            "dist_backend": ("auto", "nccl", "gloo"),
            "eval.best_mode": ("max", "min"),
        }
        for key, allowed in choices.items():
            value = self.eval.best_mode if key == "eval.best_mode" else getattr(self, key)
            if value not in allowed:
                raise config_lib.ConfigError(f"{key} must be one of {allowed}, got {value!r}")
        if (self.steps > 0) == (self.epochs > 0):
            raise config_lib.ConfigError(
                f"give exactly one of steps ({self.steps}) and epochs ({self.epochs}) > 0"
            )
        positive = ("batch_size", "log_every", "level_bins", "checkpoint_every")
        for key in positive:
            if getattr(self, key) < 1:
                raise config_lib.ConfigError(f"{key} must be >= 1, got {getattr(self, key)}")
        for key, value in (("eval.every", self.eval.every), ("keep_every", self.keep_every)):
            if value < 0:
                raise config_lib.ConfigError(f"{key} must be >= 0, got {value}")
        if self.data.num_workers < 0:
            raise config_lib.ConfigError(
                f"data.num_workers must be >= 0, got {self.data.num_workers}"
            )


# ------------------------------------------------------------------------------ lr schedule
def warmup_cosine(step: int, *, warmup: int, total: int, min_ratio: float = 0.0) -> float:
    """Learning-rate factor of optimiser step ``step`` (0-based), for ``LambdaLR``.

    Linear from ``1 / warmup`` to 1 over the first ``warmup`` steps, then a half cosine that
    would reach ``min_ratio`` at step ``total`` (one past the last step; ``min_ratio`` after it).
    """
    if step < warmup:
        return (step + 1) / warmup
    span = total - warmup
    t = 1.0 if span <= 0 else min((step - warmup) / span, 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Weight decay on the matrices only (not on biases, norms, embeddings, the null text)."""
    decay, keep = [], []
    for name, p in model.named_parameters():
        (decay if p.dim() >= 2 and not name.endswith(("pos_emb", "null_cond")) else keep).append(p)
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": keep, "weight_decay": 0.0},
    ]


def train_flops_per_token(cfg: UniPhysModelCfg, seq_len: int) -> float:
    """Forward + backward floating-point operations per token (3 x 2 x multiply-adds).

    Counts the matrix products (token MLP, self-attention projections and scores, the
    cross-attention query/output projections, the MLPs, the head); the text memory (one entry
    per clip) and element-wise work are left out.
    """
    w, f, t = cfg.width, cfg.ffn, seq_len
    per_layer = 4 * w * w + 2 * t * w + 2 * w * w + 2 * w * f  # self-attn, scores, cross, MLP
    macs = (cfg.token_dim + cfg.noise_emb_dim) * w + w * w + cfg.depth * per_layer
    macs += w * cfg.token_dim
    return 6.0 * macs


# ------------------------------------------------------------------------------ distributed
@dataclass(frozen=True)
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup(cfg: UniPhysTrainCfg) -> tuple[torch.device, _Dist]:
    """This process's device and place in the run (initialises torch.distributed under
    ``torchrun`` unless the caller already did)."""
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    want = cfg.device
    if want == "auto":
        want = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(want)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise config_lib.ConfigError(f"device = {cfg.device!r} but CUDA is not available")
        if device.index is None:
            device = torch.device("cuda", local_rank if world > 1 else torch.cuda.current_device())
        torch.cuda.set_device(device)
    owns = False
    if world > 1 and not dist.is_initialized():
        backend = cfg.dist_backend
        if backend == "auto":
            backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=timedelta(minutes=cfg.dist_timeout_min))
        owns = True
    if dist.is_initialized():
        return device, _Dist(dist.get_rank(), dist.get_world_size(), local_rank, owns)
    return device, _Dist()


# ---------------------------------------------------------------------------------- trainer
class UniPhysTrainer:
    """Builds a run from a :class:`UniPhysTrainCfg` (validating everything first) and trains.

    Args:
        cfg: the run.
        resume: a training checkpoint of this run (``last.pt``) to continue: step count,
            weights, EMA, optimiser, scheduler, data position and RNG states.
        logger: a TorchRL logger (``log_scalar(name, value, step)``), e.g.
            ``TensorboardLogger``; used on the main process only.
        dataset: the clips, instead of :func:`load_dataset` of ``cfg.data`` (tests, notebooks).
        eval_hook: an :data:`EvalHook` instead of ``cfg.eval.hook``.

    Raises:
        ConfigError: a bad setting, an unknown hook or a dataset that does not fit the network.
        CheckpointError: ``resume`` is not a training checkpoint of this network.

    Example:
        >>> trainer = UniPhysTrainer(cfg, dataset=clips)  # doctest: +SKIP
        >>> stats = trainer.train(); trainer.close()  # doctest: +SKIP
        >>> bundle = trainer.bundle()  # the EMA model, ready to sample  # doctest: +SKIP
    """

    def __init__(
        self,
        cfg: UniPhysTrainCfg,
        resume: str | Path | None = None,
        logger=None,
        dataset=None,
        eval_hook: EvalHook | None = None,
    ) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out_dir)
        if eval_hook is None and cfg.eval.every > 0:
            resolve_eval_hook(cfg.eval.hook)  # a bad name fails before anything is loaded
        ckpt = self._read_resume(resume) if resume is not None else None
        self.device, self.dist = _setup(cfg)
        dev, world = self.device, self.dist.world
        if cfg.batch_size % world:
            raise config_lib.ConfigError(
                f"batch_size {cfg.batch_size} is not a multiple of the {world} processes"
            )
        self.local_batch = cfg.batch_size // world
        self.dataset = dataset if dataset is not None else load_dataset(cfg.data)
        check_dataset(self.dataset, cfg)
        self.schema = dict(self.dataset.schema)
        if ckpt is not None:
            self._check_resume_data(ckpt, resume)
        self.steps_per_epoch = len(self.dataset) // cfg.batch_size
        self.total_steps = cfg.steps or math.ceil(cfg.epochs * self.steps_per_epoch)
        self.eval_hook = eval_hook
        if self.eval_hook is None and cfg.eval.every > 0 and self.dist.main:
            self.eval_hook = make_eval_hook(cfg.eval.hook, self.dataset, cfg.eval.options)

        torch.manual_seed(cfg.seed)  # the same initial weights in every process
        if dev.type == "cuda":
            torch.set_float32_matmul_precision("high")
        self.model = UniPhysTransformer(cfg.model).to(dev)
        self.diffusion = Diffusion(cfg.diffusion).to(dev)
        self.normalizer = Normalizer.from_state_dict(self.dataset.normalizer.state_dict()).to(dev)
        self.ema = make_ema(self.model, cfg.ema.decay, cfg.ema.warmup)
        oc = cfg.optim
        fused = oc.fused and dev.type == "cuda"
        self.optim = torch.optim.AdamW(
            _param_groups(self.model, oc.weight_decay),
            lr=oc.lr,
            betas=oc.betas,
            eps=oc.eps,
            fused=fused,
            foreach=None if fused else True,
        )
        warmup = min(oc.warmup_steps, max(self.total_steps - 1, 0))
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.optim,
            functools.partial(
                warmup_cosine, warmup=warmup, total=self.total_steps, min_ratio=oc.min_lr_ratio
            ),
        )
        net: nn.Module = self.model
        if world > 1:
            net = DistributedDataParallel(
                net, device_ids=[dev.index] if dev.type == "cuda" else None
            )
        self.net = torch.compile(net, mode=cfg.compile_mode) if cfg.compile else net
        self.bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and dev.type == "cuda")
        # noise levels, noise and condition dropout of the global batch: one stream for all
        self.noise_gen = torch.Generator(dev).manual_seed(cfg.seed + 1)
        # dropout inside the network: a stream per process
        torch.manual_seed(cfg.seed + 1_000_003 * (self.dist.rank + 1))
        if dev.type == "cuda":
            torch.cuda.manual_seed(cfg.seed + 1_000_003 * (self.dist.rank + 1))

        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.samples = 0
        self.best: float | None = None
        if ckpt is not None:
            self._restore(ckpt, resume)
        self.sampler = EpochSampler(self.dataset, world, self.dist.rank, cfg.seed)
        nw = cfg.data.num_workers
        self.loader = DataLoader(
            self.dataset,
            batch_size=self.local_batch,
            sampler=self.sampler,
            drop_last=True,
            collate_fn=collate_clips,
            num_workers=nw,
            pin_memory=dev.type == "cuda",
            persistent_workers=nw > 0,
            prefetch_factor=cfg.data.prefetch_factor if nw > 0 else None,
            generator=torch.Generator().manual_seed(cfg.seed + self.dist.rank),
        )
        self.logger = logger if self.dist.main else None
        k = cfg.diffusion.num_levels
        self._acc = torch.zeros(3, device=dev)  # loss, mse, grad norm sums
        self._acc_levels = torch.zeros(2, k, device=dev)  # per-level error sums, token counts
        self._acc_steps = 0

    # ------------------------------------------------------------------ resume
    def _read_resume(self, path: str | Path) -> dict:
        ckpt = load_checkpoint(path, KIND)
        if "train" not in ckpt:
            raise CheckpointError(
                f"{path}: an inference checkpoint (no training state); resume from a training "
                "checkpoint such as OUT/last.pt"
            )
        diffs = []
        for section, mine in (("model", self.cfg.model), ("diffusion", self.cfg.diffusion)):
            saved = ckpt.get(f"{section}_cfg", {})
            for k, v in config_lib.to_dict(mine).items():
                if saved.get(k) != v:
                    diffs.append(f"{section}.{k}: checkpoint {saved.get(k)!r}, this run {v!r}")
        if ckpt["train"].get("batch_size") != self.cfg.batch_size:
            diffs.append(
                f"batch_size: checkpoint {ckpt['train'].get('batch_size')!r}, this run "
                f"{self.cfg.batch_size} (the data position and schedule depend on it)"
            )
        if diffs:
            raise CheckpointError(f"{path}: not a checkpoint of this run: " + "; ".join(diffs))
        return ckpt

    def _check_resume_data(self, ckpt: dict, path) -> None:
        mine = uniphys_compat(self.cfg.model, self.schema)
        for k, v in mine.items():
            if ckpt["compat"].get(k) != v:
                raise CheckpointError(
                    f"{path}: trained on data with {k} = {ckpt['compat'].get(k)!r}, this "
                    f"{dataset_name(self.dataset)} has {v!r}"
                )

    def _restore(self, ckpt: dict, path) -> None:
        tr = ckpt["train"]
        self.model.load_state_dict(tr["model"])
        ema = {f"module.{k}": v for k, v in ckpt["weights"].items()}
        load_ema_state(self.ema, {**ema, "n_averaged": torch.tensor(tr["ema_n_averaged"])})
        self.optim.load_state_dict(tr["optim"])
        self.sched.load_state_dict(tr["sched"])
        self.step = int(tr["step"])
        self.epoch = int(tr["epoch"])
        self.batch_in_epoch = int(tr["batch_in_epoch"])
        self.samples = int(tr["samples"])
        self.best = tr.get("best")
        rng = tr["rng"]
        try:
            self.noise_gen.set_state(rng["noise"])
        except RuntimeError:
            warnings.warn(
                f"{path}: its noise generator state is for another device; the noise of the "
                "resumed run is reseeded",
                stacklevel=3,
            )
            self.noise_gen.manual_seed(self.cfg.seed + 1 + self.step)
        if tr.get("world_size") == self.dist.world:
            torch.set_rng_state(rng["cpu"][self.dist.rank])
            cuda = rng["cuda"][self.dist.rank]
            if cuda is not None and self.device.type == "cuda":
                torch.cuda.set_rng_state(cuda, self.device)
        else:
            warnings.warn(
                f"{path}: written by {tr.get('world_size')} processes, resumed by "
                f"{self.dist.world}; dropout draws are reseeded (data and noise are not)",
                stacklevel=3,
            )

    # ------------------------------------------------------------------ state
    def bundle(self) -> UniPhysBundle:
        """The EMA model as a :class:`UniPhysBundle` (shares the trainer's modules)."""
        return UniPhysBundle(
            model=self.ema.module,
            diffusion=self.diffusion,
            normalizer=self.normalizer,
            text_encoder=str(self.schema.get("text_encoder", "")),
            schema=self.schema,
            config=config_lib.to_dict(self.cfg),
        )

    def state_dict(self) -> dict:
        """The training checkpoint (collective under DDP: every process must call it)."""
        rng_cpu = torch.get_rng_state()
        rng_cuda = torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None
        states = [(rng_cpu, rng_cuda)]
        if self.dist.world > 1:
            states = [None] * self.dist.world
            dist.all_gather_object(states, (rng_cpu, rng_cuda))
        payload = self.bundle().payload(step=self.step, samples=self.samples)
        payload["train"] = {
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "ema_n_averaged": int(self.ema.n_averaged),  # its weights are "weights" above
            "optim": self.optim.state_dict(),
            "sched": self.sched.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "samples": self.samples,
            "batch_size": self.cfg.batch_size,
            "world_size": self.dist.world,
            "best": self.best,
            "rng": {
                "noise": self.noise_gen.get_state(),
                "cpu": [s[0] for s in states],
                "cuda": [s[1] for s in states],
            },
        }
        return payload

    def save(self, name: str = "last.pt") -> Path:
        """Write the training checkpoint ``out_dir/name`` (collective; the main process writes)."""
        state = self.state_dict()
        path = self.out / name
        if self.dist.main:
            save_uniphys(path, state)
        return path

    # ------------------------------------------------------------------ one step
    def _draw(self, b: int, t: int, d: int) -> tuple[Tensor, Tensor, Tensor]:
        """Levels ``(b, t)``, noise ``(b, t, d)`` and condition dropout ``(b,)`` of this
        process's rows of the global batch."""
        world, rank, g, dev = self.dist.world, self.dist.rank, self.noise_gen, self.device
        n = b * world
        k = self.diffusion.sample_levels((n, t), device=dev, generator=g)
        noise = self.diffusion.sample_noise((n, t, d), device=dev, generator=g)
        drop = torch.rand(n, device=dev, generator=g) < self.cfg.model.cond_drop_prob
        if world > 1:
            k, noise, drop = k[rank::world], noise[rank::world], drop[rank::world]
        return k, noise, drop

    def train_step(self, batch: Mapping[str, Tensor]) -> None:
        """One optimiser step on this process's share of a batch (:func:`collate_clips`).

        No host sync: the losses accumulate on the device until the next log.
        """
        dev = self.device
        x0 = batch["tokens"].to(dev, non_blocking=True).float()
        cond = batch["text_emb"].to(dev, non_blocking=True).float()
        has_text = batch["has_text"].to(dev, non_blocking=True).bool()
        b, t, d = x0.shape
        k, noise, drop = self._draw(b, t, d)
        net = functools.partial(self.net, drop_cond=drop | ~has_text)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.bf16):
            out = self.diffusion.loss(net, x0, cond, k=k, noise=noise)
        self.optim.zero_grad(set_to_none=True)
        out.loss.backward()
        max_norm = self.cfg.optim.max_grad_norm or float("inf")
        grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), max_norm)
        self.optim.step()
        self.sched.step()
        self.ema.update_parameters(self.model)
        self.step += 1
        self.samples += b * self.dist.world
        self._acc += torch.stack((out.loss.detach(), out.mse.detach(), grad_norm.float()))
        self._acc_levels += torch.stack((out.level_sum, out.level_count))
        self._acc_steps += 1

    # ------------------------------------------------------------------ loop
    def _gather_stats(self, elapsed: float, window_samples: int, stop: bool) -> tuple[dict, bool]:
        """Reduce the accumulated losses over processes; one host sync."""
        packed = torch.cat(
            (self._acc, self._acc_levels.flatten(), torch.tensor([float(stop)], device=self.device))
        )
        if self.dist.world > 1:
            dist.all_reduce(packed)
        vals = packed.tolist()
        n = max(self._acc_steps, 1) * self.dist.world
        k = self.cfg.diffusion.num_levels
        sums, counts = vals[3 : 3 + k], vals[3 + k : 3 + 2 * k]
        tokens = window_samples * self.schema["clip_len"]
        stats = {
            "loss": vals[0] / n,
            "mse": vals[1] / n,
            "grad_norm": vals[2] / n,
            "lr": self.sched.base_lrs[0] * self.sched.lr_lambdas[0](self.step - 1),
            "ema_decay": ema_decay(self.ema),
            "epoch": self.epoch + self.batch_in_epoch / max(self.steps_per_epoch, 1),
            "samples": float(self.samples),
            "tokens_per_s": tokens / max(elapsed, 1e-9),
            "samples_per_s": window_samples / max(elapsed, 1e-9),
        }
        bins = min(self.cfg.level_bins, k)
        for i in range(bins):
            lo, hi = i * k // bins, (i + 1) * k // bins
            c = sum(counts[lo:hi])
            name = f"mse_level/{lo:02d}" if hi - lo == 1 else f"mse_level/{lo:02d}-{hi - 1:02d}"
            stats[name] = sum(sums[lo:hi]) / c if c else float("nan")
        self._acc.zero_()
        self._acc_levels.zero_()
        self._acc_steps = 0
        if not math.isfinite(stats["loss"]):
            raise FloatingPointError(
                f"non-finite loss {stats['loss']} at step {self.step}; the last good checkpoint "
                f"is {self.out / 'last.pt'}"
            )
        return stats, vals[-1] > 0

    def evaluate(self) -> dict[str, float]:
        """Run the eval hook on the EMA model (main process; the others wait); log the results."""
        results: dict[str, float] = {}
        if self.dist.main and self.eval_hook is not None:
            devices = [self.device] if self.device.type == "cuda" else []
            with torch.random.fork_rng(devices=devices):
                raw = self.eval_hook(self.bundle(), self.step)
            results = {f"eval/{k}": float(v) for k, v in raw.items()}
            log_scalars(self.logger, results, self.step)
            self._update_best(raw)
        if self.dist.world > 1:
            dist.barrier()
        return results

    def _update_best(self, raw: Mapping[str, float]) -> None:
        key = self.cfg.eval.best_metric
        if not key:
            return
        if key not in raw:
            raise KeyError(f"eval.best_metric {key!r} is not among the hook's results {list(raw)}")
        value = float(raw[key])
        better = self.best is None or (
            value > self.best if self.cfg.eval.best_mode == "max" else value < self.best
        )
        if better and math.isfinite(value):
            self.best = value
            save_uniphys(self.out / "best.pt", self.bundle())

    def train(self, steps: int | None = None, progress: bool = True) -> dict[str, float]:
        """Train to ``total_steps`` (or ``steps`` more); returns the last logged scalars."""
        cfg = self.cfg
        end = self.total_steps if steps is None else self.step + steps
        if self.step >= end:
            return {}
        if self.dist.main:
            self.out.mkdir(parents=True, exist_ok=True)
            config_lib.save_yaml(cfg, self.out / "config.yaml")
        self.model.train()
        bar = tqdm(
            total=end,
            initial=self.step,
            desc="uniphys",
            unit="step",
            disable=not (progress and self.dist.main),
        )
        t_start = t_win = time.perf_counter()
        s_win = self.samples
        stats: dict[str, float] = {}
        done = False
        while not done:
            self.sampler.set_epoch(self.epoch, self.batch_in_epoch * self.local_batch)
            for batch in self.loader:
                self.train_step(batch)
                self.batch_in_epoch += 1
                bar.update(1)
                done = self.step >= end
                if self.step % cfg.log_every == 0 or done:
                    over = (
                        bool(cfg.time_limit_s) and time.perf_counter() - t_start > cfg.time_limit_s
                    )
                    stats, stop = self._gather_stats(
                        time.perf_counter() - t_win, self.samples - s_win, over
                    )
                    t_win, s_win = time.perf_counter(), self.samples
                    log_scalars(self.logger, stats, self.step)
                    bar.set_postfix(
                        loss=f"{stats['loss']:.4f}", tok_s=f"{stats['tokens_per_s']:,.0f}"
                    )
                    done = done or stop
                if cfg.eval.every and (self.step % cfg.eval.every == 0 or done):
                    stats.update(self.evaluate())
                if self.step % cfg.checkpoint_every == 0 or done:
                    self.save()
                if cfg.keep_every and self.step % cfg.keep_every == 0:
                    self.save(f"step_{self.step:08d}.pt")
                if done:
                    break
            else:  # the epoch ran out
                self.epoch += 1
                self.batch_in_epoch = 0
        bar.close()
        if self.dist.main:
            write_summary(self.out, self.step, stats)
        return stats

    def close(self) -> None:
        """Flush the logger; leave the process group if this trainer made it."""
        flush = getattr(getattr(self.logger, "experiment", None), "flush", None)
        if flush is not None:
            flush()
        if self.dist.owns_group and dist.is_initialized():
            dist.destroy_process_group()

    def describe(self) -> str:
        """One line: network size, data, steps, processes, device and precision."""
        return (
            f"{num_parameters(self.model) / 1e6:.1f} M parameters, {len(self.dataset):,} clips, "
            f"{self.total_steps:,} steps of {self.cfg.batch_size} clips "
            f"({self.steps_per_epoch:,} per epoch), {self.dist.world} process(es) on "
            f"{self.device}, {'bf16' if self.bf16 else 'fp32'}"
            f"{', compiled' if self.cfg.compile else ''}"
        )
