import mujoco
import numpy as np
import pytest

from uniphys_rl.character import (
    BODY_NAMES,
    DOF_NAMES,
    MJCF_TO_SMPL,
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
    SMPL_TO_MJCF,
    HumanoidCfg,
    build_mjcf,
    build_model,
    default_skeleton,
)


@pytest.fixture(scope="module")
def model():
    return build_model(HumanoidCfg())


def test_dimensions(model):
    assert (model.nq, model.nv, model.nu, model.nbody) == (76, 75, 69, 25)
    assert [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i + 1) for i in range(24)] == list(
        BODY_NAMES
    )
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(1, model.njnt)]
    assert names == list(DOF_NAMES)
    # qpos address of each hinge follows the documented layout
    for k, n in enumerate(DOF_NAMES):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
        assert model.jnt_qposadr[j] == 7 + k and model.jnt_dofadr[j] == 6 + k


def test_index_maps():
    sk = default_skeleton()
    assert sorted(SMPL_TO_MJCF) == list(range(24))
    for j, i in enumerate(SMPL_TO_MJCF):
        assert BODY_NAMES[i] == SMPL_JOINT_NAMES[j]
        assert MJCF_TO_SMPL[i] == j
    # the same tree in both orders
    for j, p in enumerate(SMPL_PARENTS):
        mj_parent = sk.parents[SMPL_TO_MJCF[j]]
        assert (p < 0 and mj_parent < 0) or mj_parent == SMPL_TO_MJCF[p]


def test_masses_and_rest_height(model):
    mass = {BODY_NAMES[i]: model.body_mass[i + 1] for i in range(24)}
    assert abs(model.body_subtreemass[1] - 63.3) < 0.2
    assert abs(mass["Pelvis"] - 5.1) < 0.1
    assert abs(mass["Chest"] - 9.6) < 0.1
    assert abs(mass["L_Hip"] - 7.4) < 0.15 and abs(mass["R_Hip"] - 7.4) < 0.15


def test_gains_and_torque_limit(model):
    sk = default_skeleton()
    for a in range(model.nu):
        body = sk.bodies[a // 3 + 1]
        assert model.actuator_gainprm[a, 0] == body.kp
        assert model.actuator_biasprm[a, 1] == -body.kp and model.actuator_biasprm[a, 2] == -body.kd
        assert tuple(model.actuator_forcerange[a]) == (-500.0, 500.0)
    assert model.opt.timestep == pytest.approx(1 / 120)
    assert HumanoidCfg().substeps == 4
    with pytest.raises(ValueError, match="whole multiple"):
        _ = HumanoidCfg(physics_hz=100, control_hz=30).substeps


def test_contact_excludes():
    xml = build_mjcf()
    for a, b in [("Torso", "Chest"), ("Head", "Chest"), ("L_Knee", "R_Ankle"), ("R_Knee", "L_Toe")]:
        assert f'body1="{a}" body2="{b}"' in xml


def test_standing_with_rest_pd_targets(model):
    """PD targets held at the rest pose: upright, pelvis within 5 cm for 10 s."""
    data = mujoco.MjData(model)
    data.qpos[2] = 0.94
    mujoco.mj_forward(model, data)
    z0 = data.qpos[2]
    data.ctrl[:] = 0.0
    heights = []
    for _ in range(int(10 * 120)):
        mujoco.mj_step(model, data)
        heights.append(data.qpos[2])
    heights = np.array(heights)
    assert np.abs(heights - z0).max() < 0.05
    assert data.xmat[1][8] > 0.95  # pelvis z axis still up


def test_smpl_body_without_files_says_what_to_download(tmp_path):
    from uniphys_rl.character.smpl_body import SmplFilesError, skeleton_from_smpl

    with pytest.raises(SmplFilesError, match="smpl.is.tue.mpg.de"):
        skeleton_from_smpl(tmp_path, betas=[0.0])
    with pytest.raises(ValueError, match="gender"):
        skeleton_from_smpl(tmp_path, betas=[0.0], gender="robot")


def test_skeleton_with_offsets_scales_geoms():
    sk = default_skeleton()
    same = sk.with_offsets(sk.offsets(), name="copy")
    assert same.bodies[1].geom.fromto == pytest.approx(sk.bodies[1].geom.fromto)
    big = sk.with_offsets(sk.offsets() * 1.1, name="tall")
    assert big.bodies[2].geom.fromto[5] == pytest.approx(
        1.1 * sk.bodies[2].geom.fromto[5], rel=1e-3
    )
    model = build_model(HumanoidCfg(), big)
    assert model.nq == 76


@pytest.mark.parametrize("mode", ["tracking_noise", "random_1rad"])
def test_pd_control_is_stable_at_120hz(model, mode):
    """Stiff PD at 120 Hz: tracking a clip with policy-like noise, or random targets in [-1, 1]
    rad, for 10 s stays finite (the armature grows with kp, see HumanoidCfg)."""
    import math

    import torch

    from uniphys_rl.motion import MotionLib, demo_motion

    lib = MotionLib.from_motions([demo_motion("demo/jog")])
    rng = np.random.default_rng(0)
    data = mujoco.MjData(model)
    st = lib.get_state(torch.tensor([0]), torch.tensor([0.0]))
    data.qpos[:] = st["qpos"][0].double().numpy()
    data.qvel[:] = st["qvel"][0].double().numpy()
    times = torch.arange(1, 301) / 30.0 % lib.durations[0]
    ref = lib.get_state(torch.zeros(300, dtype=torch.long), times)["dof_pos"].double().numpy()
    for c in range(300):
        if mode == "tracking_noise":
            data.ctrl[:] = ref[c] + rng.normal(0, 0.055 * math.pi, 69)
        else:
            data.ctrl[:] = rng.uniform(-1, 1, 69)
        for _ in range(4):
            mujoco.mj_step(model, data)
        assert np.isfinite(data.qvel).all() and np.abs(data.qvel).max() < 1e3, (
            f"diverged at step {c}"
        )
