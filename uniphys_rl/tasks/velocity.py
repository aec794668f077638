"""Velocity control: move at a target horizontal velocity that changes every 500 steps.

Each env draws its own target at every reset and every ``change_every_steps`` steps: a uniform
direction and a uniform speed in ``speed_mps`` (0-2 m/s). The error is measured after a
transition of ``transition_steps`` (120 steps, 4 s) into each segment, on the pelvis velocity
averaged over the last ``window_steps`` (30 steps, 1 s: one gait cycle, so the pelvis's sway
within a stride is not counted as error)::

    v_bar_t = (p_xy(t) - p_xy(t - W)) / (W dt)
    velocity_error_mps = |v_bar_t - v*|          (vector error, m/s)
    speed_error_mps    = | |v_bar_t| - |v*| |

A fall ends the episode; otherwise it runs until the env's ``episode_length`` (the paper: 20
changes, 10000 steps). Observations: ``"proprio" (N, 358)``, ``"target_vel_w" (N, 3)`` (world,
z = 0). Metrics: ``"fallen"``, ``"target_speed_mps"``, ``"speed_mps"`` (of ``v_bar``),
``"velocity_error_mps"``, ``"speed_error_mps"``, ``"measuring"`` (bool: the step counts for the
error), ``"segment"`` (long), ``"time_s"``, ``"root_height_m"``.

Example:
    >>> from uniphys_rl.envs import EnvCfg, HumanoidEnv
    >>> env = HumanoidEnv(VelocityTask(), EnvCfg(num_envs=2))
    >>> env.reset()["target_vel_w"].shape
    torch.Size([2, 3])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..motion.library import MotionLib
from .base import SimState
from .free import FreeCfg, FreeTask

__all__ = ["VelocityCfg", "VelocityTask", "windowed_velocity"]


@dataclass(frozen=True)
class VelocityCfg:
    """Velocity-control settings.

    Attributes:
        speed_mps: ``(min, max)`` target speed.
        change_every_steps: a new target every this many steps (and at a reset).
        transition_steps: steps into a segment before the error counts.
        window_steps: steps of the averaged velocity ``v_bar``.
        free: fall detection and initial states.
    """

    speed_mps: tuple[float, float] = (0.0, 2.0)
    change_every_steps: int = 500
    transition_steps: int = 120
    window_steps: int = 30
    free: FreeCfg = field(default_factory=FreeCfg)

    def __post_init__(self) -> None:
        lo, hi = self.speed_mps
        if not 0 <= lo <= hi:
            raise ValueError(f"speed_mps must be 0 <= min <= max, got {self.speed_mps}")
        if self.change_every_steps < 1 or self.window_steps < 1:
            raise ValueError("change_every_steps and window_steps must be >= 1")
        if not 0 <= self.transition_steps < self.change_every_steps:
            raise ValueError(
                f"transition_steps must be in [0, change_every_steps = "
                f"{self.change_every_steps}), got {self.transition_steps}"
            )


def windowed_velocity(pos_hist: torch.Tensor, dt: float) -> torch.Tensor:
    """``(N, 2)`` mean horizontal velocity over a ring of root positions ``(W + 1, N, 2)``
    (oldest first)."""
    return (pos_hist[-1] - pos_hist[0]) / ((pos_hist.shape[0] - 1) * dt)


class VelocityTask(FreeTask):
    """Track a per-env target velocity that changes every ``change_every_steps``.

    Args:
        cfg: speeds, timing, error window.
        motion_lib: initial states (random frames), as the free task; None: the rest pose.
    """

    def __init__(self, cfg: VelocityCfg = VelocityCfg(), motion_lib: MotionLib | None = None):
        super().__init__(motion_lib, cfg.free)
        self.vel_cfg = cfg

    def bind(self, num_envs, device, control_dt):
        super().bind(num_envs, device, control_dt)
        w = self.vel_cfg.window_steps
        self.target = torch.zeros(num_envs, 3, device=device)
        self.pos_hist = torch.zeros(w + 1, num_envs, 2, device=device)
        self.vel = torch.zeros(num_envs, 2, device=device)
        self._rng = torch.Generator(device=device)
        self._rng.manual_seed(0)

    def _draw(self, generator) -> torch.Tensor:
        n, dev = self.num_envs, self.device
        u = torch.rand(n, 2, device=dev, generator=generator)
        lo, hi = self.vel_cfg.speed_mps
        speed = lo + (hi - lo) * u[:, 0]
        phi = (2 * u[:, 1] - 1) * math.pi
        zero = torch.zeros_like(speed)
        return torch.stack((speed * torch.cos(phi), speed * torch.sin(phi), zero), dim=-1)

    def set_targets(self, targets: torch.Tensor) -> None:
        """Set every env's target now: ``(N, 2 | 3)`` or one ``(2 | 3)`` for all (world, m/s);
        it holds until the next change."""
        t = torch.as_tensor(targets, dtype=torch.float32, device=self.device)
        n = self.num_envs
        if t.dim() == 1 and t.shape[0] in (2, 3):
            t = t.expand(n, -1)
        if t.dim() != 2 or t.shape[0] != n or t.shape[1] not in (2, 3):
            raise ValueError(
                f"targets must be (num_envs={n}, 2 | 3) velocities (or one (2 | 3) for all), "
                f"got shape {tuple(t.shape)}"
            )
        self.target = torch.cat((t[:, :2], torch.zeros(n, 1, device=self.device)), dim=-1)

    def reset(self, mask, generator):
        qpos, qvel = super().reset(mask, generator)
        self.target = torch.where(mask[:, None], self._draw(generator), self.target)
        root = qpos[:, :2].expand_as(self.pos_hist)
        self.pos_hist = torch.where(mask[None, :, None], root, self.pos_hist)
        self.vel = torch.where(mask[:, None], torch.zeros_like(self.vel), self.vel)
        return qpos, qvel

    # ------------------------------------------------------------------ terms
    def observation_shapes(self):
        return {**super().observation_shapes(), "target_vel_w": (3,)}

    def metric_shapes(self):
        f = torch.float32
        return {
            **super().metric_shapes(),
            "target_speed_mps": ((), f),
            "speed_mps": ((), f),
            "velocity_error_mps": ((), f),
            "speed_error_mps": ((), f),
            "measuring": ((), torch.bool),
            "segment": ((), torch.long),
        }

    def observe(self, state: SimState):
        return {**super().observe(state), "target_vel_w": self.target}

    def terminated(self, state: SimState):
        """A fall; also advances the velocity window and the targets (called once a step)."""
        c = self.vel_cfg
        self.pos_hist = torch.cat((self.pos_hist[1:], state.body_pos[None, :, 0, :2]), 0)
        self.vel = windowed_velocity(self.pos_hist, self.control_dt)
        self._measured_target = self.target  # the target this step was taken under
        change = (state.step % c.change_every_steps == 0) & (state.step > 0)
        self.target = torch.where(change[:, None], self._draw(self._rng), self.target)
        return self._fallen(state)

    def metrics(self, state: SimState):
        c = self.vel_cfg
        target = self._measured_target[:, :2]
        in_seg = (state.step - 1) % c.change_every_steps  # the step just taken, in its segment
        measuring = (in_seg >= c.transition_steps) & (state.step >= c.window_steps)
        return {
            "fallen": self._fallen(state),
            "time_s": state.step.float() * self.control_dt,
            "root_height_m": state.body_pos[:, 0, 2],
            "target_speed_mps": target.norm(dim=-1),
            "speed_mps": self.vel.norm(dim=-1),
            "velocity_error_mps": (self.vel - target).norm(dim=-1),
            "speed_error_mps": (self.vel.norm(dim=-1) - target.norm(dim=-1)).abs(),
            "measuring": measuring,
            "segment": (state.step - 1) // c.change_every_steps,
        }

    def set_seed(self, seed: int) -> None:
        """Seed the draws of the mid-episode target changes."""
        self._rng.manual_seed(seed)
