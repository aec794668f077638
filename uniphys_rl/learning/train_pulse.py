"""Distil the tracker into the PULSE latent action space by online distillation (DAgger-like).

One iteration: TorchRL's :class:`~torchrl.collectors.Collector` steps all envs ``horizon`` times
with one policy that runs the frozen teacher (its deterministic action, written to
``"teacher_action"``) and the student (encoder, a sample of q or its mean, decoder, written to
``"action"``): the env executes the *student's* action, the teacher labels every visited state.
Then ``epochs`` passes over the batch, split along the env dim into ``num_minibatches`` so that
each minibatch keeps whole sequences, minimise::

    mean((a_student - a_teacher)^2)                     # action error, mean over dims
    + beta * mean(KL(q(z | s, g) || p(z | s)))          # per latent dim, beta 0.01 -> 0.001
    + ar1_coef * mean((mu_t - rho * mu_{t-1})^2)        # encoder means, same episode only

(each term a mean over its elements; the AR(1) pairs that straddle a reset are masked out).
``beta`` falls linearly from ``kl_beta_start`` to ``kl_beta_end`` over ``kl_anneal_iterations``
(0: the whole run). The run state (model, optimiser, config, counters) is written atomically
every ``checkpoint_every`` iterations; ``resume`` continues it, curves included.

Everything stays on ``env.device``; the only host sync of an iteration is the one that reads its
logged scalars.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from tqdm import tqdm

from .. import config as config_lib
from ..envs import EnvCfg, HumanoidEnv
from ..tasks import TrackingCfg, TrackingTask
from .checkpoint import CheckpointError, load_checkpoint, restore_run, save_checkpoint
from .ppo_tracker import load_motions, load_tracker
from .pulse import PulseModel, PulseModelCfg, ar1_smoothness, gaussian_kl, pulse_compat
from .run_cli import append_metrics, log_scalars, write_summary
from .tracker import TrackerModel

__all__ = ["PulseLossCfg", "PulseTrainCfg", "PulseTrainer", "teacher_module"]


@dataclass(frozen=True)
class PulseLossCfg:
    """Loss weights (``docs/DESIGN.md`` section 4)."""

    kl_beta_start: float = 0.01
    kl_beta_end: float = 0.001
    kl_anneal_iterations: int = 0
    ar1_coef: float = 0.005
    ar1_rho: float = 0.99


@dataclass(frozen=True)
class PulseTrainCfg:
    """Everything a distillation run needs; ``recipes/pulse.yaml`` overrides some of it.

    Attributes:
        teacher: the tracker checkpoint to distil.
        act_with: ``"sample"`` (a draw from q) or ``"mean"``: the latent the student acts with
            while collecting; the loss always decodes a reparameterised sample.
        obs_norm: ``"teacher"`` (copy the teacher's statistics once, keep them fixed) or
            ``"running"`` (fold every collected batch into the student's own normalisers).
    """

    teacher: str = "runs/tracker/last.pt"
    motions: str = "demo"
    env: EnvCfg = field(default_factory=EnvCfg)
    task: TrackingCfg = field(default_factory=TrackingCfg)
    model: PulseModelCfg = field(default_factory=PulseModelCfg)
    loss: PulseLossCfg = field(default_factory=PulseLossCfg)
    horizon: int = 32
    epochs: int = 2
    num_minibatches: int = 4
    lr: float = 5e-4
    max_grad_norm: float = 50.0
    act_with: str = "sample"
    obs_norm: str = "teacher"
    iterations: int = 2000
    seed: int = 0
    out_dir: str = "runs/pulse"
    checkpoint_every: int = 50
    log_every: int = 1
    time_limit_s: float = 0.0  # stop (with a checkpoint) after this long; 0 = no limit


class _TeacherMean(nn.Module):
    def __init__(self, teacher: TrackerModel):
        super().__init__()
        self.teacher = teacher

    def forward(self, *obs: torch.Tensor) -> torch.Tensor:
        return self.teacher.actor_net(*obs)[0]


def teacher_module(teacher: TrackerModel, out_key: str = "teacher_action") -> TensorDictModule:
    """The tracker's deterministic action ``("proprio", "goal"[, "ref_dof"]) -> out_key (N, 69)``."""
    return TensorDictModule(
        _TeacherMean(teacher), in_keys=teacher.actor_in_keys, out_keys=[out_key]
    )


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise config_lib.ConfigError(f"{name} must be one of {choices}, got {value!r}")


class PulseTrainer:
    """Builds everything from a :class:`PulseTrainCfg` (validating inputs first) and trains.

    Args:
        cfg: the run.
        resume: a ``"pulse"`` checkpoint of this run to continue.
        logger: a TorchRL logger (``log_scalar``), e.g. ``TensorboardLogger``.
        teacher: a tracker to distil instead of loading ``cfg.teacher`` (tests, notebooks).

    Example:
        >>> trainer = PulseTrainer(cfg)  # doctest: +SKIP
        >>> trainer.train(); trainer.close()  # doctest: +SKIP
    """

    def __init__(
        self,
        cfg: PulseTrainCfg,
        resume: str | Path | None = None,
        logger=None,
        teacher: TrackerModel | None = None,
    ):
        _check_choice("act_with", cfg.act_with, ("sample", "mean"))
        _check_choice("obs_norm", cfg.obs_norm, ("teacher", "running"))
        self.cfg = cfg
        self.out = Path(cfg.out_dir)
        torch.manual_seed(cfg.seed)
        ckpt = load_checkpoint(resume, "pulse", pulse_compat(cfg.model)) if resume else None
        if teacher is None:
            teacher, tckpt = load_tracker(cfg.teacher, device=cfg.env.device)
            self._check_teacher_env(tckpt["config"], cfg.teacher)
        self.lib = load_motions(cfg.motions, cfg.env.device)
        self.env = HumanoidEnv(TrackingTask(self.lib, cfg.task), cfg.env)
        self.env.set_seed(cfg.seed)
        dev = self.device = self.env.device
        m = cfg.model
        have = (teacher.cfg.proprio_dim, teacher.cfg.goal_dim, teacher.cfg.action_dim)
        if have != (m.proprio_dim, m.goal_dim, m.action_dim):
            raise CheckpointError(
                f"the teacher has (proprio, goal, action) dims {have}, the latent model "
                f"{(m.proprio_dim, m.goal_dim, m.action_dim)}"
            )
        self.teacher = teacher.to(dev).eval().requires_grad_(False)
        self.model = PulseModel(m, skeleton_name=self.env.skeleton.name).to(dev)
        if cfg.obs_norm == "teacher":
            self.model.copy_obs_stats_from(self.teacher)
        self.optim = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.iteration = 0
        self.frames = 0
        if ckpt is not None:
            self._restore(ckpt)
        self.policy = TensorDictSequential(teacher_module(self.teacher), self.model.latent_policy())
        self.frames_per_batch = cfg.env.num_envs * cfg.horizon
        self.collector = Collector(
            self.env,
            self.policy,
            frames_per_batch=self.frames_per_batch,
            total_frames=-1,
            device=dev,
            reset_at_each_iter=False,
            exploration_type=ExplorationType.RANDOM
            if cfg.act_with == "sample"
            else ExplorationType.DETERMINISTIC,
            no_cuda_sync=True,  # env, policy and storage share one device
            auto_register_policy_transforms=False,
        )
        self.logger = logger

    def _check_teacher_env(self, teacher_cfg: dict, where: str) -> None:
        env = teacher_cfg.get("env", {})
        mine = config_lib.to_dict(self.cfg.env)
        for k in ("humanoid", "knee_scale"):
            if k in env and env[k] != mine[k]:
                raise CheckpointError(
                    f"{where}: the teacher was trained with env.{k} = {env[k]!r}, this run has "
                    f"{mine[k]!r}; its actions would mean other PD targets"
                )

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "kind": "pulse",
            "compat": self.model.compat,
            "config": config_lib.to_dict(self.cfg),
            "model_cfg": config_lib.to_dict(self.cfg.model),
            "model": self.model.state_dict(),
            "optim": self.optim.state_dict(),
            "iteration": self.iteration,
            "frames": self.frames,
        }

    def _restore(self, ckpt: dict) -> None:
        self.iteration, self.frames = restore_run(self.model, self.optim, ckpt)

    def save(self, name: str = "last.pt") -> Path:
        return save_checkpoint(self.out / name, self.state_dict())

    # ------------------------------------------------------------------ one iteration
    def beta(self) -> float:
        """The KL weight of the current iteration (linear anneal)."""
        lc = self.cfg.loss
        n = lc.kl_anneal_iterations or self.cfg.iterations
        f = min(self.iteration / max(n - 1, 1), 1.0)
        return lc.kl_beta_start + (lc.kl_beta_end - lc.kl_beta_start) * f

    def loss(self, batch: TensorDict, beta: float) -> dict[str, torch.Tensor]:
        """The three terms and their weighted sum on ``batch (n, T)`` of collected steps."""
        lc = self.cfg.loss
        p, g = batch["proprio"], batch["goal"]
        z_mu, z_logvar, prior_mu, prior_logvar = self.model.encode(p, g)
        z = self.model.draw(z_mu, z_logvar, True)
        action = self.model.decode(p, z)
        l_act = (action - batch["teacher_action"]).square().mean()
        l_kl = gaussian_kl(z_mu, z_logvar, prior_mu, prior_logvar).mean()
        cont = ~batch["next", "done"][:, :-1, 0]
        l_ar1 = ar1_smoothness(z_mu, cont, lc.ar1_rho)
        total = l_act + beta * l_kl + lc.ar1_coef * l_ar1
        return {"loss": total, "loss_action": l_act, "loss_kl": l_kl, "loss_ar1": l_ar1}

    def _learn(self, data: TensorDict) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        batch = data.select("proprio", "goal", "teacher_action", ("next", "done"))
        if cfg.obs_norm == "running":
            self.model.update_obs_norm(batch["proprio"], batch["goal"])
        beta = self.beta()
        sums: dict[str, torch.Tensor] = {}
        n = 0
        for _ in range(cfg.epochs):
            perm = torch.randperm(batch.shape[0], device=self.device)
            for idx in perm.chunk(max(1, cfg.num_minibatches)):
                losses = self.loss(batch[idx], beta)
                self.optim.zero_grad(set_to_none=True)
                losses["loss"].backward()
                losses["grad_norm"] = torch.nn.utils.clip_grad_norm_(
                    self.model.parameters(), cfg.max_grad_norm
                )
                self.optim.step()
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + v.detach()
                n += 1
        return {k: v / n for k, v in sums.items()}

    def _stats(self, data: TensorDict, losses: dict[str, torch.Tensor]) -> dict[str, float]:
        nx = data["next"]
        done = nx["done"][..., 0]
        m = nx["metrics"]
        t = {
            "reward": nx["reward"].mean(),
            "episode_ends": done.float().sum(),
            "terminations": nx["terminated"].float().sum(),
            "clip_finishes": (m["clip_finished"] & done).float().sum(),
            "mpjpe_global_mm": m["mpjpe_global_mm"].mean(),
            "nonfinite": nx["nonfinite"].float().sum(),
            "student_teacher_mse": (data["action"] - data["teacher_action"]).square().mean(),
            "z_std": (0.5 * data["z_logvar"]).exp().mean(),
            "prior_std": (0.5 * data["prior_logvar"]).exp().mean(),
            "z_mu_residual": (data["z_mu"] - data["prior_mu"]).abs().mean(),
            **losses,
        }
        vals = dict(zip(t, torch.stack([v.float() for v in t.values()]).tolist(), strict=True))
        ends = vals["episode_ends"]
        vals["episode_length"] = done.numel() / ends if ends else float(done.shape[-1])
        vals["termination_rate"] = vals["terminations"] / max(ends, 1.0)
        return vals

    def train(self, iterations: int | None = None, progress: bool = True) -> dict[str, float]:
        """Run until ``cfg.iterations`` in total (or ``iterations`` more); returns the last stats."""
        end = self.cfg.iterations if iterations is None else self.iteration + iterations
        if self.iteration >= end:
            return {}
        self.out.mkdir(parents=True, exist_ok=True)
        config_lib.save_yaml(self.cfg, self.out / "config.yaml")
        bar = tqdm(total=end, initial=self.iteration, desc="pulse", unit="it", disable=not progress)
        stats: dict[str, float] = {}
        it = iter(self.collector)
        t_last, f_last = time.perf_counter(), self.frames
        t_start = t_last
        while self.iteration < end:
            data = next(it)
            beta = self.beta()
            losses = self._learn(data)
            self.iteration += 1
            self.frames += data.numel()
            if self.iteration % self.cfg.log_every == 0 or self.iteration == end:
                stats = self._stats(data, losses)
                now = time.perf_counter()  # after the sync: the time really spent
                stats["fps"] = (self.frames - f_last) / max(now - t_last, 1e-9)
                stats["frames"] = self.frames
                stats["beta"] = beta
                t_last, f_last = now, self.frames
                self._log(stats)
                bar.set_postfix(
                    fps=f"{stats['fps']:,.0f}",
                    act=f"{stats['loss_action']:.4f}",
                    kl=f"{stats['loss_kl']:.3f}",
                    len=f"{stats['episode_length']:.0f}",
                )
            if self.iteration % self.cfg.checkpoint_every == 0 or self.iteration == end:
                self.save()
            bar.update(1)
            if self.cfg.time_limit_s and time.perf_counter() - t_start > self.cfg.time_limit_s:
                self.save()
                break
        bar.close()
        write_summary(self.out, self.iteration, stats)
        return stats

    def _log(self, stats: dict[str, float]) -> None:
        log_scalars(self.logger, stats, self.frames)
        append_metrics(self.out, {"iteration": self.iteration, **stats})

    def close(self) -> None:
        self.collector.shutdown()
        close = getattr(self.env.sim, "close", None)
        if close:
            close()
