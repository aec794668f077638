"""DeepMimic motion ``.txt`` files (humanoid3d, as shipped in ``pybullet_data/data/motions``).

A file is JSON ``{"Loop": "wrap" | "none", "Frames": [[44 numbers], ...]}``. Per frame:
duration to the next frame (s), root position (3, m), root rotation (w, x, y, z), then the
joints in order chest, neck, right hip (quaternion w-first), right knee (angle), right ankle,
right shoulder, right elbow (angle), left hip, left knee, left ankle, left shoulder, left elbow.
Knees and elbows are hinges about the joint's z axis (knee flexion negative, elbow positive).

Axes. DeepMimic is Y-up with x forward and z to the character's right, so
``v_ours = (x, -z, y)_dm`` (a rotation of +90 deg about x); every joint frame is aligned with
the world in the rest pose (arms down), so world rotations convert as ``M R M^T``.

The skeleton is :data:`HUMANOID3D_JOINTS`: DeepMimic's ``data/characters/humanoid3d.json``
offsets, which are pybullet's ``humanoid/humanoid.urdf`` joint origins times the
``globalScaling=0.25`` its DeepMimic environment loads it with (checked by the tests).
Frame durations need not be equal (some clips mix 1/60 and 1/30 s): the frames are resampled
to a uniform rate, the median frame rate of the file. ``"wrap"`` clips loop seamlessly:
``meta["loop"]`` is True. Some shipped clips hold quaternions of norm 0.58-1.12; they are
normalised, as DeepMimic does. The box feet get virtual toes as the AMP humanoid's do
(:func:`~uniphys_rl.motion.importers.poselib.add_virtual_toes`).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ...rotations import axis_angle_to_quat, quat_conj, quat_mul, quat_normalize, slerp
from ..clip import LabelSegment, Motion, MotionError
from .amass import clamp_labels
from .jsonio import read_json
from .poselib import add_virtual_toes, global_rotations

__all__ = [
    "load_deepmimic",
    "deepmimic_source",
    "read_deepmimic",
    "HUMANOID3D_JOINTS",
    "DEEPMIMIC_JOINT_MAP",
    "DM_TO_OURS",
]

FRAME_WIDTH = 44
# v_ours = DM_TO_OURS @ v_dm
DM_TO_OURS: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))

# (name, parent, offset from the parent in DeepMimic axes (m), width in a frame: 4 quaternion,
# 1 hinge angle about z, 0 fixed). Order of the frame data; wrists are fixed (no data).
# fmt: off
HUMANOID3D_JOINTS: tuple[tuple[str, str | None, tuple[float, float, float], int], ...] = (
    ("root", None, (0.0, 0.0, 0.0), 4),
    ("chest", "root", (0.0, 0.236151, 0.0), 4),
    ("neck", "chest", (0.0, 0.223894, 0.0), 4),
    ("right_hip", "root", (0.0, 0.0, 0.084887), 4),
    ("right_knee", "right_hip", (0.0, -0.421546, 0.0), 1),
    ("right_ankle", "right_knee", (0.0, -0.40987, 0.0), 4),
    ("right_shoulder", "chest", (-0.02405, 0.2435, 0.18311), 4),
    ("right_elbow", "right_shoulder", (0.0, -0.274788, 0.0), 1),
    ("right_wrist", "right_elbow", (0.0, -0.258947, 0.0), 0),
    ("left_hip", "root", (0.0, 0.0, -0.084887), 4),
    ("left_knee", "left_hip", (0.0, -0.421546, 0.0), 1),
    ("left_ankle", "left_knee", (0.0, -0.40987, 0.0), 4),
    ("left_shoulder", "chest", (-0.02405, 0.2435, -0.18311), 4),
    ("left_elbow", "left_shoulder", (0.0, -0.274788, 0.0), 1),
    ("left_wrist", "left_elbow", (0.0, -0.258947, 0.0), 0),
)
# fmt: on

# OUR body -> DeepMimic joint (the same correspondence as the AMP humanoid's, which is this
# character in Z-up axes).
DEEPMIMIC_JOINT_MAP: dict[str, str] = {
    "Pelvis": "root",
    "L_Hip": "left_hip",
    "L_Knee": "left_knee",
    "L_Ankle": "left_ankle",
    "R_Hip": "right_hip",
    "R_Knee": "right_knee",
    "R_Ankle": "right_ankle",
    "Spine": "chest",
    "Neck": "neck",
    "L_Shoulder": "left_shoulder",
    "L_Elbow": "left_elbow",
    "L_Wrist": "left_wrist",
    "R_Shoulder": "right_shoulder",
    "R_Elbow": "right_elbow",
    "R_Wrist": "right_wrist",
    "L_Toe": "left_toe",
    "R_Toe": "right_toe",
}
# virtual toes on the box feet (see poselib.add_virtual_toes)
DEEPMIMIC_TOES: dict[str, str] = {"left_ankle": "L_Toe", "right_ankle": "R_Toe"}


def read_deepmimic(path) -> dict:
    """Parse and check a DeepMimic motion file.

    Returns:
        ``frames (T, 44)`` float64 tensor, ``loop`` (bool), ``durations (T,)``.
    """
    path = Path(path)
    doc = read_json(path)
    if not isinstance(doc, dict) or "Frames" not in doc:
        raise MotionError(path, "expected a JSON object with `Frames` (a DeepMimic motion)")
    loop = doc.get("Loop", "none")
    if loop not in ("wrap", "none"):
        raise MotionError(path, f"`Loop` must be 'wrap' or 'none', got {loop!r}")
    frames = doc["Frames"]
    if not isinstance(frames, list) or not frames:
        raise MotionError(path, "`Frames` must be a non-empty list of frames")
    for i, f in enumerate(frames):
        if not isinstance(f, list) or len(f) != FRAME_WIDTH:
            n = len(f) if isinstance(f, list) else type(f).__name__
            raise MotionError(
                path, f"frame {i} must have {FRAME_WIDTH} numbers (a humanoid3d pose), got {n}"
            )
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in f):
            raise MotionError(path, f"frame {i} holds values that are not numbers")
    data = torch.tensor(frames, dtype=torch.float64)
    bad = ~torch.isfinite(data).all(-1)
    if bad.any():
        raise MotionError(
            path,
            f"NaN or infinite values in {int(bad.sum())} of {len(frames)} frames "
            f"(first at frame {int(bad.nonzero()[0, 0])})",
        )
    if data.shape[0] < 2:
        raise MotionError(path, f"a clip needs at least 2 frames, got {data.shape[0]}")
    dur = data[:-1, 0]
    if (dur <= 0).any():
        raise MotionError(
            path, f"frame {int((dur <= 0).nonzero()[0, 0])} has a non-positive duration"
        )
    return {"frames": data, "loop": loop == "wrap", "durations": data[:, 0]}


def _split(frames: torch.Tensor, path) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Root position ``(T, 3)`` and each joint's local quaternion ``(T, 4)`` (DeepMimic axes)."""
    root = frames[:, 1:4]
    local: dict[str, torch.Tensor] = {}
    col = 4
    z_axis = torch.tensor([0.0, 0.0, 1.0], dtype=frames.dtype)
    for name, _, _, width in HUMANOID3D_JOINTS:
        if width == 4:
            q = frames[:, col : col + 4]
            # shipped clips hold quaternions of norm 0.58-1.12; DeepMimic normalises them too
            n = q.norm(dim=-1)
            if (n < 1e-3).any():
                t = int((n < 1e-3).nonzero()[0, 0])
                raise MotionError(path, f"frame {t}: the {name} quaternion is zero")
            local[name] = quat_normalize(q)
        elif width == 1:
            local[name] = axis_angle_to_quat(frames[:, col : col + 1] * z_axis)
        else:
            local[name] = torch.zeros(frames.shape[0], 4, dtype=frames.dtype)
            local[name][:, 0] = 1.0
        col += width
    return root, local


