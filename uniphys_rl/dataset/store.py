"""Reading a dataset folder: the manifest, the complete shards and their sequence records.

The shard folders are the source of truth: a shard exists only once it is complete (written under
a temporary name, renamed when done), so a run killed at any moment leaves complete shards and,
at worst, a temporary folder that the next writer removes. The manifest summarises them and
carries what the shards do not (schema, body, checkpoint, labels, source motions).

Example:
    >>> ds = DatasetReader("runs/dataset")  # doctest: +SKIP
    >>> rec = ds.sequences[0]; frames = ds.frames(rec["shard"])  # doctest: +SKIP
    >>> frames[rec["start"] : rec["start"] + rec["num_frames"]]["sim", "body_pos"].shape  # doctest: +SKIP
    torch.Size([181, 24, 3])
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any

from tensordict import TensorDict

from .schema import DATASET_FORMAT, DATASET_VERSION, DatasetError

__all__ = [
    "DatasetReader",
    "read_manifest",
    "write_json_atomic",
    "shard_dirs",
    "read_shard_table",
    "MANIFEST",
    "SHARDS",
    "SHARD_TABLE",
]

MANIFEST = "manifest.json"
SHARDS = "shards"
SHARD_TABLE = "sequences.json"
_SHARD_RE = re.compile(r"^shard_(\d{6})$")


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` through a temporary file in the same folder and a rename."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(path, f"no {what}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, f"unreadable {what} ({e})") from None


def read_manifest(root: str | Path) -> dict:
    """The manifest of dataset ``root``, checked for format and version."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(root, "no such dataset folder")
    path = root / MANIFEST
    if not path.is_file():
        raise DatasetError(root, f"not a behaviour dataset (no {MANIFEST})")
    man = _read_json(path, "manifest")
    if not isinstance(man, dict) or man.get("format") != DATASET_FORMAT:
        got = man.get("format") if isinstance(man, dict) else type(man).__name__
        raise DatasetError(path, f"not a {DATASET_FORMAT} manifest (format {got!r})")
    if int(man.get("version", 0)) > DATASET_VERSION:
        raise DatasetError(path, f"written by a newer uniphys-rl (version {man['version']})")
    return man


def shard_dirs(root: str | Path) -> list[Path]:
    """The complete shard folders of ``root``, in index order."""
    d = Path(root) / SHARDS
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if p.is_dir() and _SHARD_RE.match(p.name))


def shard_index(path: Path) -> int:
    return int(_SHARD_RE.match(path.name).group(1))


def read_shard_table(shard: Path) -> dict:
    """``sequences.json`` of one shard, checked against its frames."""
    table = _read_json(shard / SHARD_TABLE, "sequence table")
    if not isinstance(table, dict) or not isinstance(table.get("sequences"), list):
        raise DatasetError(shard / SHARD_TABLE, "expected an object with a 'sequences' list")
    rows = sum(int(r["num_frames"]) for r in table["sequences"])
    if rows != int(table.get("num_frames", -1)):
        raise DatasetError(
            shard / SHARD_TABLE,
            f"sequences hold {rows} frames, the table says {table.get('num_frames')}",
        )
    if not (shard / "frames" / "meta.json").is_file():
        raise DatasetError(shard, "no frames/ TensorDict")
    return table


class DatasetReader:
    """A dataset folder opened for reading: manifest, sequence records, memory-mapped frames.

    Attributes:
        root: the folder.
        manifest: the manifest dict.
        shards: the complete shard folders.
        sequences: every sequence record (:data:`~uniphys_rl.dataset.schema.SEQUENCE_FIELDS`)
            with ``"shard"``, the index of its shard in :attr:`shards`; in shard order.

    Frames are opened lazily and once per process (a DataLoader worker opens its own maps), so
    nothing is read into memory until it is indexed.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        self.shards = shard_dirs(self.root)
        self.sequences: list[dict] = []
        want = self.manifest.get("config_hash")
        for i, shard in enumerate(self.shards):
            table = read_shard_table(shard)
            if want is not None and table.get("config_hash") != want:
                raise DatasetError(
                    shard, "was collected with other settings than the manifest (config hash)"
                )
            self.sequences += [{**r, "shard": i} for r in table["sequences"]]
        self._maps: dict[int, TensorDict] = {}
        self._pid = os.getpid()

    @property
    def labels(self) -> list[str]:
        """The label vocabulary (index -> text)."""
        return list(self.manifest.get("labels", []))

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    def frames(self, shard: int) -> TensorDict:
        """The memory-mapped ``frames/`` TensorDict of shard ``shard`` (batch ``[num_frames]``)."""
        if os.getpid() != self._pid:  # a forked / spawned worker: open its own maps
            self._maps, self._pid = {}, os.getpid()
        td = self._maps.get(shard)
        if td is None:
            path = self.shards[shard] / "frames"
            try:
                td = TensorDict.load_memmap(path)
            except Exception as e:  # a damaged shard: name it
                raise DatasetError(path, f"unreadable frames ({type(e).__name__}: {e})") from None
            self._maps[shard] = td
        return td

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_maps"] = {}
        return state
