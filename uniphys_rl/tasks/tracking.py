"""Motion tracking (PHC-style): follow the next frame of a reference clip from a motion library.

Observations: ``"proprio" (N, 358)``, ``"goal" (N, 576)`` (the reference one control step ahead,
relative to the character) and ``"ref_dof" (N, 69)`` (that reference's hinge angles, rad: what a
residual tracker adds its output to). Reward: four exp-kernel terms on the reference *now* minus a power
penalty. Terminated: any non-foot body farther than ``termination_distance_m`` from its reference,
or the mean body error above ``success_threshold_m``. Truncated: the clip ended.

The maths are pure tensor functions (``tracking_observations``, ``tracking_reward``,
``tracking_termination``, ``tracking_metrics``, the reference query); with
``EnvCfg(compile_task=True)`` they run through ``torch.compile`` (:meth:`TrackingTask.compile`).

Metrics (``"metrics"`` entry of the env's TensorDict): per-body error (m), global / local
MPJPE (mm), mean and running-max mean body error (m), foot contact, floating (mm), jerk
(m/s³), and per finished clip the PHC success flag (mean body error never above 0.5 m).

Example:
    >>> from uniphys_rl.envs import EnvCfg, HumanoidEnv
    >>> from uniphys_rl.motion import MotionLib, demo_motions
    >>> from uniphys_rl.tasks import TrackingTask
    >>> env = HumanoidEnv(TrackingTask(MotionLib.from_motions(demo_motions())), EnvCfg(num_envs=2))
    >>> td = env.rollout(3)
    >>> td["next", "goal"].shape
    torch.Size([2, 3, 576])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from ..character.skeleton import FOOT_BODIES, NUM_BODIES, NUM_DOFS
from ..kinematics import SkeletonTensors, lowest_foot_height
from ..motion.library import MotionLib
from .base import SimState, Task
from .observations import PROPRIO_DIM, goal_dim, proprioception, tracking_goal
from .rewards import (
    TrackingRewardCfg,
    body_pos_error,
    floating_height,
    jerk,
    mpjpe_global,
    mpjpe_local,
    power,
    tracking_fail,
    tracking_reward_terms,
)

__all__ = [
    "TrackingCfg",
    "TrackingTask",
    "tracking_observations",
    "tracking_reward",
    "tracking_termination",
    "tracking_metrics",
]

_STATE_KEYS = (
    "body_pos",
    "body_rot",
    "body_lin_vel",
    "body_ang_vel",
    "foot_height",
    "qpos",
    "qvel",
)
_BODY_KEYS = ("body_pos", "body_rot", "body_lin_vel", "body_ang_vel")


@dataclass(frozen=True)
class TrackingCfg:
    """Tracking task settings.

    Attributes:
        reward: reward weights and kernels.
        termination_distance_m: end the episode when any non-foot body is farther than this from
            its reference (``None``: only the mean-error rule applies, as in evaluation).
        success_threshold_m: PHC's success rule; also ends the episode when exceeded.
        random_start: reference state initialisation at a uniform time in the clip (else t = 0).
        random_heading: rotate each episode's clip by a uniform yaw.
        contact_height_m: a reference foot lower than this is "in contact" (for floating).
        power_free_steps: no power penalty in the first steps after a reset (as PHC): the PD
            transient from the reference state to the first targets is not the policy's doing.
    """

    reward: TrackingRewardCfg = field(default_factory=TrackingRewardCfg)
    termination_distance_m: float | None = 0.25
    success_threshold_m: float = 0.5
    random_start: bool = True
    random_heading: bool = True
    contact_height_m: float = 0.03
    power_free_steps: int = 3


# ---------------------------------------------------------------------------- pure step functions
# The task's tensor maths, as functions of tensors (and frozen configs) only: what
# ``TrackingTask.compile`` runs through ``torch.compile``. ``sim`` and ``ref`` are
# ``{key: (N, ...)}`` dicts with the body states of :data:`_BODY_KEYS` (``ref``: also
# ``foot_height (N, 4)``, ``qpos (N, 76)``, ``qvel (N, 75)``).


def _bodies(d: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    return tuple(d[k] for k in _BODY_KEYS)


def tracking_observations(
    sim: dict[str, torch.Tensor], ref_next: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """``"proprio" (N, 358)``, ``"goal" (N, 576)`` and ``"ref_dof" (N, 69)`` (a copy)."""
    return {
        "proprio": proprioception(*_bodies(sim)),
        "goal": tracking_goal(*_bodies(sim), *_bodies(ref_next)),
        # a copy: partial resets write the reference in place, and a view would change the
        # observation the policy already acted on
        "ref_dof": ref_next["qpos"][:, 7:].clone(),
    }


def tracking_reward(
    sim: dict[str, torch.Tensor],
    ref: dict[str, torch.Tensor],
    actuator_force: torch.Tensor,
    dof_vel: torch.Tensor,
    step: torch.Tensor,
    cfg: TrackingCfg,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``reward (N,)`` and its terms ``{name: (N,)}``: the four tracking kernels and the power
    penalty (zero in the first ``cfg.power_free_steps`` steps of an episode)."""
    terms = tracking_reward_terms(*_bodies(sim), *_bodies(ref), cfg.reward)
    pen = -cfg.reward.w_power * power(actuator_force, dof_vel)
    terms["power_penalty"] = torch.where(step <= cfg.power_free_steps, torch.zeros_like(pen), pen)
    total = sum(terms.values())
    if cfg.reward.min_total is not None:
        total = total.clamp_min(cfg.reward.min_total)
    return total, terms


