"""Dynamic obstacle avoidance: a sphere spawned about 2 m away moves toward the character.

Each env gets its own obstacle at every reset: a sphere of ``radius_m`` resting on the floor
(centre at height ``radius_m``), ``spawn_distance_m`` from the pelvis in a uniform direction,
moving at a uniform speed in ``speed_mps`` toward the pelvis (with ``pursue`` its heading is
re-aimed at the pelvis every step, else it keeps its first direction). It is kinematic: the
physics does not see it. Outcomes, each ending the episode:

* collision: a body origin closer than ``radius_m + body_radius_m`` to the centre (3-D);
* success: the pelvis ``success_distance_m`` (3 m) away from the centre (horizontal), with no
  collision and no fall (the paper's rule);
* a fall (as :class:`~uniphys_rl.tasks.free.FreeTask`).

Observations: ``"proprio" (N, 358)``, ``"obstacle_pos_w" (N, 3)``, ``"obstacle_vel_w" (N, 3)``
(world), ``"obstacle_radius_m" (N,)``. Metrics: ``"fallen"``, ``"collided"``, ``"success"``,
``"obstacle_dist_m"`` (pelvis to centre, horizontal), ``"time_s"``, ``"root_height_m"``.

Example:
    >>> from uniphys_rl.envs import EnvCfg, HumanoidEnv
    >>> env = HumanoidEnv(ObstacleTask(), EnvCfg(num_envs=2))
    >>> env.reset()["obstacle_pos_w"].shape
    torch.Size([2, 3])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..motion.library import MotionLib
from .base import SimState
from .free import FreeCfg, FreeTask

__all__ = ["ObstacleCfg", "ObstacleTask", "sphere_collision"]


@dataclass(frozen=True)
class ObstacleCfg:
    """Obstacle settings.

    Attributes:
        spawn_distance_m: ``(min, max)`` horizontal distance of a new obstacle from the pelvis.
        radius_m: sphere radius.
        speed_mps: ``(min, max)`` obstacle speed.
        pursue: re-aim the obstacle at the pelvis every step.
        success_distance_m: pelvis-to-centre distance (horizontal) of a success.
        body_radius_m: clearance of a body origin from the sphere surface below which it is a
            collision (about a limb's radius).
        free: fall detection and initial states.
    """

    spawn_distance_m: tuple[float, float] = (1.8, 2.2)
    radius_m: float = 0.4
    speed_mps: tuple[float, float] = (0.5, 0.8)
    pursue: bool = True
    success_distance_m: float = 3.0
    body_radius_m: float = 0.08
    free: FreeCfg = field(default_factory=FreeCfg)

    def __post_init__(self) -> None:
        for name in ("spawn_distance_m", "speed_mps"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be 0 <= min <= max, got {(lo, hi)}")
        if self.radius_m <= 0:
            raise ValueError(f"radius_m must be > 0, got {self.radius_m}")


def sphere_collision(
    body_pos: torch.Tensor, centre: torch.Tensor, radius_m: torch.Tensor | float, clearance_m: float
) -> torch.Tensor:
    """``(N,)`` bool: a body origin ``(N, B, 3)`` within ``radius + clearance`` of ``centre (N, 3)``."""
    d = (body_pos - centre[:, None]).norm(dim=-1).amin(-1)
    return d < torch.as_tensor(radius_m, device=body_pos.device) + clearance_m


class ObstacleTask(FreeTask):
    """Evade a per-env sphere that moves toward the character.

    Args:
        cfg: spawn, size, speed, success and collision rules.
        motion_lib: initial states (random frames), as the free task; None: the rest pose.
    """

    def __init__(self, cfg: ObstacleCfg = ObstacleCfg(), motion_lib: MotionLib | None = None):
        super().__init__(motion_lib, cfg.free)
        self.obs_cfg = cfg

    def bind(self, num_envs, device, control_dt):
        super().bind(num_envs, device, control_dt)
        n = num_envs
        self.pos = torch.zeros(n, 3, device=device)
        self.vel = torch.zeros(n, 3, device=device)
        self.speed = torch.zeros(n, device=device)
        self.radius = torch.full((n,), self.obs_cfg.radius_m, device=device)
        self.collided = torch.zeros(n, dtype=torch.bool, device=device)
        self.success = torch.zeros(n, dtype=torch.bool, device=device)
        self.dist = torch.zeros(n, device=device)

    def _aim(self, root_xy: torch.Tensor, pos: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """Velocity ``(N, 3)`` of ``speed`` from ``pos`` toward ``root_xy`` (horizontal)."""
        d = root_xy - pos[:, :2]
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        return torch.cat((d * speed[:, None], torch.zeros_like(speed)[:, None]), dim=-1)

    def set_obstacles(self, pos_w: torch.Tensor, speed_mps: torch.Tensor | float) -> None:
        """Place every env's obstacle now: centres ``(N, 2 | 3)`` (z defaults to the radius),
        speeds ``(N,)`` or one for all; they move toward the pelvis from the next step."""
        p = torch.as_tensor(pos_w, dtype=torch.float32, device=self.device)
        n = self.num_envs
        if p.dim() != 2 or p.shape[0] != n or p.shape[1] not in (2, 3):
            raise ValueError(
                f"obstacle positions must be (num_envs={n}, 2 | 3), got shape {tuple(p.shape)}"
            )
        if p.shape[1] == 2:
            p = torch.cat((p, self.radius[:, None]), dim=-1)
        s = torch.as_tensor(speed_mps, dtype=torch.float32, device=self.device).expand(n)
        self.pos, self.speed = p.clone(), s.clone()
        self.vel = torch.zeros_like(self.vel)  # aimed at the next update

    def reset(self, mask, generator):
        qpos, qvel = super().reset(mask, generator)
        n, dev, c = self.num_envs, self.device, self.obs_cfg
        u = torch.rand(n, 3, device=dev, generator=generator)
        lo, hi = c.spawn_distance_m
        d = lo + (hi - lo) * u[:, 0]
        phi = (2 * u[:, 1] - 1) * math.pi
        slo, shi = c.speed_mps
        speed = slo + (shi - slo) * u[:, 2]
        root_xy = qpos[:, :2]
        pos = torch.stack(
            (root_xy[:, 0] + d * torch.cos(phi), root_xy[:, 1] + d * torch.sin(phi), self.radius),
            dim=-1,
        )
        self.pos = torch.where(mask[:, None], pos, self.pos)
        self.speed = torch.where(mask, speed, self.speed)
        self.vel = torch.where(mask[:, None], self._aim(root_xy, pos, speed), self.vel)
        self.collided = self.collided & ~mask
        self.success = self.success & ~mask
        self.dist = torch.where(mask, d, self.dist)
        return qpos, qvel

    # ------------------------------------------------------------------ terms
    def observation_shapes(self):
        return {
            **super().observation_shapes(),
            "obstacle_pos_w": (3,),
            "obstacle_vel_w": (3,),
            "obstacle_radius_m": (),
        }

    def metric_shapes(self):
        return {
            **super().metric_shapes(),
            "collided": ((), torch.bool),
            "success": ((), torch.bool),
            "obstacle_dist_m": ((), torch.float32),
        }

    def observe(self, state: SimState):
        return {
            **super().observe(state),
            "obstacle_pos_w": self.pos,
            "obstacle_vel_w": self.vel,
            "obstacle_radius_m": self.radius,
        }

    def terminated(self, state: SimState):
        """Fall, collision or success; also moves the obstacle (the env calls it once a step)."""
        c = self.obs_cfg
        root_xy = state.body_pos[:, 0, :2]
        aim = self._aim(root_xy, self.pos, self.speed)
        self.vel = torch.where(self.vel.abs().sum(-1, keepdim=True) > 0, self.vel, aim)
        self.pos = self.pos + self.vel * self.control_dt
        if c.pursue:
            self.vel = self._aim(root_xy, self.pos, self.speed)
        self.collided = sphere_collision(state.body_pos, self.pos, self.radius, c.body_radius_m)
        self.dist = (root_xy - self.pos[:, :2]).norm(dim=-1)
        down = self._fallen(state)
        self.success = (self.dist >= c.success_distance_m) & ~self.collided & ~down
        return down | self.collided | self.success

    def metrics(self, state: SimState):
        return {
            "fallen": self._fallen(state),
            "time_s": state.step.float() * self.control_dt,
            "root_height_m": state.body_pos[:, 0, 2],
            "collided": self.collided,
            "success": self.success,
            "obstacle_dist_m": self.dist,
        }
