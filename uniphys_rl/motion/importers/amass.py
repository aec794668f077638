"""AMASS ``.npz`` files (SMPL, SMPL-H and SMPL-X stage-II layouts) -> :class:`Motion`.

Layouts read (``T`` frames, axis-angle per joint, SMPL joint order):

* SMPL-H (most of AMASS): ``poses (T, 156)``, ``trans (T, 3)``, ``mocap_framerate``.
* SMPL: ``poses (T, 72)`` (22 body joints + L_Hand, R_Hand).
* SMPL-X stage II: ``root_orient (T, 3)`` + ``pose_body (T, 63)`` and/or ``poses (T, 165)``,
  ``mocap_frame_rate``.

Only the 22 body joints (the first 66 pose numbers) are used; L_Hand / R_Hand take the SMPL
layout's values and stay identity for the others (their fingers are not on our body).

Axes. SMPL's canonical body frame is Y-up with x to the body's left and z forward; ours is
Z-up, x forward, y left, so ``v_ours = C v_smpl`` with ``C`` the permutation
``(x, y, z)_ours = (z, x, y)_smpl``. A local joint rotation ``R`` becomes ``C R C^T``. AMASS'
root orientation ``R_g`` already maps the canonical body into the Z-up world, so the root's
world rotation is ``R_g C^T``.

Root position. SMPL rotates the body about the pelvis joint ``J0`` of the rest mesh and then
adds ``trans``: the posed pelvis is at ``trans + J0`` (``J0`` unrotated, see ``smplx.lbs``), a
constant shift of ``trans``. ``J0`` depends on the shape; we use the neutral mean-shape SMPL
value :data:`SMPL_NEUTRAL_PELVIS_M` for every file (the vertical part is undone by ground
correction anyway, the horizontal part is a harmless constant).
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
import torch

from ...character.skeleton import MJCF_TO_SMPL, NUM_BODIES
from ...rotations import axis_angle_to_quat, matrix_to_quat, quat_conj, quat_mul
from ..clip import LabelSegment, Motion, MotionError

__all__ = [
    "load_amass",
    "smpl_to_motion",
    "clamp_labels",
    "SMPL_NEUTRAL_PELVIS_M",
    "SMPL_TO_OURS",
]

# Pelvis joint of the neutral mean-shape SMPL body at rest (J_regressor @ v_template), metres,
# SMPL canonical coordinates (Y-up, x left, z forward).
SMPL_NEUTRAL_PELVIS_M: tuple[float, float, float] = (-0.001795, -0.223333, 0.028219)

# v_ours = SMPL_TO_OURS @ v_smpl: (x, y, z)_ours = (z, x, y)_smpl, a proper rotation.
SMPL_TO_OURS: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))

_NUM_BODY_JOINTS = 22
# width of `poses` -> body model
_POSE_WIDTHS = {66: "smpl", 72: "smpl", 156: "smplh", 165: "smplx"}
_FPS_KEYS = ("mocap_framerate", "mocap_frame_rate", "fps")


def clamp_labels(labels, duration_s: float) -> list[LabelSegment]:
    """Label segments clipped to ``[0, duration_s]``.

    A negative ``end_s`` means "to the end of the clip" (the convention of label files that
    do not know the clip's length); segments starting after the clip are dropped.
    """
    out = []
    for seg in labels or ():
        if seg.start_s > duration_s:
            continue
        s = min(max(float(seg.start_s), 0.0), duration_s)
        e = duration_s if seg.end_s < 0 else min(max(float(seg.end_s), s), duration_s)
        out.append(LabelSegment(s, e, seg.text))
    return out


def smpl_to_motion(
    pose_aa: torch.Tensor,
    trans: torch.Tensor,
    fps: float,
    *,
    name: str,
    source: str = "",
    labels=None,
    meta: dict | None = None,
    pelvis_m=SMPL_NEUTRAL_PELVIS_M,
) -> Motion:
    """SMPL body pose parameters (already validated) -> :class:`Motion`.

    Args:
        pose_aa: ``(T, 22, 3)`` or ``(T, 24, 3)`` axis-angle in SMPL joint order, SMPL axes
            (entry 0 the AMASS root orientation into the Z-up world).
        trans: ``(T, 3)`` SMPL ``trans`` in the Z-up world, metres.
        fps: frame rate.
        pelvis_m: the rest pelvis joint ``J0`` (SMPL coordinates) added to ``trans``.
    """
    T, J = pose_aa.shape[:2]
    pose = pose_aa.double()
    q_smpl = axis_angle_to_quat(pose)  # (T, J, 4)
    if J < NUM_BODIES:
        pad = torch.zeros(T, NUM_BODIES - J, 4, dtype=q_smpl.dtype)
        pad[..., 0] = 1.0
        q_smpl = torch.cat((q_smpl, pad), dim=1)
    qc = matrix_to_quat(torch.tensor(SMPL_TO_OURS, dtype=torch.float64))
    qc = qc.expand_as(q_smpl[:, 1:])
    local = torch.empty_like(q_smpl)
    local[:, 1:] = quat_mul(quat_mul(qc, q_smpl[:, 1:]), quat_conj(qc))
    local[:, 0] = quat_mul(q_smpl[:, 0], quat_conj(qc[:, 0]))
    local = local[:, list(MJCF_TO_SMPL)]  # SMPL order -> MJCF order
    root = trans.double() + torch.tensor(pelvis_m, dtype=torch.float64)
    duration = (T - 1) / fps
    return Motion(
        name=name,
        root_pos=root.float(),
        local_rot=local.float(),
        fps=float(fps),
        source=source,
        labels=clamp_labels(labels, duration),
        meta=dict(meta or {}),
    )


def _default_name(path: Path) -> str:
    stem = path.stem
    for suffix in ("_poses", "_stageii", "_stagei"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    parent = path.parent.name
    return f"amass/{parent}/{stem}" if parent else f"amass/{stem}"


def _array(data, key: str, path: Path) -> np.ndarray:
    try:
        arr = np.asarray(data[key])
    except Exception as err:  # a corrupt member of the zip
        raise MotionError(path, f"cannot read `{key}`: {err}") from None
    if arr.dtype.kind not in "fiu":
        raise MotionError(path, f"`{key}` must be numeric, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def _text(value) -> str:
    v = np.asarray(value)
    v = v.item() if v.size == 1 else v
    return v.decode(errors="replace") if isinstance(v, bytes) else str(v)


def _frame_rate(data, path: Path) -> float:
    for key in _FPS_KEYS:
        if key in data:
            arr = _array(data, key, path)
            if arr.size != 1:
                raise MotionError(path, f"`{key}` must be one number, got shape {arr.shape}")
            fps = float(arr.reshape(()))
            if not (math.isfinite(fps) and fps > 0):
                raise MotionError(path, f"`{key}` must be a positive frame rate, got {fps}")
            return fps
    raise MotionError(path, "no frame rate: expected `mocap_framerate` or `mocap_frame_rate`")


def _body_pose(data, path: Path) -> tuple[np.ndarray, str]:
    """``(T, 22 or 24, 3)`` axis-angle and the body-model name."""
    if "root_orient" in data and "pose_body" in data:
        root = _array(data, "root_orient", path)
        body = _array(data, "pose_body", path)
        if root.ndim != 2 or root.shape[1] != 3:
            raise MotionError(path, f"`root_orient` must be (T, 3), got {root.shape}")
        if body.ndim != 2 or body.shape[1] != 63 or body.shape[0] != root.shape[0]:
            raise MotionError(path, f"`pose_body` must be ({root.shape[0]}, 63), got {body.shape}")
        return np.concatenate((root, body), axis=1).reshape(-1, 22, 3), "smplx"
    if "poses" not in data:
        keys = ", ".join(sorted(data.keys())) or "none"
        raise MotionError(path, f"no `poses` array (keys: {keys}); not an AMASS motion file")
    poses = _array(data, "poses", path)
    if poses.ndim != 2 or poses.shape[1] not in _POSE_WIDTHS:
        widths = "/".join(str(w) for w in _POSE_WIDTHS)
        raise MotionError(path, f"`poses` must be (T, {widths}), got {poses.shape}")
    model = _POSE_WIDTHS[poses.shape[1]]
    joints = 24 if poses.shape[1] == 72 else _NUM_BODY_JOINTS
    return poses[:, : 3 * joints].reshape(-1, joints, 3), model


def load_amass(path, labels=None, name: str | None = None) -> Motion:
    """Read an AMASS ``.npz`` into a :class:`Motion` on the built-in skeleton.

    Args:
        path: the ``.npz`` file.
        labels: optional :class:`LabelSegment` list (e.g. from BABEL or HumanML3D); clipped to
            the clip's duration.
        name: clip name (default ``"amass/<folder>/<file stem without _poses/_stageii>"``).

    Returns:
        The clip at the file's frame rate, root at the pelvis (see the module docstring).
        ``meta`` holds ``format``, ``body_model``, ``gender``, ``betas`` and ``source_fps``.

    Raises:
        MotionError: one line naming the file: not an npz, missing ``poses``/``trans``/frame
            rate, wrong shapes, no frames, NaN values.

    Example:
        >>> m = load_amass("CMU/07/07_05_poses.npz")  # doctest: +SKIP
        >>> m.local_rot.shape  # doctest: +SKIP
        torch.Size([T, 24, 4])
    """
    path = Path(path)
    if not path.is_file():
        raise MotionError(path, "no such file")
    if not zipfile.is_zipfile(path):
        raise MotionError(path, "not an .npz (zip) archive")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:
        raise MotionError(path, f"cannot read as .npz: {type(err).__name__}: {err}") from None
    with data:
        pose, model = _body_pose(data, path)
        if "surface_model_type" in data:
            model = _text(data["surface_model_type"]) or model
        T = pose.shape[0]
        if T == 0:
            raise MotionError(path, "the motion has no frames")
        if "trans" not in data:
            raise MotionError(path, "no `trans` array (root translation)")
        trans = _array(data, "trans", path)
        if trans.shape != (T, 3):
            raise MotionError(
                path, f"`trans` must be ({T}, 3) to match the poses, got {trans.shape}"
            )
        fps = _frame_rate(data, path)
        bad = ~(np.isfinite(pose).all(axis=(1, 2)) & np.isfinite(trans).all(axis=1))
        if bad.any():
            raise MotionError(
                path,
                f"NaN or infinite values in {int(bad.sum())} of {T} frames "
                f"(first at frame {int(np.flatnonzero(bad)[0])})",
            )
        if T < 2:
            raise MotionError(path, f"a clip needs at least 2 frames, got {T}")
        meta = {"format": "amass", "body_model": model, "source_fps": fps}
        if "gender" in data:
            meta["gender"] = _text(data["gender"])
        if "betas" in data:
            betas = np.asarray(data["betas"], dtype=np.float64).reshape(-1)
            meta["betas"] = [round(float(b), 6) for b in betas[:16]]
    motion = smpl_to_motion(
        torch.from_numpy(pose),
        torch.from_numpy(trans),
        fps,
        name=name or _default_name(path),
        source=str(path),
        labels=labels,
        meta=meta,
    )
    return motion.validate()
