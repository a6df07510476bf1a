"""A daemon in a subprocess, for tests and benchmarks that need the real thing."""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from piezod.client import Client

__all__ = ["start_daemon", "stop_daemon"]


def start_daemon(args: list[str], runtime_dir: str | Path, timeout: float = 30.0,
                 quiet: bool = False) -> subprocess.Popen:
    """`piezod run ARGS` in a subprocess, returned once it answers hello (a deadline, not a
    fixed sleep); `quiet` sends its output to /dev/null (long runs)."""
    out = subprocess.DEVNULL if quiet else subprocess.PIPE
    proc = subprocess.Popen([sys.executable, "-m", "piezod.cli", "run", *args],
                            stdout=out, stderr=out, text=True, cwd=tempfile.gettempdir())
    deadline = time.monotonic() + timeout
    with Client(runtime_dir=runtime_dir, timeout=0.5, retries=0) as c:
        while True:
            try:
                c.hello()
                return proc
            except TimeoutError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    proc.kill()
                    err = proc.communicate(timeout=5)[1]
                    raise RuntimeError(f"daemon did not come up: {err or 'see its log'}")


def stop_daemon(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
