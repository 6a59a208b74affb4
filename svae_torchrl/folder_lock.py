"""One writer per output folder: :func:`lock_folder` holds an exclusive ``flock`` on ``<folder>/.lock`` for as long
as the ``with`` block runs; a second writer is refused at once with :class:`FolderLockedError` naming the holder
(pid, host, command, start). The kernel drops the lock when its process dies, even by ``kill -9``, so a dead
writer's lock never blocks a rerun (the file's old contents are just overwritten by the next holder). Training,
collection and the reproduction all write through it.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["LOCK", "FolderLockedError", "lock_folder"]

LOCK = ".lock"


class FolderLockedError(RuntimeError):
    """Another live process is writing into the folder."""


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        info = {}
    if not info:
        return "another process (it has not written its name yet)"
    return (f"pid {info.get('pid')} on host {info.get('host')} since {info.get('started')} "
            f"({info.get('command', '?')})")


@contextmanager
def lock_folder(folder: str | os.PathLike) -> Iterator[Path]:
    """Hold ``folder``'s write lock (creating the folder); raise :class:`FolderLockedError` if a live process
    holds it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderLockedError(f"{folder} is in use by {_holder(path)}; wait for it to finish or stop it "
                                    "(a lock of a process that died is released by itself), or use another "
                                    "output folder") from None
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        yield folder
    finally:
        os.close(fd)  # closing drops the flock
