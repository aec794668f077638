"""Importers: AMASS (synthetic files with known answers), BABEL, HumanML3D, poselib, DeepMimic."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from uniphys_rl.character.skeleton import (
    BODY_NAMES,
    SMPL_PARENTS,
    SMPL_TO_MJCF,
    default_skeleton,
)
from uniphys_rl.kinematics import forward_kinematics
from uniphys_rl.motion import LabelSegment, MotionError, foot_metrics, prepare
from uniphys_rl.motion.importers.amass import (
    SMPL_NEUTRAL_PELVIS_M,
    SMPL_TO_OURS,
    clamp_labels,
    load_amass,
)
from uniphys_rl.motion.importers.babel import babel_labels_for, load_babel
from uniphys_rl.motion.importers.humanml3d import load_humanml3d_text
from uniphys_rl.rotations import (
    axis_angle_to_quat,
    quat_angle,
    quat_conj,
    quat_mul,
    quat_to_matrix,
)

SKEL = default_skeleton()
C = np.array(SMPL_TO_OURS)
J0 = np.array(SMPL_NEUTRAL_PELVIS_M)


def _one_line_error(excinfo, path) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg and msg.startswith(f"{path}: ")
    return msg


# ---------------------------------------------------------------- AMASS


def _write_amass(path: Path, layout: str, body_aa: np.ndarray, trans: np.ndarray, fps=60.0):
    """Write an AMASS-style file from ``body_aa (T, 22, 3)`` (+ hands zero)."""
    T = body_aa.shape[0]
    flat = body_aa.reshape(T, 66)
    if layout == "smplh":
        np.savez(path, poses=np.concatenate((flat, np.zeros((T, 90))), 1), trans=trans,
                 mocap_framerate=fps, betas=np.zeros(16), gender="female")  # fmt: skip
    elif layout == "smpl":
        np.savez(path, poses=np.concatenate((flat, np.zeros((T, 6))), 1), trans=trans,
                 mocap_framerate=fps)  # fmt: skip
    elif layout == "smplx":  # stage II: both the 165 vector and the split keys
        np.savez(path, poses=np.concatenate((flat, np.zeros((T, 99))), 1), trans=trans,
                 root_orient=flat[:, :3], pose_body=flat[:, 3:], mocap_frame_rate=fps,
                 surface_model_type="smplx", gender=np.array("neutral"))  # fmt: skip
    elif layout == "smplx_keys":  # split keys only
        np.savez(path, root_orient=flat[:, :3], pose_body=flat[:, 3:], trans=trans,
                 mocap_frame_rate=fps)  # fmt: skip
    else:
        raise ValueError(layout)
    return path


def _rodrigues(aa: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(aa)
    if th < 1e-12:
        return np.eye(3)
    k = aa / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _smpl_reference_fk(body_aa: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """World joints ``(T, 22, 3)`` by SMPL's own kinematics (SMPL axes, Z-up AMASS world):
    rotations about the rest joints, pelvis at ``trans + J0``."""
    smpl_off = SKEL.offsets(dtype=torch.float64).numpy()[list(SMPL_TO_MJCF)] @ C  # C^T v
    out = np.zeros((body_aa.shape[0], 22, 3))
    for t in range(body_aa.shape[0]):
        R = [None] * 22
        for j in range(22):
            p = SMPL_PARENTS[j]
            Rj = _rodrigues(body_aa[t, j])
            if p < 0:
                R[j], out[t, j] = Rj, trans[t] + J0
            else:
                R[j] = R[p] @ Rj
                out[t, j] = out[t, p] + R[p] @ smpl_off[j]
    return out


def _upright_aa(T: int) -> np.ndarray:
    aa = np.zeros((T, 22, 3))
    aa[:, 0, 0] = math.pi / 2  # the usual AMASS root orient: SMPL's Y-up body stands in Z-up
    return aa


LAYOUTS = ["smplh", "smpl", "smplx", "smplx_keys"]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_amass_upright_body(tmp_path, layout):
    f = _write_amass(tmp_path / f"{layout}_poses.npz", layout, _upright_aa(4), np.zeros((4, 3)))
    m = load_amass(f)
    assert m.fps == 60.0 and m.num_frames == 4 and m.local_rot.shape == (4, 24, 4)
    assert m.meta["body_model"] == ("smplx" if layout.startswith("smplx") else layout)
    pos, _ = forward_kinematics(m.root_pos, m.local_rot)
    head = pos[0, BODY_NAMES.index("Head")] - pos[0, 0]
    toe = pos[0, BODY_NAMES.index("L_Toe")] - pos[0, BODY_NAMES.index("L_Ankle")]
    l_sh = pos[0, BODY_NAMES.index("L_Shoulder")] - pos[0, BODY_NAMES.index("R_Shoulder")]
    assert head[2] > 0.5 and abs(head[0]) < 0.05 and abs(head[1]) < 0.05  # head straight up
    assert toe[1] < -0.1  # faces world -y: SMPL's forward z becomes -y under +90 deg about x
    assert l_sh[0] > 0.3  # facing -y, the body's left is +x
    # all body joints' local rotations are identity
    assert torch.allclose(quat_angle(m.local_rot[:, 1:]), torch.zeros(4, 23), atol=1e-6)
    assert torch.allclose(m.root_pos[0], torch.tensor(J0, dtype=torch.float32), atol=1e-6)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_amass_random_pose_matches_smpl_kinematics(tmp_path, layout):
    rng = np.random.default_rng(3)
    T = 6
    aa = rng.normal(scale=0.6, size=(T, 22, 3))
    trans = rng.normal(scale=0.5, size=(T, 3))
    m = load_amass(_write_amass(tmp_path / "r.npz", layout, aa, trans, fps=120.0))
    pos, _ = forward_kinematics(m.root_pos.double(), m.local_rot.double())
    ours = pos[:, list(SMPL_TO_MJCF[:22])].numpy()
    np.testing.assert_allclose(ours, _smpl_reference_fk(aa, trans), atol=1e-5)


def test_amass_knee_bend_about_smpl_x_is_our_y(tmp_path):
    bend = math.radians(70)
    aa = np.zeros((3, 22, 3))
    # root orient = C (120 deg about (1, 1, 1)) makes our root rotation the identity
    aa[:, 0] = 2 * math.pi / 3 / math.sqrt(3)
    aa[:, 4, 0] = bend  # SMPL joint 4 = L_Knee, flexion about SMPL x (the body's left)
    m = load_amass(_write_amass(tmp_path / "k.npz", "smplh", aa, np.zeros((3, 3))))
    assert quat_angle(m.local_rot[0, 0]) < 1e-5
    knee = BODY_NAMES.index("L_Knee")
    expected = axis_angle_to_quat(torch.tensor([0.0, bend, 0.0]))
    assert quat_angle(quat_mul(m.local_rot[0, knee], quat_conj(expected))) < 1e-5
    pos, _ = forward_kinematics(m.root_pos, m.local_rot)
    shin = pos[0, BODY_NAMES.index("L_Ankle")] - pos[0, knee]
    off = SKEL.offsets()[BODY_NAMES.index("L_Ankle")]
    ry = quat_to_matrix(expected)
    assert torch.allclose(shin, ry @ off, atol=1e-5)
    assert shin[0] < -0.3  # the shin swings backwards (and up): a flexed knee


def test_amass_translation_moves_root(tmp_path):
    T = 10
    trans = np.zeros((T, 3))
    trans[:, 0] = np.linspace(0.0, 1.0, T)
    trans[:, 2] = 0.9
    m = load_amass(_write_amass(tmp_path / "t.npz", "smpl", _upright_aa(T), trans, fps=30.0))
    d = m.root_pos - m.root_pos[0]
    assert torch.allclose(d, torch.from_numpy(trans - trans[0]).float(), atol=1e-6)
    assert m.duration_s == pytest.approx((T - 1) / 30.0)
    assert foot_metrics(m)["speed_mps"] == pytest.approx(1.0 / m.duration_s, rel=1e-4)


def test_amass_hand_joints(tmp_path):
    T = 2
    poses = np.zeros((T, 72))
    poses[:, 0] = math.pi / 2
    poses[:, 66:69] = [0.0, 0.0, 0.5]  # SMPL L_Hand
    p72 = tmp_path / "smpl72.npz"
    np.savez(p72, poses=poses, trans=np.zeros((T, 3)), mocap_framerate=30)
    m = load_amass(p72)
    hand = BODY_NAMES.index("L_Hand")
    assert float(quat_angle(m.local_rot[0, hand])) == pytest.approx(0.5, abs=1e-5)
    poses156 = np.zeros((T, 156))
    poses156[:, 66:] = 0.3  # finger joints: not on our body
    p156 = tmp_path / "smplh.npz"
    np.savez(p156, poses=poses156, trans=np.zeros((T, 3)), mocap_framerate=30)
    m = load_amass(p156)
    assert float(quat_angle(m.local_rot[0, hand])) < 1e-6


def test_amass_labels_and_name(tmp_path):
    d = tmp_path / "CMU" / "07"
    d.mkdir(parents=True)
    f = _write_amass(d / "07_05_poses.npz", "smplh", _upright_aa(31), np.zeros((31, 3)), 30.0)
    labels = [LabelSegment(0.0, -1.0, "walk"), LabelSegment(0.5, 5.0, "turn"),
              LabelSegment(2.0, 3.0, "after the end")]  # fmt: skip
    m = load_amass(f, labels=labels)
    assert m.name == "amass/07/07_05"
    assert [(s.start_s, s.end_s, s.text) for s in m.labels] == [
        (0.0, 1.0, "walk"),
        (0.5, 1.0, "turn"),
    ]
    assert load_amass(f, name="mine").name == "mine"


def _save(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "make, problem",
    [
        (lambda p: _save(p, trans=np.zeros((3, 3)), mocap_framerate=30.0), "no `poses`"),
        (lambda p: _save(p, poses=np.zeros((3, 70)), trans=np.zeros((3, 3)), mocap_framerate=30.0),
         "`poses` must be (T, 66/72/156/165), got (3, 70)"),
        (lambda p: _save(p, poses=np.zeros(156), trans=np.zeros((1, 3)), mocap_framerate=30.0),
         "`poses` must be"),
        (lambda p: _save(p, poses=np.zeros((3, 156)), trans=np.zeros((4, 3)), mocap_framerate=30.0),
         "`trans` must be (3, 3)"),
        (lambda p: _save(p, poses=np.zeros((3, 156)), mocap_framerate=30.0), "no `trans`"),
        (lambda p: _save(p, poses=np.zeros((3, 156)), trans=np.zeros((3, 3))), "no frame rate"),
        (lambda p: _save(p, poses=np.zeros((3, 156)), trans=np.zeros((3, 3)), mocap_framerate=0.0),
         "positive frame rate"),
        (lambda p: _save(p, poses=np.zeros((0, 156)), trans=np.zeros((0, 3)), mocap_framerate=30.0),
         "no frames"),
        (lambda p: _save(p, poses=np.zeros((1, 156)), trans=np.zeros((1, 3)), mocap_framerate=30.0),
         "at least 2 frames"),
        (lambda p: _save(p, poses=np.where(np.arange(156) == 5, np.nan, 0.0)[None].repeat(3, 0),
                         trans=np.zeros((3, 3)), mocap_framerate=30.0), "NaN"),
        (lambda p: _save(p, root_orient=np.zeros((3, 3)), pose_body=np.zeros((3, 60)),
                         trans=np.zeros((3, 3)), mocap_frame_rate=30.0), "`pose_body` must be"),
        (lambda p: (p.write_bytes(b""), p)[1], "not an .npz"),
        (lambda p: (p.write_text("hello"), p)[1], "not an .npz"),
        (lambda p: (np.save(open(p, "wb"), np.zeros(3)), p)[1], "not an .npz"),
    ],
)  # fmt: skip
def test_amass_bad_input(tmp_path, make, problem):
    path = make(tmp_path / "bad.npz")
    with pytest.raises(MotionError) as ei:
        load_amass(path)
    assert problem in _one_line_error(ei, path)


def test_amass_missing_file(tmp_path):
    with pytest.raises(MotionError, match="no such file"):
        load_amass(tmp_path / "nope.npz")


def test_clamp_labels():
    segs = clamp_labels([LabelSegment(-1.0, 0.5, "a"), LabelSegment(0.2, -1.0, "b"),
                         LabelSegment(3.0, 4.0, "c")], 2.0)  # fmt: skip
    assert [(s.start_s, s.end_s) for s in segs] == [(0.0, 0.5), (0.2, 2.0)]


# ---------------------------------------------------------------- BABEL


BABEL_DOC = {
    "1001": {
        "babel_sid": 1001, "feat_p": "CMU/CMU/07/07_05_poses.npz", "dur": 4.0,
        "seq_ann": {"labels": [{"raw_label": "walk forward", "proc_label": "walk",
                                "seg_id": "a", "act_cat": ["walk"]}]},
        "frame_ann": {"labels": [
            {"raw_label": "Turn  around", "proc_label": "turn", "start_t": 2.5, "end_t": 4.2},
            {"raw_label": "walk", "proc_label": "walk", "start_t": 0.0, "end_t": 2.5},
        ]},
    },
    "1002": {
        "babel_sid": 1002, "feat_p": "BMLrub/BioMotionLab_NTroje/rub001/0001_treadmill_norm_poses.npz",
        "dur": 10.0, "frame_ann": None,
        "seq_ann": {"labels": [{"raw_label": "jog on treadmill", "proc_label": "jog"}]},
    },
}  # fmt: skip


def test_babel(tmp_path):
    f = tmp_path / "train.json"
    f.write_text(json.dumps(BABEL_DOC))
    by_path = load_babel(f)
    segs = by_path["CMU/CMU/07/07_05_poses.npz"]
    assert [(s.start_s, s.end_s, s.text) for s in segs] == [
        (0.0, 2.5, "walk"),
        (2.5, 4.0, "Turn around"),
    ]
    tread = by_path["BMLrub/BioMotionLab_NTroje/rub001/0001_treadmill_norm_poses.npz"]
    assert [(s.start_s, s.end_s, s.text) for s in tread] == [(0.0, 10.0, "jog on treadmill")]
    proc = load_babel(f, text="proc", seq_labels="always")["CMU/CMU/07/07_05_poses.npz"]
    assert sorted(s.text for s in proc) == ["turn", "walk", "walk"]
    # matching a local AMASS path by suffix, SMPL-H or SMPL-X names
    assert babel_labels_for(by_path, "/data/amass/CMU/07/07_05_poses.npz") == segs
    assert babel_labels_for(by_path, "D:\\amass\\CMU\\07\\07_05_stageii.npz") == segs
    assert babel_labels_for(by_path, "/x/rub001/0001_treadmill_norm_poses.npz") == tread
    assert babel_labels_for(by_path, "/data/amass/CMU/08/07_05_poses.npz") == []
    by_path["KIT/07/07_05_poses.npz"] = []
    with pytest.raises(MotionError, match="ambiguous"):
        babel_labels_for(by_path, "/data/07/07_05_poses.npz")


@pytest.mark.parametrize(
    "text, problem",
    [
        ("", "empty file"),
        ("{not json", "not valid JSON"),
        ("[1, 2]", "expected a JSON object"),
        (json.dumps({"1": {"dur": 1.0, "seq_ann": None, "frame_ann": None}}), "no `feat_p`"),
        (json.dumps({"1": {"feat_p": "a/b.npz", "seq_ann": None}}), "no `dur`"),
        (json.dumps({"1": {"feat_p": "a/b.npz", "dur": 2.0, "frame_ann": {"labels": [
            {"raw_label": "x", "start_t": "zero", "end_t": 1.0}]}}}), "start_t must be a number"),
        (json.dumps({"1": {"feat_p": "a/b.npz", "dur": 2.0, "frame_ann": {"labels": [
            {"raw_label": "x", "start_t": 1.5, "end_t": 1.0}]}}}), "ends (1.0) before it starts"),
        (json.dumps({"1": {"feat_p": "a/b.npz", "dur": 2.0, "seq_ann": {"labels": [{}]}}}),
         "without text"),
        (json.dumps({"1": {"feat_p": "a/b.npz", "dur": 2.0, "seq_ann": [1]}}), "`labels` list"),
    ],
)  # fmt: skip
def test_babel_bad_input(tmp_path, text, problem):
    f = tmp_path / "babel.json"
    f.write_text(text)
    with pytest.raises(MotionError) as ei:
        load_babel(f)
    assert problem in _one_line_error(ei, f)


# ---------------------------------------------------------------- HumanML3D


def test_humanml3d(tmp_path):
    f = tmp_path / "000021.txt"
    f.write_text(
        "a man walks forward.#a/DET man/NOUN walk/VERB forward/ADV#0.0#0.0\n"
        "\n"
        "someone turns around#someone/PRON turn/VERB around/ADV#nan#nan\n"
        "a person jumps#a/DET person/NOUN jump/VERB#1.5#3.0\n"
        "then runs #2 laps#then/ADV run/VERB#2.0#9.0\n"
    )
    segs = load_humanml3d_text(f, duration_s=6.0)
    assert [(s.start_s, s.end_s, s.text) for s in segs] == [
        (0.0, 6.0, "a man walks forward."), (0.0, 6.0, "someone turns around"),
        (1.5, 3.0, "a person jumps"), (2.0, 6.0, "then runs #2 laps"),
    ]  # fmt: skip
    open_ended = load_humanml3d_text(f)
    assert open_ended[0].end_s == -1.0 and open_ended[3].end_s == 9.0
    # whole-clip captions resolve to the clip's end when given to an importer
    assert clamp_labels(open_ended, 4.0)[0].end_s == 4.0


@pytest.mark.parametrize(
    "text, problem",
    [
        ("", "no captions"),
        ("\n\n", "no captions"),
        ("a man walks#a/DET#0.0\n", "line 1: expected caption#tokens#start#end, got 3 fields"),
        ("ok#t#0#0\nbad#t#zero#1.0\n", "line 2: start 'zero' is not a number"),
        ("x#t#3.0#1.0\n", "bad times"),
        (" #t#0#0\n", "empty caption"),
    ],
)
def test_humanml3d_bad_input(tmp_path, text, problem):
    f = tmp_path / "h.txt"
    f.write_text(text)
    with pytest.raises(MotionError) as ei:
        load_humanml3d_text(f)
    assert problem in _one_line_error(ei, f)


# ---------------------------------------------------------------- poselib / DeepMimic (retargeted)


def _per_bone_error(src, motion, joint_map):
    """Mean and std over frames of each bone's direction error (deg), by its far body."""
    from uniphys_rl.motion.importers.retarget import bone_pairs

    pos, _ = forward_kinematics(motion.root_pos.double(), motion.local_rot.double())
    sp = src.joint_positions().double()
    out = {}
    for p in bone_pairs(src, joint_map):
        a, b = pos[:, p.child] - pos[:, p.body], sp[:, p.src_child] - sp[:, p.src_body]
        ang = torch.rad2deg(torch.acos(torch.cosine_similarity(a, b, dim=-1).clamp(-1, 1)))
        out[BODY_NAMES[p.child]] = (float(ang.mean()), float(ang.std()))
    return out


