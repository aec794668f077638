"""The physics-backend interface: a batch of humanoids advanced one control step at a time.

A backend owns ``num_envs`` copies of the MuJoCo model of :func:`~uniphys_rl.character.build_model`
and exposes their state as torch tensors of shape ``(num_envs, ...)``, float32, on the backend's
``device``, whatever precision the engine computes in. MuJoCo names are kept for MuJoCo things
(``qpos``, ``qvel``, ``xpos``, ``xquat``, ``actuator_force``).

Timing convention: one :meth:`PhysicsBackend.step` is ``substeps`` physics steps at the PD
targets last given to :meth:`PhysicsBackend.set_targets`. Every state read after ``reset*`` or
``step`` is consistent with the current ``qpos`` / ``qvel`` (positions, velocities and contacts
are recomputed for the new state), except ``actuator_force``, which is the force applied during
the last physics substep (zero right after a reset).

State reads are read-only. The ``warp`` backend returns live views of the simulation state
(zero copy: they change with the next ``step``, and writing into them writes into the
simulation); the ``mujoco`` backend returns float32 copies made once per step. Clone what must
outlive a step; write state only through ``reset`` / ``reset_mask`` / ``set_targets``.

A reset zeroes the PD targets (``ctrl``) of the envs it touches; call ``set_targets`` before the
next ``step``. An env whose state became non-finite or overflowed (``nonfinite()``) keeps being
reported until it is reset; it never affects the other envs.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import mujoco
import torch

from ...character import NUM_DOFS, HumanoidCfg, Skeleton, build_model, default_skeleton

__all__ = ["PhysicsBackend", "rest_state", "body_vel_from_cvel", "MAX_QVEL"]

#: |qvel| above this (rad/s or m/s) counts as a diverged simulation.
MAX_QVEL = 1.0e4


def rest_state(
    num_envs: int, height: float = 0.94, device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rest pose at rest: ``qpos (num_envs, 76)`` and ``qvel (num_envs, 75)``, float32.

    The pelvis origin is ``height`` metres above the floor (the feet touch it at about 0.937),
    the root unrotated and every hinge at zero.
    """
    qpos = torch.zeros(num_envs, 7 + NUM_DOFS, device=device)
    qpos[:, 2] = height
    qpos[:, 3] = 1.0
    return qpos, torch.zeros(num_envs, 6 + NUM_DOFS, device=device)


