"""The motion-tracking policy and critic (PHC-style) as TensorDict modules.

Keys: in ``"proprio" (N, 358)`` and ``"goal" (N, 576)`` (and ``"ref_dof" (N, 69)``, the
reference's next hinge angles, for a residual policy); the actor writes ``"loc"``, ``"scale"``,
``"action" (N, 69)`` and ``"action_log_prob"``; the critic writes ``"state_value" (N, 1)``.

With ``residual=True`` the policy mean is the action that PD-targets the reference's next pose
(``ref_dof`` mapped through the env's PD action map) plus the MLP's output: the untrained policy
already follows the reference open-loop, and learning only adds the balance corrections. The
action space is unchanged (absolute PD targets), so a latent model distilled from it needs no
reference.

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

from ..character.skeleton import NUM_DOFS, default_skeleton
from ..envs.humanoid_env import pd_action_map
from ..tasks.observations import PROPRIO_DIM, goal_dim
from .normalizer import RunningNorm

__all__ = ["TrackerModelCfg", "TrackerModel", "mlp", "OBS_KEYS"]

OBS_KEYS = ("proprio", "goal")

_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}


@dataclass(frozen=True)
class TrackerModelCfg:
    """Network sizes of the tracker (PHC: 2048-1536-1024-1024-512-512 SiLU).

    ``residual``: the mean is ``ref_dof / pd_scale + MLP(obs)`` (see the module doc);
    ``knee_scale`` must equal the env's (``EnvCfg.knee_scale``) for that map.
    """

    actor_hidden: tuple[int, ...] = (1024, 1024, 512, 512)
    critic_hidden: tuple[int, ...] = (1024, 1024, 512, 512)
    activation: str = "silu"
    log_std: float = -2.9
    obs_clip: float = 5.0
    residual: bool = False
    knee_scale: float = 5.0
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
    def __init__(
        self,
        norm: RunningNorm,
        net: nn.Module,
        log_std: float,
        action_dim: int,
        inv_pd_scale: torch.Tensor | None = None,
    ):
        super().__init__()
        self.norm = norm
        self.net = net
        self.register_buffer("std", torch.full((action_dim,), math.exp(log_std)))
        self.residual = inv_pd_scale is not None
        if self.residual:
            self.register_buffer("inv_pd_scale", inv_pd_scale)

    def forward(
        self, proprio: torch.Tensor, goal: torch.Tensor, ref_dof: torch.Tensor | None = None
    ):
        loc = self.net(self.norm(torch.cat((proprio, goal), -1)))
        if self.residual:
            if ref_dof is None:
                raise ValueError("a residual tracker needs the task's 'ref_dof' observation")
            loc = loc + ref_dof * self.inv_pd_scale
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
        inv_scale = None
        if cfg.residual:
            inv_scale = 1.0 / pd_action_map(default_skeleton(), cfg.knee_scale)[1]
        self.actor_net = _ActorNet(
            self.obs_norm,
            mlp(obs, cfg.actor_hidden, cfg.action_dim, cfg.activation),
            cfg.log_std,
            cfg.action_dim,
            inv_scale,
        )
        self.critic_net = _CriticNet(
            self.obs_norm, mlp(obs, cfg.critic_hidden, 1, cfg.activation), self.value_norm
        )
        # a near-zero initial mean action: the first rollouts hold the rest pose, not random targets
        last = self.actor_net.net[-1]
        nn.init.uniform_(last.weight, -1e-3, 1e-3)
        nn.init.zeros_(last.bias)

    @property
    def actor_in_keys(self) -> list[str]:
        """What the actor reads: the observations (and ``"ref_dof"`` if residual)."""
        return [*OBS_KEYS, "ref_dof"] if self.cfg.residual else list(OBS_KEYS)

    def actor(self) -> ProbabilisticActor:
        """The stochastic policy (deterministic under ``ExplorationType.DETERMINISTIC``: the mean)."""
        module = TensorDictModule(
            self.actor_net, in_keys=self.actor_in_keys, out_keys=["loc", "scale"]
        )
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
