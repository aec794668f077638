"""Clip-level processing: resampling, ground correction, heading, and MuJoCo-ready frames.

All functions take and return :class:`~uniphys_rl.motion.clip.Motion` objects (new ones; inputs
are never modified) except :func:`motion_frames`, which turns a clip into the per-frame state
that the motion library stores.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from ..character.skeleton import Skeleton
from ..kinematics import dof_from_local_rot, forward_kinematics, lowest_foot_height
from ..rotations import angular_velocity, quat_apply, quat_from_yaw, quat_mul, quat_normalize, slerp
from .clip import Motion

__all__ = [
    "resample",
    "ground_offset",
    "ground_correct",
    "rotate_heading",
    "recenter_xy",
    "motion_frames",
    "FRAME_KEYS",
    "prepare",
]

# per-frame keys the motion library stores, with their widths
FRAME_KEYS: dict[str, int] = {
    "root_pos": 3,
    "root_rot": 4,
    "dof_pos": 69,
    "root_lin_vel": 3,
    "root_ang_vel": 3,
    "dof_vel": 69,
}


def resample(motion: Motion, fps: float = 30.0) -> Motion:
    """Resample to ``fps`` (lerp positions, slerp rotations) over the same duration."""
    if abs(motion.fps - fps) < 1e-6:
        return motion
    T = motion.num_frames
    duration = (T - 1) / motion.fps
    n_new = int(round(duration * fps)) + 1
    t = torch.arange(n_new, dtype=torch.float64) / fps
    f = (t * motion.fps).clamp(0, T - 1)
    f0 = f.floor().long().clamp(max=T - 1)
    f1 = (f0 + 1).clamp(max=T - 1)
    a = (f - f0.double()).to(motion.root_pos.dtype)
    root = motion.root_pos[f0] * (1 - a[:, None]) + motion.root_pos[f1] * a[:, None]
    rot = slerp(motion.local_rot[f0], motion.local_rot[f1], a[:, None, None])
    meta = dict(motion.meta, source_fps=motion.meta.get("source_fps", motion.fps))
    return replace(motion, root_pos=root, local_rot=rot, fps=float(fps), meta=meta)


def ground_offset(motion: Motion, skeleton: Skeleton | None = None) -> float:
    """Height of the lowest foot point over the whole clip (m)."""
    body_pos, body_rot = forward_kinematics(motion.root_pos, motion.local_rot, skeleton)
    return float(lowest_foot_height(body_pos, body_rot, skeleton).min())


def ground_correct(motion: Motion, skeleton: Skeleton | None = None) -> Motion:
    """Shift the clip vertically so that its lowest foot point over the clip is on the floor."""
    dz = ground_offset(motion, skeleton)
    root = motion.root_pos.clone()
    root[:, 2] -= dz
    return replace(motion, root_pos=root, meta=dict(motion.meta, ground_shift_m=-dz))


def rotate_heading(motion: Motion, yaw: float, pivot_first_frame: bool = True) -> Motion:
    """Rotate the whole clip about the vertical axis by ``yaw`` radians.

    Rotates about the first frame's root (``pivot_first_frame``) or the world origin.
    """
    q = quat_from_yaw(torch.tensor(yaw, dtype=motion.root_pos.dtype))
    pivot = (
        motion.root_pos[0].clone()
        if pivot_first_frame
        else torch.zeros(3, dtype=motion.root_pos.dtype)
    )
    pivot[2] = 0
    root = quat_apply(q.expand(motion.num_frames, 4), motion.root_pos - pivot) + pivot
    rot = motion.local_rot.clone()
    rot[:, 0] = quat_mul(q.expand(motion.num_frames, 4), rot[:, 0])
    return replace(motion, root_pos=root, local_rot=rot)


def recenter_xy(motion: Motion) -> Motion:
    """Translate horizontally so that the first frame's root is above the world origin."""
    root = motion.root_pos.clone()
    root[:, :2] -= root[0, :2].clone()
    return replace(motion, root_pos=root)


def _gradient(x: torch.Tensor, dt: float) -> torch.Tensor:
    """Central differences along dim 0, one-sided at the ends (as ``numpy.gradient``)."""
    out = torch.empty_like(x)
    out[1:-1] = (x[2:] - x[:-2]) / (2 * dt)
    out[0] = (x[1] - x[0]) / dt
    out[-1] = (x[-1] - x[-2]) / dt
    return out


def motion_frames(motion: Motion) -> dict[str, torch.Tensor]:
    """Per-frame MuJoCo-ready state of a clip, float32, keys of :data:`FRAME_KEYS`.

    ``dof_pos`` are intrinsic-XYZ hinge angles chosen continuous over time, so ``dof_vel`` (their
    central differences) has no 2*pi jumps. Root velocities are in the world frame.
    """
    motion.validate()
    dt = 1.0 / motion.fps
    rot = quat_normalize(motion.local_rot.double())
    root_pos = motion.root_pos.double()
    dof_pos = dof_from_local_rot(rot, time_dim=0)
    root_rot = rot[:, 0]
    # one sign for the root quaternion over time (q and -q are the same rotation)
    for t in range(1, root_rot.shape[0]):
        if (root_rot[t] * root_rot[t - 1]).sum() < 0:
            root_rot[t] = -root_rot[t]
    out = {
        "root_pos": root_pos,
        "root_rot": root_rot,
        "dof_pos": dof_pos,
        "root_lin_vel": _gradient(root_pos, dt),
        "root_ang_vel": angular_velocity(root_rot, dt, dim=0),
        "dof_vel": _gradient(dof_pos, dt),
    }
    return {k: v.float().contiguous() for k, v in out.items()}


def prepare(
    motion: Motion,
    fps: float = 30.0,
    skeleton: Skeleton | None = None,
    fix_ground: bool = True,
    heading: float | None = None,
) -> Motion:
    """The standard pipeline before a clip enters a library: resample, heading, ground."""
    m = resample(motion.validate(), fps)
    if heading is not None:
        m = rotate_heading(m, heading)
    if fix_ground:
        m = ground_correct(m, skeleton)
    return m
