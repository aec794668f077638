"""A small in-memory dataset with the protocol of ``uniphys_rl.dataset.BehaviorClips``.

The states are real canonical states (:func:`uniphys_rl.behavior_state.canonical_state`) of the
synthetic walking clip of ``conftest.smooth_motion`` (forward travel, turning, every joint
moving), the latents smooth sinusoids; tokens are normalised with a :class:`Normalizer` fitted on
them, as the real dataset does. ``num_clips`` distinct windows are repeated ``repeat`` times so
that a handful of clips fills batches. Labels come from the hashed text encoder; every
``unlabelled_every``-th clip has no text (zeros, ``has_text`` False).
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from tensordict import TensorDict

from uniphys_rl.behavior import HashTextEncoder
from uniphys_rl.behavior_state import WINDOW_KEYS, Normalizer, canonical_state

LABELS = ("walk forward", "jog", "turn left", "kick")


@lru_cache(maxsize=8)
def _raw_tokens(num_clips: int, clip_len: int, stride: int, z_dim: int, seed: int) -> torch.Tensor:
    """``(num_clips, clip_len, z_dim + 366)`` raw (not normalised) tokens."""
    from conftest import smooth_motion

    from uniphys_rl.motion import MotionLib

    frames = (num_clips - 1) * stride + clip_len + 1
    lib = MotionLib.from_motions([smooth_motion(frames=frames + 4, seed=seed)])
    t = torch.arange(frames, dtype=torch.float32) / lib.fps
    st = lib.get_state(torch.zeros(frames, dtype=torch.long), t)
    starts = torch.arange(num_clips) * stride
    idx = starts[:, None] + torch.arange(clip_len + 1)[None]  # (N, T + 1)
    window = {k: st[k][idx] for k in WINDOW_KEYS}
    states = canonical_state(window)[:, 1:]  # s_{t+1} of token t
    g = torch.Generator().manual_seed(seed)
    freq = torch.rand(z_dim, generator=g) * 0.2 + 0.05
    phase = torch.rand(num_clips, 1, z_dim, generator=g) * 2 * math.pi
    steps = torch.arange(clip_len, dtype=torch.float32)[None, :, None]
    z = torch.sin(2 * math.pi * freq * steps + phase) * (1 + torch.arange(z_dim) / z_dim)
    return torch.cat((z, states), dim=-1)


class SyntheticClips:
    """``ds[i]`` -> ``TensorDict(tokens (T, D), text_emb (E,), has_text ())``, batch ``[]``.

    The constructor takes the arguments of ``BehaviorClips`` (``root`` names the dataset only)
    and a few of its own.
    """

    def __init__(
        self,
        root: str = "synthetic",
        clip_len: int = 8,
        stride: int = 4,
        split: str = "train",
        text_encoder: str = "hash",
        require_text: bool = False,
        *,
        num_clips: int = 4,
        repeat: int = 8,
        text_dim: int = 8,
        z_dim: int = 32,
        state_dim: int | None = None,
        unlabelled_every: int = 4,
        seed: int = 0,
    ) -> None:
        raw = _raw_tokens(num_clips, clip_len, stride, z_dim, seed)
        if state_dim is not None and state_dim != raw.shape[-1] - z_dim:  # a wrong-schema dataset
            raw = raw[..., : z_dim + state_dim]
        self.root = root
        self.raw = raw
        self.normalizer = Normalizer.fit(raw)
        self.tokens = self.normalizer.normalize(raw)
        labelled = [(i + 1) % unlabelled_every != 0 for i in range(num_clips)]
        if require_text:
            keep = [i for i, ok in enumerate(labelled) if ok]
            self.tokens, self.raw = self.tokens[keep], self.raw[keep]
            labelled = [True] * len(keep)
        enc = HashTextEncoder(dim=text_dim)
        labels = [LABELS[i % len(LABELS)] for i in range(len(labelled))]
        emb = enc.encode(labels)
        self.has_text = torch.tensor(labelled)
        self.text_emb = torch.where(self.has_text[:, None], emb, torch.zeros_like(emb))
        self.labels = [lab if ok else "" for lab, ok in zip(labels, labelled, strict=True)]
        self.repeat = repeat
        self.text_dim = text_dim
        self.schema = {
            "z_dim": z_dim,
            "state_dim": raw.shape[-1] - z_dim,
            "token_dim": raw.shape[-1],
            "text_dim": text_dim,
            "text_encoder": text_encoder,
            "clip_len": clip_len,
        }

    @property
    def num_clips(self) -> int:
        return self.tokens.shape[0]

    def __len__(self) -> int:
        return self.num_clips * self.repeat

    def __getitem__(self, i: int) -> TensorDict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        c = i % self.num_clips
        return TensorDict(
            {"tokens": self.tokens[c], "text_emb": self.text_emb[c], "has_text": self.has_text[c]},
            batch_size=[],
        )

    @property
    def num_tokens(self) -> int:
        return len(self) * self.tokens.shape[1]
