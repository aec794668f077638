"""Motions: the clip format, processing, the motion library, importers and the demo generator."""

from .clip import LabelSegment, Motion, MotionError
from .demo import DEMO_CLIPS, DEMO_PARAMS, GaitParams, demo_motion, demo_motions
from .library import MotionLib
from .processing import FRAME_KEYS, ground_correct, motion_frames, prepare, resample, rotate_heading
from .quality import foot_metrics

__all__ = [
    "LabelSegment",
    "Motion",
    "MotionError",
    "MotionLib",
    "FRAME_KEYS",
    "ground_correct",
    "motion_frames",
    "prepare",
    "resample",
    "rotate_heading",
    "foot_metrics",
    "demo_motions",
    "demo_motion",
    "DEMO_CLIPS",
    "DEMO_PARAMS",
    "GaitParams",
]
