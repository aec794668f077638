"""``HumanoidEnv``: a batch of simulated humanoids as one TorchRL env, any task, any backend.

Keys (batch ``[num_envs]``):

* ``"action" (N, 69)`` in ``[-1, 1]``: PD target = ``pd_offset + pd_scale * action`` (rad);
  scale pi for every hinge, 5 for knee flexion (``docs/DESIGN.md`` section 2).
* the task's observation keys (tracking: ``"proprio" (N, 358)``, ``"goal" (N, 576)``);
* ``"reward" (N, 1)``, ``"terminated"``, ``"truncated"``, ``"done"`` ``(N, 1)`` bool;
* ``"reward_terms"``: the task's reward terms ``(N,)`` each; ``"metrics"``: the task's metrics;
* ``"nonfinite" (N,)`` bool: the physics of this env diverged during the step (the env is
  terminated and reset, its observations zeroed); ``env.num_nonfinite`` counts them.
* with ``EnvCfg(observe_sim_state=True)``: ``"sim"``, the world-frame simulator state after the
  reset / step (float32): ``"qpos" (N, 76)``, ``"qvel" (N, 75)``, ``"body_pos" (N, 24, 3)``,
  ``"body_rot" (N, 24, 4)`` (wxyz), ``"body_lin_vel" (N, 24, 3)``, ``"body_ang_vel" (N, 24, 3)``
  (:data:`SIM_STATE_SHAPES`): what dataset collection records and the behaviour controller reads.

Example:
    >>> from uniphys_rl.envs import EnvCfg, HumanoidEnv
    >>> from uniphys_rl.motion import MotionLib, demo_motions
    >>> from uniphys_rl.tasks import TrackingTask
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = HumanoidEnv(TrackingTask(MotionLib.from_motions(demo_motions())), EnvCfg(num_envs=2))
    >>> check_env_specs(env)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..character import KNEE_BODIES, NUM_DOFS, HumanoidCfg, Skeleton, default_skeleton
from ..sim.backends import PhysicsBackend, make_backend
from ..tasks.base import SimState, Task

__all__ = ["EnvCfg", "HumanoidEnv", "pd_action_map", "SIM_STATE_SHAPES"]

SIM_STATE_SHAPES: dict[str, tuple[int, ...]] = {
    "qpos": (76,),
    "qvel": (75,),
    "body_pos": (24, 3),
    "body_rot": (24, 4),
    "body_lin_vel": (24, 3),
    "body_ang_vel": (24, 3),
}
"""Per-env shapes of the ``"sim"`` observation (``EnvCfg.observe_sim_state``)."""


@dataclass(frozen=True)
class EnvCfg:
    """Env settings.

    Attributes:
        num_envs: batch size.
        backend: ``"mujoco"`` (CPU, float64) or ``"warp"`` (MuJoCo Warp, GPU or Warp-CPU).
        device: torch device of the TensorDicts (and of the physics for ``"warp"``).
        episode_length: steps before ``truncated``.
        humanoid: simulation settings of the character.
        knee_scale: PD action scale of knee flexion (rad per unit action); pi for all other hinges.
        backend_kwargs: options for the backend (``num_threads``; ``nconmax``, ``njmax``...).
        observe_sim_state: also write the world-frame simulator state under ``"sim"``.
        compile_task: run the task's pure tensor functions (reference query, observations,
            reward, termination, metrics; :meth:`Task.compile`) through ``torch.compile``: fused
            kernels, far fewer launches on a GPU. Compiles on the first steps (tens of seconds
            on a CPU), once per ``num_envs``.
    """

    num_envs: int = 2
    backend: str = "mujoco"
    device: str = "cpu"
    episode_length: int = 300
    humanoid: HumanoidCfg = field(default_factory=HumanoidCfg)
    knee_scale: float = 5.0
    backend_kwargs: dict = field(default_factory=dict)
    observe_sim_state: bool = False
    compile_task: bool = False


def _zero_rows(tensors: dict[str, torch.Tensor], rows: torch.Tensor) -> dict[str, torch.Tensor]:
    """``tensors`` ``{k: (N, ...)}`` with the envs where ``rows (N,)`` is true set to zero."""
    return {
        k: torch.where(rows.view(-1, *[1] * (v.dim() - 1)), torch.zeros_like(v), v)
        for k, v in tensors.items()
    }


def _zero_diverged(
    obs: dict[str, torch.Tensor],
    reward: torch.Tensor,
    terms: dict[str, torch.Tensor],
    bad: torch.Tensor,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, dict[str, torch.Tensor]]:
    """Observations, ``reward (N,)`` and reward terms with the envs where ``bad (N,)`` is true
    set to zero."""
    return (
        _zero_rows(obs, bad),
        torch.where(bad, torch.zeros_like(reward), reward),
        _zero_rows(terms, bad),
    )


def pd_action_map(
    skeleton: Skeleton, knee_scale: float = 5.0, device=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """PD ``offset (69,)`` and ``scale (69,)``: target = offset + scale * action."""
    offset = torch.zeros(NUM_DOFS, device=device)
    scale = torch.full((NUM_DOFS,), math.pi, device=device)
    for knee in KNEE_BODIES:
        scale[skeleton.dof_index(knee, "y")] = knee_scale
    return offset, scale


class HumanoidEnv(EnvBase):
    """A batched TorchRL env of humanoids on a physics backend, driven by a :class:`Task`.

    Args:
        task: what the character should do (observations, reward, done, metrics).
        cfg: env settings.
        skeleton: the body (default: the built-in body).
    """

    batch_locked = True

    def __init__(self, task: Task, cfg: EnvCfg = EnvCfg(), skeleton: Skeleton | None = None):
        device = torch.device(cfg.device)
        super().__init__(device=device, batch_size=torch.Size([cfg.num_envs]))
        self.cfg = cfg
        self.skeleton = skeleton or default_skeleton()
        self.sim: PhysicsBackend = make_backend(
            cfg.backend, cfg.num_envs, cfg.humanoid, device, self.skeleton, **cfg.backend_kwargs
        )
        self.control_dt = self.sim.control_dt
        self.task = task
        task.bind(cfg.num_envs, device, self.control_dt)
        if cfg.compile_task:
            task.compile()
        self.pd_offset, self.pd_scale = pd_action_map(self.skeleton, cfg.knee_scale, device)
        self.step_count = torch.zeros(cfg.num_envs, dtype=torch.long, device=device)
        self._nonfinite_count = torch.zeros((), dtype=torch.long, device=device)
        self._rng = torch.Generator(device=device)
        self._rng.manual_seed(0)
        self._make_specs()
        # what a reset reports besides observations (cloned per reset)
        zeros = torch.zeros(cfg.num_envs, 1, dtype=torch.bool, device=device)
        self._reset_flags = TensorDict(
            {
                "done": zeros,
                "terminated": zeros.clone(),
                "truncated": zeros.clone(),
                "nonfinite": torch.zeros(cfg.num_envs, dtype=torch.bool, device=device),
                "metrics": self.observation_spec["metrics"].zero(),
                "reward_terms": self.observation_spec["reward_terms"].zero(),
            },
            batch_size=self.batch_size,
            device=device,
        )
        self._zero_diverged = (
            torch.compile(_zero_diverged, fullgraph=True, dynamic=False)
            if cfg.compile_task
            else _zero_diverged
        )

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n = self.batch_size
        obs = {
            k: Unbounded(shape=(*n, *s), device=self.device)
            for k, s in self.task.observation_shapes().items()
        }
        metrics = {
            k: Unbounded(shape=(*n, *s), dtype=dt, device=self.device)
            for k, (s, dt) in self.task.metric_shapes().items()
        }
        obs["metrics"] = Composite(metrics, shape=n, device=self.device)
        obs["reward_terms"] = Composite(
            {k: Unbounded(shape=n, device=self.device) for k in self.task.reward_term_names()},
            shape=n,
            device=self.device,
        )
        obs["nonfinite"] = Unbounded(shape=n, dtype=torch.bool, device=self.device)
        if self.cfg.observe_sim_state:
            obs["sim"] = Composite(
                {
                    k: Unbounded(shape=(*n, *s), device=self.device)
                    for k, s in SIM_STATE_SHAPES.items()
                },
                shape=n,
                device=self.device,
            )
        self.observation_spec = Composite(obs, shape=n, device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*n, NUM_DOFS), device=self.device)
        self.reward_spec = Unbounded(shape=(*n, 1), device=self.device)
        flag = Categorical(2, shape=(*n, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=n, device=self.device
        )

    # ------------------------------------------------------------------ state
    def _state(self) -> SimState:
        s = self.sim
        return SimState(
            qpos=s.qpos,
            qvel=s.qvel,
            body_pos=s.xpos,
            body_rot=s.xquat,
            body_lin_vel=s.body_lin_vel_w,
            body_ang_vel=s.body_ang_vel_w,
            actuator_force=s.actuator_force,
            floor_contact=s.body_floor_contact,
            step=self.step_count,
        )

    def _sim_obs(self, state: SimState, bad: torch.Tensor | None = None) -> dict[str, TensorDict]:
        if not self.cfg.observe_sim_state:
            return {}
        vals = {k: getattr(state, k).to(torch.float32) for k in SIM_STATE_SHAPES}
        if bad is not None:  # a diverged env reports zeros, as its other observations
            vals = _zero_rows(vals, bad)
        return {"sim": TensorDict(vals, batch_size=self.batch_size, device=self.device)}

    @property
    def state(self) -> SimState:
        """The current simulation state (world frame) of all envs."""
        return self._state()

    # ------------------------------------------------------------------ EnvBase
    def _set_seed(self, seed: int | None) -> None:
        self._rng.manual_seed(int(seed) if seed is not None else torch.seed())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(n).to(self.device)
        else:
            mask = torch.ones(n, dtype=torch.bool, device=self.device)
        qpos, qvel = self.task.reset(mask, self._rng)
        self.sim.reset_mask(mask, qpos, qvel)
        self.step_count = torch.where(mask, torch.zeros_like(self.step_count), self.step_count)
        state = self._state()
        out = self.task.observe(state)
        out.update(self._sim_obs(state))
        td = TensorDict(out, batch_size=self.batch_size, device=self.device)
        td.update(self._reset_flags.clone())
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"].clamp(-1.0, 1.0)
        self.sim.set_targets(self.pd_offset + self.pd_scale * action)
        self.sim.step()
        self.step_count = self.step_count + 1
        self.task.after_step()
        state = self._state()
        bad = self.sim.nonfinite()
        reward, terms = self.task.reward(state)
        terminated = self.task.terminated(state) | bad
        truncated = (
            self.task.truncated(state) | (self.step_count >= self.cfg.episode_length)
        ) & ~terminated
        metrics = self.task.metrics(state)
        obs = self.task.observe(state)
        # a diverged env must not poison the batch: zero its numbers, terminate it (on the CPU
        # only if one diverged: the check is free there, a host sync on an accelerator)
        any_bad = self.device.type != "cpu" or bool(bad.any())
        if any_bad:
            obs, reward, terms = self._zero_diverged(obs, reward, terms, bad)
        self._nonfinite_count += bad.sum()
        obs.update(self._sim_obs(state, bad if any_bad else None))
        td = TensorDict(obs, batch_size=self.batch_size, device=self.device)
        td.update(
            {
                "reward": reward[:, None],
                "terminated": terminated[:, None],
                "truncated": truncated[:, None],
                "done": (terminated | truncated)[:, None],
                "nonfinite": bad,
                "metrics": TensorDict(metrics, batch_size=self.batch_size, device=self.device),
                "reward_terms": TensorDict(terms, batch_size=self.batch_size, device=self.device),
            }
        )
        return td

    @property
    def nonfinite_resets(self) -> int:
        """How many env-steps diverged so far (a host sync: call it for logging only)."""
        return int(self._nonfinite_count)
