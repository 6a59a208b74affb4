"""One writer per output folder: :func:`lock_folder` holds an exclusive ``flock`` on ``<folder>/.lock`` for as long
as the ``with`` block runs; a second writer is refused at once with :class:`FolderLockedError` naming the holder
(pid, host, command, start). The kernel drops the lock when its process dies, even by ``kill -9``, so a dead
writer's lock never blocks a rerun (the file's old contents are just overwritten by the next holder). Training,
collection and the reproduction all write through it.

The lock is opened without following a symlink and only if it is a regular file of its own (one link), so a
``.lock`` planted as a link to a user's file is refused (:class:`UnusableFolderError`), never written through; so
are a ``.lock`` that is a directory and a "folder" that is a file.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import stat
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["LOCK", "FolderLockedError", "UnusableFolderError", "lock_folder"]

LOCK = ".lock"


class FolderLockedError(RuntimeError):
    """Another live process is writing into the folder."""


class UnusableFolderError(FolderLockedError):
    """The folder cannot be locked safely: it is a file, or its ``.lock`` is a symlink, a directory, a hard link or
    not a regular file (a FolderLockedError, so every command that reports a held lock reports this too)."""


def _holder(fd: int) -> str:
    """Who holds the lock, as its JSON (read through the open descriptor, not the path) says."""
    try:
        info = json.loads(os.pread(fd, 1 << 16, 0).decode(errors="replace") or "{}")
    except (OSError, json.JSONDecodeError):
        info = {}
    if not isinstance(info, dict) or not info:
        return "another process (it has not written its name yet)"
    return (f"pid {info.get('pid')} on host {info.get('host')} since {info.get('started')} "
            f"({info.get('command', '?')})")


def _open_lock(path: Path) -> int:
    """``path`` opened read-write (created if missing) without following a symlink; refused unless it is a regular
    file with one link, so the lock's JSON never lands in another file."""
    fix = f"it is not this program's lock: remove {path} (after checking what it is) and rerun"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as err:
        kind = {errno.ELOOP: "a symlink", errno.EISDIR: "a directory"}.get(err.errno)
        if kind is None:
            raise UnusableFolderError(f"cannot open the lock {path} ({err.strerror}); fix its permissions or use "
                                      "another output folder") from None
        raise UnusableFolderError(f"{path} is {kind}; {fix}") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        os.close(fd)
        kind = "a hard link to another file" if stat.S_ISREG(info.st_mode) else "not a regular file"
        raise UnusableFolderError(f"{path} is {kind}; {fix}")
    return fd


@contextmanager
def lock_folder(folder: str | os.PathLike) -> Iterator[Path]:
    """Hold ``folder``'s write lock (creating the folder); raise :class:`FolderLockedError` if a live process
    holds it."""
    folder = Path(folder)
    path = folder / LOCK
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise UnusableFolderError(f"{folder} is not a folder (it or a parent is a file); pass a folder path "
                                  "(missing folders are created)") from None
    fd = _open_lock(path)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderLockedError(f"{folder} is in use by {_holder(fd)}; wait for it to finish or stop it "
                                    "(a lock of a process that died is released by itself), or use another "
                                    "output folder") from None
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        yield folder
    finally:
        os.close(fd)  # closing drops the flock
