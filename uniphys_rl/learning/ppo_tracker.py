"""Train the motion tracker with TorchRL PPO (collector, GAE, ClipPPOLoss, replay buffer).

One iteration: the collector steps all envs ``horizon`` times with the stochastic policy; the
observation normaliser folds in the batch; GAE computes advantages and value targets; the value
normaliser folds in the targets; ``epochs`` passes of minibatches (``SamplerWithoutReplacement``)
optimise the clipped PPO objective with the critic weighted by ``critic_coef`` and gradients
clipped at ``max_grad_norm``. Every ``checkpoint_every`` iterations the whole run state (model,
optimiser, normaliser, config, counters, clip weights, logger step) is written atomically; a
killed run resumes from the last one with ``resume``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm import tqdm

from .. import config as config_lib
from ..character.skeleton import NUM_DOFS, default_skeleton
from ..envs import EnvCfg, HumanoidEnv
from ..motion import MotionLib, demo_motions
from ..tasks import TrackingCfg, TrackingTask
from ..tasks.observations import PROPRIO_DIM, goal_dim
from .checkpoint import CheckpointError, load_checkpoint, restore_run, save_checkpoint
from .run_cli import append_metrics, log_scalars, write_summary
from .tracker import TrackerModel, TrackerModelCfg

__all__ = [
    "PPOCfg",
    "HardNegativeCfg",
    "TrackerTrainCfg",
    "TrackerTrainer",
    "tracker_compat",
    "load_tracker",
    "export_tracker",
]

_CRITIC_PREFIXES = ("critic_net.", "value_norm.")


@dataclass(frozen=True)
class PPOCfg:
    """PPO hyper-parameters (reference: 3072 envs, horizon 32, minibatch 16384, 6 epochs...).

    ``lr`` is the fixed learning rate, or the starting one with ``desired_kl``.
    """

    horizon: int = 32
    minibatch_size: int = 16384
    epochs: int = 6
    lr: float = 2e-5
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    critic_coef: float = 5.0
    max_grad_norm: float = 50.0
    normalize_advantage: bool = True
    # adaptive learning rate (the rsl_rl / legged_gym rule on the exact Gaussian KL between the
    # collecting and the updated policy, once per iteration: per minibatch it oscillates):
    # lr / 1.5 above 2 x desired_kl, lr x 1.5 below desired_kl / 2, kept in [lr_min, lr_max];
    # None = the fixed ``lr``
    desired_kl: float | None = None
    lr_min: float = 1e-6
    lr_max: float = 1e-3


@dataclass(frozen=True)
class HardNegativeCfg:
    """Clips the tracker fails get sampled more: weight = max(fail_rate, floor), fail_rate an EMA
    over episode ends of each clip (1 for early termination, 0 for reaching the clip end)."""

    enabled: bool = True
    ema: float = 0.05
    floor: float = 0.05


@dataclass(frozen=True)
class TrackerTrainCfg:
    """Everything a tracker run needs; ``recipes/tracker.yaml`` overrides some of it."""

    motions: str = "demo"
    env: EnvCfg = field(default_factory=EnvCfg)
    task: TrackingCfg = field(default_factory=TrackingCfg)
    model: TrackerModelCfg = field(default_factory=TrackerModelCfg)
    ppo: PPOCfg = field(default_factory=PPOCfg)
    hard_negative: HardNegativeCfg = field(default_factory=HardNegativeCfg)
    iterations: int = 1000
    seed: int = 0
    out_dir: str = "runs/tracker"
    checkpoint_every: int = 50
    log_every: int = 1
    video_every: int = 0
    video_steps: int = 150
    time_limit_s: float = 0.0  # stop (with a checkpoint) after this long; 0 = no limit


def tracker_compat(skeleton_name: str | None = None) -> dict:
    return {
        "skeleton": skeleton_name or default_skeleton().name,
        "proprio_dim": PROPRIO_DIM,
        "goal_dim": goal_dim(24),
        "action_dim": NUM_DOFS,
    }


def load_motions(spec: str, device: str | torch.device) -> MotionLib:
    """``"demo"`` (the built-in synthetic clips) or a motion-library folder."""
    if spec == "demo":
        return MotionLib.from_motions(demo_motions(), device=device)
    return MotionLib.load(spec, device=device)


def load_tracker(path: str | Path, device: str | torch.device = "cpu") -> tuple[TrackerModel, dict]:
    """A trained tracker (fp16 or fp32 checkpoint) in eval mode, and its checkpoint dict."""
    from .checkpoint import float_state_dict

    ckpt = load_checkpoint(path, "tracker", tracker_compat())
    cfg = config_lib.from_dict(TrackerTrainCfg, ckpt["config"], where=str(path))
    model = TrackerModel(cfg.model)
    sd = float_state_dict(ckpt["model"])
    try:
        missing, unexpected = model.load_state_dict(sd, strict=False)
    except RuntimeError as e:  # shapes: another network size than its config says
        raise CheckpointError(f"{path}: weights do not fit its config ({e})") from None
    missing = [
        k for k in missing if not (ckpt.get("actor_only") and k.startswith(_CRITIC_PREFIXES))
    ]
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: weights do not match the tracker network "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return model.to(device).eval(), ckpt


def export_tracker(src: str | Path, dst: str | Path, half: bool = True) -> Path:
    """Write the inference part of a tracker checkpoint: the actor and its observation
    normaliser (no critic, no optimiser), fp16 if ``half``; :func:`load_tracker` reads it."""
    from .checkpoint import half_state_dict

    ckpt = load_checkpoint(src, "tracker", tracker_compat())
    sd = {k: v for k, v in ckpt["model"].items() if not k.startswith(_CRITIC_PREFIXES)}
    keep = ("compat", "config", "iteration", "frames", "clip_names", "clip_weights")
    return save_checkpoint(
        dst,
        {
            "kind": "tracker",
            **{k: ckpt[k] for k in keep if k in ckpt},
            "actor_only": True,
            "model": half_state_dict(sd) if half else sd,
        },
    )


class TrackerTrainer:
    """Builds everything from a :class:`TrackerTrainCfg` (validating inputs first) and trains."""

    def __init__(self, cfg: TrackerTrainCfg, resume: str | Path | None = None, logger=None):
        self.cfg = cfg
        self.out = Path(cfg.out_dir)
        torch.manual_seed(cfg.seed)
        if cfg.model.residual and cfg.model.knee_scale != cfg.env.knee_scale:
            raise config_lib.ConfigError(
                f"model.knee_scale ({cfg.model.knee_scale}) must equal env.knee_scale "
                f"({cfg.env.knee_scale}) for a residual tracker"
            )
        kl = cfg.ppo.desired_kl
        if kl is not None and not (kl > 0 and 0 < cfg.ppo.lr_min <= cfg.ppo.lr_max):
            raise config_lib.ConfigError(
                f"ppo.desired_kl must be > 0 and 0 < lr_min <= lr_max, got {kl}, "
                f"{cfg.ppo.lr_min}, {cfg.ppo.lr_max}"
            )
        ckpt = load_checkpoint(resume, "tracker", tracker_compat()) if resume else None
        lib = load_motions(cfg.motions, cfg.env.device)
        self.lib = lib
        self.env = HumanoidEnv(TrackingTask(lib, cfg.task), cfg.env)
        self.env.set_seed(cfg.seed)
        dev = self.env.device
        self.device = dev
        self.model = TrackerModel(cfg.model).to(dev)
        self.actor = self.model.actor()
        self.critic = self.model.critic()
        p = cfg.ppo
        self.loss = ClipPPOLoss(
            self.actor,
            self.critic,
            clip_epsilon=p.clip_epsilon,
            entropy_bonus=False,
            critic_coeff=p.critic_coef,
            loss_critic_type="smooth_l1",
            normalize_advantage=p.normalize_advantage,
        )
        self.gae = GAE(gamma=p.gamma, lmbda=p.lmbda, value_network=self.critic, average_gae=False)
        self.optim = torch.optim.Adam(self.model.parameters(), lr=p.lr)
        frames = cfg.env.num_envs * p.horizon
        self.frames_per_batch = frames
        self.rb = ReplayBuffer(
            storage=LazyTensorStorage(frames, device=dev),
            sampler=SamplerWithoutReplacement(),
            batch_size=min(p.minibatch_size, frames),
        )
        self.iteration = 0
        self.frames = 0
        self.fail_rate = torch.full((lib.num_motions,), 0.5, device=dev)
        if ckpt is not None:
            self._restore(ckpt)
        self.collector = Collector(
            self.env,
            self.actor,
            frames_per_batch=frames,
            total_frames=-1,
            device=dev,
            reset_at_each_iter=False,
            auto_register_policy_transforms=False,
        )
        self.logger = logger

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "kind": "tracker",
            "compat": tracker_compat(),
            "config": config_lib.to_dict(self.cfg),
            "model": self.model.state_dict(),
            "optim": self.optim.state_dict(),
            "iteration": self.iteration,
            "frames": self.frames,
            "clip_fail_rate": self.fail_rate.cpu(),
            "clip_weights": self.lib.weights.cpu(),
            "clip_names": self.lib.names,
        }

    def _restore(self, ckpt: dict) -> None:
        self.iteration, self.frames = restore_run(self.model, self.optim, ckpt)
        if ckpt.get("clip_names") == self.lib.names:
            self.fail_rate = ckpt["clip_fail_rate"].to(self.device)
            self.lib.set_weights(ckpt["clip_weights"])

    def save(self, name: str = "last.pt") -> Path:
        return save_checkpoint(self.out / name, self.state_dict())

    # ------------------------------------------------------------------ one iteration
    def _update_clip_weights(self, data: TensorDict) -> None:
        done = data["next", "done"][..., 0]
        m = data["next", "metrics"]
        ids = m["motion_id"][done]
        failed = data["next", "terminated"][..., 0][done].float()
        if ids.numel() == 0:
            return
        hn = self.cfg.hard_negative
        s = torch.zeros_like(self.fail_rate).index_add_(0, ids, failed)
        c = torch.zeros_like(self.fail_rate).index_add_(0, ids, torch.ones_like(failed))
        seen = c > 0
        rate = torch.where(seen, s / c.clamp_min(1), self.fail_rate)
        self.fail_rate = torch.where(
            seen, (1 - hn.ema) * self.fail_rate + hn.ema * rate, self.fail_rate
        )
        if hn.enabled:
            self.lib.set_weights(self.fail_rate.clamp_min(hn.floor))

    def _learn(self, data: TensorDict) -> dict[str, float]:
        p = self.cfg.ppo
        self.model.update_obs_norm(data)
        with torch.no_grad():
            self.gae(data)
        self.model.value_norm.update(data["value_target"])
        self.rb.empty()
        self.rb.extend(data.reshape(-1))
        sums: dict[str, torch.Tensor] = {}
        n = 0
        for _ in range(p.epochs):
            for _ in range(max(1, len(self.rb) // self.rb._batch_size)):
                mb = self.rb.sample()
                losses = self.loss(mb)
                total = losses["loss_objective"] + losses["loss_critic"]
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                gn = torch.nn.utils.clip_grad_norm_(self.model.parameters(), p.max_grad_norm)
                self.optim.step()
                for k in ("loss_objective", "loss_critic", "clip_fraction", "kl_approx"):
                    if k in losses.keys():
                        sums[k] = sums.get(k, 0.0) + losses[k].detach()
                sums["grad_norm"] = sums.get("grad_norm", 0.0) + gn.detach()
                n += 1
        out = {k: float(v) / n for k, v in sums.items()}
        out["lr"] = float(self.optim.param_groups[0]["lr"])  # the rate this iteration used
        if p.desired_kl is not None:
            out["kl"] = self._policy_kl(mb)
            self._adapt_lr(out["kl"])
        return out

    @torch.no_grad()
    def _policy_kl(self, mb: TensorDict) -> float:
        """Exact KL(collecting policy || current policy) on minibatch ``mb``, mean over samples
        (the Gaussians' ``loc`` / ``scale`` were stored by the collector)."""
        keys = self.model.actor_in_keys
        loc, scale = self.model.actor_net(*(mb[k] for k in keys))
        loc0, scale0 = mb["loc"], mb["scale"]
        kl = (
            torch.log(scale / scale0)
            + (scale0.square() + (loc0 - loc).square()) / (2 * scale.square())
            - 0.5
        )
        return float(kl.sum(-1).mean())

    def _adapt_lr(self, k: float) -> None:
        """The rsl_rl rule on this iteration's policy KL ``k``."""
        p = self.cfg.ppo
        g = self.optim.param_groups[0]
        if k > 2.0 * p.desired_kl:
            lr = max(p.lr_min, g["lr"] / 1.5)
        elif k < 0.5 * p.desired_kl:
            lr = min(p.lr_max, g["lr"] * 1.5)
        else:
            return
        for group in self.optim.param_groups:
            group["lr"] = lr

    def _stats(self, data: TensorDict) -> dict[str, float]:
        nx = data["next"]
        done = nx["done"][..., 0]
        m = nx["metrics"]
        finished = m["clip_finished"] & done
        out = {
            "reward": nx["reward"].mean(),
            "mpjpe_global_mm": m["mpjpe_global_mm"].mean(),
            "mpjpe_local_mm": m["mpjpe_local_mm"].mean(),
            "episode_ends": done.float().sum(),
            "terminations": nx["terminated"].float().sum(),
            "clip_finishes": finished.float().sum(),
            "clip_success": (m["tracking_success"] & done).float().sum(),
            "nonfinite": nx["nonfinite"].float().sum(),
        }
        for k in nx["reward_terms"].keys():
            out[f"reward/{k}"] = nx["reward_terms", k].mean()
        # one host sync per iteration
        vals = dict(zip(out, torch.stack([v.float() for v in out.values()]).tolist(), strict=True))
        ends = max(vals["episode_ends"], 1.0)
        vals["episode_length"] = (
            done.numel() / ends if vals["episode_ends"] else float(done.shape[-1])
        )
        vals["termination_rate"] = vals["terminations"] / ends
        vals["success_rate"] = vals["clip_success"] / max(vals["clip_finishes"], 1.0)
        return vals

    def train(self, iterations: int | None = None, progress: bool = True) -> dict[str, float]:
        """Run until ``cfg.iterations`` in total (or ``iterations`` more); returns the last stats."""
        end = self.cfg.iterations if iterations is None else self.iteration + iterations
        if self.iteration >= end:
            return {}
        self.out.mkdir(parents=True, exist_ok=True)
        config_lib.save_yaml(self.cfg, self.out / "config.yaml")
        bar = tqdm(
            total=end, initial=self.iteration, desc="tracker", unit="it", disable=not progress
        )
        stats: dict[str, float] = {}
        it = iter(self.collector)
        t_last = t_start = time.perf_counter()
        while self.iteration < end:
            data = next(it)
            self._update_clip_weights(data)
            losses = self._learn(data)
            self.iteration += 1
            self.frames += data.numel()
            now = time.perf_counter()
            fps = data.numel() / max(now - t_last, 1e-9)
            t_last = now
            if self.iteration % self.cfg.log_every == 0 or self.iteration == end:
                stats = {**self._stats(data), **losses, "fps": fps, "frames": self.frames}
                self._log(stats)
                bar.set_postfix(
                    fps=f"{fps:,.0f}",
                    rew=f"{stats['reward']:.3f}",
                    len=f"{stats['episode_length']:.0f}",
                    succ=f"{stats['success_rate']:.2f}",
                )
            if self.iteration % self.cfg.checkpoint_every == 0 or self.iteration == end:
                self.save()
            if self.cfg.video_every and self.iteration % self.cfg.video_every == 0:
                self._video()
            bar.update(1)
            if self.cfg.time_limit_s and time.perf_counter() - t_start > self.cfg.time_limit_s:
                self.save()
                break
        bar.close()
        write_summary(self.out, self.iteration, stats)
        return stats

    def _log(self, stats: dict[str, float]) -> None:
        append_metrics(self.out, {"iteration": self.iteration, **stats})
        if self.logger is None:
            return
        log_scalars(self.logger, stats, self.frames)
        w = self.lib.weights
        self.logger.log_scalar(
            "clip_weights/max_over_mean", float(w.max() / w.mean()), step=self.frames
        )

    def _video(self) -> None:
        from ..envs.recording import record_policy_video

        record_policy_video(
            self.actor,
            self.lib,
            self.cfg,
            self.out / f"video_{self.iteration:06d}.mp4",
            steps=self.cfg.video_steps,
        )

    def close(self) -> None:
        self.collector.shutdown()
        close = getattr(self.env.sim, "close", None)
        if close:
            close()
