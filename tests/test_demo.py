"""The procedural demo motions: labels, determinism, foot contact, speeds, looping."""

import math
import time

import pytest
import torch

from uniphys_rl.character.skeleton import BODY_NAMES
from uniphys_rl.kinematics import foot_points, forward_kinematics, lowest_foot_height
from uniphys_rl.motion import MotionLib, foot_metrics, motion_frames, prepare
from uniphys_rl.motion.demo import DEMO_CLIPS, DEMO_PARAMS, GaitParams, demo_motion, demo_motions
from uniphys_rl.motion.processing import ground_offset
from uniphys_rl.rotations import heading_angle, quat_apply_inverse, quat_from_yaw, wrap_angle

GAITS = [n for n in DEMO_CLIPS if DEMO_PARAMS[n].period_s > 0]

# (horizontal speed m/s, yaw rate deg/s) bounds; speed is the path length per second
TARGETS = {
    "demo/walk": ((1.2, 1.5), (-3, 3)),
    "demo/slow_walk": ((0.6, 0.9), (-3, 3)),
    "demo/jog": ((2.0, 3.0), (-3, 3)),
    "demo/walk_backward": ((0.6, 1.0), (-3, 3)),
    "demo/sidestep_left": ((0.3, 0.6), (-3, 3)),
    "demo/sidestep_right": ((0.3, 0.6), (-3, 3)),
    "demo/turn_left": ((0.0, 0.1), (45, 90)),
    "demo/turn_right": ((0.0, 0.1), (-90, -45)),
    "demo/walk_turn_left": ((0.9, 1.5), (20, 60)),
    "demo/walk_turn_right": ((0.9, 1.5), (-60, -20)),
    "demo/idle": ((0.0, 0.03), (-2, 2)),
}
# the displacement direction in the first frame's heading frame (x forward, y left)
DIRECTION = {
    "demo/walk": (1, 0),
    "demo/slow_walk": (1, 0),
    "demo/jog": (1, 0),
    "demo/walk_backward": (-1, 0),
    "demo/sidestep_left": (0, 1),
    "demo/sidestep_right": (0, -1),
}


@pytest.fixture(scope="module")
def clips():
    return {m.name: m for m in demo_motions()}


def _heading_deg(m):
    yaw = heading_angle(m.local_rot[:, 0].double())
    steps = wrap_angle(yaw[1:] - yaw[:-1])
    return torch.rad2deg(torch.cat((yaw[:1], yaw[0] + torch.cumsum(steps, 0))))


def _contact_phase(m, side):
    """Generator stance mask ``(T,)`` and stance progress ``s in [0, 1)`` of one foot."""
    i = torch.arange(m.num_frames, dtype=torch.float64)
    phi = i / m.meta["cycle_frames"] + m.meta["phase_left"] + (0.0 if side == "L" else 0.5)
    frac = phi - torch.floor(phi)
    duty = m.meta["duty"]
    return frac < duty, frac / duty, (frac - duty) / (1 - duty)


def test_clip_names_labels_and_api(clips):
    assert len(DEMO_CLIPS) == 11 and len(set(DEMO_CLIPS)) == 11
    assert list(clips) == list(DEMO_CLIPS)
    assert all(isinstance(p, GaitParams) for p in DEMO_PARAMS.values())
    texts = set()
    for m in clips.values():
        m.validate()
        assert m.num_frames == 181 and m.fps == 30.0
        assert len(m.labels) == 1
        seg = m.labels[0]
        assert seg.start_s == 0.0 and seg.end_s == pytest.approx(m.duration_s)
        assert seg.text.strip() and m.label_at(3.0) == seg.text
        texts.add(seg.text)
    assert len(texts) == len(DEMO_CLIPS)
    m = demo_motion("demo/walk", seconds=2.0, fps=60.0)
    assert m.num_frames == 121 and m.fps == 60.0


def test_unknown_name_lists_valid_ones():
    with pytest.raises(ValueError, match="unknown demo clip") as err:
        demo_motion("demo/moonwalk")
    assert all(name in str(err.value) for name in DEMO_CLIPS)


