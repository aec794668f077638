"""Batched rotation utilities in torch.

Convention (one for the whole project, the same as MuJoCo's):

* Quaternions are ``(..., 4)`` tensors ordered ``(w, x, y, z)``, Hamilton product, unit norm,
  and represent *active* rotations: ``quat_apply(q, v)`` rotates the vector ``v``.
* Composition ``quat_mul(a, b)`` means "first ``b`` then ``a``" (as matrices ``A @ B``).
  A child's world rotation is ``quat_mul(parent_world, child_local)``.
* Rotation matrices are ``(..., 3, 3)`` acting on column vectors.
* 6-D rotations (Zhou et al. 2019) are the first two *columns* of the matrix, concatenated:
  ``(..., 6) = [R[:, 0], R[:, 1]]``.
* Euler angles are intrinsic X-Y-Z: ``R = Rx(a) @ Ry(b) @ Rz(c)``, which is exactly what three
  sequential MuJoCo hinges on the x, y and z axes of a body produce.
* Heading (yaw) is the angle of the rotated x axis in the world xy plane (Z-up world).

Every function accepts any leading batch shape.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "quat_identity",
    "quat_normalize",
    "quat_mul",
    "quat_conj",
    "quat_apply",
    "quat_apply_inverse",
    "quat_to_matrix",
    "matrix_to_quat",
    "axis_angle_to_quat",
    "quat_to_axis_angle",
    "quat_from_two_vectors",
    "quat_angle",
    "quat_positive_w",
    "matrix_to_sixd",
    "sixd_to_matrix",
    "quat_to_sixd",
    "sixd_to_quat",
    "euler_xyz_to_quat",
    "quat_to_euler_xyz",
    "euler_xyz_to_matrix",
    "slerp",
    "quat_from_yaw",
    "heading_angle",
    "heading_quat",
    "heading_quat_inverse",
    "angular_velocity",
    "xyzw_to_wxyz",
    "wxyz_to_xyzw",
    "wrap_angle",
]

_EPS = 1e-8


def quat_identity(shape: tuple[int, ...] = (), dtype=torch.float32, device=None) -> torch.Tensor:
    """Identity quaternions of shape ``(*shape, 4)``."""
    q = torch.zeros(*shape, 4, dtype=dtype, device=device)
    q[..., 0] = 1.0
    return q


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """Unit-norm quaternions ``(..., 4)``."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def quat_positive_w(q: torch.Tensor) -> torch.Tensor:
    """The same rotations with ``w >= 0`` (a canonical sign)."""
    return torch.where(q[..., :1] < 0, -q, q)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions (broadcasting)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (the inverse of a unit quaternion)."""
    return torch.cat((q[..., :1], -q[..., 1:]), dim=-1)


def quat_apply(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_apply_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors by the inverse of ``q`` (world -> local)."""
    return quat_apply(quat_conj(q), v)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` -> ``(..., 3, 3)``."""
    q = quat_normalize(q)
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = torch.stack(
        (
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ),
        dim=-1,
    )  # fmt: skip
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrices -> ``(..., 4)`` unit quaternions with ``w >= 0``.

    Uses the numerically stable branch selection (largest diagonal term).
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    cands = torch.stack(
        (
            torch.stack((1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01), -1),
            torch.stack((m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20), -1),
            torch.stack((m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21), -1),
            torch.stack((m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22), -1),
        ),
        dim=-2,
    )  # (..., 4, 4): row k is 4*q_k*q (up to scale) for branch k
    diag = torch.stack((m00 + m11 + m22, m00, m11, m22), -1)
    best = diag.argmax(-1, keepdim=True)
    q = torch.gather(cands, -2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    return quat_positive_w(quat_normalize(q))


def axis_angle_to_quat(aa: torch.Tensor) -> torch.Tensor:
    """Axis-angle (rotation vectors) ``(..., 3)`` -> quaternions ``(..., 4)``."""
    angle = aa.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(half)/angle, with its Taylor expansion near zero
    small = angle < 1e-6
    k = torch.where(small, 0.5 - angle**2 / 48.0, torch.sin(half) / angle.clamp_min(1e-12))
    return torch.cat((torch.cos(half), aa * k), dim=-1)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Quaternions ``(..., 4)`` -> rotation vectors ``(..., 3)`` with angle in ``[0, pi]``."""
    q = quat_positive_w(quat_normalize(q))
    s = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    small = s < 1e-6
    k = torch.where(small, 2.0 / q[..., :1].clamp_min(_EPS), angle / s.clamp_min(1e-12))
    return q[..., 1:] * k


def quat_angle(q: torch.Tensor) -> torch.Tensor:
    """Rotation angle in ``[0, pi]`` of quaternions ``(..., 4)`` -> ``(...)``."""
    q = quat_normalize(q)
    return 2.0 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


def quat_from_two_vectors(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The minimal rotation taking direction ``a`` to direction ``b`` (both ``(..., 3)``)."""
    a = F.normalize(a, dim=-1)
    b = F.normalize(b, dim=-1)
    dot = (a * b).sum(-1, keepdim=True)
    axis = torch.linalg.cross(a, b, dim=-1)
    q = torch.cat((1.0 + dot, axis), dim=-1)
    # antiparallel: rotate by pi about any axis orthogonal to a
    anti = (1.0 + dot).squeeze(-1) < 1e-6
    if anti.any():
        ortho = torch.linalg.cross(
            a, torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a), dim=-1
        )
        alt = torch.linalg.cross(
            a, torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a), dim=-1
        )
        ortho = torch.where(ortho.norm(dim=-1, keepdim=True) < 1e-6, alt, ortho)
        q_pi = torch.cat((torch.zeros_like(dot), F.normalize(ortho, dim=-1)), dim=-1)
        q = torch.where(anti[..., None], q_pi, q)
    return quat_normalize(q)


def matrix_to_sixd(m: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` -> ``(..., 6)``: the first two columns."""
    return torch.cat((m[..., :, 0], m[..., :, 1]), dim=-1)


def sixd_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` -> ``(..., 3, 3)`` by Gram-Schmidt (any 6 numbers give a rotation)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def quat_to_sixd(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` -> ``(..., 6)``."""
    return matrix_to_sixd(quat_to_matrix(q))


