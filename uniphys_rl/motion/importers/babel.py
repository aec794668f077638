"""BABEL action labels (``train.json``, ``val.json``, ``extra_*.json``) -> label segments.

A BABEL file is a JSON object keyed by sequence id; each sequence names the AMASS file it
annotates (``feat_p``, e.g. ``"CMU/CMU/07/07_05_poses.npz"``), its duration ``dur`` (s), a
whole-sequence annotation ``seq_ann`` and an optional per-segment annotation ``frame_ann``
(``null`` when absent). Each annotation has ``labels``: ``{raw_label, proc_label, start_t,
end_t, ...}``; ``seq_ann`` labels carry no times and cover the whole sequence.

Example:
    >>> by_path = load_babel("babel_v1.0_release/train.json")  # doctest: +SKIP
    >>> labels = babel_labels_for(by_path, "/data/amass/CMU/07/07_05_poses.npz")  # doctest: +SKIP
    >>> motion = load_amass("/data/amass/CMU/07/07_05_poses.npz", labels=labels)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from pathlib import Path, PurePosixPath

from ..clip import LabelSegment, MotionError
from .jsonio import read_json

__all__ = ["load_babel", "babel_labels_for", "amass_key"]

_STEM_SUFFIXES = ("_poses", "_stageii", "_stagei")


def amass_key(path) -> tuple[str, ...]:
    """Path components of an AMASS file for matching: ``/``-separated, lower case, the file
    stem without ``.npz`` and without ``_poses`` / ``_stageii`` (SMPL-H and SMPL-X releases)."""
    parts = [p for p in PurePosixPath(str(path).replace("\\", "/")).parts if p not in ("/", ".")]
    if not parts:
        return ()
    stem = parts[-1]
    if stem.lower().endswith(".npz"):
        stem = stem[:-4]
    for suffix in _STEM_SUFFIXES:
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    return tuple(p.lower() for p in (*parts[:-1], stem))


def _number(value, what: str, path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MotionError(path, f"{what} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise MotionError(path, f"{what} must be finite, got {value!r}")
    return x


def _label_text(label: dict, field: str, where: str, path) -> str:
    text = label.get(field) or label.get("raw_label") or label.get("proc_label")
    if not isinstance(text, str) or not text.strip():
        raise MotionError(path, f"{where}: a label without text")
    return " ".join(text.split())


def _labels(ann, where: str, path) -> list:
    if ann is None:
        return []
    if not isinstance(ann, dict) or not isinstance(ann.get("labels"), list):
        raise MotionError(path, f"{where} must be an object with a `labels` list")
    for lab in ann["labels"]:
        if not isinstance(lab, dict):
            raise MotionError(path, f"{where}: each label must be an object, got {lab!r}")
    return ann["labels"]


def _sequence(sid: str, seq, path, text_field: str, seq_labels: str):
    where = f"sequence {sid}"
    if not isinstance(seq, dict):
        raise MotionError(path, f"{where} must be an object")
    feat_p = seq.get("feat_p")
    if not isinstance(feat_p, str) or not feat_p:
        raise MotionError(path, f"{where} has no `feat_p` (the AMASS file it annotates)")
    if "dur" not in seq:
        raise MotionError(path, f"{where} has no `dur`")
    dur = _number(seq["dur"], f"{where} `dur`", path)
    if dur < 0:
        raise MotionError(path, f"{where} `dur` is negative ({dur})")
    segs: list[LabelSegment] = []
    for lab in _labels(seq.get("frame_ann"), f"{where} frame_ann", path):
        text = _label_text(lab, text_field, f"{where} frame_ann", path)
        s = _number(lab.get("start_t"), f"{where} label {text!r} start_t", path)
        e = _number(lab.get("end_t"), f"{where} label {text!r} end_t", path)
        if e < s:
            raise MotionError(path, f"{where} label {text!r} ends ({e}) before it starts ({s})")
        segs.append(LabelSegment(max(s, 0.0), min(e, dur), text))
    if seq_labels == "always" or (seq_labels == "fallback" and not segs):
        for lab in _labels(seq.get("seq_ann"), f"{where} seq_ann", path):
            text = _label_text(lab, text_field, f"{where} seq_ann", path)
            segs.append(LabelSegment(0.0, dur, text))
    segs.sort(key=lambda sg: (sg.start_s, sg.end_s))
    return feat_p, segs


def load_babel(
    path, *, text: str = "raw", seq_labels: str = "fallback"
) -> dict[str, list[LabelSegment]]:
    """Read a BABEL JSON file.

    Args:
        path: a BABEL release file.
        text: ``"raw"`` (the annotator's words) or ``"proc"`` (BABEL's processed label) as the
            segment text; the other is used when one is empty.
        seq_labels: when to add the whole-sequence ``seq_ann`` labels: ``"fallback"`` (only for
            sequences without ``frame_ann``), ``"always"`` or ``"never"``.

    Returns:
        ``{feat_p: [LabelSegment, ...]}`` keyed by the AMASS path as written in the file,
        segments sorted by start time and clipped to ``[0, dur]``.

    Raises:
        MotionError: unreadable / not JSON / not BABEL's layout, naming the file and sequence.
    """
    if text not in ("raw", "proc"):
        raise ValueError(f"text must be 'raw' or 'proc', got {text!r}")
    if seq_labels not in ("fallback", "always", "never"):
        raise ValueError(f"seq_labels must be fallback/always/never, got {seq_labels!r}")
    path = Path(path)
    doc = read_json(path)
    if not isinstance(doc, dict) or not doc:
        raise MotionError(path, "expected a JSON object of BABEL sequences keyed by id")
    field = f"{text}_label"
    out: dict[str, list[LabelSegment]] = {}
    for sid, seq in doc.items():
        feat_p, segs = _sequence(str(sid), seq, path, field, seq_labels)
        out.setdefault(feat_p, []).extend(segs)
    return out


def babel_labels_for(
    labels_by_path: dict[str, list[LabelSegment]], amass_path, min_parts: int = 2
) -> list[LabelSegment]:
    """The BABEL segments of an AMASS file, matched by the longest common path suffix.

    BABEL's ``feat_p`` (``"CMU/CMU/07/07_05_poses.npz"``) and a local path
    (``"/data/amass/CMU/07/07_05_poses.npz"`` or an SMPL-X ``..._stageii.npz``) share their
    last components; at least ``min_parts`` of them (file stem and folder by default) must
    match. Returns ``[]`` when no sequence matches.

    Raises:
        MotionError: several BABEL sequences match equally well (ambiguous).
    """
    key = amass_key(amass_path)
    best, best_n = [], 0
    for feat_p in labels_by_path:
        other = amass_key(feat_p)
        n = 0
        while n < min(len(key), len(other)) and key[-1 - n] == other[-1 - n]:
            n += 1
        if n < min_parts or n < best_n:
            continue
        if n > best_n:
            best, best_n = [feat_p], n
        else:
            best.append(feat_p)
    if len(best) > 1:
        raise MotionError(amass_path, f"ambiguous BABEL match: {', '.join(sorted(best))}")
    return list(labels_by_path[best[0]]) if best else []
