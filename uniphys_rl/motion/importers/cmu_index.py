"""The CMU motion-capture index (``cmu-mocap-index-text.txt``): one description per clip.

The file (B. Hahne's compilation) has a free-text header, ``Subject #N (...)`` headings and one
line per clip: ``<subject>_<trial><TAB><description>``, e.g. ``02_03\trun/jog``. It is UTF-8
with curly quotes; other encodings and stray bytes are tolerated. ``Unknown`` descriptions mean
that CMU gives none.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..clip import LabelSegment, MotionError

__all__ = ["load_cmu_index", "cmu_labels", "normalize_text"]

_CLIP_LINE = re.compile(r"^\s*(\d{1,3})_(\d{1,3})\s+(.*\S)?\s*$")
_PUNCT = str.maketrans(
    {
        "\u2018": "'",
        "\u2019": "'",
        "\u201c": '"',
        "\u201d": '"',
        "\u2013": "-",
        "\u2014": "-",
        "\u00a0": " ",
        "\ufffd": "",
    }
)


def normalize_text(text: str) -> str:
    """Plain-ASCII quotes and dashes, single spaces."""
    return " ".join(text.translate(_PUNCT).split())


def _clip_id(subject: str, trial: str) -> str:
    return f"{int(subject):02d}_{int(trial):02d}"


def load_cmu_index(path: str | Path) -> dict[str, str]:
    """Clip id (``"02_03"``) -> description (``"run/jog"``); ``""`` where CMU gives none.

    Raises:
        MotionError: naming the file, when it cannot be read or lists no clips.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise MotionError(path, f"cannot read: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("cp1252", errors="replace")
    index: dict[str, str] = {}
    for line in text.splitlines():
        match = _CLIP_LINE.match(line)
        if not match:
            continue
        desc = normalize_text(match.group(3) or "")
        index[_clip_id(match.group(1), match.group(2))] = "" if desc.lower() == "unknown" else desc
    if not index:
        raise MotionError(path, "no clip lines ('<subject>_<trial><TAB><description>') found")
    return index


def cmu_labels(clip_id: str, duration_s: float, index: dict[str, str]) -> list[LabelSegment]:
    """One label segment over the whole clip from its CMU description (none if unknown).

    ``clip_id`` may be a file stem or name such as ``"2_3"`` or ``"02_03.bvh"``.
    """
    match = re.match(r"^(\d{1,3})_(\d{1,3})", Path(str(clip_id)).name)
    if not match:
        return []
    desc = index.get(_clip_id(match.group(1), match.group(2)), "")
    return [LabelSegment(0.0, float(duration_s), desc)] if desc else []
