"""BVH files (CMU 31-joint skeleton and its renamed / rescaled copies) -> :class:`Motion`.

Parsing. ``HIERARCHY`` declares joints (``ROOT`` / ``JOINT`` / ``End Site``) with an ``OFFSET``
and any ``CHANNELS`` list (any order, 0-6 channels); ``MOTION`` gives ``Frames:``,
``Frame Time:`` and one line of numbers per frame, in the hierarchy's channel order. Euler
channels compose in the order listed (``Zrotation Yrotation Xrotation`` is
``R = Rz Ry Rx``, degrees). Position channels replace the matching components of the joint's
offset (the usual reading: the root's are its absolute position).

Axes. BVH is Y-up; the CMU character faces +z with +x to its left, so
``(x, y, z)_ours = (z, x, y)_bvh`` (a proper rotation ``M``; rotations become ``M R M^T``).

Units are detected from the leg length (hip -> knee -> ankle, ~0.85 m for an adult): the
candidate of :data:`UNITS` that makes it closest to that (in ratio) wins. CMU's own unit is
``1/0.45`` inch = 0.05644 m.

Skeleton. Joint names are matched case-insensitively, without namespace prefixes
(``mixamorig:``), through :data:`ALIASES` (CMU / MotionBuilder names and the 3ds-Max-friendly
``LeftHip/LeftKnee/LeftAnkle/LeftToe``). The motion is retargeted onto our body with
:func:`.retarget.retarget`.

Reference frame. In the CMU conversions frame 0 is a reference pose, not motion: every rotation
channel is a whole number of degrees, nearly all of them 0 (plus a few fixed values such as
+-21 on the thighs), and the root stays at frame 1's position. Frame 0 is dropped only when all
of that holds and frame 1 is not of the same kind (real captured angles are never all whole
numbers), so a real frame 0 of other BVH files is kept. The reference pose (a T-pose) is then
the rest pose that the retargeter calibrates against; without one, the offsets' pose is used
with its legs turned vertical (CMU's spreads them by 20 degrees).

Floor. Some CMU sessions (subjects 02, 07, 08) have a floor tilted by about 1 degree: feet rise
by 2 cm per metre walked. :func:`.retarget.level_floor` removes it from the foot contacts,
and :func:`.retarget.settle_feet` puts the retargeted feet on one floor during contacts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ...rotations import (
    axis_angle_to_quat,
    matrix_to_quat,
    quat_apply,
    quat_conj,
    quat_from_two_vectors,
    quat_mul,
)
from ..clip import LabelSegment, Motion, MotionError
from .amass import clamp_labels
from .retarget import SourceMotion, bone_direction_error_deg, level_floor, retarget, settle_feet

__all__ = [
    "BvhJoint",
    "BvhData",
    "parse_bvh",
    "bvh_source_motion",
    "detect_unit",
    "cmu_joint_map",
    "resolve_names",
    "load_bvh",
    "ALIASES",
    "UNITS",
    "BVH_TO_OURS",
]

# v_ours = BVH_TO_OURS @ v_bvh: (x, y, z)_ours = (z, x, y)_bvh
BVH_TO_OURS: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
# length unit -> metres
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0254 / 0.45}
_ADULT_LEG_M = 0.85
# canonical (CMU MotionBuilder-friendly) joint name -> other names it goes by
ALIASES: dict[str, tuple[str, ...]] = {
    "Hips": ("Hip", "Pelvis", "Root"),
    "LeftUpLeg": ("LeftHip", "LeftThigh", "LeftUpperLeg"),
    "LeftLeg": ("LeftKnee", "LeftShin", "LeftLowerLeg"),
    "LeftFoot": ("LeftAnkle",),
    "LeftToeBase": ("LeftToe", "LeftToes"),
    "LowerBack": (),
    "Spine": (),
    "Spine1": ("Chest", "Spine2"),
    "Neck": (),
    "Neck1": (),
    "Head": (),
    "LeftShoulder": ("LeftCollar", "LeftClavicle"),
    "LeftArm": ("LeftUpArm", "LeftUpperArm"),
    "LeftForeArm": ("LeftLowArm", "LeftLowerArm", "LeftElbow"),
    "LeftHand": ("LeftWrist",),
    "LeftFingerBase": ("LeftFingers", "LeftHandIndex1"),
}
for _k, _v in list(ALIASES.items()):
    if _k.startswith("Left"):
        ALIASES["Right" + _k[4:]] = tuple("Right" + a[4:] for a in _v)
# our body -> canonical source joint; the first group is required
_REQUIRED = {
    "Pelvis": "Hips",
    "L_Hip": "LeftUpLeg", "L_Knee": "LeftLeg", "L_Ankle": "LeftFoot",
    "R_Hip": "RightUpLeg", "R_Knee": "RightLeg", "R_Ankle": "RightFoot",
    "Spine": "Spine", "Head": "Head",
    "L_Shoulder": "LeftArm", "L_Elbow": "LeftForeArm", "L_Wrist": "LeftHand",
    "R_Shoulder": "RightArm", "R_Elbow": "RightForeArm", "R_Wrist": "RightHand",
}  # fmt: skip
_OPTIONAL = {
    "L_Toe": "LeftToeBase", "R_Toe": "RightToeBase",
    "Torso": "LowerBack", "Chest": "Spine1", "Neck": "Neck",
    "L_Thorax": "LeftShoulder", "R_Thorax": "RightShoulder",
    "L_Hand": "LeftFingerBase", "R_Hand": "RightFingerBase",
}  # fmt: skip
_NECK_FALLBACK = "Neck1"  # CMU's upper neck, used for our Neck when "Neck" is missing


@dataclass
class BvhJoint:
    """One ``ROOT`` / ``JOINT`` / ``End Site`` of the hierarchy (raw file units and axes)."""

    name: str
    parent: int
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    channels: list[str] = field(default_factory=list)
    end_site: bool = False
    first_channel: int = 0  # column of its first channel in a frame line


@dataclass
class BvhData:
    """A parsed BVH file: hierarchy and ``frames (T, C)`` of raw channel values."""

    joints: list[BvhJoint]
    frame_time: float
    frames: np.ndarray

    @property
    def num_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)


_CHANNELS = {
    "xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation",
}  # fmt: skip


def _parse_hierarchy(lines: list[str], path) -> tuple[list[BvhJoint], int]:
    """Joints and the index of the line after the hierarchy."""
    joints: list[BvhJoint] = []
    stack: list[int] = []  # open joints
    pending: BvhJoint | None = None
    col = 0
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line:
            continue
        key, rest = (line.split(None, 1) + [""])[:2]
        kl = key.lower()
        if kl == "motion":
            if stack or pending is not None:
                raise MotionError(path, f"HIERARCHY not closed before MOTION (line {i})")
            return joints, i - 1
        if kl in ("root", "joint") or (kl == "end" and rest.strip().lower().startswith("site")):
            if kl == "root" and joints and not stack:
                raise MotionError(
                    path, f"more than one ROOT (line {i}): only one skeleton per file"
                )
            if kl != "root" and not stack:
                raise MotionError(path, f"{key} outside a ROOT (line {i})")
            end = kl == "end"
            name = rest.strip().rstrip("{").strip()
            if end:
                name = f"{joints[stack[-1]].name}_End"
            if not name:
                raise MotionError(path, f"{key} without a name (line {i})")
            pending = BvhJoint(name, stack[-1] if stack else -1, end_site=end)
            if line.endswith("{"):
                joints.append(pending)
                stack.append(len(joints) - 1)
                pending = None
        elif key == "{":
            if pending is None:
                raise MotionError(path, f"unexpected '{{' (line {i})")
            joints.append(pending)
            stack.append(len(joints) - 1)
            pending = None
        elif key == "}":
            if not stack:
                raise MotionError(path, f"unbalanced '}}' (line {i})")
            stack.pop()
        elif kl == "offset":
            if not stack:
                raise MotionError(path, f"OFFSET outside a joint (line {i})")
            vals = rest.split()
            try:
                off = tuple(float(v) for v in vals)
            except ValueError:
                raise MotionError(
                    path, f"non-numeric OFFSET (line {i}): {rest.strip()!r}"
                ) from None
            if len(off) != 3 or not all(math.isfinite(v) for v in off):
                raise MotionError(path, f"OFFSET needs 3 finite numbers (line {i})")
            joints[stack[-1]].offset = off  # type: ignore[assignment]
        elif kl == "channels":
            if not stack:
                raise MotionError(path, f"CHANNELS outside a joint (line {i})")
            parts = rest.split()
            if not parts or not parts[0].isdigit() or int(parts[0]) != len(parts) - 1:
                raise MotionError(path, f"CHANNELS count does not match its list (line {i})")
            names = [p.lower() for p in parts[1:]]
            unknown = [p for p in names if p not in _CHANNELS]
            if unknown or len(set(names)) != len(names):
                raise MotionError(path, f"bad CHANNELS {parts[1:]} (line {i})")
            j = joints[stack[-1]]
            if j.end_site:
                raise MotionError(path, f"End Site with CHANNELS (line {i})")
            j.channels, j.first_channel = names, col
            col += len(names)
        elif kl == "hierarchy":
            continue
        else:
            raise MotionError(path, f"unexpected {key!r} in HIERARCHY (line {i})")
    raise MotionError(path, "no MOTION section")


def parse_bvh(path: str | Path) -> BvhData:
    """Read and check a BVH file (raw units and axes); raises :class:`MotionError`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise MotionError(path, f"cannot read: {err.strerror or err}") from None
    if not text.strip():
        raise MotionError(path, "empty file")
    lines = text.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.strip())
    if lines[first].strip().upper() != "HIERARCHY":
        raise MotionError(path, "not a BVH file (no HIERARCHY at the start)")
    joints, i = _parse_hierarchy(lines[first + 1 :], path)
    i += first + 2  # the line after MOTION
    if not joints:
        raise MotionError(path, "HIERARCHY declares no joints")
    C = sum(len(j.channels) for j in joints)

    def header(key: str) -> str:
        nonlocal i
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines) or not " ".join(lines[i].split()).lower().startswith(key):
            raise MotionError(path, f"MOTION has no '{key.title()}:' line")
        value = lines[i].split(":", 1)[1].strip() if ":" in lines[i] else ""
        i += 1
        return value

    try:
        n_frames = int(header("frames"))
        frame_time = float(header("frame time"))
    except ValueError:
        raise MotionError(path, "bad 'Frames:' or 'Frame Time:' value") from None
    if n_frames < 1:
        raise MotionError(path, f"no frames (Frames: {n_frames})")
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise MotionError(path, f"Frame Time must be positive, got {frame_time}")
    rows = [ln.split() for ln in lines[i:] if ln.strip()]
    if len(rows) < n_frames:
        raise MotionError(path, f"truncated: {len(rows)} of {n_frames} declared frames")
    if len(rows) > n_frames:
        raise MotionError(path, f"{len(rows)} frame lines but 'Frames: {n_frames}'")
    for t, r in enumerate(rows):
        if len(r) != C:
            raise MotionError(
                path, f"frame {t} has {len(r)} values, the hierarchy declares {C} channels"
            )
    try:
        frames = np.array(rows, dtype=np.float64).reshape(n_frames, C)
    except ValueError:
        t = next(t for t, r in enumerate(rows) if not _all_numbers(r))
        raise MotionError(path, f"non-numeric value in frame {t}") from None
    bad = ~np.isfinite(frames).all(axis=1)
    if bad.any():
        raise MotionError(
            path,
            f"NaN or infinite values in {int(bad.sum())} of {n_frames} frames "
            f"(first at frame {int(np.flatnonzero(bad)[0])})",
        )
    return BvhData(joints, frame_time, frames)


