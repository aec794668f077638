"""The motion-tracking policy and critic (PHC-style) as TensorDict modules.

Keys: in ``"proprio" (N, 358)`` and ``"goal" (N, 576)``; the actor writes ``"loc"``, ``"scale"``,
``"action" (N, 69)`` and ``"action_log_prob"``; the critic writes ``"state_value" (N, 1)``.

The policy is a Gaussian with a fixed standard deviation ``exp(log_std)`` (``-2.9`` in PHC) around
an MLP mean; observations are normalised by a :class:`RunningNorm` shared by actor and critic
and stored with them. The critic predicts a normalised value that a running value normaliser
(``torchrl.modules.value_norm.RunningValueNorm``) maps back to the reward scale.

Example:
    >>> from uniphys_rl.learning.tracker import TrackerModel, TrackerModelCfg
    >>> model = TrackerModel(TrackerModelCfg(actor_hidden=(64,), critic_hidden=(64,)))
    >>> actor, critic = model.actor(), model.critic()
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.modules.value_norm import RunningValueNorm

from ..character.skeleton import NUM_DOFS
from ..tasks.observations import PROPRIO_DIM, goal_dim
from .normalizer import RunningNorm

__all__ = ["TrackerModelCfg", "TrackerModel", "mlp", "OBS_KEYS"]

OBS_KEYS = ("proprio", "goal")

_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}


@dataclass(frozen=True)
class TrackerModelCfg:
    """Network sizes of the tracker (PHC: 2048-1536-1024-1024-512-512 SiLU)."""

    actor_hidden: tuple[int, ...] = (1024, 1024, 512, 512)
    critic_hidden: tuple[int, ...] = (1024, 1024, 512, 512)
    activation: str = "silu"
    log_std: float = -2.9
    obs_clip: float = 5.0
    proprio_dim: int = PROPRIO_DIM
    goal_dim: int = goal_dim(24)
    action_dim: int = NUM_DOFS


def mlp(
    in_dim: int, hidden: tuple[int, ...], out_dim: int, activation: str = "silu"
) -> nn.Sequential:
    """A plain MLP ``in_dim -> hidden... -> out_dim`` with ``activation`` between layers."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose one of {sorted(_ACTIVATIONS)}")
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), _ACTIVATIONS[activation]()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class _ActorNet(nn.Module):
    def __init__(self, norm: RunningNorm, net: nn.Module, log_std: float, action_dim: int):
        super().__init__()
        self.norm = norm
        self.net = net
        self.register_buffer("std", torch.full((action_dim,), math.exp(log_std)))

    def forward(self, proprio: torch.Tensor, goal: torch.Tensor):
        loc = self.net(self.norm(torch.cat((proprio, goal), -1)))
        return loc, self.std.expand_as(loc)


class _CriticNet(nn.Module):
    def __init__(self, norm: RunningNorm, net: nn.Module, value_norm: RunningValueNorm):
        super().__init__()
        self.norm = norm
        self.net = net
        self.value_norm = value_norm

    def forward(self, proprio: torch.Tensor, goal: torch.Tensor):
        return self.value_norm.denormalize(self.net(self.norm(torch.cat((proprio, goal), -1))))


class TrackerModel(nn.Module):
    """Observation normaliser, actor MLP, critic MLP and value normaliser in one state dict."""

    def __init__(self, cfg: TrackerModelCfg = TrackerModelCfg()):
        super().__init__()
        self.cfg = cfg
        obs = cfg.proprio_dim + cfg.goal_dim
        self.obs_norm = RunningNorm(obs, clip=cfg.obs_clip)
        self.value_norm = RunningValueNorm(shape=1)
        self.actor_net = _ActorNet(
            self.obs_norm,
            mlp(obs, cfg.actor_hidden, cfg.action_dim, cfg.activation),
            cfg.log_std,
            cfg.action_dim,
        )
        self.critic_net = _CriticNet(
            self.obs_norm, mlp(obs, cfg.critic_hidden, 1, cfg.activation), self.value_norm
        )
        # a near-zero initial mean action: the first rollouts hold the rest pose, not random targets
        last = self.actor_net.net[-1]
        nn.init.uniform_(last.weight, -1e-3, 1e-3)
        nn.init.zeros_(last.bias)

    def actor(self) -> ProbabilisticActor:
        """The stochastic policy (deterministic under ``ExplorationType.DETERMINISTIC``: the mean)."""
        module = TensorDictModule(self.actor_net, in_keys=list(OBS_KEYS), out_keys=["loc", "scale"])
        return ProbabilisticActor(
            module,
            in_keys=["loc", "scale"],
            out_keys=["action"],
            distribution_class=IndependentNormal,
            return_log_prob=True,
        )

    def critic(self) -> ValueOperator:
        return ValueOperator(self.critic_net, in_keys=list(OBS_KEYS))

    @torch.no_grad()
    def update_obs_norm(self, td) -> None:
        """Fold a batch of observations (a TensorDict with the obs keys) into the normaliser."""
        self.obs_norm.update(torch.cat([td[k] for k in OBS_KEYS], -1))
