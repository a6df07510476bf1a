"""Where a daemon and its clients meet: the runtime directory and the endpoints in it."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["default_runtime_dir", "default_recording_dir", "recording_dir", "endpoints",
           "sync_dir"]


def default_runtime_dir() -> Path:
    """$RUNTIME_DIRECTORY (systemd), else $XDG_RUNTIME_DIR/piezod, else /run/piezod."""
    if os.environ.get("RUNTIME_DIRECTORY"):
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "piezod"
    return Path("/run/piezod")


def default_recording_dir() -> Path:
    """Where the daemon writes its recordings unless `[recording] directory` says:
    $STATE_DIRECTORY (systemd's StateDirectory=, /var/lib/piezod in the units), else
    $XDG_STATE_HOME/piezod, else ~/.local/state/piezod (/var/lib/piezod without a home)."""
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    if os.environ.get("XDG_STATE_HOME"):
        return Path(os.environ["XDG_STATE_HOME"]) / "piezod"
    try:
        return Path.home() / ".local" / "state" / "piezod"
    except RuntimeError:              # no $HOME and no passwd entry
        return Path("/var/lib/piezod")


def recording_dir(value: str) -> Path:
    """The directory `[recording] directory` names (its $VARIABLES expanded), or the default
    (default_recording_dir) when it is empty."""
    return Path(os.path.expandvars(value)) if value else default_recording_dir()


def endpoints(runtime_dir: Path) -> tuple[str, str]:
    """The command and telemetry endpoints of the daemon that owns `runtime_dir`."""
    return f"ipc://{runtime_dir}/command.sock", f"ipc://{runtime_dir}/telemetry.sock"


def sync_dir(directory: Path) -> None:
    """fsync the directory, so that the rename itself survives a crash (best effort)."""
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