def _all_numbers(row: list[str]) -> bool:
    try:
        [float(v) for v in row]
    except ValueError:
        return False
    return True


def _canonical(name: str) -> str:
    return name.rsplit(":", 1)[-1].replace("_", "").replace(" ", "").lower()


def resolve_names(data: BvhData) -> dict[str, str]:
    """Canonical (CMU) joint name -> this file's joint name, for the joints it has."""
    by_key = {_canonical(j.name): j.name for j in data.joints if not j.end_site}
    out: dict[str, str] = {}
    for canon, aliases in ALIASES.items():
        for cand in (canon, *aliases):
            if _canonical(cand) in by_key:
                out[canon] = by_key[_canonical(cand)]
                break
    return out


def cmu_joint_map(data: BvhData, path=None) -> dict[str, str]:
    """Our body name -> this file's joint name; :class:`MotionError` if required ones lack."""
    names = resolve_names(data)
    missing = [c for c in _REQUIRED.values() if c not in names]
    if missing:
        raise MotionError(
            path,
            f"unknown skeleton: no joint for {', '.join(missing)} "
            "(expected the CMU BVH skeleton or its known aliases)",
        )
    jm = {ours: names[c] for ours, c in _REQUIRED.items()}
    jm.update({ours: names[c] for ours, c in _OPTIONAL.items() if c in names})
    if "Neck" not in jm and _NECK_FALLBACK in names:
        jm["Neck"] = names[_NECK_FALLBACK]
    return jm