def _rest_error(src, joint_map):
    """Per-bone error of the source's own rest pose: what no motion can change."""
    from uniphys_rl.motion.importers.retarget import SourceMotion, retarget

    J = len(src.names)
    rest = SourceMotion(src.names, src.parents, src.offsets,
                        src.rest_rot()[None].expand(2, J, 4).clone(),
                        torch.zeros(2, 3, dtype=src.offsets.dtype), src.fps, src.rest_global_rot)  # fmt: skip
    m = retarget(rest, joint_map, name="rest")
    return {k: v[0] for k, v in _per_bone_error(rest, m, joint_map).items()}


# Pelvis -> hip bones: the source's hips sit at pelvis height, ours 9 cm below, so these two
# bones differ by a constant ~53 deg (skeleton geometry, not motion), which lifts the "legs"
# group of bone_direction_error_deg to ~13 deg on every clip.
STRUCTURAL = ("L_Hip", "R_Hip")


def _check_retarget(src, motion, joint_map):
    from uniphys_rl.motion.importers.retarget import bone_direction_error_deg

    err = bone_direction_error_deg(src, motion, joint_map)
    assert err["spine"] < 10.0 and err["arms"] < 10.0, err
    per_bone = _per_bone_error(src, motion, joint_map)
    rest = _rest_error(src, joint_map)
    for name, (mean, std) in per_bone.items():
        # every bone moves exactly as the source's: its error is the rest-pose residual
        assert std < 0.5 and abs(mean - rest[name]) < 0.5, (name, mean, std, rest[name])
        assert name in STRUCTURAL or mean < 10.0, (name, mean)
    legs = [per_bone[n][0] for n in per_bone if n in ("L_Knee", "L_Ankle", "L_Toe", "R_Knee",
                                                       "R_Ankle", "R_Toe")]  # fmt: skip
    assert len(legs) == 6 and sum(legs) / 6 < 10.0
    q = foot_metrics(prepare(motion))
    assert q["penetration_m"] <= 0.02
    return err, q


