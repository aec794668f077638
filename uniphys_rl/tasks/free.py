"""A task without a goal: the character moves freely until it falls (prior rollouts, robustness).

Observations: ``"proprio" (N, 358)`` only. Reward: 0. Terminated: a fall, i.e. a non-foot body
origin lower than ``fall_height_m`` or a non-foot body touching the floor (``docs/DESIGN.md``
section 7). Never truncated by the task (the env's ``episode_length`` bounds an episode).
Initial state: a random frame of a random clip of ``motion_lib`` (positions and velocities, a
random heading, the root above the world origin), or the rest pose when there is no library.

Metrics: ``"fallen"`` (bool), ``"time_s"`` (s since the reset), ``"root_height_m"``.

Example:
    >>> from uniphys_rl.envs import EnvCfg, HumanoidEnv
    >>> from uniphys_rl.tasks.free import FreeTask
    >>> env = HumanoidEnv(FreeTask(), EnvCfg(num_envs=2))
    >>> env.rollout(3)["next", "proprio"].shape
    torch.Size([2, 3, 358])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..character.skeleton import NUM_BODIES, default_skeleton
from ..kinematics import skeleton_tensors
from ..motion.library import MotionLib
from ..sim.backends import rest_state
from .base import SimState, Task
from .observations import PROPRIO_DIM, proprioception

__all__ = ["FreeCfg", "FreeTask", "fallen"]


@dataclass(frozen=True)
class FreeCfg:
    """Free-task settings.

    Attributes:
        fall_height_m: a non-foot body origin below this is a fall.
        random_heading: rotate each initial state by a uniform yaw.
        rest_height_m: pelvis height of the rest pose (used without a motion library).
    """

    fall_height_m: float = 0.15
    random_heading: bool = True
    rest_height_m: float = 0.94


def fallen(
    body_pos: torch.Tensor,
    floor_contact: torch.Tensor,
    non_foot_ids: torch.Tensor,
    height_m: float = 0.15,
) -> torch.Tensor:
    """``(N,)`` bool: a non-foot body is below ``height_m`` (``body_pos (N, B, 3)``, world) or
    touches the floor (``floor_contact (N, B)``)."""
    low = (body_pos[:, non_foot_ids, 2] < height_m).any(-1)
    return low | floor_contact[:, non_foot_ids].any(-1)


class FreeTask(Task):
    """No goal, no reward; the episode ends at a fall."""

    def __init__(self, motion_lib: MotionLib | None = None, cfg: FreeCfg = FreeCfg()):
        self.lib = motion_lib
        self.cfg = cfg

    def bind(self, num_envs, device, control_dt):
        super().bind(num_envs, device, control_dt)
        if self.lib is not None and self.lib.device != device:
            self.lib = self.lib.to(device)
        skel = self.lib.skeleton if self.lib is not None else default_skeleton()
        foot = set(skeleton_tensors(skel, torch.zeros(1, device=device)).foot_ids)
        self.non_foot_ids = torch.tensor(
            [i for i in range(NUM_BODIES) if i not in foot], device=device
        )

    def observation_shapes(self):
        return {"proprio": (PROPRIO_DIM,)}

    def reward_term_names(self):
        return []

    def metric_shapes(self):
        return {
            "fallen": ((), torch.bool),
            "time_s": ((), torch.float32),
            "root_height_m": ((), torch.float32),
        }

    def reset(self, mask, generator):
        n, dev = self.num_envs, self.device
        if self.lib is None:
            qpos, qvel = rest_state(n, self.cfg.rest_height_m, dev)
            yaw = self._yaw(generator)
            qpos[:, 3] = torch.cos(yaw / 2)
            qpos[:, 6] = torch.sin(yaw / 2)
            return qpos, qvel
        ids = self.lib.sample_motions(n, generator=generator)
        t0 = self.lib.sample_times(ids, generator=generator)
        st = self.lib.get_state(ids, t0, heading=self._yaw(generator))
        qpos = st["qpos"].clone()
        qpos[:, :2] = 0.0
        return qpos, st["qvel"]

    def _yaw(self, generator) -> torch.Tensor:
        if not self.cfg.random_heading:
            return torch.zeros(self.num_envs, device=self.device)
        u = torch.rand(self.num_envs, device=self.device, generator=generator)
        return (u * 2 - 1) * math.pi

    def observe(self, state: SimState):
        return {
            "proprio": proprioception(
                state.body_pos, state.body_rot, state.body_lin_vel, state.body_ang_vel
            )
        }

    def reward(self, state: SimState):
        return torch.zeros(self.num_envs, device=self.device), {}

    def terminated(self, state: SimState):
        return self._fallen(state)

    def _fallen(self, state: SimState) -> torch.Tensor:
        """``(N,)`` bool: a fall (:func:`fallen`); what the derived tasks' endings build on."""
        return fallen(
            state.body_pos, state.floor_contact, self.non_foot_ids, self.cfg.fall_height_m
        )

    def metrics(self, state: SimState):
        return {
            "fallen": self.terminated(state),
            "time_s": state.step.float() * self.control_dt,
            "root_height_m": state.body_pos[:, 0, 2],
        }
