"""BVH import: parser and FK on hand-written files, unit and alias handling, bad input, and the
retargeted CMU clips of ``../shared/data/cmu`` against contact, bone-direction and speed targets.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import torch

from uniphys_rl.motion import MotionError, foot_metrics, prepare
from uniphys_rl.motion.importers import load_motion
from uniphys_rl.motion.importers.bvh import (
    UNITS,
    bvh_source_motion,
    cmu_joint_map,
    load_bvh,
    parse_bvh,
)
from uniphys_rl.motion.importers.cmu_index import cmu_labels, load_cmu_index
from uniphys_rl.rotations import quat_angle, quat_conj, quat_mul

# ---- hand-written files ----------------------------------------------------------------------

# a root with an unusual channel order, a knee with another, a foot, an End Site
TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 Yrotation Xrotation Zrotation
    JOINT Foot
    {
      OFFSET 0 -10 0
      End Site
      {
        OFFSET 0 0 5
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
1 2 3 90 0 0 0 90 0
1 2 3 90 90 0 0 0 0
0.5 2.25 3 0.5 1.5 2.5 3.5 4.5 5.5
"""


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _ours(x, y, z):  # BVH (x, y, z) -> our axes (z, x, y)
    return torch.tensor([z, x, y], dtype=torch.float64)


def test_tiny_bvh_forward_kinematics(tmp_path):
    data = parse_bvh(_write(tmp_path, "tiny.bvh", TINY))
    assert [j.name for j in data.joints] == ["Hips", "Knee", "Foot", "Foot_End"]
    assert data.frames.shape == (3, 9) and data.frame_time == pytest.approx(0.04)
    src = bvh_source_motion(data, unit_m=1.0)
    assert src.names == ["Hips", "Knee", "Foot"] and src.parents == [-1, 0, 1]
    assert src.fps == pytest.approx(25.0)
    pos = src.joint_positions()
    # frame 0: root Rz(90) turns the knee offset (0,-10,0) to (10,0,0); the knee's Rx(90)
    # turns the foot offset to (0,0,-10)
    assert torch.allclose(pos[0, 0], _ours(1, 2, 3), atol=1e-9)
    assert torch.allclose(pos[0, 1], _ours(11, 2, 3), atol=1e-9)
    assert torch.allclose(pos[0, 2], _ours(11, 2, -7), atol=1e-9)
    # frame 1: root Z then X (R = Rz Rx): the knee offset goes to (0,0,-10) first
    assert torch.allclose(pos[1, 1], _ours(1, 2, -7), atol=1e-9)
    assert torch.allclose(pos[1, 2], _ours(1, 2, -17), atol=1e-9)


def test_tabs_and_crlf(tmp_path):
    text = TINY.replace(" ", "\t").replace("End\tSite", "End Site").replace("\n", "\r\n")
    path = tmp_path / "tabs.bvh"
    path.write_bytes(text.encode())
    ref = bvh_source_motion(parse_bvh(_write(tmp_path, "tiny.bvh", TINY)), 1.0)
    assert torch.equal(
        bvh_source_motion(parse_bvh(path), 1.0).joint_positions(), ref.joint_positions()
    )


# ---- the CMU clips ---------------------------------------------------------------------------

WALK_SPEED_MPS = (0.5, 2.0)
TARGET_GROUPS = ("legs", "spine", "arms")  # "girdle" bones differ by skeleton design


_CACHE: dict[Path, object] = {}


def load_bvh_cached(path: Path):
    if path not in _CACHE:
        _CACHE[path] = load_bvh(path)
    return _CACHE[path]


@pytest.fixture(scope="session")
def cmu_index(cmu_dir):
    return load_cmu_index(cmu_dir / "cmu-mocap-index-text.txt")


