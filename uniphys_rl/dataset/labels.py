"""Text labels of a dataset: one vocabulary, segments in sequence frames, per-frame and per-clip picks.

Labels are stored as indices into the vocabulary of the manifest (``manifest["labels"]``, sorted
distinct texts of the source library); ``-1`` means no label. A source clip's label segments
(:class:`~uniphys_rl.motion.LabelSegment`, seconds) become *frame segments*
``[first, last, index]`` of the sequence (inclusive, frame ``i`` at ``i * dt`` seconds).

* :func:`frame_labels`: per frame, the shortest segment covering it (a BABEL frame label before
  the sequence label that spans the whole clip).
* :func:`clip_label`: per training clip, the segment that overlaps it most (ties: the shorter
  segment, then the lower index) -- one label per clip, chosen from the segments overlapping it.

Example:
    >>> segs = [[0, 99, 0], [10, 20, 1]]
    >>> frame_labels(segs, 25)[[5, 15, 24]].tolist()
    [0, 1, 0]
    >>> clip_label(segs, 12, 44)
    0
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch

from ..motion.clip import LabelSegment

__all__ = ["label_vocabulary", "frame_segments", "frame_labels", "clip_label"]

_EPS = 1e-6


def label_vocabulary(segments_per_clip: Iterable[Iterable[LabelSegment]]) -> list[str]:
    """The sorted distinct label texts of all clips."""
    return sorted({s.text for segs in segments_per_clip for s in segs})


def frame_segments(
    segments: Iterable[LabelSegment], vocab: dict[str, int], dt: float, num_frames: int
) -> list[list[int]]:
    """Label segments (seconds) -> ``[first, last, index]`` in frames ``0 .. num_frames - 1``.

    Frame ``i`` is at ``i * dt`` s; a segment covers the frames whose time lies in
    ``[start_s, end_s]``. Segments that cover no frame are left out.

    Raises:
        KeyError: a text missing from ``vocab``.
    """
    out = []
    for s in segments:
        first = max(0, math.ceil(s.start_s / dt - _EPS))
        last = min(num_frames - 1, math.floor(s.end_s / dt + _EPS))
        if first <= last:
            out.append([first, last, vocab[s.text]])
    return out


def frame_labels(segments: Sequence[Sequence[int]], num_frames: int) -> torch.Tensor:
    """``(num_frames,)`` int32: the index of the shortest segment covering each frame, or -1."""
    out = torch.full((num_frames,), -1, dtype=torch.int32)
    # longest first, so that shorter segments overwrite them; equal lengths: the first one wins
    order = sorted(range(len(segments)), key=lambda i: (segments[i][0] - segments[i][1], -i))
    for i in order:
        first, last, idx = segments[i]
        out[first : last + 1] = idx
    return out


def clip_label(segments: Sequence[Sequence[int]], first: int, last: int) -> int:
    """The label of frames ``first .. last``: the segment overlapping them most, or -1."""
    best, key = -1, None
    for a, b, idx in segments:
        overlap = min(b, last) - max(a, first) + 1
        if overlap <= 0:
            continue
        k = (-overlap, b - a, idx)
        if key is None or k < key:
            best, key = idx, k
    return best
