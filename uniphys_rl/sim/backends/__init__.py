"""Physics backends behind one interface (:class:`PhysicsBackend`), chosen by name.

* ``"mujoco"``: MuJoCo C on the CPU, one ``MjData`` per env, float64, a thread pool.
* ``"warp"``: MuJoCo Warp, all envs in one batched ``Data``, float32; the control step is one
  CUDA graph on a GPU, plain kernel launches on Warp's CPU device.

Example:
    >>> from uniphys_rl.sim.backends import make_backend
    >>> sim = make_backend("mujoco", num_envs=2, num_threads=1)
    >>> sim.nq, sim.nv, sim.nu, sim.substeps
    (76, 75, 69, 4)
"""

from __future__ import annotations

import torch

from ...character import HumanoidCfg, Skeleton
from .base import MAX_QVEL, PhysicsBackend, body_vel_from_cvel, rest_state

__all__ = [
    "BACKENDS",
    "MAX_QVEL",
    "PhysicsBackend",
    "body_vel_from_cvel",
    "make_backend",
    "rest_state",
]

BACKENDS: tuple[str, ...] = ("mujoco", "warp")


def make_backend(
    name: str,
    num_envs: int,
    cfg: HumanoidCfg | None = None,
    device: torch.device | str | None = None,
    skeleton: Skeleton | None = None,
    **kw,
) -> PhysicsBackend:
    """Build the backend called ``name`` (``"mujoco"`` or ``"warp"``).

    Args:
        name: which backend.
        num_envs: batch size.
        cfg: how the character is simulated (default :class:`HumanoidCfg`).
        device: torch device of the tensors in and out; for ``"warp"`` also where the physics
            runs. Default: ``"cpu"`` for ``"mujoco"``; ``"cuda"`` if available, else ``"cpu"``,
            for ``"warp"``.
        skeleton: the body (default: the built-in body).
        **kw: backend options (``num_threads`` for ``"mujoco"``; ``nconmax``, ``njmax``,
            ``use_graph`` for ``"warp"``).
    """
    if name == "mujoco":
        from .mujoco_cpu import MujocoBackend

        return MujocoBackend(num_envs, cfg, device or "cpu", skeleton, **kw)
    if name == "warp":
        from .warp_gpu import WarpBackend

        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        return WarpBackend(num_envs, cfg, device, skeleton, **kw)
    raise ValueError(f"unknown physics backend {name!r}; choose one of {BACKENDS}")