def test_cmu_clips_meet_targets(cmu_dir, cmu_index):
    rows, bad = [], []
    for f in sorted(cmu_dir.glob("*.bvh")):
        raw = load_bvh_cached(f)
        m = prepare(raw)
        fm = foot_metrics(m)
        err = raw.meta["bone_error_deg"]
        desc = cmu_index.get(f.stem, "")
        rows.append(
            f"{f.stem} {desc[:24]:24s} stance p95/max {100 * fm['stance_height_p95_m']:4.1f}/"
            f"{100 * fm['stance_height_max_m']:4.1f} cm pen {100 * fm['penetration_m']:3.1f} cm "
            + " ".join(f"{g} {err[g]:4.1f}" for g in (*TARGET_GROUPS, "girdle"))
            + f" speed {fm['speed_mps']:.2f}"
        )
        assert raw.meta["unit"] == "cmu" and raw.meta["dropped_reference_frame"], f.stem
        if f.stem in ("07_02", "08_04", "08_05"):  # sessions with a tilted floor
            assert 0.8 < raw.meta["floor_tilt_deg"] < 1.6, (f.stem, raw.meta["floor_tilt_deg"])
        assert raw.fps == pytest.approx(120.0, rel=1e-3) and m.fps == 30.0
        p95 = fm["stance_height_p95_m"]
        if not math.isnan(p95) and p95 > 0.03:
            bad.append(f"{f.stem}: stance height p95 {p95:.3f} m")
        if fm["penetration_m"] > 0.02:
            bad.append(f"{f.stem}: penetration {fm['penetration_m']:.3f} m")
        for g in TARGET_GROUPS:
            if err[g] >= 10.0:
                bad.append(f"{f.stem}: {g} bone error {err[g]:.1f} deg")
        if "walk" in desc and not WALK_SPEED_MPS[0] <= fm["speed_mps"] <= WALK_SPEED_MPS[1]:
            bad.append(f"{f.stem}: walking at {fm['speed_mps']:.2f} m/s")
    print("\n" + "\n".join(rows))
    assert len(rows) >= 1
    assert not bad, "\n".join(bad)


def test_walking_clips_move_forward(cmu_dir, cmu_index):
    """Facing: the root's x axis points along the walk (checks the BVH -> our axes map)."""
    walks = [f for f in sorted(cmu_dir.glob("*.bvh")) if cmu_index.get(f.stem, "") == "walk"]
    assert walks
    for f in walks:
        m = load_bvh_cached(f)
        n = min(60, m.num_frames - 1)
        step = m.root_pos[n, :2] - m.root_pos[0, :2]
        fwd = quat_mul(m.local_rot[0, 0], torch.tensor([0.0, 1.0, 0.0, 0.0]))
        fwd = quat_mul(fwd, quat_conj(m.local_rot[0, 0]))[1:3]
        cos = torch.nn.functional.cosine_similarity(step, fwd, dim=0)
        assert cos > 0.8, (
            f"{f.stem}: walks at {math.degrees(math.acos(cos)):.0f} deg from its facing"
        )


def _scaled_copy(
    src: Path, dst: Path, factor: float, renames: dict[str, str] | None = None
) -> Path:
    """A copy of a BVH file with offsets and positions times ``factor`` and joints renamed."""
    data = parse_bvh(src)
    pos_cols = [
        j.first_channel + c
        for j in data.joints
        for c, ch in enumerate(j.channels)
        if ch.endswith("position")
    ]
    out, in_motion = [], False
    for line in src.read_text().splitlines():
        s = line.strip()
        if in_motion and s and not s.startswith(("Frames", "Frame Time")):
            vals = s.split()
            for c in pos_cols:
                vals[c] = repr(float(vals[c]) * factor)
            line = " ".join(vals)
        elif s.startswith("OFFSET"):
            line = "OFFSET " + " ".join(repr(float(v) * factor) for v in s.split()[1:])
        elif s.startswith(("JOINT", "ROOT")) and renames:
            key, name = s.split(None, 1)
            line = f"{key} {renames.get(name, name)}"
        in_motion = in_motion or s == "MOTION"
        out.append(line)
    dst.write_text("\n".join(out) + "\n")
    return dst


def _same_motion(a, b, pos_atol=1e-4, rot_deg=0.05):
    assert a.num_frames == b.num_frames
    assert torch.allclose(a.root_pos, b.root_pos, atol=pos_atol)
    d = quat_angle(quat_mul(quat_conj(a.local_rot.double()), b.local_rot.double()))
    assert float(torch.rad2deg(d).max()) < rot_deg


