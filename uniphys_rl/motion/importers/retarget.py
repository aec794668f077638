"""Retargeting a source skeleton's motion onto ours by rest-pose alignment, and foot contact.

Importers of skeleton formats (BVH, poselib, DeepMimic) convert their file into a
:class:`SourceMotion` (world joint rotations in our axes, metres) and call :func:`retarget`
with a map ``our body name -> source joint name``. The source's rest pose should be a standing
pose with level feet (a T-pose or A-pose): that is what the calibration aligns with ours.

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
  as it can (TRIAD): it keeps the body upright when two skeletons place their hip or shoulder
  joints differently relative to the trunk;
* a Kabsch fit of the unit bone directions otherwise;
* a turn about the vertical only for :data:`LEVEL_BODIES` (the feet: a flat foot stays flat;
  matching the ankle -> toe direction would tilt it, as skeletons put these joints at
  different heights above the sole);
* the calibration of the nearest mapped ancestor for a body without mapped bones (a leaf such
  as the toes or the hands: at the source's rest pose it has the rest rotation of its parent).

Source bones of zero length (CMU's ``LHipJoint``, ``LowerBack``, ``Neck``, ``LeftShoulder``
sit on their parents) are skipped and the bone extended to the next mapped body down the
chain. A body with one bone is then turned so that the bone points exactly as the source's
(``match_bones``; this matters where source joints between the two ends rotate, as CMU's two
neck joints for our one). Unmapped bodies of ours keep an identity local rotation. Local
rotations are ``G_parent^-1 G_j``.

Root position: ``scale * p_s(t)`` plus a constant rest offset ``d`` (rotated with the source
root) that puts the centre of our hip joints on the source's scaled hip centre. ``scale``
defaults to our leg length (hip -> knee -> ankle) over the source's. With ``foot_ik`` each leg
is then bent by two-bone IK so that the ankle sits where the source's does relative to the hip,
times ``scale``: feet touch the floor when the source's do, whatever the two skeletons'
thigh/shin proportions and left/right asymmetries.

Floor and contact (used by the BVH importer, available to the others): :func:`level_floor`
removes a small tilt of the capture floor from a :class:`SourceMotion`; :func:`settle_feet`
puts the feet of a retargeted :class:`Motion` on one floor during contacts and never below it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import torch

from ...character.skeleton import Skeleton, default_skeleton
from ...kinematics import forward_kinematics, lowest_foot_height, skeleton_tensors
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
from ..quality import stance_mask

__all__ = [
    "SourceMotion",
    "BonePair",
    "bone_pairs",
    "retarget",
    "bone_direction_error_deg",
    "GROUPS",
    "TRUNK",
    "bone_group",
    "LEVEL_BODIES",
    "level_floor",
    "settle_feet",
]

# bone groups for bone_direction_error_deg, by the bodies at the two ends: trunk -> trunk bones
# are "spine", trunk -> limb bones "girdle" (their direction depends on where each skeleton puts
# its hip and shoulder joints relative to the trunk, which no rotation changes), the others by
# the limb
TRUNK: tuple[str, ...] = ("Pelvis", "Torso", "Spine", "Chest", "Neck", "Head")
GROUPS: dict[str, tuple[str, ...]] = {
    "legs": ("L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe"),
    "arms": (
        "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist", "L_Hand",
        "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand",
    ),
}  # fmt: skip


def bone_group(body: str, child: str) -> str:
    """``"spine"``, ``"girdle"``, ``"legs"``, ``"arms"`` or ``"other"`` for a bone of ours."""
    if child in TRUNK:
        return "spine"
    if body in TRUNK:
        return "girdle"
    return next((g for g, names in GROUPS.items() if child in names), "other")


# (hip, knee, ankle) chains whose length sets the default scale
_LEG_CHAINS = (("L_Hip", "L_Knee", "L_Ankle"), ("R_Hip", "R_Knee", "R_Ankle"))
# bodies whose rest pose is level in every humanoid skeleton (flat feet): yaw-only calibration
LEVEL_BODIES: tuple[str, ...] = ("L_Ankle", "R_Ankle")
_MIN_BONE_M = 2e-3  # source bones shorter than this have no direction
# a foot joint / body is in contact while slower than this (m/s) for this long (s)
_CONTACT_SPEED, _CONTACT_S = 0.5, 0.05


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
            raise MotionError(
                where,
                f"source skeleton: {J} names, {len(self.parents)} parents, "
                f"offsets {tuple(self.offsets.shape)}",
            )
        if any(p >= j for j, p in enumerate(self.parents)) or self.parents[0] != -1:
            raise MotionError(where, "source skeleton: parents must come before their children")
        T = self.global_rot.shape[0]
        if self.global_rot.shape[1:] != (J, 4) or tuple(self.root_pos.shape) != (T, 3):
            raise MotionError(
                where,
                f"source motion: global_rot {tuple(self.global_rot.shape)}, "
                f"root_pos {tuple(self.root_pos.shape)} for {J} joints",
            )


@dataclass(frozen=True)
class BonePair:
    """One of our bones ``body -> child`` and the matching source bone, at rest (metres)."""

    body: int  # our body index (the bone's driving body)
    child: int  # our body index at the far end
    src_body: int  # source joint index of map(body)
    src_child: int  # source joint index of map(child)
    ours_rest: torch.Tensor  # (3,) our rest vector body -> child
    src_rest: torch.Tensor  # (3,) the source's rest vector


def _resolve(
    src: SourceMotion, joint_map: dict[str, str], skel: Skeleton, where: str
) -> dict[int, int]:
    bad_ours = [k for k in joint_map if k not in skel.names]
    bad_src = [v for v in joint_map.values() if v not in src.names]
    if bad_ours or bad_src:
        raise MotionError(
            where, f"joint map names unknown bodies {bad_ours} / source joints {bad_src}"
        )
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


def bone_pairs(
    src: SourceMotion, joint_map: dict[str, str], skeleton: Skeleton | None = None, where: str = ""
) -> list[BonePair]:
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
            if k not in m:  # our unmapped body moves rigidly with j: the bone goes on through it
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


def _default_scale(
    pairs: list[BonePair], m: dict[int, int], src_rest: torch.Tensor, skel: Skeleton
) -> float:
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
    foot_ik: bool = False,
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
        foot_ik: bend each leg (hip and knee, the foot's world rotation kept) so that the
            ankle is where the source's is relative to the hip, times ``scale``: the feet then
            touch the floor when the source's do, whatever the two skeletons' leg proportions
            (thigh and shin then deviate a little from the source's directions).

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

    # root: put the centre of our hips on the source's scaled hip centre
    s_root = m[0]
    c0 = quat_to_matrix(calib[0])
    hips = [p for p in by_body.get(0, []) if skel.names[p.child] in GROUPS["legs"]]
    d = torch.zeros(3, dtype=torch.float64)
    if hips:
        d = torch.stack([scale * p.src_rest - c0 @ p.ours_rest for p in hips]).mean(0)
    rot_root = quat_mul(g_src[:, s_root], rest_inv[s_root].expand(T, 4))
    root_pos = scale * src_pos[:, s_root] + quat_apply(rot_root, d.expand(T, 3))

    if foot_ik:
        pos, _ = forward_kinematics(root_pos, _local_from_world(world_t, skel.parents), skel)
        for chain in _LEG_CHAINS:
            if all(n in skel.names and skel.index(n) in m for n in chain):
                h, k, a = (skel.index(n) for n in chain)
                target = pos[:, h] + scale * (src_pos[:, m[a]] - src_pos[:, m[h]])
                _leg_ik(world_t, pos, skel, (h, k, a), target)
    local = _local_from_world(world_t, skel.parents)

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


def _local_from_world(world: torch.Tensor, parents: tuple[int, ...]) -> torch.Tensor:
    local = world.clone()
    for j, p in enumerate(parents):
        if p >= 0:
            local[:, j] = quat_mul(quat_conj(world[:, p]), world[:, j])
    return local


def _axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    half = 0.5 * angle[..., None]
    return torch.cat((torch.cos(half), torch.sin(half) * axis), dim=-1)


def _leg_ik(
    world: torch.Tensor,
    pos: torch.Tensor,
    skel: Skeleton,
    chain: tuple[int, int, int],
    target: torch.Tensor,
    iterations: int = 3,
) -> None:
    """Two-bone IK of one leg: the ankle ``chain[2]`` onto ``target (T, 3)``.

    In place on the world rotations ``world (T, B, 4)`` (``pos (T, B, 3)``: their body
    positions; only the hip's is used). The knee turns in the leg's bending plane (about the
    knee frame's hinge axis -y when the leg is nearly straight) to the length hip -> target,
    then the leg swings about the hip onto the target (the minimal rotation, so the knee keeps
    its direction); repeated ``iterations`` times. The foot keeps its world rotation.
    """
    h, k, a = chain
    off = skel.offsets(dtype=world.dtype)
    o_k, o_a = off[k].expand_as(target), off[a].expand_as(target)
    l_thigh, l_shin = float(off[k].norm()), float(off[a].norm())
    ph = pos[:, h]
    reach = (target - ph).norm(dim=-1)
    reach = reach.clamp(abs(l_thigh - l_shin) + 1e-4, 0.9995 * (l_thigh + l_shin))
    cos_want = ((l_thigh**2 + l_shin**2 - reach**2) / (2 * l_thigh * l_shin)).clamp(-1.0, 1.0)
    hinge = torch.tensor([0.0, -1.0, 0.0], dtype=world.dtype).expand_as(target)
    foot = world[:, a].clone()
    for _ in range(iterations):
        pk = ph + quat_apply(world[:, h], o_k)
        u, w = ph - pk, quat_apply(world[:, k], o_a)
        cos_now = torch.nn.functional.cosine_similarity(u, w, dim=-1).clamp(-1.0, 1.0)
        n = torch.linalg.cross(u, w, dim=-1)
        straight = n.norm(dim=-1) < 0.09 * u.norm(dim=-1) * w.norm(dim=-1)  # within ~5 deg
        axis = quat_apply(world[:, k], hinge)
        u_hat = u / u.norm(dim=-1, keepdim=True)
        axis = axis - (axis * u_hat).sum(-1, keepdim=True) * u_hat
        n = torch.where(straight[:, None], axis, n)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        bend = _axis_angle(n, torch.acos(cos_want) - torch.acos(cos_now))
        world[:, k] = quat_mul(bend, world[:, k])
        pa = pk + quat_apply(world[:, k], o_a)
        swing = quat_from_two_vectors(pa - ph, target - ph)
        world[:, h] = quat_mul(swing, world[:, h])
        world[:, k] = quat_mul(swing, world[:, k])
    world[:, a] = foot


def _error_bones(src: SourceMotion, m: dict[int, int], skel: Skeleton):
    """``(body, child, src_from, src_to)``: each bone of ours and the source segment it follows.

    The bone runs from a mapped body to its nearest mapped ancestor; its source segment from
    ``map(body)`` to ``map(child)``, or, where those two joints coincide, on to the mean of the
    joints of ``child``'s nearest mapped descendants.
    """
    kids = _children(skel.parents)
    src_rest = src.rest_positions().double()
    out = []
    for k in sorted(m):
        j = skel.parents[k]
        while j >= 0 and j not in m:
            j = skel.parents[j]
        if j < 0:
            continue
        ends, frontier = [m[k]], [k]
        while float((src_rest[ends].mean(0) - src_rest[m[j]]).norm()) < _MIN_BONE_M and frontier:
            nxt = []
            for b in frontier:
                stack = list(kids[b])
                while stack:
                    c = stack.pop(0)
                    if c in m:
                        nxt.append(c)
                    else:
                        stack[:0] = kids[c]
            frontier, ends = nxt, [m[c] for c in nxt]
        if frontier:
            out.append((j, k, m[j], ends))
    return out


def bone_direction_error_deg(
    src: SourceMotion,
    motion: Motion,
    joint_map: dict[str, str],
    skeleton: Skeleton | None = None,
    per_bone: bool = False,
) -> dict[str, float]:
    """Mean angle (degrees, over frames and bones) between our bones and the source's.

    ``motion`` must be :func:`retarget`'s output for ``src`` (same frames). For each bone of
    ours between mapped bodies ``j -> k``, the source's direction is ``map(j) -> map(k)``
    (continued to ``k``'s next mapped bodies where the two source joints coincide, as CMU's
    ``Hips`` and ``LowerBack``). Groups are those of :func:`bone_group`, and ``"all"``;
    ``"max_bone"`` is the largest per-bone mean. A group without bones is absent. With
    ``per_bone``, also ``"<body>-><child>"`` entries: the mean error of each bone.
    """
    skel = skeleton or default_skeleton()
    m = _resolve(src, joint_map, skel, motion.source or motion.name)
    if motion.num_frames != src.num_frames:
        raise ValueError(f"motion has {motion.num_frames} frames, the source {src.num_frames}")
    body_pos, _ = forward_kinematics(motion.root_pos.double(), motion.local_rot.double(), skel)
    src_pos = src.joint_positions().double()
    errs: dict[str, float] = {}
    groups: dict[str, list[float]] = {}
    for j, k, s_from, s_to in _error_bones(src, m, skel):
        a = body_pos[:, k] - body_pos[:, j]
        b = src_pos[:, s_to].mean(1) - src_pos[:, s_from]
        cos = torch.nn.functional.cosine_similarity(a, b, dim=-1).clamp(-1.0, 1.0)
        body, child = skel.names[j], skel.names[k]
        errs[f"{body}->{child}"] = e = float(torch.rad2deg(torch.acos(cos)).mean())
        groups.setdefault(bone_group(body, child), []).append(e)
    out = {g: sum(v) / len(v) for g, v in groups.items()}
    if errs:
        out["all"] = sum(errs.values()) / len(errs)
        out["max_bone"] = max(errs.values())
    if per_bone:
        out.update(errs)
    return out


# ---- floor and foot contact --------------------------------------------------------------------


def _stance_segments(points: torch.Tensor, fps: float, speed: float, min_s: float) -> torch.Tensor:
    """``(T, K)`` mask of frames where points ``(T, K, 3)`` move slower than ``speed`` m/s."""
    vel = torch.zeros_like(points)
    if points.shape[0] > 2:
        vel[1:-1] = (points[2:] - points[:-2]) * (0.5 * fps)
        vel[0], vel[-1] = vel[1], vel[-2]
    return stance_mask(vel.norm(dim=-1), speed, max(3, round(min_s * fps)))


def level_floor(
    src: SourceMotion, foot_joints: list[str], max_tilt_deg: float = 5.0
) -> tuple[SourceMotion, float]:
    """Undo a small tilt of the capture's floor, seen in the foot contacts (e.g. CMU 07, 08).

    A plane (one slope, an intercept per joint) is fitted to the positions of ``foot_joints``
    during their contacts; slopes are only fitted along horizontal directions in which the
    contacts spread over more than 0.6 m. The motion is turned about the contacts' centre to
    level that plane when its tilt is between 0.2 and ``max_tilt_deg`` degrees and it fits to
    2 cm (no turn on stairs, slopes or too few contacts).

    Returns:
        The levelled motion (or ``src`` itself) and the tilt removed, in degrees.
    """
    idx = [src.names.index(n) for n in foot_joints]
    pts = src.joint_positions()[:, idx]  # (T, K, 3)
    mask = _stance_segments(pts, src.fps, _CONTACT_SPEED, _CONTACT_S)
    rows, z = [], []
    for k in range(len(idx)):
        for a, b in _mask_segments(mask[:, k]):
            p = pts[a:b, k].median(dim=0).values
            rows.append((float(p[0]), float(p[1]), k))
            z.append(float(p[2]))
    if len(rows) < 4:
        return src, 0.0
    xy = torch.tensor([r[:2] for r in rows], dtype=torch.float64)
    centre = xy.mean(0)
    evals, evecs = torch.linalg.eigh(torch.cov((xy - centre).T))
    axes = [evecs[:, i] for i in range(2) if 4 * float(evals[i].clamp_min(0)) ** 0.5 > 0.6]
    if not axes:
        return src, 0.0
    onehot = torch.zeros(len(rows), len(idx), dtype=torch.float64)
    onehot[torch.arange(len(rows)), torch.tensor([r[2] for r in rows])] = 1.0
    design = torch.cat([((xy - centre) @ ax)[:, None] for ax in axes] + [onehot], dim=1)
    zt = torch.tensor(z, dtype=torch.float64)
    sol = torch.linalg.lstsq(design, zt[:, None]).solution[:, 0]
    resid = zt - design @ sol
    grad = sum(float(sol[i]) * axes[i] for i in range(len(axes)))
    tilt = math.degrees(math.atan(float(grad.norm())))
    if not (0.2 <= tilt <= max_tilt_deg) or float(resid.abs().max()) > 0.02:
        return src, 0.0
    normal = torch.tensor([-float(grad[0]), -float(grad[1]), 1.0], dtype=torch.float64)
    fix = quat_from_two_vectors(normal, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    T = src.num_frames
    pivot = torch.tensor([float(centre[0]), float(centre[1]), 0.0], dtype=torch.float64)
    root = quat_apply(fix.expand(T, 4), src.root_pos.double() - pivot) + pivot
    rot = quat_mul(fix.expand(T, len(src.names), 4), src.global_rot.double())
    return replace(src, global_rot=rot, root_pos=root), tilt


def _mask_segments(mask: torch.Tensor) -> list[tuple[int, int]]:
    idx = torch.nonzero(
        torch.diff(
            mask.int(),
            prepend=torch.zeros(1, dtype=torch.int32),
            append=torch.zeros(1, dtype=torch.int32),
        )
    )[:, 0]
    return [(int(idx[i]), int(idx[i + 1])) for i in range(0, len(idx), 2)]


def _ramp(segments: list[tuple[int, int, float]], T: int, blend: int) -> torch.Tensor:
    """Per-segment constants, blended linearly to 0 over ``blend`` frames around each one."""
    out = torch.zeros(T, dtype=torch.float64)
    weight = torch.zeros(T, dtype=torch.float64)
    t = torch.arange(T, dtype=torch.float64)
    for a, b, v in segments:
        dist = torch.clamp(torch.maximum(a - t, t - (b - 1)), min=0.0)
        w = (1.0 - dist / (blend + 1)).clamp_min(0.0)
        out += w * v
        weight += w
    return torch.where(weight > 1, out / weight.clamp_min(1e-9), out)


def _toe_heights(
    pos_toe: torch.Tensor, rot_toe: torch.Tensor, corners: torch.Tensor
) -> torch.Tensor:
    """Lowest corner height ``(T,)`` of the toe box."""
    T = pos_toe.shape[0]
    pts = pos_toe[:, None] + quat_apply(rot_toe[:, None].expand(T, 8, 4), corners.expand(T, 8, 3))
    return pts[..., 2].amin(-1)


def _lifted_toes(
    rot: torch.Tensor,
    pos_toe: torch.Tensor,
    corners: torch.Tensor,
    floor: float,
    smooth: int = 0,
    max_deg: float = 75.0,
) -> torch.Tensor:
    """Toe world rotations ``(T, 4)`` bent up about the hinge (local -y) by the least angle
    (1 degree steps, at most ``max_deg``) that keeps the toe box above ``floor``; the angles
    are smoothed over ``2 smooth + 1`` frames (never below the least angle)."""
    if not bool((_toe_heights(pos_toe, rot, corners) < floor).any()):
        return rot
    hinge = torch.tensor([0.0, -1.0, 0.0], dtype=rot.dtype)
    angle = torch.full((rot.shape[0],), float(max_deg), dtype=rot.dtype)
    best_h = torch.full_like(angle, -1e9)
    best_deg = torch.zeros_like(angle)
    done = torch.zeros(rot.shape[0], dtype=torch.bool)
    for deg in range(int(max_deg) + 1):
        q = quat_mul(
            rot, _axis_angle(hinge, torch.tensor(math.radians(deg), dtype=rot.dtype)).expand_as(rot)
        )
        h = _toe_heights(pos_toe, q, corners)
        ok = ~done & (h >= floor)
        angle[ok] = deg
        better = ~done & (h > best_h)
        best_h[better], best_deg[better] = h[better], deg
        done |= ok
        if bool(done.all()):
            break
    angle = torch.where(done, angle, best_deg)
    angle = _smooth_above(angle, smooth)
    return quat_mul(rot, _axis_angle(hinge.expand_as(rot[:, 1:]), torch.deg2rad(angle)))


def _smooth_above(x: torch.Tensor, half: int) -> torch.Tensor:
    """A smooth signal ``>= x (T,)``: running max, then running mean, over ``2 half + 1``."""
    if half < 1 or x.numel() < 2:
        return x
    k = 2 * half + 1
    pad = torch.nn.functional.pad(x[None, None], (half, half), mode="replicate")
    top = torch.nn.functional.max_pool1d(pad, k, stride=1)
    pad = torch.nn.functional.pad(top, (half, half), mode="replicate")
    return torch.nn.functional.avg_pool1d(pad, k, stride=1)[0, 0]


def settle_feet(
    motion: Motion,
    skeleton: Skeleton | None = None,
    stance_speed: float = 0.5,
    blend_s: float = 0.15,
    max_shift_m: float = 0.06,
) -> Motion:
    """Put the feet on one floor during their contacts, and never below it.

    A foot body is in contact while it is slow and its lowest point is within 10 cm of the
    clip's lowest (so that the slow top of a jump is no contact). The floor is the median height
    of the lowest foot point while a foot is flat (ankle and toe bodies both in contact; any
    contact when there is no such frame, as in running). Then, per foot: each contact is moved
    vertically so that its median lowest point (toes bent up where they would dip) is on the
    floor, blended over ``blend_s`` before and after (contacts that would move more than
    ``max_shift_m`` are left alone); the heel box is lifted where it would still go below the
    floor; the leg reaches the moved ankle by two-bone IK (the foot's rotation kept); last, the
    toes bend up (about their hinge, up to 75 degrees) where their box would dip below the
    floor. Heights stay in the clip's own coordinates (ground correction comes later). Records
    ``meta["foot_settle_max_m"]``, the largest vertical move of an ankle.
    """
    skel = skeleton or default_skeleton()
    root = motion.root_pos.double()
    pos, world = forward_kinematics(root, motion.local_rot.double(), skel)
    st = skeleton_tensors(skel, pos)
    corners = st.foot_corners.double()  # (4, 8, 3): L_Ankle, L_Toe, R_Ankle, R_Toe
    heights = lowest_foot_height(pos, world, skel)
    slow = _stance_segments(pos[:, st.foot_ids], motion.fps, stance_speed, _CONTACT_S)
    contact = slow & (heights < heights.min() + 0.10)
    flat = torch.cat((contact[:, 0] & contact[:, 1], contact[:, 2] & contact[:, 3]))
    low = torch.cat((heights[:, :2].amin(-1), heights[:, 2:].amin(-1)))
    if int(flat.sum()) < 3:  # no flat foot (running): any contact
        flat = torch.cat((contact[:, 0] | contact[:, 1], contact[:, 2] | contact[:, 3]))
        if int(flat.sum()) < 3:
            return motion
    floor = float(low[flat].median())
    T = motion.num_frames
    blend = max(1, round(blend_s * motion.fps))
    smooth = round(0.03 * motion.fps)
    moved = 0.0
    for side, (ia, it) in enumerate(((0, 1), (2, 3))):
        hip, knee, ankle, toe = (
            skel.index(f"{'LR'[side]}_{b}") for b in ("Hip", "Knee", "Ankle", "Toe")
        )
        toe_rot = _lifted_toes(world[:, toe], pos[:, toe], corners[it], floor, smooth)
        h_foot = torch.minimum(heights[:, ia], _toe_heights(pos[:, toe], toe_rot, corners[it]))
        segs = []
        for a, b in _mask_segments(contact[:, ia] | contact[:, it]):
            shift = floor - float(h_foot[a:b].median())
            if abs(shift) <= max_shift_m:
                segs.append((a, b, shift))
        lift = torch.maximum(_ramp(segs, T, blend), floor - h_foot)
        lift = _smooth_above(lift, smooth)
        target = pos[:, ankle].clone()
        target[:, 2] += lift
        _leg_ik(world, pos, skel, (hip, knee, ankle), target)
        moved = max(moved, float(lift.abs().max()))
    pos, _ = forward_kinematics(root, _local_from_world(world, skel.parents), skel)
    for side, it in ((0, 1), (1, 3)):
        toe = skel.index(f"{'LR'[side]}_Toe")
        world[:, toe] = _lifted_toes(world[:, toe], pos[:, toe], corners[it], floor, smooth)
    local = quat_normalize(_local_from_world(world, skel.parents)).to(motion.local_rot.dtype)
    return replace(
        motion, local_rot=local, meta=dict(motion.meta, foot_settle_max_m=round(moved, 4))
    )
