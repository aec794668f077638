"""Kinematic quality measures of a clip: foot contact, penetration, sliding, speed.

Used to check retargeting and the demo generator, and printed by ``tools/import_motions.py``.

Definitions (all on the 30 fps clip, heights from the lowest corner of each foot box):

* **Stance** of a contact body (L_Ankle, L_Toe, R_Ankle, R_Toe): its origin moves slower than
  ``stance_speed`` (m/s, 3-D) for at least ``min_stance_frames`` consecutive frames.
* ``stance_height_*``: lowest-corner height of the body over its stance frames (mean / p95 / max).
* ``penetration_m``: how far the lowest foot point goes below the floor (0 if never).
* ``sliding_*``: horizontal path length of the body origin over one stance segment (one "step").
* ``speed_mps``: horizontal root displacement from first to last frame / duration.
"""

from __future__ import annotations

import torch

from ..kinematics import forward_kinematics, lowest_foot_height, skeleton_tensors
from .clip import Motion

__all__ = ["foot_metrics", "stance_mask"]


def stance_mask(speed: torch.Tensor, threshold: float, min_frames: int) -> torch.Tensor:
    """Frames ``(T, K)`` where ``speed (T, K)`` stays below ``threshold`` for >= ``min_frames``."""
    slow = speed < threshold
    out = torch.zeros_like(slow)
    T = slow.shape[0]
    for k in range(slow.shape[1]):
        t = 0
        while t < T:
            if not slow[t, k]:
                t += 1
                continue
            e = t
            while e < T and slow[e, k]:
                e += 1
            if e - t >= min_frames:
                out[t:e, k] = True
            t = e
    return out


def _segments(mask: torch.Tensor) -> list[tuple[int, int]]:
    segs, t, T = [], 0, mask.shape[0]
    while t < T:
        if mask[t]:
            e = t
            while e < T and mask[e]:
                e += 1
            segs.append((t, e))
            t = e
        else:
            t += 1
    return segs


def foot_metrics(
    motion: Motion, stance_speed: float = 0.25, min_stance_frames: int = 3, skeleton=None
) -> dict[str, float]:
    """Foot-contact and speed statistics of a clip (metres, m/s); see the module docstring."""
    body_pos, body_rot = forward_kinematics(
        motion.root_pos.float(), motion.local_rot.float(), skeleton
    )
    st = skeleton_tensors(skeleton, body_pos)
    heights = lowest_foot_height(body_pos, body_rot, skeleton)  # (T, 4)
    origins = body_pos[:, st.foot_ids]  # (T, 4, 3)
    dt = 1.0 / motion.fps
    vel = torch.zeros_like(origins)
    vel[1:-1] = (origins[2:] - origins[:-2]) / (2 * dt)
    vel[0] = (origins[1] - origins[0]) / dt
    vel[-1] = (origins[-1] - origins[-2]) / dt
    stance = stance_mask(vel.norm(dim=-1), stance_speed, min_stance_frames)
    h = heights[stance]
    slides = []
    for k in range(stance.shape[1]):
        for s, e in _segments(stance[:, k]):
            step = origins[s + 1 : e, k, :2] - origins[s : e - 1, k, :2]
            slides.append(float(step.norm(dim=-1).sum()) if e - s > 1 else 0.0)
    disp = (motion.root_pos[-1, :2] - motion.root_pos[0, :2]).norm()
    duration = max(motion.duration_s, 1e-6)
    return {
        "stance_fraction": float(stance.float().mean()),
        "stance_height_mean_m": float(h.mean()) if h.numel() else float("nan"),
        "stance_height_p95_m": float(torch.quantile(h, 0.95)) if h.numel() else float("nan"),
        "stance_height_max_m": float(h.max()) if h.numel() else float("nan"),
        "penetration_m": float((-heights.min()).clamp_min(0.0)),
        "sliding_mean_m": float(sum(slides) / len(slides)) if slides else 0.0,
        "sliding_max_m": float(max(slides)) if slides else 0.0,
        "num_steps": len(slides),
        "speed_mps": float(disp / duration),
    }
