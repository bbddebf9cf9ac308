"""What keeps an output safe at the edges of the process: an exclusive lock per output path,
one-line errors for failures of the operating system, and a free-space check before writing.

The lock is ``fcntl.flock`` on ``OUT.h5.lock`` (POSIX): the kernel drops it when its
process ends, however it ends (even SIGKILL), so a stale lock file never blocks a later
run; the file is removed when the lock is released. A process may take the lock of a
path it already holds (a run holds it from its first write to its last, and the writer
inside takes it again); another thread of the same process is refused like another process.
"""
from __future__ import annotations

import errno
import fcntl
import os
import re
import shutil
import threading
from pathlib import Path

from ..utils.budget import format_bytes

__all__ = ["OutputBusyError", "StorageError", "output_lock", "lock_path", "storage_error", "check_free_space"]

_LOCK_TAG = "cortexflow output lock"


class OutputBusyError(FileExistsError):
    """Another process is writing the same output (it holds the output's lock)."""


class StorageError(OSError):
    """The operating system refused a write (no space, read-only, file-size limit, permission, ...);
    the message is one line naming the path and the cause."""

    def __str__(self):
        return self.strerror or super().__str__()


def lock_path(path) -> Path:
    """Where the lock of output ``path`` lives."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def storage_error(path, err, note="") -> StorageError:
    """A :class:`StorageError` for ``path`` from an ``OSError`` (also h5py's, whose errno is in the text);
    ``note`` is added to the message."""
    if isinstance(err, StorageError):
        return StorageError(err.errno, f"{err.strerror}{note}") if note else err
    code = getattr(err, "errno", None)
    if code is None:  # h5py puts the system's errno inside its message
        found = re.search(r"errno = (\d+)", str(err))
        code = int(found.group(1)) if found else None
    cause = os.strerror(code) if code else str(err).splitlines()[0]
    hint = {errno.ENOSPC: "; free some space and run the same command again",
            errno.EDQUOT: "; free some of your quota and run the same command again",
            errno.EFBIG: " (the file-size limit of this process, ulimit -f)",
            errno.EROFS: "; write the output to a writable directory",
            errno.EACCES: "; write the output to a directory you may write to",
            errno.ENOENT: " (was the output directory removed?)"}.get(code, "")
    out = StorageError(code or 0, f"{path}: cannot write: {cause}{hint}{note}")
    out.filename = str(path)
    return out


def check_free_space(directory, needed, what):
    """Refuse (ENOSPC) if the file system of ``directory`` has less than ``needed`` bytes free."""
    free = shutil.disk_usage(directory).free
    if needed > free:
        raise StorageError(errno.ENOSPC, f"{what}: needs about {format_bytes(needed)} on disk, "
                                         f"{format_bytes(free)} free in {directory}; free some space or write "
                                         f"the output elsewhere")


_held = {}  # absolute lock path -> [fd, count, thread]: the locks this process holds
_held_guard = threading.Lock()


class output_lock:
    """Context manager: the exclusive lock of output ``path``, or :class:`OutputBusyError` at once.

    Parameters
    ----------
    path : path-like
        The output file (``.h5``); the lock is ``path + ".lock"``.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.file = lock_path(self.path)
        self._key = None

    def __enter__(self):
        key = os.path.abspath(self.file)
        with _held_guard:
            if key not in _held:
                _held[key] = [self._acquire(), 1, threading.get_ident()]
            elif _held[key][2] == threading.get_ident():
                _held[key][1] += 1
            else:
                raise self._busy(os.getpid())
        self._key = key
        return self

    def _busy(self, pid):
        return OutputBusyError(f"{self.path}: another cortexflow run (process {pid}) is writing this output; "
                               f"wait for it to finish, or choose another output")

    def _acquire(self):
        while True:
            try:
                fd = os.open(self.file, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            except OSError as err:
                raise storage_error(self.file, err) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
                os.close(fd)
                raise self._busy(holder.rsplit(" ", 1)[-1] if holder.startswith(_LOCK_TAG) else "?") from None
            # the holder before us may have removed the file after we opened it: lock the file that is there
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.file, follow_symlinks=False))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            content = os.pread(fd, 200, 0).decode(errors="replace")
            if content and not content.startswith(_LOCK_TAG):
                os.close(fd)
                raise FileExistsError(f"{self.file}: exists and is not a cortexflow lock file; cortexflow never "
                                      f"touches it (move it away to write {self.path.name})")
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{_LOCK_TAG} {os.getpid()}\n".encode(), 0)
            return fd

    def __exit__(self, *exc):
        with _held_guard:
            entry = _held[self._key]
            entry[1] -= 1
            if entry[1] == 0:
                del _held[self._key]
                # remove the file while still holding the lock: a waiter then finds it gone and retries
                try:
                    os.unlink(self.file)
                except OSError:  # gone, or its directory with it: nothing to clean
                    pass
                os.close(entry[0])
        return False
