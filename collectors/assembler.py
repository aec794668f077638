"""Collector batches -> complete sequences, in the dataset's per-frame layout.

A TorchRL collector yields fixed-size batches ``[..., T]`` (envs / workers, then time) in which
a sequence may start and end anywhere and span many batches. Every env tracks each of its clips
once (:class:`~collectors.schedule.ScheduledTrackingTask`), so the clip index written by the
task (``("next", "metrics", "motion_id")``, ``-1`` for idle envs) identifies a sequence, and its
rows arrive in time order whatever the collector (one process, several, or remote ranks).
:class:`SequenceAssembler` gathers the rows of each open sequence and, at its ``("next",
"done")`` row, turns them into ``n = steps + 1`` frames (:func:`~uniphys_rl.dataset.frame_schema`):
row ``t`` gives frame ``t``'s state, latent and action; the ``"next"`` entries of row ``t`` give
frame ``t + 1``'s tracking error and reference time; the last row's ``("next", "sim")`` is the
final frame.

Each finished sequence is checked to start at the clip's first frame and to have one row per
control step; a violation is an :class:`AssemblyError` (a bug, never silently written).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from uniphys_rl.dataset.labels import frame_labels, frame_segments
from uniphys_rl.envs.humanoid_env import SIM_STATE_SHAPES
from uniphys_rl.motion import LabelSegment

__all__ = ["SequenceAssembler", "AssemblyError", "ROW_KEYS"]

_M = ("next", "metrics")
#: what is kept of each collected row.
ROW_KEYS = [
    *[("sim", k) for k in SIM_STATE_SHAPES],
    "z",
    "action",
    (*_M, "motion_id"),
    (*_M, "motion_time_s"),
    (*_M, "mean_body_error_m"),
    (*_M, "max_mean_body_error_m"),
    (*_M, "tracking_success"),
    ("next", "nonfinite"),
    ("next", "done"),
]
_FINAL_KEYS = [("next", "sim", k) for k in SIM_STATE_SHAPES]


class AssemblyError(RuntimeError):
    """Rows of a sequence that do not form one clip tracked from its first frame."""


class SequenceAssembler:
    """Gathers collector rows into sequences.

    Args:
        names: clip names of the source library (index = ``motion_id``).
        clip_frames: frames of each clip.
        segments: label segments of each clip.
        vocab: the dataset's label vocabulary.
        control_dt: seconds per step (frame ``i`` is at ``i * control_dt``).
        lib_fps: frame rate of the source clips (for ``ref_frame``).
        success_threshold_m: the failure rule of the task.
    """

    def __init__(
        self,
        names: Sequence[str],
        clip_frames: Sequence[int],
        segments: Sequence[Sequence[LabelSegment]],
        vocab: Sequence[str],
        control_dt: float,
        lib_fps: float,
        success_threshold_m: float,
    ):
        self.names = list(names)
        self.clip_frames = [int(n) for n in clip_frames]
        self.segments = [list(s) for s in segments]
        self.vocab = {t: i for i, t in enumerate(vocab)}
        self.dt = float(control_dt)
        self.lib_fps = float(lib_fps)
        self.threshold = float(success_threshold_m)
        self._open: dict[int, list[TensorDict]] = {}

    @property
    def open_motions(self) -> set[int]:
        """Clips with rows received and no end yet."""
        return set(self._open)

    def discard(self, motion_id: int) -> None:
        self._open.pop(motion_id, None)

    def add(self, batch: TensorDictBase) -> list[tuple[TensorDict, dict]]:
        """Take one collector batch ``[..., T]``; return the sequences it completes as
        ``(frames [n], record)`` pairs."""
        batch = batch.to("cpu") if batch.device != torch.device("cpu") else batch
        if batch.ndim == 1:
            batch = batch.unsqueeze(0)
        t = batch.shape[-1]
        flat = batch.reshape(-1)  # stream-major: each stream's rows in time order
        mid = flat.get((*_M, "motion_id")).reshape(-1)
        done = flat.get(("next", "done")).reshape(-1)
        n = mid.numel()
        first = torch.ones(n, dtype=torch.bool)
        first[1:] = (mid[1:] != mid[:-1]) | done[:-1]
        first[::t] = True  # a new stream
        starts = first.nonzero().squeeze(-1)
        ends = torch.cat((starts[1:], torch.tensor([n])))
        rows = flat.select(*ROW_KEYS)
        out = []
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            m = int(mid[a])
            if m < 0:
                continue  # idle env
            self._open.setdefault(m, []).append(rows[a:b].clone())
            if bool(done[b - 1]):
                final = flat[b - 1].select(*_FINAL_KEYS).clone()
                out.append(self._finish(m, final))
        return out

    def _finish(self, m: int, final: TensorDict) -> tuple[TensorDict, dict]:
        rows = torch.cat(self._open.pop(m))
        steps = rows.shape[0]
        nx = rows["next"]
        times = nx["metrics", "motion_time_s"]
        want = torch.arange(1, steps + 1, dtype=torch.float64) * self.dt
        if (times.double() - want).abs().max() > 0.25 * self.dt:
            raise AssemblyError(
                f"motion {self.names[m]!r}: {steps} rows with reference times {times[:3].tolist()}"
                f"... (expected {self.dt:.4f} s steps from the first frame)"
            )
        err = torch.cat((torch.zeros(1), nx["metrics", "mean_body_error_m"].float()))
        diverged = nx["nonfinite"].cumsum(0) > 0
        ok_after = (nx["metrics", "max_mean_body_error_m"] <= self.threshold) & ~diverged
        tracking_ok = torch.cat((torch.ones(1, dtype=torch.bool), ok_after))
        valid = int(tracking_ok.int().cumprod(0).sum())
        if bool(diverged.any()):
            status = "diverged"
        elif bool(nx["metrics", "tracking_success"][-1]):
            status = "success"
        else:
            status = "failed"
        num = steps + 1
        segs = frame_segments(self.segments[m], self.vocab, self.dt, num)
        ref = torch.cat((torch.zeros(1), times.double() * self.lib_fps)).round().to(torch.int32)
        act = rows["action"].clamp(-1.0, 1.0)  # what the env executed
        frames = TensorDict(
            {
                "sim": torch.cat((rows["sim"], final["next", "sim"].unsqueeze(0))),
                "z": torch.cat((rows["z"], rows["z"].new_zeros(1, rows["z"].shape[-1]))),
                "action": torch.cat((act, act.new_zeros(1, act.shape[-1]))),
                "has_action": torch.arange(num) < steps,
                "ref_frame": ref,
                "label": frame_labels(segs, num),
                "mean_body_error_m": err,
                "tracking_ok": tracking_ok,
            },
            batch_size=[num],
        )
        finite = err[torch.isfinite(err)]
        record = {
            "motion": self.names[m],
            "motion_index": m,
            "valid_frames": valid,
            "status": status,
            "clip_frames": self.clip_frames[m],
            "mean_error_m": float(err[:valid].mean()) if valid else None,
            "max_error_m": float(finite.max()) if finite.numel() else None,
            "labels": segs,
        }
        return frames, record
