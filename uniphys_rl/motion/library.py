"""A motion library on disk (memory-mapped TensorDict) and its batched, interpolating queries.

On disk, a library is a folder::

    LIB/
      library.json      # format, skeleton, fps, one entry per clip (name, start, frames, labels...)
      frames/           # TensorDict memmap, batch [num_frames]: FRAME_KEYS (float32)

Every clip is stored at one frame rate (30 fps by default) as MuJoCo-ready state: root
position/rotation, 69 hinge angles, root linear/angular velocity (world) and hinge rates: 151
float32 = 604 bytes per frame. That is also all that is moved to the device for sampling; body
positions, rotations and velocities are computed from it per query by forward kinematics.

Example:
    >>> from uniphys_rl.motion import MotionLib, demo_motions
    >>> lib = MotionLib.from_motions(demo_motions())        # in memory; .save(path) to keep it
    >>> ids = lib.sample_motions(4)
    >>> state = lib.get_state(ids, lib.sample_times(ids))
    >>> state["body_pos"].shape
    torch.Size([4, 24, 3])
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

import torch
from tensordict import TensorDict

from ..character.skeleton import Skeleton, default_skeleton
from ..kinematics import (
    forward_kinematics,
    local_rot_from_dof,
    lowest_foot_height,
    qpos_from_state,
    qvel_from_state,
    skeleton_tensors,
    velocity_kinematics,
)
from ..rotations import quat_apply, quat_from_yaw, quat_mul, slerp
from .clip import LabelSegment, Motion, MotionError
from .processing import FRAME_KEYS, motion_frames, prepare

__all__ = ["MotionLib", "LIBRARY_FORMAT"]

LIBRARY_FORMAT = "uniphys-motionlib"
LIBRARY_VERSION = 1


class MotionLib:
    """Clips of one skeleton at one frame rate, queried in batches on any device.

    Args:
        frames: TensorDict ``[num_frames]`` with :data:`FRAME_KEYS` (memory-mapped or not).
        clips: one dict per clip: ``name``, ``start``, ``num_frames``, ``source``, ``labels``, ``meta``.
        fps: the library's frame rate.
        skeleton: the body the clips are on.
        device: where queries run; the frames are moved there.
    """

    def __init__(
        self,
        frames: TensorDict,
        clips: list[dict],
        fps: float = 30.0,
        skeleton: Skeleton | None = None,
        device: str | torch.device = "cpu",
    ):
        self.skeleton = skeleton or default_skeleton()
        self.fps = float(fps)
        self.clips = clips
        self.device = torch.device(device)
        if len(clips) == 0:
            raise MotionError(None, "a motion library needs at least one clip")
        # device-resident sampling state: plain tensors (memmaps are paged in on first use)
        self._frames = {k: frames[k].as_subclass(torch.Tensor).to(self.device) for k in FRAME_KEYS}
        self.starts = torch.tensor(
            [c["start"] for c in clips], dtype=torch.long, device=self.device
        )
        self.lengths = torch.tensor(
            [c["num_frames"] for c in clips], dtype=torch.long, device=self.device
        )
        self.durations = (self.lengths - 1).float() / self.fps
        self.weights = torch.ones(len(clips), device=self.device)
        # resolved once: queries traced by torch.compile cannot look the cache up themselves
        self.skeleton_tensors = skeleton_tensors(self.skeleton, self.durations)

    # ----------------------------------------------------------------------------- building
    @classmethod
    def from_motions(
        cls,
        motions: Iterable[Motion],
        fps: float = 30.0,
        skeleton: Skeleton | None = None,
        device: str | torch.device = "cpu",
        process: bool = True,
    ) -> MotionLib:
        """An in-memory library from clips (each resampled and ground-corrected if ``process``)."""
        frames, clips = _collect(motions, fps, skeleton, process)
        return cls(frames, clips, fps=fps, skeleton=skeleton, device=device)

    @staticmethod
    def write(
        motions: Iterable[Motion],
        path: str | Path,
        fps: float = 30.0,
        skeleton: Skeleton | None = None,
        process: bool = True,
        overwrite: bool = False,
    ) -> Path:
        """Write a library folder atomically (a temporary folder renamed when complete)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(
                f"{path}: exists (pass overwrite=True / --overwrite to replace it)"
            )
        frames, clips = _collect(motions, fps, skeleton, process)
        _write_folder(path, frames, clips, fps, skeleton or default_skeleton())
        return path

    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write this library to ``path`` (atomically)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path}: exists (pass overwrite=True to replace it)")
        frames = TensorDict(
            {k: v.cpu() for k, v in self._frames.items()}, batch_size=[self.num_frames]
        )
        _write_folder(path, frames, self.clips, self.fps, self.skeleton)
        return path

    @classmethod
    def load(
        cls, path: str | Path, device: str | torch.device = "cpu", skeleton: Skeleton | None = None
    ) -> MotionLib:
        """Open a library folder; frames are memory-mapped and then moved to ``device``."""
        path = Path(path)
        index = path / "library.json"
        if not path.is_dir():
            raise MotionError(path, "no such motion library folder")
        if not index.is_file():
            raise MotionError(path, "not a motion library (no library.json)")
        try:
            info = json.loads(index.read_text())
        except json.JSONDecodeError as e:
            raise MotionError(index, f"corrupt index: {e}") from None
        if info.get("format") != LIBRARY_FORMAT:
            raise MotionError(index, f"unknown format {info.get('format')!r}")
        sk = skeleton or default_skeleton()
        if info.get("skeleton") != sk.name:
            raise MotionError(
                index, f"library is for skeleton {info.get('skeleton')!r}, not {sk.name!r}"
            )
        frames = TensorDict.load_memmap(path / "frames")
        missing = [k for k in FRAME_KEYS if k not in frames.keys()]
        if missing:
            raise MotionError(path / "frames", f"missing per-frame keys {missing}")
        return cls(frames, info["clips"], fps=info["fps"], skeleton=sk, device=device)

    # ----------------------------------------------------------------------------- access
    @property
    def num_motions(self) -> int:
        return len(self.clips)

    @property
    def num_frames(self) -> int:
        return int(self._frames["root_pos"].shape[0])

    @property
    def names(self) -> list[str]:
        return [c["name"] for c in self.clips]

    def index(self, name: str) -> int:
        for i, c in enumerate(self.clips):
            if c["name"] == name:
                return i
        raise KeyError(
            f"no clip named {name!r} (have {len(self.clips)}: {', '.join(self.names[:8])}...)"
        )

    def labels(self, motion_id: int) -> list[LabelSegment]:
        return [LabelSegment.from_dict(d) for d in self.clips[motion_id].get("labels", [])]

    def total_duration_s(self) -> float:
        return float(self.durations.sum())

    def device_bytes(self) -> int:
        """Bytes of sampling state held on the device."""
        return sum(v.numel() * v.element_size() for v in self._frames.values())

    def to(self, device: str | torch.device) -> MotionLib:
        frames = TensorDict(self._frames, batch_size=[self.num_frames])
        lib = MotionLib(frames, self.clips, self.fps, self.skeleton, device)
        lib.weights = self.weights.to(device)
        return lib

    def clip_frames(self, motion_id: int) -> dict[str, torch.Tensor]:
        """The stored per-frame state of one clip ``{key: (T, D)}``."""
        s, n = int(self.starts[motion_id]), int(self.lengths[motion_id])
        return {k: v[s : s + n] for k, v in self._frames.items()}

    def motion(self, motion_id: int) -> Motion:
        """One clip back as a :class:`Motion` (local rotations from the stored hinge angles)."""
        f = self.clip_frames(motion_id)
        c = self.clips[motion_id]
        return Motion(
            name=c["name"],
            root_pos=f["root_pos"].cpu().clone(),
            local_rot=local_rot_from_dof(f["root_rot"], f["dof_pos"]).cpu(),
            fps=self.fps,
            source=c.get("source", ""),
            labels=self.labels(motion_id),
            meta=dict(c.get("meta", {})),
        )

    # ----------------------------------------------------------------------------- sampling
    def set_weights(self, weights: torch.Tensor) -> None:
        """Clip sampling weights ``(num_motions,)`` (non-negative, not all zero)."""
        w = torch.as_tensor(weights, dtype=torch.float32, device=self.device)
        if (
            w.shape != (self.num_motions,)
            or (w < 0).any()
            or not torch.isfinite(w).all()
            or w.sum() <= 0
        ):
            raise ValueError(
                f"weights must be ({self.num_motions},), finite, >= 0 and not all zero"
            )
        self.weights = w

    def sample_motions(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` clip ids ``(n,)`` drawn with the current weights."""
        return torch.multinomial(self.weights, n, replacement=True, generator=generator)

    def sample_times(
        self,
        motion_ids: torch.Tensor,
        truncate_s: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Uniform start times ``(n,)`` in ``[0, duration - truncate_s]`` of each clip."""
        u = torch.rand(motion_ids.shape, device=self.device, generator=generator)
        return u * (self.durations[motion_ids] - truncate_s).clamp_min(0.0)

    # ----------------------------------------------------------------------------- queries
    def get_frames(self, motion_ids: torch.Tensor, times: torch.Tensor) -> dict[str, torch.Tensor]:
        """Stored state interpolated at ``times`` (s) of clips ``motion_ids`` (both ``(n,)``).

        Times outside ``[0, duration]`` are clamped to the clip.
        """
        motion_ids = motion_ids.to(self.device)
        times = times.to(self.device, torch.float32)
        n = self.lengths[motion_ids]
        f = (times * self.fps).clamp_min(0.0)
        f = torch.minimum(f, (n - 1).float())
        f0 = f.floor().long()
        f1 = torch.minimum(f0 + 1, n - 1)
        a = (f - f0.float())[:, None]
        g0 = self.starts[motion_ids] + f0
        g1 = self.starts[motion_ids] + f1
        out = {}
        for k, v in self._frames.items():
            x0, x1 = v[g0], v[g1]
            out[k] = slerp(x0, x1, a) if k == "root_rot" else x0 + a * (x1 - x0)
        return out

    def get_state(
        self,
        motion_ids: torch.Tensor,
        times: torch.Tensor,
        heading: torch.Tensor | None = None,
        offset: torch.Tensor | None = None,
    ) -> TensorDict:
        """Full reference state at ``times`` of ``motion_ids``, batch ``[n]``.

        Args:
            motion_ids: ``(n,)`` clip indices.
            times: ``(n,)`` seconds from each clip's start.
            heading: optional ``(n,)`` yaw (rad) to rotate each clip by, about the world origin.
            offset: optional ``(n, 3)`` translation added after the rotation.

        Returns:
            TensorDict with ``root_pos (n,3)``, ``root_rot (n,4)``, ``root_lin_vel``, ``root_ang_vel``
            (world), ``dof_pos (n,69)``, ``dof_vel (n,69)``, ``body_pos (n,24,3)``,
            ``body_rot (n,24,4)``, ``body_lin_vel (n,24,3)``, ``body_ang_vel (n,24,3)``,
            ``foot_height (n,4)`` (lowest point of L_Ankle, L_Toe, R_Ankle, R_Toe geoms),
            ``qpos (n,76)`` and ``qvel (n,75)`` ready for MuJoCo.
        """
        fr = self.query(motion_ids, times, heading, offset)
        return TensorDict(fr, batch_size=[motion_ids.shape[0]], device=self.device)

    def query(
        self,
        motion_ids: torch.Tensor,
        times: torch.Tensor,
        heading: torch.Tensor | None = None,
        offset: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """:meth:`get_state` as a plain dict ``{key: (n, ...)}``: tensor ops only, so that it can
        be traced by ``torch.compile`` (``fullgraph=True``) inside a task's step functions."""
        fr = self.get_frames(motion_ids, times)
        if heading is not None:
            q = quat_from_yaw(heading.to(self.device, torch.float32))
            fr["root_pos"] = quat_apply(q, fr["root_pos"])
            fr["root_rot"] = quat_mul(q, fr["root_rot"])
            fr["root_lin_vel"] = quat_apply(q, fr["root_lin_vel"])
            fr["root_ang_vel"] = quat_apply(q, fr["root_ang_vel"])
        if offset is not None:
            fr["root_pos"] = fr["root_pos"] + offset.to(self.device, torch.float32)
        st = self.skeleton_tensors
        body_pos, body_rot = forward_kinematics(
            fr["root_pos"], local_rot_from_dof(fr["root_rot"], fr["dof_pos"]), st
        )
        lin, ang = velocity_kinematics(
            body_pos,
            body_rot,
            fr["dof_pos"],
            fr["root_lin_vel"],
            fr["root_ang_vel"],
            fr["dof_vel"],
            st,
        )
        fr.update(
            body_pos=body_pos,
            body_rot=body_rot,
            body_lin_vel=lin,
            body_ang_vel=ang,
            foot_height=lowest_foot_height(body_pos, body_rot, st),
            qpos=qpos_from_state(fr["root_pos"], fr["root_rot"], fr["dof_pos"]),
            qvel=qvel_from_state(
                fr["root_rot"], fr["root_lin_vel"], fr["root_ang_vel"], fr["dof_vel"]
            ),
        )
        return fr

    def __repr__(self) -> str:
        return (
            f"MotionLib({self.num_motions} clips, {self.num_frames} frames, "
            f"{self.total_duration_s() / 60:.1f} min at {self.fps:g} fps, device={self.device})"
        )


def _collect(motions: Iterable[Motion], fps: float, skeleton: Skeleton | None, process: bool):
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in FRAME_KEYS}
    clips: list[dict] = []
    start = 0
    seen: set[str] = set()
    for m in motions:
        if m.name in seen:
            raise MotionError(m.source or m.name, f"duplicate clip name {m.name!r}")
        seen.add(m.name)
        if process:
            m = prepare(m, fps=fps, skeleton=skeleton)
        elif abs(m.fps - fps) > 1e-6:
            raise MotionError(m.source or m.name, f"clip is at {m.fps} fps, library at {fps}")
        f = motion_frames(m)
        for k in FRAME_KEYS:
            parts[k].append(f[k])
        clips.append(
            {
                "name": m.name,
                "start": start,
                "num_frames": m.num_frames,
                "source": m.source,
                "labels": [s.to_dict() for s in m.labels],
                "meta": m.meta,
            }
        )
        start += m.num_frames
    if not clips:
        raise MotionError(None, "no clips to put in the library")
    frames = TensorDict({k: torch.cat(v) for k, v in parts.items()}, batch_size=[start])
    return frames, clips


def write_index(
    folder: Path, clips: list[dict], fps: float, skeleton: Skeleton, num_frames: int
) -> None:
    """Write ``library.json`` beside an existing ``frames/`` memmap in ``folder``."""
    info = {
        "format": LIBRARY_FORMAT,
        "version": LIBRARY_VERSION,
        "skeleton": skeleton.name,
        "fps": fps,
        "num_frames": int(num_frames),
        "frame_keys": {k: [w] for k, w in FRAME_KEYS.items()},
        "clips": clips,
    }
    (folder / "library.json").write_text(json.dumps(info, indent=1))


def _write_folder(
    path: Path, frames: TensorDict, clips: list[dict], fps: float, skeleton: Skeleton
):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        frames.memmap(tmp / "frames")
        write_index(tmp, clips, fps, skeleton, frames.batch_size[0])
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
