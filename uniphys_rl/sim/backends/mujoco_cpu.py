"""MuJoCo C on the CPU: one ``MjData`` per env, float64, stepped across a thread pool.

Each control step runs, per env, ``substeps`` times ``mj_step2`` (actuation, constraint solve,
integration) followed by ``mj_step1`` (positions, velocities and contacts of the new state),
issued as ``mj_step2``, ``mj_step(nstep=substeps - 1)``, ``mj_step1``. That is exactly
``substeps`` ``mj_step`` calls regrouped, so the physics is bitwise the same, but it leaves
``xpos``, ``cvel``, contacts, ... consistent with the new ``qpos`` / ``qvel`` at no extra cost
(after a plain ``mj_step`` they describe the state *before* the last integration).

MuJoCo's functions release the GIL, so envs are split into ``num_threads`` contiguous chunks
stepped in parallel by Python threads (one chunk runs on the calling thread). After stepping,
each worker copies its envs' state into batch-wide float64 arrays; the torch properties convert
them to float32 once per step (cached).

Divergence: an env whose ``|qvel|`` exceeds :data:`~.base.MAX_QVEL` or becomes non-finite after
a control step, or that MuJoCo itself reset to ``qpos0`` after a bad ``qpos`` / ``qvel`` /
``qacc`` (its ``mjWARN_BAD*`` counters), is frozen (no longer stepped) and reported by
:meth:`MujocoBackend.nonfinite` until it is reset. A non-finite state given to ``reset_mask`` is
flagged at once and never stepped. When MuJoCo catches a blow-up itself it prints its warning
once per env (and appends it to ``MUJOCO_LOG.TXT`` in the working directory).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
import torch

from ...character import HumanoidCfg, Skeleton
from .base import MAX_QVEL, PhysicsBackend, body_vel_from_cvel

__all__ = ["MujocoBackend"]

_MAX_QVEL_SQ = MAX_QVEL * MAX_QVEL
_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


class MujocoBackend(PhysicsBackend):
    """MuJoCo C, batched over envs, multi-threaded, float64.

    Args:
        num_envs: batch size.
        cfg: how the character is simulated.
        device: torch device of the tensors going in and out (the physics runs on the CPU).
        skeleton: the body (default: the built-in body).
        num_threads: worker threads (default ``os.cpu_count()``, at most ``num_envs``);
            1 steps everything on the calling thread.

    Example:
        >>> import torch
        >>> from uniphys_rl.sim import rest_state
        >>> sim = MujocoBackend(num_envs=4, num_threads=2)
        >>> sim.reset(*rest_state(4))
        >>> sim.set_targets(torch.zeros(4, 69))
        >>> for _ in range(3):
        ...     sim.step()
        >>> bool(sim.nonfinite().any())
        False
    """

    name = "mujoco"

    def __init__(
        self,
        num_envs: int,
        cfg: HumanoidCfg | None = None,
        device: torch.device | str = "cpu",
        skeleton: Skeleton | None = None,
        num_threads: int | None = None,
    ):
        super().__init__(num_envs, cfg, device, skeleton)
        m = self.mj_model
        n, nb = self.num_envs, self.num_bodies
        self._datas = [mujoco.MjData(m) for _ in range(n)]
        # batch-wide float64 state, filled by the workers
        self._np = {
            "qpos": np.zeros((n, m.nq)),
            "qvel": np.zeros((n, m.nv)),
            "xpos": np.zeros((n, nb, 3)),
            "xquat": np.zeros((n, nb, 4)),
            "cvel": np.zeros((n, nb, 6)),
            "subtree_com": np.zeros((n, nb, 3)),
            "actuator_force": np.zeros((n, m.nu)),
        }
        self._contact = np.zeros((n, nb), dtype=bool)
        # MjData buffers never move: keep numpy views (and live warning counters) per env
        self._views = [
            (d.qpos, d.qvel, d.xpos[1:], d.xquat[1:], d.cvel[1:], d.subtree_com[1:])
            + (d.actuator_force, d.ctrl, tuple(d.warning[w] for w in _BAD_WARNINGS))
            for d in self._datas
        ]
        # per env: (source view in MjData, destination row) pairs, copied after every step
        keys = ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com", "actuator_force")
        self._copies = [
            tuple(zip(views[:7], (self._np[k][i] for k in keys), strict=True))
            for i, views in enumerate(self._views)
        ]
        self._ctrl = np.zeros((n, m.nu))
        self._bad = np.zeros(n, dtype=bool)
        self._geom_body = (m.geom_bodyid - 1).astype(np.int64)  # -1: world (floor)
        self._cache: dict[str, torch.Tensor] = {}

        self.num_threads = max(1, min(int(num_threads or os.cpu_count() or 1), n))
        self._chunks = [c for c in np.array_split(np.arange(n), self.num_threads) if c.size]
        self._pool = (
            ThreadPoolExecutor(self.num_threads - 1, thread_name_prefix="uniphys-mujoco")
            if self.num_threads > 1
            else None
        )
        # start from the model's default pose (qpos0), as MuJoCo does
        qpos0 = torch.from_numpy(np.tile(m.qpos0, (n, 1)))
        self.reset(qpos0, torch.zeros(n, m.nv, dtype=torch.float64))

    # ------------------------------------------------------------------ threading
    def _run(self, fn: Callable[[np.ndarray], None], chunks: list[np.ndarray]) -> None:
        """Run ``fn`` on every chunk of env indices, the first one on this thread."""
        if self._pool is None or len(chunks) == 1:
            for c in chunks:
                fn(c)
            return
        futures = [self._pool.submit(fn, c) for c in chunks[1:]]
        fn(chunks[0])
        for f in futures:
            f.result()

    def close(self) -> None:
        """Stop the worker threads."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    # ------------------------------------------------------------------ per-env work
    def _gather(self, i: int, d: mujoco.MjData) -> None:
        for src, dst in self._copies[i]:
            np.copyto(dst, src)
        flags = self._contact[i]
        flags[:] = False
        if d.ncon:
            body = self._geom_body[d.contact.geom]  # (ncon, 2); the floor is body -1
            flags[body.max(1)[body.min(1) < 0]] = True

    def _step_envs(self, idx: np.ndarray) -> None:
        m, sub = self.mj_model, self.substeps
        for i in idx:
            if self._bad[i]:
                continue
            d = self._datas[i]
            views = self._views[i]
            np.copyto(views[7], self._ctrl[i])
            # (step2, step1) x substeps == step2, step x (substeps - 1), step1: 3 calls, 3 GIL
            # hand-overs per env instead of 2 * substeps (bitwise the same physics)
            mujoco.mj_step2(m, d)
            if sub > 1:
                mujoco.mj_step(m, d, sub - 1)
            mujoco.mj_step1(m, d)
            v = views[1]
            # a cheap pre-filter (NaN fails it too), then the exact max-abs test
            if not v @ v <= _MAX_QVEL_SQ and not np.abs(v).max() <= MAX_QVEL:
                self._bad[i] = True
            elif any(w.number for w in views[8]):
                self._bad[i] = True  # MuJoCo caught a bad state and reset it to qpos0
            self._gather(i, d)

    def _reset_envs(self, idx: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        m = self.mj_model
        for i in idx:
            d = self._datas[i]
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            ok = bool(np.isfinite(qpos[i]).all() and np.abs(qvel[i]).max() <= MAX_QVEL)
            self._bad[i] = not ok
            if ok:
                mujoco.mj_step1(m, d)
            self._gather(i, d)

    # ------------------------------------------------------------------ commands
    def reset_mask(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        self._check_inputs(mask, qpos, qvel)
        idx = np.flatnonzero(mask.detach().to("cpu", torch.bool).numpy())
        if idx.size == 0:
            return
        qpos_np = qpos.detach().to("cpu", torch.float64).numpy()
        qvel_np = qvel.detach().to("cpu", torch.float64).numpy()
        self._ctrl[idx] = 0.0
        chunks = [c for c in np.array_split(idx, min(self.num_threads, idx.size)) if c.size]
        self._run(lambda c: self._reset_envs(c, qpos_np, qvel_np), chunks)
        self._cache.clear()

    def set_targets(self, q_target: torch.Tensor) -> None:
        if q_target.shape != (self.num_envs, self.nu):
            raise ValueError(f"q_target must be ({self.num_envs}, {self.nu}), got {q_target.shape}")
        np.copyto(self._ctrl, q_target.detach().to("cpu", torch.float64).numpy())

    def step(self) -> None:
        self._run(self._step_envs, self._chunks)
        self._cache.clear()

    # ------------------------------------------------------------------ state
    def _get(self, key: str) -> torch.Tensor:
        t = self._cache.get(key)
        if t is None:
            if key in ("body_lin_vel_w", "body_ang_vel_w"):
                a = {k: torch.from_numpy(self._np[k]) for k in ("cvel", "xpos", "subtree_com")}
                lin, ang = body_vel_from_cvel(
                    a["cvel"], a["xpos"], a["subtree_com"][:, self._root_index]
                )
                self._cache["body_lin_vel_w"] = lin.to(self.device, torch.float32)
                self._cache["body_ang_vel_w"] = ang.to(self.device, torch.float32)
                return self._cache[key]
            if key == "body_floor_contact":
                t = torch.from_numpy(self._contact).to(self.device, copy=True)
            elif key == "diverged":
                t = torch.from_numpy(self._bad).to(self.device, copy=True)
            else:
                t = torch.from_numpy(self._np[key]).to(self.device, torch.float32)
            self._cache[key] = t
        return t

    @property
    def qpos(self) -> torch.Tensor:
        return self._get("qpos")

    @property
    def qvel(self) -> torch.Tensor:
        return self._get("qvel")

    @property
    def xpos(self) -> torch.Tensor:
        return self._get("xpos")

    @property
    def xquat(self) -> torch.Tensor:
        return self._get("xquat")

    @property
    def body_lin_vel_w(self) -> torch.Tensor:
        return self._get("body_lin_vel_w")

    @property
    def body_ang_vel_w(self) -> torch.Tensor:
        return self._get("body_ang_vel_w")

    @property
    def actuator_force(self) -> torch.Tensor:
        return self._get("actuator_force")

    @property
    def body_floor_contact(self) -> torch.Tensor:
        return self._get("body_floor_contact")

    def _diverged(self) -> torch.Tensor:
        return self._get("diverged")

    @property
    def datas(self) -> list[mujoco.MjData]:
        """The per-env ``MjData`` (for rendering or debugging; do not step them)."""
        return self._datas
