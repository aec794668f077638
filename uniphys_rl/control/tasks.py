"""The controller's five tasks: their settings, env task, guidance cost, logged metrics, markers.

===============  ==========================  ===============  ====================================
task             env task                    cost             text (default)
===============  ==========================  ===============  ====================================
unconditional    :class:`FreeTask`           none             none (robustness rollouts)
text             :class:`FreeTask`           none             a prompt schedule (``walk:0,...``)
goal             :class:`GoalTask`           :class:`GoalCost`     style prompt (``"walk"``)
velocity         :class:`VelocityTask`       :class:`VelocityCost` none
obstacle         :class:`ObstacleTask`       :class:`ObstacleCost` none
===============  ==========================  ===============  ====================================

Each task has a section config (controller settings from :func:`task_preset`, episode length,
prompt, the task's and the cost's configs) that YAML recipes override key by key.

Example:
    >>> spec = build_control_task("goal", GoalSection())
    >>> type(spec.task).__name__, type(spec.cost).__name__, spec.has_success
    ('GoalTask', 'GoalCost', True)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from ..motion.library import MotionLib
from ..tasks.base import Task
from ..tasks.free import FreeTask
from ..tasks.goal import GoalCfg, GoalTask
from ..tasks.obstacle import ObstacleCfg, ObstacleTask
from ..tasks.velocity import VelocityCfg, VelocityTask
from .config import TASKS, ControllerCfg, task_preset
from .costs import (
    GoalCost,
    GoalCostCfg,
    ObstacleCost,
    ObstacleCostCfg,
    PlanCost,
    VelocityCost,
    VelocityCostCfg,
)
from .prompts import PromptSchedule
from .rollout import EpisodeMetrics

__all__ = [
    "UnconditionalSection",
    "TextSection",
    "GoalSection",
    "VelocitySection",
    "ObstacleSection",
    "ControlTask",
    "build_control_task",
]


def _check_steps(steps: int) -> None:
    if steps < 1:
        raise ValueError(f"episode_steps must be >= 1, got {steps}")


def _check_prompt(prompt: str) -> None:
    """A style prompt: empty (none) or a real text."""
    if prompt and not prompt.strip():
        raise ValueError(f"empty prompt {prompt!r} (give a text such as 'walk', or none)")


def _preset(name: str):
    return field(default_factory=lambda: task_preset(name))


@dataclass(frozen=True)
class UnconditionalSection:
    """Unconditional rollouts until a fall or ``episode_steps`` (robustness: 3000 steps)."""

    controller: ControllerCfg = _preset("unconditional")
    episode_steps: int = 3000

    def __post_init__(self) -> None:
        _check_steps(self.episode_steps)


@dataclass(frozen=True)
class TextSection:
    """Text-driven control. ``prompts``: ``"prompt:start_step,..."`` from each env's reset."""

    controller: ControllerCfg = _preset("text")
    episode_steps: int = 600
    prompts: str = "walk forward:0"

    def __post_init__(self) -> None:
        _check_steps(self.episode_steps)
        PromptSchedule.parse(self.prompts)  # an empty or malformed schedule fails here


@dataclass(frozen=True)
class GoalSection:
    """Goal reaching. ``goal``: a fixed goal ``(x, y[, z])`` for every episode (empty: random);
    ``prompt``: the style (empty: none)."""

    controller: ControllerCfg = _preset("goal")
    episode_steps: int = 300
    prompt: str = "walk"
    goal: tuple[float, ...] = ()
    task: GoalCfg = field(default_factory=GoalCfg)
    cost: GoalCostCfg = field(default_factory=GoalCostCfg)

    def __post_init__(self) -> None:
        _check_steps(self.episode_steps)
        _check_prompt(self.prompt)
        if len(self.goal) not in (0, 2, 3):
            raise ValueError(
                f"a goal is (x, y) or (x, y, z) in metres (world), got {len(self.goal)} numbers: "
                f"{list(self.goal)}"
            )


@dataclass(frozen=True)
class VelocitySection:
    """Velocity control (the paper: 20 targets of 500 steps, 10000 steps per episode)."""

    controller: ControllerCfg = _preset("velocity")
    episode_steps: int = 10000
    prompt: str = ""
    task: VelocityCfg = field(default_factory=VelocityCfg)
    cost: VelocityCostCfg = field(default_factory=VelocityCostCfg)

    def __post_init__(self) -> None:
        _check_steps(self.episode_steps)
        _check_prompt(self.prompt)


