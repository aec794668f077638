"""MuJoCo Warp: every env is a world of one batched ``mujoco_warp.Data``, float32.

The control step is ``substeps`` times ``step2`` + ``step1`` (the two halves of ``step``, in the
order that leaves ``xpos``, ``cvel`` and contacts consistent with the new state, as in the MuJoCo
C backend). On a CUDA device it is captured once as a CUDA graph and replayed; the masked reset
(``reset_data`` for the masked worlds, a kernel writing their ``qpos`` / ``qvel``, then ``step1``
for all worlds, which is idempotent for the untouched ones) is a second graph. Graphs are
captured on a side stream and launched on torch's current stream, so torch and warp work is
ordered on one stream and nothing in ``step``, ``set_targets`` or ``reset_mask`` waits on the
host. State is shared with torch through ``wp.to_torch`` (no copies).

On Warp's CPU device the same functions run without graphs (slowly: for tests and CI).

Buffers: contacts live in one pool of ``nconmax * num_envs`` shared by all worlds; constraint
rows are per world (``njmax``, strict). Measured with MuJoCo C on this body: standing 16 contacts
/ 64 rows, a limp body lying on the floor at most 19 / 76, violent random PD targets at most
99 / 396. With condim 3 and the pyramidal cone each contact is 4 rows, so the defaults
``nconmax=48``, ``njmax=192`` hold 48 contacts in every world at once (3x what a fallen body
needs; the pool holds 48 per world on average). Worlds that overflowed are flagged by
:meth:`WarpBackend.overflow`.

The first use of the kernels compiles them (about 40 s on the CPU device, a minute or more for
CUDA); Warp caches them in ``WARP_CACHE_PATH`` if set (else its default cache directory).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from contextlib import contextmanager

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from ...character import HumanoidCfg, Skeleton
from .base import MAX_QVEL, PhysicsBackend, body_vel_from_cvel

__all__ = ["WarpBackend"]

_CONDITIONAL_GRAPH_DRIVER = (12, 4)


@wp.kernel
def _write_state(
    mask: wp.array(dtype=bool),
    qpos_in: wp.array2d(dtype=wp.float32),
    qvel_in: wp.array2d(dtype=wp.float32),
    qpos: wp.array2d(dtype=wp.float32),
    qvel: wp.array2d(dtype=wp.float32),
    actuator_force: wp.array2d(dtype=wp.float32),
):
    world = wp.tid()
    if not mask[world]:
        return
    for i in range(qpos.shape[1]):
        qpos[world, i] = qpos_in[world, i]
    for i in range(qvel.shape[1]):
        qvel[world, i] = qvel_in[world, i]
    for i in range(actuator_force.shape[1]):
        actuator_force[world, i] = 0.0


@contextmanager
def _no_gc():
    """Keep the garbage collector from freeing Warp objects (and recording it) during capture."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class WarpBackend(PhysicsBackend):
    """MuJoCo Warp with ``nworld = num_envs``; CUDA-graph control step on a GPU.

    Args:
        num_envs: batch size (worlds).
        cfg: how the character is simulated.
        device: ``"cuda"``, ``"cuda:N"`` or ``"cpu"`` (Warp's CPU device, no graphs).
        skeleton: the body (default: the built-in body).
        nconmax: contacts per world in the shared pool (see the module docstring).
        njmax: constraint rows per world.
        use_graph: capture CUDA graphs (default: on CUDA devices).

    Attributes:
        compile_s: seconds spent in the first (uncaptured) step and reset, which compile or
            load the kernels.
        capture_s: seconds spent capturing the graphs (0 without graphs).

    Example:
        >>> import torch
        >>> from uniphys_rl.sim import rest_state
        >>> sim = WarpBackend(num_envs=2, device="cpu")  # doctest: +SKIP
        >>> sim.reset(*rest_state(2))  # doctest: +SKIP
        >>> sim.set_targets(torch.zeros(2, 69))  # doctest: +SKIP
        >>> sim.step()  # doctest: +SKIP
    """

    name = "warp"

    def __init__(
        self,
        num_envs: int,
        cfg: HumanoidCfg | None = None,
        device: torch.device | str = "cuda",
        skeleton: Skeleton | None = None,
        nconmax: int = 48,
        njmax: int = 192,
        use_graph: bool | None = None,
    ):
        super().__init__(num_envs, cfg, device, skeleton)
        self._bad_input = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        if self.device.type == "cuda" and self.device.index is None:
            self._device = torch.device("cuda", torch.cuda.current_device())
        self._wp_device = wp.get_device(str(self.device))
        is_cuda = self._wp_device.is_cuda
        if use_graph is None:
            use_graph = is_cuda and wp.is_mempool_enabled(self._wp_device)
        if use_graph and not is_cuda:
            raise ValueError("CUDA graphs need a CUDA device")
        self.use_graph = bool(use_graph)
        self.nconmax, self.njmax = int(nconmax), int(njmax)

        mjm = self.mj_model
        mjd = mujoco.MjData(mjm)
        mujoco.mj_forward(mjm, mjd)
        n = self.num_envs
        with wp.ScopedDevice(self._wp_device):
            self._m = mjw.put_model(mjm)
            driver = wp.get_cuda_driver_version() or (0, 0)
            if self.use_graph and driver < _CONDITIONAL_GRAPH_DRIVER:
                # the solver's early exit uses conditional graph nodes (CUDA >= 12.4)
                self._m.opt.graph_conditional = False
            self._d = mjw.put_data(mjm, mjd, nworld=n, nconmax=self.nconmax, njmax=self.njmax)
            self._mask_wp = wp.zeros(n, dtype=bool)
            self._qpos_in_wp = wp.zeros((n, mjm.nq), dtype=wp.float32)
            self._qvel_in_wp = wp.zeros((n, mjm.nv), dtype=wp.float32)
        d = self._d

        # zero-copy torch views of the warp state
        self._t = {
            "qpos": wp.to_torch(d.qpos),
            "qvel": wp.to_torch(d.qvel),
            "ctrl": wp.to_torch(d.ctrl),
            "xpos": wp.to_torch(d.xpos)[:, 1:],
            "xquat": wp.to_torch(d.xquat)[:, 1:],
            "cvel": wp.to_torch(d.cvel)[:, 1:],
            "subtree_com": wp.to_torch(d.subtree_com)[:, 1:],
            "actuator_force": wp.to_torch(d.actuator_force),
            "nacon": wp.to_torch(d.nacon),
            "overflow": wp.to_torch(d.overflow),
            "con_geom": wp.to_torch(d.contact.geom),
            "con_world": wp.to_torch(d.contact.worldid),
            "mask": wp.to_torch(self._mask_wp),
            "qpos_in": wp.to_torch(self._qpos_in_wp),
            "qvel_in": wp.to_torch(self._qvel_in_wp),
        }
        dev = self.device
        self._root_index = self._root_index.to(dev)
        self._geom_body = torch.as_tensor(mjm.geom_bodyid - 1, dtype=torch.long, device=dev)
        self._con_slot = torch.arange(d.naconmax, device=dev)
        self._flat_contact = torch.zeros(n * self.num_bodies, dtype=torch.int32, device=dev)

        self._vel: tuple[torch.Tensor, torch.Tensor] | None = None
        self._stream_handle: int | None = None
        self._wp_stream: wp.Stream | None = None
        self._step_graph = None
        self._reset_graph = None

        # first calls compile / load every kernel; then capture; then the initial state
        qpos0 = torch.as_tensor(np.tile(mjm.qpos0, (n, 1)), dtype=torch.float32, device=dev)
        qvel0 = torch.zeros(n, mjm.nv, device=dev)
        t0 = time.perf_counter()
        self.reset(qpos0, qvel0)
        self.step()
        self._sync()
        self.compile_s = time.perf_counter() - t0
        self.capture_s = 0.0
        if self.use_graph:
            t0 = time.perf_counter()
            self._step_graph = self._capture(self._step_fn)
            self._reset_graph = self._capture(self._reset_fn)
            self.capture_s = time.perf_counter() - t0
        self.reset(qpos0, qvel0)

    # ------------------------------------------------------------------ warp plumbing
    def _step_fn(self) -> None:
        for _ in range(self.substeps):
            mjw.step2(self._m, self._d)
            mjw.step1(self._m, self._d)

    def _reset_fn(self) -> None:
        m, d = self._m, self._d
        mjw.reset_data(m, d, reset=self._mask_wp)
        wp.launch(
            _write_state,
            dim=self.num_envs,
            inputs=[self._mask_wp, self._qpos_in_wp, self._qvel_in_wp],
            outputs=[d.qpos, d.qvel, d.actuator_force],
        )
        mjw.step1(m, d)

    def _stream(self) -> wp.Stream | None:
        """Torch's current stream on this device, as a warp stream (cached per handle)."""
        if not self._wp_device.is_cuda:
            return None
        s = torch.cuda.current_stream(self.device)
        if s.cuda_stream != self._stream_handle:
            self._wp_stream = wp.stream_from_torch(s)
            self._stream_handle = s.cuda_stream
        return self._wp_stream

    def _capture(self, fn: Callable[[], None]):
        side = wp.Stream(self._wp_device)
        side.wait_stream(self._stream())
        with _no_gc(), wp.ScopedDevice(self._wp_device), wp.ScopedStream(side):
            with wp.ScopedCapture() as capture:
                fn()
        return capture.graph

    def _launch(self, graph, fn: Callable[[], None]) -> None:
        if graph is not None:
            wp.capture_launch(graph, stream=self._stream())
        elif self._wp_device.is_cuda:
            with (
                wp.ScopedDevice(self._wp_device),
                wp.ScopedStream(self._stream(), sync_enter=False),
            ):
                fn()
        else:
            with wp.ScopedDevice(self._wp_device):
                fn()

    def _sync(self) -> None:
        if self._wp_device.is_cuda:
            torch.cuda.synchronize(self.device)

    # ------------------------------------------------------------------ commands
    def reset_mask(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        self._check_inputs(mask, qpos, qvel)
        t = self._t
        t["mask"].copy_(mask)
        t["qpos_in"].copy_(qpos)
        t["qvel_in"].copy_(qvel)
        self._launch(self._reset_graph, self._reset_fn)
        self._vel = None
        # a non-finite reset state stays flagged until the next good reset of that env (Warp may
        # renormalise a NaN quaternion into a finite one on the GPU, hiding it from the state)
        bad_in = ~(torch.isfinite(qpos).all(-1) & (qvel.abs() <= MAX_QVEL).all(-1))
        self._bad_input = torch.where(mask.to(bad_in.device), bad_in, self._bad_input)

    def set_targets(self, q_target: torch.Tensor) -> None:
        if q_target.shape != (self.num_envs, self.nu):
            raise ValueError(f"q_target must be ({self.num_envs}, {self.nu}), got {q_target.shape}")
        self._t["ctrl"].copy_(q_target)

    def step(self) -> None:
        self._launch(self._step_graph, self._step_fn)
        self._vel = None

    # ------------------------------------------------------------------ state
    @property
    def qpos(self) -> torch.Tensor:
        return self._t["qpos"]

    @property
    def qvel(self) -> torch.Tensor:
        return self._t["qvel"]

    @property
    def xpos(self) -> torch.Tensor:
        return self._t["xpos"]

    @property
    def xquat(self) -> torch.Tensor:
        return self._t["xquat"]

    def _body_vel(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._vel is None:  # computed once per step / reset
            t = self._t
            root_com = t["subtree_com"][:, self._root_index]
            self._vel = body_vel_from_cvel(t["cvel"], t["xpos"], root_com)
        return self._vel

    @property
    def body_lin_vel_w(self) -> torch.Tensor:
        return self._body_vel()[0]

    @property
    def body_ang_vel_w(self) -> torch.Tensor:
        return self._body_vel()[1]

    @property
    def actuator_force(self) -> torch.Tensor:
        return self._t["actuator_force"]

    @property
    def body_floor_contact(self) -> torch.Tensor:
        t, nb = self._t, self.num_bodies
        geom = t["con_geom"].long().clamp_(0, self.mj_model.ngeom - 1)
        on_floor0 = geom[:, 0] == self._floor_geom
        on_floor = on_floor0 | (geom[:, 1] == self._floor_geom)
        valid = (self._con_slot < t["nacon"]) & on_floor  # slots past nacon are stale
        body = self._geom_body[torch.where(on_floor0, geom[:, 1], geom[:, 0])].clamp_(0, nb - 1)
        world = t["con_world"].long().clamp_(0, self.num_envs - 1)
        flat = self._flat_contact.zero_()
        flat.scatter_add_(0, world * nb + body, valid.to(torch.int32))
        return (flat > 0).view(self.num_envs, nb)

    def _diverged(self) -> torch.Tensor:
        return self._bad_input

    def overflow(self) -> torch.Tensor:
        """``(num_envs,)`` bool: worlds whose contact or constraint buffers overflowed."""
        return self._t["overflow"] != 0

    @property
    def wp_model(self) -> mjw.Model:
        return self._m

    @property
    def wp_data(self) -> mjw.Data:
        return self._d
