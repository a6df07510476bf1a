"""Writing a record so that it is whole or not there at all: a temporary name in the same
directory, fsync, then rename over the final name.  Any failure (a missing directory, a
full disk) is a RecordError naming the path and the OS error, and leaves no file behind."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import Any

import numpy as np

from piezod.errors import PiezodError
from piezod.paths import sync_dir

__all__ = ["RecordError", "record_target", "save_npz"]


class RecordError(PiezodError, OSError):
    """A record that cannot be written: `filename` is the path, `errno` the OS error."""

    def __init__(self, path: Path, what: str, err: int, strerror: str | None = None) -> None:
        strerror = strerror or os.strerror(err)
        super().__init__(err, strerror, str(path))
        self.message = (f"cannot {what} {path}: {strerror} "
                        f"({errno.errorcode.get(err, f'errno {err}')})")

    def __str__(self) -> str:
        return self.message


def record_target(path: str | os.PathLike) -> Path:
    """The file a record to `path` goes to (`.npz` appended if it has another suffix, as
    numpy does), once its directory is known to exist and to be writable; RecordError if
    not.  Cheap: run it before collecting anything."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    parent = path.parent
    try:
        st = os.stat(parent)
    except OSError as exc:
        raise RecordError(path, "record to", exc.errno, f"directory {parent}: {exc.strerror}") \
            from None
    if not stat.S_ISDIR(st.st_mode):
        raise RecordError(path, "record to", errno.ENOTDIR, f"{parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RecordError(path, "record to", errno.EACCES,
                          f"directory {parent}: {os.strerror(errno.EACCES)}")
    if os.path.isdir(path):
        raise RecordError(path, "record to", errno.EISDIR)
    return path


def save_npz(path: Path, **arrays: Any) -> Path:
    """np.savez_compressed(`path`, **arrays), whole or not at all."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC,
                     0o666)
    except OSError as exc:
        raise RecordError(path, "write", exc.errno or errno.EIO, exc.strerror) from None
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):
            raise RecordError(path, "write", exc.errno or errno.EIO, exc.strerror) from None
        raise
    sync_dir(path.parent)
    return path
