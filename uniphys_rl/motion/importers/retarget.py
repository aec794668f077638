"""Rotation retargeting of a source skeleton's motion onto ours by rest-pose alignment.

Importers of skeleton formats (BVH, poselib, DeepMimic) convert their file into a
:class:`SourceMotion` (world joint rotations in our axes, metres) and call :func:`retarget`
with a map ``our body name -> source joint name``.

Method. Let ``S_s(t)`` be the world rotation of source joint ``s``, ``R_s`` its world rotation in
the rest pose that ``offsets`` describe, and ``C_j`` a constant *calibration* rotation of our
body ``j`` (mapped to ``s``). Our rest pose has identity rotations everywhere, so a bone
``j -> k`` of ours points along ``a_jk`` (our rest offsets, summed) at rest, and the matching
source bone ``s -> map(k)`` along ``b_jk`` (the source rest positions' difference). Choosing

    G_j(t) = S_s(t) R_s^-1 C_j     with   C_j a_jk ~ b_jk

gives ``G_j(t) a_jk = S_s(t) R_s^-1 b_jk``: our bone turns exactly as the source bone does,
which is rigid in the frame of ``s``. ``C_j`` is

* the minimal rotation ``a -> b`` for one bone;
* for a body with a centre bone and a left/right pair (pelvis: spine + hips, chest: neck +
  shoulders), the rotation that aligns the centre bone exactly and the left-right axis as well
  as it can (TRIAD): it keeps the body upright when two skeletons place e.g. their hip joints
  differently relative to the pelvis;
* a Kabsch fit of the unit bone directions otherwise;
* the calibration of the nearest mapped ancestor for a body without mapped bones (a leaf such
  as the toes or the head: at the source's rest pose it has the rest rotation of its parent).

Source bones of zero length (CMU's ``LHipJoint``, ``LowerBack``, ``Neck``, ``LeftShoulder``
sit on their parents) are skipped and the bone extended to the next mapped body down the
chain. Unmapped bodies of ours keep an identity local rotation. Local rotations are then
``G_parent^-1 G_j``.

Root position: ``scale * p_s(t)`` plus a constant rest offset ``d`` (rotated with the source
root) that puts the centre of our hip joints on the source's scaled hip centre, so that our
feet land where the source's do. ``scale`` defaults to our leg length (hip -> knee -> ankle)
over the source's.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch

from ...character.skeleton import Skeleton, default_skeleton
from ...kinematics import forward_kinematics
from ...rotations import (
    matrix_to_quat,
    quat_apply,
    quat_conj,
    quat_from_two_vectors,
    quat_from_yaw,
    quat_identity,
    quat_mul,
    quat_normalize,
    quat_to_matrix,
)
from ..clip import LabelSegment, Motion, MotionError

__all__ = [
    "SourceMotion",
    "BonePair",
    "bone_pairs",
    "retarget",
    "bone_direction_error_deg",
    "GROUPS",
    "LEVEL_BODIES",
]

# bone groups (by the body at the far end of the bone) for bone_direction_error_deg
GROUPS: dict[str, tuple[str, ...]] = {
    "legs": ("L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe"),
    "spine": ("Torso", "Spine", "Chest", "Neck", "Head"),
    "arms": (
        "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist", "L_Hand",
        "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand",
    ),
}  # fmt: skip
# (hip, knee, ankle) chains whose length sets the default scale
_LEG_CHAINS = (("L_Hip", "L_Knee", "L_Ankle"), ("R_Hip", "R_Knee", "R_Ankle"))
# bodies whose rest pose is level in every humanoid skeleton (flat feet): yaw-only calibration
LEVEL_BODIES: tuple[str, ...] = ("L_Ankle", "R_Ankle")
_MIN_BONE_M = 2e-3  # source bones shorter than this have no direction


@dataclass
class SourceMotion:
    """A source skeleton's motion in our world axes (Z-up, x forward, y left), metres.

    Attributes:
        names: ``J`` source joint names.
        parents: parent index per joint (parents before children), ``-1`` for the root.
        offsets: ``(J, 3)`` vector from the parent joint to each joint in the rest pose, world
            axes, metres (the root's entry is ignored). With ``rest_global_rot`` ``None`` these
            are also the parent-frame offsets (as in BVH).
        global_rot: ``(T, J, 4)`` world rotation (wxyz) of every joint frame.
        root_pos: ``(T, 3)`` world position of the root joint, metres.
        fps: frame rate.
        rest_global_rot: ``(J, 4)`` world rotation of each joint frame in the rest pose that
            ``offsets`` describe; ``None`` means identity. The bone to joint ``j`` is rigid in
            its parent ``p``'s frame: ``x_j(t) = x_p(t) + S_p(t) R_p^-1 offsets[j]``.

    Example:
        >>> import torch
        >>> from uniphys_rl.rotations import quat_identity
        >>> src = SourceMotion(["hips", "knee"], [-1, 0], torch.tensor([[0.0, 0, 0], [0, 0, -0.4]]),
        ...                    quat_identity((5, 2)), torch.zeros(5, 3), fps=30.0)
        >>> src.joint_positions().shape
        torch.Size([5, 2, 3])
    """

    names: list[str]
    parents: list[int]
    offsets: torch.Tensor
    global_rot: torch.Tensor
    root_pos: torch.Tensor
    fps: float
    rest_global_rot: torch.Tensor | None = None

    @property
    def num_frames(self) -> int:
        return int(self.global_rot.shape[0])

    def rest_rot(self) -> torch.Tensor:
        """``(J, 4)`` rest-pose world rotations (identity where ``rest_global_rot`` is None)."""
        if self.rest_global_rot is None:
            return quat_identity((len(self.names),), dtype=self.global_rot.dtype)
        return self.rest_global_rot.to(self.global_rot.dtype)

    def rest_positions(self) -> torch.Tensor:
        """``(J, 3)`` joint positions in the rest pose, the root at the origin."""
        off = self.offsets.to(self.global_rot.dtype)
        pos = torch.zeros_like(off)
        for j, p in enumerate(self.parents):
            if p >= 0:
                pos[j] = pos[p] + off[j]
        return pos

    def joint_positions(self) -> torch.Tensor:
        """``(T, J, 3)`` world joint positions by forward kinematics."""
        off = self.offsets.to(self.global_rot.dtype)
        rest_inv = quat_conj(self.rest_rot())
        g = self.global_rot
        pos: list[torch.Tensor] = []
        for j, p in enumerate(self.parents):
            if p < 0:
                pos.append(self.root_pos.to(g.dtype))
            else:
                local = quat_apply(rest_inv[p], off[j])  # offset in the parent's joint frame
                pos.append(pos[p] + quat_apply(g[:, p], local.expand(g.shape[0], 3)))
        return torch.stack(pos, dim=1)

    def check(self, where: str) -> None:
        """Raise :class:`MotionError` (naming ``where``) on inconsistent shapes."""
        J = len(self.names)
        if len(self.parents) != J or tuple(self.offsets.shape) != (J, 3):
            raise MotionError(where, f"source skeleton: {J} names, {len(self.parents)} parents, "
                                     f"offsets {tuple(self.offsets.shape)}")  # fmt: skip
        if any(p >= j for j, p in enumerate(self.parents)) or self.parents[0] != -1:
            raise MotionError(where, "source skeleton: parents must come before their children")
        T = self.global_rot.shape[0]
        if self.global_rot.shape[1:] != (J, 4) or tuple(self.root_pos.shape) != (T, 3):
            raise MotionError(where, f"source motion: global_rot {tuple(self.global_rot.shape)}, "
                                     f"root_pos {tuple(self.root_pos.shape)} for {J} joints")  # fmt: skip


@dataclass(frozen=True)
class BonePair:
    """One of our bones ``body -> child`` and the matching source bone, at rest (metres)."""

    body: int  # our body index (the bone's driving body)
    child: int  # our body index at the far end
    src_body: int  # source joint index of map(body)
    src_child: int  # source joint index of map(child)
    ours_rest: torch.Tensor  # (3,) our rest vector body -> child
    src_rest: torch.Tensor  # (3,) the source's rest vector


def _resolve(src: SourceMotion, joint_map: dict[str, str], skel: Skeleton, where: str) -> dict[int, int]:
    bad_ours = [k for k in joint_map if k not in skel.names]
    bad_src = [v for v in joint_map.values() if v not in src.names]
    if bad_ours or bad_src:
        raise MotionError(where, f"joint map names unknown bodies {bad_ours} / source joints {bad_src}")
    if skel.names[0] not in joint_map:
        raise MotionError(where, f"joint map must map our root body {skel.names[0]!r}")
    return {skel.index(k): src.names.index(v) for k, v in joint_map.items()}


def _children(parents: Iterable[int]) -> dict[int, list[int]]:
    parents = list(parents)
    out: dict[int, list[int]] = {i: [] for i in range(len(parents))}
    for i, p in enumerate(parents):
        if p >= 0:
            out[p].append(i)
    return out


def bone_pairs(src: SourceMotion, joint_map: dict[str, str], skeleton: Skeleton | None = None,
               where: str = "") -> list[BonePair]:  # fmt: skip
    """Our mapped bones and their source counterparts (see the module docstring)."""
    skel = skeleton or default_skeleton()
    m = _resolve(src, joint_map, skel, where)
    kids = _children(skel.parents)
    our_rest = torch.zeros(skel.num_bodies, 3, dtype=torch.float64)
    our_off = skel.offsets(dtype=torch.float64)
    for i, p in enumerate(skel.parents):
        if p >= 0:
            our_rest[i] = our_rest[p] + our_off[i]
    src_rest = src.rest_positions().double()

    pairs: list[BonePair] = []
    for j in sorted(m):
        stack = list(kids[j])
        while stack:
            k = stack.pop(0)
            if k not in m:
                stack[:0] = kids[k]
                continue
            b = src_rest[m[k]] - src_rest[m[j]]
            if float(b.norm()) < _MIN_BONE_M:  # the source joint sits on map(j): look further down
                stack[:0] = kids[k]
                continue
            pairs.append(BonePair(j, k, m[j], m[k], our_rest[k] - our_rest[j], b))
    return pairs


def _kabsch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``R`` minimising ``sum |R a_i - b_i|^2`` for unit rows ``a, b (n, 3)``."""
    h = a.T @ b
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.det(vt.T @ u.T))
    return vt.T @ torch.diag(torch.tensor([1.0, 1.0, float(d)], dtype=a.dtype)) @ u.T


