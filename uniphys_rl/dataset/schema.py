"""The behaviour dataset on disk: folder layout, per-frame keys, sequence records, errors.

A dataset is a folder written by ``recipes/collect.py`` (:mod:`collectors`)::

    DATASET/
      manifest.json            # DATASET_FORMAT: schema, body, checkpoint, config hash, label
                               # vocabulary, source motions and their status, shards, totals
      .lock                    # held (flock) by the one collector writing the folder
      shards/
        shard_000000/          # complete shards only: written as .tmp-*, then renamed
          frames/              # TensorDict memmap, batch [num_frames]: frame_schema()
          sequences.json       # one record per sequence (SEQUENCE_FIELDS), rows in frames/
      stats/                   # normalisation statistics (uniphys_rl.dataset.stats)

A **sequence** is one motion clip tracked from its frame 0 to its end or to the tracking failure:
``n`` recorded frames and ``n - 1`` executed steps. Frame ``i`` holds the simulator state at
frame ``i`` and the latent / action executed *from* it (none on the last frame), so a behaviour
token ``x_t = (z_t, s_{t+1})`` reads ``z`` of frame ``t`` and the state of frame ``t + 1``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..envs.humanoid_env import SIM_STATE_SHAPES

__all__ = [
    "DATASET_FORMAT",
    "DATASET_VERSION",
    "DatasetError",
    "FrameSchema",
    "frame_schema",
    "SEQUENCE_FIELDS",
    "STATUSES",
    "schema_json",
    "frame_keys",
]

DATASET_FORMAT = "uniphys-behavior-dataset"
DATASET_VERSION = 1


class DatasetError(ValueError):
    """A bad, foreign, incompatible or busy dataset folder; ``str(err)`` names it and the problem."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


_SIM_UNITS = {
    "qpos": "MuJoCo qpos: root position (m, world), root quaternion (wxyz), 69 hinge angles (rad)",
    "qvel": "MuJoCo qvel: root linear velocity (m/s, world), root angular velocity (rad/s, root "
    "body frame), 69 hinge rates (rad/s)",
    "body_pos": "m, world frame, body origins, MJCF body order",
    "body_rot": "quaternion wxyz, world frame",
    "body_lin_vel": "m/s, world frame",
    "body_ang_vel": "rad/s, world frame",
}

FrameSchema = dict[str | tuple[str, ...], tuple[tuple[int, ...], torch.dtype, str]]


def frame_schema(z_dim: int = 32) -> FrameSchema:
    """Key -> (per-frame shape, dtype, unit / meaning) of a shard's ``frames/``; nested keys are
    tuples. ``z_dim`` is the latent size of the checkpoint that collected the dataset."""
    sim = {("sim", k): (s, torch.float32, _SIM_UNITS[k]) for k, s in SIM_STATE_SHAPES.items()}
    return {
        **sim,
        "z": ((z_dim,), torch.float32, "latent executed from this frame: the encoder mean "
              "(0 on the last frame)"),
        "action": ((69,), torch.float32, "decoded action executed from this frame, clamped to "
                   "[-1, 1] (PD target = offset + scale * action, rad); 0 on the last frame"),
        "has_action": ((), torch.bool, "false on the last frame of a sequence"),
        "ref_frame": ((), torch.int32, "index of the reference frame in the source clip"),
        "label": ((), torch.int32, "index into manifest 'labels' of the label active at this "
                  "frame (the shortest segment covering it), -1 = none"),
        "mean_body_error_m": ((), torch.float32, "mean body position error to the reference (m)"),
        "tracking_ok": ((), torch.bool, "the mean body error has not exceeded the success "
                        "threshold up to this frame (and the physics stayed finite)"),
    }  # fmt: skip


#: what each record of ``sequences.json`` holds.
SEQUENCE_FIELDS = {
    "seq": "dataset-wide sequence id",
    "motion": "clip name in the source motion library",
    "motion_index": "clip index in the source motion library",
    "start": "first row of the sequence in its shard's frames/",
    "num_frames": "recorded frames (steps + 1)",
    "valid_frames": "leading frames before the tracking failure (all frames when successful)",
    "status": "success | failed (mean body error above the threshold) | diverged (physics)",
    "clip_frames": "frames of the source clip",
    "mean_error_m": "mean body error over the valid frames (m)",
    "max_error_m": "largest mean body error over the recorded frames (m)",
    "labels": "label segments [first_frame, last_frame, label index] in sequence frames",
}

#: status of a source motion in the manifest.
STATUSES = ("pending", "success", "failed", "diverged", "crashed")


def frame_keys() -> list[str | tuple[str, ...]]:
    """The keys of a shard's ``frames/`` TensorDict, in schema order."""
    return list(frame_schema())


def _name(key) -> str:
    return ".".join(key) if isinstance(key, tuple) else key


def schema_json(z_dim: int = 32) -> dict:
    """The manifest's ``schema`` entry: per-frame keys with shapes, dtypes and units."""
    return {
        "frames": {
            _name(k): {"shape": list(s), "dtype": str(dt).removeprefix("torch."), "unit": u}
            for k, (s, dt, u) in frame_schema(z_dim).items()
        },
        "sequence_fields": SEQUENCE_FIELDS,
        "qpos_slices": {"root_pos": [0, 3], "root_rot": [3, 7], "dof_pos": [7, 76]},
        "qvel_slices": {"root_lin_vel": [0, 3], "root_ang_vel": [3, 6], "dof_vel": [6, 75]},
    }
