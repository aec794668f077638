"""What one collection worker runs: its env and its policy, as picklable constructors.

TorchRL's collectors build them inside each worker process (local multi-process or a remote
rank of a distributed collector), so a worker gets a small description, not an env:

* :class:`MakeEnv`: a :class:`~uniphys_rl.envs.HumanoidEnv` over a
  :class:`~collectors.schedule.ScheduledTrackingTask` for the worker's slots, with the
  world-frame simulator state observed (``"sim"``, what the dataset records).
* :class:`MakePolicy`: the latent model from a checkpoint, as :func:`latent_tracking_policy`.

A motion library given as a folder is memory-mapped by each worker (on a cluster the folder must
be visible to every node, as must the checkpoint); one given as a
:class:`~uniphys_rl.motion.MotionLib` (the demo motions) travels with the constructor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import torch
from tensordict.nn import TensorDictSequential

from uniphys_rl.envs import EnvCfg, HumanoidEnv
from uniphys_rl.learning.pulse import PulseModel, load_pulse
from uniphys_rl.motion import MotionLib

from .schedule import ScheduledTrackingTask

__all__ = ["MakeEnv", "MakePolicy", "latent_tracking_policy", "EPISODE_UNLIMITED"]

EPISODE_UNLIMITED = 10**9  # steps: a sequence ends with its clip or its failure, never a timeout


def latent_tracking_policy(model: PulseModel) -> TensorDictSequential:
    """Tracking through the latent space: ``("proprio", "goal") -> "z"`` (the encoder mean) ->
    ``"action"`` (the decoder's, from the same live proprioception). Only ``"z"`` and
    ``"action"`` are written."""
    return TensorDictSequential(
        model.encoder(sample=False), model.decoder(), selected_out_keys=["z", "action"]
    )


class MakeEnv:
    """Builds one worker's env (``len(slots)`` envs, env ``i`` tracking the clips ``slots[i]``).

    Args:
        motions: a motion-library folder, or a library.
        slots: one list of clip indices per env.
        env_cfg: backend, device and body settings (``num_envs``, ``episode_length`` and
            ``observe_sim_state`` are set here).
        success_threshold_m: the failure rule.
        threads: torch threads of the worker and MuJoCo threads of its env.
        seed: the env's seed.
    """

    def __init__(
        self,
        motions: str | MotionLib,
        slots: Sequence[Sequence[int]],
        env_cfg: EnvCfg,
        success_threshold_m: float = 0.5,
        threads: int = 1,
        seed: int = 0,
    ):
        self.motions = motions
        self.slots = [list(s) for s in slots]
        self.env_cfg = env_cfg
        self.success_threshold_m = success_threshold_m
        self.threads = threads
        self.seed = seed

    def library(self) -> MotionLib:
        dev = self.env_cfg.device
        if isinstance(self.motions, MotionLib):
            return self.motions.to(dev)
        return MotionLib.load(self.motions, device=dev)

    def __call__(self) -> HumanoidEnv:
        torch.set_num_threads(self.threads)
        cfg = self.env_cfg
        kw = dict(cfg.backend_kwargs)
        if cfg.backend == "mujoco":
            kw.setdefault("num_threads", self.threads)
        cfg = replace(
            cfg,
            num_envs=len(self.slots),
            episode_length=EPISODE_UNLIMITED,
            observe_sim_state=True,
            backend_kwargs=kw,
        )
        task = ScheduledTrackingTask(self.library(), self.slots, self.success_threshold_m)
        env = HumanoidEnv(task, cfg)
        env.set_seed(self.seed)
        return env


class MakePolicy:
    """Loads the latent model of ``checkpoint`` on ``device`` as :func:`latent_tracking_policy`."""

    def __init__(self, checkpoint: str, device: str = "cpu"):
        self.checkpoint = str(checkpoint)
        self.device = device

    def __call__(self) -> TensorDictSequential:
        model, _ = load_pulse(self.checkpoint, device=self.device)
        return latent_tracking_policy(model)
