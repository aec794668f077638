import json
import math

import mujoco
import numpy as np
import pytest
import torch
from conftest import smooth_motion

from uniphys_rl.character import build_model
from uniphys_rl.motion import (
    MotionError,
    MotionLib,
    ground_correct,
    prepare,
    resample,
    rotate_heading,
)
from uniphys_rl.motion.library import LIBRARY_FORMAT
from uniphys_rl.rotations import quat_apply, quat_from_yaw


@pytest.fixture(scope="module")
def lib():
    return MotionLib.from_motions(
        [smooth_motion("a", 90, 30.0, 0), smooth_motion("b", 240, 120.0, 1)]
    )


def test_library_layout(lib):
    assert lib.num_motions == 2
    assert lib.lengths.tolist() == [90, 61]  # 240 frames at 120 fps: 1.99 s -> 61 at 30 fps
    assert lib.device_bytes() / lib.num_frames == 151 * 4
    assert lib.labels(0)[0].text == "walk"


def test_query_at_frames_equals_stored_and_interpolates(lib):
    f = lib.clip_frames(0)
    ids = torch.zeros(5, dtype=torch.long)
    times = torch.tensor([0.0, 1 / 30, 10 / 30, 89 / 30, 100.0])
    st = lib.get_state(ids, times)
    assert torch.allclose(st["dof_pos"][:4], f["dof_pos"][[0, 1, 10, 89]], atol=1e-6)
    assert torch.allclose(st["dof_pos"][4], f["dof_pos"][89])  # clamped to the end
    mid = lib.get_state(ids[:1], torch.tensor([10.5 / 30]))
    assert torch.allclose(
        mid["root_pos"][0], 0.5 * (f["root_pos"][10] + f["root_pos"][11]), atol=1e-6
    )


def test_state_is_mujoco_consistent(lib):
    model = build_model()
    data = mujoco.MjData(model)
    st = lib.get_state(torch.tensor([0, 1, 1]), torch.tensor([0.4, 0.3, 1.7]))
    for i in range(3):
        data.qpos[:] = st["qpos"][i].double().numpy()
        mujoco.mj_kinematics(model, data)
        assert np.abs(data.xpos[1:] - st["body_pos"][i].numpy()).max() < 1e-4


def test_body_velocities_match_finite_differences(lib):
    ids = torch.tensor([0, 0])
    t = 1.0
    h = 1 / 30
    st = lib.get_state(ids[:1], torch.tensor([t]))
    a = lib.get_state(ids[:1], torch.tensor([t - h]))["body_pos"]
    b = lib.get_state(ids[:1], torch.tensor([t + h]))["body_pos"]
    fd = (b - a) / (2 * h)
    assert (fd - st["body_lin_vel"]).abs().max() < 0.05


def test_heading_and_offset(lib):
    ids = torch.tensor([0, 0])
    times = torch.tensor([0.5, 0.5])
    yaw = torch.tensor([0.0, math.pi / 3])
    off = torch.tensor([[0.0, 0, 0], [2.0, -1.0, 0]])
    st = lib.get_state(ids, times, heading=yaw, offset=off)
    rotated = quat_apply(quat_from_yaw(yaw[1]).expand(24, 4), st["body_pos"][0]) + off[1]
    assert torch.allclose(st["body_pos"][1], rotated, atol=1e-5)
    assert torch.allclose(
        st["body_lin_vel"][1],
        quat_apply(quat_from_yaw(yaw[1]).expand(24, 4), st["body_lin_vel"][0]),
        atol=1e-4,
    )


def test_ground_correction_and_resample():
    m = smooth_motion("c", 120, 120.0, 2)
    r = resample(m, 30.0)
    assert r.num_frames == 31 and r.fps == 30.0
    assert abs(r.duration_s - m.duration_s) <= 0.5 / 30
    g = ground_correct(r)
    lib = MotionLib.from_motions([g], process=False)
    st = lib.get_state(torch.zeros(31, dtype=torch.long), torch.arange(31) / 30)
    assert abs(float(st["foot_height"].min())) < 1e-5
    p = prepare(rotate_heading(m, 1.0))
    assert p.num_frames == 31


def test_save_load_round_trip(tmp_path, lib):
    path = lib.save(tmp_path / "lib")
    assert not list(tmp_path.glob(".lib.tmp-*"))  # written atomically
    info = json.loads((path / "library.json").read_text())
    assert info["format"] == LIBRARY_FORMAT and info["num_frames"] == lib.num_frames
    lib2 = MotionLib.load(path)
    assert lib2.names == lib.names
    m = lib2.motion(1)
    assert m.num_frames == 61 and m.labels[0].text == "walk"
    ids, times = torch.tensor([0, 1]), torch.tensor([0.33, 1.2])
    assert torch.allclose(
        lib.get_state(ids, times)["body_pos"], lib2.get_state(ids, times)["body_pos"]
    )
    with pytest.raises(FileExistsError):
        lib.save(path)
    lib.save(path, overwrite=True)


def test_load_errors(tmp_path):
    with pytest.raises(MotionError, match="no such motion library"):
        MotionLib.load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MotionError, match="no library.json"):
        MotionLib.load(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "library.json").write_text("{not json")
    with pytest.raises(MotionError, match="corrupt index"):
        MotionLib.load(tmp_path / "bad")


def test_weights_and_sampling(lib):
    lib = lib.to("cpu")
    lib.set_weights(torch.tensor([0.0, 1.0]))
    g = torch.Generator().manual_seed(0)
    ids = lib.sample_motions(100, generator=g)
    assert (ids == 1).all()
    t = lib.sample_times(ids, generator=g)
    assert (t >= 0).all() and (t <= lib.durations[1]).all()
    with pytest.raises(ValueError):
        lib.set_weights(torch.tensor([0.0, 0.0]))


def test_bad_motions_rejected():
    m = smooth_motion("d")
    m.root_pos[3, 1] = float("nan")
    with pytest.raises(MotionError, match="NaN"):
        MotionLib.from_motions([m])
    with pytest.raises(MotionError, match="duplicate clip name"):
        MotionLib.from_motions([smooth_motion("e"), smooth_motion("e")])
