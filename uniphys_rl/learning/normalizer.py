"""Running mean / std normalisation of observations, saved with the model that uses it."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RunningNorm"]


class RunningNorm(nn.Module):
    """Per-dimension running mean and variance (exact, batched Chan-Welford), clipped output.

    Lives inside the model (a buffer set, not a transform), so a checkpoint carries the statistics
    its policy was trained with and a frozen teacher normalises exactly as it did in training.

    Args:
        dim: feature size.
        clip: outputs are clipped to ``[-clip, clip]`` (5 in PHC).
        eps: variance floor.

    Example:
        >>> norm = RunningNorm(3)
        >>> norm.update(torch.randn(100, 3) * 4 + 1)
        >>> norm(torch.ones(2, 3)).shape
        torch.Size([2, 3])
    """

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-5):
        super().__init__()
        self.clip = clip
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.frozen = False

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold a batch ``(..., dim)`` into the statistics (no-op when ``frozen``)."""
        if self.frozen:
            return
        x = x.reshape(-1, x.shape[-1]).to(self.mean.dtype)
        n = x.shape[0]
        if n == 0:
            return
        b_mean = x.mean(0)
        b_var = x.var(0, unbiased=False)
        tot = self.count + n
        delta = b_mean - self.mean
        w = (n / tot).to(self.mean.dtype)
        new_mean = self.mean + delta * w
        m_a = self.var * (self.count / tot).to(self.mean.dtype)
        m_b = b_var * w
        new_var = m_a + m_b + delta.square() * (w * (self.count / tot).to(self.mean.dtype))
        # the first batch sets the statistics outright
        first = self.count == 0
        self.mean.copy_(torch.where(first, b_mean, new_mean))
        self.var.copy_(torch.where(first, b_var, new_var))
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + self.eps)).clamp(-self.clip, self.clip)
