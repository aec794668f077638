"""The behaviour network: a causal transformer decoder that predicts clean tokens (x0).

Each token ``x_t = (z_t, s_{t+1})`` (``(B, T, 398)``, normalised) is concatenated with the
sinusoidal embedding of its own noise level, mapped to the model width by an MLP and added to a
learned absolute position embedding. Pre-LN decoder layers follow: causal self-attention, then
cross-attention to the text memory ``(B, L, text_dim)`` projected to the width, then an MLP. A
learned null embedding stands for "no text" (unconditional sampling, and classifier-free dropout
at training). Attention goes through :func:`torch.nn.functional.scaled_dot_product_attention`, so
the fused (flash / memory-efficient) kernels are used where the device has them.

KV cache: :class:`CausalSelfAttention` accepts the keys/values of earlier tokens (``past_kv``) and
returns its own, so a caller can run a prefix once (the clean history, whose inputs do not change
across denoising steps) and then only the tokens after it. The model-level cache (per-layer
lists, position offset) is left to the fast-inference work.

Example:
    >>> import torch
    >>> from uniphys_rl.behavior import UniPhysModelCfg, UniPhysTransformer
    >>> cfg = UniPhysModelCfg(width=64, depth=2, heads=4, ffn=128, max_len=16, text_dim=8)
    >>> model = UniPhysTransformer(cfg).eval()
    >>> x, k = torch.randn(2, 16, 398), torch.randint(0, 50, (2, 16))
    >>> model(x, k, cond=torch.randn(2, 8)).shape
    torch.Size([2, 16, 398])
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import UniPhysModelCfg

__all__ = [
    "UniPhysTransformer",
    "CausalSelfAttention",
    "CrossAttention",
    "DecoderLayer",
    "noise_level_embedding",
    "num_parameters",
    "parameter_count",
]


def noise_level_embedding(k: Tensor, dim: int, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal embedding of noise levels.

    Args:
        k: noise levels, any shape ``(...)`` (integers or floats).
        dim: embedding size (even).
        max_period: the slowest period.

    Returns:
        ``(..., dim)`` float32: ``[sin(k w_i), cos(k w_i)]`` with ``w_i = max_period^(-i/half)``.
    """
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, device=k.device, dtype=torch.float32) / half
    )
    args = k.to(torch.float32)[..., None] * freqs
    return torch.cat((torch.sin(args), torch.cos(args)), dim=-1)


class CausalSelfAttention(nn.Module):
    """Multi-head causal self-attention (fused QKV projection, SDPA).

    Args:
        width: model width.
        heads: number of heads.
        dropout: attention-weight dropout at training.
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(
        self, x: Tensor, past_kv: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """Attend each token to itself and the tokens before it.

        Args:
            x: ``(B, T, W)`` tokens.
            past_kv: keys and values ``(B, heads, P, W / heads)`` of ``P`` earlier tokens, which
                come before ``x`` in the sequence (``None``: ``x`` starts the sequence).

        Returns:
            ``(B, T, W)`` output and the keys/values ``(B, heads, P + T, W / heads)`` seen.
        """
        b, t, w = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        p_drop = self.dropout if self.training else 0.0
        if past_kv is None:
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=p_drop, is_causal=True)
        else:
            k = torch.cat((past_kv[0], k), dim=2)
            v = torch.cat((past_kv[1], v), dim=2)
            p = past_kv[0].shape[2]
            rows = torch.arange(t, device=x.device)[:, None] + p
            mask = rows >= torch.arange(p + t, device=x.device)[None, :]
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p_drop)
        return self.out(y.transpose(1, 2).reshape(b, t, w)), (k, v)


class CrossAttention(nn.Module):
    """Multi-head attention from the tokens to a memory (the text), SDPA.

    Args:
        width: model width (the memory is already projected to it).
        heads: number of heads.
        dropout: attention-weight dropout at training.
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: Tensor, memory: Tensor, memory_mask: Tensor | None = None) -> Tensor:
        """Args:
            x: ``(B, T, W)`` tokens.
            memory: ``(B, L, W)``.
            memory_mask: ``(B, L)`` bool, True where a memory entry is valid (``None``: all).

        Returns:
            ``(B, T, W)``.
        """
        b, t, w = x.shape
        dh = w // self.heads
        q = self.q(x).view(b, t, self.heads, dh).transpose(1, 2)
        k, v = self.kv(memory).view(b, memory.shape[1], 2, self.heads, dh).permute(2, 0, 3, 1, 4)
        mask = None if memory_mask is None else memory_mask[:, None, None, :]
        p_drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p_drop)
        return self.out(y.transpose(1, 2).reshape(b, t, w))


class DecoderLayer(nn.Module):
    """Pre-LN decoder layer: causal self-attention, cross-attention to the text, MLP."""

    def __init__(self, width: int, heads: int, ffn: int, dropout: float) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(width)
        self.self_attn = CausalSelfAttention(width, heads, dropout)
        self.norm_cross = nn.LayerNorm(width)
        self.cross_attn = CrossAttention(width, heads, dropout)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, ffn), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn, width)
        )
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        x: Tensor,
        memory: Tensor,
        memory_mask: Tensor | None = None,
        past_kv: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """``(B, T, W)`` tokens -> ``(B, T, W)`` and this layer's keys/values (see
        :meth:`CausalSelfAttention.forward`)."""
        h, kv = self.self_attn(self.norm_self(x), past_kv)
        x = x + self.drop(h)
        x = x + self.drop(self.cross_attn(self.norm_cross(x), memory, memory_mask))
        x = x + self.drop(self.mlp(self.norm_mlp(x)))
        return x, kv


