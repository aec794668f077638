"""Observation terms as pure tensor functions (PHC-style, ``docs/DESIGN.md`` section 3).

All inputs are world-frame body states in MJCF order:
``body_pos (N, B, 3)``, ``body_rot (N, B, 4)`` (wxyz), ``body_lin_vel (N, B, 3)``,
``body_ang_vel (N, B, 3)``. "Heading frame" = the world rotated by minus the root's yaw, so the
character faces +x; z stays vertical.
"""

from __future__ import annotations

import torch

from ..rotations import heading_quat_inverse, quat_apply, quat_conj, quat_mul, quat_to_sixd

__all__ = ["proprioception", "tracking_goal", "PROPRIO_DIM", "goal_dim"]


def _per_body(q: torch.Tensor, num_bodies: int) -> torch.Tensor:
    """Broadcast ``(N, 4)`` to ``(N, B, 4)``."""
    return q[:, None, :].expand(-1, num_bodies, -1)


def proprio_dim(num_bodies: int = 24) -> int:
    return 1 + 3 * (num_bodies - 1) + 6 * num_bodies + 3 * num_bodies + 3 * num_bodies


PROPRIO_DIM = proprio_dim(24)  # 358


def goal_dim(num_bodies: int = 24) -> int:
    return 24 * num_bodies  # 576 for 24 bodies


def proprioception(
    body_pos: torch.Tensor,
    body_rot: torch.Tensor,
    body_lin_vel: torch.Tensor,
    body_ang_vel: torch.Tensor,
) -> torch.Tensor:
    """The character's own state in its heading frame ``(N, 358)`` for 24 bodies.

    Layout: root height (1); body positions relative to the root, root removed ((B-1)*3);
    body rotations as 6-D (B*6); body linear velocities (B*3); body angular velocities (B*3).
    """
    n, b = body_pos.shape[:2]
    inv = _per_body(heading_quat_inverse(body_rot[:, 0]), b)
    root = body_pos[:, :1]
    local_pos = quat_apply(inv, body_pos - root)[:, 1:]
    local_rot = quat_to_sixd(quat_mul(inv, body_rot))
    lin = quat_apply(inv, body_lin_vel)
    ang = quat_apply(inv, body_ang_vel)
    return torch.cat(
        (
            body_pos[:, 0, 2:3],
            local_pos.reshape(n, -1),
            local_rot.reshape(n, -1),
            lin.reshape(n, -1),
            ang.reshape(n, -1),
        ),
        dim=-1,
    )


def tracking_goal(
    body_pos: torch.Tensor,
    body_rot: torch.Tensor,
    body_lin_vel: torch.Tensor,
    body_ang_vel: torch.Tensor,
    ref_pos: torch.Tensor,
    ref_rot: torch.Tensor,
    ref_lin_vel: torch.Tensor,
    ref_ang_vel: torch.Tensor,
) -> torch.Tensor:
    """The next reference frame relative to the character, heading frame ``(N, 24 * B)``.

    Per body (24 numbers): position difference (3), rotation difference ``ref * sim^-1`` as 6-D
    (6), linear velocity difference (3), angular velocity difference (3), reference position
    relative to the simulated root (3), reference rotation as 6-D (6). Stored body-major:
    ``goal.view(N, B, 24)``.
    """
    n, b = body_pos.shape[:2]
    hq_inv = heading_quat_inverse(body_rot[:, 0])
    inv = _per_body(hq_inv, b)
    hq = quat_conj(inv)
    d_pos = quat_apply(inv, ref_pos - body_pos)
    d_rot = quat_to_sixd(quat_mul(quat_mul(inv, quat_mul(ref_rot, quat_conj(body_rot))), hq))
    d_vel = quat_apply(inv, ref_lin_vel - body_lin_vel)
    d_ang = quat_apply(inv, ref_ang_vel - body_ang_vel)
    rel_pos = quat_apply(inv, ref_pos - body_pos[:, :1])
    rel_rot = quat_to_sixd(quat_mul(inv, ref_rot))
    return torch.cat((d_pos, d_rot, d_vel, d_ang, rel_pos, rel_rot), dim=-1).reshape(n, -1)