def body_vel_from_cvel(
    cvel: torch.Tensor, xpos: torch.Tensor, root_com: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame velocities at the body origins from MuJoCo's ``cvel``.

    Args:
        cvel: ``(..., B, 6)`` MuJoCo ``cvel`` (angular, linear), world-oriented, the linear part
            being the velocity of the point at the subtree centre of mass of the body's root.
        xpos: ``(..., B, 3)`` body origins.
        root_com: ``(..., B, 3)`` ``subtree_com`` of each body's root (``body_rootid``).

    Returns:
        ``lin_vel_w (..., B, 3)`` (m/s) and ``ang_vel_w (..., B, 3)`` (rad/s), as
        ``mj_objectVelocity(..., flg_local=0)`` gives them.
    """
    ang = cvel[..., :3]
    lin = cvel[..., 3:] + torch.linalg.cross(ang, xpos - root_com, dim=-1)
    return lin, ang


class PhysicsBackend(abc.ABC):
    """A batch of ``num_envs`` simulated humanoids behind one small interface.

    Args:
        num_envs: batch size.
        cfg: how the character is simulated (rates, solver, gains).
        device: torch device of every tensor going in or out.
        skeleton: the body (default: the built-in neutral body).

    Example:
        >>> import torch
        >>> from uniphys_rl.sim import make_backend, rest_state
        >>> sim = make_backend("mujoco", num_envs=2, num_threads=1)
        >>> sim.reset(*rest_state(2))
        >>> sim.set_targets(torch.zeros(2, sim.nu))
        >>> sim.step()
        >>> sim.xpos.shape
        torch.Size([2, 24, 3])
    """

    name: ClassVar[str] = ""

    def __init__(
        self,
        num_envs: int,
        cfg: HumanoidCfg | None = None,
        device: torch.device | str = "cpu",
        skeleton: Skeleton | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg = cfg or HumanoidCfg()
        self.skeleton = skeleton or default_skeleton()
        self.mj_model: mujoco.MjModel = build_model(self.cfg, self.skeleton)
        self._num_envs = int(num_envs)
        self._device = torch.device(device)
        m = self.mj_model
        self._num_bodies = m.nbody - 1
        self._floor_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        if self._floor_geom < 0:
            raise ValueError("the model has no geom named 'floor'")
        # per body (world body excluded): index of its root body, again without the world body
        self._root_index = torch.as_tensor(m.body_rootid[1:] - 1, dtype=torch.long)
        self._substeps = self.cfg.substeps

    # ------------------------------------------------------------------ sizes and rates
    @property
    def num_envs(self) -> int:
        return self._num_envs

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def nq(self) -> int:
        return self.mj_model.nq

    @property
    def nv(self) -> int:
        return self.mj_model.nv

    @property
    def nu(self) -> int:
        return self.mj_model.nu

    @property
    def num_bodies(self) -> int:
        """Bodies of the character (the world body excluded): 24."""
        return self._num_bodies

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return self._substeps

    @property
    def physics_dt(self) -> float:
        return float(self.mj_model.opt.timestep)

    @property
    def control_dt(self) -> float:
        """Seconds per :meth:`step`."""
        return self._substeps * self.physics_dt

    # ------------------------------------------------------------------ commands
    def reset(self, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Reset every env to ``qpos (num_envs, 76)``, ``qvel (num_envs, 75)``."""
        self.reset_mask(torch.ones(self.num_envs, dtype=torch.bool, device=qpos.device), qpos, qvel)

    @abc.abstractmethod
    def reset_mask(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Reset the envs where ``mask (num_envs,)`` is true to rows of ``qpos`` / ``qvel``.

        Rows of ``qpos (num_envs, 76)`` / ``qvel (num_envs, 75)`` of the other envs are ignored.
        Time, solver warm start and PD targets of the reset envs are cleared.
        """

    @abc.abstractmethod
    def set_targets(self, q_target: torch.Tensor) -> None:
        """PD position targets ``(num_envs, 69)`` (rad), held until the next call."""

    @abc.abstractmethod
    def step(self) -> None:
        """Advance every env by one control step (``substeps`` physics steps)."""

    # ------------------------------------------------------------------ state
    @property
    @abc.abstractmethod
    def qpos(self) -> torch.Tensor:
        """``(num_envs, 76)``: root position, root quaternion (wxyz), 69 hinge angles."""

    @property
    @abc.abstractmethod
    def qvel(self) -> torch.Tensor:
        """``(num_envs, 75)``: root linear velocity (world), root angular velocity (root frame),
        69 hinge rates."""

    @property
    @abc.abstractmethod
    def xpos(self) -> torch.Tensor:
        """``(num_envs, 24, 3)`` body origins in the world frame (m), MJCF body order."""

    @property
    @abc.abstractmethod
    def xquat(self) -> torch.Tensor:
        """``(num_envs, 24, 4)`` body orientations in the world frame, wxyz."""

    @property
    @abc.abstractmethod
    def body_lin_vel_w(self) -> torch.Tensor:
        """``(num_envs, 24, 3)`` linear velocity of each body origin, world frame (m/s)."""

    @property
    @abc.abstractmethod
    def body_ang_vel_w(self) -> torch.Tensor:
        """``(num_envs, 24, 3)`` angular velocity of each body, world frame (rad/s)."""

    @property
    @abc.abstractmethod
    def actuator_force(self) -> torch.Tensor:
        """``(num_envs, 69)`` PD torques (N·m) applied during the last physics substep."""

    @property
    @abc.abstractmethod
    def body_floor_contact(self) -> torch.Tensor:
        """``(num_envs, 24)`` bool: the body has at least one contact with the floor."""

    def nonfinite(self) -> torch.Tensor:
        """``(num_envs,)`` bool: envs whose state is NaN / inf, or with ``|qvel| > MAX_QVEL``."""
        bad = ~torch.isfinite(self.qpos).all(-1) | ~(self.qvel.abs() <= MAX_QVEL).all(-1)
        return bad | self._diverged()

    def _diverged(self) -> torch.Tensor:
        """Backend-specific divergence flags ``(num_envs,)`` (default: none)."""
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def _check_inputs(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        n = self.num_envs
        if mask.shape != (n,):
            raise ValueError(f"mask must have shape ({n},), got {tuple(mask.shape)}")
        if qpos.shape != (n, self.nq) or qvel.shape != (n, self.nv):
            raise ValueError(
                f"qpos / qvel must be ({n}, {self.nq}) / ({n}, {self.nv}), "
                f"got {tuple(qpos.shape)} / {tuple(qvel.shape)}"
            )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_envs={self.num_envs}, device={self.device})"