def _frame(primary: torch.Tensor, lateral: torch.Tensor) -> torch.Tensor:
    x = primary / primary.norm()
    y = lateral - (lateral @ x) * x
    y = y / y.norm().clamp_min(1e-12)
    return torch.stack((x, y, torch.linalg.cross(x, y)), dim=1)  # columns


def _calibration(pairs: list[BonePair], names: tuple[str, ...]) -> torch.Tensor:
    """``(3, 3)`` rotation taking our rest bones of one body onto the source's."""
    if len(pairs) == 1:
        return quat_to_matrix(quat_from_two_vectors(pairs[0].ours_rest, pairs[0].src_rest))
    by_name = {names[p.child]: p for p in pairs}
    left = [n for n in by_name if n.startswith("L_") and "R_" + n[2:] in by_name]
    centre = [n for n in by_name if not n.startswith(("L_", "R_"))]
    if len(pairs) == 3 and len(left) == 1 and len(centre) == 1:
        c, lp, rp = by_name[centre[0]], by_name[left[0]], by_name["R_" + left[0][2:]]
        fa = _frame(c.ours_rest, lp.ours_rest - rp.ours_rest)
        fb = _frame(c.src_rest, lp.src_rest - rp.src_rest)
        return fb @ fa.T
    a = torch.stack([p.ours_rest / p.ours_rest.norm() for p in pairs])
    b = torch.stack([p.src_rest / p.src_rest.norm() for p in pairs])
    return _kabsch(a, b)


