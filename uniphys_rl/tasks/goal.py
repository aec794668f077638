"""Goal reaching: bring the pelvis to a point (``docs/DESIGN.md`` section 7).

Each env gets its own goal at every reset: at a uniform distance in ``distance_m`` (near 1-2 m,
far 2-6 m) in a uniform direction around the start, at ``height_m`` (0.9 m, as CLoSD). Success:
the pelvis within ``success_radius_m`` (0.3 m, 3-D distance) for ``success_steps`` consecutive
steps; the episode then ends (``terminated``, with ``"success"``); a fall ends it too (as
:class:`~uniphys_rl.tasks.free.FreeTask`). Initial states as the free task's.

Observations: ``"proprio" (N, 358)``, ``"goal_pos_w" (N, 3)`` (world). Metrics: ``"fallen"``,
``"success"`` (bool), ``"goal_dist_m"`` (pelvis to goal, 3-D), ``"goal_dist_xy_m"``,
``"time_s"``, ``"root_height_m"``.

Example:
    >>> from uniphys_rl.envs import EnvCfg, HumanoidEnv
    >>> from uniphys_rl.tasks.goal import GoalCfg, GoalTask
    >>> env = HumanoidEnv(GoalTask(GoalCfg.far()), EnvCfg(num_envs=2))
    >>> env.reset()["goal_pos_w"].shape
    torch.Size([2, 3])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from ..motion.library import MotionLib
from .base import SimState
from .free import FreeCfg, FreeTask

__all__ = ["GoalCfg", "GoalTask", "goal_reached"]


@dataclass(frozen=True)
class GoalCfg:
    """Goal-reaching settings.

    Attributes:
        distance_m: ``(min, max)`` distance of a new goal from the start (horizontal).
        height_m: goal height (pelvis).
        success_radius_m: the pelvis counts as at the goal within this 3-D distance.
        success_steps: consecutive steps at the goal for success.
        free: fall detection and initial states.
    """

    distance_m: tuple[float, float] = (1.0, 2.0)
    height_m: float = 0.9
    success_radius_m: float = 0.3
    success_steps: int = 5
    free: FreeCfg = field(default_factory=FreeCfg)

    def __post_init__(self) -> None:
        lo, hi = self.distance_m
        if not 0 <= lo <= hi:
            raise ValueError(f"goal distance_m must be 0 <= min <= max, got {self.distance_m}")
        if self.success_steps < 1:
            raise ValueError(f"success_steps must be >= 1, got {self.success_steps}")

    @classmethod
    def near(cls, **kw) -> GoalCfg:
        """Goals 1-2 m away (the paper's near setting)."""
        return replace(cls(), distance_m=(1.0, 2.0), **kw)

    @classmethod
    def far(cls, **kw) -> GoalCfg:
        """Goals 2-6 m away (the paper's far setting)."""
        return replace(cls(), distance_m=(2.0, 6.0), **kw)


def goal_reached(
    root_pos: torch.Tensor, goal_w: torch.Tensor, count: torch.Tensor, radius_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance ``(N,)`` of the pelvis ``(N, 3)`` to the goal ``(N, 3)`` and the updated count of
    consecutive steps within ``radius_m`` (``count (N,)`` long)."""
    dist = (root_pos - goal_w).norm(dim=-1)
    return dist, torch.where(dist < radius_m, count + 1, torch.zeros_like(count))


class GoalTask(FreeTask):
    """Reach a pelvis goal per env; success ends the episode.

    Args:
        cfg: goal distances, height, success rule.
        motion_lib: initial states (random frames), as the free task; None: the rest pose.
    """

    def __init__(self, cfg: GoalCfg = GoalCfg(), motion_lib: MotionLib | None = None):
        super().__init__(motion_lib, cfg.free)
        self.goal_cfg = cfg
        self._fixed: torch.Tensor | None = None

    def bind(self, num_envs, device, control_dt):
        super().bind(num_envs, device, control_dt)
        self.goal_w = torch.zeros(num_envs, 3, device=device)
        self.goal_w[:, 2] = self.goal_cfg.height_m
        self.count = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.success = torch.zeros(num_envs, dtype=torch.bool, device=device)
        self.dist = torch.zeros(num_envs, device=device)

    # ------------------------------------------------------------------ goals
    def _as_goals(self, goals: torch.Tensor) -> torch.Tensor:
        goals = torch.as_tensor(goals, dtype=torch.float32, device=self.device)
        n = self.num_envs
        if goals.dim() == 1 and goals.shape[0] in (2, 3):
            goals = goals.expand(n, -1)
        if goals.dim() != 2 or goals.shape[0] != n or goals.shape[1] not in (2, 3):
            raise ValueError(
                f"goals must be (num_envs={n}, 2 | 3) world positions (or one (2 | 3) goal for "
                f"all envs), got shape {tuple(goals.shape)}"
            )
        if goals.shape[1] == 2:
            z = torch.full((n, 1), self.goal_cfg.height_m, device=self.device)
            goals = torch.cat((goals, z), dim=-1)
        return goals.clone()

    def set_goals(self, goals: torch.Tensor | None) -> None:
        """Fix the goals ``(N, 2 | 3)`` (or one ``(2 | 3)`` for all; world, m; z defaults to
        ``height_m``) for the current and every later episode; ``None``: random again."""
        if goals is None:
            self._fixed = None
            return
        self._fixed = self._as_goals(goals)
        self.goal_w = self._fixed.clone()
        self.count = torch.zeros_like(self.count)

    def reset(self, mask, generator):
        qpos, qvel = super().reset(mask, generator)
        n, dev, c = self.num_envs, self.device, self.goal_cfg
        if self._fixed is not None:
            new = self._fixed
        else:
            u = torch.rand(n, 2, device=dev, generator=generator)
            lo, hi = c.distance_m
            d = lo + (hi - lo) * u[:, 0]
            phi = (2 * u[:, 1] - 1) * math.pi
            new = torch.stack(
                (
                    qpos[:, 0] + d * torch.cos(phi),
                    qpos[:, 1] + d * torch.sin(phi),
                    torch.full_like(d, c.height_m),
                ),
                dim=-1,
            )
        self.goal_w = torch.where(mask[:, None], new, self.goal_w)
        self.count = torch.where(mask, torch.zeros_like(self.count), self.count)
        self.success = self.success & ~mask
        self.dist = torch.where(mask, (qpos[:, :3] - self.goal_w).norm(dim=-1), self.dist)
        return qpos, qvel

    # ------------------------------------------------------------------ terms
    def observation_shapes(self):
        return {**super().observation_shapes(), "goal_pos_w": (3,)}

    def metric_shapes(self):
        f = torch.float32
        return {
            **super().metric_shapes(),
            "success": ((), torch.bool),
            "goal_dist_m": ((), f),
            "goal_dist_xy_m": ((), f),
        }

    def observe(self, state: SimState):
        return {**super().observe(state), "goal_pos_w": self.goal_w}

    def terminated(self, state: SimState):
        """Fall or success; also advances the success counter (the env calls it once a step)."""
        self.dist, self.count = goal_reached(
            state.body_pos[:, 0], self.goal_w, self.count, self.goal_cfg.success_radius_m
        )
        self.success = self.count >= self.goal_cfg.success_steps
        return self._fallen(state) | self.success

    def metrics(self, state: SimState):
        return {
            "fallen": self._fallen(state),
            "time_s": state.step.float() * self.control_dt,
            "root_height_m": state.body_pos[:, 0, 2],
            "success": self.success,
            "goal_dist_m": self.dist,
            "goal_dist_xy_m": (state.body_pos[:, 0, :2] - self.goal_w[:, :2]).norm(dim=-1),
        }
