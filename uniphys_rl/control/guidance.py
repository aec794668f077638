"""Loss guidance of the sampler: the gradient of a task cost on the predicted world states.

At every model call the sampler hands the (classifier-free guided) x0 prediction of the plan to
the hook of :meth:`LossGuidance.hook`, which de-normalises it, places its states in the world
(the history's window frame), scores them with a :class:`~uniphys_rl.control.costs.PlanCost`
summed over the horizon, and returns ``x0 - lambda_l * grad_{x_k} G`` (``docs/DESIGN.md`` §6).
The named modes (:data:`~uniphys_rl.control.config.GUIDANCE_MODES`):

* ``plain``: ``G(x0)`` of the prediction itself.
* ``mc`` (the paper, Monte-Carlo guidance after Song et al. 2023): ``G`` averaged over ``N`` draws
  ``x0 + r_k eps``, ``r_k = sqrt(1 - alpha_bar_k)`` per token level (``r = 0`` for clean tokens):
  one model call, ``N`` cost evaluations, a smoother gradient.
* ``best_of_n`` (the reference implementation): the actor samples ``N`` plans per env, each guided
  ``plain`` by its own gradient, and executes the cheapest (:meth:`LossGuidance.select_best`).

Example:
    >>> import torch
    >>> from uniphys_rl.behavior import Diffusion
    >>> from uniphys_rl.behavior_state import Normalizer, WindowFrame
    >>> from uniphys_rl.control.config import GuidanceCfg
    >>> from uniphys_rl.control.costs import GoalCost
    >>> g = LossGuidance(GoalCost(), GuidanceCfg("mc", 15.0, 5), Normalizer.fit(torch.randn(99, 398)),
    ...                  Diffusion())
    >>> hook = g.hook(WindowFrame.identity((2,)), [torch.tensor([[3.0, 0.0, 0.9]] * 2)])
    >>> x_k = torch.randn(2, 8, 398, requires_grad=True)
    >>> hook(2 * x_k, x_k, torch.full((8,), 20)).shape
    torch.Size([2, 8, 398])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..behavior.diffusion import Diffusion
from ..behavior_state import Normalizer, WindowFrame
from .config import GuidanceCfg
from .costs import PlanCost, plan_world
from .sampler import GuideFn

__all__ = ["LossGuidance", "repeat_frame"]


def repeat_frame(frame: WindowFrame, n: int) -> WindowFrame:
    """A frame of batch ``(B,)`` tiled ``n`` times: batch ``(n B,)``, sample-major."""
    return WindowFrame(frame.origin_w.repeat(n, 1), frame.yaw_w.repeat(n))


class LossGuidance:
    """A task cost turned into the sampler's guidance hook.

    Args:
        cost: the task cost (reads ``cost.in_keys`` from the TensorDict).
        cfg: mode, strength ``lambda_l`` and samples ``N``.
        normalizer: the token normaliser (``D = z_dim + 366``).
        diffusion: for the Monte-Carlo radius ``sqrt(1 - alpha_bar_k)``.
        z_dim: latent numbers at the start of each token.
    """

    def __init__(
        self,
        cost: PlanCost,
        cfg: GuidanceCfg,
        normalizer: Normalizer,
        diffusion: Diffusion,
        z_dim: int = 32,
    ) -> None:
        if not cfg.active:
            raise ValueError(f"guidance {cfg} is off (mode 'none' or scale 0): pass no guidance")
        self.cost = cost
        self.cfg = cfg
        self.normalizer = normalizer
        self.diffusion = diffusion
        self.z_dim = z_dim

    @property
    def plans_per_env(self) -> int:
        """Plans the actor samples per env: ``N`` for ``best_of_n``, else 1."""
        return self.cfg.samples if self.cfg.mode == "best_of_n" else 1

    def plan_cost(self, x: Tensor, frame: WindowFrame, inputs: Sequence[Tensor]) -> Tensor:
        """``(B,)`` cost of normalised plans ``x (B, H, D)`` summed over the horizon."""
        states = self.normalizer.denormalize(x)[..., self.z_dim :]
        return self.cost(plan_world(states, frame), inputs).sum(-1)

    def hook(
        self,
        frame: WindowFrame,
        inputs: Sequence[Tensor],
        generator: torch.Generator | None = None,
    ) -> GuideFn:
        """The guidance hook of one plan (:data:`~uniphys_rl.control.sampler.GuideFn`).

        Args:
            frame: the plan's window frame, batch ``(B,)``.
            inputs: the cost's task inputs ``(B, ...)`` in ``cost.in_keys`` order.
            generator: for the Monte-Carlo draws.
        """
        mc = self.cfg.mode == "mc"
        n, scale = self.cfg.samples, self.cfg.scale
        if mc and n > 1:
            frame_n = repeat_frame(frame, n)
            inputs_n = [t.repeat(n, *[1] * (t.dim() - 1)) for t in inputs]

        def guide(x0: Tensor, x_k: Tensor, k: Tensor) -> Tensor:
            if mc:
                r = (1 - self.diffusion.alphas_bar[k]).clamp_min(0).sqrt().to(x0.dtype)
                eps = torch.randn(
                    (n, *x0.shape), device=x0.device, dtype=x0.dtype, generator=generator
                )
                draws = x0[None] + r[None, None, :, None] * eps  # (N, B, H, D)
                if n > 1:
                    g = self.plan_cost(draws.flatten(0, 1), frame_n, inputs_n)
                    g = g.view(n, -1).mean(0)
                else:
                    g = self.plan_cost(draws[0], frame, inputs)
            else:
                g = self.plan_cost(x0, frame, inputs)
            (grad,) = torch.autograd.grad(g.sum(), x_k)
            out = x0.detach().clone()
            out[:, out.shape[1] - grad.shape[1] :] -= scale * grad
            return out

        return guide

    @torch.no_grad()
    def select_best(
        self, plans: Tensor, frame: WindowFrame, inputs: Sequence[Tensor]
    ) -> tuple[Tensor, Tensor]:
        """The cheapest of ``N`` plans per env.

        Args:
            plans: ``(N B, H, D)`` sample-major (plan ``i`` of env ``b`` at ``i B + b``).
            frame, inputs: for batch ``(N B,)``, sample-major as well.

        Returns:
            ``(B, H, D)`` plans and their ``(B,)`` costs.
        """
        n = self.plans_per_env
        cost = self.plan_cost(plans, frame, inputs).view(n, -1)  # (N, B)
        best = cost.argmin(0)
        b = cost.shape[1]
        pick = best * b + torch.arange(b, device=plans.device)
        return plans[pick], cost[best, torch.arange(b, device=plans.device)]
