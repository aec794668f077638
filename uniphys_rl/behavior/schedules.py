"""Scheduling matrices: which noise level each planned token is at, model call after model call.

A scheduling matrix ``M`` is a LongTensor ``(rows, H)`` of *sampling levels* in ``[0, S]`` over
the ``H`` planned tokens (the history is not in it: it stays clean). Row 0 is the start (every
token at ``S``, pure noise, for a fresh plan), the last row is all 0 (clean), and each step from
row ``m`` to row ``m + 1`` is one model call, so a matrix of ``rows`` rows costs ``rows - 1``
calls (a row that changes nothing, as in a pyramid whose tokens lag by more than ``S``
levels, ``u > S``, is skipped and costs nothing). Within a column levels never increase. Sampling levels map to the diffusion levels
``0 .. K-1`` by :func:`ddim_levels` (DDIM's evenly spaced subset; 0 is clean both ways).

The four schedules (``S`` = 5 sampling levels in the paper):

* full-sequence: all tokens ``S, S-1, ..., 0`` together (``S`` calls).
* pyramid / gradual, uncertainty ``u``: ``M[m, t] = clip(S + floor(t u) - m, 0, S)``;
  ``S + floor((H-1) u)`` calls (``S + H - 1`` for ``u = 1``): near tokens are denoised first.
* autoregressive: the pyramid with ``u = S``: a token starts only once its predecessor is clean
  (``H S`` calls).
* trapezoid (Diffusion Forcing): a pyramid from *both* ends, with ``d(t) = min(t, H-1-t)`` in
  place of ``t``; the first and last tokens start first and the middle is denoised last, for
  plans whose end is constrained (a goal); ``S + floor(floor((H-1)/2) u)`` calls.

Example:
    >>> from uniphys_rl.behavior.schedules import num_calls, pyramid
    >>> m = pyramid(8, 5, 1)
    >>> m.shape, num_calls(m)
    (torch.Size([13, 8]), 12)
    >>> m[1].tolist()
    [4, 5, 5, 5, 5, 5, 5, 5]
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "full_sequence",
    "pyramid",
    "autoregressive",
    "trapezoid",
    "make_schedule",
    "num_calls",
    "validate_schedule",
    "ddim_levels",
    "to_diffusion_levels",
    "SCHEDULES",
]


def _check(horizon: int, steps: int, u: float = 0.0) -> None:
    if horizon < 1:
        raise ValueError(f"horizon H must be >= 1, got {horizon}")
    if steps < 1:
        raise ValueError(f"sampling levels S must be >= 1, got {steps}")
    if u < 0 or not math.isfinite(u):
        raise ValueError(f"uncertainty u must be finite and >= 0, got {u}")


def _ramp(offsets: Tensor, steps: int) -> Tensor:
    """Rows ``m = 0 ..`` until every token is clean of ``clip(S + offsets[t] - m, 0, S)``."""
    rows = steps + int(offsets.max()) + 1
    m = torch.arange(rows)[:, None]
    return (steps + offsets[None, :] - m).clamp(0, steps)


def pyramid(horizon: int, steps: int, uncertainty: float = 1.0) -> Tensor:
    """Gradual schedule: ``M[m, t] = clip(S + floor(t u) - m, 0, S)``.

    Args:
        horizon: ``H`` planned tokens.
        steps: ``S`` sampling levels.
        uncertainty: ``u`` >= 0; how many levels each token lags behind its predecessor
            (``0``: full-sequence; ``S``: autoregressive).

    Returns:
        ``(S + floor((H-1) u) + 1, H)`` LongTensor.
    """
    _check(horizon, steps, uncertainty)
    offsets = torch.floor(torch.arange(horizon, dtype=torch.float64) * uncertainty).long()
    return _ramp(offsets, steps)


def full_sequence(horizon: int, steps: int) -> Tensor:
    """Every token ``S, S-1, ..., 0`` together: ``(S + 1, H)``."""
    return pyramid(horizon, steps, 0.0)


def autoregressive(horizon: int, steps: int) -> Tensor:
    """One token at a time, each started once its predecessor is clean: ``(H S + 1, H)``."""
    return pyramid(horizon, steps, float(steps))


def trapezoid(horizon: int, steps: int, uncertainty: float = 1.0) -> Tensor:
    """Symmetric pyramid: both ends first, the middle last.

    ``M[m, t] = clip(S + floor(min(t, H-1-t) u) - m, 0, S)``.

    Returns:
        ``(S + floor(floor((H-1)/2) u) + 1, H)`` LongTensor.
    """
    _check(horizon, steps, uncertainty)
    t = torch.arange(horizon)
    dist = torch.minimum(t, horizon - 1 - t).to(torch.float64)
    return _ramp(torch.floor(dist * uncertainty).long(), steps)


SCHEDULES = ("full_sequence", "pyramid", "autoregressive", "trapezoid")
_ALIASES = {"gradual": "pyramid", "full": "full_sequence", "ar": "autoregressive"}


def make_schedule(name: str, horizon: int, steps: int, uncertainty: float = 1.0) -> Tensor:
    """A schedule by name: one of :data:`SCHEDULES` (or ``gradual``, ``full``, ``ar``)."""
    key = _ALIASES.get(name, name)
    if key == "full_sequence":
        return full_sequence(horizon, steps)
    if key == "autoregressive":
        return autoregressive(horizon, steps)
    if key == "pyramid":
        return pyramid(horizon, steps, uncertainty)
    if key == "trapezoid":
        return trapezoid(horizon, steps, uncertainty)
    raise ValueError(f"unknown schedule {name!r}; known: {', '.join(SCHEDULES + tuple(_ALIASES))}")


def num_calls(schedule: Tensor) -> int:
    """Model calls a schedule costs: the rows that change some token (all but row 0, unless a
    row repeats the one before it)."""
    changes = (schedule[1:] != schedule[:-1]).any(dim=1)
    return int(changes.sum())


def validate_schedule(schedule: Tensor, steps: int) -> None:
    """Raise ValueError unless ``schedule`` is a ``(rows >= 2, H)`` integer matrix in ``[0, S]``,
    non-increasing down every column and ending clean."""
    if schedule.dim() != 2 or schedule.shape[0] < 2 or schedule.shape[1] < 1:
        raise ValueError(f"a schedule is (rows >= 2, H), got {tuple(schedule.shape)}")
    if schedule.dtype.is_floating_point or schedule.dtype == torch.bool:
        raise ValueError(f"a schedule holds integer levels, got {schedule.dtype}")
    if int(schedule.min()) < 0 or int(schedule.max()) > steps:
        raise ValueError(f"schedule levels must be in [0, {steps}]")
    if bool((schedule[1:] > schedule[:-1]).any()):
        raise ValueError("schedule levels must not increase from one row to the next")
    if bool((schedule[-1] != 0).any()):
        raise ValueError("a schedule's last row must be all 0 (clean)")


def ddim_levels(steps: int, num_levels: int) -> Tensor:
    """Diffusion level of each sampling level: ``round(s (K-1) / S)`` for ``s = 0 .. S``.

    Args:
        steps: ``S`` sampling levels (``S = K - 1`` gives every diffusion level).
        num_levels: ``K`` diffusion levels.

    Returns:
        ``(S + 1,)`` LongTensor, strictly increasing from 0 (clean) to ``K - 1``.
    """
    if not 1 <= steps <= num_levels - 1:
        raise ValueError(f"sampling levels S must be in [1, K-1 = {num_levels - 1}], got {steps}")
    s = torch.arange(steps + 1, dtype=torch.float64)
    return torch.round(s * (num_levels - 1) / steps).long()


def to_diffusion_levels(schedule: Tensor, steps: int, num_levels: int) -> Tensor:
    """Map a sampling-level matrix ``(rows, H)`` in ``[0, S]`` to diffusion levels in ``[0, K)``."""
    return ddim_levels(steps, num_levels).to(schedule.device)[schedule]
