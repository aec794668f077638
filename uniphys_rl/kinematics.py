"""Forward kinematics of a :class:`~uniphys_rl.character.Skeleton` in torch, batched.

Everything is in MJCF body order and follows MuJoCo's conventions, so that the results equal
MuJoCo's ``xpos`` / ``xquat`` / body velocities for the same ``qpos`` / ``qvel``:

* ``root_pos (..., 3)``, ``root_rot (..., 4)`` (wxyz) and ``dof_pos (..., 69)`` make ``qpos``.
* ``root_lin_vel (..., 3)`` and ``root_ang_vel (..., 3)`` are in the **world** frame here;
  MuJoCo's free-joint ``qvel[3:6]`` is the angular velocity in the root's *body* frame
  (:func:`qvel_from_state` converts).
* ``dof_vel (..., 69)`` are hinge rates (the time derivatives of the Euler angles).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

from .character.skeleton import FOOT_BODIES, NUM_DOFS, Skeleton, default_skeleton
from .rotations import (
    euler_xyz_to_quat,
    quat_apply,
    quat_apply_inverse,
    quat_mul,
    quat_to_euler_xyz,
    wrap_angle,
)

__all__ = [
    "SkeletonTensors",
    "skeleton_tensors",
    "forward_kinematics",
    "velocity_kinematics",
    "local_rot_from_dof",
    "dof_from_local_rot",
    "qpos_from_state",
    "qvel_from_state",
    "state_from_qpos",
    "foot_points",
    "lowest_foot_height",
]


class SkeletonTensors:
    """Cached tensors of a skeleton on one device/dtype: offsets, parents, foot corners."""

    def __init__(self, skeleton: Skeleton, dtype=torch.float32, device=None):
        self.skeleton = skeleton
        self.parents = skeleton.parents
        self.offsets = skeleton.offsets(dtype=dtype, device=device)  # (B, 3)
        self.foot_ids = skeleton.indices(FOOT_BODIES)
        corners = []
        for name in FOOT_BODIES:
            g = skeleton.bodies[skeleton.index(name)].geom
            if g.kind != "box":
                raise ValueError(f"foot body {name} must have a box geom, got {g.kind}")
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
            corners.append(np.asarray(g.pos) + signs * np.asarray(g.size))
        self.foot_corners = torch.tensor(np.stack(corners), dtype=dtype, device=device)  # (4, 8, 3)
        parents = np.asarray(self.parents)
        depth = np.zeros(len(parents), dtype=np.int64)
        for i, p in enumerate(parents):
            depth[i] = 0 if p < 0 else depth[p] + 1
        # bodies grouped by depth: FK runs one batched step per tree level, not per body
        self.levels = [
            (
                torch.tensor(np.flatnonzero(depth == d), device=device),
                torch.tensor(parents[depth == d], device=device),
            )
            for d in range(1, int(depth.max()) + 1)
        ]
        self.parent_ids = torch.tensor(parents[1:], device=device)
        # ancestors[j, k] = 1 if non-root body k is on the path from the root to body j (k <= j)
        anc = np.zeros((len(parents), len(parents) - 1))
        for j in range(1, len(parents)):
            k = j
            while k > 0:
                anc[j, k - 1] = 1.0
                k = parents[k]
        self.ancestors = torch.tensor(anc, dtype=dtype, device=device)  # (B, B-1)


@lru_cache(maxsize=32)
def _cached(skeleton: Skeleton, dtype: torch.dtype, device: str) -> SkeletonTensors:
    return SkeletonTensors(skeleton, dtype=dtype, device=torch.device(device))


def skeleton_tensors(
    skeleton: Skeleton | SkeletonTensors | None, like: torch.Tensor
) -> SkeletonTensors:
    """The cached :class:`SkeletonTensors` for ``skeleton`` on ``like``'s device and dtype.

    A :class:`SkeletonTensors` is returned as it is (it must be on ``like``'s device and dtype):
    what code traced by ``torch.compile`` passes, since the cache lookup cannot be traced.
    """
    if isinstance(skeleton, SkeletonTensors):
        return skeleton
    return _cached(skeleton or default_skeleton(), like.dtype, str(like.device))


def local_rot_from_dof(root_rot: torch.Tensor, dof_pos: torch.Tensor) -> torch.Tensor:
    """Local body rotations ``(..., 24, 4)`` from the root rotation and hinge angles ``(..., 69)``.

    Entry 0 is the root's world rotation; entry ``i`` the rotation of body ``i`` in its parent.
    """
    joints = euler_xyz_to_quat(dof_pos.reshape(*dof_pos.shape[:-1], -1, 3))
    return torch.cat((root_rot[..., None, :], joints), dim=-2)


def forward_kinematics(
    root_pos: torch.Tensor,
    local_rot: torch.Tensor,
    skeleton: Skeleton | SkeletonTensors | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """World body positions and rotations.

    Args:
        root_pos: ``(..., 3)`` world position of the root body origin.
        local_rot: ``(..., B, 4)`` local rotations (entry 0: the root's world rotation).
        skeleton: the body tree (default: the built-in body).

    Returns:
        ``body_pos (..., B, 3)`` and ``body_rot (..., B, 4)`` in the world frame.
    """
    st = skeleton_tensors(skeleton, root_pos)
    rot = local_rot.clone()
    for ids, parents in st.levels:
        rot[..., ids, :] = quat_mul(rot[..., parents, :], local_rot[..., ids, :])
    # position of each body = root + sum over its ancestors k of R_parent(k) * offset_k
    steps = quat_apply(rot[..., st.parent_ids, :], st.offsets[1:].expand(*rot.shape[:-2], -1, 3))
    pos = root_pos[..., None, :] + torch.einsum("jk,...kc->...jc", st.ancestors, steps)
    return pos, rot


def velocity_kinematics(
    body_pos: torch.Tensor,
    body_rot: torch.Tensor,
    dof_pos: torch.Tensor,
    root_lin_vel: torch.Tensor,
    root_ang_vel: torch.Tensor,
    dof_vel: torch.Tensor,
    skeleton: Skeleton | SkeletonTensors | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """World linear and angular velocities of every body origin (as MuJoCo's body velocities).

    Args:
        body_pos, body_rot: ``(..., B, 3)`` / ``(..., B, 4)`` from :func:`forward_kinematics`.
        dof_pos, dof_vel: ``(..., 69)`` hinge angles and rates.
        root_lin_vel, root_ang_vel: ``(..., 3)`` world-frame root velocities.

    Returns:
        ``body_lin_vel (..., B, 3)`` and ``body_ang_vel (..., B, 3)``.
    """
    st = skeleton_tensors(skeleton, body_pos)
    a = dof_pos.reshape(*dof_pos.shape[:-1], -1, 3)
    r0, r1, r2 = dof_vel.reshape(*dof_vel.shape[:-1], -1, 3).unbind(-1)
    cos, sin = torch.cos(a[..., :2]), torch.sin(a[..., :2])
    ca, cb = cos.unbind(-1)
    sa, sb = sin.unbind(-1)
    # hinge axes of every joint in its parent's frame: x, Rx(a) y = (0, ca, sa) and
    # Rx(a) Ry(b) z = (sb, -sa cb, ca cb), weighted by the hinge rates
    w_rel = torch.stack((r0 + r2 * sb, r1 * ca - r2 * (sa * cb), r1 * sa + r2 * (ca * cb)), -1)
    # world angular velocity of each joint relative to its parent, summed over ancestors
    dw = quat_apply(body_rot[..., st.parent_ids, :], w_rel)  # (..., B-1, 3)
    ang = root_ang_vel[..., None, :] + torch.einsum("jk,...kc->...jc", st.ancestors, dw)
    # v_j = v_parent + w_parent x (p_j - p_parent), summed over ancestors
    dv = torch.linalg.cross(
        ang[..., st.parent_ids, :], body_pos[..., 1:, :] - body_pos[..., st.parent_ids, :], dim=-1
    )
    lin = root_lin_vel[..., None, :] + torch.einsum("jk,...kc->...jc", st.ancestors, dv)
    return lin, ang


def dof_from_local_rot(local_rot: torch.Tensor, time_dim: int | None = None) -> torch.Tensor:
    """Hinge angles ``(..., 69)`` that reproduce local joint rotations ``(..., 24, 4)``.

    Each rotation has two intrinsic-XYZ Euler solutions; without ``time_dim`` the one with the
    smaller ``|a| + |c|`` is taken (so a bent knee is a large y angle, not a flipped triple).
    With ``time_dim`` (a sequence), the first frame is chosen that way and each later frame takes
    the solution closest to the previous one, then angles are unwrapped, so that the DoF
    trajectory is continuous and can be differentiated.
    """
    e1 = quat_to_euler_xyz(local_rot[..., 1:, :])  # (..., 23, 3), b in [-pi/2, pi/2]
    b2 = torch.where(e1[..., 1] >= 0, math.pi - e1[..., 1], -math.pi - e1[..., 1])
    e2 = torch.stack((wrap_angle(e1[..., 0] + math.pi), b2, wrap_angle(e1[..., 2] + math.pi)), -1)
    if time_dim is None:
        c1 = e1[..., 0].abs() + e1[..., 2].abs()
        c2 = e2[..., 0].abs() + e2[..., 2].abs()
        e = torch.where((c2 < c1)[..., None], e2, e1)
        return e.flatten(-2)
    e1 = e1.movedim(time_dim, 0)
    e2 = e2.movedim(time_dim, 0)
    out = torch.empty_like(e1)
    c1 = e1[0, ..., 0].abs() + e1[0, ..., 2].abs()
    c2 = e2[0, ..., 0].abs() + e2[0, ..., 2].abs()
    out[0] = torch.where((c2 < c1)[..., None], e2[0], e1[0])
    for t in range(1, e1.shape[0]):
        prev = out[t - 1]
        # bring both candidates to the 2*pi branch nearest the previous frame
        a1 = prev + wrap_angle(e1[t] - prev)
        a2 = prev + wrap_angle(e2[t] - prev)
        d1 = (a1 - prev).abs().sum(-1)
        d2 = (a2 - prev).abs().sum(-1)
        out[t] = torch.where((d2 < d1)[..., None], a2, a1)
    return out.movedim(0, time_dim).flatten(-2)


def qpos_from_state(
    root_pos: torch.Tensor, root_rot: torch.Tensor, dof_pos: torch.Tensor
) -> torch.Tensor:
    """MuJoCo ``qpos (..., 76)``."""
    return torch.cat((root_pos, root_rot, dof_pos), dim=-1)


def qvel_from_state(
    root_rot: torch.Tensor,
    root_lin_vel: torch.Tensor,
    root_ang_vel: torch.Tensor,
    dof_vel: torch.Tensor,
) -> torch.Tensor:
    """MuJoCo ``qvel (..., 75)``: the free joint's angular velocity goes into the body frame."""
    return torch.cat((root_lin_vel, quat_apply_inverse(root_rot, root_ang_vel), dof_vel), dim=-1)


def state_from_qpos(qpos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split ``qpos (..., 76)`` into ``root_pos (..., 3)``, ``root_rot (..., 4)``, ``dof_pos (..., 69)``."""
    if qpos.shape[-1] != 7 + NUM_DOFS:
        raise ValueError(f"qpos must have {7 + NUM_DOFS} numbers, got {qpos.shape[-1]}")
    return qpos[..., :3], qpos[..., 3:7], qpos[..., 7:]


def foot_points(
    body_pos: torch.Tensor,
    body_rot: torch.Tensor,
    skeleton: Skeleton | SkeletonTensors | None = None,
) -> torch.Tensor:
    """World positions of the 8 corners of each foot box ``(..., 4, 8, 3)``.

    Feet in order ``FOOT_BODIES`` = (L_Ankle, L_Toe, R_Ankle, R_Toe).
    """
    st = skeleton_tensors(skeleton, body_pos)
    p = body_pos[..., st.foot_ids, :]  # (..., 4, 3)
    q = body_rot[..., st.foot_ids, :]  # (..., 4, 4)
    corners = st.foot_corners  # (4, 8, 3)
    return p[..., None, :] + quat_apply(
        q[..., None, :].expand(*q.shape[:-1], 8, 4), corners.expand(*q.shape[:-2], 4, 8, 3)
    )


def lowest_foot_height(
    body_pos: torch.Tensor,
    body_rot: torch.Tensor,
    skeleton: Skeleton | SkeletonTensors | None = None,
) -> torch.Tensor:
    """Height of the lowest corner of each foot box ``(..., 4)`` (L_Ankle, L_Toe, R_Ankle, R_Toe)."""
    return foot_points(body_pos, body_rot, skeleton)[..., 2].amin(-1)
