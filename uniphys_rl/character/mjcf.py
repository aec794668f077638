"""Generate the MuJoCo model (MJCF) of a :class:`Skeleton` in code.

The model: a free root (``qpos[0:7]`` = position, quaternion wxyz; ``qvel[0:6]`` = world linear
velocity, *body-frame* angular velocity, as MuJoCo defines free joints), then three hinges per
body about its x, y, z axes (intrinsic XYZ Euler), and one PD ``position`` actuator per hinge
with the body's kp / kd and a torque limit.

Example:
    >>> from uniphys_rl.character import HumanoidCfg, build_model
    >>> model = build_model(HumanoidCfg())
    >>> model.nq, model.nv, model.nu
    (76, 75, 69)
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.etree import ElementTree as ET

import mujoco

from .skeleton import Skeleton, default_skeleton

__all__ = ["HumanoidCfg", "build_mjcf", "build_model", "CONTACT_EXCLUDES"]

# pairs of bodies whose geoms never collide (parent-child pairs are excluded by MuJoCo itself)
CONTACT_EXCLUDES: tuple[tuple[str, str], ...] = (
    ("Torso", "Chest"),
    ("Head", "Chest"),
    ("L_Shoulder", "Chest"),
    ("R_Shoulder", "Chest"),
    ("L_Knee", "L_Toe"),
    ("L_Knee", "R_Toe"),
    ("L_Knee", "R_Ankle"),
    ("R_Knee", "R_Toe"),
    ("R_Knee", "L_Toe"),
    ("R_Knee", "L_Ankle"),
)


@dataclass(frozen=True)
class HumanoidCfg:
    """How the character is simulated.

    Attributes:
        physics_hz: simulation rate; ``physics_hz / control_hz`` substeps per control step.
        control_hz: policy / PD-target rate.
        torque_limit: symmetric actuator force range (N·m) of every hinge.
        armature: minimum rotor inertia added to every hinge (kg·m²).
        armature_per_kp: hinge armature grows with the joint's PD stiffness:
            ``max(armature, armature_per_kp * kp)``. MuJoCo's position actuators are explicit in
            kp, so stiff PD on light bodies (the short spine capsules, feet, hands) is unstable at
            120 Hz: with 2e-4 (natural frequency sqrt(kp / I) <= 71 rad/s, ~11 Hz, as mjlab sizes
            reflected inertia) PD tracking with policy noise and random targets in [-1, 1] rad stay
            stable, while 0.02 alone explodes within a few steps. kd / kp = 0.1 is unchanged, so
            the PD's slow time constant (~0.1 s) is too.
        joint_damping: passive damping of every hinge (N·m·s/rad), on top of the PD kd.
        floor_friction: sliding friction of the ground plane (and of every geom).
        integrator: MuJoCo integrator; stiff PD at 120 Hz wants ``implicitfast``.
        solver_iterations: constraint-solver iterations.
        ls_iterations: line-search iterations.
        render_floor: add a checker texture and lights (only affects rendering).
    """

    physics_hz: float = 120.0
    control_hz: float = 30.0
    torque_limit: float = 500.0
    armature: float = 0.02
    armature_per_kp: float = 2e-4
    joint_damping: float = 0.0
    floor_friction: float = 1.0
    integrator: str = "implicitfast"
    solver_iterations: int = 20
    ls_iterations: int = 10
    render_floor: bool = True

    @property
    def substeps(self) -> int:
        n = self.physics_hz / self.control_hz
        if abs(n - round(n)) > 1e-9 or n < 1:
            raise ValueError(
                f"physics_hz ({self.physics_hz}) must be a whole multiple of control_hz ({self.control_hz})"
            )
        return int(round(n))

    @property
    def timestep(self) -> float:
        return 1.0 / self.physics_hz


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def build_mjcf(cfg: HumanoidCfg = HumanoidCfg(), skeleton: Skeleton | None = None) -> str:
    """The MJCF XML string of the humanoid standing on a plane."""
    sk = skeleton or default_skeleton()
    _ = cfg.substeps  # validates the rates
    root = ET.Element("mujoco", model=f"uniphys_{sk.name}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(
        root,
        "option",
        timestep=f"{cfg.timestep:.10g}",
        integrator=cfg.integrator,
        iterations=str(cfg.solver_iterations),
        ls_iterations=str(cfg.ls_iterations),
    )
    ET.SubElement(root, "size", memory="8M")
    default = ET.SubElement(root, "default")
    ET.SubElement(
        default,
        "joint",
        type="hinge",
        armature=f"{cfg.armature:g}",
        damping=f"{cfg.joint_damping:g}",
        limited="false",
    )
    ET.SubElement(
        default,
        "geom",
        contype="1",
        conaffinity="1",
        condim="3",
        friction=f"{cfg.floor_friction:g} 0.005 0.0001",
        rgba="0.85 0.6 0.45 1",
    )
    ET.SubElement(
        default,
        "position",
        forcelimited="true",
        forcerange=f"{-cfg.torque_limit:g} {cfg.torque_limit:g}",
    )

    asset = ET.SubElement(root, "asset")
    ET.SubElement(
        asset,
        "texture",
        name="grid",
        type="2d",
        builtin="checker",
        width="512",
        height="512",
        rgb1="0.32 0.36 0.42",
        rgb2="0.22 0.25 0.3",
    )
    ET.SubElement(
        asset,
        "material",
        name="grid",
        texture="grid",
        texrepeat="1 1",
        texuniform="true",
        reflectance="0.1",
    )
    ET.SubElement(
        asset,
        "texture",
        name="sky",
        type="skybox",
        builtin="gradient",
        rgb1="0.6 0.7 0.8",
        rgb2="0.15 0.2 0.25",
        width="256",
        height="256",
    )

    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth="1920", offheight="1080")
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.5 0.5 0.5")

    world = ET.SubElement(root, "worldbody")
    ET.SubElement(
        world,
        "light",
        name="sun",
        pos="0 0 6",
        dir="0 0 -1",
        directional="true",
        diffuse="0.6 0.6 0.6",
    )
    ET.SubElement(
        world,
        "geom",
        name="floor",
        type="plane",
        size="100 100 0.1",
        material="grid",
        friction=f"{cfg.floor_friction:g} 0.005 0.0001",
        rgba="1 1 1 1",
    )

    elems: dict[str, ET.Element] = {}
    for b in sk.bodies:
        parent = world if b.parent is None else elems[b.parent]
        pos = (0.0, 0.0, 1.0) if b.parent is None else b.offset
        e = ET.SubElement(parent, "body", name=b.name, pos=_fmt(pos))
        if b.parent is None:
            ET.SubElement(e, "freejoint", name="root")
        else:
            arm = max(cfg.armature, cfg.armature_per_kp * b.kp)
            for ax, axis in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"), strict=True):
                ET.SubElement(e, "joint", name=f"{b.name}_{ax}", axis=axis, armature=f"{arm:.6g}")
        g = b.geom
        attrs = {"name": f"{b.name}_geom", "type": g.kind, "density": f"{g.density:g}"}
        if g.kind == "capsule":
            attrs.update(size=_fmt(g.size), fromto=_fmt(g.fromto))
        else:
            attrs.update(size=_fmt(g.size), pos=_fmt(g.pos))
        ET.SubElement(e, "geom", **attrs)
        elems[b.name] = e

    contact = ET.SubElement(root, "contact")
    names = set(sk.names)
    for a, b in CONTACT_EXCLUDES:
        if a in names and b in names:
            ET.SubElement(contact, "exclude", body1=a, body2=b)

    act = ET.SubElement(root, "actuator")
    for b in sk.bodies[1:]:
        for ax in "xyz":
            ET.SubElement(
                act,
                "position",
                name=f"{b.name}_{ax}",
                joint=f"{b.name}_{ax}",
                kp=f"{b.kp:g}",
                kv=f"{b.kd:g}",
            )
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def build_model(
    cfg: HumanoidCfg = HumanoidCfg(), skeleton: Skeleton | None = None
) -> mujoco.MjModel:
    """Compile the humanoid into an ``MjModel``."""
    return mujoco.MjModel.from_xml_string(build_mjcf(cfg, skeleton))