def _rest_positions(data: BvhData) -> np.ndarray:
    pos = np.zeros((len(data.joints), 3))
    for k, j in enumerate(data.joints):
        if j.parent >= 0:
            pos[k] = pos[j.parent] + np.asarray(j.offset)
    return pos


def detect_unit(data: BvhData, joint_map: dict[str, str]) -> tuple[str, float]:
    """``(unit name, metres per unit)`` from the rest leg length (see the module docstring)."""
    pos = _rest_positions(data)
    idx = {j.name: k for k, j in enumerate(data.joints)}
    leg = 0.0
    for side in "LR":
        h, k, a = (pos[idx[joint_map[f"{side}_{b}"]]] for b in ("Hip", "Knee", "Ankle"))
        leg += 0.5 * (np.linalg.norm(k - h) + np.linalg.norm(a - k))
    if not leg > 0:
        raise MotionError(None, "the legs have zero length")
    unit = min(UNITS, key=lambda u: abs(math.log(leg * UNITS[u] / _ADULT_LEG_M)))
    return unit, UNITS[unit]


def _is_reference_frame(data: BvhData) -> bool:
    """Frame 0 is a CMU-style reference pose (see the module docstring)."""
    if data.frames.shape[0] < 3:
        return False
    rot_cols, pos_cols = [], []
    for j in data.joints:
        for c, ch in enumerate(j.channels):
            (rot_cols if ch.endswith("rotation") else pos_cols).append(j.first_channel + c)
    if not rot_cols:
        return False
    f0, f1 = data.frames[0], data.frames[1]
    r0, r1 = f0[rot_cols], f1[rot_cols]
    whole = np.abs(r0 - np.round(r0)) < 1e-6
    whole1 = np.abs(r1 - np.round(r1)) < 1e-6
    root = [
        j.first_channel + c
        for c, ch in enumerate(data.joints[0].channels)
        if ch.endswith("position")
    ]
    span = max(np.abs(data.frames[:, pos_cols]).max(), 1e-9) if pos_cols else 1.0
    same_root = np.allclose(f0[root], f1[root], atol=1e-4 * span) if root else True
    return bool(whole.all() and (r0 == 0).mean() >= 0.75 and same_root and not whole1.all())


