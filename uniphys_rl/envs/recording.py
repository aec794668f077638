"""Record an env with a policy to MP4, the reference drawn as a ghost (headless)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..render import RenderCfg, Renderer, VideoWriter
from .humanoid_env import HumanoidEnv

__all__ = ["record_env", "record_policy_video"]


@torch.no_grad()
def record_env(
    env: HumanoidEnv,
    policy,
    out: str | Path,
    steps: int = 150,
    env_id: int = 0,
    cfg: RenderCfg = RenderCfg(),
) -> Path:
    """Run ``policy`` (deterministic) in ``env`` for ``steps`` and write env ``env_id`` to ``out``.

    Episodes that end are reset (TorchRL's ``step_and_maybe_reset``); the ghost is the task's
    reference pose when it has one.
    """
    td = env.reset()
    with (
        Renderer(cfg, num_ghosts=1) as r,
        VideoWriter(out, fps=round(1.0 / env.control_dt)) as video,
        set_exploration_type(ExplorationType.DETERMINISTIC),
    ):
        for _ in range(steps):
            ref = env.task.reference_qpos()
            video.append(r.render(env.state.qpos[env_id], None if ref is None else ref[env_id]))
            td = policy(td)
            _, td = env.step_and_maybe_reset(td)
    return Path(out)


def record_policy_video(policy, lib, train_cfg, out: str | Path, steps: int = 150) -> Path:
    """A one-env CPU copy of a training setup, recorded with ``policy`` (used during training)."""
    from ..tasks import TrackingTask

    env_cfg = replace(train_cfg.env, num_envs=1, backend="mujoco", device="cpu", backend_kwargs={})
    env = HumanoidEnv(TrackingTask(lib.to("cpu"), train_cfg.task), env_cfg)
    device = next(iter(policy.parameters())).device
    policy_cpu = policy if device.type == "cpu" else _cpu_copy(policy)
    return record_env(env, policy_cpu, out, steps=steps)


def _cpu_copy(module):
    import copy

    return copy.deepcopy(module).to("cpu")
