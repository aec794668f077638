"""What a task adds to the humanoid env: initial states, observations, reward, done, metrics.

A :class:`Task` sees the simulation only through a :class:`SimState` (world-frame tensors of all
envs) and returns tensors; the env (:class:`~uniphys_rl.envs.HumanoidEnv`) owns the physics
backend, the TensorDict plumbing and the specs built from :meth:`Task.observation_shapes` and
:meth:`Task.metric_shapes`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch

__all__ = ["SimState", "Task"]


@dataclass
class SimState:
    """World-frame state of all envs after a reset or a step (views; read-only).

    Attributes:
        qpos: ``(N, 76)``; qvel: ``(N, 75)`` (MuJoCo layout).
        body_pos, body_rot, body_lin_vel, body_ang_vel: ``(N, 24, 3|4)`` at body origins.
        actuator_force: ``(N, 69)`` N·m; floor_contact: ``(N, 24)`` bool.
        step: ``(N,)`` control steps since each env's reset.
    """

    qpos: torch.Tensor
    qvel: torch.Tensor
    body_pos: torch.Tensor
    body_rot: torch.Tensor
    body_lin_vel: torch.Tensor
    body_ang_vel: torch.Tensor
    actuator_force: torch.Tensor
    floor_contact: torch.Tensor
    step: torch.Tensor

    @property
    def dof_vel(self) -> torch.Tensor:
        return self.qvel[:, 6:]


class Task(abc.ABC):
    """The task of a :class:`~uniphys_rl.envs.HumanoidEnv` (one instance per env batch)."""

    def bind(self, num_envs: int, device: torch.device, control_dt: float) -> None:
        """Called once by the env before anything else."""
        self.num_envs = num_envs
        self.device = device
        self.control_dt = control_dt

    def compile(self, **kwargs) -> None:
        """Run the task's pure tensor functions through ``torch.compile`` from now on
        (``EnvCfg.compile_task``); ``kwargs`` go to ``torch.compile``. Default: nothing to
        compile, the task runs eagerly."""
        return None

    @abc.abstractmethod
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-env shapes of the float32 observation keys this task writes."""

    @abc.abstractmethod
    def reward_term_names(self) -> list[str]:
        """Names of the terms :meth:`reward` returns."""

    def metric_shapes(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Per-env shapes and dtypes of the metric keys (written under ``"metrics"``)."""
        return {}

    @abc.abstractmethod
    def reset(
        self, mask: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """New episodes for envs where ``mask (N,)`` is true: full-batch ``qpos (N, 76)``, ``qvel (N, 75)``.

        Only the masked rows are used.
        """

    def after_step(self) -> None:
        """Advance the task's clock by one control step (before observing); default: no clock."""
        return None

    @abc.abstractmethod
    def observe(self, state: SimState) -> dict[str, torch.Tensor]:
        """Observations ``{key: (N, ...)}`` for the current state."""

    @abc.abstractmethod
    def reward(self, state: SimState) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``reward (N,)`` and its terms ``{name: (N,)}``."""

    @abc.abstractmethod
    def terminated(self, state: SimState) -> torch.Tensor:
        """``(N,)`` bool: the episode failed (fall, tracking lost)."""

    def truncated(self, state: SimState) -> torch.Tensor:
        """``(N,)`` bool: the task ran out (e.g. the reference clip ended)."""
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def metrics(self, state: SimState) -> dict[str, torch.Tensor]:
        """``{name: (N, ...)}`` of :meth:`metric_shapes`."""
        return {}

    def reference_qpos(self) -> torch.Tensor | None:
        """``(N, 76)`` reference pose to draw as a ghost, if the task has one."""
        return None
