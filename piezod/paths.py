"""Where a daemon and its clients meet: the runtime directory and the endpoints in it."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["default_runtime_dir", "endpoints"]


def default_runtime_dir() -> Path:
    """$RUNTIME_DIRECTORY (systemd), else $XDG_RUNTIME_DIR/piezod, else /run/piezod."""
    if os.environ.get("RUNTIME_DIRECTORY"):
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "piezod"
    return Path("/run/piezod")


def endpoints(runtime_dir: Path) -> tuple[str, str]:
    """The command and telemetry endpoints of the daemon that owns `runtime_dir`."""
    return f"ipc://{runtime_dir}/command.sock", f"ipc://{runtime_dir}/telemetry.sock"