def _yaw_calibration(pairs: list[BonePair]) -> torch.Tensor:
    """Quaternion of the turn about z that best aligns the bones' horizontal directions."""
    a = torch.stack([p.ours_rest for p in pairs])[:, :2]
    b = torch.stack([p.src_rest for p in pairs])[:, :2]
    cross = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()
    dot = (a * b).sum()
    return quat_from_yaw(torch.atan2(cross, dot))


def _leg_length(pos: torch.Tensor, chain: tuple[int, int, int]) -> float:
    h, k, a = chain
    return float((pos[k] - pos[h]).norm() + (pos[a] - pos[k]).norm())


def _default_scale(pairs: list[BonePair], m: dict[int, int], src_rest: torch.Tensor,
                   skel: Skeleton) -> float:  # fmt: skip
    our_rest = torch.zeros(skel.num_bodies, 3, dtype=torch.float64)
    our_off = skel.offsets(dtype=torch.float64)
    for i, p in enumerate(skel.parents):
        if p >= 0:
            our_rest[i] = our_rest[p] + our_off[i]
    ours, theirs = 0.0, 0.0
    for chain in _LEG_CHAINS:
        if all(n in skel.names for n in chain):
            idx = tuple(skel.index(n) for n in chain)
            if all(i in m for i in idx):
                ours += _leg_length(our_rest, idx)
                theirs += _leg_length(src_rest, tuple(m[i] for i in idx))
    if theirs <= 0:  # no legs: the ratio of all mapped bone lengths
        ours = sum(float(p.ours_rest.norm()) for p in pairs)
        theirs = sum(float(p.src_rest.norm()) for p in pairs)
    return ours / theirs if theirs > 0 else 1.0


