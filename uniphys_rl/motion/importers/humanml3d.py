"""HumanML3D caption files (``texts/<id>.txt``) -> label segments.

One caption per line, ``#``-separated: ``caption#tokens#start#end`` with ``tokens`` the
part-of-speech-tagged words (``a/DET man/NOUN ...``) and ``start`` / ``end`` in seconds from
the clip's first frame. ``0.0#0.0`` (or NaN) means the caption covers the whole clip.
The clip is HumanML3D's, itself a crop of an AMASS file (``index.csv`` gives the crop), so
times are relative to that crop's start.

Example:
    >>> labels = load_humanml3d_text("HumanML3D/texts/000021.txt", duration_s=7.2)  # doctest: +SKIP
    >>> labels[0].text  # doctest: +SKIP
    'a person walks forward and turns around.'
"""

from __future__ import annotations

import math
from pathlib import Path

from ..clip import LabelSegment, MotionError

__all__ = ["load_humanml3d_text"]


def _time(field: str, what: str, path, lineno: int) -> float:
    try:
        return float(field)
    except ValueError:
        raise MotionError(
            path, f"line {lineno}: {what} {field.strip()!r} is not a number"
        ) from None


def load_humanml3d_text(path, duration_s: float | None = None) -> list[LabelSegment]:
    """Read one HumanML3D caption file.

    Args:
        path: the ``.txt`` file.
        duration_s: the clip's duration; whole-clip captions end there and timed ones are
            clipped to it. Without it, whole-clip captions get ``end_s = -1.0``, the
            project's "to the end of the clip" mark that every importer's ``labels=``
            argument and :class:`~uniphys_rl.motion.importers.LabelIndex` resolve.

    Returns:
        One :class:`LabelSegment` per caption, in file order.

    Raises:
        MotionError: unreadable or empty file, a line without the four fields, bad times.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise MotionError(path, f"cannot read: {err}") from None
    whole_end = -1.0 if duration_s is None else float(duration_s)
    out: list[LabelSegment] = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        parts = line.split("#")
        if len(parts) < 4:
            raise MotionError(
                path, f"line {lineno}: expected caption#tokens#start#end, got {len(parts)} fields"
            )
        caption = " ".join("#".join(parts[:-3]).split())
        if not caption:
            raise MotionError(path, f"line {lineno}: empty caption")
        start = _time(parts[-2], "start", path, lineno)
        end = _time(parts[-1], "end", path, lineno)
        if math.isinf(start) or math.isinf(end):
            raise MotionError(path, f"line {lineno}: infinite time")
        if math.isnan(start) or math.isnan(end) or (start == 0.0 and end == 0.0):
            start, end = 0.0, whole_end
        elif end < start or start < 0:
            raise MotionError(path, f"line {lineno}: bad times start={start} end={end}")
        elif duration_s is not None:
            start, end = min(start, duration_s), min(end, duration_s)
        out.append(LabelSegment(start, end, caption))
    if not out:
        raise MotionError(path, "no captions")
    return out