def tracking_termination(
    body_pos: torch.Tensor,
    ref_pos: torch.Tensor,
    max_err: torch.Tensor,
    non_foot_ids: torch.Tensor,
    cfg: TrackingCfg,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``terminated (N,)`` bool and the running max of the mean body error ``(N,)`` (m)."""
    mean_err = body_pos_error(body_pos, ref_pos).mean(-1)
    max_err = torch.maximum(max_err, mean_err)
    out = mean_err > cfg.success_threshold_m
    if cfg.termination_distance_m is not None:
        out = out | tracking_fail(body_pos, ref_pos, non_foot_ids, cfg.termination_distance_m)
    return out, max_err


def _clip_finished(time: torch.Tensor, duration: torch.Tensor, dt: float) -> torch.Tensor:
    # the next goal frame would lie past the clip's end
    return time + dt > duration + 1e-6


def tracking_metrics(
    body_pos: torch.Tensor,
    body_rot: torch.Tensor,
    floor_contact: torch.Tensor,
    ref: dict[str, torch.Tensor],
    pos_hist: torch.Tensor,
    max_err: torch.Tensor,
    time: torch.Tensor,
    duration: torch.Tensor,
    foot_ids: torch.Tensor,
    skeleton: SkeletonTensors,
    cfg: TrackingCfg,
    dt: float,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The metrics of :meth:`TrackingTask.metric_shapes` (but ``motion_id`` / ``motion_time_s``)
    and the new body position history ``(4, N, B, 3)`` (``pos_hist`` shifted by one step)."""
    pos_hist = torch.cat((pos_hist[1:], body_pos[None]), 0)
    ref_pos = ref["body_pos"]
    err = body_pos_error(body_pos, ref_pos)
    sim_feet = lowest_foot_height(body_pos, body_rot, skeleton)
    contact_ref = ref["foot_height"] < cfg.contact_height_m
    finished = _clip_finished(time, duration, dt)
    metrics = {
        "body_pos_error_m": err,
        "mpjpe_global_mm": mpjpe_global(body_pos, ref_pos),
        "mpjpe_local_mm": mpjpe_local(body_pos, ref_pos),
        "mean_body_error_m": err.mean(-1),
        "max_mean_body_error_m": max_err,
        "foot_contact": floor_contact[:, foot_ids],
        "floating_mm": 1000.0 * floating_height(sim_feet, contact_ref),
        "jerk": jerk(pos_hist, dt),
        "clip_finished": finished,
        "tracking_success": finished & (max_err <= cfg.success_threshold_m),
    }
    return metrics, pos_hist


def _episode_start(
    lib: MotionLib, ids: torch.Tensor, t0: torch.Tensor, yaw: torch.Tensor, dt: float
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], torch.Tensor]:
    """The reference at ``t0`` and one step later for new episodes ``(k,)``, both moved so that
    the start root lies above the world origin, and that offset ``(k, 3)``: one batched query."""
    k = ids.shape[0]
    both = lib.query(torch.cat((ids, ids)), torch.cat((t0, t0 + dt)), torch.cat((yaw, yaw)))
    off = F.pad(-both["qpos"][:k, :2], (0, 1))  # z stays
    off2 = torch.cat((off, off))
    both["body_pos"] = both["body_pos"] + off2[:, None]
    both["qpos"] = torch.cat((both["qpos"][:, :3] + off2, both["qpos"][:, 3:]), -1)
    start = {key: both[key][:k] for key in _STATE_KEYS}
    nxt = {key: both[key][k:] for key in _STATE_KEYS}
    return start, nxt, off


