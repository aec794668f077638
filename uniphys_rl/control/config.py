"""Typed configs of the guided controller: receding horizon, sampling and loss guidance.

:class:`ControllerCfg` holds what the paper's Table (``docs/DESIGN.md`` section 6) varies per task:
history ``h``, horizon ``H``, executed actions ``T_a``, the scheduling matrix, DDIM steps ``S``,
the stabilisation level ``n``, classifier-free guidance ``lambda_c`` and the loss guidance
(:class:`GuidanceCfg`). :func:`task_preset` gives the paper's settings per task. Configs are frozen;
derive variants with :func:`dataclasses.replace`.

Example:
    >>> task_preset("goal").schedule, task_preset("goal").horizon, task_preset("text").schedule
    ('pyramid', 28, 'autoregressive')
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from ..behavior.schedules import SCHEDULES

__all__ = [
    "GuidanceCfg",
    "ControllerCfg",
    "GUIDANCE_MODES",
    "WARMUPS",
    "TASKS",
    "task_preset",
]

GUIDANCE_MODES = ("none", "plain", "mc", "best_of_n")
"""Loss guidance: ``none``; ``plain`` (``x0 <- x0 - lambda_l grad G(x0)``, one sample); ``mc``
(the paper: the gradient averaged over ``samples`` Monte-Carlo draws of x0); ``best_of_n`` (the
reference implementation: ``samples`` plans, each guided by its own gradient, the cheapest kept)."""

WARMUPS = ("prior", "mean")
"""What an env executes before its first plan and what pads a short history: ``prior`` (the
latent prior's mean ``mu_p(s)`` of the live proprioception), ``mean`` (the dataset's mean ``z``)."""

TASKS = ("unconditional", "text", "goal", "velocity", "obstacle")
"""Task names of :func:`task_preset` (and of ``recipes/play.py``)."""

_SCHEDULE_NAMES = SCHEDULES + ("gradual", "full", "ar")


@dataclass(frozen=True)
class GuidanceCfg:
    """Loss guidance on the predicted (de-normalised, world-placed) states.

    Attributes:
        mode: one of :data:`GUIDANCE_MODES`.
        scale: ``lambda_l`` (the reference: goal 15, velocity 10, obstacle 100).
        samples: ``N``: Monte-Carlo draws (``mc``) or plans (``best_of_n``); ignored otherwise.
    """

    mode: str = "none"
    scale: float = 0.0
    samples: int = 1

    def __post_init__(self) -> None:
        if self.mode not in GUIDANCE_MODES:
            raise ValueError(
                f"unknown guidance mode {self.mode!r}; known: {', '.join(GUIDANCE_MODES)}"
            )
        if self.samples < 1:
            raise ValueError(f"guidance samples must be >= 1, got {self.samples}")
        if self.scale < 0:
            raise ValueError(f"guidance scale must be >= 0, got {self.scale}")

    @property
    def active(self) -> bool:
        return self.mode != "none" and self.scale > 0


@dataclass(frozen=True)
class ControllerCfg:
    """The receding-horizon controller.

    Attributes:
        history: ``h`` executed tokens the model is conditioned on.
        horizon: ``H`` planned tokens (``h + H`` must fit the model's ``max_len``).
        execute: ``T_a`` planned actions executed before re-planning (``<= H``).
        schedule: scheduling matrix name (``autoregressive``, ``pyramid``/``gradual``,
            ``full_sequence``, ``trapezoid``).
        uncertainty: ``u`` of the pyramid / trapezoid schedules.
        sampling_steps: ``S`` DDIM levels (5 in the paper).
        stabilization_level: diffusion level ``n`` in ``[0, K)`` the model is told for clean
            tokens (0: off).
        guidance_scale: classifier-free guidance ``lambda_c`` (1: the conditional model alone;
            ignored without text).
        warmup: one of :data:`WARMUPS`.
        warmup_steps: calls before the first plan after :meth:`UniPhysActor.reset_clock` (so a
            batch reset together plans from a real history; ``h`` by default).
        kv_cache: run the clean history and finished tokens once per plan (keys/values cached
            across denoising steps) and only the tokens after them; equal to the plain path to
            float rounding.
        cuda_graph: on CUDA, replay each plan without loss guidance as one captured CUDA graph
            (needs ``kv_cache``; ignored on the CPU).
        guidance: loss guidance.
    """

    history: int = 4
    horizon: int = 8
    execute: int = 8
    schedule: str = "autoregressive"
    uncertainty: float = 1.0
    sampling_steps: int = 5
    stabilization_level: int = 3
    guidance_scale: float = 2.5
    warmup: str = "prior"
    warmup_steps: int = 4
    kv_cache: bool = True
    cuda_graph: bool = True
    guidance: GuidanceCfg = field(default_factory=GuidanceCfg)

    def __post_init__(self) -> None:
        if self.history < 1:
            raise ValueError(f"history h must be >= 1, got {self.history}")
        if self.horizon < 1:
            raise ValueError(f"horizon H must be >= 1, got {self.horizon}")
        if not 1 <= self.execute <= self.horizon:
            raise ValueError(f"execute T_a must be in [1, H = {self.horizon}], got {self.execute}")
        if self.schedule not in _SCHEDULE_NAMES:
            raise ValueError(
                f"unknown schedule {self.schedule!r}; known: {', '.join(_SCHEDULE_NAMES)}"
            )
        if self.sampling_steps < 1:
            raise ValueError(f"sampling_steps S must be >= 1, got {self.sampling_steps}")
        if self.stabilization_level < 0:
            raise ValueError(f"stabilization_level must be >= 0, got {self.stabilization_level}")
        if self.guidance_scale < 0:
            raise ValueError(f"guidance_scale must be >= 0, got {self.guidance_scale}")
        if self.warmup not in WARMUPS:
            raise ValueError(f"unknown warmup {self.warmup!r}; known: {', '.join(WARMUPS)}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")

    @property
    def window(self) -> int:
        """Tokens the model sees: ``h + H``."""
        return self.history + self.horizon


def task_preset(task: str) -> ControllerCfg:
    """The paper's controller settings for ``task`` (one of :data:`TASKS`).

    Text control: ``h = 4, H = 8, T_a = 8``, autoregressive, stabilisation 3, ``lambda_c = 2.5``.
    Goal, velocity and obstacle: ``H = 28``, gradual (pyramid, ``u = 1``), stabilisation 5 (higher
    for strong guidance, as the paper advises), Monte-Carlo guidance with ``N = 5`` at the
    reference strengths 15 / 10 / 100. Unconditional: the text settings without text.
    """
    text = ControllerCfg()
    guided = replace(text, horizon=28, schedule="pyramid", stabilization_level=5)
    presets = {
        "unconditional": text,
        "text": text,
        "goal": replace(guided, guidance=GuidanceCfg("mc", 15.0, 5)),
        "velocity": replace(guided, guidance=GuidanceCfg("mc", 10.0, 5)),
        "obstacle": replace(guided, guidance=GuidanceCfg("mc", 100.0, 5)),
    }
    if task not in presets:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
    return presets[task]
