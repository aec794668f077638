"""The PULSE-style latent action space: encoder, learned prior and decoder as TensorDict modules.

``docs/DESIGN.md`` section 4. With ``s`` the proprioception and ``g`` the tracking goal:

* prior ``p(z | s) = N(prior_mu, exp(prior_logvar))``;
* encoder ``q(z | s, g) = N(prior_mu + mu_e, exp(z_logvar))``: its mean is a *residual* on the
  prior's mean (PULSE), its log-variance its own;
* decoder ``D(s, z) -> action (N, 69)``, the same action the tracker emits (``[-1, 1]`` soft,
  PD target = offset + scale * action).

Log-variances are clamped to ``[logvar_min, logvar_max]`` (``[-5, 2]``). Keys (batch ``(N,)`` or
``(N, T)``):

=================  ==========  =========================================================
key                shape       written by
=================  ==========  =========================================================
``"proprio"``      ``(.., 358)`` the env (input)
``"goal"``         ``(.., 576)`` the tracking task (input of the encoder only)
``"z_mu"``         ``(.., 32)``  :meth:`PulseModel.encoder`: ``prior_mu + mu_e``
``"z_logvar"``     ``(.., 32)``  :meth:`PulseModel.encoder`
``"prior_mu"``     ``(.., 32)``  :meth:`PulseModel.encoder`, :meth:`PulseModel.prior`
``"prior_logvar"`` ``(.., 32)``  :meth:`PulseModel.encoder`, :meth:`PulseModel.prior`
``"z"``            ``(.., 32)``  a sample (or the mean) of q (encoder) or p (prior)
``"action"``       ``(.., 69)``  :meth:`PulseModel.decoder` from ``("proprio", "z")``
=================  ==========  =========================================================

Whether ``"z"`` is a sample or the mean follows TorchRL's exploration type as a
``ProbabilisticActor`` does: sampled under ``ExplorationType.RANDOM`` (a collector's default),
the mean otherwise (also outside any context), unless the module is built with ``sample=True``
or ``sample=False``.

Normalisation: the model owns a :class:`RunningNorm` for proprioception and one for the goal,
saved in its state dict, so a checkpoint is self-contained. The distillation trainer fills them
with the frozen *teacher's* statistics (:meth:`PulseModel.copy_obs_stats_from`) and keeps them
fixed: the student sees its inputs exactly as the teacher does, and the decoder that later
consumers (the dataset, the diffusion controller) call is one fixed function of ``(s, z)``
rather than one whose input scaling drifted during training.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from uniphys_rl.learning.pulse import PulseModel, PulseModelCfg
    >>> model = PulseModel(PulseModelCfg.small())
    >>> td = TensorDict({"proprio": torch.zeros(2, 358), "goal": torch.zeros(2, 576)}, [2])
    >>> model.latent_policy()(td)["action"].shape
    torch.Size([2, 69])
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from .. import config as config_lib
from ..character.skeleton import NUM_DOFS, default_skeleton
from ..tasks.observations import PROPRIO_DIM, goal_dim
from .checkpoint import (
    CheckpointError,
    float_state_dict,
    half_state_dict,
    load_checkpoint,
    save_checkpoint,
)
from .normalizer import RunningNorm
from .tracker import TrackerModel, mlp

__all__ = [
    "PulseModelCfg",
    "PulseModel",
    "ENCODER_KEYS",
    "PRIOR_KEYS",
    "pulse_compat",
    "load_pulse",
    "export_pulse",
    "gaussian_kl",
    "ar1_smoothness",
]

#: what :meth:`PulseModel.encoder` writes, in order.
ENCODER_KEYS = ("z_mu", "z_logvar", "prior_mu", "prior_logvar", "z")
#: what :meth:`PulseModel.prior` writes, in order.
PRIOR_KEYS = ("prior_mu", "prior_logvar", "z")


@dataclass(frozen=True)
class PulseModelCfg:
    """Sizes of the latent action space (PULSE: z 32, encoder/prior 1536-1024-512,
    decoder 3096-2048-1024, SiLU, log-variance in [-5, 2])."""

    z_dim: int = 32
    encoder_hidden: tuple[int, ...] = (1536, 1024, 512)
    prior_hidden: tuple[int, ...] = (1536, 1024, 512)
    decoder_hidden: tuple[int, ...] = (3096, 2048, 1024)
    activation: str = "silu"
    logvar_min: float = -5.0
    logvar_max: float = 2.0
    obs_clip: float = 5.0
    proprio_dim: int = PROPRIO_DIM
    goal_dim: int = goal_dim(24)
    action_dim: int = NUM_DOFS

    @classmethod
    def small(cls, **kw) -> PulseModelCfg:
        """A few-thousand-parameter model for tests and CPU smoke runs."""
        return cls(
            **{
                "encoder_hidden": (64,),
                "prior_hidden": (64,),
                "decoder_hidden": (128,),
                **kw,
            }
        )


def pulse_compat(cfg: PulseModelCfg, skeleton_name: str | None = None) -> dict:
    """What a consumer of a PULSE checkpoint must match (saved as the checkpoint's ``compat``)."""
    return {
        "skeleton": skeleton_name or default_skeleton().name,
        "proprio_dim": cfg.proprio_dim,
        "goal_dim": cfg.goal_dim,
        "action_dim": cfg.action_dim,
        "z_dim": cfg.z_dim,
    }


def gaussian_kl(
    mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor
) -> torch.Tensor:
    """Element-wise ``KL(N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p))``, same shape as the inputs.

    Sum over the last dim for the KL of the diagonal Gaussians.
    """
    return 0.5 * (
        logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p).square()) / logvar_p.exp() - 1.0
    )


