"""The runtime directory and its lock: one daemon a directory (docs/protocol.md, Endpoints).

The directory is trusted only when no one but the daemon's user (and, for a directory of
mode 0770/0750, its group: those who may command the daemon anyway) can put anything in it:
- it is a real directory, not a symlink (a symlink is refused, not resolved: whoever can
  write the link's directory could point it elsewhere later);
- it is owned by the daemon's effective user;
- it is not writable by others (o+w), whatever its owner;
- its parent is not writable by others unless it has the sticky bit (as /tmp): otherwise
  anyone could rename the checked directory away and put their own in its place.
A missing directory is made with mode 0750 (less the umask), as systemd's
RuntimeDirectoryMode= in the units.

The lock `piezod.lock` is opened relative to the checked directory's descriptor with
O_NOFOLLOW (a symlink planted there is refused, never followed) and without truncating;
only a regular file of the daemon's user with one link is locked (flock) and then
truncated to hold this process's pid.
"""

from __future__ import annotations

import errno
import fcntl
import os
import stat
from pathlib import Path

from piezod.errors import PiezodError

__all__ = ["RuntimeLock", "RuntimeDirError", "LOCK_NAME", "DIR_MODE", "open_runtime_dir"]

LOCK_NAME = "piezod.lock"
DIR_MODE = 0o750          # a runtime directory the daemon makes itself (less the umask)
LOCK_MODE = 0o660


class RuntimeDirError(PiezodError, RuntimeError):
    """The runtime directory or its lock cannot be trusted or used; the message says why."""


def _who(uid: int) -> str:
    try:
        import pwd

        return f"uid {uid} ({pwd.getpwuid(uid).pw_name})"
    except (KeyError, ImportError):
        return f"uid {uid}"


def _required(directory: Path) -> str:
    return (f"it must be a directory owned by this daemon's user, {_who(os.geteuid())}, "
            f"and not writable by others (e.g. `mkdir -m 0700 {directory}`), or choose "
            f"another with --runtime-dir")


def _make(directory: Path) -> None:
    """Make `directory` (mode DIR_MODE) if nothing is there; its parents as mkdir -p does."""
    if os.path.lexists(directory):
        return
    try:
        directory.parent.mkdir(parents=True, exist_ok=True)
        os.mkdir(directory, DIR_MODE)
    except FileExistsError:
        pass                     # made meanwhile, by someone: the checks decide
    except OSError as exc:
        raise RuntimeDirError(f"cannot make the runtime directory {directory}: "
                              f"{exc.strerror} (choose another with --runtime-dir)") from None


def check_directory(st: os.stat_result, directory: Path) -> None:
    """Refuse (RuntimeDirError) a runtime directory with these stat results."""
    mode = stat.S_IMODE(st.st_mode)
    found = f"found {_who(st.st_uid)}, mode {mode:04o}"
    if not stat.S_ISDIR(st.st_mode):
        raise RuntimeDirError(f"refusing runtime directory {directory}: not a directory; "
                              f"{_required(directory)}")
    if st.st_uid != os.geteuid():
        raise RuntimeDirError(f"refusing runtime directory {directory}: owned by another "
                              f"user ({found}); {_required(directory)}")
    if mode & stat.S_IWOTH:
        raise RuntimeDirError(f"refusing runtime directory {directory}: writable by others "
                              f"({found}); {_required(directory)}")


def check_parent(st: os.stat_result, directory: Path) -> None:
    """Refuse a runtime directory whose parent (these stat results) lets anyone replace it."""
    if st.st_mode & stat.S_IWOTH and not st.st_mode & stat.S_ISVTX:
        raise RuntimeDirError(
            f"refusing runtime directory {directory}: its parent {directory.parent} is "
            f"writable by others without the sticky bit (mode "
            f"{stat.S_IMODE(st.st_mode):04o}), so anyone could replace it; choose another "
            f"with --runtime-dir")


def open_runtime_dir(directory: Path) -> int:
    """A descriptor of `directory`, made if missing, once it passes the checks above."""
    directory = Path(os.path.abspath(directory))
    _make(directory)
    if os.path.islink(directory):
        raise RuntimeDirError(f"refusing runtime directory {directory}: it is a symlink "
                              f"(to {os.readlink(directory)}), not resolved; give the real "
                              f"directory")
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        raise RuntimeDirError(f"refusing runtime directory {directory}: {exc.strerror}; "
                              f"{_required(directory)}") from None
    try:
        check_directory(os.fstat(fd), directory)
        check_parent(os.stat(directory.parent), directory)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _open_lock(dir_fd: int, directory: Path) -> int:
    """DIR/piezod.lock opened (made if missing) without following a symlink or truncating,
    checked to be this user's regular file with one link."""
    path = directory / LOCK_NAME
    flags = (os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NOCTTY
             | os.O_NONBLOCK)                        # a planted FIFO or device: no waiting
    try:
        fd = os.open(LOCK_NAME, flags, LOCK_MODE, dir_fd=dir_fd)
    except OSError as exc:
        why = ("it is a symlink, not followed" if exc.errno == errno.ELOOP else exc.strerror)
        raise RuntimeDirError(f"refusing the lock {path}: {why}; remove it, or choose another "
                              f"runtime directory with --runtime-dir") from None
    st = os.fstat(fd)
    problem = (None if stat.S_ISREG(st.st_mode) and st.st_uid == os.geteuid()
               and st.st_nlink == 1 else
               "not a regular file" if not stat.S_ISREG(st.st_mode) else
               f"owned by {_who(st.st_uid)}" if st.st_uid != os.geteuid() else
               f"it has {st.st_nlink} hard links")
    if problem:
        os.close(fd)
        raise RuntimeDirError(f"refusing the lock {path}: {problem}; it must be a regular "
                              f"file of {_who(os.geteuid())} with one link (remove it)")
    return fd


class RuntimeLock:
    """Holds DIR/piezod.lock (flock) with this process's pid in it, from construction until
    `release()` or the process's end.  A directory that fails the checks above, or a lock
    that is not this user's plain file, gets a RuntimeDirError naming what was found; a
    second daemon on DIR gets one saying `another piezod holds DIR`."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        dir_fd = open_runtime_dir(directory)
        try:
            fd = _open_lock(dir_fd, Path(os.path.abspath(directory)))
        finally:
            os.close(dir_fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RuntimeDirError(f"another piezod holds {directory} "
                                  f"(lock {directory / LOCK_NAME})") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as exc:
            os.close(fd)
            raise RuntimeDirError(f"cannot write the lock {directory / LOCK_NAME}: "
                                  f"{exc.strerror}") from None
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)          # closing the descriptor drops the flock
            self._fd = None