CLIP = "09_08"  # a short run


def test_metre_copy_gives_the_same_motion(cmu_dir, tmp_path):
    ref = load_bvh_cached(cmu_dir / f"{CLIP}.bvh")
    m = load_bvh(_scaled_copy(cmu_dir / f"{CLIP}.bvh", tmp_path / f"{CLIP}.bvh", UNITS["cmu"]))
    assert m.meta["unit"] == "m" and m.meta["dropped_reference_frame"]
    _same_motion(ref, m)
    assert m.meta["retarget_scale"] == pytest.approx(ref.meta["retarget_scale"], rel=1e-6)


def test_3ds_max_aliases(cmu_dir, tmp_path):
    renames = {
        f"{side}{a}": f"{side}{b}"
        for side in ("Left", "Right")
        for a, b in (("UpLeg", "Hip"), ("Leg", "Knee"), ("Foot", "Ankle"), ("ToeBase", "Toe"))
    }
    path = _scaled_copy(cmu_dir / f"{CLIP}.bvh", tmp_path / f"{CLIP}.bvh", 1.0, renames)
    jm = cmu_joint_map(parse_bvh(path))
    assert jm["L_Hip"] == "LeftHip" and jm["R_Toe"] == "RightToe"
    _same_motion(load_bvh_cached(cmu_dir / f"{CLIP}.bvh"), load_bvh(path))


def test_registry_finds_cmu_labels(cmu_dir):
    m = load_motion(cmu_dir / "16_12.bvh")
    assert m.name == "cmu/16_12" and [s.text for s in m.labels] == ["walk, veer left"]


# ---- reference frame ---------------------------------------------------------------------------


def test_real_frame_zero_is_kept(tmp_path):
    assert not load_bvh_tiny(tmp_path).meta["dropped_reference_frame"]


def load_bvh_tiny(tmp_path):
    """TINY on a body with arms and legs (required joints), 3 frames."""
    return load_bvh(_write(tmp_path, "body.bvh", _body_bvh()))


def _body_bvh(frames: list[str] | None = None) -> str:
    """A minimal humanoid BVH (CMU joint names, cm) with the given frame lines."""
    joints = [("Hips", None, (0, 0, 0)), ("LeftUpLeg", "Hips", (9, -5, 0)),
              ("LeftLeg", "LeftUpLeg", (0, -42, 0)), ("LeftFoot", "LeftLeg", (0, -40, 0)),
              ("RightUpLeg", "Hips", (-9, -5, 0)), ("RightLeg", "RightUpLeg", (0, -42, 0)),
              ("RightFoot", "RightLeg", (0, -40, 0)), ("Spine", "Hips", (0, 12, 0)),
              ("Head", "Spine", (0, 50, 0)), ("LeftArm", "Spine", (18, 35, 0)),
              ("LeftForeArm", "LeftArm", (28, 0, 0)), ("LeftHand", "LeftForeArm", (25, 0, 0)),
              ("RightArm", "Spine", (-18, 35, 0)), ("RightForeArm", "RightArm", (-28, 0, 0)),
              ("RightHand", "RightForeArm", (-25, 0, 0))]  # fmt: skip
    kids: dict[str | None, list] = {}
    for j in joints:
        kids.setdefault(j[1], []).append(j)
    lines = ["HIERARCHY"]

    def emit(j, depth):
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if j[1] is None else 'JOINT'} {j[0]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {j[2][0]} {j[2][1]} {j[2][2]}")
        n = 6 if j[1] is None else 3
        chans = "Xposition Yposition Zposition " * (n == 6) + "Zrotation Xrotation Yrotation"
        lines.append(f"{pad}  CHANNELS {n} {chans}")
        for c in kids.get(j[0], []):
            emit(c, depth + 1)
        if j[0] not in kids:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 -5 0", pad + "  }"])
        lines.append(pad + "}")

    emit(joints[0], 0)
    n_ch = 6 + 3 * (len(joints) - 1)
    if frames is None:  # frame 0 is a real pose (non-integer angles), then two more
        frames = [
            " ".join(
                [f"{0.1 * i + 0.37 * t:.4f}" for i in range(3)]
                + ["0"] * 3
                + [f"{1.3 * t + 0.21:.3f}"] * (n_ch - 6)
            )
            for t in range(3)
        ]
    lines += ["MOTION", f"Frames: {len(frames)}", "Frame Time: 0.0333333", *frames]
    return "\n".join(lines) + "\n"