def _euler_quats(axes: list[str], deg: np.ndarray) -> torch.Tensor:
    """``(T, 4)`` rotation of a joint's rotation channels, composed in the listed order."""
    q = None
    for k, ax in enumerate(axes):
        v = torch.zeros(deg.shape[0], 3, dtype=torch.float64)
        v[:, "xyz".index(ax[0])] = torch.from_numpy(np.deg2rad(deg[:, k]))
        qa = axis_angle_to_quat(v)
        q = qa if q is None else quat_mul(q, qa)
    return q


def bvh_source_motion(data: BvhData, unit_m: float, frames: slice = slice(None)) -> SourceMotion:
    """The motion as a :class:`SourceMotion` in our axes and metres (End Sites left out)."""
    F = data.frames[frames]
    T = F.shape[0]
    m = torch.tensor(BVH_TO_OURS, dtype=torch.float64)
    qm = matrix_to_quat(m)
    keep = [k for k, j in enumerate(data.joints) if not j.end_site]
    new_index = {k: n for n, k in enumerate(keep)}
    names, parents, offsets, world = [], [], [], []
    root_pos = None
    for k in keep:
        j = data.joints[k]
        cols = F[:, j.first_channel : j.first_channel + len(j.channels)]
        rot_axes = [c for c in j.channels if c.endswith("rotation")]
        rot_vals = cols[:, [i for i, c in enumerate(j.channels) if c.endswith("rotation")]]
        if rot_axes:
            local = _euler_quats(rot_axes, rot_vals)
        else:
            local = torch.zeros(T, 4, dtype=torch.float64)
            local[:, 0] = 1.0
        local = quat_mul(quat_mul(qm.expand(T, 4), local), quat_conj(qm).expand(T, 4))
        off = np.asarray(j.offset, dtype=np.float64)
        if j.parent < 0:
            trans = np.broadcast_to(off, (T, 3)).copy()
            for i, c in enumerate(j.channels):
                if c.endswith("position"):
                    trans[:, "xyz".index(c[0])] = cols[:, i]
            root_pos = (torch.from_numpy(trans) @ m.T) * unit_m
            world.append(local)
        else:
            world.append(quat_mul(world[new_index[j.parent]], local))
        names.append(j.name)
        parents.append(new_index.get(j.parent, -1))
        offsets.append(m @ torch.from_numpy(off) * unit_m)
    return SourceMotion(
        names=names,
        parents=parents,
        offsets=torch.stack(offsets),
        global_rot=torch.stack(world, dim=1),
        root_pos=root_pos,
        fps=1.0 / data.frame_time,
    )


