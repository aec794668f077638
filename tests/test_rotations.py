import math

import pytest
import torch

from uniphys_rl import rotations as R

torch.manual_seed(0)


def _rand_quat(n, dtype=torch.float64):
    return R.quat_normalize(torch.randn(n, 4, dtype=dtype))


def _same_rot(a, b, tol=1e-9):
    return (
        torch.allclose(R.quat_positive_w(a), R.quat_positive_w(b), atol=tol)
        or ((a * b).sum(-1).abs() > 1 - tol).all()
    )


def test_matrix_round_trip():
    q = _rand_quat(1000)
    assert _same_rot(R.matrix_to_quat(R.quat_to_matrix(q)), q)
    m = R.quat_to_matrix(q)
    assert torch.allclose(
        m @ m.transpose(-1, -2), torch.eye(3, dtype=q.dtype).expand_as(m), atol=1e-12
    )
    assert torch.allclose(torch.linalg.det(m), torch.ones(1000, dtype=q.dtype))


def test_apply_matches_matrix_and_composition():
    q1, q2 = _rand_quat(200), _rand_quat(200)
    v = torch.randn(200, 3, dtype=torch.float64)
    assert torch.allclose(
        R.quat_apply(q1, v), (R.quat_to_matrix(q1) @ v[..., None])[..., 0], atol=1e-12
    )
    lhs = R.quat_apply(R.quat_mul(q1, q2), v)
    assert torch.allclose(lhs, R.quat_apply(q1, R.quat_apply(q2, v)), atol=1e-12)
    assert torch.allclose(R.quat_apply_inverse(q1, R.quat_apply(q1, v)), v, atol=1e-12)


def test_axis_angle_round_trip_and_small_angles():
    aa = torch.randn(500, 3, dtype=torch.float64)
    aa = (
        aa
        / aa.norm(dim=-1, keepdim=True)
        * torch.rand(500, 1, dtype=torch.float64)
        * (math.pi - 1e-3)
    )
    assert torch.allclose(R.quat_to_axis_angle(R.axis_angle_to_quat(aa)), aa, atol=1e-9)
    tiny = torch.full((4, 3), 1e-9, dtype=torch.float64)
    assert torch.allclose(R.quat_to_axis_angle(R.axis_angle_to_quat(tiny)), tiny, atol=1e-15)
    assert torch.isfinite(R.quat_to_axis_angle(R.quat_identity((3,), dtype=torch.float64))).all()


def test_sixd_round_trip_and_projection():
    q = _rand_quat(300)
    assert _same_rot(R.sixd_to_quat(R.quat_to_sixd(q)), q)
    m = R.sixd_to_matrix(torch.randn(50, 6, dtype=torch.float64))
    assert torch.allclose(torch.linalg.det(m), torch.ones(50, dtype=torch.float64))
    # the first two columns are the 6-D representation
    mq = R.quat_to_matrix(q)
    assert torch.allclose(R.quat_to_sixd(q)[:, :3], mq[:, :, 0])


def test_euler_xyz_is_intrinsic_xyz():
    e = (torch.rand(400, 3, dtype=torch.float64) * 2 - 1) * math.pi
    a, b, c = e.unbind(-1)

    def rot(axis, ang):
        aa = torch.zeros(ang.shape[0], 3, dtype=torch.float64)
        aa[:, axis] = ang
        return R.quat_to_matrix(R.axis_angle_to_quat(aa))

    expect = rot(0, a) @ rot(1, b) @ rot(2, c)
    assert torch.allclose(R.euler_xyz_to_matrix(e), expect, atol=1e-12)
    q = R.euler_xyz_to_quat(e)
    assert _same_rot(R.euler_xyz_to_quat(R.quat_to_euler_xyz(q)), q)


def test_euler_gimbal_lock():
    e = torch.tensor([[0.3, math.pi / 2, -0.2], [0.1, -math.pi / 2, 0.4]], dtype=torch.float64)
    q = R.euler_xyz_to_quat(e)
    assert _same_rot(R.euler_xyz_to_quat(R.quat_to_euler_xyz(q)), q, tol=1e-6)


def test_slerp_endpoints_midpoint_and_short_arc():
    q0, q1 = _rand_quat(100), _rand_quat(100)
    assert _same_rot(R.slerp(q0, q1, 0.0), q0)
    assert _same_rot(R.slerp(q0, q1, 1.0), q1)
    mid = R.slerp(q0, q1, 0.5)
    d0 = R.quat_angle(R.quat_mul(R.quat_conj(q0), mid))
    d1 = R.quat_angle(R.quat_mul(R.quat_conj(mid), q1))
    assert torch.allclose(d0, d1, atol=1e-9)
    assert _same_rot(R.slerp(q0, -q0, 0.5), q0)  # -q is the same rotation: no detour


def test_heading():
    yaw = (torch.rand(100, dtype=torch.float64) * 2 - 1) * math.pi * 0.999
    tilt = R.axis_angle_to_quat(torch.tensor([0.3, -0.2, 0.0], dtype=torch.float64).expand(100, 3))
    q = R.quat_mul(R.quat_from_yaw(yaw), tilt)
    h = R.heading_angle(q)
    fwd = R.quat_apply(q, torch.tensor([1.0, 0, 0], dtype=torch.float64).expand(100, 3))
    assert torch.allclose(h, torch.atan2(fwd[:, 1], fwd[:, 0]))
    assert torch.allclose(R.heading_angle(R.quat_from_yaw(yaw)), yaw, atol=1e-12)
    local = R.quat_mul(R.heading_quat_inverse(q), q)
    assert torch.allclose(R.heading_angle(local), torch.zeros(100, dtype=torch.float64), atol=1e-9)


def test_two_vectors_and_angular_velocity():
    a, b = torch.randn(50, 3, dtype=torch.float64), torch.randn(50, 3, dtype=torch.float64)
    q = R.quat_from_two_vectors(a, b)
    bn = b / b.norm(dim=-1, keepdim=True)
    assert torch.allclose(R.quat_apply(q, a / a.norm(dim=-1, keepdim=True)), bn, atol=1e-9)
    q_anti = R.quat_from_two_vectors(a, -a)
    assert torch.allclose(R.quat_apply(q_anti, a), -a, atol=1e-9)
    # constant angular velocity w: q(t) = exp(w t)
    w = torch.tensor([0.4, -1.1, 2.0], dtype=torch.float64)
    t = torch.arange(20, dtype=torch.float64)[:, None] / 30
    q = R.axis_angle_to_quat(w * t)
    assert torch.allclose(R.angular_velocity(q, 1 / 30), w.expand(20, 3), atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_shapes(dtype):
    q = R.quat_normalize(torch.randn(2, 3, 5, 4, dtype=dtype))
    assert R.quat_to_euler_xyz(q).shape == (2, 3, 5, 3)
    assert R.quat_to_sixd(q).shape == (2, 3, 5, 6)
    assert R.slerp(q, q, torch.rand(2, 3, 5)).shape == q.shape
    assert R.xyzw_to_wxyz(R.wxyz_to_xyzw(q)).equal(q)
