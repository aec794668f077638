"""The text-state-action-latent dataset (stage 5): its folder format, writer and training clips.

* :mod:`.schema`: folder layout, per-frame keys (:func:`frame_schema`), sequence records.
* :mod:`.writer`: :class:`DatasetWriter`, the one writer of a folder (atomic memmap shards,
  manifest, resume); :mod:`.lock`: :class:`FolderLock`.
* :mod:`.store`: :class:`DatasetReader`, the folder opened for reading (memory-mapped).
* :mod:`.labels`: label vocabulary, frame segments, per-frame and per-clip labels.
* :mod:`.tokens`: :func:`make_tokens`, frames -> behaviour tokens (dataset and controller).
* :mod:`.stats`: token normalisation statistics, saved in the dataset folder.
* :mod:`.clips`: :class:`BehaviorClips`, the ``torch.utils.data.Dataset`` of token clips.

The collection itself (TorchRL collectors tracking motions through the latent space) is the
top-level :mod:`collectors` package; ``recipes/collect.py`` runs it.
"""

from .clips import SPLITS, BehaviorClips, collate_clips
from .labels import clip_label, frame_labels, frame_segments, label_vocabulary
from .lock import FolderLock
from .schema import DATASET_FORMAT, DATASET_VERSION, DatasetError, frame_schema, schema_json
from .store import DatasetReader, read_manifest
from .tokens import make_tokens, token_dim
from .writer import FINAL_STATUSES, DatasetWriter, sequence_totals

__all__ = [
    "BehaviorClips",
    "collate_clips",
    "SPLITS",
    "DatasetReader",
    "read_manifest",
    "DatasetWriter",
    "FINAL_STATUSES",
    "sequence_totals",
    "FolderLock",
    "DatasetError",
    "DATASET_FORMAT",
    "DATASET_VERSION",
    "frame_schema",
    "schema_json",
    "make_tokens",
    "token_dim",
    "label_vocabulary",
    "frame_segments",
    "frame_labels",
    "clip_label",
]