def _calibration_pose(
    src: SourceMotion, data: BvhData, unit_m: float, joint_map: dict[str, str], use_frame0: bool
) -> None:
    """Set ``src``'s rest pose to a standing one with vertical legs (in place).

    The pose is the CMU reference frame when there is one (a T-pose), else the offsets' pose
    (CMU's has its legs spread by ~20 degrees). Each leg's joints are then turned by the
    minimal rotation that makes hip -> ankle vertical, so that the feet are level as in our
    rest pose.
    """
    if use_frame0:
        ref = bvh_source_motion(data, unit_m, slice(0, 1))
        rest_rot = ref.global_rot[0].clone()
        pos = ref.joint_positions()[0]
    else:
        rest_rot = src.rest_rot().clone()
        pos = src.rest_positions()
    parents = src.parents
    down = torch.tensor([0.0, 0.0, -1.0], dtype=pos.dtype)
    for side in "LR":
        h, a = (src.names.index(joint_map[f"{side}_{b}"]) for b in ("Hip", "Ankle"))
        fix = quat_from_two_vectors(pos[a] - pos[h], down)
        sub = [h]
        for j in range(h + 1, len(parents)):
            if parents[j] in sub:
                sub.append(j)
        for j in sub:
            pos[j] = pos[h] + quat_apply(fix, pos[j] - pos[h])
            rest_rot[j] = quat_mul(fix, rest_rot[j])
    src.offsets = torch.stack(
        [
            pos[j] - pos[p] if p >= 0 else torch.zeros(3, dtype=pos.dtype)
            for j, p in enumerate(parents)
        ]
    )
    src.rest_global_rot = rest_rot


def _default_name(path: Path) -> str:
    return f"{path.parent.name}/{path.stem}" if path.parent.name else path.stem


def load_bvh(
    path: str | Path, labels: list[LabelSegment] | None = None, name: str | None = None
) -> Motion:
    """Read a BVH file and retarget it onto our body.

    Args:
        path: the ``.bvh`` file.
        labels: optional label segments, clipped to the clip's duration.
        name: clip name (default ``"<folder>/<stem>"``, e.g. ``"cmu/16_12"``).

    Returns:
        The clip at the file's frame rate (:func:`~uniphys_rl.motion.processing.prepare`
        resamples it and corrects the ground). ``meta`` holds ``format``, ``source_fps``,
        ``unit``, ``unit_m``, ``dropped_reference_frame``, ``floor_tilt_deg``,
        ``retarget_scale``, ``retarget_root_offset_m``, ``foot_settle_max_m`` and
        ``bone_error_deg`` (per group, see :func:`.retarget.bone_direction_error_deg`).

    Raises:
        MotionError: one line naming the file (empty, not BVH, bad channel counts, truncated,
            non-numeric or NaN values, unknown skeleton with the joints it lacks).

    Example:
        >>> m = load_bvh("cmu/16_12.bvh")  # doctest: +SKIP
        >>> m.fps, m.meta["unit"]  # doctest: +SKIP
        (120.0, 'cmu')
    """
    path = Path(path)
    data = parse_bvh(path)
    joint_map = cmu_joint_map(data, path)
    try:
        unit, unit_m = detect_unit(data, joint_map)
    except MotionError as err:
        raise MotionError(path, err.problem) from None
    drop = _is_reference_frame(data)
    src = bvh_source_motion(data, unit_m, slice(1, None) if drop else slice(None))
    _calibration_pose(src, data, unit_m, joint_map, use_frame0=drop)
    if src.num_frames < 2:
        raise MotionError(path, f"a clip needs at least 2 frames, got {src.num_frames}")
    feet = [joint_map[b] for b in ("L_Ankle", "R_Ankle", "L_Toe", "R_Toe") if b in joint_map]
    src, tilt = level_floor(src, feet)
    meta = {
        "format": "bvh",
        "source_fps": src.fps,
        "unit": unit,
        "unit_m": unit_m,
        "dropped_reference_frame": drop,
        "floor_tilt_deg": round(tilt, 3),
    }
    motion = retarget(
        src, joint_map, name=name or _default_name(path), source=str(path), meta=meta, foot_ik=True
    )
    motion = settle_feet(motion)
    err = bone_direction_error_deg(src, motion, joint_map)
    motion.meta["bone_error_deg"] = {k: round(v, 3) for k, v in err.items()}
    motion.labels = clamp_labels(labels, motion.duration_s)
    return motion.validate()
