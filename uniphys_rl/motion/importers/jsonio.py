"""Reading JSON motion and label files with one-line errors naming the file."""

from __future__ import annotations

import json
from pathlib import Path

from ..clip import MotionError

__all__ = ["read_json"]


def read_json(path: str | Path):
    """The parsed JSON document of ``path``.

    Raises:
        MotionError: unreadable, not UTF-8, empty, or not valid JSON (with the line).
    """
    path = Path(path)
    try:
        raw = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise MotionError(path, f"cannot read: {err}") from None
    if not raw.strip():
        raise MotionError(path, "empty file")
    try:
        return json.loads(raw)
    except json.JSONDecodeError as err:
        raise MotionError(path, f"not valid JSON ({err.msg} at line {err.lineno})") from None
