"""Observation terms as pure tensor functions (PHC-style, ``docs/DESIGN.md`` section 3).

All inputs are world-frame body states in MJCF order:
``body_pos (N, B, 3)``, ``body_rot (N, B, 4)`` (wxyz), ``body_lin_vel (N, B, 3)``,
``body_ang_vel (N, B, 3)``. "Heading frame" = the world rotated by minus the root's yaw, so the
character faces +x; z stays vertical.
"""

from __future__ import annotations

import torch

from ..rotations import quat_conj, quat_mul, quat_to_sixd

__all__ = ["proprioception", "tracking_goal", "PROPRIO_DIM", "goal_dim"]


def _heading_cos_sin(root_rot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine and sine ``(N,)`` of the heading of ``root_rot (N, 4)`` (the yaw of its rotated x
    axis; 0 where that axis is vertical, as ``atan2(0, 0)``)."""
    w, x, y, z = root_rot.unbind(-1)
    fx = 1 - 2 * (y * y + z * z)
    fy = 2 * (x * y + w * z)
    r = torch.hypot(fx, fy)
    ok = r > 1e-12
    r = r.clamp_min(1e-12)
    return torch.where(ok, fx / r, torch.ones_like(r)), torch.where(ok, fy / r, torch.zeros_like(r))


def _to_heading(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """World vectors ``v (N, K, 3)`` in the heading frame: rotated by minus the yaw whose
    cosine and sine are ``(N,)`` (what ``quat_apply(heading_quat_inverse(root_rot), v)`` does)."""
    c, s = cos[:, None], sin[:, None]
    x, y, z = v.unbind(-1)
    return torch.stack((c * x + s * y, c * y - s * x, z), -1)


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
    cos, sin = _heading_cos_sin(body_rot[:, 0])
    # every vector, and the first two columns of every rotation, in one rotation to the heading
    # frame: sixd(q_inv_heading * q) is the heading rotation of sixd(q)'s two columns
    vecs = torch.cat(
        (
            body_pos - body_pos[:, :1],
            body_lin_vel,
            body_ang_vel,
            quat_to_sixd(body_rot).view(n, 2 * b, 3),
        ),
        dim=1,
    )
    local_pos, lin, ang, local_rot = _to_heading(vecs, cos, sin).split((b, b, b, 2 * b), dim=1)
    return torch.cat(
        (
            body_pos[:, 0, 2:3],
            local_pos[:, 1:].reshape(n, -1),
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
    cos, sin = _heading_cos_sin(body_rot[:, 0])
    # the rotation difference conjugated by the heading rotation: its vector part rotated
    d_quat = quat_mul(ref_rot, quat_conj(body_rot))
    vecs = torch.cat(
        (
            ref_pos - body_pos,
            ref_lin_vel - body_lin_vel,
            ref_ang_vel - body_ang_vel,
            ref_pos - body_pos[:, :1],
            d_quat[..., 1:],
            quat_to_sixd(ref_rot).view(n, 2 * b, 3),
        ),
        dim=1,
    )
    d_pos, d_vel, d_ang, rel_pos, d_vec, rel_rot = _to_heading(vecs, cos, sin).split(
        (b, b, b, b, b, 2 * b), dim=1
    )
    d_rot = quat_to_sixd(torch.cat((d_quat[..., :1], d_vec), dim=-1))
    rel_rot = rel_rot.reshape(n, b, 6)
    return torch.cat((d_pos, d_rot, d_vel, d_ang, rel_pos, rel_rot), dim=-1).reshape(n, -1)
