"""The behaviour model's training data: load the clip dataset of a run, check that it fits the
network, batch it, and shard a seeded shuffle over processes (resumable mid-epoch).

The dataset class is pluggable (``data.dataset``, default
:class:`uniphys_rl.dataset.BehaviorClips`); what the trainer needs of it is a ``.schema`` dict,
a ``.normalizer`` and items with :data:`CLIP_KEYS`.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import TYPE_CHECKING

import torch
from torch import Tensor
from torch.utils.data import DistributedSampler, Sampler

from .. import config as config_lib
from ..behavior_state import Normalizer

if TYPE_CHECKING:
    from .train import DataCfg, UniPhysTrainCfg

__all__ = [
    "CLIP_KEYS",
    "load_dataset",
    "check_dataset",
    "collate_clips",
    "dataset_name",
    "EpochSampler",
]

CLIP_KEYS = ("tokens", "text_emb", "has_text")
"""What each clip of the dataset holds: ``tokens (T, 398)``, ``text_emb (D,)``, ``has_text ()``."""


def load_dataset(cfg: DataCfg):
    """The training clips of ``cfg`` (memory-mapped by the dataset class)."""
    factory = config_lib.import_object(cfg.dataset, "data.dataset")
    return factory(
        cfg.root,
        clip_len=cfg.clip_len,
        stride=cfg.stride,
        split=cfg.split,
        text_encoder=cfg.text_encoder,
        require_text=cfg.require_text,
    )


def dataset_name(dataset) -> str:
    root = getattr(dataset, "root", None)
    return f"dataset {root}" if root is not None else f"dataset {type(dataset).__name__}"


def check_dataset(dataset, cfg: UniPhysTrainCfg) -> None:
    """Refuse a dataset whose schema does not fit the network of ``cfg``.

    Raises:
        ConfigError: naming every mismatch (state, latent, token or text sizes, clip length,
            text encoder, normaliser size, too few clips for one batch).
    """
    where = dataset_name(dataset)
    schema = getattr(dataset, "schema", None)
    if not isinstance(schema, Mapping):
        raise config_lib.ConfigError(f"{where}: has no .schema dict (z_dim, state_dim, ...)")
    m = cfg.model
    problems = []
    for key, name, want in (
        ("z_dim", "model.z_dim", m.z_dim),
        ("state_dim", "model.state_dim", m.state_dim),
        ("token_dim", "model.z_dim + model.state_dim", m.token_dim),
        ("text_dim", "model.text_dim", m.text_dim),
    ):
        if schema.get(key) != want:
            problems.append(f"its {key} is {schema.get(key)!r} but {name} is {want}")
    clip_len = schema.get("clip_len")
    if not isinstance(clip_len, int) or clip_len > m.max_len:
        problems.append(f"its clip_len {clip_len!r} is more than model.max_len {m.max_len}")
    encoder = str(schema.get("text_encoder", "")).lower()
    if encoder != cfg.data.text_encoder.lower():
        problems.append(
            f"its text embeddings are from {schema.get('text_encoder')!r} but data.text_encoder "
            f"is {cfg.data.text_encoder!r}"
        )
    norm = getattr(dataset, "normalizer", None)
    if not isinstance(norm, Normalizer) or norm.dim != m.token_dim:
        have = norm.dim if isinstance(norm, Normalizer) else None
        problems.append(f"its normalizer has {have} dims, the tokens {m.token_dim}")
    if len(dataset) < cfg.batch_size:
        problems.append(f"it has {len(dataset)} clips, fewer than one batch ({cfg.batch_size})")
    if problems:
        raise config_lib.ConfigError(f"{where} does not fit this run: " + "; ".join(problems))


def collate_clips(items) -> dict[str, Tensor]:
    """Clips -> a batch: ``tokens (B, T, 398)``, ``text_emb (B, D)``, ``has_text (B,)``.

    ``items`` is a list of clips (TensorDicts or mappings with :data:`CLIP_KEYS`), or one
    already batched TensorDict (a dataset with ``__getitems__``).
    """
    if not isinstance(items, list | tuple):
        return {k: items[k] for k in CLIP_KEYS}
    return {k: torch.stack([torch.as_tensor(it[k]) for it in items]) for k in CLIP_KEYS}


class EpochSampler(Sampler[int]):
    """This process's share of a seeded shuffle (:class:`DistributedSampler`, one permutation
    per epoch), which can start part-way into an epoch (to resume)."""

    def __init__(self, dataset, world: int, rank: int, seed: int) -> None:
        self.base = DistributedSampler(
            dataset, num_replicas=world, rank=rank, shuffle=True, seed=seed, drop_last=True
        )
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.base.set_epoch(epoch)
        self.skip = skip

    def __iter__(self):
        return itertools.islice(iter(self.base), self.skip, None)

    def __len__(self) -> int:
        return max(len(self.base) - self.skip, 0)