def _uniform(times: torch.Tensor, root: torch.Tensor, local: dict[str, torch.Tensor], fps: float):
    """Resample irregularly timed frames onto ``fps`` (lerp positions, slerp rotations)."""
    n = int(math.floor(float(times[-1]) * fps + 1e-6)) + 1
    t = torch.arange(n, dtype=torch.float64) / fps
    i1 = torch.searchsorted(times, t, right=True).clamp(1, times.shape[0] - 1)
    i0 = i1 - 1
    a = ((t - times[i0]) / (times[i1] - times[i0])).clamp(0.0, 1.0)
    root = root[i0] + a[:, None] * (root[i1] - root[i0])
    local = {k: slerp(q[i0], q[i1], a[:, None]) for k, q in local.items()}
    return root, local


def deepmimic_source(path):
    """The :class:`~uniphys_rl.motion.importers.retarget.SourceMotion` of a DeepMimic file (our
    axes, uniform frame rate, virtual toes on the feet) and whether the clip loops."""
    from .retarget import SourceMotion

    path = Path(path)
    dm = read_deepmimic(path)
    frames = dm["frames"]
    root, local = _split(frames, path)
    dur = dm["durations"][:-1]
    fps = float(1.0 / dur.median())
    if abs(fps - round(fps)) < 0.01:
        fps = float(round(fps))  # 0.033332 s frames are 30 fps
    times = torch.cat((torch.zeros(1, dtype=torch.float64), dur.cumsum(0)))
    uniform = bool(((dur - 1.0 / fps).abs() < 1e-4).all())
    if not uniform:
        root, local = _uniform(times, root, local, fps)
    # DeepMimic axes -> ours: positions M p, rotations M R M^T (joint frames world-aligned at rest)
    m = torch.tensor(DM_TO_OURS, dtype=torch.float64)
    qm = torch.tensor([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0], dtype=torch.float64)
    names = [j[0] for j in HUMANOID3D_JOINTS]
    parents = [-1 if j[1] is None else names.index(j[1]) for j in HUMANOID3D_JOINTS]
    offsets = torch.tensor([j[2] for j in HUMANOID3D_JOINTS], dtype=torch.float64) @ m.T
    q = torch.stack([local[n] for n in names], dim=1)  # (T, J, 4), DeepMimic axes
    q = quat_mul(quat_mul(qm.expand_as(q), q), quat_conj(qm).expand_as(q))
    src = SourceMotion(
        names=names,
        parents=parents,
        offsets=offsets,
        global_rot=global_rotations(q, parents),
        root_pos=root @ m.T,
        fps=fps,
    )
    return add_virtual_toes(src, DEEPMIMIC_TOES), dm["loop"]


