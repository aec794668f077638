"""Guidance costs on planned states, as pure tensor functions (``docs/DESIGN.md`` section 6).

A plan's states are de-normalised and placed in the world (:func:`plan_world`: the window frame
of the history, :func:`~uniphys_rl.behavior_state.reframe`), then a task cost scores every
planned token; guidance sums over the horizon. Everything is differentiable.

* goal: ``w_pos |p_t - g| + w_facing (1 - cos(facing_t, g - p_t))`` (pelvis goal, 3-D distance;
  the facing term fades out inside ``facing_fade_m`` of the goal, where its direction is noise);
* velocity: ``w_speed (|v_t| - |v*|)^2 + w_dir (1 - cos(v_t, v*)) + w_facing (1 - cos(facing_t,
  v*))`` on the root's horizontal velocity; the two direction terms fade in with ``|v*|`` up to
  ``direction_fade_mps`` (a target speed of 0 has no direction);
* obstacle: ``softplus(-(d_t - r - margin_m))`` with ``d_t`` the horizontal root-to-centre distance
  to the obstacle's *current* position (the reference froze it at spawn: a defect).

Each cost class names the TensorDict keys it reads (the task's observations): :class:`GoalCost`
``"goal_pos_w"``, :class:`VelocityCost` ``"target_vel_w"``, :class:`ObstacleCost`
``"obstacle_pos_w"``, ``"obstacle_radius_m"``.

Example:
    >>> import torch
    >>> from uniphys_rl.behavior_state import WindowFrame
    >>> plan = plan_world(torch.zeros(2, 28, 366), WindowFrame.identity((2,)))
    >>> GoalCost()(plan, [torch.tensor([[3.0, 0, 0.9]] * 2)]).shape
    torch.Size([2, 28])
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

import torch.nn.functional as F
from tensordict.utils import NestedKey
from torch import Tensor

from ..behavior_state import STATE_LAYOUT, WindowFrame, reframe

__all__ = [
    "PlanWorld",
    "plan_world",
    "goal_cost",
    "velocity_cost",
    "obstacle_cost",
    "PlanCost",
    "GoalCostCfg",
    "VelocityCostCfg",
    "ObstacleCostCfg",
    "GoalCost",
    "VelocityCost",
    "ObstacleCost",
]

_EPS = 1e-6


@dataclass(frozen=True)
class PlanWorld:
    """The root of a plan in the world frame.

    Attributes:
        root_pos_w: ``(B, H, 3)`` root (pelvis) positions (m).
        facing_w: ``(B, H, 2)`` unit horizontal direction of the root's forward (x) axis.
        root_lin_vel_w: ``(B, H, 3)`` root linear velocities (m/s).
    """

    root_pos_w: Tensor
    facing_w: Tensor
    root_lin_vel_w: Tensor


def plan_world(states: Tensor, frame: WindowFrame) -> PlanWorld:
    """World root terms of canonical states ``(B, H, 366)`` of window frame ``frame`` (batch ``B``)."""
    world = reframe(states, frame, WindowFrame.identity(frame.yaw_w.shape, like=states))
    rot6 = STATE_LAYOUT.get(world, "root_rot")  # first two matrix columns
    fwd = rot6[..., :2]  # the root x axis in the world, xy
    return PlanWorld(
        root_pos_w=STATE_LAYOUT.get(world, "root_pos"),
        facing_w=fwd / fwd.norm(dim=-1, keepdim=True).clamp_min(_EPS),
        root_lin_vel_w=STATE_LAYOUT.get(world, "root_lin_vel"),
    )


def _cos(a: Tensor, b: Tensor) -> Tensor:
    """Cosine of the angle between ``(..., 2)`` vectors (0 where either is ~0)."""
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(_EPS)


# ------------------------------------------------------------------------------------ functions
def goal_cost(
    plan: PlanWorld,
    goal_w: Tensor,
    w_pos: float = 1.0,
    w_facing: float = 1.0,
    facing_fade_m: float = 0.5,
) -> Tensor:
    """Goal-reaching cost per planned token ``(B, H)``; ``goal_w (B, 3)`` the pelvis goal."""
    delta = goal_w[:, None, :] - plan.root_pos_w  # (B, H, 3)
    dist = (delta.square().sum(-1) + _EPS).sqrt()
    facing = 1.0 - _cos(plan.facing_w, delta[..., :2])
    if facing_fade_m > 0:
        fade = (delta[..., :2].norm(dim=-1) / facing_fade_m).clamp(max=1.0).detach()
        facing = facing * fade
    return w_pos * dist + w_facing * facing


def velocity_cost(
    plan: PlanWorld,
    target_vel_w: Tensor,
    w_speed: float = 1.0,
    w_dir: float = 1.0,
    w_facing: float = 1.0,
    direction_fade_mps: float = 0.2,
) -> Tensor:
    """Velocity-control cost per planned token ``(B, H)``; ``target_vel_w (B, 3)`` (z ignored)."""
    v = plan.root_lin_vel_w[..., :2]
    target = target_vel_w[:, None, :2].expand_as(v)
    speed = (v.square().sum(-1) + _EPS).sqrt()
    target_speed = target.norm(dim=-1)
    cost = w_speed * (speed - target_speed).square()
    direction = w_dir * (1 - _cos(v, target)) + w_facing * (1 - _cos(plan.facing_w, target))
    if direction_fade_mps > 0:
        direction = direction * (target_speed / direction_fade_mps).clamp(max=1.0)
    return cost + direction


def obstacle_cost(
    plan: PlanWorld, obstacle_pos_w: Tensor, radius_m: Tensor, margin_m: float = 1.0
) -> Tensor:
    """Obstacle-avoidance cost per planned token ``(B, H)``: ``softplus(-(d - r - margin))``.

    Args:
        obstacle_pos_w: ``(B, 3)`` the sphere's centre now.
        radius_m: ``(B,)`` or ``(B, 1)`` its radius.
    """
    d = ((plan.root_pos_w[..., :2] - obstacle_pos_w[:, None, :2]).square().sum(-1) + _EPS).sqrt()
    r = radius_m.reshape(-1, 1)
    return F.softplus(-(d - r - margin_m))


# -------------------------------------------------------------------------------------- classes
class PlanCost(abc.ABC):
    """A task's guidance cost: the TensorDict keys it reads and a per-token cost.

    Attributes:
        in_keys: keys of the per-env task inputs (shapes ``(N, ...)``), passed in this order.
    """

    in_keys: tuple[NestedKey, ...] = ()

    @abc.abstractmethod
    def __call__(self, plan: PlanWorld, inputs: Sequence[Tensor]) -> Tensor:
        """``(B, H)`` cost of each planned token; ``inputs`` are the :attr:`in_keys` tensors."""


@dataclass(frozen=True)
class GoalCostCfg:
    """Weights of :func:`goal_cost`."""

    w_pos: float = 1.0
    w_facing: float = 1.0
    facing_fade_m: float = 0.5


@dataclass(frozen=True)
class VelocityCostCfg:
    """Weights of :func:`velocity_cost`."""

    w_speed: float = 1.0
    w_dir: float = 1.0
    w_facing: float = 1.0
    direction_fade_mps: float = 0.2


@dataclass(frozen=True)
class ObstacleCostCfg:
    """Settings of :func:`obstacle_cost`."""

    margin_m: float = 1.0


class GoalCost(PlanCost):
    """:func:`goal_cost` of ``"goal_pos_w" (N, 3)``."""

    in_keys = ("goal_pos_w",)

    def __init__(self, cfg: GoalCostCfg = GoalCostCfg()):
        self.cfg = cfg

    def __call__(self, plan, inputs):
        c = self.cfg
        return goal_cost(plan, inputs[0], c.w_pos, c.w_facing, c.facing_fade_m)


class VelocityCost(PlanCost):
    """:func:`velocity_cost` of ``"target_vel_w" (N, 3)``."""

    in_keys = ("target_vel_w",)

    def __init__(self, cfg: VelocityCostCfg = VelocityCostCfg()):
        self.cfg = cfg

    def __call__(self, plan, inputs):
        c = self.cfg
        return velocity_cost(plan, inputs[0], c.w_speed, c.w_dir, c.w_facing, c.direction_fade_mps)


class ObstacleCost(PlanCost):
    """:func:`obstacle_cost` of ``"obstacle_pos_w" (N, 3)`` and ``"obstacle_radius_m" (N,)``."""

    in_keys = ("obstacle_pos_w", "obstacle_radius_m")

    def __init__(self, cfg: ObstacleCostCfg = ObstacleCostCfg()):
        self.cfg = cfg

    def __call__(self, plan, inputs):
        return obstacle_cost(plan, inputs[0], inputs[1], self.cfg.margin_m)