def ar1_smoothness(mu: torch.Tensor, cont: torch.Tensor, rho: float = 0.99) -> torch.Tensor:
    """Mean of ``(mu_t - rho * mu_{t-1})^2`` over the consecutive steps of the same episode.

    Args:
        mu: ``(N, T, Z)`` encoder means along time.
        cont: ``(N, T - 1)`` bool, true where step ``t + 1`` continues the episode of step ``t``
            (``~next.done`` of step ``t``); pairs across a reset are left out.
        rho: the AR(1) coefficient.

    Returns:
        a scalar, the mean over the valid pairs and the ``Z`` dims (0 when there is none).
    """
    d = (mu[:, 1:] - rho * mu[:, :-1]).square().mean(-1)
    w = cont.to(d.dtype)
    return (d * w).sum() / w.sum().clamp_min(1.0)


def _use_sample(sample: bool | None) -> bool:
    if sample is not None:
        return sample
    return exploration_type() == ExplorationType.RANDOM


class _Head(nn.Module):
    """MLP -> (mu, clamped logvar)."""

    def __init__(self, in_dim: int, cfg: PulseModelCfg, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * cfg.z_dim, cfg.activation)
        self.lo, self.hi = cfg.logvar_min, cfg.logvar_max

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, logvar = self.net(x).chunk(2, -1)
        return mu, logvar.clamp(self.lo, self.hi)


class _EncoderNet(nn.Module):
    def __init__(self, model: PulseModel, sample: bool | None):
        super().__init__()
        self.model = model
        self.sample = sample

    def forward(self, proprio: torch.Tensor, goal: torch.Tensor):
        z_mu, z_logvar, prior_mu, prior_logvar = self.model.encode(proprio, goal)
        z = self.model.draw(z_mu, z_logvar, _use_sample(self.sample))
        return z_mu, z_logvar, prior_mu, prior_logvar, z


class _PriorNet(nn.Module):
    def __init__(self, model: PulseModel, sample: bool | None):
        super().__init__()
        self.model = model
        self.sample = sample

    def forward(self, proprio: torch.Tensor):
        mu, logvar = self.model.prior_dist(proprio)
        return mu, logvar, self.model.draw(mu, logvar, _use_sample(self.sample))


