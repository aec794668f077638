"""Importers: files of other formats -> :class:`~uniphys_rl.motion.clip.Motion`.

=============  ==========================================  =====================================
extension      format                                      loader
=============  ==========================================  =====================================
``.npz``       AMASS (SMPL 72, SMPL-H 156, SMPL-X 165)      :func:`.amass.load_amass`
``.bvh``       BVH, CMU 31-joint skeleton (and aliases)    :func:`.bvh.load_bvh`
``.npy``       poselib ``SkeletonMotion`` (AMP humanoid)    :func:`.poselib.load_poselib`
``.txt``       DeepMimic motion (JSON ``Frames``)          :func:`.deepmimic.load_deepmimic`
=============  ==========================================  =====================================

Label files (``load_labels``): BABEL ``.json``, HumanML3D text folders or files, and the CMU
index text (``cmu-mocap-index-text.txt``). A CMU index lying beside ``.bvh`` files is used for
them automatically.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Iterable
from pathlib import Path

from ..clip import LabelSegment, Motion, MotionError
from .babel import amass_key

__all__ = ["MOTION_EXTENSIONS", "load_motion", "find_motion_files", "load_labels", "LabelIndex"]

MOTION_EXTENSIONS: dict[str, tuple[str, str]] = {
    ".npz": ("amass", "load_amass"),
    ".bvh": ("bvh", "load_bvh"),
    ".npy": ("poselib", "load_poselib"),
    ".txt": ("deepmimic", "load_deepmimic"),
}
CMU_INDEX_NAME = "cmu-mocap-index-text.txt"


def _loader(ext: str) -> Callable[..., Motion]:
    mod, fn = MOTION_EXTENSIONS[ext]
    return getattr(importlib.import_module(f"{__name__}.{mod}"), fn)


def _looks_like_deepmimic(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(256).lstrip()
    except OSError:
        return False
    return head.startswith(b"{")


def find_motion_files(sources: Iterable[str | Path]) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Expand files and folders into motion files.

    Returns:
        ``(files, rejected)``: motion files in a stable order, and ``(path, reason)`` for named
        files that cannot be motions (unknown extension, missing). Inside folders, files of other
        types and ``.txt`` files that are not DeepMimic JSON (readmes, label files) are skipped.
    """
    files: list[Path] = []
    rejected: list[tuple[Path, str]] = []
    for src in sources:
        p = Path(src)
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if not f.is_file() or f.suffix.lower() not in MOTION_EXTENSIONS:
                    continue
                if f.suffix.lower() == ".txt" and not _looks_like_deepmimic(f):
                    continue
                files.append(f)
        elif p.is_file():
            if p.suffix.lower() in MOTION_EXTENSIONS:
                files.append(p)
            else:
                known = ", ".join(MOTION_EXTENSIONS)
                rejected.append((p, f"unknown extension {p.suffix or '(none)'!r} (known: {known})"))
        else:
            rejected.append((p, "no such file or folder"))
    return files, rejected


