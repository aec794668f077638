"""A whole collection run: every source motion tracked once, written to a dataset folder.

:func:`collect` opens the folder (:class:`~uniphys_rl.dataset.DatasetWriter`: one writer, resume,
atomic shards), shares the motions not yet done over the env slots of all workers
(:func:`~collectors.schedule.plan_slots`), runs a TorchRL collector
(:func:`~collectors.launch.make_collector`) and turns its batches into sequences
(:class:`~collectors.assembler.SequenceAssembler`) until every motion has come back.

Faults. A worker that dies (an exception, a signal, the OOM killer) ends the round: the
sequences already received are kept, and the motions its envs were tracking become *suspects*.
They are then run one at a time, each alone in a fresh worker: one that crashes again is marked
``crashed`` in the manifest (reported, not retried by ``--resume``) and the run goes on. If the
whole run is killed, the written shards survive and ``resume=True`` collects the rest.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from tqdm import tqdm

from uniphys_rl.assets import shipped
from uniphys_rl.config import ConfigError
from uniphys_rl.dataset import DatasetWriter
from uniphys_rl.learning.pulse import load_pulse
from uniphys_rl.motion import MotionLib, demo_motions

from .assembler import SequenceAssembler
from .config import COLLECTORS, CollectCfg
from .launch import RankWatch, make_collector
from .provenance import build_header, source_motions
from .schedule import plan_slots
from .worker import MakeEnv, MakePolicy

__all__ = ["collect", "CollectResult", "CollectionError", "load_library", "format_summary"]

_WORKER_RE = re.compile(r"worker (\d+)", re.IGNORECASE)
_MAX_CONSECUTIVE_CRASHES = 3


@dataclass
class CollectResult:
    """What a run did (``manifest.json`` has the full picture)."""

    out_dir: str
    motions: int = 0
    done_before: int = 0
    collected: int = 0
    status: dict = field(default_factory=dict)  # status -> motions (all of the dataset)
    frames: int = 0  # recorded by this run
    seconds: float = 0.0  # wall time of the run
    collecting_s: float = 0.0  # from the first batch on (no worker start-up)
    shards: int = 0
    train_sequences: int = 0
    train_hours: float = 0.0
    crashes: list = field(default_factory=list)  # (motion, error) of this run

    @property
    def frames_per_s(self) -> float:
        """Recorded frames per second while collecting (worker start-up excluded)."""
        return self.frames / self.collecting_s if self.collecting_s > 0 else 0.0


class CollectionError(RuntimeError):
    """The run cannot go on: workers crash whatever motion they track (not one motion's fault)."""


class _WorkerCrash(Exception):
    def __init__(self, suspects: list[int], error: str):
        super().__init__(error)
        self.suspects, self.error = suspects, error


def load_library(spec: str) -> tuple[MotionLib, str | MotionLib]:
    """The source library and what workers get: a folder is memory-mapped by each of them,
    the demo motions travel with the env constructor."""
    if spec == "demo":
        lib = MotionLib.from_motions(demo_motions())
        return lib, lib
    return MotionLib.load(spec), spec


def _checkpoint(cfg: CollectCfg) -> Path:
    return Path(cfg.checkpoint) if cfg.checkpoint else shipped("pulse")


class _Run:
    def __init__(self, cfg: CollectCfg, resume: bool, progress: bool, env_maker: type[MakeEnv]):
        if cfg.collector not in COLLECTORS:
            raise ConfigError(f"collector must be one of {COLLECTORS}, got {cfg.collector!r}")
        for k in ("workers", "num_envs", "steps_per_batch", "threads_per_worker", "shard_frames"):
            if getattr(cfg, k) < 1:
                raise ConfigError(f"{k} must be >= 1, got {getattr(cfg, k)}")
        self.cfg = cfg
        self.env_maker = env_maker
        ckpt_path = _checkpoint(cfg)
        model, ckpt = load_pulse(ckpt_path)  # checks the checkpoint before anything runs
        self.lib, self.lib_arg = load_library(cfg.motions)
        self.policy = MakePolicy(str(ckpt_path), cfg.env.device)
        dt = 1.0 / cfg.env.humanoid.control_hz
        header = build_header(cfg, self.lib, ckpt_path, ckpt, model.cfg.z_dim, dt)
        self.writer = DatasetWriter(
            cfg.out_dir,
            header,
            source_motions(self.lib),
            resume=resume,
            shard_frames=cfg.shard_frames,
            flush_every_s=cfg.flush_every_s,
        )
        lib = self.lib
        self.assembler = SequenceAssembler(
            lib.names,
            lib.lengths.tolist(),
            [lib.labels(i) for i in range(lib.num_motions)],
            header["labels"],
            dt,
            lib.fps,
            cfg.success_threshold_m,
        )
        self.result = CollectResult(cfg.out_dir, motions=lib.num_motions)
        done = self.writer.done()
        self.result.done_before = len(done)
        self.todo = [i for i, n in enumerate(lib.names) if n not in done]
        self.bar = tqdm(
            total=lib.num_motions,
            initial=len(done),
            unit="motion",
            desc="collect",
            disable=not progress,
            dynamic_ncols=True,
        )
        self._ok = 0
        self._t0 = time.perf_counter()
        self._collecting = 0.0  # seconds spent in rounds after their first batch
        self._round_t: float | None = None
        self._rounds = -1

    # ------------------------------------------------------------------ rounds
    def run(self) -> CollectResult:
        pending, suspects = list(self.todo), []
        consecutive = 0
        while pending or suspects:
            isolate = bool(suspects) and self.cfg.crash_isolation
            group = suspects[:1] if isolate else pending
            try:
                self._round(group, isolate)
                consecutive = 0
                if isolate:
                    suspects = suspects[1:]
                else:
                    pending = []
            except _WorkerCrash as crash:
                if isolate:
                    self._crashed(group[0], crash.error)
                    suspects = suspects[1:]
                    consecutive += 1
                    if consecutive >= _MAX_CONSECUTIVE_CRASHES:
                        raise CollectionError(
                            f"{consecutive} motions in a row crashed their worker alone "
                            f"(last: {crash.error}); this is not a problem of single motions "
                            "-- see the worker's traceback above"
                        ) from None
                    continue
                done = self.writer.done()
                pending = [m for m in pending if self.lib.names[m] not in done]
                new = [m for m in crash.suspects if m in pending]
                tqdm.write(
                    f"worker crash while tracking {', '.join(self.lib.names[m] for m in new)} "
                    f"({crash.error}); "
                    + ("running them one at a time" if self.cfg.crash_isolation else "skipped")
                )
                pending = [m for m in pending if m not in new]
                if self.cfg.crash_isolation:
                    suspects += new
                else:
                    for m in new:
                        self._crashed(m, crash.error)
        return self._finish()

    def _round(self, motions: list[int], isolate: bool) -> None:
        cfg = self.cfg
        workers = 1 if isolate else min(cfg.workers, len(motions))
        if cfg.collector == "distributed" and not isolate:
            workers = min(cfg.distributed.nodes, len(motions))
        per = 1 if isolate else min(cfg.num_envs, math.ceil(len(motions) / workers))
        self._rounds += 1
        lengths = [int(self.lib.lengths[m]) for m in motions]
        slots = [[motions[j] for j in s] for s in plan_slots(lengths, workers * per)]
        envs = [
            self.env_maker(
                self.lib_arg,
                slots[w * per : (w + 1) * per],
                cfg.env,
                cfg.success_threshold_m,
                cfg.threads_per_worker,
                cfg.seed + w,
            )
            for w in range(workers)
        ]
        # a lone suspect runs in a process of its own, so that its crash cannot take this one
        # down; otherwise a single worker runs in this process
        try:
            collector = make_collector(
                cfg.collector if not isolate else "sync",
                envs,
                self.policy,
                cfg.steps_per_batch,
                cfg.env.device,
                cfg.threads_per_worker,
                # a fresh rendezvous port per round: the last one may still be held by the OS
                replace(cfg.distributed, tcp_port=cfg.distributed.tcp_port + 2 * self._rounds),
                in_process=not isolate,
            )
        except Exception as e:  # a worker died while starting (its first clips)
            _release_process_group()
            raise self._crash(e, slots, per) from None
        remaining = set(motions)
        watch = RankWatch(collector)
        try:
            it = iter(collector)
            while remaining:
                try:
                    with watch:
                        batch = next(it)
                except StopIteration:
                    break
                except KeyboardInterrupt:
                    if watch.dead is None:
                        raise
                    error = RuntimeError(f"worker {watch.dead} (rank {watch.dead + 1}) died")
                    raise self._crash(error, slots, per) from None
                except Exception as e:  # the collector lost a worker
                    raise self._crash(e, slots, per) from None
                if self._round_t is None:
                    self._round_t = time.perf_counter()
                for frames, rec in self.assembler.add(batch):
                    remaining.discard(rec["motion_index"])
                    self._record(frames, rec)
        finally:
            if self._round_t is not None:
                self._collecting += time.perf_counter() - self._round_t
                self._round_t = None
            _shutdown(collector)
            for m in list(self.assembler.open_motions):
                self.assembler.discard(m)  # unfinished: collected again

    def _crash(self, error: Exception, slots: list[list[int]], per: int) -> _WorkerCrash:
        text = f"{type(error).__name__}: {error}".strip()
        match = _WORKER_RE.search(str(error))
        workers = len(slots) // per
        crashed = [int(match.group(1))] if match and workers > 1 else range(workers)
        done = self.writer.done()
        suspects = []
        for w in crashed:
            for s in slots[w * per : (w + 1) * per]:
                first = next((m for m in s if self.lib.names[m] not in done), None)
                if first is not None:
                    suspects.append(first)
        return _WorkerCrash(suspects, text.splitlines()[0][:300])

    # ------------------------------------------------------------------ results
    def _record(self, frames, rec: dict) -> None:
        self.writer.add(frames, rec)
        r = self.result
        r.collected += 1
        r.frames += int(frames.shape[0])
        self._ok += rec["status"] == "success"
        elapsed = self._collecting + time.perf_counter() - self._round_t
        self.bar.set_postfix(
            fps=f"{r.frames / max(elapsed, 1e-9):,.0f}",
            success=f"{100.0 * self._ok / r.collected:.1f}%",
            refresh=False,
        )
        self.bar.update(1)

    def _crashed(self, m: int, error: str) -> None:
        name = self.lib.names[m]
        self.writer.crashed(name, error)
        self.result.crashes.append((name, error))
        tqdm.write(f"motion {name} crashed its worker on its own ({error}); marked crashed")
        self.bar.update(1)

    def _finish(self) -> CollectResult:
        self.writer.close()
        self.bar.close()
        r = self.result
        r.seconds = time.perf_counter() - self._t0
        r.collecting_s = self._collecting
        w = self.writer
        r.status = {}
        for m in w.motions:
            r.status[m["status"]] = r.status.get(m["status"], 0) + 1
        r.shards = len(w.shards)
        train = [s for s in w.sequences if s["status"] == "success"]
        r.train_sequences = len(train)
        r.train_hours = sum(s["num_frames"] for s in train) * w.header["body"]["control_dt"] / 3600
        return r

    def close(self) -> None:
        self.writer.close()
        self.bar.close()


def _shutdown(collector) -> None:
    try:
        collector.shutdown()
    except Exception:  # a collector that lost a worker may fail to shut down cleanly
        pass
    _release_process_group()


def _release_process_group() -> None:
    """Destroy what a failed distributed start or shutdown left behind."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def collect(
    cfg: CollectCfg,
    resume: bool = False,
    progress: bool = True,
    env_maker: type[MakeEnv] = MakeEnv,
) -> CollectResult:
    """Collect the dataset of ``cfg`` into ``cfg.out_dir`` (see the module docstring).

    Args:
        cfg: the run.
        resume: continue a folder holding part of this dataset (same checkpoint, motions and
            data settings), collecting only the motions not done.
        progress: a progress bar over motions (frames/s and the running success rate).
        env_maker: the workers' env constructor class (a subclass can wrap the env).

    Raises:
        DatasetError: the folder is busy, holds another dataset, or holds one and not ``resume``.
        CheckpointError, MotionError, FileNotFoundError: bad checkpoint or motions.
        ConfigError: bad settings.
        CollectionError: workers crash on every motion (what was collected is kept).
    """
    run = _Run(cfg, resume, progress, env_maker)
    try:
        return run.run()
    finally:
        run.close()


def format_summary(r: CollectResult) -> str:
    """The end-of-run table."""
    st = r.status
    n = max(r.motions, 1)
    rows = [
        ("motions", f"{r.motions}", f"{r.collected} tracked now, {r.done_before} done before"),
        *[
            (f"  {k}", f"{st.get(k, 0)}", f"{100.0 * st.get(k, 0) / n:.1f}%")
            for k in ("success", "failed", "diverged", "crashed", "pending")
            if st.get(k, 0) or k in ("success", "failed")
        ],
        ("frames (this run)", f"{r.frames:,}", f"{r.frames_per_s:,.0f} frames/s"),
        ("train split", f"{r.train_sequences}", f"{r.train_hours * 60:.2f} min"),
        ("shards", f"{r.shards}", ""),
        ("wall time", f"{r.seconds:.1f} s", ""),
        ("dataset", r.out_dir, ""),
    ]
    w0 = max(len(a) for a, _, _ in rows)
    w1 = max(len(b) for _, b, _ in rows)
    return "\n".join(f"{a:<{w0}}  {b:>{w1}}  {c}".rstrip() for a, b, c in rows)