class _DecoderNet(nn.Module):
    def __init__(self, model: PulseModel):
        super().__init__()
        self.model = model

    def forward(self, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.model.decode(proprio, z)


class PulseModel(nn.Module):
    """Normalisers, encoder, prior and decoder of the latent action space in one state dict.

    Args:
        cfg: sizes.
        skeleton_name: the body the decoder's actions are for (written into ``compat``).

    Tensor API (any leading batch dims): :meth:`encode`, :meth:`prior_dist`, :meth:`decode`;
    TensorDict API: :meth:`encoder`, :meth:`prior`, :meth:`decoder`, :meth:`latent_policy`,
    :meth:`prior_policy` (see the module docstring for the keys).
    """

    def __init__(self, cfg: PulseModelCfg = PulseModelCfg(), skeleton_name: str | None = None):
        super().__init__()
        self.cfg = cfg
        self.skeleton_name = skeleton_name or default_skeleton().name
        self.proprio_norm = RunningNorm(cfg.proprio_dim, clip=cfg.obs_clip)
        self.goal_norm = RunningNorm(cfg.goal_dim, clip=cfg.obs_clip)
        self.encoder_net = _Head(cfg.proprio_dim + cfg.goal_dim, cfg, cfg.encoder_hidden)
        self.prior_net = _Head(cfg.proprio_dim, cfg, cfg.prior_hidden)
        self.decoder_net = mlp(
            cfg.proprio_dim + cfg.z_dim, cfg.decoder_hidden, cfg.action_dim, cfg.activation
        )
        # start near the rest pose (like the tracker) and with q close to p
        for last in (self.decoder_net[-1], self.encoder_net.net[-1]):
            nn.init.uniform_(last.weight, -1e-3, 1e-3)
            nn.init.zeros_(last.bias)

    @property
    def compat(self) -> dict:
        """What this model was made for (see :func:`pulse_compat`)."""
        return pulse_compat(self.cfg, self.skeleton_name)

    # ------------------------------------------------------------------ tensors
    def prior_dist(self, proprio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``prior_mu, prior_logvar`` ``(..., Z)`` of ``p(z | s)``."""
        return self.prior_net(self.proprio_norm(proprio))

    def encode(
        self, proprio: torch.Tensor, goal: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``z_mu, z_logvar, prior_mu, prior_logvar`` ``(..., Z)``; ``z_mu = prior_mu + mu_e``."""
        s = self.proprio_norm(proprio)
        prior_mu, prior_logvar = self.prior_net(s)
        mu_e, z_logvar = self.encoder_net(torch.cat((s, self.goal_norm(goal)), -1))
        return prior_mu + mu_e, z_logvar, prior_mu, prior_logvar

    def decode(self, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``action (..., 69)`` from the live proprioception and a latent."""
        return self.decoder_net(torch.cat((self.proprio_norm(proprio), z), -1))

    @staticmethod
    def draw(mu: torch.Tensor, logvar: torch.Tensor, sample: bool) -> torch.Tensor:
        """A reparameterised sample (or the mean)."""
        if not sample:
            return mu
        return mu + (0.5 * logvar).exp() * torch.randn_like(mu)

    # ------------------------------------------------------------------ TensorDict modules
    def encoder(self, sample: bool | None = None) -> TensorDictModule:
        """``("proprio", "goal") -> ENCODER_KEYS``; ``"z"`` is drawn from q (see ``sample``)."""
        return TensorDictModule(
            _EncoderNet(self, sample), in_keys=["proprio", "goal"], out_keys=list(ENCODER_KEYS)
        )

    def prior(self, sample: bool | None = None) -> TensorDictModule:
        """``"proprio" -> PRIOR_KEYS``; ``"z"`` is drawn from p (see ``sample``)."""
        return TensorDictModule(
            _PriorNet(self, sample), in_keys=["proprio"], out_keys=list(PRIOR_KEYS)
        )

    def decoder(self) -> TensorDictModule:
        """``("proprio", "z") -> "action"``."""
        return TensorDictModule(_DecoderNet(self), in_keys=["proprio", "z"], out_keys=["action"])

    def latent_policy(self, sample: bool | None = None) -> TensorDictSequential:
        """Tracking through the latent space in the base env: encoder, then decoder."""
        return TensorDictSequential(self.encoder(sample), self.decoder())

    def prior_policy(self, sample: bool | None = None) -> TensorDictSequential:
        """Random behaviour from the prior in the base env: prior, then decoder."""
        return TensorDictSequential(self.prior(sample), self.decoder())

    # ------------------------------------------------------------------ statistics
    @torch.no_grad()
    def copy_obs_stats_from(self, teacher: TrackerModel) -> None:
        """Take the teacher's observation statistics (its normaliser sees ``cat(proprio, goal)``)."""
        tn = teacher.obs_norm
        p = self.cfg.proprio_dim
        if tn.mean.shape[0] != p + self.cfg.goal_dim:
            raise ValueError(
                f"teacher normalises {tn.mean.shape[0]} observation dims, this model "
                f"{p} + {self.cfg.goal_dim}"
            )
        for norm, sl in ((self.proprio_norm, slice(0, p)), (self.goal_norm, slice(p, None))):
            norm.mean.copy_(tn.mean[sl])
            norm.var.copy_(tn.var[sl])
            norm.count.copy_(tn.count)

    @torch.no_grad()
    def update_obs_norm(self, proprio: torch.Tensor, goal: torch.Tensor) -> None:
        """Fold a batch into the normalisers (for runs that do not take the teacher's)."""
        self.proprio_norm.update(proprio)
        self.goal_norm.update(goal)


# ---------------------------------------------------------------------- checkpoints
def load_pulse(
    path: str | Path,
    device: str | torch.device = "cpu",
    z_dim: int | None = None,
    skeleton_name: str | None = None,
) -> tuple[PulseModel, dict]:
    """A trained latent model (fp16 or fp32 checkpoint), in eval mode and frozen, and its dict.

    Args:
        path: a ``"pulse"`` checkpoint (a training run's or an :func:`export_pulse` one).
        device: where the model goes.
        z_dim: the latent size the caller expects (checked when given).
        skeleton_name: the body the caller simulates (default: the built-in body).

    Raises:
        CheckpointError: the file is missing or not a PULSE checkpoint, or its decoder was made
            for another body, observation layout, action size or latent size.
    """
    want = {
        "skeleton": skeleton_name or default_skeleton().name,
        "proprio_dim": PROPRIO_DIM,
        "goal_dim": goal_dim(24),
        "action_dim": NUM_DOFS,
    }
    if z_dim is not None:
        want["z_dim"] = z_dim
    ckpt = load_checkpoint(path, "pulse", want)
    missing = [k for k in want if k not in ckpt.get("compat", {})]
    if missing or "model_cfg" not in ckpt:
        raise CheckpointError(
            f"{path}: records no {', '.join(missing or ['model_cfg'])}; cannot check that it "
            "was made for this body and observation layout"
        )
    cfg = config_lib.from_dict(PulseModelCfg, ckpt["model_cfg"], where=str(path))
    model = PulseModel(cfg, skeleton_name=ckpt["compat"]["skeleton"])
    model.load_state_dict(float_state_dict(ckpt["model"]))
    return model.to(device).eval().requires_grad_(False), ckpt


def export_pulse(src: str | Path, dst: str | Path, half: bool = True) -> Path:
    """Write the inference part of a PULSE checkpoint (no optimiser), fp16 if ``half``."""
    ckpt = load_checkpoint(src, "pulse")
    keep = ("compat", "config", "model_cfg", "iteration", "frames")
    sd = ckpt["model"]
    return save_checkpoint(
        dst,
        {
            "kind": "pulse",
            **{k: ckpt[k] for k in keep if k in ckpt},
            "model": half_state_dict(sd) if half else sd,
        },
    )
