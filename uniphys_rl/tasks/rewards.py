"""Reward, termination and metric terms as pure tensor functions (``docs/DESIGN.md`` §3, §7).

Shapes: ``N`` envs, ``B`` bodies (24), world frame, metres, radians, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..rotations import quat_angle, quat_conj, quat_mul

__all__ = [
    "TrackingRewardCfg",
    "tracking_reward_terms",
    "power",
    "body_pos_error",
    "mpjpe_global",
    "mpjpe_local",
    "tracking_fail",
    "floating_height",
    "jerk",
]


@dataclass(frozen=True)
class TrackingRewardCfg:
    """Weights ``w`` and kernel sharpness ``k`` of ``w * exp(-k * e)`` per term, the power penalty,
    and ``min_total``: the step reward is clamped from below (``None``: not clamped). With 0, being
    alive is never worth less than terminating, so the penalty cannot teach the policy to fall
    early (a first H100 run without it settled at 1.6-step episodes)."""

    w_pos: float = 0.5
    k_pos: float = 100.0
    w_rot: float = 0.3
    k_rot: float = 10.0
    w_lin_vel: float = 0.1
    k_lin_vel: float = 0.1
    w_ang_vel: float = 0.1
    k_ang_vel: float = 0.1
    w_power: float = 0.0005
    min_total: float | None = 0.0


def tracking_reward_terms(
    body_pos,
    body_rot,
    body_lin_vel,
    body_ang_vel,
    ref_pos,
    ref_rot,
    ref_lin_vel,
    ref_ang_vel,
    cfg: TrackingRewardCfg = TrackingRewardCfg(),
) -> dict[str, torch.Tensor]:
    """The four exp-kernel tracking rewards ``(N,)`` each (already weighted).

    ``e`` is the squared error averaged over bodies: position (m²), rotation angle (rad²),
    linear velocity (m²/s²), angular velocity (rad²/s²).
    """
    e_pos = (ref_pos - body_pos).square().sum(-1).mean(-1)
    e_rot = quat_angle(quat_mul(ref_rot, quat_conj(body_rot))).square().mean(-1)
    e_vel = (ref_lin_vel - body_lin_vel).square().sum(-1).mean(-1)
    e_ang = (ref_ang_vel - body_ang_vel).square().sum(-1).mean(-1)
    return {
        "r_pos": cfg.w_pos * torch.exp(-cfg.k_pos * e_pos),
        "r_rot": cfg.w_rot * torch.exp(-cfg.k_rot * e_rot),
        "r_lin_vel": cfg.w_lin_vel * torch.exp(-cfg.k_lin_vel * e_vel),
        "r_ang_vel": cfg.w_ang_vel * torch.exp(-cfg.k_ang_vel * e_ang),
    }


def power(actuator_force: torch.Tensor, dof_vel: torch.Tensor) -> torch.Tensor:
    """Mechanical power ``sum |tau * qdot|`` (W) ``(N,)``."""
    return (actuator_force * dof_vel).abs().sum(-1)


def body_pos_error(body_pos: torch.Tensor, ref_pos: torch.Tensor) -> torch.Tensor:
    """Per-body position error (m) ``(N, B)``."""
    return (body_pos - ref_pos).norm(dim=-1)


def mpjpe_global(body_pos: torch.Tensor, ref_pos: torch.Tensor) -> torch.Tensor:
    """Mean per-joint position error in the world (mm) ``(N,)``."""
    return 1000.0 * body_pos_error(body_pos, ref_pos).mean(-1)


def mpjpe_local(body_pos: torch.Tensor, ref_pos: torch.Tensor) -> torch.Tensor:
    """Root-relative MPJPE (mm) ``(N,)``: both poses translated to put their root at the origin."""
    return 1000.0 * body_pos_error(body_pos - body_pos[:, :1], ref_pos - ref_pos[:, :1]).mean(-1)


def tracking_fail(
    body_pos: torch.Tensor, ref_pos: torch.Tensor, body_ids: torch.Tensor, threshold_m: float = 0.25
):
    """Early termination ``(N,)``: any of ``body_ids`` farther than ``threshold_m`` from its reference."""
    return (body_pos_error(body_pos[:, body_ids], ref_pos[:, body_ids]) > threshold_m).any(-1)


def floating_height(foot_height: torch.Tensor, contact_ref: torch.Tensor) -> torch.Tensor:
    """Floating (m) ``(N,)``: lowest foot height where the reference says a foot is in contact.

    Args:
        foot_height: ``(N, F)`` lowest point of each foot geom above the floor.
        contact_ref: ``(N, F)`` bool, the foot should be on the ground (from the reference).
    Returns:
        ``min`` over contact feet of ``max(height, 0)``; 0 where no foot should touch.
    """
    h = torch.where(
        contact_ref, foot_height.clamp_min(0.0), torch.full_like(foot_height, float("inf"))
    )
    out = h.amin(-1)
    return torch.where(torch.isinf(out), torch.zeros_like(out), out)


def jerk(pos_hist: torch.Tensor, dt: float) -> torch.Tensor:
    """Mean jerk magnitude (m/s³) ``(N,)`` from the last four body positions ``(4, N, B, 3)``.

    Third backward difference: ``(p_t - 3 p_{t-1} + 3 p_{t-2} - p_{t-3}) / dt³``.
    """
    j = (pos_hist[3] - 3 * pos_hist[2] + 3 * pos_hist[1] - pos_hist[0]) / dt**3
    return j.norm(dim=-1).mean(-1)
