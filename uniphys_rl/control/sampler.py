"""Scheduled DDIM sampling of a plan, fast: KV cache across denoising steps, one CFG batch.

:class:`PlanSampler` does what :meth:`~uniphys_rl.behavior.Diffusion.sample` does (the plain
path, kept as the reference) with the same arguments and result, to float rounding, but runs the
transformer on fewer tokens:

* **KV cache.** Attention is causal, so the keys and values of a token depend only on the tokens
  up to it. The clean history (its inputs are the same at every model call of a plan: clean
  tokens told level ``n``) and every plan token that is already clean and preceded only by clean
  tokens (its input will not change again) are run once; later calls attend to their cached
  keys/values and run only the tokens after them. With the autoregressive schedule each call
  runs one token instead of up to ``h + H``.
* **Truncation.** Without loss guidance a call stops at the last token the row changes.
* **One CFG batch.** The conditional and the null predictions of classifier-free guidance come
  from one call on the doubled batch; the text memory is projected once per plan.

Loss guidance (:class:`GuideFn`) sees every planned token's x0 (those of cached tokens are kept
from the call that cached them: they cannot change), differentiable with respect to the tokens
still being denoised, as the plain path's hook does.

Example:
    >>> import torch
    >>> from uniphys_rl.behavior import Diffusion, UniPhysModelCfg, UniPhysTransformer, schedules
    >>> cfg = UniPhysModelCfg(width=32, depth=1, heads=2, ffn=64, max_len=12, text_dim=8)
    >>> model, diffusion = UniPhysTransformer(cfg).eval(), Diffusion()
    >>> sampler = PlanSampler(model, diffusion, steps=5, stabilization_level=3, guidance_scale=2.5)
    >>> plan = sampler.sample(schedules.autoregressive(8, 5), torch.randn(2, 4, 398),
    ...                       cond=torch.randn(2, 8))
    >>> plan.shape
    torch.Size([2, 8, 398])
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from torch import Tensor, nn

from ..behavior.diffusion import Diffusion, _cfg_of
from ..behavior.model import UniPhysTransformer, noise_level_embedding
from ..behavior.schedules import to_diffusion_levels, validate_schedule

__all__ = ["PlanSampler", "GuideFn"]

GuideFn = Callable[[Tensor, Tensor, Tensor], Tensor]
"""``guide(x0 (B, H, D), x_k (B, H', D), k (H,)) -> new x0 (B, H, D)``: loss guidance. ``x0`` is
differentiable with respect to ``x_k``, the leaf of the last ``H'`` plan tokens (the ones not yet
cached; ``H' = H`` on the plain path, where this is :data:`~uniphys_rl.behavior.X0Guidance`);
``k`` are all plan tokens' diffusion levels before this call."""

KV = list[tuple[Tensor, Tensor]]


def _plain_model(model: nn.Module) -> UniPhysTransformer | None:
    """The :class:`UniPhysTransformer` inside ``model`` (through DDP / compile), or None."""
    while not isinstance(model, UniPhysTransformer):
        inner = getattr(model, "module", None) or getattr(model, "_orig_mod", None)
        if inner is None:
            return None
        model = inner
    return model


class _DropCond(nn.Module):
    """``model`` with the text of samples ``drop (B,)`` replaced by the null embedding, also in
    the doubled batch of classifier-free guidance (for the plain path)."""

    def __init__(self, model: nn.Module, drop: Tensor) -> None:
        super().__init__()
        self.inner, self.drop, self.cfg = model, drop, _cfg_of(model)

    def forward(self, x, k, cond=None, *, cond_mask=None, drop_cond=None):
        drop = self.drop if x.shape[0] == self.drop.shape[0] else self.drop.repeat(2)
        drop = drop if drop_cond is None else drop | drop_cond
        return self.inner(x, k, cond, cond_mask=cond_mask, drop_cond=drop)


class PlanSampler:
    """Denoise ``H`` planned tokens after a clean history, one schedule row per model call.

    Args:
        model: the x0 predictor (a :class:`UniPhysTransformer`, in eval mode).
        diffusion: its noise process (on the model's device).
        steps: ``S``, the schedules' sampling levels.
        stabilization_level: diffusion level ``n`` the model is told for clean tokens.
        guidance_scale: classifier-free guidance ``lambda_c`` (1: conditional only).
        scale_stabilized: feed clean tokens as ``sqrt(alpha_bar_n) x`` (as
            :meth:`Diffusion.sample` and the reference implementation do).
        kv_cache: use the cache; ``False`` runs :meth:`Diffusion.sample` itself (the plain path).
        cuda_graph: on CUDA and without loss guidance, capture each (schedule, batch shape)'s
            whole plan once as a CUDA graph and replay it: one launch per plan instead of
            hundreds of kernels per model call (the batch-1 bottleneck). Needs ``kv_cache``.
    """

    def __init__(
        self,
        model: nn.Module,
        diffusion: Diffusion,
        *,
        steps: int = 5,
        stabilization_level: int = 0,
        guidance_scale: float = 1.0,
        scale_stabilized: bool = True,
        kv_cache: bool = True,
        cuda_graph: bool = False,
    ) -> None:
        if not 0 <= stabilization_level < diffusion.num_levels:
            raise ValueError(
                f"stabilization_level must be in [0, {diffusion.num_levels}), "
                f"got {stabilization_level}"
            )
        self.model = model
        self.diffusion = diffusion
        self.steps = steps
        self.n = stabilization_level
        self.guidance_scale = guidance_scale
        self.scale_stabilized = scale_stabilized
        self.net = _plain_model(model)
        self.kv_cache = kv_cache and self.net is not None
        self.cuda_graph = cuda_graph and self.kv_cache
        self.cfg = _cfg_of(model)
        self._level_cache: dict = {}
        self._graphs: dict = {}

    # ------------------------------------------------------------------------------ transformer
    def _embed(self, x: Tensor, label: Tensor, offset: int) -> Tensor:
        """Input MLP + positions of tokens ``x (B, T, D)`` at window positions ``offset ..``."""
        net = self.net
        b, t, _ = x.shape
        emb = noise_level_embedding(label, net.cfg.noise_emb_dim).to(x.dtype).expand(b, t, -1)
        h = net.in_mlp(torch.cat((x, emb), dim=-1)) + net.pos_emb[:, offset : offset + t]
        return net.in_drop(h)

    def _run(
        self, x: Tensor, label: Tensor, offset: int, memory: Tensor, past: KV | None
    ) -> tuple[Tensor, KV]:
        """x0 of tokens ``x (B, T, D)`` after ``offset`` cached ones, and every layer's keys/values."""
        h = self._embed(x, label, offset)
        kvs: KV = []
        for i, layer in enumerate(self.net.layers):
            h, kv = layer(h, memory, None, None if past is None else past[i])
            kvs.append(kv)
        return self.net.head(self.net.norm(h)), kvs

    def _memory(self, cond: Tensor | None, drop_cond: Tensor | None, b: int, cfg: bool) -> Tensor:
        """Cross-attention memory ``(B or 2B, L, W)``; with ``cfg`` the second half is null."""
        if cond is None:
            return self.net.text_memory(None, b)[0]
        if not cfg:
            return self.net.text_memory(cond, b, drop_cond=drop_cond)[0]
        keep = (
            torch.zeros(b, dtype=torch.bool, device=cond.device) if drop_cond is None else drop_cond
        )
        drop = torch.cat((keep, torch.ones_like(keep)))
        return self.net.text_memory(torch.cat((cond, cond)), 2 * b, drop_cond=drop)[0]

    # ---------------------------------------------------------------------------------- sampling
    def sample(
        self,
        schedule: Tensor,
        history: Tensor,
        *,
        cond: Tensor | None = None,
        drop_cond: Tensor | None = None,
        guide: GuideFn | None = None,
        x_init: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Sample a plan.

        Args:
            schedule: ``(rows, H)`` sampling levels in ``[0, S]`` (a CPU tensor: no host sync).
            history: ``(B, h, D)`` clean normalised tokens (``h >= 1``).
            cond: ``(B, text_dim)`` text embeddings, or None (unconditional: one null call).
            drop_cond: ``(B,)`` bool, samples whose text is replaced by the null embedding (a
                batch mixing envs with and without text); None: none.
            guide: loss guidance (:data:`GuideFn`), called at every model call.
            x_init: ``(B, H, D)`` starting plan (default: clipped noise from ``generator``).
            generator: for the default ``x_init``.

        Returns:
            ``(B, H, D)`` clean plan tokens.
        """
        if not self.kv_cache:
            model = self.model if drop_cond is None else _DropCond(self.model, drop_cond)
            return self.diffusion.sample(
                model, schedule, self.steps, history=history, cond=cond,
                guidance_scale=self.guidance_scale, stabilization_level=self.n,
                scale_stabilized=self.scale_stabilized, x0_guidance=guide, x_init=x_init,
                generator=generator,
            )  # fmt: skip
        sched = schedule.detach().cpu()
        validate_schedule(sched, self.steps)
        b, h, d = history.shape
        horizon = sched.shape[1]
        if h + horizon > self.cfg.max_len:
            raise ValueError(
                f"history {h} + horizon {horizon} tokens exceed the model's max_len "
                f"{self.cfg.max_len}"
            )
        if d != self.cfg.token_dim:
            raise ValueError(f"history tokens have {d} numbers, the model {self.cfg.token_dim}")
        if x_init is None:
            x_init = self.diffusion.sample_noise(
                (b, horizon, d), device=history.device, generator=generator
            )
        if self.cuda_graph and guide is None and history.is_cuda:
            return self._replay(sched, history, cond, drop_cond, x_init)
        return self._sample(sched, history, cond, drop_cond, guide, x_init)

    def _levels(self, sched: Tensor, device: torch.device) -> tuple[Tensor, Tensor, list[int]]:
        """Diffusion levels of a schedule on the CPU and on ``device``, and per row the number
        of leading plan tokens that are clean (their inputs are final): cached per schedule."""
        key = (tuple(sched.shape), tuple(sched.flatten().tolist()), str(device))
        if key not in self._level_cache:
            cpu = to_diffusion_levels(sched, self.steps, self.diffusion.num_levels)
            frozen = torch.cumprod((cpu == 0).long(), dim=1).sum(dim=1).tolist()
            self._level_cache[key] = (cpu, cpu.to(device), frozen)
        return self._level_cache[key]

    def _replay(self, sched, history, cond, drop_cond, x_init) -> Tensor:
        """The plan of :meth:`_sample` as one CUDA graph per (schedule, shapes): one launch."""
        key = (
            tuple(sched.flatten().tolist()), tuple(sched.shape), tuple(history.shape),
            None if cond is None else tuple(cond.shape), drop_cond is None, str(history.device),
        )  # fmt: skip
        entry = self._graphs.get(key)
        if entry is None:
            try:
                entry = self._capture(key, sched, history, cond, drop_cond, x_init)
            except RuntimeError as e:  # a kernel that cannot be captured here: stay eager
                warnings.warn(f"CUDA graph capture failed, sampling eagerly: {e}", stacklevel=3)
                self.cuda_graph = False
                return self._sample(sched, history, cond, drop_cond, None, x_init)
        graph, static, out = entry
        for name, value in (("history", history), ("cond", cond), ("drop_cond", drop_cond),
                            ("x_init", x_init)):  # fmt: skip
            if value is not None:
                static[name].copy_(value)
        graph.replay()
        return out.clone()

    def _capture(self, key, sched, history, cond, drop_cond, x_init):
        """Warm up and capture the plan of these shapes; the entry ``(graph, inputs, output)``."""
        dev = history.device
        self._levels(sched, dev)  # no host-to-device copy inside the capture
        static = {
            "history": history.clone(),
            "cond": None if cond is None else cond.clone(),
            "drop_cond": None if drop_cond is None else drop_cond.clone(),
            "x_init": x_init.clone(),
        }
        with torch.no_grad():
            side = torch.cuda.Stream(device=dev)
            side.wait_stream(torch.cuda.current_stream(dev))
            with torch.cuda.stream(side):
                for _ in range(2):  # warm-up: lazy inits and kernel choices before the capture
                    self._sample(sched, guide=None, **static)
            torch.cuda.current_stream(dev).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                out = self._sample(sched, guide=None, **static)
        self._graphs[key] = (graph, static, out)
        return self._graphs[key]

    def _sample(
        self,
        sched: Tensor,
        history: Tensor,
        cond: Tensor | None,
        drop_cond: Tensor | None,
        guide: GuideFn | None,
        x_init: Tensor,
    ) -> Tensor:
        """The cached sampling loop (arguments checked by :meth:`sample`)."""
        b, h, d = history.shape
        horizon = sched.shape[1]
        dev = history.device
        dif = self.diffusion
        levels_cpu, levels, frozen = self._levels(sched, dev)
        x = x_init
        n = self.n
        scale = dif.alphas_bar[n].sqrt().to(x.dtype) if n > 0 and self.scale_stabilized else None
        use_cfg = cond is not None and self.guidance_scale != 1.0
        memory = self._memory(cond, drop_cond, b, use_cfg)
        hist_in = history if scale is None else history * scale
        hist_label = torch.full((h,), n, dtype=torch.long, device=dev)
        x0_buf = torch.zeros_like(x) if guide is not None else None
        cache: KV | None = None
        cached = 0  # window tokens (history first) whose keys/values are in the cache

        for m in range(sched.shape[0] - 1):
            changed = (levels_cpu[m] != levels_cpu[m + 1]).nonzero()
            if changed.numel() == 0:
                continue
            end = horizon if guide is not None else int(changed.max()) + 1
            start = max(cached - h, 0)  # first plan token to run
            k_cur, k_next = levels[m, start:end], levels[m + 1, start:end]
            label = torch.where(k_cur == 0, n, k_cur)
            with torch.set_grad_enabled(guide is not None):
                part = x[:, start:end]
                if guide is not None:
                    part = part.detach().requires_grad_(True)
                inp = part
                if scale is not None:
                    inp = torch.where((k_cur == 0)[:, None], part * scale, part)
                if cache is None:
                    inp, label, offset = (
                        torch.cat((hist_in, inp), 1),
                        torch.cat((hist_label, label)),
                        0,
                    )
                else:
                    offset = cached
                if use_cfg:
                    inp = torch.cat((inp, inp))
                out, kvs = self._run(inp, label, offset, memory, cache)
                if use_cfg:
                    with_c, null = out.chunk(2)
                    out = null + self.guidance_scale * (with_c - null)
                x0 = out[:, out.shape[1] - (end - start) :]
                if guide is not None:
                    # cached tokens' x0 cannot change: kept from the call that cached them
                    x0_buf[:, start:end] = x0.detach()
                    full = torch.cat((x0_buf[:, :start], x0), dim=1)
                    x0 = guide(full, part, levels[m])[:, start:]
            keep = h + frozen[m]
            if keep > cached:
                cache = [(k[:, :, :keep].detach(), v[:, :, :keep].detach()) for k, v in kvs]
                cached = keep
            new = dif.ddim_step(part.detach(), x0.detach().to(x.dtype), k_cur, k_next)
            x = torch.cat((x[:, :start], new, x[:, end:]), dim=1)
        return x
