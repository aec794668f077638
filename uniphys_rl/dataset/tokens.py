"""Behaviour tokens from recorded (or live) frames: ``x_t = (z_t, s_{t+1})``, ``docs/DESIGN.md`` §5.

:func:`make_tokens` is the one place where frames become tokens: the dataset calls it on
recorded windows and the controller on its live history, with the same
:func:`~uniphys_rl.behavior_state.canonical_state` underneath (the train / inference parity test
holds the two against each other).

Example:
    >>> import torch
    >>> from uniphys_rl.motion import MotionLib, demo_motion
    >>> from uniphys_rl.behavior_state import WINDOW_KEYS
    >>> lib = MotionLib.from_motions([demo_motion("demo/walk", seconds=2.0)])
    >>> st = lib.get_state(torch.zeros(33, dtype=torch.long), torch.arange(33) / 30.0)
    >>> window = {k: st[k][None] for k in WINDOW_KEYS}            # (1, 33, 24, ...)
    >>> make_tokens(torch.zeros(1, 33, 32), window).shape
    torch.Size([1, 32, 398])
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from ..behavior_state import STATE_DIM, WindowFrame, canonical_state

__all__ = ["make_tokens", "token_dim"]


def token_dim(z_dim: int = 32) -> int:
    """Numbers per token: ``z_dim + 366``."""
    return z_dim + STATE_DIM


def make_tokens(
    z: torch.Tensor, window: Mapping[str, torch.Tensor], frame: WindowFrame | None = None
) -> torch.Tensor:
    """Tokens ``(..., T, Z + 366)`` of a window of ``T + 1`` frames.

    Args:
        z: ``(..., T + 1, Z)`` or ``(..., T, Z)``: the latent executed from each frame (a last
            row, the latent of the window's last frame, is not used).
        window: world-frame simulator states ``(..., T + 1, B, 3|4)`` under
            :data:`~uniphys_rl.behavior_state.WINDOW_KEYS`.
        frame: the window frame (default: that of the window's first frame).

    Returns:
        ``cat(z_t, canonical_state(window)[t + 1])`` for ``t = 0 .. T - 1``, not normalised.
    """
    states = canonical_state(window, frame)  # (..., T + 1, 366)
    t = states.shape[-2] - 1
    if t < 1 or z.shape[-2] not in (t, t + 1) or z.shape[:-2] != states.shape[:-2]:
        raise ValueError(
            f"a window of {states.shape[-2]} frames {tuple(states.shape[:-2])} needs z of "
            f"{t} or {t + 1} frames with the same batch, got {tuple(z.shape)}"
        )
    return torch.cat((z[..., :t, :].to(states.dtype), states[..., 1:, :]), dim=-1)
