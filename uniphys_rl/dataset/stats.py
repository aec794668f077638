"""Token normalisation statistics, fitted once per split and saved in the dataset folder.

``DATASET/stats/tokens_T{clip_len}_stride{stride}_{key}.pt`` holds a
:class:`~uniphys_rl.behavior_state.Normalizer` state dict and what it was fitted on; ``key`` is a
hash of that (the sequences fitted on, clip length, stride, std floor, clip budget), so statistics of
a dataset that grew (a resumed collection) or of other clip settings are never reused. Fitting
streams token batches (float64 pairwise merge), so a dataset larger than memory is fine; with
more than ``max_clips`` train clips, an evenly spaced subset of them is used.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import torch

from ..behavior_state import Normalizer
from .schema import DatasetError

__all__ = ["stats_key", "load_or_fit_normalizer", "STATS_DIR"]

STATS_DIR = "stats"


def stats_key(**what) -> str:
    """A short hash of JSON-able ``what``."""
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def load_or_fit_normalizer(
    root: str | Path,
    clip_len: int,
    stride: int,
    key: str,
    batches: Callable[[], Iterable[torch.Tensor]],
    std_floor: float = 1e-2,
    split: str = "train",
) -> tuple[Normalizer, Path]:
    """The saved statistics for ``key``, or fit them on ``batches()`` and save them.

    Args:
        root: the dataset folder.
        clip_len, stride: part of the file name (readability; ``key`` already covers them).
        key: :func:`stats_key` of everything the statistics depend on.
        batches: yields ``(..., D)`` token batches of the train split (not normalised).
        std_floor: see :class:`Normalizer`.
        split: the split the batches come from (for the error message).

    Returns:
        the normaliser and its file. A read-only folder gets a warning and in-memory statistics.
    """
    path = Path(root) / STATS_DIR / f"tokens_T{clip_len}_stride{stride}_{key}.pt"
    if path.is_file():
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
            if saved.get("key") == key:
                return Normalizer.from_state_dict(saved), path
        except Exception as e:  # a damaged file is refitted, and said so
            warnings.warn(f"{path}: unreadable statistics ({e}); fitting them again", stacklevel=2)
    try:
        norm = Normalizer.fit(batches(), std_floor=std_floor)
    except ValueError:
        raise DatasetError(
            root, f"no {split} clips of {clip_len} tokens to fit the token statistics on"
        ) from None
    payload = {**{k: v.cpu() for k, v in norm.state_dict().items()}, "key": key}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        os.close(fd)
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except OSError as e:
        warnings.warn(
            f"{path}: cannot save the token statistics ({e}); kept in memory", stacklevel=2
        )
    return norm, path