@dataclass(frozen=True)
class ObstacleSection:
    """Dynamic obstacle avoidance."""

    controller: ControllerCfg = _preset("obstacle")
    episode_steps: int = 600
    prompt: str = ""
    task: ObstacleCfg = field(default_factory=ObstacleCfg)
    cost: ObstacleCostCfg = field(default_factory=ObstacleCostCfg)

    def __post_init__(self) -> None:
        _check_steps(self.episode_steps)
        _check_prompt(self.prompt)


Section = UnconditionalSection | TextSection | GoalSection | VelocitySection | ObstacleSection


@dataclass
class ControlTask:
    """One task ready to run.

    Attributes:
        name: the task name.
        task: the env task.
        cost: the guidance cost (None: no guidance).
        controller: the controller settings.
        episode_steps: the env's episode length.
        prompts: the prompt schedule text (empty: unconditional).
        metrics: what to log per episode.
        has_success: the task defines success (``("metrics", "success")``).
        markers: ``f(td) -> (k, 3)`` points to draw for env ``video_env`` (or None).
        marker_radius_m: their size in the video.
    """

    name: str
    task: Task
    cost: PlanCost | None
    controller: ControllerCfg
    episode_steps: int
    prompts: str
    metrics: EpisodeMetrics
    has_success: bool
    markers: Callable[[TensorDictBase], torch.Tensor] | None = None
    marker_radius_m: float = 0.1


def _velocity_markers(env_id: int) -> Callable[[TensorDictBase], torch.Tensor]:
    """Four points along the target velocity ahead of the pelvis (0.25 to 1 s of travel)."""

    def points(td: TensorDictBase) -> torch.Tensor:
        root = td.get(("sim", "body_pos"))[env_id, 0]
        v = td.get("target_vel_w")[env_id]
        t = torch.arange(1, 5, device=v.device, dtype=v.dtype)[:, None] * 0.25
        return root[None] + t * v[None]

    return points


def build_control_task(
    name: str, section: Section, motion_lib: MotionLib | None = None, video_env: int = 0
) -> ControlTask:
    """The task ``name`` (one of :data:`~uniphys_rl.control.config.TASKS`) from its section.

    Args:
        name: the task.
        section: its settings (the matching section class).
        motion_lib: initial states (random frames of its clips); None: the rest pose.
        video_env: the env whose markers a video draws.

    Raises:
        ValueError: an unknown task name, or a section of another task.
    """
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
    want = {
        "unconditional": UnconditionalSection,
        "text": TextSection,
        "goal": GoalSection,
        "velocity": VelocitySection,
        "obstacle": ObstacleSection,
    }[name]
    if not isinstance(section, want):
        raise ValueError(f"task {name!r} takes a {want.__name__}, got {type(section).__name__}")
    c, steps = section.controller, section.episode_steps
    e = video_env
    if name == "unconditional":
        return ControlTask(
            name, FreeTask(motion_lib), None, c, steps, "", EpisodeMetrics(("fallen",)), False
        )
    if name == "text":
        return ControlTask(
            name, FreeTask(motion_lib), None, c, steps, section.prompts,
            EpisodeMetrics(("fallen",)), False,
        )  # fmt: skip
    if name == "goal":
        task = GoalTask(section.task, motion_lib)
        return ControlTask(
            name, task, GoalCost(section.cost), c, steps, section.prompt,
            EpisodeMetrics(("success", "fallen", "goal_dist_m")), True,
            markers=lambda td: td.get("goal_pos_w")[e][None], marker_radius_m=0.12,
        )  # fmt: skip
    if name == "velocity":
        err = (("velocity_error_mps", "measuring"), ("speed_error_mps", "measuring"))
        return ControlTask(
            name, VelocityTask(section.task, motion_lib), VelocityCost(section.cost), c, steps,
            section.prompt, EpisodeMetrics(("fallen",), err), False,
            markers=_velocity_markers(e), marker_radius_m=0.04,
        )  # fmt: skip
    task = ObstacleTask(section.task, motion_lib)
    return ControlTask(
        name, task, ObstacleCost(section.cost), c, steps, section.prompt,
        EpisodeMetrics(("success", "fallen", "collided", "obstacle_dist_m")), True,
        markers=lambda td: td.get("obstacle_pos_w")[e][None],
        marker_radius_m=section.task.radius_m,
    )  # fmt: skip
