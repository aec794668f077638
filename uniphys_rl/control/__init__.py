"""The guided controller (stage 7): one behaviour model plans and acts, driven by text, goals,
velocities and moving obstacles, with no per-task fine-tuning.

* :mod:`.config`: :class:`ControllerCfg` (h, H, T_a, schedule, stabilisation, CFG) and
  :class:`GuidanceCfg` (loss guidance: ``plain``, ``mc`` (the paper), ``best_of_n`` (the
  reference)); :func:`task_preset` gives the paper's settings per task.
* :mod:`.sampler`: :class:`PlanSampler`, scheduled DDIM with a KV cache across denoising steps.
* :mod:`.guidance`, :mod:`.costs`: the task costs on world-placed predicted states and the hook.
* :mod:`.actor`: :class:`UniPhysActor`, the TensorDict module (state in the TensorDict).
* :mod:`.prompts`: :class:`PromptSchedule`, :class:`PromptScheduler` (text in the TensorDict).
* :mod:`.env`: :func:`make_controller_env` (latent actions, init tracker, state primer).
* :mod:`.tasks`, :mod:`.rollout`, :mod:`.metrics`, :mod:`.play`, :mod:`.evaluation`: the five
  tasks, episode runs, floating / jerk, :func:`run_play` and the paper's evaluation.

Example:
    >>> from uniphys_rl.control import PlayCfg, run_play
    >>> res = run_play(PlayCfg(task="goal", video="runs/play/goal.mp4"))   # doctest: +SKIP
"""

from .actor import STATE_ROOT, UniPhysActor
from .config import GUIDANCE_MODES, TASKS, ControllerCfg, GuidanceCfg, task_preset
from .costs import (
    GoalCost,
    GoalCostCfg,
    ObstacleCost,
    ObstacleCostCfg,
    PlanCost,
    PlanWorld,
    VelocityCost,
    VelocityCostCfg,
    goal_cost,
    obstacle_cost,
    plan_world,
    velocity_cost,
)
from .env import make_controller_env
from .evaluation import ControllerEvalCfg, evaluate_controller, format_tables
from .guidance import LossGuidance
from .metrics import MotionQuality, floating_mm
from .play import Models, PlayCfg, build_play, load_models, run_play
from .prompts import PromptSchedule, PromptScheduler
from .rollout import EpisodeMetrics, FrameRecorder, RolloutResult, run_episodes
from .sampler import PlanSampler
from .tasks import build_control_task

__all__ = [
    "STATE_ROOT",
    "UniPhysActor",
    "GUIDANCE_MODES",
    "TASKS",
    "ControllerCfg",
    "GuidanceCfg",
    "task_preset",
    "PlanCost",
    "PlanWorld",
    "plan_world",
    "goal_cost",
    "velocity_cost",
    "obstacle_cost",
    "GoalCost",
    "GoalCostCfg",
    "VelocityCost",
    "VelocityCostCfg",
    "ObstacleCost",
    "ObstacleCostCfg",
    "LossGuidance",
    "PlanSampler",
    "PromptSchedule",
    "PromptScheduler",
    "make_controller_env",
    "MotionQuality",
    "floating_mm",
    "EpisodeMetrics",
    "FrameRecorder",
    "RolloutResult",
    "run_episodes",
    "build_control_task",
    "PlayCfg",
    "Models",
    "load_models",
    "build_play",
    "run_play",
    "ControllerEvalCfg",
    "evaluate_controller",
    "format_tables",
]