def retarget(
    src: SourceMotion,
    joint_map: dict[str, str],
    *,
    name: str,
    source: str = "",
    labels: Iterable[LabelSegment] = (),
    meta: dict | None = None,
    skeleton: Skeleton | None = None,
    scale: float | None = None,
    level_bodies: Iterable[str] = LEVEL_BODIES,
    match_bones: bool = True,
) -> Motion:
    """Retarget a source motion onto our skeleton (see the module docstring).

    Args:
        src: the source motion in our axes, metres.
        joint_map: our body name -> source joint name; must map our root body.
        name, source, labels, meta: passed to the :class:`Motion` (``meta`` is extended with
            ``retarget_scale``, ``retarget_root_offset_m`` and ``source_fps``).
        skeleton: our body (default: the built-in one).
        scale: source metres -> our metres for the root trajectory (default: leg-length ratio).
        level_bodies: bodies calibrated by a turn about the vertical only (default: the feet,
            flat in both rest poses).
        match_bones: turn each body with one mapped bone (outside ``level_bodies``) so that the
            bone points exactly along the source's, also where source joints between the two
            ends rotate (a no-op for bones rigid in the source joint's frame).

    Returns:
        A :class:`Motion` at the source's frame rate, ``T`` frames.
    """
    where = source or name
    src.check(where)
    skel = skeleton or default_skeleton()
    m = _resolve(src, joint_map, skel, where)
    pairs = bone_pairs(src, joint_map, skel, where)
    src_rest = src.rest_positions().double()
    if scale is None:
        scale = _default_scale(pairs, m, src_rest, skel)
    level = set(level_bodies)

    by_body: dict[int, list[BonePair]] = {}
    for p in pairs:
        by_body.setdefault(p.body, []).append(p)
    calib: dict[int, torch.Tensor] = {}
    for j in sorted(m):  # parents first
        if j in by_body and skel.names[j] in level:
            calib[j] = _yaw_calibration(by_body[j])
        elif j in by_body:
            calib[j] = matrix_to_quat(_calibration(by_body[j], skel.names))
        else:
            a = skel.parents[j]
            while a not in m:
                a = skel.parents[a]
            calib[j] = calib[a]

    g_src = quat_normalize(src.global_rot.double())
    rest_inv = quat_conj(src.rest_rot().double())
    T = g_src.shape[0]
    src_pos = src.joint_positions().double()
    world: list[torch.Tensor] = []
    for j, p in enumerate(skel.parents):
        if j not in m:
            world.append(world[p])
            continue
        s = m[j]
        g = quat_mul(g_src[:, s], quat_mul(rest_inv[s], calib[j]).expand(T, 4))
        bones = by_body.get(j, [])
        if match_bones and len(bones) == 1 and skel.names[j] not in level:
            ours = quat_apply(g, bones[0].ours_rest.expand(T, 3))
            theirs = src_pos[:, bones[0].src_child] - src_pos[:, s]
            g = quat_mul(quat_from_two_vectors(ours, theirs), g)
        world.append(g)
    world_t = torch.stack(world, dim=1)
    local = world_t.clone()
    for j, p in enumerate(skel.parents):
        if p >= 0:
            local[:, j] = quat_mul(quat_conj(world_t[:, p]), world_t[:, j])

    # root: put the centre of our hips on the source's scaled hip centre
    s_root = m[0]
    c0 = quat_to_matrix(calib[0])
    hips = [p for p in by_body.get(0, []) if skel.names[p.child] in GROUPS["legs"]]
    d = torch.zeros(3, dtype=torch.float64)
    if hips:
        d = torch.stack([scale * p.src_rest - c0 @ p.ours_rest for p in hips]).mean(0)
    rot_root = quat_mul(g_src[:, s_root], rest_inv[s_root].expand(T, 4))
    root_pos = scale * src_pos[:, s_root] + quat_apply(rot_root, d.expand(T, 3))

    meta = dict(meta or {})
    meta.setdefault("source_fps", float(src.fps))
    meta["retarget_scale"] = float(scale)
    meta["retarget_root_offset_m"] = [round(float(v), 5) for v in d]
    return Motion(
        name=name,
        root_pos=root_pos.float(),
        local_rot=quat_normalize(local).float(),
        fps=float(src.fps),
        source=source,
        labels=list(labels),
        meta=meta,
    )


