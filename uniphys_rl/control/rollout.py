"""Run a controller for a number of episodes over a batch of envs and log every episode.

:func:`run_episodes` steps the env (``step_and_maybe_reset``: an env that ends starts its next
episode at once) until ``episodes`` episodes have ended. Env ``i`` of ``M`` runs episodes ``i,
i + M, i + 2M, ...``, so the logged episodes are the first ``episodes`` started, not the first
ended (which would favour short ones, i.e. falls). Per episode: its length (steps), floating and
jerk (:class:`~uniphys_rl.control.metrics.MotionQuality`), the task's metrics at its last step
(``final``) and means of metrics over the steps their mask allows (``measured``, e.g. the velocity
error after each transition). Everything accumulates on the device; the host reads it every
``sync_every`` steps.

Example:
    >>> res = run_episodes(env, policy, actor, 4, EpisodeMetrics(final=("success",)))  # doctest: +SKIP
    >>> res.episodes[0]["length"], res.fps                                               # doctest: +SKIP
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from .metrics import MotionQuality

__all__ = ["EpisodeMetrics", "RolloutResult", "FrameRecorder", "run_episodes"]


@dataclass(frozen=True)
class EpisodeMetrics:
    """What to log per episode besides length, floating and jerk.

    Attributes:
        final: task metrics (``("metrics", name)``) read at the episode's last step.
        measured: ``(metric, mask)`` pairs: the mean of ``metric`` over the episode's steps where
            the bool metric ``mask`` is true (NaN if none).
    """

    final: tuple[str, ...] = ()
    measured: tuple[tuple[str, str], ...] = ()


@dataclass
class RolloutResult:
    """Episodes (one dict each, in episode order), steps stepped, wall time and throughput."""

    episodes: list[dict]
    env_steps: int
    seconds: float
    num_envs: int
    stopped: bool = False

    @property
    def fps(self) -> float:
        """Control steps per second, summed over the batch (= the character's FPS at batch 1)."""
        return self.env_steps * self.num_envs / max(self.seconds, 1e-9)


@dataclass
class FrameRecorder:
    """Keeps one env's ``qpos`` and markers per step, on the device, for a video afterwards.

    Attributes:
        env_id: which env.
        max_frames: stop recording after this many frames.
        markers: ``f(td_next) -> (k, 3)`` world points to draw for ``env_id`` (or None).
    """

    env_id: int = 0
    max_frames: int = 600
    markers: Callable[[TensorDictBase], torch.Tensor] | None = None
    qpos: list[torch.Tensor] = field(default_factory=list)
    points: list[torch.Tensor] = field(default_factory=list)

    def add(self, td: TensorDictBase) -> None:
        """Record the frame of ``td`` (a reset TensorDict or a step's ``"next"``)."""
        if len(self.qpos) >= self.max_frames:
            return
        self.qpos.append(td.get(("sim", "qpos"))[self.env_id].detach().clone())
        if self.markers is not None:
            self.points.append(self.markers(td).detach().clone())

    def frames(self) -> tuple[list, list | None]:
        """Host copies: ``qpos`` arrays ``(76,)`` and marker arrays ``(k, 3)`` (or None)."""
        qpos = [q.cpu().numpy() for q in self.qpos]
        pts = [p.cpu().numpy() for p in self.points] if self.markers is not None else None
        return qpos, pts


def _snapshot(td_next: TensorDictBase, spec: EpisodeMetrics, acc: dict) -> dict:
    out = {}
    for name in spec.final:
        out[name] = td_next.get(("metrics", name)).clone()
    for name, _ in spec.measured:
        s, c = acc[name]
        out[name] = torch.where(c > 0, s / c.clamp_min(1), torch.full_like(s, float("nan")))
    return out


@torch.no_grad()
def run_episodes(
    env,
    policy,
    actor,
    episodes: int,
    metrics: EpisodeMetrics = EpisodeMetrics(),
    *,
    sync_every: int = 32,
    recorder: FrameRecorder | None = None,
    on_step: Callable[[int], bool] | None = None,
    max_steps: int | None = None,
    progress: bool = False,
) -> RolloutResult:
    """Run ``policy`` in ``env`` until ``episodes`` episodes ended (see the module docstring).

    Args:
        env: a controller env (:func:`~uniphys_rl.control.env.make_controller_env`).
        policy: the TensorDict policy (e.g. a prompt scheduler then ``actor``).
        actor: the :class:`~uniphys_rl.control.actor.UniPhysActor` (its clock is restarted).
        episodes: episodes to log.
        metrics: task metrics to log per episode.
        sync_every: steps between host reads of the finished episodes.
        recorder: records one env's frames for a video.
        on_step: called with the step index after each step; returning False stops the run.
        max_steps: stop after this many steps even if episodes are unfinished.
        progress: print a line per host read.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    n = env.batch_size[0]
    dev = env.device
    quota = torch.tensor([math.ceil((episodes - i) / n) for i in range(n)], device=dev)
    ended = torch.zeros(n, dtype=torch.long, device=dev)
    length = torch.zeros(n, dtype=torch.long, device=dev)
    quality = MotionQuality(n, dev, env.base_env.control_dt)
    acc = {
        name: (torch.zeros(n, device=dev), torch.zeros(n, device=dev))
        for name, _ in metrics.measured
    }
    start_time = time.perf_counter()
    td = env.reset()
    actor.reset_clock()
    quality.start(
        torch.ones(n, dtype=torch.bool, device=dev), td["sim", "body_pos"], td["sim", "body_rot"]
    )
    if recorder is not None:
        recorder.add(td)
    pending: list[tuple[torch.Tensor, torch.Tensor, dict]] = []
    rows: list[dict] = []
    step, stopped = 0, False
    while True:
        td = policy(td)
        td_step, td = env.step_and_maybe_reset(td)
        nxt = td_step["next"]
        step += 1
        length = length + 1
        quality.update(nxt["sim", "body_pos"], nxt["sim", "body_rot"])
        for name, mask in metrics.measured:
            s, c = acc[name]
            m = nxt.get(("metrics", mask)).float()
            acc[name] = (s + m * nxt.get(("metrics", name)), c + m)
        done = nxt["done"].reshape(n)
        logged = done & (ended < quota)
        snap = {"length": length.clone(), **quality.means(), **_snapshot(nxt, metrics, acc)}
        snap["terminated"] = nxt["terminated"].reshape(n).clone()
        pending.append((logged, ended.clone(), snap))
        ended = ended + done.long()
        length = torch.where(done, torch.zeros_like(length), length)
        quality.start(done, td["sim", "body_pos"], td["sim", "body_rot"])
        for name, _ in metrics.measured:
            s, c = acc[name]
            acc[name] = (torch.where(done, torch.zeros_like(s), s), torch.where(done, 0.0, c))
        if recorder is not None:
            recorder.add(nxt)
        if on_step is not None and on_step(step) is False:
            stopped = True
        if step % sync_every == 0 or stopped or (max_steps is not None and step >= max_steps):
            rows.extend(_flush(pending, n))
            pending.clear()
            finished = bool((ended >= quota).all())
            if progress:
                print(f"  step {step}: {min(len(rows), episodes)}/{episodes} episodes", flush=True)
            if finished or stopped or (max_steps is not None and step >= max_steps):
                break
    seconds = time.perf_counter() - start_time
    rows.sort(key=lambda r: r["episode"])
    return RolloutResult(rows[:episodes], step, seconds, n, stopped=stopped)


def _flush(pending: list, n: int) -> list[dict]:
    """Host copies of the logged episode ends in ``pending`` (two host reads, then one per step
    in which some logged episode ended)."""
    if not pending:
        return []
    logged = torch.stack([p[0] for p in pending]).cpu()  # (T, N)
    rows = []
    for t in logged.any(dim=1).nonzero().squeeze(-1).tolist():
        _, index, snap = pending[t]
        host = {k: v.cpu() for k, v in snap.items()}
        idx = index.cpu()
        for i in logged[t].nonzero().squeeze(-1).tolist():
            row = {"episode": int(idx[i]) * n + i, "env": i}
            for k, v in host.items():
                x = v[i]
                if x.dtype == torch.bool:
                    row[k] = bool(x)
                elif x.is_floating_point():
                    row[k] = float(x)
                else:
                    row[k] = int(x)
            rows.append(row)
    return rows