def sixd_to_quat(d6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` -> ``(..., 4)``."""
    return matrix_to_quat(sixd_to_matrix(d6))


def _axis_quat(angle: torch.Tensor, axis: int) -> torch.Tensor:
    half = 0.5 * angle
    zero = torch.zeros_like(half)
    parts = [torch.cos(half), zero, zero, zero]
    parts[1 + axis] = torch.sin(half)
    return torch.stack(parts, dim=-1)


def euler_xyz_to_quat(euler: torch.Tensor) -> torch.Tensor:
    """Intrinsic XYZ Euler angles ``(..., 3)`` (radians) -> quaternions ``(..., 4)``.

    ``q = qx(a) * qy(b) * qz(c)``: the rotation of a MuJoCo body whose three hinges on its
    x, y and z axes (declared in that order) are at ``(a, b, c)``.
    """
    half = 0.5 * euler
    ca, cb, cc = torch.cos(half).unbind(-1)
    sa, sb, sc = torch.sin(half).unbind(-1)
    # qx(a) * qy(b) * qz(c) with the zero terms of the two Hamilton products left out: the
    # same products and sums, so bitwise the same as composing the axis quaternions
    w, x, y, z = ca * cb, sa * cb, ca * sb, sa * sb
    return torch.stack((w * cc - z * sc, x * cc + y * sc, y * cc - x * sc, w * sc + z * cc), -1)


def euler_xyz_to_matrix(euler: torch.Tensor) -> torch.Tensor:
    """Intrinsic XYZ Euler angles ``(..., 3)`` -> ``(..., 3, 3)``."""
    return quat_to_matrix(euler_xyz_to_quat(euler))


def quat_to_euler_xyz(q: torch.Tensor) -> torch.Tensor:
    """Quaternions ``(..., 4)`` -> intrinsic XYZ Euler angles ``(..., 3)``.

    Returns the principal solution with ``b`` in ``[-pi/2, pi/2]``; every rotation has a
    second solution ``(a + pi, pi - b, c + pi)``. :func:`uniphys_rl.kinematics.dof_from_local_rot`
    chooses between the two for continuity over time.
    """
    m = quat_to_matrix(q)
    sb = m[..., 0, 2].clamp(-1.0, 1.0)
    b = torch.asin(sb)
    a = torch.atan2(-m[..., 1, 2], m[..., 2, 2])
    c = torch.atan2(-m[..., 0, 1], m[..., 0, 0])
    # gimbal lock (cos b ~ 0): put the whole remaining rotation on a, c = 0
    lock = (1.0 - sb.abs()) < 1e-7
    if lock.any():
        a_lock = torch.atan2(m[..., 2, 1], m[..., 1, 1])
        a = torch.where(lock, a_lock, a)
        c = torch.where(lock, torch.zeros_like(c), c)
    return torch.stack((a, b, c), dim=-1)


def slerp(q0: torch.Tensor, q1: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Spherical linear interpolation along the shorter arc.

    Args:
        q0, q1: ``(..., 4)`` unit quaternions.
        t: blend in ``[0, 1]``, a float or a tensor broadcastable to ``(..., 1)``.
    """
    if not torch.is_tensor(t):
        t = torch.tensor(t, dtype=q0.dtype, device=q0.device)
    if t.dim() < q0.dim():
        t = t.reshape(*t.shape, *([1] * (q0.dim() - t.dim())))
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = sin_theta < 1e-5
    w0 = torch.where(near, 1.0 - t, torch.sin((1.0 - t) * theta) / sin_theta.clamp_min(1e-12))
    w1 = torch.where(near, t, torch.sin(t * theta) / sin_theta.clamp_min(1e-12))
    return quat_normalize(w0 * q0 + w1 * q1)


def quat_from_yaw(yaw: torch.Tensor) -> torch.Tensor:
    """Rotations about world z by ``yaw (...)`` radians -> ``(..., 4)``."""
    return _axis_quat(yaw, 2)


def heading_angle(q: torch.Tensor) -> torch.Tensor:
    """Yaw ``(...)`` of rotations ``(..., 4)``: the angle of the rotated x axis in the xy plane."""
    w, x, y, z = q.unbind(-1)
    # rotated x axis = first column of the matrix
    fx = 1 - 2 * (y * y + z * z)
    fy = 2 * (x * y + w * z)
    return torch.atan2(fy, fx)


def heading_quat(q: torch.Tensor) -> torch.Tensor:
    """The yaw-only part of ``q`` as a quaternion ``(..., 4)``."""
    return quat_from_yaw(heading_angle(q))


def heading_quat_inverse(q: torch.Tensor) -> torch.Tensor:
    """The inverse yaw rotation: maps world vectors into the heading frame of ``q``."""
    return quat_from_yaw(-heading_angle(q))


def angular_velocity(q: torch.Tensor, dt: float, dim: int = 0) -> torch.Tensor:
    """World-frame angular velocity of a rotation sequence, by central differences.

    Args:
        q: ``(..., T, ..., 4)`` unit quaternions along ``dim`` (T >= 2).
        dt: time between samples in seconds.
        dim: the time dimension.

    Returns:
        ``(..., T, ..., 3)`` angular velocities (rad/s) in the world frame; one-sided
        differences at both ends.
    """
    q = q.movedim(dim, 0)
    if q.shape[0] < 2:
        return torch.zeros(*q.shape[:-1], 3, dtype=q.dtype, device=q.device).movedim(0, dim)
    # forward differences between consecutive samples, world frame: dq = q1 * q0^-1
    dq = quat_mul(q[1:], quat_conj(q[:-1]))
    w = quat_to_axis_angle(dq) / dt  # (T-1, ..., 3) velocity over each interval
    out = torch.empty(*q.shape[:-1], 3, dtype=q.dtype, device=q.device)
    out[0] = w[0]
    out[-1] = w[-1]
    if q.shape[0] > 2:
        out[1:-1] = 0.5 * (w[1:] + w[:-1])
    return out.movedim(0, dim)


def xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    """Reorder ``(x, y, z, w)`` quaternions (poselib, Isaac Gym, SciPy) to ours."""
    return torch.cat((q[..., 3:], q[..., :3]), dim=-1)


def wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    """Reorder our ``(w, x, y, z)`` quaternions to ``(x, y, z, w)``."""
    return torch.cat((q[..., 1:], q[..., :1]), dim=-1)


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``(-pi, pi]``."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi
