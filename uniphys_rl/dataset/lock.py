"""One writer per dataset folder: an advisory ``flock`` on ``DATASET/.lock``.

The lock belongs to the process holding the open file: it is released when the writer closes
it or when the process dies in any way (``kill -9`` included), so a later ``--resume`` is never
blocked by a stale lock. The file holds the owner's pid, host and start time, for the message
that refuses a second writer. ``flock`` is reliable on local file systems; on network file
systems (NFS) it depends on the server, so run the collectors of one dataset from one host.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path

from .schema import DatasetError

__all__ = ["FolderLock"]


class FolderLock:
    """An exclusive, non-blocking lock on ``folder`` (created if missing).

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with FolderLock(d):
        ...     FolderLock(d).acquire()  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        DatasetError: ...: is being written by another collector (pid ...)
    """

    def __init__(self, folder: str | Path, name: str = ".lock"):
        self.folder = Path(folder)
        self.path = self.folder / name
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        """Take the lock or raise :class:`DatasetError` naming the process that holds it."""
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = _read_owner(fd)
            os.close(fd)
            raise DatasetError(
                self.folder,
                f"is being written by another collector ({owner}); two collectors cannot "
                "write one dataset: wait for it to finish, or pass another --out",
            ) from None
        os.ftruncate(fd, 0)
        info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
        os.write(fd, json.dumps(info).encode())
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_owner(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 4096).decode() or "{}")
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info["since"]))
        return f"pid {info['pid']} on {info['host']}, since {since}"
    except (OSError, ValueError, KeyError, TypeError):
        return "owner unknown"
