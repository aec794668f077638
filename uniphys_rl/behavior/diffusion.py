"""Diffusion Forcing: per-token noise levels, the x0 training loss, and scheduled DDIM sampling.

Level ``0`` is clean (``alpha_bar = 1``) and level ``K - 1`` almost pure noise (see
:class:`~uniphys_rl.behavior.config.DiffusionCfg`). At training every token gets its own level,
i.i.d. uniform in ``[0, K)``; the model predicts x0 and each token's squared error is weighted by
``min(SNR_k, gamma)``. At sampling a scheduling matrix (:mod:`.schedules`) says which level each
planned token is at before and after each model call; tokens step by DDIM (eta = 0) from their
own level to their own next level, history tokens stay clean. Classifier-free guidance batches
the conditional and the null call together; a loss-guidance hook may replace x0 before each step.

Levels against the reference implementation (Diffusion Forcing's code, where ``-1`` is clean and
``0 .. K-1`` are noisy): our level ``k`` has the ``alpha_bar`` of its level ``k - 1``, so our
``stabilization_level = n`` tells the model what its ``stabilization_level = n`` does (label
``n - 1`` there), and clean tokens are fed as ``sqrt(alpha_bar_n) x`` as there. Training here
also draws the clean level (probability ``1 / K``), so ``n = 0`` is in-distribution too.

Example:
    >>> import torch
    >>> from uniphys_rl.behavior import Diffusion, UniPhysModelCfg, UniPhysTransformer, schedules
    >>> cfg = UniPhysModelCfg(width=32, depth=1, heads=2, ffn=64, max_len=12, text_dim=8)
    >>> model, diffusion = UniPhysTransformer(cfg), Diffusion()
    >>> out = diffusion.loss(model, torch.randn(2, 12, 398), cond=torch.randn(2, 8))
    >>> out.loss.backward()
    >>> plan = diffusion.sample(model.eval(), schedules.pyramid(8, 5), 5,
    ...                         history=torch.randn(2, 4, 398), cond=torch.randn(2, 8),
    ...                         guidance_scale=2.5, stabilization_level=3)
    >>> plan.shape
    torch.Size([2, 8, 398])
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .config import DiffusionCfg
from .schedules import to_diffusion_levels, validate_schedule

__all__ = ["Diffusion", "DiffusionLoss", "cosine_alphas_bar", "X0Guidance"]

X0Guidance = Callable[[Tensor, Tensor, Tensor], Tensor]
"""``hook(x0_hat (B, H, D), x_k (B, H, D), k (H,)) -> new x0_hat``: loss guidance. ``x0_hat`` is
differentiable with respect to ``x_k`` (the plan tokens being denoised, a leaf), so
``torch.autograd.grad(cost(x0_hat), x_k)`` gives the paper's gradient; ``k`` is the tokens'
true diffusion levels before this call."""


def cosine_alphas_bar(num_levels: int, s: float = 0.008) -> Tensor:
    """``alpha_bar(k) = f(k / K) / f(0)``, ``f(t) = cos^2((t + s) / (1 + s) pi / 2)``.

    Returns:
        ``(K,)`` float64, ``alpha_bar[0] = 1`` (clean), strictly decreasing, ``alpha_bar[K-1] > 0``.
    """
    t = torch.arange(num_levels, dtype=torch.float64) / num_levels
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    return f / f[0]


@dataclass
class DiffusionLoss:
    """One batch's loss.

    Attributes:
        loss: scalar to minimise: mean over valid tokens of ``weight_k * mse_token``.
        mse: scalar, unweighted mean squared x0 error over valid tokens and numbers.
        level_sum: ``(K,)`` sum of per-token (unweighted) mse per noise level, detached.
        level_count: ``(K,)`` valid tokens per noise level (sum these two across steps or
            processes before dividing).
    """

    loss: Tensor
    mse: Tensor
    level_sum: Tensor
    level_count: Tensor

    @property
    def per_level(self) -> Tensor:
        """``(K,)`` mean unweighted mse per level (NaN where no token had that level)."""
        return self.level_sum / self.level_count.where(self.level_count > 0, torch.nan)


def _cfg_of(model: nn.Module):
    """The ``cfg`` of a model, through DDP (``.module``) and ``torch.compile`` (``._orig_mod``)."""
    while not hasattr(model, "cfg"):
        inner = getattr(model, "module", None) or getattr(model, "_orig_mod", None)
        if inner is None:
            raise TypeError(f"{type(model).__name__} has no .cfg (a UniPhysTransformer expected)")
        model = inner
    return model.cfg


class Diffusion(nn.Module):
    """The noise process, its loss and its sampler (no parameters; ``.to(device)`` moves it).

    Args:
        cfg: levels, schedule, noise clip and loss weighting.
    """

    def __init__(self, cfg: DiffusionCfg | None = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else DiffusionCfg()
        ab = cosine_alphas_bar(self.cfg.num_levels, self.cfg.cosine_s)
        snr = ab / (1 - ab)  # inf at level 0
        if self.cfg.weighting == "min_snr":
            weights = snr.clamp(max=self.cfg.snr_gamma)
        else:
            weights = torch.ones_like(snr)
        self.register_buffer("alphas_bar", ab.float(), persistent=False)
        self.register_buffer("snr", snr.float(), persistent=False)
        self.register_buffer("loss_weights", weights.float(), persistent=False)

    @property
    def num_levels(self) -> int:
        """``K``."""
        return self.cfg.num_levels

    def _check_device(self, t: Tensor) -> None:
        if t.device != self.alphas_bar.device:
            raise ValueError(
                f"tensors are on {t.device} but the Diffusion is on {self.alphas_bar.device}: "
                "call diffusion.to(device)"
            )

    # ----------------------------------------------------------------------------- forward process

    def sample_noise(
        self,
        shape: tuple[int, ...],
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Standard normal noise clipped to ``+-cfg.noise_clip``."""
        noise = torch.randn(shape, device=device, dtype=dtype, generator=generator)
        if self.cfg.noise_clip is not None:
            noise = noise.clamp(-self.cfg.noise_clip, self.cfg.noise_clip)
        return noise

    def sample_levels(
        self,
        shape: tuple[int, ...],
        *,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Training levels: i.i.d. uniform in ``[0, K)``, LongTensor of ``shape``."""
        return torch.randint(0, self.num_levels, shape, device=device, generator=generator)

    def q_sample(self, x0: Tensor, k: Tensor, noise: Tensor) -> Tensor:
        """``x_k = sqrt(alpha_bar_k) x0 + sqrt(1 - alpha_bar_k) noise``, per token.

        Args:
            x0: ``(B, T, D)`` clean tokens.
            k: ``(B, T)`` or ``(T,)`` levels in ``[0, K)``.
            noise: ``(B, T, D)``, used as given (draw it with :meth:`sample_noise` to clip it).
        """
        ab = self.alphas_bar[k][..., None].to(x0.dtype)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    # ---------------------------------------------------------------------------------------- loss

    def loss(
        self,
        model: nn.Module,
        x0: Tensor,
        cond: Tensor | None = None,
        mask: Tensor | None = None,
        *,
        cond_mask: Tensor | None = None,
        k: Tensor | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> DiffusionLoss:
        """Diffusion Forcing loss of a batch of clean token windows.

        Args:
            model: an x0 predictor ``model(x_k, k, cond, cond_mask=...)`` (in training mode it
                drops the text for classifier-free guidance by itself).
            x0: ``(B, T, D)`` clean (normalised) tokens.
            cond: ``(B, [L,] text_dim)`` text embeddings or None (unconditional).
            mask: ``(B, T)`` bool, True for tokens that count (padding must be at the end of a
                window: attention is causal, so it never reaches the valid tokens).
            cond_mask: ``(B, L)`` validity of ``cond`` entries.
            k: ``(B, T)`` levels (default: uniform in ``[0, K)``).
            noise: ``(B, T, D)`` noise (default: :meth:`sample_noise`).
            generator: for the default ``k`` and ``noise``.

        Returns:
            The loss and its per-level breakdown.
        """
        self._check_device(x0)
        b, t, d = x0.shape
        if k is None:
            k = self.sample_levels((b, t), device=x0.device, generator=generator)
        if noise is None:
            noise = self.sample_noise(
                (b, t, d), device=x0.device, dtype=x0.dtype, generator=generator
            )
        pred = model(self.q_sample(x0, k, noise), k, cond, cond_mask=cond_mask)
        err = (pred.float() - x0.float()).square().mean(dim=-1)  # (B, T)
        valid = torch.ones_like(err) if mask is None else mask.to(err.dtype)
        denom = valid.sum().clamp_min(1.0)
        loss = (self.loss_weights[k] * err * valid).sum() / denom
        mse = (err * valid).sum() / denom
        flat_k = k.reshape(-1)
        zeros = torch.zeros(self.num_levels, device=x0.device, dtype=err.dtype)
        level_sum = zeros.index_add(0, flat_k, (err * valid).detach().reshape(-1))
        level_count = zeros.index_add(0, flat_k, valid.reshape(-1))
        return DiffusionLoss(loss, mse, level_sum, level_count)

    # ------------------------------------------------------------------------------------ sampling

    def ddim_step(self, x_k: Tensor, x0_hat: Tensor, k: Tensor, k_next: Tensor) -> Tensor:
        """Deterministic DDIM (eta = 0) from level ``k`` to ``k_next <= k``, per token.

        ``eps = (x_k - sqrt(ab_k) x0) / sqrt(1 - ab_k)``; ``x_next = sqrt(ab_next) x0 +
        sqrt(1 - ab_next) eps``. Tokens with ``k_next == k`` are returned unchanged (clean
        history and finished tokens, and tokens still waiting at pure noise).

        Args:
            x_k: ``(B, T, D)`` tokens at their levels.
            x0_hat: ``(B, T, D)`` predicted clean tokens.
            k: ``(B, T)`` or ``(T,)`` current levels.
            k_next: same shape, next levels.
        """
        ab = self.alphas_bar[k][..., None].to(x_k.dtype)
        ab_next = self.alphas_bar[k_next][..., None].to(x_k.dtype)
        eps = (x_k - ab.sqrt() * x0_hat) / (1 - ab).sqrt().clamp_min(1e-8)
        x_next = ab_next.sqrt() * x0_hat + (1 - ab_next).sqrt() * eps
        return torch.where((k_next == k)[..., None], x_k, x_next)

    def predict_x0(
        self,
        model: nn.Module,
        x: Tensor,
        k: Tensor,
        cond: Tensor | None = None,
        *,
        cond_mask: Tensor | None = None,
        guidance_scale: float = 1.0,
    ) -> Tensor:
        """x0 with classifier-free guidance ``M(null) + lambda (M(c) - M(null))``.

        With ``cond=None`` the null embedding is used (one call); with ``guidance_scale == 1``
        the conditional model alone (one call); otherwise one call on the doubled batch.
        """
        if cond is None or guidance_scale == 1.0:
            return model(x, k, cond, cond_mask=cond_mask)
        b = x.shape[0]
        drop = torch.arange(2 * b, device=x.device) >= b
        k2 = k if k.dim() == 1 else torch.cat((k, k))
        mask2 = None if cond_mask is None else torch.cat((cond_mask, cond_mask))
        out = model(torch.cat((x, x)), k2, torch.cat((cond, cond)), cond_mask=mask2, drop_cond=drop)
        with_c, null = out.chunk(2)
        return null + guidance_scale * (with_c - null)

    def sample(
        self,
        model: nn.Module,
        schedule: Tensor,
        steps: int,
        *,
        history: Tensor | None = None,
        cond: Tensor | None = None,
        cond_mask: Tensor | None = None,
        guidance_scale: float = 1.0,
        stabilization_level: int = 0,
        scale_stabilized: bool = True,
        x0_guidance: X0Guidance | None = None,
        x_init: Tensor | None = None,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
        truncate: bool = True,
    ) -> Tensor:
        """Denoise ``H`` planned tokens after a clean history, one schedule row per model call.

        Args:
            model: the x0 predictor, in eval mode.
            schedule: ``(rows, H)`` sampling levels in ``[0, S]`` (:mod:`.schedules`), mapped to
                diffusion levels by DDIM's evenly spaced subset. Row 0 is where the plan starts
                (from noise); the last row must be all 0.
            steps: ``S``, the schedule's number of sampling levels (``K - 1``: every level).
            history: ``(B, h, D)`` clean tokens before the plan (``h + H <= max_len``), or None.
            cond: ``(B, [L,] text_dim)`` text embeddings, or None (unconditional).
            cond_mask: ``(B, L)`` validity of ``cond`` entries.
            guidance_scale: classifier-free guidance ``lambda_c`` (1: conditional only).
            stabilization_level: diffusion level ``n`` in ``[0, K)`` the model is *told* for clean
                tokens (history and finished plan tokens), with no noise added to them.
            scale_stabilized: feed those tokens as ``sqrt(alpha_bar_n) x`` (the mean of
                ``x_n``, as the reference implementation does) rather than ``x``; they are
                returned unchanged either way.
            x0_guidance: loss-guidance hook (:data:`X0Guidance`), called at every model call.
            x_init: ``(B, H, D)`` starting plan tokens (default: clipped noise).
            batch_size: ``B`` when neither ``history``, ``cond`` nor ``x_init`` gives it.
            generator: for the default ``x_init``.
            truncate: run the model only up to the last token that changes in the row (exact,
                since attention is causal); ignored with ``x0_guidance``, whose cost sees the
                whole plan.

        Returns:
            ``(B, H, D)`` clean plan tokens.
        """
        mcfg = _cfg_of(model)
        sched = schedule.detach().cpu()
        validate_schedule(sched, steps)
        if not 0 <= stabilization_level < self.num_levels:
            raise ValueError(
                f"stabilization_level must be in [0, {self.num_levels}), got {stabilization_level}"
            )
        levels_cpu = to_diffusion_levels(sched, steps, self.num_levels)
        device = self.alphas_bar.device
        levels = levels_cpu.to(device)
        horizon = sched.shape[1]
        h = 0 if history is None else history.shape[1]
        if h + horizon > mcfg.max_len:
            raise ValueError(
                f"history {h} + horizon {horizon} tokens exceed the model's max_len {mcfg.max_len}"
            )
        for given in (history, cond, x_init):
            if given is not None:
                self._check_device(given)
                batch_size = given.shape[0]
                break
        if batch_size is None:
            raise ValueError("give batch_size when there is no history, cond or x_init")
        x = x_init
        if x is None:
            x = self.sample_noise(
                (batch_size, horizon, mcfg.token_dim), device=device, generator=generator
            )
        n = stabilization_level
        hist_label = torch.full((h,), n, dtype=torch.long, device=device)
        scale = self.alphas_bar[n].sqrt() if n > 0 and scale_stabilized else None
        hist_in = history if history is None or scale is None else history * scale.to(history.dtype)

        for m in range(sched.shape[0] - 1):
            changed = (levels_cpu[m] != levels_cpu[m + 1]).nonzero()
            if changed.numel() == 0:
                continue
            end = horizon
            if truncate and x0_guidance is None:
                end = int(changed.max()) + 1
            k_cur, k_next = levels[m, :end], levels[m + 1, :end]
            label = torch.cat((hist_label, torch.where(k_cur == 0, n, k_cur)))
            plan = x[:, :end]
            with torch.set_grad_enabled(x0_guidance is not None):
                if x0_guidance is not None:
                    plan = plan.detach().requires_grad_(True)
                plan_in = plan
                if scale is not None:
                    plan_in = torch.where((k_cur == 0)[:, None], plan * scale.to(plan.dtype), plan)
                window = plan_in if hist_in is None else torch.cat((hist_in, plan_in), dim=1)
                x0 = self.predict_x0(
                    model, window, label, cond, cond_mask=cond_mask, guidance_scale=guidance_scale
                )[:, h:]
                if x0_guidance is not None:
                    x0 = x0_guidance(x0, plan, k_cur)
            new = self.ddim_step(plan.detach(), x0.detach().to(x.dtype), k_cur, k_next)
            x = new if end == horizon else torch.cat((new, x[:, end:]), dim=1)
        return x
