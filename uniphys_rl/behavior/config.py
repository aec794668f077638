"""Typed configs of the behaviour model (the network) and of its diffusion process.

Two network recipes: :meth:`UniPhysModelCfg.paper` (the paper's 12 x 768 decoder, about 96 M
parameters, CLIP's 512-d text) and the default ``UniPhysModelCfg()``, a 6 x 256 decoder of about
6.6 M parameters (13 MB in fp16, inside the 16 MB shipping budget) that reads the 384-d MiniLM
sentence embedding and trains in minutes on one GPU. Configs are frozen: derive a variant with
:func:`dataclasses.replace`, never by assignment.

Example:
    >>> from uniphys_rl.behavior import DiffusionCfg, UniPhysModelCfg
    >>> UniPhysModelCfg.paper().width, UniPhysModelCfg().token_dim, DiffusionCfg().num_levels
    (768, 398, 50)
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

__all__ = ["UniPhysModelCfg", "DiffusionCfg", "Z_DIM", "STATE_DIM"]

Z_DIM = 32
"""Latent action size (the PULSE-style latent space)."""
STATE_DIM = 366
"""Canonical state size of DESIGN.md section 5."""


@dataclass(frozen=True)
class UniPhysModelCfg:
    """The causal transformer decoder over ``(z_t, s_{t+1})`` tokens.

    Attributes:
        z_dim: latent action numbers per token (first in the token).
        state_dim: canonical state numbers per token (after ``z``).
        width: model width (the text embedding is projected to it).
        depth: decoder layers (self-attention, cross-attention, MLP each).
        heads: attention heads; ``width`` must be a multiple of it.
        ffn: hidden size of each layer's MLP.
        dropout: dropout on attention weights, residual branches and the input.
        max_len: longest token window ``T`` (learned absolute positions for ``T`` tokens).
        noise_emb_dim: size of the sinusoidal embedding of each token's noise level.
        text_dim: size of the sentence embedding fed as cross-attention memory.
        cond_drop_prob: probability, per sample at training, of replacing the text by the
            learned null embedding (classifier-free guidance).
    """

    z_dim: int = Z_DIM
    state_dim: int = STATE_DIM
    width: int = 256
    depth: int = 6
    heads: int = 4
    ffn: int = 1024
    dropout: float = 0.1
    max_len: int = 32
    noise_emb_dim: int = 64
    text_dim: int = 384
    cond_drop_prob: float = 0.1

    def __post_init__(self) -> None:
        for name in ("z_dim", "state_dim", "width", "depth", "heads", "ffn", "max_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"UniPhysModelCfg.{name} must be >= 1, got {getattr(self, name)}")
        if self.noise_emb_dim < 2 or self.noise_emb_dim % 2:
            raise ValueError(f"noise_emb_dim must be even and >= 2, got {self.noise_emb_dim}")
        if self.text_dim < 1:
            raise ValueError(f"text_dim must be >= 1, got {self.text_dim}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not a multiple of heads {self.heads}")
        for name in ("dropout", "cond_drop_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"UniPhysModelCfg.{name} must be in [0, 1], got {p}")

    @property
    def token_dim(self) -> int:
        """Numbers per token: ``z_dim + state_dim`` (398 for the paper)."""
        return self.z_dim + self.state_dim

    @classmethod
    def paper(cls, **overrides) -> UniPhysModelCfg:
        """The paper's network: 12 layers x 768, 8 heads, FFN 2048, CLIP text (512-d)."""
        base = cls(width=768, depth=12, heads=8, ffn=2048, dropout=0.1, text_dim=512)
        return replace(base, **overrides)

    @classmethod
    def small(cls, **overrides) -> UniPhysModelCfg:
        """The shipped default (same as ``UniPhysModelCfg()``): 6 layers x 256, MiniLM text."""
        return replace(cls(), **overrides)


@dataclass(frozen=True)
class DiffusionCfg:
    """The per-token diffusion process (Diffusion Forcing).

    Level ``0`` is clean (``alpha_bar = 1``); levels ``1 .. K-1`` follow the cosine schedule
    ``alpha_bar(k) = f(k / K) / f(0)``, ``f(t) = cos^2((t + s) / (1 + s) * pi / 2)``, so level
    ``K - 1`` is almost pure noise (``alpha_bar`` about 1e-3 for K = 50).

    Attributes:
        num_levels: ``K``, the number of noise levels (training draws each token's level
            uniformly in ``[0, K)``).
        schedule: the ``alpha_bar`` curve (only ``"cosine"``).
        cosine_s: the cosine schedule's offset ``s``.
        noise_clip: Gaussian noise is clipped to ``[-noise_clip, noise_clip]`` (``None``: no clip),
            at training and for the initial noise of sampling.
        weighting: ``"min_snr"`` weighs each token's x0 error by ``min(SNR_k, snr_gamma)``;
            ``"uniform"`` weighs all tokens 1.
        snr_gamma: the min-SNR cap ``gamma``.
    """

    num_levels: int = 50
    schedule: Literal["cosine"] = "cosine"
    cosine_s: float = 0.008
    noise_clip: float | None = 1.0
    weighting: Literal["min_snr", "uniform"] = "min_snr"
    snr_gamma: float = 5.0

    def __post_init__(self) -> None:
        if self.num_levels < 2:
            raise ValueError(f"DiffusionCfg.num_levels must be >= 2, got {self.num_levels}")
        if self.schedule != "cosine":
            raise ValueError(f"unknown noise schedule {self.schedule!r} (known: 'cosine')")
        if self.weighting not in ("min_snr", "uniform"):
            raise ValueError(f"unknown weighting {self.weighting!r} (known: 'min_snr', 'uniform')")
        if self.noise_clip is not None and self.noise_clip <= 0:
            raise ValueError(f"noise_clip must be > 0 or None, got {self.noise_clip}")
        if self.snr_gamma <= 0:
            raise ValueError(f"snr_gamma must be > 0, got {self.snr_gamma}")

    @property
    def K(self) -> int:
        """Alias of :attr:`num_levels`."""
        return self.num_levels