def test_poselib_amp_clips(amp_dir):
    from uniphys_rl.motion.importers.poselib import AMP_JOINT_MAP, load_poselib, poselib_source

    files = sorted(amp_dir.glob("*.npy"))
    assert len(files) == 2
    for f in files:
        m = load_poselib(f, labels=[LabelSegment(0.0, -1.0, f.stem)])
        assert m.fps == 60.0 and m.meta["format"] == "poselib" and m.meta["loop"] is False
        assert m.labels[0].end_s == pytest.approx(m.duration_s)
        src = poselib_source(f)
        assert m.num_frames == src.num_frames
        _, q = _check_retarget(src, m, AMP_JOINT_MAP)
        assert q["speed_mps"] < 1.5  # hop and dance stay near the spot


def _skeleton_motion(J=15, T=3):
    from uniphys_rl.motion.importers.poselib import AMP_JOINT_MAP

    names = sorted(set(AMP_JOINT_MAP.values()) - {"left_toe", "right_toe"})
    names = ["pelvis"] + [n for n in names if n != "pelvis"]
    rot = np.zeros((T, J, 4), np.float32)
    rot[..., 3] = 1.0
    off = np.zeros((J, 3), np.float32)
    off[1:, 2] = -0.2

    def a(x):
        return {"arr": x, "context": {"dtype": str(x.dtype)}}

    return {
        "rotation": a(rot), "root_translation": a(np.zeros((T, 3), np.float32)),
        "skeleton_tree": {"node_names": names, "parent_indices": a(np.array([-1] + [0] * (J - 1))),
                          "local_translation": a(off)},
        "is_local": True, "fps": 60, "__name__": "SkeletonMotion",
    }  # fmt: skip