def bone_direction_error_deg(
    src: SourceMotion,
    motion: Motion,
    joint_map: dict[str, str],
    skeleton: Skeleton | None = None,
    per_bone: bool = False,
) -> dict[str, float]:
    """Mean angle (degrees, over frames and bones) between our bones and the source's.

    ``motion`` must be :func:`retarget`'s output for ``src`` (same frames). Bones are those of
    :func:`bone_pairs`; groups are :data:`GROUPS` (by the bone's far body) and ``"all"``;
    ``"max_bone"`` is the largest per-bone mean. A group without bones is absent. With
    ``per_bone``, also ``"<body>-><child>"`` entries: the mean error of each bone.
    """
    skel = skeleton or default_skeleton()
    pairs = bone_pairs(src, joint_map, skel, motion.source or motion.name)
    if motion.num_frames != src.num_frames:
        raise ValueError(f"motion has {motion.num_frames} frames, the source {src.num_frames}")
    body_pos, _ = forward_kinematics(motion.root_pos.double(), motion.local_rot.double(), skel)
    src_pos = src.joint_positions().double()
    errs: dict[str, float] = {}
    for p in pairs:
        a = body_pos[:, p.child] - body_pos[:, p.body]
        b = src_pos[:, p.src_child] - src_pos[:, p.src_body]
        cos = torch.nn.functional.cosine_similarity(a, b, dim=-1).clamp(-1.0, 1.0)
        errs[f"{skel.names[p.body]}->{skel.names[p.child]}"] = float(torch.rad2deg(torch.acos(cos)).mean())
    out: dict[str, float] = {}
    for g, members in GROUPS.items():
        vals = [v for k, v in errs.items() if k.split("->")[1] in members]
        if vals:
            out[g] = sum(vals) / len(vals)
    if errs:
        out["all"] = sum(errs.values()) / len(errs)
        out["max_bone"] = max(errs.values())
    if per_bone:
        out.update(errs)
    return out
