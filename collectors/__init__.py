"""Dataset collection (stage 5): TorchRL collectors that track every source motion through the
latent space (encoder mean -> decoder -> simulator) and write the text-state-action-latent
dataset (:mod:`uniphys_rl.dataset`).

* :mod:`.config`: :class:`CollectCfg`, :class:`DistributedCfg`.
* :mod:`.schedule`: :func:`plan_slots` (balanced motions per env), :class:`ScheduledTrackingTask`.
* :mod:`.worker`: the picklable env and policy constructors every worker builds from.
* :mod:`.launch`: :func:`make_collector`: TorchRL's ``Collector`` (one worker, this process),
  ``MultiSyncCollector`` / ``MultiAsyncCollector`` (processes of this machine) or
  ``DistributedCollector`` (``torch.distributed`` ranks on many machines).
* :mod:`.assembler`: :class:`SequenceAssembler`, collector batches -> per-frame sequences.
* :mod:`.provenance`: checkpoint / motion / settings hashes and the manifest header.
* :mod:`.run`: :func:`collect`, the whole run (resume, crash isolation, progress, summary).

Example:
    >>> from collectors import CollectCfg, collect
    >>> res = collect(CollectCfg(workers=2, checkpoint="runs/pulse/last.pt"))  # doctest: +SKIP
    >>> print(format_summary(res))  # doctest: +SKIP
"""

from .assembler import AssemblyError, SequenceAssembler
from .config import COLLECTORS, LAUNCHERS, CollectCfg, DistributedCfg
from .launch import make_collector
from .run import CollectionError, CollectResult, collect, format_summary, load_library
from .schedule import ScheduledTrackingTask, plan_slots, tracking_cfg
from .worker import MakeEnv, MakePolicy, latent_tracking_policy

__all__ = [
    "CollectCfg",
    "DistributedCfg",
    "COLLECTORS",
    "LAUNCHERS",
    "collect",
    "CollectResult",
    "CollectionError",
    "format_summary",
    "load_library",
    "make_collector",
    "plan_slots",
    "tracking_cfg",
    "ScheduledTrackingTask",
    "MakeEnv",
    "MakePolicy",
    "latent_tracking_policy",
    "SequenceAssembler",
    "AssemblyError",
]