_WORDS = {"spinkick": "spin kick", "getup": "get up", "facedown": "face down", "faceup": "face up"}


def label_from_stem(stem: str) -> str:
    """A text label from a DeepMimic file name: prefix and digits dropped, words split.

    >>> label_from_stem("humanoid3d_getup_facedown"), label_from_stem("turn_right1")
    ('get up face down', 'turn right')
    """
    words = stem.removeprefix("humanoid3d_").strip("0123456789").replace("-", "_").split("_")
    words = [_WORDS.get(w, w) for w in words if w and not (len(w) == 1 and w.isalpha())]
    return " ".join(words) or stem


def load_deepmimic(path, labels=None, name: str | None = None) -> Motion:
    """Read a DeepMimic humanoid3d motion and retarget it onto our body.

    Args:
        path: the ``.txt`` (JSON) motion file.
        labels: optional :class:`LabelSegment` list, clipped to the clip; by default one label
            over the whole clip from the file name (:func:`label_from_stem`: ``humanoid3d_
            spinkick`` is "spin kick", ``walker/turn_right1`` is "turn right"), as the
            DeepMimic clips come with no text of their own.
        name: clip name (default ``"deepmimic/<stem without humanoid3d_>"``).

    Returns:
        The retargeted clip at the file's (median) frame rate; ``meta["loop"]`` is True for
        ``"wrap"`` clips.

    Raises:
        MotionError: one line naming the file: empty, not JSON, no ``Frames``, a frame
            without 44 numbers, NaN values, bad durations or quaternions.
    """
    from .retarget import retarget

    path = Path(path)
    src, loop = deepmimic_source(path)
    T, fps = src.num_frames, src.fps
    stem = path.stem.removeprefix("humanoid3d_")
    if labels is None:
        labels = [LabelSegment(0.0, (T - 1) / fps, label_from_stem(path.stem))]
    motion = retarget(
        src,
        DEEPMIMIC_JOINT_MAP,
        name=name or f"deepmimic/{stem}",
        source=str(path),
        labels=clamp_labels(labels, (T - 1) / fps),
        meta={"format": "deepmimic", "loop": loop, "source_fps": fps},
    )
    return motion.validate()