def test_deterministic_per_seed():
    for name in ("demo/walk", "demo/turn_left", "demo/idle"):
        a, b = demo_motion(name, seed=0), demo_motion(name, seed=0)
        assert torch.equal(a.root_pos, b.root_pos) and torch.equal(a.local_rot, b.local_rot)
        c = demo_motion(name, seed=1)
        assert not torch.allclose(a.local_rot, c.local_rot)


def test_generation_is_fast():
    demo_motions(seconds=1.0)  # warm-up
    t0 = time.perf_counter()
    demo_motions()
    assert time.perf_counter() - t0 < 2.0


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("name", DEMO_CLIPS)
def test_feet_planted_on_the_floor(name, seed, clips):
    raw = clips[name] if seed == 0 else demo_motion(name, seed=seed)
    # the generator's floor is z = 0; nothing goes below it
    assert ground_offset(raw) > -0.01
    fm = foot_metrics(prepare(raw))
    assert fm["num_steps"] >= 4
    assert fm["sliding_max_m"] < 0.02, fm
    assert fm["stance_height_p95_m"] < 0.01, fm
    assert fm["stance_height_max_m"] < 0.01, fm
    assert fm["penetration_m"] < 0.01, fm


@pytest.mark.parametrize("name", GAITS)
def test_contact_phases(name, clips):
    """Each foot touches the floor through its whole stance, holds still while flat and clears
    the floor in mid-swing."""
    m = clips[name]
    p = DEMO_PARAMS[name]
    body_pos, body_rot = forward_kinematics(m.root_pos.double(), m.local_rot.double())
    low = lowest_foot_height(body_pos, body_rot)  # (T, 4): L_Ankle, L_Toe, R_Ankle, R_Toe
    ankle = {s: body_pos[:, BODY_NAMES.index(f"{s}_Ankle")] for s in "LR"}
    for k, side in enumerate("LR"):
        stance, s, u = _contact_phase(m, side)
        foot_low = low[:, 2 * k : 2 * k + 2].amin(-1)
        assert foot_low[stance].max() < 0.005
        assert foot_low.min() > -0.005
        assert foot_low[(u > 0.25) & (u < 0.75)].min() > 0.008  # toe clearance in swing
        flat = stance & (s > p.heel_frac) & (s < 1.0 - p.toe_frac)
        step = (ankle[side][1:, :2] - ankle[side][:-1, :2]).norm(dim=-1)
        assert step[flat[1:] & flat[:-1]].max() < 1e-4


@pytest.mark.parametrize("name", DEMO_CLIPS)
def test_speed_direction_and_turn_rate(name, clips):
    m = clips[name]
    (v_lo, v_hi), (w_lo, w_hi) = TARGETS[name]
    xy = m.root_pos[:, :2].double()
    path_speed = float((xy[1:] - xy[:-1]).norm(dim=-1).sum()) / m.duration_s
    assert v_lo <= path_speed <= v_hi, path_speed
    head = _heading_deg(m)
    rate = float(head[-1] - head[0]) / m.duration_s
    assert w_lo <= rate <= w_hi, rate
    if name in DIRECTION:
        q0 = quat_from_yaw(torch.deg2rad(head[0])).float()
        d = quat_apply_inverse(
            q0, torch.cat((m.root_pos[-1, :2] - m.root_pos[0, :2], torch.zeros(1)))
        )
        want = torch.tensor(DIRECTION[name], dtype=torch.float32)
        assert float(d[:2] @ want) > 0.9 * float(d[:2].norm())
        v = foot_metrics(prepare(m))["speed_mps"]
        assert v_lo <= v <= v_hi
    if name.startswith("demo/walk_turn"):  # a steady yaw rate: heading stays near a line
        t = torch.arange(m.num_frames, dtype=torch.float64) / m.fps
        line = head[0] + rate * t
        assert float((head - line).abs().max()) < 10.0


