"""One process at a time in a folder: an advisory lock file that names its holder.

``with folder_lock(run_dir): ...`` holds ``run_dir/run.lock`` for the block. A second process
that asks for the same folder gets :class:`FolderLockedError` naming the holder's pid at once
(it does not wait: two trainings into one run folder would interleave their checkpoints and
lose each other's log lines). The lock is a POSIX ``flock`` on the file, which the kernel drops
when its holder dies, so a ``kill -9`` never leaves the folder locked: the next process takes the
lock over and says so (the file still names the dead holder). The file is removed on release.

Within one process the lock is re-entrant (a driver holds it around a training loop that takes
it again), counted per folder.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

try:  # POSIX; elsewhere the folder is not locked (and a warning says so)
    import fcntl
except ImportError:  # pragma: no cover - not on Linux / macOS
    fcntl = None

__all__ = ["LOCK_FILE", "FolderLockedError", "folder_lock", "lock_holder"]

LOCK_FILE = "run.lock"

#: lock file (absolute) -> [open file descriptor, nesting count] of the locks this process holds
_HELD: dict[str, list[int]] = {}


class FolderLockedError(RuntimeError):
    """Another live process holds the folder's lock; ``pid`` is its process id (None when the
    lock file does not say)."""

    def __init__(self, message: str, pid: int | None):
        super().__init__(message)
        self.pid = pid


def lock_holder(folder) -> dict | None:
    """What ``folder``'s lock file says about its holder ({"pid", "host", "since"}), or None
    (no lock file, or not readable)."""
    try:
        return _parse(Path(folder, LOCK_FILE).read_text())
    except OSError:
        return None


def _parse(text: str) -> dict | None:
    try:
        holder = json.loads(text)
    except ValueError:
        return None
    return holder if isinstance(holder, dict) else None


def _read_fd(fd: int) -> dict | None:
    os.lseek(fd, 0, os.SEEK_SET)
    return _parse(os.read(fd, 4096).decode("utf-8", "replace"))


def _describe(holder: dict | None) -> str:
    if not holder:
        return "another process"
    since = holder.get("since")
    when = time.strftime(" since %Y-%m-%d %H:%M:%S", time.localtime(since)) \
        if isinstance(since, (int, float)) else ""
    return f"pid {holder.get('pid')} on {holder.get('host', '?')}{when}"


def _acquire(folder: Path) -> None:
    path = os.fspath(folder.absolute() / LOCK_FILE)
    if path in _HELD:
        _HELD[path][1] += 1
        return
    if fcntl is None:  # pragma: no cover
        warnings.warn(f"{folder}: this platform has no flock; the folder is not locked against "
                      "a second process", stacklevel=3)
        _HELD[path] = [-1, 1]
        return
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_fd(fd) if exc.errno in (errno.EAGAIN, errno.EACCES) else None
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            pid = holder.get("pid") if holder else None
            raise FolderLockedError(
                f"{folder}: {_describe(holder)} is training into this run folder; wait for it "
                f"to finish or stop it (lock file {path})", pid if isinstance(pid, int) else None
            ) from None
        # a holder that released the lock meanwhile has removed the file: lock the new one
        try:
            if os.fstat(fd).st_ino == os.stat(path).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    stale = _read_fd(fd)
    if stale and stale.get("pid") is not None:
        warnings.warn(f"{folder}: took over the lock of {_describe(stale)}: that process ended "
                      "without releasing it (killed?)", stacklevel=3)
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                             "since": time.time()}).encode())
    _HELD[path] = [fd, 1]


def _release(folder: Path) -> None:
    path = os.fspath(folder.absolute() / LOCK_FILE)
    entry = _HELD.get(path)
    if entry is None:
        return
    entry[1] -= 1
    if entry[1] > 0:
        return
    del _HELD[path]
    if entry[0] >= 0:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # while still locked: a process waiting on the old file retries
        os.close(entry[0])


@contextlib.contextmanager
def folder_lock(folder) -> Iterator[Path]:
    """Hold ``folder``'s lock (the folder is created) for the block; raises
    :class:`FolderLockedError` when another live process holds it. A folder that this call
    created and that is still empty at the end is removed again (a refused or failed run leaves
    nothing behind)."""
    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    try:
        _acquire(folder)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    try:
        yield folder
    finally:
        _release(folder)
        if created and os.fspath(folder.absolute() / LOCK_FILE) not in _HELD:
            with contextlib.suppress(OSError):  # not empty: keep it
                folder.rmdir()