def _dump(path, obj):
    np.save(path, np.array(obj, dtype=object), allow_pickle=True)
    return path


def test_poselib_minimal_file(tmp_path):
    from uniphys_rl.motion.importers.poselib import load_poselib

    m = load_poselib(_dump(tmp_path / "ok.npy", _skeleton_motion()))
    assert m.num_frames == 3 and m.fps == 60.0


def _sm_with(**changes):
    d = _skeleton_motion()
    for k, v in changes.items():
        d[k] = v
    return d


@pytest.mark.parametrize(
    "make, problem",
    [
        (lambda p: (p.write_bytes(b""), p)[1], "empty file"),
        (lambda p: (p.write_text("{}"), p)[1], "not a numpy .npy file"),
        (lambda p: (np.save(p, np.zeros((3, 4))), p)[1], "expected a pickled SkeletonMotion dict"),
        (lambda p: _dump(p, {"rotation": 1}), "no `skeleton_tree`"),
        (lambda p: _dump(p, _sm_with(rotation={"arr": np.zeros((3, 14, 4))})),
         "`rotation` must be (T, 15, 4)"),
        (lambda p: _dump(p, _sm_with(root_translation={"arr": np.zeros((3, 2))})),
         "`root_translation` must be (3, 3)"),
        (lambda p: _dump(p, _sm_with(rotation={"arr": np.full((3, 15, 4), np.nan)})), "NaN"),
        (lambda p: _dump(p, _sm_with(fps=None)), "`fps` must be a number"),
        (lambda p: _dump(p, _sm_with(rotation={"arr": np.zeros((0, 15, 4))},
                                     root_translation={"arr": np.zeros((0, 3))})), "no frames"),
        (lambda p: _dump(p, {**_skeleton_motion(), "skeleton_tree": {
            **_skeleton_motion()["skeleton_tree"],
            "node_names": [f"n{i}" for i in range(15)]}}), "skeleton lacks joints"),
    ],
)  # fmt: skip
def test_poselib_bad_input(tmp_path, make, problem):
    from uniphys_rl.motion.importers.poselib import load_poselib

    path = make(tmp_path / "bad.npy")
    with pytest.raises(MotionError) as ei:
        load_poselib(path)
    assert problem in _one_line_error(ei, path)


