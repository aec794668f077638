"""Tasks: observations, rewards, terminations and metrics as pure tensor functions, and the
small task classes that compose them for :class:`~uniphys_rl.envs.HumanoidEnv`."""

from .base import SimState, Task
from .goal import GoalCfg, GoalTask
from .observations import PROPRIO_DIM, goal_dim, proprioception, tracking_goal
from .obstacle import ObstacleCfg, ObstacleTask
from .rewards import TrackingRewardCfg
from .tracking import TrackingCfg, TrackingTask
from .velocity import VelocityCfg, VelocityTask

__all__ = [
    "SimState",
    "Task",
    "PROPRIO_DIM",
    "goal_dim",
    "proprioception",
    "tracking_goal",
    "TrackingRewardCfg",
    "TrackingCfg",
    "TrackingTask",
    "GoalCfg",
    "GoalTask",
    "VelocityCfg",
    "VelocityTask",
    "ObstacleCfg",
    "ObstacleTask",
]
