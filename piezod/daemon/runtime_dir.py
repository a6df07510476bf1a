"""The runtime directory and its lock: one daemon a directory (docs/protocol.md, Endpoints)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

__all__ = ["RuntimeLock", "LOCK_NAME"]

LOCK_NAME = "piezod.lock"


class RuntimeLock:
    """Holds DIR/piezod.lock (flock) with this process's pid in it, from construction until
    `release()` or the process's end; a second daemon on DIR gets a RuntimeError."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / LOCK_NAME
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o660)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RuntimeError(f"another piezod holds {directory} (lock {path})") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)          # closing the descriptor drops the flock
            self._fd = None