def test_body_bvh_imports_in_centimetres(tmp_path):
    m = load_bvh_tiny(tmp_path)
    assert m.meta["unit"] == "cm" and m.num_frames == 3 and m.fps == pytest.approx(30.0, rel=1e-4)


# ---- bad input ----------------------------------------------------------------------------------


def _bad_cases() -> dict[str, tuple[str, str]]:
    good = _body_bvh()
    head, motion = good.split("MOTION\n")
    frames = motion.splitlines()[2:]
    n = len(frames[0].split())
    return {
        "empty": ("", "empty"),
        "no_hierarchy": ("MOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0\n", "HIERARCHY"),
        "no_motion": (head, "MOTION"),
        "channel_count": (good.replace(frames[1], frames[1] + " 0.5"), f"{n + 1} values"),
        "truncated": (good.rsplit("\n", 2)[0] + "\n", "truncated"),
        "short_line": (
            good.replace(frames[2], " ".join(frames[2].split()[:-3])),
            f"{n - 3} values",
        ),
        "non_numeric": (good.replace(frames[1], frames[1].replace("0", "x", 1)), "non-numeric"),
        "nan": (good.replace(frames[1], "nan " + frames[1].split(" ", 1)[1]), "NaN"),
        "bad_channels": (
            good.replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation", 1),
            "CHANNELS",
        ),
        "unbalanced": (good.replace("}\n", "", 1), "HIERARCHY"),
        "unknown_skeleton": (good.replace("LeftForeArm", "LeftElbowJoint"), "LeftForeArm"),
    }


@pytest.mark.parametrize("case", sorted(_bad_cases()))
def test_bad_input_names_the_file(tmp_path, case):
    text, needle = _bad_cases()[case]
    path = _write(tmp_path, f"{case}.bvh", text)
    with pytest.raises(MotionError) as info:
        load_bvh(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(path) + ": "), msg
    assert re.search(re.escape(needle), msg, re.IGNORECASE), msg


# ---- CMU index ----------------------------------------------------------------------------------


def test_cmu_index_real(cmu_index, cmu_dir):
    assert len(cmu_index) > 2000
    assert cmu_index["02_03"] == "run/jog" and cmu_index["16_57"] == "run/jog, sudden stop"
    assert cmu_labels("16_12.bvh", 3.6, cmu_index)[0].text == "walk, veer left"
    for line in (cmu_dir / "MANIFEST.tsv").read_text().splitlines()[1:]:
        clip, desc = line.split("\t")[:2]
        assert cmu_index[clip] == desc


def test_cmu_index_odd_characters(tmp_path):
    text = (
        "Carnegie-Mellon index \u201cquoted\u201d\r\n\r\nSubject #2 (various)\r\n"
        "02_01\twalk \u2013 \u201cfast\u201d\r\n2_2\tUnknown\r\n143_14\trun\u2019s end\r\n"
    )
    path = tmp_path / "index.txt"
    path.write_bytes(text.encode("utf-8"))
    idx = load_cmu_index(path)
    assert idx == {"02_01": 'walk - "fast"', "02_02": "", "143_14": "run's end"}
    assert cmu_labels("02_02", 1.0, idx) == [] and cmu_labels("nope", 1.0, idx) == []
    seg = cmu_labels("2_1", 2.5, idx)[0]
    assert (seg.start_s, seg.end_s, seg.text) == (0.0, 2.5, 'walk - "fast"')
    path.write_bytes(text.replace("\u2013", "-").encode("cp1252"))
    assert load_cmu_index(path)["02_01"] == 'walk - "fast"'
    (tmp_path / "empty.txt").write_text("nothing here\n")
    with pytest.raises(MotionError, match="empty.txt: no clip lines"):
        load_cmu_index(tmp_path / "empty.txt")
