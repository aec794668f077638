"""Motion tracking (PHC-style): follow the next frame of a reference clip from a motion library.

Observations: ``"proprio" (N, 358)``, ``"goal" (N, 576)`` (the reference one control step ahead,
relative to the character) and ``"ref_dof" (N, 69)`` (that reference's hinge angles, rad: what a
residual tracker adds its output to). Reward: four exp-kernel terms on the reference *now* minus a power
penalty. Terminated: any non-foot body farther than ``termination_distance_m`` from its reference,
or the mean body error above ``success_threshold_m``. Truncated: the clip ended.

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
from tensordict import TensorDict

from ..character.skeleton import FOOT_BODIES, NUM_BODIES, NUM_DOFS
from ..kinematics import lowest_foot_height, skeleton_tensors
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

__all__ = ["TrackingCfg", "TrackingTask"]

_STATE_KEYS = (
    "body_pos",
    "body_rot",
    "body_lin_vel",
    "body_ang_vel",
    "foot_height",
    "qpos",
    "qvel",
)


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


class TrackingTask(Task):
    """Track clips of ``motion_lib``; clips are drawn with the library's sampling weights."""

    def __init__(self, motion_lib: MotionLib, cfg: TrackingCfg = TrackingCfg()):
        self.lib = motion_lib
        self.cfg = cfg
        self._forced_ids: torch.Tensor | None = None
        self._forced_times: torch.Tensor | None = None

    def bind(self, num_envs, device, control_dt):
        super().bind(num_envs, device, control_dt)
        if self.lib.device != device:
            self.lib = self.lib.to(device)
        n = num_envs
        st = skeleton_tensors(self.lib.skeleton, torch.zeros(1, device=device))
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
        self.ref = self._query(self.time)
        self.ref_next = self.ref.clone()  # written in place by partial resets: no aliasing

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

    def _query(self, times: torch.Tensor) -> TensorDict:
        st = self.lib.get_state(self.motion_ids, times, heading=self.heading, offset=self.offset)
        return st.select(*_STATE_KEYS)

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
        # rows to recompute: only the reset envs on the CPU; all of them (masked, no host sync)
        # on an accelerator
        rows = mask.nonzero().squeeze(-1) if dev.type == "cpu" else torch.arange(n, device=dev)
        if rows.numel() == 0:
            return self.ref["qpos"], self.ref["qvel"]
        keep = mask[rows]
        ids_r, t_r, yaw_r = self.motion_ids[rows], self.time[rows], self.heading[rows]
        start = self.lib.get_state(ids_r, t_r, heading=yaw_r).select(*_STATE_KEYS)
        # place each new episode's start root above the world origin
        off = torch.zeros(rows.numel(), 3, device=dev)
        off[:, :2] = -start["qpos"][:, :2]
        start["body_pos"] = start["body_pos"] + off[:, None]
        start["qpos"] = torch.cat((start["qpos"][:, :3] + off, start["qpos"][:, 3:]), -1)
        nxt = self.lib.get_state(ids_r, t_r + self.control_dt, heading=yaw_r, offset=off)

        def merge(new, old):
            return torch.where(keep.view(-1, *[1] * (new.dim() - 1)), new, old)

        self.offset[rows] = merge(off, self.offset[rows])
        self.ref[rows] = start.apply(merge, self.ref[rows])
        self.ref_next[rows] = nxt.select(*_STATE_KEYS).apply(merge, self.ref_next[rows])
        pos = self.ref["body_pos"]
        self.pos_hist = torch.where(
            mask[None, :, None, None], pos.expand(4, *pos.shape), self.pos_hist
        )
        return self.ref["qpos"], self.ref["qvel"]

    def after_step(self):
        self.time = self.time + self.control_dt
        self.ref = self.ref_next
        self.ref_next = self._query(self.time + self.control_dt)

    # ------------------------------------------------------------------ terms
    @staticmethod
    def _sim_and_ref(state: SimState, ref: TensorDict) -> tuple[torch.Tensor, ...]:
        """Simulated then reference body pos / rot / lin vel / ang vel, as the terms take them."""
        keys = ("body_pos", "body_rot", "body_lin_vel", "body_ang_vel")
        return tuple(getattr(state, k) for k in keys) + tuple(ref[k] for k in keys)

    def observe(self, state: SimState):
        return {
            "proprio": proprioception(
                state.body_pos, state.body_rot, state.body_lin_vel, state.body_ang_vel
            ),
            "goal": tracking_goal(*self._sim_and_ref(state, self.ref_next)),
            # a copy: partial resets write ref_next in place, and a view would change the
            # observation the policy already acted on
            "ref_dof": self.ref_next["qpos"][:, 7:].clone(),
        }

    def reward(self, state: SimState):
        terms = tracking_reward_terms(*self._sim_and_ref(state, self.ref), self.cfg.reward)
        pen = -self.cfg.reward.w_power * power(state.actuator_force, state.dof_vel)
        terms["power_penalty"] = torch.where(
            state.step <= self.cfg.power_free_steps, torch.zeros_like(pen), pen
        )
        total = sum(terms.values())
        if self.cfg.reward.min_total is not None:
            total = total.clamp_min(self.cfg.reward.min_total)
        return total, terms

    def _mean_err(self, state: SimState) -> torch.Tensor:
        return body_pos_error(state.body_pos, self.ref["body_pos"]).mean(-1)

    def terminated(self, state: SimState):
        mean_err = self._mean_err(state)
        self.max_err = torch.maximum(self.max_err, mean_err)
        out = mean_err > self.cfg.success_threshold_m
        if self.cfg.termination_distance_m is not None:
            out = out | tracking_fail(
                state.body_pos,
                self.ref["body_pos"],
                self.non_foot_ids,
                self.cfg.termination_distance_m,
            )
        return out

    def truncated(self, state: SimState):
        # the next goal frame would lie past the clip's end
        return self.time + self.control_dt > self.lib.durations[self.motion_ids] + 1e-6

    def metrics(self, state: SimState):
        ref = self.ref
        self.pos_hist = torch.cat((self.pos_hist[1:], state.body_pos[None]), 0)
        err = body_pos_error(state.body_pos, ref["body_pos"])
        sim_feet = lowest_foot_height(state.body_pos, state.body_rot, self.lib.skeleton)
        contact_ref = ref["foot_height"] < self.cfg.contact_height_m
        finished = self.truncated(state)
        return {
            "body_pos_error_m": err,
            "mpjpe_global_mm": mpjpe_global(state.body_pos, ref["body_pos"]),
            "mpjpe_local_mm": mpjpe_local(state.body_pos, ref["body_pos"]),
            "mean_body_error_m": err.mean(-1),
            "max_mean_body_error_m": self.max_err,
            "foot_contact": state.floor_contact[:, self.foot_ids],
            "floating_mm": 1000.0 * floating_height(sim_feet, contact_ref),
            "jerk": jerk(self.pos_hist, self.control_dt),
            "clip_finished": finished,
            "tracking_success": finished & (self.max_err <= self.cfg.success_threshold_m),
            "motion_id": self.motion_ids,
            "motion_time_s": self.time,
        }

    def reference_qpos(self):
        return self.ref["qpos"]
