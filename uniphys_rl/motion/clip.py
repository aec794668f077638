"""The one motion format every importer produces.

A :class:`Motion` is a clip on the project's skeleton (MJCF body order, see
:mod:`uniphys_rl.character.skeleton`): root translation, local rotations of all 24 bodies,
its frame rate, where it came from, and text-label segments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..character.skeleton import NUM_BODIES

__all__ = ["LabelSegment", "Motion", "MotionError"]


class MotionError(ValueError):
    """Bad motion input. ``str(err)`` is one line: ``"<path>: <problem>"``."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


@dataclass(frozen=True)
class LabelSegment:
    """A text label active from ``start_s`` to ``end_s`` (seconds from the clip's first frame)."""

    start_s: float
    end_s: float
    text: str

    def to_dict(self) -> dict:
        return {"start_s": float(self.start_s), "end_s": float(self.end_s), "text": self.text}

    @staticmethod
    def from_dict(d: dict) -> LabelSegment:
        return LabelSegment(float(d["start_s"]), float(d["end_s"]), str(d["text"]))


@dataclass
class Motion:
    """A motion clip on the built-in skeleton.

    Attributes:
        name: unique clip name inside a library (e.g. ``"cmu/16_12"``).
        root_pos: ``(T, 3)`` world position of the root (pelvis) body origin, metres, Z-up.
        local_rot: ``(T, 24, 4)`` rotations (wxyz) in MJCF body order; entry 0 is the root's world
            rotation, entry ``i`` the rotation of body ``i`` relative to its parent.
        fps: frames per second.
        source: where the clip came from (path, format).
        labels: text-label segments.
        meta: small JSON-serialisable extras (e.g. subject, original fps, retarget scale).

    Example:
        >>> import torch
        >>> from uniphys_rl.motion import Motion
        >>> from uniphys_rl.rotations import quat_identity
        >>> m = Motion("still", torch.zeros(10, 3), quat_identity((10, 24)), fps=30.0)
        >>> m.num_frames, m.duration_s
        (10, 0.3)
    """

    name: str
    root_pos: torch.Tensor
    local_rot: torch.Tensor
    fps: float
    source: str = ""
    labels: list[LabelSegment] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def duration_s(self) -> float:
        """Time of the last frame, ``(T - 1) / fps`` seconds."""
        return (self.num_frames - 1) / self.fps

    def validate(self) -> Motion:
        """Check shapes and values; raise :class:`MotionError` naming the source."""
        src = self.source or self.name
        if not torch.is_tensor(self.root_pos) or not torch.is_tensor(self.local_rot):
            raise MotionError(src, "root_pos and local_rot must be tensors")
        if self.root_pos.dim() != 2 or self.root_pos.shape[-1] != 3:
            raise MotionError(src, f"root_pos must be (T, 3), got {tuple(self.root_pos.shape)}")
        T = self.root_pos.shape[0]
        if tuple(self.local_rot.shape) != (T, NUM_BODIES, 4):
            raise MotionError(
                src, f"local_rot must be ({T}, {NUM_BODIES}, 4), got {tuple(self.local_rot.shape)}"
            )
        if T < 2:
            raise MotionError(src, f"a clip needs at least 2 frames, got {T}")
        if not (self.fps > 0 and self.fps < 10000):
            raise MotionError(src, f"frame rate must be positive, got {self.fps}")
        if not torch.isfinite(self.root_pos).all() or not torch.isfinite(self.local_rot).all():
            bad = (~torch.isfinite(self.root_pos)).any(-1) | (
                ~torch.isfinite(self.local_rot)
            ).flatten(1).any(-1)
            raise MotionError(
                src,
                f"NaN or infinite values in {int(bad.sum())} of {T} frames "
                f"(first at frame {int(bad.nonzero()[0, 0])})",
            )
        n = self.local_rot.norm(dim=-1)
        if ((n - 1).abs() > 1e-3).any():
            raise MotionError(src, "local_rot holds quaternions that are not unit length")
        for seg in self.labels:
            if not seg.text.strip():
                raise MotionError(src, "empty text label")
            if seg.end_s < seg.start_s:
                raise MotionError(
                    src, f"label {seg.text!r} ends ({seg.end_s}) before it starts ({seg.start_s})"
                )
        return self

    def label_at(self, t_s: float) -> str | None:
        """The text of the first label segment covering time ``t_s``, or ``None``."""
        for seg in self.labels:
            if seg.start_s <= t_s <= seg.end_s:
                return seg.text
        return None
