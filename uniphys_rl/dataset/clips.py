"""``BehaviorClips``: the collected dataset as training clips of ``T`` behaviour tokens.

A clip is a window of ``T + 1`` recorded frames of one sequence, starting every ``stride``
frames, inside the sequence's *valid* frames (those before a tracking failure; a sequence shorter
than ``T + 1`` valid frames gives no clip). Its tokens are
:func:`~uniphys_rl.dataset.tokens.make_tokens` of the window (canonical frame = the window's first
frame), normalised with the statistics of the train split (for ``"train"`` and ``"val"``; of the
split itself for ``"failed"`` and ``"all"``) (:mod:`~uniphys_rl.dataset.stats`, saved in the
dataset folder). Its text is one label, the segment overlapping the window most
(:func:`~uniphys_rl.dataset.labels.clip_label`), embedded by the text encoder.

Splits: ``"train"`` the successfully tracked sequences (minus ``"val"``), ``"val"`` a
deterministic ``val_fraction`` of them (by a hash of the motion name), ``"failed"`` the
sequences that were not tracked to their end, ``"all"`` every sequence.

Frames stay memory-mapped: an item reads its ``T + 1`` rows; nothing else is loaded.

Example:
    >>> from torch.utils.data import DataLoader
    >>> ds = BehaviorClips("runs/dataset", clip_len=32, stride=8)  # doctest: +SKIP
    >>> ds[0]["tokens"].shape, ds.schema["token_dim"]  # doctest: +SKIP
    (torch.Size([32, 398]), 398)
    >>> batch = next(iter(DataLoader(ds, 64, shuffle=True, collate_fn=collate_clips)))  # doctest: +SKIP
    >>> batch["tokens"].shape, batch["text_emb"].shape, batch["has_text"].shape  # doctest: +SKIP
    (torch.Size([64, 32, 398]), torch.Size([64, 384]), torch.Size([64]))
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch.utils.data import Dataset

from ..behavior.text import TextEncoder, make_text_encoder
from ..behavior_state import STATE_DIM, WINDOW_KEYS
from .labels import clip_label
from .schema import DatasetError
from .stats import load_or_fit_normalizer, stats_key
from .store import DatasetReader
from .tokens import make_tokens

__all__ = ["BehaviorClips", "collate_clips", "SPLITS"]

SPLITS = ("train", "val", "failed", "all")
_WINDOW = [("sim", k) for k in WINDOW_KEYS]


def _is_val(name: str, fraction: float) -> bool:
    h = int.from_bytes(hashlib.blake2b(name.encode(), digest_size=8).digest(), "little")
    return h / 2**64 < fraction


def _in_split(rec: dict, split: str, val_fraction: float) -> bool:
    ok = rec["status"] == "success"
    if split == "all":
        return True
    if split == "failed":
        return not ok
    val = _is_val(rec["motion"], val_fraction)
    return ok and (val if split == "val" else not val)


class BehaviorClips(Dataset):
    """Clips of ``clip_len`` tokens from a collected dataset folder.

    Args:
        root: the dataset folder (``recipes/collect.py --out``).
        clip_len: ``T`` tokens per clip (``T + 1`` frames).
        stride: frames between the starts of consecutive clips of a sequence.
        split: one of :data:`SPLITS`.
        text_encoder: a name for :func:`~uniphys_rl.behavior.text.make_text_encoder`
            (``"minilm"``, ``"hash"``...) or an encoder instance.
        require_text: drop the clips that no label overlaps.
        val_fraction: share of the successful sequences held out as ``"val"``.
        std_floor: least std of the token statistics.
        max_fit_clips: clips the statistics are fitted on at most.

    Item ``i`` (:class:`~tensordict.TensorDict`, batch ``[]``): ``"tokens" (T, Z + 366)`` float32,
    normalised; ``"text_emb" (D,)`` float32 (zeros without a label); ``"has_text"`` bool.

    Attributes:
        normalizer: the token :class:`~uniphys_rl.behavior_state.Normalizer` (``Z + 366``),
            fitted on the train split (for ``"train"`` and ``"val"``; on the split itself for
            ``"failed"`` and ``"all"``), saved as :attr:`stats_path` in the dataset folder.
        schema: ``z_dim``, ``state_dim``, ``token_dim``, ``text_dim``, ``text_encoder``,
            ``clip_len``, ``stride``, ``fps``.
        text_dim: the text embedding size.
        labels: the label text of each clip (``""`` without one).
        sequences: the sequence records of the split.
        reader: the :class:`~uniphys_rl.dataset.DatasetReader` of the folder.
        text_encoder: the encoder that embedded the labels (not pickled: the embeddings are).

    Raises:
        DatasetError: not a dataset folder, or a damaged one (the message names the file).
        TextEncoderUnavailableError: the text encoder cannot be loaded here.
    """

    def __init__(
        self,
        root: str | Path,
        clip_len: int = 32,
        stride: int = 8,
        split: str = "train",
        text_encoder: str | TextEncoder = "minilm",
        require_text: bool = False,
        val_fraction: float = 0.0,
        std_floor: float = 1e-2,
        max_fit_clips: int = 50_000,
    ):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if clip_len < 1 or stride < 1:
            raise ValueError(f"clip_len and stride must be >= 1, got {clip_len}, {stride}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.root = Path(root)
        self.reader = DatasetReader(root)
        self.clip_len, self.stride, self.split = clip_len, stride, split
        self.fps = self.reader.fps
        vocab = self.reader.labels
        try:
            self.z_dim = int(self.reader.manifest["schema"]["frames"]["z"]["shape"][0])
        except (KeyError, IndexError, TypeError, ValueError):
            raise DatasetError(
                self.root / "manifest.json", "has no schema.frames.z shape (not collected?)"
            ) from None
        self.sequences = [r for r in self.reader.sequences if _in_split(r, split, val_fraction)]
        self._shard, self._row, self._label = self._index(self.sequences, require_text)

        enc = make_text_encoder(text_encoder) if isinstance(text_encoder, str) else text_encoder
        self.text_encoder = enc
        self.text_dim = int(enc.dim)
        used = sorted({int(i) for i in self._label.tolist() if i >= 0})
        self._text = torch.zeros(len(vocab) + 1, self.text_dim)  # last row: no label
        if used:
            self._text[used] = enc.encode([vocab[i] for i in used])
        self.labels = [vocab[i] if i >= 0 else "" for i in self._label.tolist()]

        # statistics of the train split (also for val); a model trained on "all" / "failed"
        # clips is normalised with that split's own statistics
        fit_split = "train" if split in ("train", "val") else split
        train = [r for r in self.reader.sequences if _in_split(r, fit_split, val_fraction)]
        key = stats_key(
            train=sorted(r["seq"] for r in train),
            config_hash=self.reader.manifest.get("config_hash"),
            clip_len=clip_len,
            stride=stride,
            std_floor=std_floor,
            max_fit_clips=max_fit_clips,
        )
        self.normalizer, self.stats_path = load_or_fit_normalizer(
            self.root,
            clip_len,
            stride,
            key,
            lambda: self._fit_batches(train, max_fit_clips),
            std_floor=std_floor,
            split=fit_split,
        )
        self.schema = {
            "z_dim": self.z_dim,
            "state_dim": STATE_DIM,
            "token_dim": self.z_dim + STATE_DIM,
            "text_dim": self.text_dim,
            "text_encoder": getattr(enc, "name", type(enc).__name__),
            "clip_len": clip_len,
            "stride": stride,
            "fps": self.fps,
        }

    # ------------------------------------------------------------------ index
    def _index(self, sequences: list[dict], require_text: bool):
        t = self.clip_len
        shards, rows, labels = [], [], []
        for r in sequences:
            n = int(r["valid_frames"])
            for s in range(0, n - t, self.stride):  # frames s .. s + t must be valid
                lab = clip_label(r.get("labels", []), s, s + t)
                if require_text and lab < 0:
                    continue
                shards.append(r["shard"])
                rows.append(r["start"] + s)
                labels.append(lab)
        return (
            torch.tensor(shards, dtype=torch.long),
            torch.tensor(rows, dtype=torch.long),
            torch.tensor(labels, dtype=torch.long),
        )

    def _fit_batches(self, train: list[dict], max_clips: int) -> Iterator[torch.Tensor]:
        shards, rows, _ = self._index(train, require_text=False)
        if shards.numel() > max_clips:
            pick = torch.linspace(0, shards.numel() - 1, max_clips).round().long()
            shards, rows = shards[pick], rows[pick]
        for i in range(0, shards.numel(), 256):
            yield self._tokens(shards[i : i + 256], rows[i : i + 256])

    def _tokens(self, shards: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Raw tokens ``(b, T, D)`` of the clips starting at ``rows`` of ``shards``."""
        t = self.clip_len
        out = torch.empty(rows.numel(), t, self.z_dim + STATE_DIM)
        offs = torch.arange(t + 1)
        for s in shards.unique().tolist():
            sel = (shards == s).nonzero().squeeze(-1)
            idx = (rows[sel, None] + offs).reshape(-1)
            fr = self.reader.frames(s).select("z", *_WINDOW)[idx].reshape(sel.numel(), t + 1)
            window = {k: fr["sim", k].as_subclass(torch.Tensor) for k in WINDOW_KEYS}
            out[sel] = make_tokens(fr["z"].as_subclass(torch.Tensor), window)
        return out

    # ------------------------------------------------------------------ Dataset
    def __len__(self) -> int:
        return int(self._row.numel())

    def __getitem__(self, i: int) -> TensorDict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"clip {i} out of range ({len(self)} clips)")
        return self.__getitems__([i % len(self)])[0]

    def __getitems__(self, indices: Sequence[int]) -> TensorDict:
        """Clips ``indices`` as one TensorDict batch ``[len(indices)]`` (a DataLoader with
        ``collate_fn=collate_clips`` fetches whole batches through this)."""
        idx = torch.as_tensor(list(indices), dtype=torch.long)
        tokens = self.normalizer.normalize(self._tokens(self._shard[idx], self._row[idx]))
        lab = self._label[idx]
        has = lab >= 0
        return TensorDict(
            {"tokens": tokens, "text_emb": self._text[torch.where(has, lab, -1)], "has_text": has},
            batch_size=[idx.numel()],
        )

    def __getstate__(self) -> dict:
        # DataLoader workers get the index, the embeddings and the paths: not the text model
        return {**self.__dict__, "text_encoder": None}

    # ------------------------------------------------------------------ info
    def clip_info(self, i: int) -> dict:
        """Where clip ``i`` comes from: its sequence record, first frame and label text."""
        row, shard = int(self._row[i]), int(self._shard[i])
        for r in self.sequences:
            if r["shard"] == shard and r["start"] <= row < r["start"] + r["num_frames"]:
                return {"sequence": r, "first_frame": row - r["start"], "label": self.labels[i]}
        raise IndexError(i)

    @property
    def num_tokens(self) -> int:
        """Tokens of the split's sequences (one per step before a failure), windows not counted
        twice."""
        return sum(max(int(r["valid_frames"]) - 1, 0) for r in self.sequences)

    @property
    def hours(self) -> float:
        """Duration of the split's valid frames (h)."""
        return sum(int(r["valid_frames"]) for r in self.sequences) / self.fps / 3600.0

    def __repr__(self) -> str:
        return (
            f"BehaviorClips({str(self.root)!r}, split={self.split!r}, {len(self)} clips of "
            f"{self.clip_len} tokens, {len(self.sequences)} sequences, {self.hours:.2f} h, "
            f"text={self.schema['text_encoder']})"
        )


def collate_clips(batch: Sequence[TensorDictBase] | TensorDictBase) -> TensorDictBase:
    """A DataLoader ``collate_fn``: stack items, or pass a batch from ``__getitems__`` through."""
    if isinstance(batch, TensorDictBase):
        return batch
    return torch.stack(list(batch))
