"""Physics backends: interface, state consistency, resets, divergence, and MuJoCo C <-> Warp parity.

The ``warp`` backend runs here on Warp's CPU device (``num_envs=2``); its tests are marked
``slow``: the first one compiles the kernels (about 55 s on 2 cores with an empty Warp cache,
~5 s with a warm one; set ``WARP_CACHE_PATH`` to keep it between CI runs), the rest take ~10 s.
GPU tests are marked ``gpu`` and skipped without CUDA.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from uniphys_rl.character import FOOT_BODIES, HumanoidCfg, default_skeleton
from uniphys_rl.kinematics import forward_kinematics, local_rot_from_dof, velocity_kinematics
from uniphys_rl.rotations import quat_apply, quat_conj, quat_mul, quat_to_axis_angle
from uniphys_rl.sim import MAX_QVEL, make_backend, rest_state

N = 2
HOLD_HEIGHT = 0.94  # pelvis origin; the feet are ~3 mm above the floor
PARITY_POS_TOL_M = 1e-4


def _perturbed_targets(seed: int, scale: float = 0.05) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(N, 69, generator=g)


def _drop_state(height: float = 0.98):
    """The rest pose a few centimetres above standing, slightly different per env."""
    qpos, qvel = rest_state(N, height)
    qpos[1, 7:] = 0.02
    return qpos, qvel


@pytest.fixture(scope="module")
def mj():
    sim = make_backend("mujoco", N, num_threads=1)
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def wp_cpu():
    pytest.importorskip("mujoco_warp")
    return make_backend("warp", N, device="cpu")


def _run(sim, targets: torch.Tensor, steps: int) -> torch.Tensor:
    """Step with fixed targets; body positions after every step ``(steps, N, 24, 3)``."""
    out = []
    for _ in range(steps):
        sim.set_targets(targets)
        sim.step()
        out.append(sim.xpos.clone())
    return torch.stack(out)


# ---------------------------------------------------------------------------- interface
def test_interface_shapes_and_rates(mj):
    assert (mj.num_envs, mj.nq, mj.nv, mj.nu, mj.num_bodies) == (N, 76, 75, 69, 24)
    assert mj.substeps == 4 and mj.control_dt == pytest.approx(1 / 30)
    mj.reset(*rest_state(N, HOLD_HEIGHT))
    mj.set_targets(torch.zeros(N, 69))
    mj.step()
    shapes = {
        "qpos": (N, 76),
        "qvel": (N, 75),
        "xpos": (N, 24, 3),
        "xquat": (N, 24, 4),
        "body_lin_vel_w": (N, 24, 3),
        "body_ang_vel_w": (N, 24, 3),
        "actuator_force": (N, 69),
    }
    for name, shape in shapes.items():
        t = getattr(mj, name)
        assert t.shape == shape and t.dtype == torch.float32, name
    assert mj.body_floor_contact.shape == (N, 24) and mj.body_floor_contact.dtype == torch.bool
    assert mj.nonfinite().shape == (N,)
    with pytest.raises(ValueError, match="unknown physics backend"):
        make_backend("bullet", 1)
    with pytest.raises(ValueError, match="qpos"):
        mj.reset(torch.zeros(N, 75), torch.zeros(N, 75))


def test_state_reads_describe_the_current_qpos(mj):
    """After a step, xpos / xquat / velocities belong to the new qpos, qvel (not the old ones)."""
    mj.reset(*_drop_state())
    _run(mj, _perturbed_targets(1), 5)
    qpos, qvel = mj.qpos.double(), mj.qvel.double()
    local = local_rot_from_dof(qpos[:, 3:7], qpos[:, 7:])
    body_pos, body_rot = forward_kinematics(qpos[:, :3], local)
    assert torch.allclose(mj.xpos.double(), body_pos, atol=1e-6)
    assert torch.allclose(mj.xquat.double(), body_rot, atol=1e-6)
    lin, ang = velocity_kinematics(
        body_pos,
        body_rot,
        qpos[:, 7:],
        qvel[:, :3],
        quat_apply(qpos[:, 3:7], qvel[:, 3:6]),
        qvel[:, 6:],
    )
    assert torch.allclose(mj.body_lin_vel_w.double(), lin, atol=1e-5)
    assert torch.allclose(mj.body_ang_vel_w.double(), ang, atol=1e-5)


def test_velocities_match_finite_differences():
    """Body velocities vs differences of body poses over one 1/1200 s physics step, in the air."""
    cfg = HumanoidCfg(physics_hz=1200, control_hz=1200)
    sim = make_backend("mujoco", N, cfg, num_threads=1)
    g = torch.Generator().manual_seed(0)
    qpos, qvel = rest_state(N, 2.0)
    qvel[:, :3] = torch.randn(N, 3, generator=g)
    qvel[:, 3:] = torch.randn(N, 72, generator=g)
    sim.reset(qpos, qvel)
    sim.set_targets(torch.zeros(N, 69))
    dt = sim.control_dt
    x0, q0 = sim.xpos.double(), sim.xquat.double()
    sim.step()
    x1, q1 = sim.xpos.double(), sim.xquat.double()
    # semi-implicit Euler: the step moves the bodies with the velocity at its end
    v, w = sim.body_lin_vel_w.double(), sim.body_ang_vel_w.double()
    v_fd = (x1 - x0) / dt
    w_fd = quat_to_axis_angle(quat_mul(q1, quat_conj(q0))) / dt
    assert (v_fd - v).norm(dim=-1).max() < 0.02 * v.norm(dim=-1).max()
    assert (w_fd - w).norm(dim=-1).max() < 0.02 * w.norm(dim=-1).max()
    assert v.norm(dim=-1).max() > 1.0 and w.norm(dim=-1).max() > 1.0  # a real test
    sim.close()


def test_floor_contacts(mj):
    sk = default_skeleton()
    feet = sk.indices(FOOT_BODIES)
    mj.reset(*rest_state(N, HOLD_HEIGHT))
    _run(mj, torch.zeros(N, 69), 10)
    contact = mj.body_floor_contact
    assert contact[:, feet].any(-1).all()  # standing on its feet
    others = [i for i in range(24) if i not in feet]
    assert not contact[:, others].any()
    mj.reset(*rest_state(N, 2.0))
    assert not mj.body_floor_contact.any()


# ---------------------------------------------------------------------------- stability
def test_pd_hold_30s_mujoco(mj):
    """Targets at the rest pose for 30 s: no drift, no explosion."""
    mj.reset(*rest_state(N, HOLD_HEIGHT))
    z0 = mj.qpos[:, 2].clone()
    zeros = torch.zeros(N, 69)
    heights, speeds = [], []
    for _ in range(int(30 / mj.control_dt)):
        mj.set_targets(zeros)
        mj.step()
        heights.append(mj.qpos[:, 2])
        speeds.append(mj.qvel.abs().amax(-1))
    heights, speeds = torch.stack(heights), torch.stack(speeds)
    assert not mj.nonfinite().any()
    assert (heights - z0).abs().max() < 0.01
    assert (mj.qpos[:, :2]).abs().max() < 0.03  # no sliding
    # the feet chatter on the floor at ~0.05-0.1 rad/s (ankles) but it never grows
    assert speeds[30:].max() < 0.5
    assert speeds[-300:].max() <= 1.5 * speeds[30:300].max()
    assert (mj.xquat[:, 0, 0].abs() > 0.99).all()  # pelvis upright


@pytest.mark.slow
def test_pd_hold_5s_warp_cpu(wp_cpu):
    wp_cpu.reset(*rest_state(N, HOLD_HEIGHT))
    z0 = wp_cpu.qpos[:, 2].clone()
    xs = _run(wp_cpu, torch.zeros(N, 69), int(5 / wp_cpu.control_dt))
    assert not wp_cpu.nonfinite().any()
    assert (xs[:, :, 0, 2] - z0).abs().max() < 0.01
    assert (wp_cpu.qpos[:, :2]).abs().max() < 0.03
    assert wp_cpu.qvel.abs().max() < 0.5
    assert (wp_cpu.xquat[:, 0, 0].abs() > 0.99).all()


# ---------------------------------------------------------------------------- threading
def test_threads_give_identical_results():
    a = make_backend("mujoco", 4, num_threads=1)
    b = make_backend("mujoco", 4, num_threads=2)
    qpos, qvel = rest_state(4, 0.98)
    qpos[:, 7:] = 0.03 * torch.randn(4, 69, generator=torch.Generator().manual_seed(3))
    targets = 0.05 * torch.randn(4, 69, generator=torch.Generator().manual_seed(4))
    for sim in (a, b):
        sim.reset(qpos, qvel)
    assert torch.equal(_run(a, targets, 10), _run(b, targets, 10))
    a.close()
    b.close()


# ---------------------------------------------------------------------------- resets / NaN
@pytest.mark.parametrize("backend", ["mj", pytest.param("wp_cpu", marks=pytest.mark.slow)])
def test_reset_mask_only_touches_masked_envs(backend, request):
    sim = request.getfixturevalue(backend)
    targets = _perturbed_targets(2)
    sim.reset(*_drop_state())
    _run(sim, targets, 3)
    reference = _run(sim, targets, 5)

    sim.reset(*_drop_state())
    _run(sim, targets, 3)
    new_qpos, new_qvel = rest_state(N, 1.2)
    new_qpos[:, 7:] = float("nan")  # rows of unmasked envs are ignored...
    new_qpos[0, 7:] = 0.1  # ...but env 0 gets this pose
    mask = torch.tensor([True, False])
    sim.reset_mask(mask, new_qpos, new_qvel)
    assert torch.allclose(sim.qpos[0], new_qpos[0]) and torch.equal(sim.qvel[0], new_qvel[0])
    assert sim.xpos[0, 0, 2].item() == pytest.approx(1.2)  # derived state recomputed
    assert not sim.nonfinite().any()
    after = _run(sim, targets, 5)
    assert torch.allclose(after[:, 1], reference[:, 1], atol=1e-6)  # env 1 untouched
    assert (after[:, 0, 0, 2] > 1.0).all()  # env 0 falls from 1.2 m


@pytest.mark.parametrize("backend", ["mj", pytest.param("wp_cpu", marks=pytest.mark.slow)])
def test_nan_in_one_env_is_reported_and_isolated(backend, request):
    sim = request.getfixturevalue(backend)
    targets = _perturbed_targets(5)
    qpos, qvel = _drop_state()
    sim.reset(qpos, qvel)
    reference = _run(sim, targets, 4)

    bad = qpos.clone()
    bad[0, 10] = float("nan")
    sim.reset(bad, qvel)
    assert sim.nonfinite().tolist() == [True, False]
    after = _run(sim, targets, 4)
    assert sim.nonfinite().tolist() == [True, False]
    assert torch.allclose(after[:, 1], reference[:, 1], atol=1e-6)
    assert torch.isfinite(sim.qpos[1]).all()

    # overflowing velocity, then a reset clears the flag
    fast = qvel.clone()
    fast[1, 20] = 2 * MAX_QVEL
    sim.reset_mask(torch.tensor([True, True]), qpos, fast)
    assert sim.nonfinite().tolist() == [False, True]
    sim.reset_mask(torch.tensor([False, True]), qpos, qvel)
    assert not sim.nonfinite().any()


def test_mujoco_divergence_is_caught_and_frozen(mj, tmp_path, monkeypatch):
    """An env driven to blow up is flagged (and no longer stepped); the other one is not."""
    monkeypatch.chdir(tmp_path)  # MuJoCo may append its warning to ./MUJOCO_LOG.TXT
    qpos, qvel = rest_state(N, HOLD_HEIGHT)
    qvel[0, 6:] = 0.5 * MAX_QVEL  # finite but violent: diverges within a step
    mj.reset(qpos, qvel)
    _run(mj, torch.zeros(N, 69), 3)
    assert mj.nonfinite().tolist() == [True, False]


# ---------------------------------------------------------------------------- parity
def _parity(a, b, steps: int = 30):
    qpos, qvel = _drop_state()
    targets = _perturbed_targets(0)
    a.reset(qpos, qvel)
    b.reset(qpos, qvel)
    err = []
    for _ in range(steps):
        for sim in (a, b):
            sim.set_targets(targets)
            sim.step()
        err.append((a.xpos - b.xpos.to(a.device)).norm(dim=-1).max().item())
    return max(err), a, b


@pytest.mark.slow
def test_parity_mujoco_vs_warp_cpu(mj, wp_cpu):
    """Same state, same targets, 30 control steps (1 s, feet landing and standing).

    Measured: ~1.5e-6 m. Newton converges both solvers to the same contact solution, so what
    is left is float32 (warp) vs float64 (MuJoCo C) rounding; the tolerance leaves ~60x room.
    """
    err, a, b = _parity(mj, wp_cpu)
    assert err < PARITY_POS_TOL_M
    assert torch.allclose(a.xquat, b.xquat, atol=1e-4)
    assert torch.allclose(a.body_lin_vel_w, b.body_lin_vel_w, atol=1e-3)
    assert torch.allclose(a.body_ang_vel_w, b.body_ang_vel_w, atol=1e-3)
    assert torch.allclose(a.actuator_force, b.actuator_force, atol=0.05)
    assert torch.equal(a.body_floor_contact, b.body_floor_contact)


# ---------------------------------------------------------------------------- GPU
gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.mark.gpu
@gpu
def test_warp_gpu_graph_step_without_host_sync(mj):
    sim = make_backend("warp", N, device="cuda")
    assert sim.use_graph and sim._step_graph is not None and sim._reset_graph is not None
    qpos, qvel = _drop_state()
    qpos, qvel = qpos.cuda(), qvel.cuda()
    targets = _perturbed_targets(0).cuda()
    mask = torch.tensor([True, False], device="cuda")
    sim.reset(qpos, qvel)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(3):
            sim.set_targets(targets)
            sim.step()
            _ = sim.nonfinite(), sim.body_floor_contact, sim.body_lin_vel_w
        sim.reset_mask(mask, qpos, qvel)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert not sim.nonfinite().any().item()


@pytest.mark.gpu
@gpu
def test_parity_mujoco_vs_warp_gpu(mj):
    wp_gpu = make_backend("warp", N, device="cuda")
    err, a, b = _parity(mj, wp_gpu)
    assert err < PARITY_POS_TOL_M
    assert torch.equal(a.body_floor_contact, b.body_floor_contact.cpu())


@pytest.mark.gpu
@gpu
def test_warp_gpu_on_a_side_stream(mj):
    """Work issued on a non-default torch stream is ordered with the graph launches."""
    sim = make_backend("warp", N, device="cuda")
    stream = torch.cuda.Stream()
    with torch.cuda.stream(stream):
        err, *_ = _parity(mj, sim)
    torch.cuda.synchronize()
    assert err < PARITY_POS_TOL_M


@pytest.mark.gpu
@gpu
def test_warp_gpu_nan_isolated_many_worlds():
    n = 256
    sim = make_backend("warp", n, device="cuda")
    qpos, qvel = rest_state(n, HOLD_HEIGHT, device="cuda")
    sim.reset(qpos, qvel)
    bad = qpos.clone()
    bad[::7, 3] = float("nan")
    sim.reset_mask(torch.isnan(bad[:, 3]), bad, qvel)
    for _ in range(30):
        sim.set_targets(torch.zeros(n, 69, device="cuda"))
        sim.step()
    flagged = sim.nonfinite()
    expect = torch.zeros(n, dtype=torch.bool, device="cuda")
    expect[::7] = True
    assert torch.equal(flagged, expect)
    good = ~expect
    assert (sim.qpos[good, 2] - HOLD_HEIGHT).abs().max().item() < 0.05
    assert not sim.overflow()[good].any().item()


def test_mujoco_data_is_float64(mj):
    assert mj.datas[0].qpos.dtype == np.float64
    assert isinstance(mj.mj_model, mujoco.MjModel)