def _motions_dir() -> Path:
    pybullet_data = pytest.importorskip("pybullet_data", reason="pybullet is not installed")
    d = Path(pybullet_data.getDataPath()) / "data" / "motions"
    if not d.is_dir():
        pytest.skip(f"pybullet_data has no DeepMimic motions at {d}")
    return d


# (clip, min, max forward speed m/s): walking and running forward at human speeds
SPEEDS = {"walk": (0.6, 1.8), "run": (2.5, 5.0)}


def test_deepmimic_all_clips():
    from uniphys_rl.motion.importers.deepmimic import (
        DEEPMIMIC_JOINT_MAP,
        deepmimic_source,
        load_deepmimic,
    )

    files = sorted(_motions_dir().glob("humanoid3d_*.txt"))
    assert len(files) == 15
    for f in files:
        m = load_deepmimic(f)
        src, loop = deepmimic_source(f)
        assert m.meta["loop"] is loop and loop == (json.loads(f.read_text())["Loop"] == "wrap")
        assert m.num_frames == src.num_frames
        _, q = _check_retarget(src, m, DEEPMIMIC_JOINT_MAP)
        clip = m.name.split("/")[-1]
        if clip in SPEEDS:
            lo, hi = SPEEDS[clip]
            assert lo < q["speed_mps"] < hi, (clip, q["speed_mps"])
            # forward is +x of the character: the root heading and the travel agree
            d = m.root_pos[-1, :2] - m.root_pos[0, :2]
            fwd = quat_to_matrix(m.local_rot[0, 0].double())[:2, 0].float()
            assert torch.dot(d / d.norm(), fwd / fwd.norm()) > 0.9