class UniPhysTransformer(nn.Module):
    """x0-predicting causal transformer over tokens with per-token noise levels.

    Args:
        cfg: the network config.

    Call ``model(x, k, cond)``: see :meth:`forward`. In training mode the text of each sample is
    replaced by the null embedding with probability ``cfg.cond_drop_prob``.
    """

    def __init__(self, cfg: UniPhysModelCfg) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.in_mlp = nn.Sequential(
            nn.Linear(cfg.token_dim + cfg.noise_emb_dim, w), nn.SiLU(), nn.Linear(w, w)
        )
        self.pos_emb = nn.Parameter(torch.randn(1, cfg.max_len, w) * 0.02)
        self.text_proj = nn.Linear(cfg.text_dim, w)
        self.null_cond = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.in_drop = nn.Dropout(cfg.dropout)
        self.layers = nn.ModuleList(
            DecoderLayer(w, cfg.heads, cfg.ffn, cfg.dropout) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(w)
        self.head = nn.Linear(w, cfg.token_dim)

    def text_memory(
        self,
        cond: Tensor | None,
        batch_size: int,
        cond_mask: Tensor | None = None,
        drop_cond: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """The cross-attention memory for a batch.

        Args:
            cond: ``(B, text_dim)`` or ``(B, L, text_dim)`` text embeddings, or ``None`` (no text:
                the null embedding for every sample).
            batch_size: ``B`` (used when ``cond`` is None).
            cond_mask: ``(B, L)`` bool, True where ``cond`` is valid (``None``: all valid).
            drop_cond: ``(B,)`` bool, True where the sample's text is replaced by the null
                embedding. ``None``: random with ``cfg.cond_drop_prob`` in training mode, none
                in eval mode.

        Returns:
            memory ``(B, L, W)`` and its mask ``(B, L)`` (or None).
        """
        null = self.null_cond.expand(batch_size, 1, -1)
        if cond is None:
            return null, None
        if cond.dim() == 2:
            cond = cond[:, None]
        if cond.dim() != 3 or cond.shape[-1] != self.cfg.text_dim or cond.shape[0] != batch_size:
            raise ValueError(
                f"cond must be (B={batch_size}, [L,] text_dim={self.cfg.text_dim}), "
                f"got {tuple(cond.shape)}"
            )
        memory = self.text_proj(cond)
        if drop_cond is None and self.training and self.cfg.cond_drop_prob > 0:
            drop_cond = torch.rand(batch_size, device=cond.device) < self.cfg.cond_drop_prob
        if drop_cond is not None:
            memory = torch.where(drop_cond[:, None, None], self.null_cond.to(memory.dtype), memory)
            if cond_mask is not None:
                cond_mask = cond_mask | drop_cond[:, None]
        return memory, cond_mask

    def forward(
        self,
        x: Tensor,
        k: Tensor,
        cond: Tensor | None = None,
        *,
        cond_mask: Tensor | None = None,
        drop_cond: Tensor | None = None,
    ) -> Tensor:
        """Predict the clean tokens.

        Args:
            x: ``(B, T, token_dim)`` noisy tokens, ``T <= cfg.max_len``.
            k: ``(B, T)`` or ``(T,)`` integer noise level of each token (the label the model is
                told; the stabilisation trick gives clean tokens a level > 0).
            cond: text embeddings, see :meth:`text_memory`.
            cond_mask: see :meth:`text_memory`.
            drop_cond: see :meth:`text_memory`.

        Returns:
            ``(B, T, token_dim)`` x0 prediction. Output ``t`` depends only on tokens ``<= t``.
        """
        b, t, d = x.shape
        if d != self.cfg.token_dim:
            raise ValueError(f"tokens have {d} numbers, the model expects {self.cfg.token_dim}")
        if t > self.cfg.max_len:
            raise ValueError(f"{t} tokens is more than the model's max_len {self.cfg.max_len}")
        emb = noise_level_embedding(k, self.cfg.noise_emb_dim).to(x.dtype).expand(b, t, -1)
        h = self.in_mlp(torch.cat((x, emb), dim=-1)) + self.pos_emb[:, :t]
        h = self.in_drop(h)
        memory, memory_mask = self.text_memory(cond, b, cond_mask, drop_cond)
        for layer in self.layers:
            h, _ = layer(h, memory, memory_mask)
        return self.head(self.norm(h))


def num_parameters(module: nn.Module) -> int:
    """Number of parameters of a module."""
    return sum(p.numel() for p in module.parameters())


def parameter_count(cfg: UniPhysModelCfg) -> int:
    """Parameters of the network a config describes (built on the meta device: no memory)."""
    with torch.device("meta"):
        return num_parameters(UniPhysTransformer(cfg))
