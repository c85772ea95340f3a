"""One server per data folder: an exclusive ``flock`` on the folder itself
(a descriptor on the directory), plus one on ``DATA/.lock``, which holds the
holder's PID.  Deleting ``DATA/.lock`` therefore lets nobody in: the
folder's own lock stays, and the holder's PID is then read from the kernel
(``/proc/locks``).

``hil serve`` takes it before anything else touches the folder (start-up
recovery, SQLite, the saved lab configuration), so a second server on the
same folder never marks the first one's running trial aborted or sends stop
into its links: it reads the holder's PID from the file and exits.
The lock dies with the process (and with any child that inherited it), so a
crash never leaves a stale lock behind.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

from .device_lock import flock_holder_pid, read_pid as _read_pid

LOCK_NAME = ".lock"


class FolderLocked(Exception):
    """Another process holds the folder's lock."""

    def __init__(self, folder: Path, pid: int | None):
        self.folder, self.pid = folder, pid
        who = f"process {pid}" if pid else "another process"
        super().__init__(f"data folder {folder} is in use by {who} (another hil serve?)")


class DataLock:
    """``with DataLock(folder):`` or ``lock = DataLock(folder).acquire()``."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None
        self._dir_fd: int | None = None

    def acquire(self) -> "DataLock":
        """Take the lock or raise :class:`FolderLocked`; any other failure
        (read-only or full disk) raises ``OSError`` and leaves nothing behind."""
        self._created = [p for p in (self.folder, *self.folder.parents) if not p.exists()][::-1]
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            dfd = os.open(self.folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError:
            self._cleanup()
            raise
        try:
            fcntl.flock(dfd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = flock_holder_pid(os.fstat(dfd)) or self._file_pid()
            os.close(dfd)
            raise FolderLocked(self.folder, pid) from None
        except BaseException:
            os.close(dfd)
            self._cleanup()
            raise
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        except OSError:
            os.close(dfd)
            self._cleanup()
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)    # the same lock as older versions take
        except BlockingIOError:
            pid = flock_holder_pid(os.fstat(fd)) or _read_pid(fd)
            os.close(fd)
            os.close(dfd)
            raise FolderLocked(self.folder, pid) from None
        except BaseException:
            os.close(fd)
            os.close(dfd)
            self._cleanup()
            raise
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            os.close(fd)
            os.close(dfd)
            self._cleanup()
            raise
        self._fd, self._dir_fd = fd, dfd
        return self

    def _file_pid(self) -> int | None:
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        except OSError:
            return None
        try:
            return flock_holder_pid(os.fstat(fd)) or _read_pid(fd)
        finally:
            os.close(fd)

    def release(self, remove_created: bool = False) -> None:
        """Drop the lock; ``remove_created``: also remove the lock file and the
        folders this lock created (a server that never started leaves nothing)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                os.ftruncate(fd, 0)
            except OSError:
                pass
            if remove_created:
                self._cleanup()
            os.close(fd)            # closing the descriptors drops the flocks
        if self._dir_fd is not None:
            dfd, self._dir_fd = self._dir_fd, None
            os.close(dfd)

    def _cleanup(self) -> None:
        created = getattr(self, "_created", [])
        if self.folder in created:                 # the lock file is ours only if the folder is
            try:
                self.path.unlink(missing_ok=True)
            except OSError:
                pass
        for d in reversed(created):
            try:
                d.rmdir()
            except OSError:
                break

    def __enter__(self) -> "DataLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