def test_deepmimic_skeleton_matches_pybullet_urdf():
    """HUMANOID3D_JOINTS are pybullet's humanoid.urdf origins times globalScaling 0.25."""
    import xml.etree.ElementTree as ET

    from uniphys_rl.motion.importers.deepmimic import HUMANOID3D_JOINTS

    urdf = _motions_dir().parents[1] / "humanoid" / "humanoid.urdf"
    if not urdf.is_file():
        pytest.skip(f"no {urdf}")
    text = urdf.read_text(errors="replace").replace("\x00", "")  # the shipped file ends in NUL
    joints = {j.get("name"): j for j in ET.fromstring(text).iter("joint")}
    for name, parent, offset, width in HUMANOID3D_JOINTS:
        if parent is None:
            continue
        j = joints[name]
        assert j.find("parent").get("link") == parent
        xyz = [0.25 * float(v) for v in j.find("origin").get("xyz").split()]
        assert np.allclose(xyz, offset, atol=1e-6), name
        kind = {4: "spherical", 1: "revolute", 0: "fixed"}[width]
        assert j.get("type") == kind, name
        if width == 1:
            assert j.find("axis").get("xyz").split() == ["0.000000", "0.000000", "1.000000"]


def test_deepmimic_matches_amp_humanoid(amp_dir):
    """The AMP humanoid is DeepMimic's in Z-up: the same offsets after our axis change."""
    from uniphys_rl.motion.importers.deepmimic import DM_TO_OURS, HUMANOID3D_JOINTS
    from uniphys_rl.motion.importers.poselib import read_skeleton_motion

    sm = read_skeleton_motion(amp_dir / "amp_humanoid_hop.npy")
    amp = dict(zip(sm["names"], sm["offsets"].numpy(), strict=True))
    pairs = {"chest": "torso", "neck": "head", "right_hip": "right_thigh", "right_knee": "right_shin",
             "right_ankle": "right_foot", "right_shoulder": "right_upper_arm",
             "right_elbow": "right_lower_arm", "right_wrist": "right_hand"}  # fmt: skip
    for name, _, offset, _ in HUMANOID3D_JOINTS:
        if name.replace("left", "right") in pairs:
            target = pairs[name.replace("left", "right")].replace("right", name.split("_")[0])
            np.testing.assert_allclose(np.array(DM_TO_OURS) @ offset, amp[target], atol=1e-5)


