"""Exponential moving average of the behaviour model's weights, on TorchRL's and PyTorch's parts.

:func:`make_ema` wraps the network in :class:`torch.optim.swa_utils.AveragedModel` with
:class:`EmaDecay` as its ``multi_avg_fn``: one fused ``lerp`` per device and dtype per update,
``W_ema <- W_ema + (1 - d_n) (W - W_ema)``. The decay ramps up as ``d_n = min(decay,
(1 + n) / (10 + n))`` after ``n`` updates (``warmup=True``), so the average of a short run is not
stuck near the random initial weights (``decay = 0.9999`` remembers about 10 k steps).

The update count lives on the host (:attr:`EmaDecay.updates`) and the wrapper's own counter
``n_averaged`` stays on the CPU: ``AveragedModel.update_parameters`` tests that counter every
call, which would be a host sync per step if it sat on the GPU.

Example:
    >>> from torch import nn
    >>> net = nn.Linear(4, 4)
    >>> ema = make_ema(net, decay=0.99)
    >>> ema.update_parameters(net)  # the first update copies the weights
    >>> ema_decay(ema), float(ema.n_averaged)
    (0.1, 1.0)
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel

__all__ = ["EmaDecay", "make_ema", "ema_decay", "load_ema_state"]


class EmaDecay:
    """``multi_avg_fn`` of :class:`~torch.optim.swa_utils.AveragedModel` with a warm-up.

    Args:
        decay: the final decay ``d`` in ``[0, 1]``.
        warmup: ramp the decay as ``min(d, (1 + n) / (10 + n))``; else ``d`` from the start.
    """

    def __init__(self, decay: float, warmup: bool = True) -> None:
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"EMA decay must be in [0, 1], got {decay}")
        self.decay = float(decay)
        self.warmup = warmup
        self.updates = 0
        """Averaging updates so far (the first, copying update of AveragedModel not counted)."""

    def current(self, updates: int | None = None) -> float:
        """The decay used by update number ``updates + 1`` (default: the next one)."""
        n = self.updates if updates is None else updates
        if not self.warmup:
            return self.decay
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def __call__(self, ema: list[Tensor], current: list[Tensor], _num_averaged: Tensor) -> None:
        weight = 1.0 - self.current()
        self.updates += 1
        if ema[0].is_floating_point():
            torch._foreach_lerp_(ema, current, weight)
        else:  # integer buffers: keep the latest value
            for e, c in zip(ema, current, strict=True):
                e.copy_(c)


def make_ema(model: nn.Module, decay: float, warmup: bool = True) -> AveragedModel:
    """An EMA copy of ``model`` (parameters and buffers), on ``model``'s device.

    The copy is in eval mode (it is only ever evaluated) and needs no gradients. Call
    ``ema.update_parameters(model)`` after each optimiser step; ``ema.module`` is the averaged
    network.
    """
    avg = AveragedModel(
        model, multi_avg_fn=EmaDecay(decay, warmup), use_buffers=True, device=None
    ).eval()
    avg.requires_grad_(False)
    return avg


def ema_decay(ema: AveragedModel) -> float:
    """The decay the next update of ``ema`` (made by :func:`make_ema`) will use."""
    fn = ema.multi_avg_fn
    if not isinstance(fn, EmaDecay):
        raise TypeError("ema_decay() needs an AveragedModel made by make_ema()")
    return fn.current()


def load_ema_state(ema: AveragedModel, state: dict[str, Tensor]) -> None:
    """Restore ``ema.state_dict()`` (weights and ``n_averaged``) and the host-side update count."""
    state = copy.copy(state)
    n = state.pop("n_averaged")
    ema.load_state_dict({**state, "n_averaged": n.to(ema.n_averaged.device)})
    if isinstance(ema.multi_avg_fn, EmaDecay):
        ema.multi_avg_fn.updates = max(int(n) - 1, 0)
