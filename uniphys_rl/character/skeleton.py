"""The SMPL-like humanoid: body table, orders and the one explicit index map.

Two body orders exist and both are named here once:

* **SMPL order** (``SMPL_JOINT_NAMES``): the joint order of SMPL / AMASS pose vectors.
* **MJCF order** (``BODY_NAMES``): depth-first order of the MuJoCo model (pelvis, left leg,
  right leg, spine, head, left arm, right arm). This is the order of MuJoCo's ``xpos``
  (minus the world body), of every per-body tensor in this project, and of the hinge DoFs:
  body ``i >= 1`` owns DoFs ``3 * (i - 1) + (0, 1, 2)`` (hinges about its x, y, z axes), i.e.
  ``qpos[7 + 3 * (i - 1) + k]`` and ``qvel[6 + 3 * (i - 1) + k]``.

``SMPL_TO_MJCF[j]`` is the MJCF index of SMPL joint ``j``; ``MJCF_TO_SMPL[i]`` the reverse.

Numbers (offsets, geoms, gains, densities) are the neutral mean-shape body of
``docs/DESIGN.md`` section 2, in metres, Z-up, x forward, y left.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

__all__ = [
    "BodySpec",
    "GeomSpec",
    "Skeleton",
    "BODY_NAMES",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "SMPL_TO_MJCF",
    "MJCF_TO_SMPL",
    "NUM_BODIES",
    "NUM_JOINTS",
    "NUM_DOFS",
    "DOF_NAMES",
    "FOOT_BODIES",
    "KNEE_BODIES",
    "default_skeleton",
]


@dataclass(frozen=True)
class GeomSpec:
    """A collision geom in its body's frame.

    ``kind`` is ``"capsule"`` (``size = (radius,)``, ``fromto = (x0, y0, z0, x1, y1, z1)``) or
    ``"box"`` (``size = half sizes``, ``pos = centre``).
    """

    kind: str
    size: tuple[float, ...]
    density: float
    fromto: tuple[float, ...] | None = None
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class BodySpec:
    """One rigid body: its parent, offset from the parent (m), geom and PD gains."""

    name: str
    parent: str | None
    offset: tuple[float, float, float]
    geom: GeomSpec
    kp: float = 0.0
    kd: float = 0.0


_D_BOX = 1000.0
_D_ARM = 1000.0
_D_TRUNK = 2040.8
_D_KNEE = 1234.6


def _cap(r, a, b, d):
    return GeomSpec("capsule", (r,), d, fromto=(*a, *b))


def _box(h, c, d=_D_BOX):
    return GeomSpec("box", h, d, pos=c)


# fmt: off
_BODIES: tuple[BodySpec, ...] = (
    BodySpec("Pelvis", None, (0.0, 0.0, 0.0),
             _box((0.083, 0.1069, 0.0722), (-0.0055, 0.0, -0.0121))),
    BodySpec("L_Hip", "Pelvis", (-0.0068, 0.0695, -0.0914),
             _cap(0.0615, (-.0009, .0069, -.0750), (-.0036, .0274, -.3002), _D_TRUNK), 800, 80),
    BodySpec("L_Knee", "L_Hip", (-0.0045, 0.0343, -0.3752),
             _cap(0.0541, (-.0087, -.0027, -.0796), (-.0350, -.0109, -.3184), _D_KNEE), 800, 80),
    BodySpec("L_Ankle", "L_Knee", (-0.0437, -0.0136, -0.3980),
             _box((0.085, 0.0483, 0.0464), (.0242, .0233, -.0239)), 800, 80),
    BodySpec("L_Toe", "L_Ankle", (0.1193, 0.0264, -0.0558),
             _box((0.0496, 0.0478, 0.02), (.0248, -.0030, .0055)), 500, 50),
    BodySpec("R_Hip", "Pelvis", (-0.0043, -0.0677, -0.0905),
             _cap(0.0606, (-.0018, -.0077, -.0765), (-.0071, -.0306, -.3061), _D_TRUNK), 800, 80),
    BodySpec("R_Knee", "R_Hip", (-0.0089, -0.0383, -0.3826),
             _cap(0.0541, (-.0085, .0032, -.0797), (-.0338, .0126, -.3187), _D_KNEE), 800, 80),
    BodySpec("R_Ankle", "R_Knee", (-0.0423, 0.0158, -0.3984),
             _box((0.0865, 0.0483, 0.0478), (.0256, -.0212, -.0174)), 800, 80),
    BodySpec("R_Toe", "R_Ankle", (0.1233, -0.0254, -0.0481),
             _box((0.0493, 0.0479, 0.0216), (.0227, .0042, .0045)), 500, 50),
    BodySpec("Torso", "Pelvis", (-0.0267, -0.0025, 0.1090),
             _cap(0.0769, (.0005, .0025, .0608), (.0006, .0030, .0743), _D_TRUNK), 1000, 100),
    BodySpec("Spine", "Torso", (0.0011, 0.0055, 0.1352),
             _cap(0.0755, (.0114, .0007, .0238), (.0140, .0008, .0291), _D_TRUNK), 1000, 100),
    BodySpec("Chest", "Spine", (0.0254, 0.0015, 0.0529),
             _cap(0.1002, (-.0173, -.0009, .0682), (-.0212, -.0010, .0833), _D_TRUNK), 1000, 100),
    BodySpec("Neck", "Chest", (-0.0429, -0.0028, 0.2139),
             _cap(0.0436, (.0103, .0010, .0130), (.0411, .0041, .0520), _D_ARM), 500, 50),
    BodySpec("Head", "Neck", (0.0513, 0.0052, 0.0650),
             _box((0.076, 0.0606, 0.1154), (-.0116, -.0042, .0876)), 500, 50),
    BodySpec("L_Thorax", "Chest", (-0.0341, 0.0788, 0.1217),
             _cap(0.0521, (-.0018, .0182, .0061), (-.0071, .0728, .0244), _D_ARM), 500, 50),
    BodySpec("L_Shoulder", "L_Thorax", (-0.0089, 0.0910, 0.0305),
             _cap(0.0517, (-.0055, .0519, -.0026), (-.0220, .2077, -.0102), _D_ARM), 500, 50),
    BodySpec("L_Elbow", "L_Shoulder", (-0.0275, 0.2596, -0.0128),
             _cap(0.0405, (-.0002, .0498, .0018), (-.0009, .1994, .0072), _D_ARM), 500, 50),
    BodySpec("L_Wrist", "L_Elbow", (-0.0012, 0.2492, 0.0090),
             _cap(0.0318, (-.0030, .0168, -.0016), (-.0120, .0672, -.0065), _D_ARM), 300, 30),
    BodySpec("L_Hand", "L_Wrist", (-0.0149, 0.0840, -0.0082),
             _box((0.0538, 0.0585, 0.0158), (-.0058, .0493, .0010)), 300, 30),
    BodySpec("R_Thorax", "Chest", (-0.0386, -0.0818, 0.1188),
             _cap(0.0511, (-.0018, -.0192, .0065), (-.0073, -.0768, .0260), _D_ARM), 500, 50),
    BodySpec("R_Shoulder", "R_Thorax", (-0.0091, -0.0960, 0.0326),
             _cap(0.0531, (-.0043, -.0507, -.0027), (-.0171, -.2030, -.0107), _D_ARM), 500, 50),
    BodySpec("R_Elbow", "R_Shoulder", (-0.0214, -0.2537, -0.0133),
             _cap(0.0408, (-.0011, -.0511, .0016), (-.0044, -.2042, .0062), _D_ARM), 500, 50),
    BodySpec("R_Wrist", "R_Elbow", (-0.0056, -0.2553, 0.0078),
             _cap(0.0326, (-.0021, -.0169, -.0012), (-.0083, -.0677, -.0049), _D_ARM), 300, 30),
    BodySpec("R_Hand", "R_Wrist", (-0.0103, -0.0846, -0.0061),
             _box((0.0546, 0.0569, 0.0164), (-.0079, -.0462, -.0009)), 300, 30),
)

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "Pelvis", "L_Hip", "R_Hip", "Torso", "L_Knee", "R_Knee", "Spine", "L_Ankle", "R_Ankle",
    "Chest", "L_Toe", "R_Toe", "Neck", "L_Thorax", "R_Thorax", "Head", "L_Shoulder",
    "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand",
)
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)
# fmt: on

BODY_NAMES: tuple[str, ...] = tuple(b.name for b in _BODIES)
NUM_BODIES = len(BODY_NAMES)  # 24
NUM_JOINTS = NUM_BODIES - 1  # 23 actuated 3-DoF joints
NUM_DOFS = 3 * NUM_JOINTS  # 69
SMPL_TO_MJCF: tuple[int, ...] = tuple(BODY_NAMES.index(n) for n in SMPL_JOINT_NAMES)
MJCF_TO_SMPL: tuple[int, ...] = tuple(SMPL_JOINT_NAMES.index(n) for n in BODY_NAMES)
DOF_NAMES: tuple[str, ...] = tuple(f"{n}_{ax}" for n in BODY_NAMES[1:] for ax in "xyz")
FOOT_BODIES: tuple[str, ...] = ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")
KNEE_BODIES: tuple[str, ...] = ("L_Knee", "R_Knee")


@dataclass(frozen=True)
class Skeleton:
    """A kinematic tree in MJCF order with its geoms and gains.

    Attributes:
        bodies: the body table, parents before children.
        name: a short identifier written into checkpoints and datasets ("smpl_neutral" for
            the built-in body); data made for one skeleton is refused by another.
    """

    bodies: tuple[BodySpec, ...] = field(default=_BODIES)
    name: str = "smpl_neutral"

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bodies)

    @property
    def num_bodies(self) -> int:
        return len(self.bodies)

    @property
    def parents(self) -> tuple[int, ...]:
        names = self.names
        return tuple(-1 if b.parent is None else names.index(b.parent) for b in self.bodies)

    def offsets(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """Offsets from the parent ``(num_bodies, 3)``; the root's is zero."""
        return torch.tensor([b.offset for b in self.bodies], dtype=dtype, device=device)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no body named {name!r} in skeleton {self.name!r}") from None

    def indices(self, names) -> list[int]:
        return [self.index(n) for n in names]

    def dof_index(self, body: str, axis: str) -> int:
        """Index in the 69-vector of hinge DoFs of ``body``'s hinge about ``axis`` (x/y/z)."""
        i = self.index(body)
        if i == 0:
            raise KeyError("the root has a free joint, not hinge DoFs")
        return 3 * (i - 1) + "xyz".index(axis)

    def with_offsets(self, offsets, name: str) -> Skeleton:
        """A copy with new body offsets ``(num_bodies, 3)`` and geoms scaled along each bone."""
        new = []
        old_off = self.offsets()
        off = torch.as_tensor(offsets, dtype=torch.float32)
        children = {
            i: [c for c, p in enumerate(self.parents) if p == i] for i in range(len(self.bodies))
        }
        for i, b in enumerate(self.bodies):
            kids = children[i]
            if kids:
                s = float(
                    sum(off[c].norm() for c in kids)
                    / max(sum(old_off[c].norm() for c in kids), 1e-9)
                )
            else:
                s = float(off[i].norm() / max(old_off[i].norm(), 1e-9))
            g = b.geom
            if g.kind == "capsule":
                g = replace(g, fromto=tuple(s * v for v in g.fromto))
            else:
                g = replace(g, pos=tuple(s * v for v in g.pos))
            new.append(replace(b, offset=tuple(float(v) for v in off[i]), geom=g))
        return Skeleton(bodies=tuple(new), name=name)


def default_skeleton() -> Skeleton:
    """The built-in neutral mean-shape SMPL-like body."""
    return Skeleton()