def _dm_frame(t=0):
    q = [1.0, 0.0, 0.0, 0.0]
    return [1 / 30, 0.1 * t, 0.85, 0.0, *q, *q, *q, *q, 0.0, *q, *q, 0.0, *q, 0.0, *q, *q, 0.0]


def test_deepmimic_synthetic_and_irregular_durations(tmp_path):
    from uniphys_rl.motion.importers.deepmimic import load_deepmimic

    frames = [_dm_frame(t) for t in range(7)]
    frames[2][0] = 2 / 30  # one frame held twice as long: resampled onto 30 fps
    frames[-1][0] = 0.0
    f = tmp_path / "humanoid3d_test.txt"
    f.write_text(json.dumps({"Loop": "none", "Frames": frames}))
    m = load_deepmimic(f)
    assert m.name == "deepmimic/test" and m.fps == 30.0 and m.meta["loop"] is False
    assert m.num_frames == 8  # 7 s/30 of motion -> 8 frames
    # the root travels along x in DeepMimic and in our frame, standing upright
    assert m.root_pos[-1, 0] - m.root_pos[0, 0] == pytest.approx(
        0.6 * m.meta["retarget_scale"], abs=1e-4
    )
    assert torch.allclose(m.root_pos[:, 1], m.root_pos[0, 1])
    pos, _ = forward_kinematics(m.root_pos, m.local_rot)
    assert (pos[:, BODY_NAMES.index("Head"), 2] > pos[:, 0, 2] + 0.4).all()
    assert (pos[:, BODY_NAMES.index("L_Hip"), 1] > pos[:, BODY_NAMES.index("R_Hip"), 1]).all()


