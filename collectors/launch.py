"""The TorchRL collector of one collection round: in this process, several local processes, or
remote ranks.

* one ``"sync"`` worker: :class:`~torchrl.collectors.Collector` in this process;
* ``"sync"``: :class:`~torchrl.collectors.MultiSyncCollector` (one batch = every worker's
  rollout, stacked), ``"async"``: :class:`~torchrl.collectors.MultiAsyncCollector` (one batch =
  one worker's, first come first served); both run one process per worker;
* ``"distributed"``: :class:`~torchrl.collectors.distributed.DistributedCollector` over
  ``torch.distributed`` (gloo), one rank per node, each running a
  :class:`~torchrl.collectors.Collector` on its batched env, asynchronously.

Every worker builds its env and policy from the picklable :class:`~collectors.worker.MakeEnv`
and :class:`~collectors.worker.MakePolicy`; batches are stored on the CPU, where the dataset is
written. The policy is deterministic (encoder mean), so the exploration type does not matter;
it is set to ``DETERMINISTIC`` for clarity.
"""

from __future__ import annotations

import _thread
import threading
from collections.abc import Sequence

from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType

from .config import COLLECTORS, LAUNCHERS, DistributedCfg
from .worker import MakeEnv, MakePolicy

__all__ = ["make_collector", "RankWatch", "ENDLESS"]

#: the collection ends when every sequence has come back, not after a frame count
ENDLESS = 2**62


def make_collector(
    kind: str,
    envs: Sequence[MakeEnv],
    policy: MakePolicy,
    steps_per_batch: int,
    device: str,
    threads: int = 1,
    distributed: DistributedCfg | None = None,
    in_process: bool = True,
):
    """A TorchRL collector over one worker per entry of ``envs`` (see the module docstring).

    Args:
        kind: one of :data:`~collectors.config.COLLECTORS` (ignored for a single local worker).
        envs: the workers' env constructors.
        policy: the policy constructor (every worker builds its own).
        steps_per_batch: control steps per env in one batch.
        device: env and policy device.
        threads: threads of each worker process.
        distributed: settings of ``kind="distributed"``.
        in_process: a single ``"sync"`` worker runs in this process (else in its own).
    """
    if kind not in COLLECTORS:
        raise ValueError(f"collector must be one of {COLLECTORS}, got {kind!r}")
    common = {
        "device": device,
        "storing_device": "cpu",
        "exploration_type": ExplorationType.DETERMINISTIC,
    }
    per_worker = [len(e.slots) * steps_per_batch for e in envs]
    if kind == "distributed":
        return _distributed(envs, policy, per_worker, common, distributed or DistributedCfg())
    quiet = {"auto_register_policy_transforms": False}
    if len(envs) == 1 and kind == "sync" and in_process:
        return Collector(
            envs[0],
            policy_factory=policy,
            frames_per_batch=per_worker[0],
            total_frames=-1,
            **common,
            **quiet,
        )
    if len(set(per_worker)) != 1:
        raise ValueError(f"workers must have equal env batches, got {per_worker}")
    cls = MultiSyncCollector if kind == "sync" else MultiAsyncCollector
    extra = {"cat_results": "stack"} if kind == "sync" else {}
    return cls(
        list(envs),
        policy_factory=[policy] * len(envs),
        frames_per_batch=sum(per_worker) if kind == "sync" else per_worker[0],
        total_frames=-1,
        num_sub_threads=threads,
        **common,
        **quiet,
        **extra,
    )


def _distributed(envs, policy, per_worker, common, cfg: DistributedCfg):
    from torchrl.collectors.distributed import DistributedCollector

    if cfg.launcher not in LAUNCHERS:
        raise ValueError(f"distributed.launcher must be one of {LAUNCHERS}, got {cfg.launcher!r}")
    if len(set(per_worker)) != 1:
        raise ValueError(f"ranks must have equal env batches, got {per_worker}")
    return DistributedCollector(
        list(envs),
        policy_factory=[policy] * len(envs),
        frames_per_batch=per_worker[0],
        total_frames=ENDLESS,
        collector_class=Collector,
        collector_kwargs={"auto_register_policy_transforms": False},
        sync=False,
        launcher=cfg.launcher,
        backend=cfg.backend,
        tcp_port=cfg.tcp_port,
        slurm_kwargs=dict(cfg.slurm) or None,
        **common,
    )


class RankWatch:
    """Watches the ranks of a distributed collector, which would wait for a dead one forever.

    While active, a thread checks every ``interval_s`` that each rank's job (a process for the
    ``"mp"`` launcher, a submitit job otherwise) is still running; when one is not, it records
    its index in :attr:`dead` and interrupts the main thread (``KeyboardInterrupt``), which the
    caller turns into a worker crash. A no-op for other collectors.
    """

    def __init__(self, collector, interval_s: float = 1.0):
        self.jobs = list(getattr(collector, "jobs", []) or [])
        self.interval_s = interval_s
        self.dead: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def _alive(job) -> bool:
        if hasattr(job, "is_alive"):
            return job.is_alive()
        return not job.done()

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            for i, job in enumerate(self.jobs):
                if not self._alive(job):
                    self.dead = i
                    _thread.interrupt_main()
                    return

    def __enter__(self) -> RankWatch:
        self._stop = threading.Event()
        if self.jobs:
            self._thread = threading.Thread(target=self._loop, name="rank-watch", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
