"""The map folder lock (imports nothing heavy: a second back end on a folder stops at once).

``DIR/lock``, held with ``fcntl.flock`` for the life of the back end and holding its pid; see
:class:`MapLock`. Re-exported by :mod:`backend.store`, whose :class:`StoreError` lives here.
"""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

__all__ = ["MapLock", "StoreError"]


class StoreError(ValueError):
    """A journal or map file that cannot be used (the message names the file)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class MapLock:
    """An exclusive lock on a map folder (``DIR/lock``, ``fcntl.flock``) for as long as it is held.

    ``MapLock(dir)`` takes it or raises :class:`StoreError` naming the pid of the process holding
    it. The kernel releases a flock when its process dies (even by SIGKILL), so the lock of a dead
    back end is simply taken over (:attr:`took_over` names that pid). The file keeps the holder's pid.
    """

    def __init__(self, directory):
        self.directory = Path(directory)
        self.path = self.directory / "lock"
        self.took_over: int | None = None
        self.directory.mkdir(parents=True, exist_ok=True)
        try:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise StoreError(f"{self.path}: cannot open the map folder's lock file: {e.strerror}") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = self._read_pid()
            os.close(self._fd)
            self._fd = -1
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                who = f"pid {holder}" if holder else "another process"
                raise StoreError(f"{self.directory}: map folder in use by another relnav backend ({who}); "
                                 "stop it first or use another --map") from None
            raise StoreError(f"{self.path}: cannot lock: {e.strerror}") from None
        old = self._read_pid()
        if old and old != os.getpid() and not _pid_alive(old):
            self.took_over = old
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)
        os.fsync(self._fd)

    def _read_pid(self) -> int | None:
        try:
            text = os.pread(self._fd, 64, 0).decode(errors="replace").strip()
            return int(text) if text.isdigit() else None
        except OSError:
            return None

    def release(self) -> None:
        if self._fd >= 0:
            try:
                os.ftruncate(self._fd, 0)
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
