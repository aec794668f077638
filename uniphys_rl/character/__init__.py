"""The simulated character: body table, index maps and the generated MuJoCo model."""

from .mjcf import CONTACT_EXCLUDES, HumanoidCfg, build_mjcf, build_model
from .skeleton import (
    BODY_NAMES,
    DOF_NAMES,
    FOOT_BODIES,
    KNEE_BODIES,
    MJCF_TO_SMPL,
    NUM_BODIES,
    NUM_DOFS,
    NUM_JOINTS,
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
    SMPL_TO_MJCF,
    BodySpec,
    GeomSpec,
    Skeleton,
    default_skeleton,
)

__all__ = [
    "BODY_NAMES",
    "DOF_NAMES",
    "FOOT_BODIES",
    "KNEE_BODIES",
    "MJCF_TO_SMPL",
    "NUM_BODIES",
    "NUM_DOFS",
    "NUM_JOINTS",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "SMPL_TO_MJCF",
    "BodySpec",
    "GeomSpec",
    "Skeleton",
    "default_skeleton",
    "CONTACT_EXCLUDES",
    "HumanoidCfg",
    "build_mjcf",
    "build_model",
]