def _where_rows(mask: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.view(-1, *[1] * (new.dim() - 1)), new, old)


def _masked_episode_start(
    lib: MotionLib,
    mask: torch.Tensor,
    ids: torch.Tensor,
    t0: torch.Tensor,
    yaw: torch.Tensor,
    ref: dict[str, torch.Tensor],
    ref_next: dict[str, torch.Tensor],
    offset: torch.Tensor,
    pos_hist: torch.Tensor,
    dt: float,
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """:func:`_episode_start` for every env, kept where ``mask (N,)`` is true: new ``ref``,
    ``ref_next``, ``offset`` and ``pos_hist`` (fixed shapes, no host sync)."""
    start, nxt, off = _episode_start(lib, ids, t0, yaw, dt)
    ref = {k: _where_rows(mask, start[k], ref[k]) for k in _STATE_KEYS}
    ref_next = {k: _where_rows(mask, nxt[k], ref_next[k]) for k in _STATE_KEYS}
    pos_hist = torch.where(mask[None, :, None, None], ref["body_pos"][None], pos_hist)
    # contiguous as the history the metrics build: one compiled graph for both layouts
    pos_hist = pos_hist.contiguous()
    return ref, ref_next, _where_rows(mask, off, offset), pos_hist


class TrackingTask(Task):
    """Track clips of ``motion_lib``; clips are drawn with the library's sampling weights.

    ``ref`` / ``ref_next``: the reference now and one control step ahead, TensorDicts ``[N]``
    of :data:`_STATE_KEYS` (views of the task's tensors: a partial reset may write them in place
    or replace them; clone what must outlive a reset).

    ``masked_resets``: a reset recomputes the reference of every env and keeps it where the
    reset mask is true (fixed shapes, no host sync: the default on accelerators and once
    compiled); else only the reset envs are computed (``mask.nonzero()``, eager on the CPU).
    """

    def __init__(self, motion_lib: MotionLib, cfg: TrackingCfg = TrackingCfg()):
        self.lib = motion_lib
        self.cfg = cfg
        self._forced_ids: torch.Tensor | None = None
        self._forced_times: torch.Tensor | None = None
        self.compiled = False
        self.masked_resets = False
        self._fns = {
            "query": self._query,
            "observations": tracking_observations,
            "reward": tracking_reward,
            "termination": tracking_termination,
            "metrics": tracking_metrics,
            "masked_start": _masked_episode_start,
        }

    def bind(self, num_envs, device, control_dt):
        super().bind(num_envs, device, control_dt)
        if self.lib.device != device:
            self.lib = self.lib.to(device)
        self.masked_resets = self.compiled or device.type != "cpu"
        n = num_envs
        st = self.lib.skeleton_tensors
        foot = set(st.foot_ids)
        self.foot_ids = torch.tensor(st.foot_ids, device=device)
        self.non_foot_ids = torch.tensor(
            [i for i in range(NUM_BODIES) if i not in foot], device=device
        )
        self.motion_ids = torch.zeros(n, dtype=torch.long, device=device)
        self.time = torch.zeros(n, device=device)
        self.heading = torch.zeros(n, device=device)
        self.offset = torch.zeros(n, 3, device=device)
        self.max_err = torch.zeros(n, device=device)
        self.pos_hist = torch.zeros(4, n, NUM_BODIES, 3, device=device)
        self._ref = self._query(self.motion_ids, self.time, self.heading, self.offset)
        # its own tensors: partial resets write in place, ref and ref_next must not alias
        self._ref_next = {k: v.clone() for k, v in self._ref.items()}

    def compile(self, **kwargs) -> None:
        """Run the reference query, observations, reward, termination, metrics and the masked
        reset through ``torch.compile`` (``fullgraph=True, dynamic=False`` unless ``kwargs``
        say otherwise). Each graph compiles on first use, once per ``num_envs``; resets then
        always take the masked full-batch path (fixed shapes)."""
        opts = {"fullgraph": True, "dynamic": False, **kwargs}
        self._fns = {k: torch.compile(f, **opts) for k, f in self._fns.items()}
        self.compiled = self.masked_resets = True

    # ------------------------------------------------------------------ reference
    @property
    def ref(self) -> TensorDict:
        """The reference now, ``[N]``: what the reward, termination and metrics compare with."""
        return TensorDict(self._ref, batch_size=[self.num_envs], device=self.device)

    @property
    def ref_next(self) -> TensorDict:
        """The reference one control step ahead, ``[N]``: what the goal observation shows."""
        return TensorDict(self._ref_next, batch_size=[self.num_envs], device=self.device)

    # ------------------------------------------------------------------ spec
    def observation_shapes(self):
        return {
            "proprio": (PROPRIO_DIM,),
            "goal": (goal_dim(NUM_BODIES),),
            "ref_dof": (NUM_DOFS,),
        }

    def reward_term_names(self):
        return ["r_pos", "r_rot", "r_lin_vel", "r_ang_vel", "power_penalty"]

    def metric_shapes(self):
        f = torch.float32
        return {
            "body_pos_error_m": ((NUM_BODIES,), f),
            "mpjpe_global_mm": ((), f),
            "mpjpe_local_mm": ((), f),
            "mean_body_error_m": ((), f),
            "max_mean_body_error_m": ((), f),
            "foot_contact": ((len(FOOT_BODIES),), torch.bool),
            "floating_mm": ((), f),
            "jerk": ((), f),
            "clip_finished": ((), torch.bool),
            "tracking_success": ((), torch.bool),
            "motion_id": ((), torch.long),
            "motion_time_s": ((), f),
        }

    # ------------------------------------------------------------------ episodes
    def set_next_motions(
        self, motion_ids: torch.Tensor, start_times: torch.Tensor | None = None
    ) -> None:
        """Clip ids ``(N,)`` that the next reset of every env uses (e.g. for evaluation), and
        optionally their start times ``(N,)`` in seconds (e.g. a long clip tracked in pieces);
        without them the task's own rule (``random_start``) applies."""
        if motion_ids.shape != (self.num_envs,):
            raise ValueError(
                f"motion_ids must be ({self.num_envs},), got {tuple(motion_ids.shape)}"
            )
        if start_times is not None and start_times.shape != (self.num_envs,):
            raise ValueError(
                f"start_times must be ({self.num_envs},), got {tuple(start_times.shape)}"
            )
        self._forced_ids = motion_ids.to(self.device, torch.long)
        self._forced_times = None
        if start_times is not None:
            ids = self._forced_ids
            dur = self.lib.durations[ids]
            t = start_times.to(self.device, torch.float32)
            if bool(((t < 0) | (t + self.control_dt > dur + 1e-6)).any()):
                raise ValueError("start_times must lie in [0, clip duration - one control step]")
            self._forced_times = t

    def _query(self, motion_ids, times, heading, offset) -> dict[str, torch.Tensor]:
        st = self.lib.query(motion_ids, times, heading=heading, offset=offset)
        return {k: st[k] for k in _STATE_KEYS}

    def reset(self, mask, generator):
        n, dev = self.num_envs, self.device
        if self._forced_ids is not None:
            ids = self._forced_ids
            self._forced_ids = None
        else:
            ids = self.lib.sample_motions(n, generator=generator)
        if self._forced_times is not None:
            t0, self._forced_times = self._forced_times, None
        elif self.cfg.random_start:
            t0 = self.lib.sample_times(ids, truncate_s=self.control_dt, generator=generator)
        else:
            t0 = torch.zeros(n, device=dev)
        if self.cfg.random_heading:
            yaw = (torch.rand(n, device=dev, generator=generator) * 2 - 1) * math.pi
        else:
            yaw = torch.zeros(n, device=dev)
        self.motion_ids = torch.where(mask, ids, self.motion_ids)
        self.time = torch.where(mask, t0, self.time)
        self.heading = torch.where(mask, yaw, self.heading)
        self.max_err = torch.where(mask, torch.zeros_like(self.max_err), self.max_err)
        if self.masked_resets:
            self._ref, self._ref_next, self.offset, self.pos_hist = self._fns["masked_start"](
                self.lib,
                mask,
                self.motion_ids,
                self.time,
                self.heading,
                self._ref,
                self._ref_next,
                self.offset,
                self.pos_hist,
                self.control_dt,
            )
            return self._ref["qpos"], self._ref["qvel"]
        # only the reset envs, written in place
        rows = mask.nonzero().squeeze(-1)
        if rows.numel() == 0:
            return self._ref["qpos"], self._ref["qvel"]
        start, nxt, off = _episode_start(
            self.lib, self.motion_ids[rows], self.time[rows], self.heading[rows], self.control_dt
        )
        self.offset[rows] = off
        for k in _STATE_KEYS:
            self._ref[k][rows] = start[k]
            self._ref_next[k][rows] = nxt[k]
        self.pos_hist[:, rows] = start["body_pos"]
        return self._ref["qpos"], self._ref["qvel"]

    def after_step(self):
        self.time = self.time + self.control_dt
        self._ref = self._ref_next
        self._ref_next = self._fns["query"](
            self.motion_ids, self.time + self.control_dt, self.heading, self.offset
        )

    # ------------------------------------------------------------------ terms
    @staticmethod
    def _sim(state: SimState) -> dict[str, torch.Tensor]:
        return {k: getattr(state, k) for k in _BODY_KEYS}

    def observe(self, state: SimState):
        return self._fns["observations"](self._sim(state), self._ref_next)

    def reward(self, state: SimState):
        return self._fns["reward"](
            self._sim(state),
            self._ref,
            state.actuator_force,
            state.dof_vel,
            state.step,
            self.cfg,
        )

    def terminated(self, state: SimState):
        out, self.max_err = self._fns["termination"](
            state.body_pos, self._ref["body_pos"], self.max_err, self.non_foot_ids, self.cfg
        )
        return out

    def truncated(self, state: SimState):
        return _clip_finished(self.time, self.lib.durations[self.motion_ids], self.control_dt)

    def metrics(self, state: SimState):
        metrics, self.pos_hist = self._fns["metrics"](
            state.body_pos,
            state.body_rot,
            state.floor_contact,
            self._ref,
            self.pos_hist,
            self.max_err,
            self.time,
            self.lib.durations[self.motion_ids],
            self.foot_ids,
            self.lib.skeleton_tensors,
            self.cfg,
            self.control_dt,
        )
        metrics["motion_id"] = self.motion_ids
        metrics["motion_time_s"] = self.time
        return metrics

    def reference_qpos(self):
        return self._ref["qpos"]
