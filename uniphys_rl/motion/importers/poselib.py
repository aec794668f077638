"""poselib ``SkeletonMotion`` ``.npy`` files (the AMP humanoid of IsaacGymEnvs) -> :class:`Motion`.

The file is a pickled dict (``numpy.load(path, allow_pickle=True).item()``): ``rotation``
``(T, J, 4)`` xyzw quaternions (local to the parent when ``is_local``, else global),
``root_translation (T, 3)`` metres, ``skeleton_tree`` {``node_names``, ``parent_indices``,
``local_translation (J, 3)``}, ``fps``; every array is stored as ``{"arr", "context"}``.
Unpickling runs code from the file: open only files you trust.

The AMP humanoid (15 bodies) is DeepMimic's humanoid3d in Z-up axes, x forward, y left: the
same world axes as ours, and its rest pose (all rotations identity) has the joint frames
aligned with the world, arms hanging down. Its joints are retargeted onto our body with
:data:`AMP_JOINT_MAP` by :func:`~uniphys_rl.motion.importers.retarget.retarget`.

Its feet are rigid boxes without toes, flat at rest like ours. So that the retargeter aligns
our feet with them (and not with the shin), each foot gets a virtual toe joint at our own
rest ankle -> toe vector (:func:`add_virtual_toes`): our foot then copies the source foot's
rotation and our toes stay straight.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch

from ...rotations import quat_mul, quat_normalize, xyzw_to_wxyz
from ..clip import Motion, MotionError
from .amass import clamp_labels

__all__ = [
    "load_poselib",
    "poselib_source",
    "read_skeleton_motion",
    "add_virtual_toes",
    "global_rotations",
    "AMP_JOINT_MAP",
]

# OUR body -> AMP humanoid joint. The AMP torso joint (0.236 m above the pelvis) sits where our
# Spine joint does (0.244 m) and its head joint where our Neck does; Torso, Chest, Head, the
# thoraxes, hands and toes keep identity local rotations.
AMP_JOINT_MAP: dict[str, str] = {
    "Pelvis": "pelvis",
    "L_Hip": "left_thigh",
    "L_Knee": "left_shin",
    "L_Ankle": "left_foot",
    "R_Hip": "right_thigh",
    "R_Knee": "right_shin",
    "R_Ankle": "right_foot",
    "Spine": "torso",
    "Neck": "head",
    "L_Shoulder": "left_upper_arm",
    "L_Elbow": "left_lower_arm",
    "L_Wrist": "left_hand",
    "R_Shoulder": "right_upper_arm",
    "R_Elbow": "right_lower_arm",
    "R_Wrist": "right_hand",
    "L_Toe": "left_toe",
    "R_Toe": "right_toe",
}
# the virtual toe joints added to the AMP feet (see add_virtual_toes)
AMP_TOES: dict[str, str] = {"left_foot": "L_Toe", "right_foot": "R_Toe"}


def _arr(d: dict, key: str, path, where: str = "") -> np.ndarray:
    if key not in d:
        raise MotionError(path, f"no `{where}{key}` in the SkeletonMotion dict")
    v = d[key]
    if isinstance(v, dict):
        if "arr" not in v:
            raise MotionError(path, f"`{where}{key}` is a dict without `arr`")
        v = v["arr"]
    if torch.is_tensor(v):
        v = v.detach().cpu().numpy()
    try:
        a = np.asarray(v)
    except Exception as err:
        raise MotionError(path, f"`{where}{key}` is not an array: {err}") from None
    if a.dtype.kind not in "fiub":
        raise MotionError(path, f"`{where}{key}` must be numeric, got dtype {a.dtype}")
    return a


def read_skeleton_motion(path) -> dict:
    """Load and check a SkeletonMotion file.

    Returns:
        ``names``, ``parents``, ``offsets (J, 3)``, ``rotation (T, J, 4)`` wxyz,
        ``root_translation (T, 3)`` (float64 tensors), ``is_local``, ``fps``.
    """
    path = Path(path)
    if not path.is_file():
        raise MotionError(path, "no such file")
    if path.stat().st_size == 0:
        raise MotionError(path, "empty file")
    try:
        obj = np.load(path, allow_pickle=True)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as err:
        raise MotionError(path, f"not a numpy .npy file ({type(err).__name__}: {err})") from None
    if isinstance(obj, np.lib.npyio.NpzFile):
        obj.close()
        raise MotionError(path, "an .npz archive, not a poselib SkeletonMotion .npy")
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ():
        obj = obj.item()
    if not isinstance(obj, dict):
        raise MotionError(path, f"expected a pickled SkeletonMotion dict, got {type(obj).__name__}")
    tree = obj.get("skeleton_tree")
    if not isinstance(tree, dict):
        raise MotionError(path, "no `skeleton_tree` dict")
    names = tree.get("node_names")
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
        raise MotionError(path, "`skeleton_tree.node_names` must be a list of names")
    J = len(names)
    parents = _arr(tree, "parent_indices", path, "skeleton_tree.").astype(np.int64).reshape(-1)
    offsets = _arr(tree, "local_translation", path, "skeleton_tree.").astype(np.float64)
    if parents.shape != (J,) or offsets.shape != (J, 3):
        raise MotionError(
            path,
            f"skeleton_tree of {J} nodes needs parent_indices ({J},) and local_translation "
            f"({J}, 3), got {parents.shape} and {offsets.shape}",
        )
    if J == 0 or parents[0] != -1 or any(not (0 <= parents[j] < j) for j in range(1, J)):
        raise MotionError(
            path, "skeleton_tree parents must list the root first, parents before children"
        )
    rot = _arr(obj, "rotation", path).astype(np.float64)
    root = _arr(obj, "root_translation", path).astype(np.float64)
    if rot.ndim != 3 or rot.shape[1:] != (J, 4):
        raise MotionError(path, f"`rotation` must be (T, {J}, 4), got {rot.shape}")
    T = rot.shape[0]
    if T == 0:
        raise MotionError(path, "the motion has no frames")
    if root.shape != (T, 3):
        raise MotionError(path, f"`root_translation` must be ({T}, 3), got {root.shape}")
    bad = ~(np.isfinite(rot).all(axis=(1, 2)) & np.isfinite(root).all(axis=1))
    if bad.any() or not np.isfinite(offsets).all():
        where = f"first at frame {int(np.flatnonzero(bad)[0])}" if bad.any() else "in the skeleton"
        raise MotionError(path, f"NaN or infinite values ({where})")
    norm = np.linalg.norm(rot, axis=-1)
    if (np.abs(norm - 1.0) > 0.1).any():
        raise MotionError(path, "`rotation` holds quaternions far from unit length")
    if T < 2:
        raise MotionError(path, f"a clip needs at least 2 frames, got {T}")
    fps = obj.get("fps")
    try:
        fps = float(np.asarray(fps).reshape(()))
    except (TypeError, ValueError):
        raise MotionError(path, f"`fps` must be a number, got {fps!r}") from None
    if not (np.isfinite(fps) and fps > 0):
        raise MotionError(path, f"`fps` must be positive, got {fps}")
    return {
        "names": list(names),
        "parents": [int(p) for p in parents],
        "offsets": torch.from_numpy(offsets),
        "rotation": quat_normalize(xyzw_to_wxyz(torch.from_numpy(rot))),
        "root_translation": torch.from_numpy(root),
        "is_local": bool(obj.get("is_local", True)),
        "fps": fps,
    }


def global_rotations(local_rot: torch.Tensor, parents) -> torch.Tensor:
    """World rotations ``(T, J, 4)`` from local ones along the tree (parents before children)."""
    out = [local_rot[:, 0]]
    for j in range(1, local_rot.shape[1]):
        out.append(quat_mul(out[parents[j]], local_rot[:, j]))
    return torch.stack(out, dim=1)


def add_virtual_toes(src, feet: dict[str, str], skeleton=None):
    """A copy of ``src`` with a toe joint on each source foot, rigid with the foot.

    Args:
        src: a :class:`~uniphys_rl.motion.importers.retarget.SourceMotion`.
        feet: source foot joint -> our toe body (e.g. ``{"left_foot": "L_Toe"}``); the new joint
            is named ``<left|right>_toe`` after the foot's side and sits at our rest offset of
            that toe body (world axes of the source's rest pose, which must have flat feet), so
            the retargeter's foot calibration is the identity.
    """
    from ...character.skeleton import default_skeleton
    from .retarget import SourceMotion

    skel = skeleton or default_skeleton()
    names, parents = list(src.names), list(src.parents)
    offsets, rot = [src.offsets.double()], [src.global_rot]
    rest = None if src.rest_global_rot is None else [src.rest_global_rot]
    for foot, toe in feet.items():
        j = src.names.index(foot)
        names.append(("left" if toe.startswith("L_") else "right") + "_toe")
        parents.append(j)
        # world axes of the rest pose, whose foot is flat like ours at rest
        off = skel.offsets(dtype=torch.float64)[skel.index(toe)]
        if rest is not None:
            rest.append(src.rest_global_rot[j : j + 1])
        offsets.append(off[None])
        rot.append(src.global_rot[:, j : j + 1])
    return SourceMotion(
        names=names,
        parents=parents,
        offsets=torch.cat(offsets).to(src.offsets.dtype),
        global_rot=torch.cat(rot, dim=1),
        root_pos=src.root_pos,
        fps=src.fps,
        rest_global_rot=None if rest is None else torch.cat(rest),
    )


def poselib_source(path, joint_map: dict[str, str] | None = None):
    """The :class:`~uniphys_rl.motion.importers.retarget.SourceMotion` of a SkeletonMotion file
    (with the AMP feet's virtual toes when ``joint_map`` is the default)."""
    from .retarget import SourceMotion

    path = Path(path)
    sm = read_skeleton_motion(path)
    jmap = AMP_JOINT_MAP if joint_map is None else joint_map
    toes = AMP_TOES if joint_map is None else {}
    virtual = {"left_toe", "right_toe"} if toes else set()
    needed = (set(jmap.values()) - virtual) | set(toes)
    missing = sorted(needed - set(sm["names"]))
    if missing:
        raise MotionError(
            path,
            f"skeleton lacks joints {', '.join(missing)} (AMP humanoid expected; "
            f"has {', '.join(sm['names'])})",
        )
    rot = sm["rotation"]
    g = global_rotations(rot, sm["parents"]) if sm["is_local"] else rot
    src = SourceMotion(
        names=sm["names"],
        parents=sm["parents"],
        offsets=sm["offsets"],
        global_rot=g,
        root_pos=sm["root_translation"],
        fps=sm["fps"],
    )
    return add_virtual_toes(src, toes) if toes else src


def load_poselib(
    path, labels=None, name: str | None = None, joint_map: dict[str, str] | None = None
) -> Motion:
    """Read a poselib ``SkeletonMotion`` ``.npy`` and retarget it onto our body.

    Args:
        path: the ``.npy`` file (a trusted pickle).
        labels: optional :class:`LabelSegment` list, clipped to the clip.
        name: clip name (default ``"poselib/<file stem>"``).
        joint_map: our body -> source joint (default :data:`AMP_JOINT_MAP`, which needs the AMP
            humanoid's joint names).

    Returns:
        The retargeted clip at the file's frame rate; ``meta`` has ``format``, ``loop``
        (False) and what the retargeter records.

    Raises:
        MotionError: one line naming the file: not a pickled SkeletonMotion, missing keys,
            wrong shapes, NaN values, a skeleton without the joints of ``joint_map``.
    """
    from .retarget import retarget

    path = Path(path)
    src = poselib_source(path, joint_map)
    motion = retarget(
        src,
        AMP_JOINT_MAP if joint_map is None else joint_map,
        name=name or f"poselib/{path.stem}",
        source=str(path),
        labels=clamp_labels(labels, (src.num_frames - 1) / src.fps),
        meta={"format": "poselib", "loop": False, "source_fps": src.fps},
    )
    return motion.validate()