class LabelIndex:
    """Text labels from label files, looked up by motion file path.

    Keys are matched on their last path components (case-insensitive, without extension and
    without AMASS's ``_poses`` / ``_stageii``), longest match first: BABEL's
    ``CMU/CMU/07/07_05_poses.npz`` labels a local ``.../CMU/07/07_05_stageii.npz``, a HumanML3D
    caption file ``000123.txt`` labels any ``000123.*``. The CMU index labels ``.bvh`` clips by id.
    """

    def __init__(self) -> None:
        self._segments: dict[tuple[str, ...], list[LabelSegment]] = {}
        self._by_suffix: dict[tuple[str, ...], set[tuple[str, ...]]] = {}
        self.cmu: dict[str, str] = {}

    def __len__(self) -> int:
        return len(self._segments) + len(self.cmu)

    def add(self, key: str, segments: list[LabelSegment]) -> None:
        k = amass_key(_strip_ext(key))
        self._segments.setdefault(k, []).extend(segments)
        for i in range(len(k)):
            self._by_suffix.setdefault(k[i:], set()).add(k)

    def lookup(self, path: Path, duration_s: float) -> list[LabelSegment]:
        """Segments for a motion file (``[]`` if none); a segment ending at -1 lasts to the end.

        Raises:
            MotionError: several label entries match the file equally well.
        """
        k = amass_key(Path(path).with_suffix(""))
        for i in range(len(k)):
            found = self._by_suffix.get(k[i:])
            if found:
                if len(found) > 1:
                    names = ", ".join("/".join(c) for c in sorted(found)[:4])
                    raise MotionError(path, f"ambiguous labels: matches {names}")
                segs = self._segments[next(iter(found))]
                return [
                    LabelSegment(
                        s.start_s, duration_s if s.end_s < 0 else min(s.end_s, duration_s), s.text
                    )
                    for s in segs
                ]
        if path.stem in self.cmu:
            return [LabelSegment(0.0, duration_s, self.cmu[path.stem])]
        return []


def _strip_ext(key: str) -> str:
    p = Path(str(key).replace("\\", "/"))
    return str(p.with_suffix("")) if p.suffix.lower() in (*MOTION_EXTENSIONS, ".json") else str(p)


def load_labels(paths: Iterable[str | Path], index: LabelIndex | None = None) -> LabelIndex:
    """Read label files into a :class:`LabelIndex` (raises :class:`MotionError` on bad files)."""
    index = LabelIndex() if index is None else index
    for src in paths:
        p = Path(src)
        if not p.exists():
            raise MotionError(p, "no such label file or folder")
        if p.is_dir():
            from .humanml3d import load_humanml3d_text

            for f in sorted(p.rglob("*.txt")):
                index.add(f.stem, load_humanml3d_text(f))
        elif p.suffix.lower() == ".json":
            from .babel import load_babel

            for key, segs in load_babel(p).items():
                index.add(key, segs)
        elif p.name == CMU_INDEX_NAME or _is_cmu_index(p):
            from .cmu_index import load_cmu_index

            index.cmu.update(load_cmu_index(p))
        elif p.suffix.lower() == ".txt":
            from .humanml3d import load_humanml3d_text

            index.add(p.stem, load_humanml3d_text(p))
        else:
            raise MotionError(
                p, "unknown label file (expected BABEL .json, HumanML3D .txt, CMU index)"
            )
    return index


def _is_cmu_index(p: Path) -> bool:
    try:
        head = p.read_text(errors="replace")[:2000]
    except OSError:
        return False
    return "Carnegie-Mellon" in head or "mocap.cs.cmu.edu" in head


def load_motion(
    path: str | Path, labels: LabelIndex | None = None, name: str | None = None
) -> Motion:
    """Load one motion file by extension; labels from ``labels`` when it knows the file.

    Raises:
        MotionError: with a one-line ``"<path>: <problem>"`` message for any bad input.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in MOTION_EXTENSIONS:
        raise MotionError(
            p, f"unknown extension {ext or '(none)'!r} (known: {', '.join(MOTION_EXTENSIONS)})"
        )
    if not p.is_file():
        raise MotionError(p, "no such file")
    if p.stat().st_size == 0:
        raise MotionError(p, "empty file")
    index_file = p.parent / CMU_INDEX_NAME  # a CMU index beside .bvh files labels them
    if ext == ".bvh" and index_file.is_file() and (labels is None or not labels.cmu):
        labels = load_labels([index_file], labels)
    try:
        motion = _loader(ext)(p, name=name)
    except MotionError:
        raise
    except (
        OSError,
        ValueError,
        KeyError,
        IndexError,
        TypeError,
        EOFError,
        json.JSONDecodeError,
    ) as e:
        raise MotionError(p, f"cannot read ({type(e).__name__}: {e})") from None
    if labels is not None and not motion.labels:
        motion.labels = labels.lookup(p, motion.duration_s)
    return motion.validate()
