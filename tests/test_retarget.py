"""The generic retargeting core on synthetic sources with known answers."""

from __future__ import annotations

import pytest
import torch

from uniphys_rl.character.skeleton import BODY_NAMES, default_skeleton
from uniphys_rl.kinematics import forward_kinematics
from uniphys_rl.motion import MotionError
from uniphys_rl.motion.importers.retarget import (
    SourceMotion,
    bone_direction_error_deg,
    retarget,
)
from uniphys_rl.rotations import axis_angle_to_quat, quat_angle, quat_conj, quat_mul

IDENTITY_MAP = {n: n for n in BODY_NAMES}


def _random_motion(T=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    local = axis_angle_to_quat(0.6 * torch.randn(T, 24, 3, generator=g, dtype=torch.float64))
    root = torch.randn(T, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 1.0])
    return root, local


def _our_skeleton_as_source(root, local, frame_rot=None, scale=1.0):
    """Our own skeleton as a source; joint frames optionally rotated by a constant per joint."""
    skel = default_skeleton()
    _, world = forward_kinematics(root, local, skel)
    rest = None
    if frame_rot is not None:  # S_j(t) = G_j(t) R_j, rest pose R_j
        world = quat_mul(world, frame_rot.expand_as(world))
        rest = frame_rot
    return SourceMotion(
        names=list(BODY_NAMES),
        parents=list(skel.parents),
        offsets=scale * skel.offsets(dtype=torch.float64),
        global_rot=world,
        root_pos=scale * root,
        fps=60.0,
        rest_global_rot=rest,
    )


def _rot_err_deg(a, b):
    return float(torch.rad2deg(quat_angle(quat_mul(quat_conj(a), b))).max())


def test_identity_retarget_reproduces_the_motion():
    root, local = _random_motion()
    src = _our_skeleton_as_source(root, local)
    m = retarget(src, IDENTITY_MAP, name="self")
    assert m.fps == 60.0 and m.num_frames == 12
    assert _rot_err_deg(m.local_rot.double(), local) < 1e-3
    assert torch.allclose(m.root_pos.double(), root, atol=1e-5)
    err = bone_direction_error_deg(src, m, IDENTITY_MAP)
    assert set(err) >= {"legs", "spine", "arms", "all"} and err["all"] < 1e-2


def test_rest_frame_rotations_and_scale_are_undone():
    root, local = _random_motion(seed=1)
    frame_rot = axis_angle_to_quat(
        torch.randn(24, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    )
    src = _our_skeleton_as_source(root, local, frame_rot=frame_rot, scale=2.0)
    m = retarget(src, IDENTITY_MAP, name="scaled")
    assert m.meta["retarget_scale"] == pytest.approx(0.5)
    assert _rot_err_deg(m.local_rot.double(), local) < 1e-3
    assert torch.allclose(m.root_pos.double(), root, atol=1e-5)


def test_unmapped_bodies_keep_identity_and_bad_maps_fail():
    root, local = _random_motion(seed=2)
    src = _our_skeleton_as_source(root, local)
    jm = {k: v for k, v in IDENTITY_MAP.items() if k not in ("L_Thorax", "R_Toe")}
    m = retarget(src, jm, name="partial")
    for b in ("L_Thorax", "R_Toe"):
        assert float(quat_angle(m.local_rot[:, BODY_NAMES.index(b)]).max()) < 1e-3
    err = bone_direction_error_deg(src, m, jm)
    assert err["legs"] < 1e-2  # the R_Ankle -> R_Toe bone is gone, the rest is exact
    with pytest.raises(MotionError, match="unknown"):
        retarget(src, {"Pelvis": "nope"}, name="bad")
    with pytest.raises(MotionError, match="root"):
        retarget(src, {"L_Hip": "L_Hip"}, name="bad")


def test_source_root_above_the_pelvis():
    """The pelvis may map to a source joint below the source's root."""
    root, local = _random_motion(seed=4)
    src = _our_skeleton_as_source(root, local)
    lift = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    src.names = ["base", *src.names]
    src.parents = [-1] + [p + 1 for p in src.parents]
    src.offsets = torch.cat((torch.zeros(1, 3, dtype=torch.float64), src.offsets))
    src.offsets[1] = lift
    T = root.shape[0]
    base_rot = torch.zeros(T, 1, 4, dtype=torch.float64)
    base_rot[..., 0] = 1.0
    src.global_rot = torch.cat((base_rot, src.global_rot), dim=1)
    src.root_pos = root - lift
    m = retarget(src, IDENTITY_MAP, name="rooted")
    assert _rot_err_deg(m.local_rot.double(), local) < 1e-3
    assert torch.allclose(m.root_pos.double(), root, atol=1e-5)


def test_foot_ik_puts_the_ankle_where_the_source_has_it():
    """Other thigh/shin proportions: without IK the ankle misses, with IK it lands."""
    root, local = _random_motion(seed=5)
    src = _our_skeleton_as_source(root, local)
    for side in "LR":  # same leg length, other proportions
        k, a = BODY_NAMES.index(f"{side}_Knee"), BODY_NAMES.index(f"{side}_Ankle")
        thigh, shin = src.offsets[k].norm(), src.offsets[a].norm()
        src.offsets[k] *= (thigh + 0.1) / thigh
        src.offsets[a] *= (shin - 0.1) / shin
    ankles = [BODY_NAMES.index(n) for n in ("L_Ankle", "R_Ankle")]
    hips = [BODY_NAMES.index(n) for n in ("L_Hip", "R_Hip")]
    sp = src.joint_positions()
    want = sp[:, ankles] - sp[:, hips]
    for ik, tol in ((False, None), (True, 1e-4)):
        m = retarget(src, IDENTITY_MAP, name="ik", foot_ik=ik)
        pos, rot = forward_kinematics(m.root_pos.double(), m.local_rot.double())
        miss = float((pos[:, ankles] - pos[:, hips] - want).norm(dim=-1).max())
        assert (miss < tol) if ik else (miss > 0.02), (ik, miss)
    # the feet keep their world rotation
    _, src_rot = forward_kinematics(root, local)
    assert _rot_err_deg(rot[:, ankles], src_rot[:, ankles]) < 1e-3