@pytest.mark.parametrize(
    "text, problem",
    [
        ("", "empty file"),
        ("[1, 2", "not valid JSON"),
        ('{"Loop": "wrap"}', "`Frames`"),
        ('{"Loop": "forever", "Frames": [[0]]}', "`Loop` must be"),
        ('{"Loop": "wrap", "Frames": []}', "non-empty list"),
        (json.dumps({"Loop": "wrap", "Frames": [_dm_frame()[:43], _dm_frame()]}),
         "frame 0 must have 44 numbers (a humanoid3d pose), got 43"),
        (json.dumps({"Loop": "wrap", "Frames": [_dm_frame(), _dm_frame()[:-1] + ["x"]]}),
         "frame 1 holds values that are not numbers"),
        (json.dumps({"Loop": "wrap", "Frames": [_dm_frame()]}), "at least 2 frames"),
        (json.dumps({"Loop": "wrap", "Frames": [_dm_frame(), _dm_frame()]}).replace("0.85", "NaN", 1),
         "NaN or infinite values in 1 of 2 frames (first at frame 0)"),
        (json.dumps({"Loop": "wrap", "Frames": [[0.0] + _dm_frame()[1:], _dm_frame()]}),
         "frame 0 has a non-positive duration"),
        (json.dumps({"Loop": "wrap", "Frames": [_dm_frame(), [1 / 30] + [0.0] * 43]}),
         "frame 1: the root quaternion is zero"),
    ],
)  # fmt: skip
def test_deepmimic_bad_input(tmp_path, text, problem):
    from uniphys_rl.motion.importers.deepmimic import load_deepmimic

    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(MotionError) as ei:
        load_deepmimic(f)
    assert problem in _one_line_error(ei, f)


def test_deepmimic_knee_and_elbow_hinges(tmp_path):
    """DeepMimic knee angles are negative in flexion, elbow angles positive: both bend forward
    limbs the anatomical way on our body (shin back, forearm forward)."""
    from uniphys_rl.motion.importers.deepmimic import load_deepmimic

    frames = []
    for _ in range(3):
        f = _dm_frame()
        f[20], f[29] = -1.2, 1.0  # right knee, right elbow
        frames.append(f)
    path = tmp_path / "bend.txt"
    path.write_text(json.dumps({"Loop": "none", "Frames": frames}))
    m = load_deepmimic(path)
    pos, _ = forward_kinematics(m.root_pos, m.local_rot)
    i = BODY_NAMES.index
    shin = pos[0, i("R_Ankle")] - pos[0, i("R_Knee")]
    thigh = pos[0, i("R_Knee")] - pos[0, i("R_Hip")]
    forearm = pos[0, i("R_Wrist")] - pos[0, i("R_Elbow")]
    upper = pos[0, i("R_Elbow")] - pos[0, i("R_Shoulder")]
    cos = torch.cosine_similarity
    assert thigh[2] < -0.35 and shin[0] < -0.3  # thigh down, shin swung back
    assert float(torch.rad2deg(torch.acos(cos(thigh, shin, dim=0)))) == pytest.approx(68.8, abs=1)
    assert upper[2] < -0.2 and forearm[0] > 0.15  # upper arm down, forearm forward
    assert float(torch.rad2deg(torch.acos(cos(upper, forearm, dim=0)))) == pytest.approx(
        57.3, abs=1
    )


def test_deepmimic_label_from_file_name():
    from uniphys_rl.motion.importers.deepmimic import label_from_stem

    assert label_from_stem("humanoid3d_spinkick") == "spin kick"
    assert label_from_stem("humanoid3d_getup_facedown") == "get up face down"
    assert label_from_stem("humanoid3d_dance_b") == "dance"
    assert label_from_stem("0walk_forward") == "walk forward"
    assert label_from_stem("turn_left1") == "turn left"
