"""Typed settings of a dataset collection run (``recipes/collect.yaml`` overrides the defaults)."""

from __future__ import annotations

from dataclasses import dataclass, field

from uniphys_rl.envs import EnvCfg

__all__ = ["CollectCfg", "DistributedCfg", "COLLECTORS", "LAUNCHERS"]

COLLECTORS = ("sync", "async", "distributed")
LAUNCHERS = ("mp", "submitit", "submitit_delayed")


@dataclass(frozen=True)
class DistributedCfg:
    """Multi-machine collection with TorchRL's :class:`~torchrl.collectors.distributed.DistributedCollector`
    (``torch.distributed``, gloo): one rank per node, each a process with a batched env of
    ``num_envs`` envs; rank 0 (this process) writes the dataset.

    Attributes:
        nodes: collection ranks (processes, one per GPU or CPU machine).
        launcher: ``"mp"`` (the ranks are processes of this machine: a test of the distributed
            path, or one rank per GPU of one host), ``"submitit"`` (each rank a SLURM job;
            ``pip install submitit``), ``"submitit_delayed"`` (SLURM jobs started first).
        backend: ``torch.distributed`` backend (``"gloo"``; data goes through the CPU).
        tcp_port: the rendezvous port on this machine (the store uses the next one).
        slurm: submitit executor parameters (``timeout_min``, ``slurm_partition``, ...).
    """

    nodes: int = 2
    launcher: str = "mp"
    backend: str = "gloo"
    tcp_port: int = 10003
    slurm: dict = field(default_factory=dict)


@dataclass(frozen=True)
class CollectCfg:
    """One collection run.

    Attributes:
        motions: a motion-library folder (``tools/import_motions.py``) or ``"demo"``.
        checkpoint: the PULSE checkpoint (``""``: the shipped ``pulse.pt``).
        out_dir: the dataset folder.
        workers: collector processes on this machine (1: in this process).
        num_envs: envs per worker (fewer when there are fewer motions to share out).
        collector: ``"sync"`` (:class:`~torchrl.collectors.MultiSyncCollector`), ``"async"``
            (:class:`~torchrl.collectors.MultiAsyncCollector`) or ``"distributed"``.
        steps_per_batch: control steps per env in one collector batch.
        threads_per_worker: torch and MuJoCo threads of each worker.
        success_threshold_m: PHC's rule: a sequence fails (and ends) when the mean body error
            exceeds it.
        env: the env (``backend``, ``device``, ``humanoid``, ``knee_scale``; the number of envs,
            episode length and sim-state observation are set by the collection).
        shard_frames: frames per shard (whole sequences; memory of the writer is bounded by it).
        flush_every_s: also write a shard this often (bounds what a kill can lose).
        crash_isolation: after a worker crash, run its in-flight motions one at a time to find
            the one that crashes (marked ``crashed``); false: mark them all ``crashed``.
        distributed: settings of ``collector="distributed"``.
        seed: seeds the envs (tracking from frame 0 with the encoder mean is deterministic).
    """

    motions: str = "demo"
    checkpoint: str = ""
    out_dir: str = "runs/dataset"
    workers: int = 1
    num_envs: int = 8
    collector: str = "sync"
    steps_per_batch: int = 32
    threads_per_worker: int = 1
    success_threshold_m: float = 0.5
    env: EnvCfg = field(default_factory=EnvCfg)
    shard_frames: int = 65536
    flush_every_s: float = 600.0
    crash_isolation: bool = True
    distributed: DistributedCfg = field(default_factory=DistributedCfg)
    seed: int = 0
