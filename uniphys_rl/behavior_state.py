"""The behaviour model's canonical state (``docs/DESIGN.md`` section 5) as pure tensor functions.

One function, :func:`canonical_state`, turns a window of world-frame simulator states into the
366-d state of the behaviour model's tokens. The dataset builder and the controller call the same
function on the same kind of input, so training and inference features cannot drift apart:

* **No finite differences.** Every velocity term is the simulator's own body velocity
  (``body_lin_vel`` / ``body_ang_vel`` of :class:`~uniphys_rl.tasks.SimState`, or the
  reference's from :meth:`MotionLib.get_state`), rotated. Each frame's state therefore depends on
  that frame and the window frame only: a window computed in one batch equals the same frames
  computed one by one as they arrive, to float rounding (the reference implementation used a
  forward difference in training and a backward one at inference; a defect not repeated here).
* **Input** (MJCF body order, ``B = 24``, world frame, body origins): ``body_pos (..., T, B, 3)``,
  ``body_rot (..., T, B, 4)`` (wxyz), ``body_lin_vel (..., T, B, 3)``, ``body_ang_vel (..., T, B, 3)``.
  Hinge angles and rates are not needed: joint terms come from the body rotations.

Layout of the state (:data:`STATE_LAYOUT`, 366 numbers for 24 bodies), in order:

============== ===== ==========================================================================
name           size  meaning
============== ===== ==========================================================================
root_pos       3     root position in the window frame (m; z is the absolute height)
root_rot       6     root rotation in the window frame, 6-D (first two matrix columns)
root_lin_vel   3     root linear velocity in the window frame (m/s)
root_ang_vel   3     root angular velocity in the window frame (rad/s)
local_body_pos B*3   body positions, xy relative to the root, in the frame's heading frame;
                     z absolute (m). The root's entry is ``(0, 0, root height)``.
local_body_vel B*3   body linear velocities (world, nothing subtracted) in the heading frame (m/s)
joint_rot      J*6   rotation of each non-root body in its parent, 6-D (``J = B - 1``)
joint_ang_vel  J*3   angular velocity of each non-root body relative to its parent, in the
                     body's own frame (rad/s): ``R_j^T (w_j - w_parent)``
============== ===== ==========================================================================

Frames. The **window frame** is fixed by the window's first frame: origin at the root's xy
(z = 0, so heights stay absolute), rotated about z so the root's heading points along
:data:`WINDOW_FACING_YAW` (+y, as DESIGN.md says). The per-frame **heading frame** is the
project's usual one (:func:`~uniphys_rl.rotations.heading_quat_inverse`: the root's heading along
+x), as in the tracker's observations.

Example:
    >>> from uniphys_rl.motion import MotionLib, demo_motion
    >>> lib = MotionLib.from_motions([demo_motion("demo/walk", seconds=2.0)])
    >>> st = lib.get_state(torch.zeros(33, dtype=torch.long), torch.arange(33) / 30.0)
    >>> window = {k: st[k][None] for k in WINDOW_KEYS}        # (1, 33, 24, ...)
    >>> s = canonical_state(window)
    >>> s.shape, STATE_LAYOUT.get(s, "local_body_pos").shape
    (torch.Size([1, 33, 366]), torch.Size([1, 33, 24, 3]))
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import torch
from torch import nn

from .character.skeleton import NUM_BODIES, Skeleton
from .kinematics import skeleton_tensors
from .rotations import (
    heading_angle,
    heading_quat_inverse,
    quat_apply,
    quat_apply_inverse,
    quat_conj,
    quat_from_yaw,
    quat_mul,
    quat_to_sixd,
    sixd_to_quat,
)

__all__ = [
    "WINDOW_FACING_YAW", "WINDOW_KEYS", "StateLayout", "STATE_LAYOUT", "STATE_DIM", "WindowFrame",
    "window_frame", "canonical_state", "reframe", "to_global", "Normalizer",
]  # fmt: skip

WINDOW_FACING_YAW = math.pi / 2
"""Yaw (rad, about +z from +x) of the window frame's forward axis: the window's first frame faces
+y in canonical coordinates (DESIGN.md section 5). Change it here and nowhere else."""

WINDOW_KEYS = ("body_pos", "body_rot", "body_lin_vel", "body_ang_vel")
"""World-frame per-frame keys :func:`canonical_state` reads."""


@dataclass(frozen=True)
class StateLayout:
    """Names, shapes and slices of the canonical state for a body of ``num_bodies`` bodies.

    Example:
        >>> STATE_LAYOUT.dim, STATE_LAYOUT.slices["joint_rot"]
        (366, slice(159, 297, None))
    """

    num_bodies: int = NUM_BODIES

    @cached_property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-frame shape of each term, in state order."""
        b, j = self.num_bodies, self.num_bodies - 1
        return {
            "root_pos": (3,),
            "root_rot": (6,),
            "root_lin_vel": (3,),
            "root_ang_vel": (3,),
            "local_body_pos": (b, 3),
            "local_body_vel": (b, 3),
            "joint_rot": (j, 6),
            "joint_ang_vel": (j, 3),
        }

    @cached_property
    def slices(self) -> dict[str, slice]:
        """``name -> slice`` into the last dimension of a state tensor."""
        out, i = {}, 0
        for name, shape in self.shapes.items():
            n = math.prod(shape)
            out[name] = slice(i, i + n)
            i += n
        return out

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.shapes)

    @property
    def dim(self) -> int:
        return sum(math.prod(s) for s in self.shapes.values())

    def get(self, states: torch.Tensor, name: str) -> torch.Tensor:
        """Term ``name`` of ``states (..., D)`` with its shape: ``(..., *shapes[name])``."""
        if states.shape[-1] != self.dim:
            raise ValueError(f"states have {states.shape[-1]} numbers, the layout {self.dim}")
        return states[..., self.slices[name]].unflatten(-1, self.shapes[name])

    def split(self, states: torch.Tensor) -> dict[str, torch.Tensor]:
        """All terms of ``states (..., D)``, shaped."""
        return {name: self.get(states, name) for name in self.names}

    def join(self, terms: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Inverse of :meth:`split`: ``{name: (..., *shape)}`` -> ``(..., D)``."""
        missing = [n for n in self.names if n not in terms]
        if missing:
            raise KeyError(f"missing state terms {missing}")
        parts = [terms[n].flatten(-len(s)) for n, s in self.shapes.items()]
        return torch.cat(parts, dim=-1)


STATE_LAYOUT = StateLayout()
STATE_DIM = STATE_LAYOUT.dim  # 366


@dataclass(frozen=True)
class WindowFrame:
    """A window's canonical frame: ``world = Rz(yaw_w) @ canonical + origin_w``.

    Attributes:
        origin_w: ``(..., 3)`` world position of the canonical origin (z = 0).
        yaw_w: ``(...)`` yaw (rad) of the canonical +x axis in the world.
    """

    origin_w: torch.Tensor
    yaw_w: torch.Tensor

    @classmethod
    def identity(cls, batch_shape: tuple[int, ...] = (), like: torch.Tensor | None = None):
        """The world frame itself (canonical = world)."""
        kw = {} if like is None else {"dtype": like.dtype, "device": like.device}
        return cls(torch.zeros(*batch_shape, 3, **kw), torch.zeros(batch_shape, **kw))


def window_frame(root_pos0: torch.Tensor, root_rot0: torch.Tensor) -> WindowFrame:
    """The canonical frame of a window whose first frame has root ``(..., 3)`` / ``(..., 4)``.

    The origin is the root's xy (z = 0); the root's heading maps to :data:`WINDOW_FACING_YAW`.
    """
    return WindowFrame(_on_floor(root_pos0), heading_angle(root_rot0) - WINDOW_FACING_YAW)


def _on_floor(p: torch.Tensor) -> torch.Tensor:
    """``(x, y, z) -> (x, y, 0)`` for ``(..., 3)``."""
    return torch.cat((p[..., :2], torch.zeros_like(p[..., 2:])), dim=-1)


def _yaw_quat(yaw: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``quat_from_yaw(yaw (...))`` broadcast to ``like (..., T, 3|6)``: shape ``(..., T, 4)``."""
    q = quat_from_yaw(yaw.to(like.dtype))[..., None, :]
    return q.expand(*like.shape[:-1], 4)


def _rotate_sixd(q: torch.Tensor, d6: torch.Tensor) -> torch.Tensor:
    """6-D rotations of ``R`` -> 6-D of ``Rq @ R`` (both columns rotated; exact, no Gram-Schmidt)."""
    return torch.cat((quat_apply(q, d6[..., :3]), quat_apply(q, d6[..., 3:])), dim=-1)


def canonical_state(
    window: Mapping[str, torch.Tensor],
    frame: WindowFrame | None = None,
    skeleton: Skeleton | None = None,
) -> torch.Tensor:
    """The canonical states ``(..., T, 366)`` of a window of simulator states.

    Args:
        window: :data:`WINDOW_KEYS` with shapes ``(..., T, B, 3|4)`` (a dict, a TensorDict...).
        frame: the window frame with batch shape ``(...)``; default: :func:`window_frame` of the
            window's frame 0. Pass the frame explicitly to compute a window piece by piece (the
            controller computing each new frame as it arrives): the result is the same, up to
            float rounding of the per-frame heading (vectorised vs scalar atan2/sin/cos).
        skeleton: the body tree (default: the built-in body).

    Returns:
        ``(..., T, STATE_LAYOUT.dim)``; layout in the module docstring.
    """
    body_pos, body_rot = window["body_pos"], window["body_rot"]
    lin, ang = window["body_lin_vel"], window["body_ang_vel"]
    if body_pos.dim() < 3 or body_rot.shape[:-1] != body_pos.shape[:-1]:
        raise ValueError(
            f"window needs body_pos (..., T, B, 3) and body_rot (..., T, B, 4), got "
            f"{tuple(body_pos.shape)} and {tuple(body_rot.shape)}"
        )
    st = skeleton_tensors(skeleton, body_pos)
    layout = StateLayout(body_pos.shape[-2])
    if frame is None:
        frame = window_frame(body_pos[..., 0, 0, :], body_rot[..., 0, 0, :])
    root_pos, root_rot = body_pos[..., 0, :], body_rot[..., 0, :]  # (..., T, 3|4)
    q_win = _yaw_quat(-frame.yaw_w, root_pos)
    terms = {
        "root_pos": quat_apply(q_win, root_pos - frame.origin_w[..., None, :].to(root_pos.dtype)),
        "root_rot": quat_to_sixd(quat_mul(q_win, root_rot)),
        "root_lin_vel": quat_apply(q_win, lin[..., 0, :]),
        "root_ang_vel": quat_apply(q_win, ang[..., 0, :]),
    }
    h_inv = heading_quat_inverse(root_rot)[..., None, :].expand(body_rot.shape)
    terms["local_body_pos"] = quat_apply(h_inv, body_pos - _on_floor(root_pos)[..., None, :])
    terms["local_body_vel"] = quat_apply(h_inv, lin)
    child_rot, parent_rot = body_rot[..., 1:, :], body_rot[..., st.parent_ids, :]
    terms["joint_rot"] = quat_to_sixd(quat_mul(quat_conj(parent_rot), child_rot))
    terms["joint_ang_vel"] = quat_apply_inverse(
        child_rot, ang[..., 1:, :] - ang[..., st.parent_ids, :]
    )
    return layout.join(terms)


def reframe(states: torch.Tensor, src: WindowFrame, dst: WindowFrame) -> torch.Tensor:
    """Canonical states ``(..., T, D)`` in window frame ``src`` -> the same states in ``dst``.

    Only the four root terms change (body and joint terms are per-frame). This is how a plan
    (predicted states) is carried into the window of the next re-planning step; it equals
    :func:`canonical_state` of the same simulator states with frame ``dst``.
    """
    layout = StateLayout(_num_bodies(states))
    terms = layout.split(states)
    q = _yaw_quat(src.yaw_w - dst.yaw_w, terms["root_pos"])
    shift = quat_apply(
        quat_from_yaw(-dst.yaw_w.to(states.dtype)),
        (src.origin_w - dst.origin_w).to(states.dtype),
    )
    for name in ("root_pos", "root_lin_vel", "root_ang_vel"):
        terms[name] = quat_apply(q, terms[name])
    terms["root_pos"] = terms["root_pos"] + shift[..., None, :]
    terms["root_rot"] = _rotate_sixd(q, terms["root_rot"])
    return layout.join(terms)


def to_global(
    states: torch.Tensor, frame: WindowFrame, skeleton: Skeleton | None = None
) -> dict[str, torch.Tensor]:
    """De-canonicalise states ``(..., T, D)`` of window frame ``frame`` into world quantities.

    Differentiable (guidance costs take gradients through it). The 6-D rotations are
    orthonormalised, so any network output is accepted.

    Returns:
        World-frame tensors under the simulator's names: ``root_pos (..., T, 3)``,
        ``root_rot (..., T, 4)``, ``heading (..., T)`` (yaw of the root, rad),
        ``root_lin_vel``, ``root_ang_vel (..., T, 3)``, ``body_pos``, ``body_rot``,
        ``body_lin_vel``, ``body_ang_vel (..., T, B, 3|4)``. The body entries form a window
        that :func:`canonical_state` maps back to ``states`` (for valid states).
    """
    world = WindowFrame.identity(frame.yaw_w.shape, like=states)
    terms = StateLayout(_num_bodies(states)).split(reframe(states, frame, world))
    st = skeleton_tensors(skeleton, states)
    root_pos, root_rot = terms["root_pos"], sixd_to_quat(terms["root_rot"])
    heading = heading_angle(root_rot)
    h = quat_from_yaw(heading)[..., None, :].expand(
        *heading.shape, terms["local_body_pos"].shape[-2], 4
    )
    body_pos = _on_floor(root_pos)[..., None, :] + quat_apply(h, terms["local_body_pos"])
    body_lin_vel = quat_apply(h, terms["local_body_vel"])
    # world rotations: one batched step per tree level (parents before children)
    body_rot = torch.cat((root_rot[..., None, :], sixd_to_quat(terms["joint_rot"])), dim=-2)
    local_rot = body_rot
    for ids, parents in st.levels:
        body_rot = body_rot.index_copy(
            -2, ids, quat_mul(body_rot[..., parents, :], local_rot[..., ids, :])
        )
    rel_ang_w = quat_apply(body_rot[..., 1:, :], terms["joint_ang_vel"])  # (..., T, B-1, 3)
    body_ang_vel = terms["root_ang_vel"][..., None, :] + torch.einsum(
        "jk,...kc->...jc", st.ancestors, rel_ang_w
    )
    return {
        "root_pos": root_pos, "root_rot": root_rot, "heading": heading,
        "root_lin_vel": terms["root_lin_vel"], "root_ang_vel": terms["root_ang_vel"],
        "body_pos": body_pos, "body_rot": body_rot,
        "body_lin_vel": body_lin_vel, "body_ang_vel": body_ang_vel,
    }  # fmt: skip


def _num_bodies(states: torch.Tensor) -> int:
    """Bodies of a state vector: ``D = 15 + 6B + 9(B - 1)``."""
    b, rem = divmod(states.shape[-1] - 15 + 9, 15)
    if rem or b < 1:
        raise ValueError(f"{states.shape[-1]} is not a canonical state size (366 for 24 bodies)")
    return b


class Normalizer(nn.Module):
    """Per-dimension ``(x - mean) / std`` with a floor on ``std``; a module, so it is saved in
    checkpoints and moves with ``.to(device)``.

    Args:
        mean, std: ``(D,)`` statistics (``std`` is floored at ``std_floor``).
        std_floor: the least std, in each dimension's own units. Constant dimensions (the root's
            local xy is always 0) would otherwise divide by zero and amplify any error of the
            model in them.

    Example:
        >>> norm = Normalizer.fit(torch.randn(1000, 398))
        >>> x = torch.randn(8, 32, 398)
        >>> torch.allclose(norm.denormalize(norm.normalize(x)), x, atol=1e-5)
        True
        >>> norm2 = Normalizer.from_state_dict(norm.state_dict())
    """

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, std_floor: float = 1e-2):
        super().__init__()
        if mean.dim() != 1 or mean.shape != std.shape:
            raise ValueError(
                f"mean and std must be (D,), got {tuple(mean.shape)}, {tuple(std.shape)}"
            )
        self.std_floor = float(std_floor)
        self.register_buffer("mean", mean.detach().float().clone())
        self.register_buffer("std", std.detach().float().clamp_min(std_floor))

    @classmethod
    def fit(
        cls, data: torch.Tensor | Iterable[torch.Tensor], std_floor: float = 1e-2
    ) -> Normalizer:
        """Statistics of ``data (..., D)`` or of an iterable of such batches (streamed, float64).

        Batches are merged with Chan et al.'s pairwise update, so a dataset larger than memory
        can be fitted shard by shard.
        """
        batches = [data] if torch.is_tensor(data) else data
        count, mean, m2 = 0, 0.0, 0.0
        for x in batches:
            x = x.detach().reshape(-1, x.shape[-1]).double()
            n = x.shape[0]
            if n == 0:
                continue
            bm = x.mean(0)
            bm2 = ((x - bm) ** 2).sum(0)
            delta = bm - mean
            total = count + n
            mean = mean + delta * (n / total)
            m2 = m2 + bm2 + delta**2 * (count * n / total)
            count = total
        if count == 0:
            raise ValueError("no data to fit a normalizer on")
        return cls(mean, (m2 / count).sqrt(), std_floor=std_floor)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, torch.Tensor]) -> Normalizer:
        """Rebuild from :meth:`state_dict` (``{"mean": (D,), "std": (D,)}``)."""
        return cls(state["mean"], state["std"], std_floor=0.0)

    def save(self, path: str | Path) -> None:
        torch.save({k: v.cpu() for k, v in self.state_dict().items()}, path)

    @classmethod
    def load(cls, path: str | Path, map_location: str | torch.device = "cpu") -> Normalizer:
        return cls.from_state_dict(torch.load(path, map_location=map_location, weights_only=True))

    @property
    def dim(self) -> int:
        return self.mean.shape[0]

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` -> normalised ``(..., D)``."""
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize` (differentiable)."""
        return x * self.std + self.mean
