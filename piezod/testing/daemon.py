"""A daemon in a subprocess, for tests and benchmarks that need the real thing."""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from piezod.client import Client

__all__ = ["piezod_command", "start_daemon", "stop_daemon", "running_daemon"]


def piezod_command(*args: str) -> list[str]:
    """The argv that runs `piezod ARGS` with this interpreter (no console script needed)."""
    return [sys.executable, "-m", "piezod.cli", *map(str, args)]


def start_daemon(args: list[str], runtime_dir: str | Path, timeout: float = 30.0,
                 quiet: bool = False) -> subprocess.Popen:
    """`piezod run ARGS` in a subprocess, returned once it answers hello (a deadline, not a
    fixed sleep); `quiet` sends its output to /dev/null (long runs)."""
    out = subprocess.DEVNULL if quiet else subprocess.PIPE
    proc = subprocess.Popen(piezod_command("run", *args),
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
    """SIGTERM (the daemon ramps its output down), then SIGKILL after 10 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def running_daemon(args: list[str], runtime_dir: str | Path, **kw) -> Iterator[subprocess.Popen]:
    """start_daemon(args, runtime_dir, **kw) for the length of a `with` block, stopped after."""
    proc = start_daemon(args, runtime_dir, **kw)
    try:
        yield proc
    finally:
        stop_daemon(proc)