@pytest.mark.parametrize("name", DEMO_CLIPS)
def test_pelvis_path_is_plausible(name, clips):
    m = clips[name]
    pos = m.root_pos.double()
    dt = 1.0 / m.fps
    vel = (pos[1:] - pos[:-1]) / dt
    acc = (vel[1:] - vel[:-1]) / dt
    assert float(vel.norm(dim=-1).max()) < 3.2  # no teleports
    assert float(acc.norm(dim=-1).max()) < (20.0 if name == "demo/jog" else 5.0)  # m/s^2
    bob = float(pos[:, 2].max() - pos[:, 2].min())
    if name == "demo/idle":
        assert bob < 0.01
        assert 0.3 < float(pos[:, 2].mean()) < 0.95
        frames = motion_frames(m)
        assert float(frames["dof_pos"].std(0).max()) > 2e-3  # breathing and sway, not frozen
        assert float(frames["dof_vel"].abs().max()) < 0.5
        return
    lo, hi = (0.02, 0.08) if name == "demo/jog" else (0.004, 0.05)
    assert lo < bob < hi, bob
    # pelvis height over the rest height (0.937 m): knees bent, not collapsed
    assert 0.8 < float(pos[:, 2].min()) and float(pos[:, 2].max()) < 0.95
    if name in ("demo/walk", "demo/slow_walk", "demo/walk_backward"):  # heading 0: y is lateral
        lateral = pos[:, 1]
        assert 0.01 < float(lateral.max() - lateral.min()) < 0.08  # sway toward the stance foot


@pytest.mark.parametrize("name", GAITS)
def test_gait_cycle_is_periodic(name, clips):
    m = clips[name]
    n = m.meta["cycle_frames"]
    assert n >= 8 and m.meta["period_s"] == pytest.approx(n / m.fps)
    frames = motion_frames(m)
    dof = frames["dof_pos"]
    assert float((dof[n:] - dof[:-n]).abs().max()) < 1e-4
    z = m.root_pos[:, 2]
    assert float((z[n:] - z[:-n]).abs().max()) < 1e-5
    if DEMO_PARAMS[name].yaw_rate_dps == 0:  # straight: one cycle moves by a constant offset
        shift = m.root_pos[n:, :2] - m.root_pos[:-n, :2]
        assert float((shift - shift[0]).abs().max()) < 1e-4


def test_arms_hang_and_swing_against_the_legs(clips):
    m = clips["demo/walk"]
    body_pos, _ = forward_kinematics(m.root_pos, m.local_rot)
    rel = body_pos - m.root_pos[:, None]  # heading is 0 for the straight walk (+/- pelvis twist)
    l_hand, r_hand, r_ankle = (rel[:, BODY_NAMES.index(b)] for b in ("L_Hand", "R_Hand", "R_Ankle"))
    assert float(l_hand[:, 2].max()) < 0.0 and float(r_hand[:, 2].max()) < 0.0  # arms down
    assert float(l_hand[:, 1].min()) > 0.15 and float(r_hand[:, 1].max()) < -0.15  # at the sides
    corr = torch.corrcoef(torch.stack((l_hand[:, 0], r_ankle[:, 0])))[0, 1]
    assert float(corr) > 0.8  # the left arm swings forward with the right leg


def test_feet_do_not_collide(clips):
    for m in clips.values():
        body_pos, body_rot = forward_kinematics(m.root_pos, m.local_rot)
        corners = foot_points(body_pos, body_rot)  # (T, 4, 8, 3)
        left, right = corners[:, :2].flatten(1, 2), corners[:, 2:].flatten(1, 2)
        gap = torch.cdist(left, right).amin((1, 2))
        assert float(gap.min()) > 0.03, m.name


def test_motion_library_accepts_the_clips():
    lib = MotionLib.from_motions(demo_motions(seconds=2.0))
    assert lib.num_motions == len(DEMO_CLIPS)
    assert lib.names == list(DEMO_CLIPS)
    assert lib.labels(lib.index("demo/jog"))[0].text == DEMO_PARAMS["demo/jog"].label
    ids = torch.arange(lib.num_motions)
    state = lib.get_state(ids, torch.full((lib.num_motions,), 1.0))
    assert state["body_pos"].shape == (lib.num_motions, 24, 3)
    assert torch.isfinite(state["body_pos"]).all()
    assert math.isclose(lib.fps, 30.0)
