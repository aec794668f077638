import math

import mujoco
import numpy as np
import pytest
import torch

from uniphys_rl.character import build_model
from uniphys_rl.kinematics import (
    dof_from_local_rot,
    forward_kinematics,
    local_rot_from_dof,
    lowest_foot_height,
    qpos_from_state,
    qvel_from_state,
    velocity_kinematics,
)
from uniphys_rl.rotations import quat_normalize, quat_positive_w


@pytest.fixture(scope="module")
def model():
    return build_model()


def _random_state(g, dtype=torch.float64):
    root_pos = torch.randn(3, generator=g, dtype=dtype)
    root_rot = quat_normalize(torch.randn(4, generator=g, dtype=dtype))
    dof_pos = (torch.rand(69, generator=g, dtype=dtype) * 2 - 1) * 2.5
    return root_pos, root_rot, dof_pos


@pytest.mark.parametrize("seed", range(5))
def test_fk_matches_mujoco(model, seed):
    g = torch.Generator().manual_seed(seed)
    data = mujoco.MjData(model)
    root_pos, root_rot, dof_pos = _random_state(g)
    data.qpos[:] = qpos_from_state(root_pos, root_rot, dof_pos).numpy()
    mujoco.mj_kinematics(model, data)
    body_pos, body_rot = forward_kinematics(root_pos, local_rot_from_dof(root_rot, dof_pos))
    assert np.abs(body_pos.numpy() - data.xpos[1:]).max() < 1e-4
    q, xq = body_rot.numpy(), data.xquat[1:]
    sign = np.sign((q * xq).sum(-1, keepdims=True))
    assert np.abs(q - sign * xq).max() < 1e-4
    # float32 too, at the stated tolerance
    bp32, _ = forward_kinematics(
        root_pos.float(), local_rot_from_dof(root_rot.float(), dof_pos.float())
    )
    assert np.abs(bp32.numpy() - data.xpos[1:]).max() < 1e-4


def test_velocity_kinematics_matches_mujoco(model):
    """Body velocities equal MuJoCo's finite-difference motion of xpos under qvel."""
    g = torch.Generator().manual_seed(7)
    data = mujoco.MjData(model)
    root_pos, root_rot, dof_pos = _random_state(g)
    lin = torch.randn(3, generator=g, dtype=torch.float64)
    ang = torch.randn(3, generator=g, dtype=torch.float64)
    dof_vel = torch.randn(69, generator=g, dtype=torch.float64)
    qpos = qpos_from_state(root_pos, root_rot, dof_pos).numpy()
    qvel = qvel_from_state(root_rot, lin, ang, dof_vel).numpy()
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    mujoco.mj_forward(model, data)
    bp, br = forward_kinematics(root_pos, local_rot_from_dof(root_rot, dof_pos))
    v, w = velocity_kinematics(bp, br, dof_pos, lin, ang, dof_vel)
    # angular velocities: MuJoCo's own (rotation part of the body velocity)
    v6 = np.zeros(6)
    for i in range(24):
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, i + 1, v6, 0)
        assert np.abs(v6[:3] - w[i].numpy()).max() < 1e-8
    # linear velocities of body origins: central differences of MuJoCo's xpos
    h = 1e-6
    pos = []
    for s in (-h, h):
        d2 = mujoco.MjData(model)
        d2.qpos[:] = qpos
        mujoco.mj_integratePos(model, d2.qpos, qvel, s)
        mujoco.mj_kinematics(model, d2)
        pos.append(d2.xpos[1:].copy())
    fd = (pos[1] - pos[0]) / (2 * h)
    assert np.abs(fd - v.numpy()).max() < 1e-5


def test_dof_from_local_rot_round_trip_and_branch():
    g = torch.Generator().manual_seed(3)
    lr = quat_normalize(torch.randn(50, 24, 4, generator=g, dtype=torch.float64))
    dof = dof_from_local_rot(lr)
    back = local_rot_from_dof(lr[:, 0], dof)
    assert torch.allclose(quat_positive_w(back[:, 1:]), quat_positive_w(lr[:, 1:]), atol=1e-9)
    # a knee bent by 2.2 rad about y is a y angle, not a flipped triple
    bent = torch.zeros(1, 69, dtype=torch.float64)
    bent[0, 4] = 2.2  # L_Knee_y
    lr_b = local_rot_from_dof(torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64), bent)
    assert torch.allclose(dof_from_local_rot(lr_b), bent, atol=1e-9)


def test_dof_sequence_is_continuous():
    # a knee flexing smoothly through pi/2 and beyond: angles stay continuous
    t = torch.linspace(0, 2.6, 80, dtype=torch.float64)
    dof = torch.zeros(80, 69, dtype=torch.float64)
    dof[:, 4] = t
    dof[:, 3] = 0.2 * torch.sin(3 * t)
    root = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(80, 4)
    got = dof_from_local_rot(local_rot_from_dof(root, dof), time_dim=0)
    assert (got[1:] - got[:-1]).abs().max() < 0.2
    assert torch.allclose(got, dof, atol=1e-7)


def test_lowest_foot_height_at_rest(model):
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    root = torch.tensor(data.qpos[:3].copy())
    rot = torch.tensor(data.qpos[3:7].copy())
    bp, br = forward_kinematics(root, local_rot_from_dof(rot, torch.zeros(69, dtype=torch.float64)))
    h = lowest_foot_height(bp, br)
    assert h.shape == (4,)
    # rest pose: pelvis origin 0.937 m above the lowest foot point
    assert math.isclose(float(root[2] - h.min()), 0.937, abs_tol=2e-3)
