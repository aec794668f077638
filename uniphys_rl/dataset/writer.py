"""Writing a dataset folder: complete sequences in, atomic memory-mapped shards and a manifest out.

:class:`DatasetWriter` is the only writer of a folder (it holds :class:`FolderLock`). Sequences
are buffered in memory until ``shard_frames`` frames (or ``flush_every_s`` seconds) have
gathered, then written as one shard: a TensorDict memmap and its ``sequences.json`` in a
temporary folder, renamed to ``shards/shard_NNNNNN`` when complete. After every shard the
manifest is rewritten atomically. A kill at any moment therefore loses at most the buffered
sequences, never a written shard; ``resume=True`` reopens the folder, removes temporary
leftovers, checks that the settings match, and reports which motions are done.

Example:
    >>> w = DatasetWriter("runs/ds", header, motions, resume=False)  # doctest: +SKIP
    >>> w.add(frames, record); w.close()  # doctest: +SKIP
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from .lock import FolderLock
from .schema import DATASET_FORMAT, DATASET_VERSION, DatasetError
from .store import (
    MANIFEST,
    SHARD_TABLE,
    SHARDS,
    read_manifest,
    read_shard_table,
    shard_dirs,
    shard_index,
    write_json_atomic,
)

__all__ = ["DatasetWriter", "FINAL_STATUSES", "sequence_totals"]

#: motion statuses that mean "done" (not collected again on resume).
FINAL_STATUSES = ("success", "failed", "diverged", "crashed")


class DatasetWriter:
    """The one writer of a dataset folder.

    Args:
        root: the dataset folder (created).
        header: the run-independent part of the manifest (``schema``, ``body``, ``fps``,
            ``checkpoint``, ``config``, ``config_hash``, ``source``, ``labels`` ...).
        motions: one ``{"name", "index", "frames"}`` per source motion, in library order.
        resume: continue a folder that already holds part of this dataset.
        shard_frames: frames per shard (a shard holds whole sequences, so it may hold more).
        flush_every_s: also write a shard when this long has passed since the last one.

    Raises:
        DatasetError: another collector holds the folder; it holds a dataset and ``resume`` is
            false; or it was collected with other settings (``config_hash``) or motions.
    """

    def __init__(
        self,
        root: str | Path,
        header: dict,
        motions: list[dict],
        *,
        resume: bool = False,
        shard_frames: int = 65536,
        flush_every_s: float = 600.0,
    ):
        if shard_frames < 1:
            raise ValueError(f"shard_frames must be >= 1, got {shard_frames}")
        self.root = Path(root)
        self.lock = FolderLock(self.root).acquire()
        try:
            self._open(header, motions, resume)
        except BaseException:
            self.lock.release()
            raise
        self.shard_frames = shard_frames
        self.flush_every_s = flush_every_s
        self._buffer: list[tuple[TensorDict, dict]] = []
        self._buffered_frames = 0
        self._last_flush = time.monotonic()
        self.write_manifest()

    # ------------------------------------------------------------------ opening
    def _open(self, header: dict, motions: list[dict], resume: bool) -> None:
        root = self.root
        (root / SHARDS).mkdir(parents=True, exist_ok=True)
        shards = shard_dirs(root)
        has_manifest = (root / MANIFEST).is_file()
        if (has_manifest or shards) and not resume:
            n = len(shards)
            raise DatasetError(
                root,
                f"already holds a dataset ({n} shard{'s' * (n != 1)}); pass --resume to finish "
                "it, or pass another --out",
            )
        old = read_manifest(root) if has_manifest else None
        if old is not None:
            self._check_same(old, header, motions)
        for tmp in (root / SHARDS).glob(".tmp-*"):  # a shard being written when a run died
            shutil.rmtree(tmp, ignore_errors=True)
        self.header = dict(header)
        self.header["created"] = old.get("created") if old else time.time()
        self.motions = [
            {"name": m["name"], "index": int(m["index"]), "frames": int(m["frames"])}
            for m in motions
        ]
        by_name = {m["name"]: m for m in self.motions}
        for m in self.motions:
            m.update(status="pending", seq=None, error=None)
        self.sequences: list[dict] = []
        self.shards: list[dict] = []
        for shard in shards:
            table = read_shard_table(shard)
            if table.get("config_hash") != header["config_hash"]:
                raise DatasetError(shard, "was collected with other settings (config hash)")
            for r in table["sequences"]:
                m = by_name.get(r["motion"])
                if m is None:
                    raise DatasetError(shard, f"holds motion {r['motion']!r}, not in the source")
                if m["seq"] is not None:
                    raise DatasetError(shard, f"motion {r['motion']!r} is recorded twice")
                m.update(status=r["status"], seq=r["seq"])
            self.sequences += table["sequences"]
            self.shards.append(_shard_entry(shard.name, table))
        if old is not None:  # crashes leave no shard: the manifest remembers them
            for m in old.get("motions", []):
                if m.get("status") == "crashed" and by_name.get(m["name"], {}).get("seq") is None:
                    by_name[m["name"]].update(status="crashed", error=m.get("error"))
        self._next_seq = 1 + max((r["seq"] for r in self.sequences), default=-1)
        self._next_shard = 1 + max((shard_index(s) for s in shards), default=-1)

    def _check_same(self, old: dict, header: dict, motions: list[dict]) -> None:
        if old.get("config_hash") == header["config_hash"]:
            names = [m["name"] for m in old.get("motions", [])]
            if names == [m["name"] for m in motions]:
                return
            raise DatasetError(self.root, "was collected from other source motions")
        diffs = []
        oc, nc = old.get("checkpoint", {}), header.get("checkpoint", {})
        if oc.get("sha256") != nc.get("sha256"):
            diffs.append(f"checkpoint {oc.get('path')} (sha256 {str(oc.get('sha256'))[:12]})")
        os_, ns = old.get("source", {}), header.get("source", {})
        if os_.get("library_sha256") != ns.get("library_sha256"):
            diffs.append(f"motions {os_.get('motions')}")
        for k, v in header.get("config", {}).items():
            if old.get("config", {}).get(k) != v:
                diffs.append(f"{k} = {old.get('config', {}).get(k)!r}")
        raise DatasetError(
            self.root,
            "was collected with other settings ("
            + (", ".join(diffs) or "config hash")
            + "); resume it with the same ones, or pass another --out",
        )

    # ------------------------------------------------------------------ state
    def status(self, name: str) -> str:
        return self._motion(name)["status"]

    def done(self) -> set[str]:
        """Names of the motions with a final status (not collected again)."""
        return {m["name"] for m in self.motions if m["status"] in FINAL_STATUSES}

    def _motion(self, name: str) -> dict:
        for m in self.motions:
            if m["name"] == name:
                return m
        raise KeyError(f"no source motion named {name!r}")

    @property
    def buffered_frames(self) -> int:
        return self._buffered_frames

    # ------------------------------------------------------------------ writing
    def add(self, frames: TensorDict, record: dict) -> None:
        """Buffer one complete sequence: ``frames`` batch ``[num_frames]`` and its record
        (``motion``, ``motion_index``, ``valid_frames``, ``status``, ...; ``seq``, ``start`` and
        ``num_frames`` are filled in here). Writes a shard when the buffer is full."""
        m = self._motion(record["motion"])
        if m["status"] in FINAL_STATUSES:
            raise DatasetError(self.root, f"motion {record['motion']!r} is already recorded")
        rec = {**record, "seq": self._next_seq, "num_frames": int(frames.shape[0])}
        self._next_seq += 1
        m.update(status=rec["status"], seq=rec["seq"], error=None)
        self._buffer.append((frames, rec))
        self._buffered_frames += rec["num_frames"]
        if self._buffered_frames >= self.shard_frames or (
            time.monotonic() - self._last_flush >= self.flush_every_s
        ):
            self.flush()

    def crashed(self, name: str, error: str) -> None:
        """Mark motion ``name`` as crashing its worker (kept out of the data; reported)."""
        self._motion(name).update(status="crashed", error=error)
        self.write_manifest()

    def flush(self) -> Path | None:
        """Write the buffered sequences as one shard (if any) and the manifest."""
        self._last_flush = time.monotonic()
        if not self._buffer:
            return None
        name = f"shard_{self._next_shard:06d}"
        tmp = self.root / SHARDS / f".tmp-{name}"
        shutil.rmtree(tmp, ignore_errors=True)
        start = 0
        records = []
        for _, rec in self._buffer:
            records.append({**rec, "start": start})
            start += rec["num_frames"]
        table = {
            "config_hash": self.header["config_hash"],
            "num_frames": start,
            "sequences": records,
        }
        try:
            frames = torch.cat([f for f, _ in self._buffer])
            frames.memmap(prefix=tmp / "frames")
            write_json_atomic(tmp / SHARD_TABLE, table)
            tmp.rename(self.root / SHARDS / name)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._next_shard += 1
        self.sequences += records
        self.shards.append(_shard_entry(name, table))
        self._buffer, self._buffered_frames = [], 0
        self.write_manifest()
        return self.root / SHARDS / name

    def write_manifest(self, complete: bool = False) -> None:
        """Rewrite ``manifest.json`` (atomically) from the header and the written shards."""
        recs = self.sequences
        fps = float(self.header["fps"])
        counts = {s: sum(m["status"] == s for m in self.motions) for s in _ALL_STATUSES}
        man = {
            "format": DATASET_FORMAT,
            "version": DATASET_VERSION,
            **self.header,
            "updated": time.time(),
            "complete": complete,
            "motions": self.motions,
            "shards": self.shards,
            "totals": {
                "motions": len(self.motions),
                **counts,
                **sequence_totals(recs, fps),
            },
        }
        write_json_atomic(self.root / MANIFEST, man)

    def close(self, complete: bool | None = None) -> None:
        """Write what is buffered, the final manifest, and release the folder."""
        if not self.lock.held:
            return
        try:
            self.flush()
            if complete is None:
                complete = all(m["status"] in FINAL_STATUSES for m in self.motions)
            self.write_manifest(complete=complete)
        finally:
            self.lock.release()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_ALL_STATUSES = ("pending", *FINAL_STATUSES)


def sequence_totals(records: list[dict], fps: float) -> dict:
    """Counts of sequence ``records`` (each with ``"status"`` and ``"num_frames"``): sequences,
    frames and hours, all and of the train split (the successful ones)."""
    frames = sum(r["num_frames"] for r in records)
    train = sum(r["num_frames"] for r in records if r["status"] == "success")
    return {
        "sequences": len(records),
        "frames": frames,
        "hours": frames / fps / 3600.0,
        "train_sequences": sum(r["status"] == "success" for r in records),
        "train_frames": train,
        "train_hours": train / fps / 3600.0,
    }


def _shard_entry(name: str, table: dict) -> dict:
    return {"name": name, "frames": table["num_frames"], "sequences": len(table["sequences"])}
