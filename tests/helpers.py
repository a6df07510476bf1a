"""What the tests share: the CLI run as a subprocess, a daemon on the simulated plant or on a
configuration file, raw ZeroMQ sockets on a daemon's command endpoint, and the shutdown ramp
seen in telemetry.  Test modules import it as `helpers` (pytest puts tests/ on sys.path)."""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from piezod.client import Client
from piezod.paths import endpoints
from piezod.records import STATE_NAMES, unpack_flags
from piezod.testing.daemon import piezod_command, running_daemon, start_daemon, stop_daemon

__all__ = ["RATE", "wait_for", "piezod_cli", "piezod_popen", "python_c", "start_sim_daemon",
           "start_config_daemon", "write_config", "running_daemon", "stop_daemon", "raw_socket",
           "raw_reply", "raw_request", "sigterm_and_watch_the_ramp", "Client"]

RATE = 1000.0        # Hz, the simulated daemon's loop rate in the tests


def wait_for(pred, timeout: float = 10.0, what: str = "", poll: float = 0.02,
             each: Any = None):
    """pred()'s first true value, asked every `poll` s until `timeout` s (AssertionError
    naming `what` then); `each()` runs before every ask (an in-process daemon's periodic
    work)."""
    deadline = time.monotonic() + timeout
    while True:
        if each is not None:
            each()
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(poll)


def piezod_cli(*args: object, timeout: float = 60, check: bool = False, **kw: Any
               ) -> subprocess.CompletedProcess:
    """`piezod ARGS` in a subprocess, its output captured as text.  It runs away from the
    checkout, so the installed package (with its compiled core) is used.  `check` asserts
    exit 0 and shows stderr if not."""
    r = subprocess.run(piezod_command(*map(str, args)), capture_output=True, text=True,
                       timeout=timeout, cwd=tempfile.gettempdir(), **kw)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def piezod_popen(*args: object, **kw: Any) -> subprocess.Popen:
    """`piezod ARGS` started in the background, stdout and stderr piped as text."""
    return subprocess.Popen(piezod_command(*map(str, args)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tempfile.gettempdir(), **kw)


def python_c(code: str, timeout: float = 60, **kw: Any) -> subprocess.CompletedProcess:
    """`python -c CODE` with this interpreter in a fresh process (nothing this test run
    imported is loaded there), output captured as text."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout, cwd=tempfile.gettempdir(), **kw)


def start_sim_daemon(runtime_dir: str | Path, *extra: str, rate: float = RATE
                     ) -> subprocess.Popen:
    """`piezod run --sim` at `rate` serving in `runtime_dir`, once it answers."""
    return start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", str(runtime_dir),
                         *extra], runtime_dir)


def write_config(dir: Path, text: str) -> Path:
    """dir/piezod.toml with `text` in it."""
    cfg = Path(dir) / "piezod.toml"
    cfg.write_text(text)
    return cfg


def start_config_daemon(cfg: str | Path, runtime_dir: str | Path) -> subprocess.Popen:
    """`piezod run --config CFG`, once it answers in `runtime_dir` (the one CFG names)."""
    return start_daemon(["--config", str(cfg)], runtime_dir)


@contextmanager
def in_process_daemon(runtime_dir: str | Path, config: str = "", rate: float = RATE,
                      test_hooks: bool = False, **overrides: Any) -> Iterator[Any]:
    """A Daemon with its real-time loop running in this process (no sockets served): the
    configuration text `config` with the runtime directory, the rate (Hz) and `overrides`
    ({"limits.x_min": -2.6e-6, ...}) over it; with test_hooks, the test commands too."""
    from piezod.daemon.commands import command_table
    from piezod.daemon.config import parse_config
    from piezod.daemon.server import Daemon, DaemonConfig

    cfg = parse_config(config).override(**{"daemon.runtime_dir": str(runtime_dir),
                                           "daemon.rate": rate, **overrides})
    d = Daemon(DaemonConfig.from_config(cfg))
    if test_hooks:
        d.commands = command_table(test_hooks=True)
    d.start_loop()
    try:
        yield d
    finally:
        d.stop_loop()
        d.recorder.close()            # a recording left running: closed, as at shutdown


@contextmanager
def raw_socket(runtime_dir: str | Path, kind: int = zmq.DEALER) -> Iterator[zmq.Socket]:
    """A bare ZeroMQ socket (DEALER, or REQ) on the daemon's command endpoint, no client
    library in between; closed after the block."""
    s = zmq.Context.instance().socket(kind)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoints(Path(runtime_dir))[0])
    try:
        yield s
    finally:
        s.close()


def raw_reply(s: zmq.Socket, timeout_ms: int = 5000) -> dict[str, Any]:
    """The next reply on a raw socket, decoded."""
    assert s.poll(timeout_ms), "no reply"
    return msgpack.unpackb(s.recv_multipart()[0], raw=False)


def raw_request(runtime_dir: str | Path, frames: list[bytes]) -> dict[str, Any]:
    """Send `frames` as they are on a new DEALER (a new identity) and return the reply."""
    with raw_socket(runtime_dir) as s:
        s.send_multipart(frames)
        return raw_reply(s)


def sigterm_and_watch_the_ramp(proc: subprocess.Popen, c: Client) -> np.ndarray:
    """SIGTERM the daemon and return the voltages of its shutdown ramp from telemetry
    (the rows in the shutdown state), up to the first 0 V."""
    shutdown = STATE_NAMES.index("shutdown")
    sub = c.subscribe(timeout=3.0)
    next(sub)
    proc.send_signal(signal.SIGTERM)
    u, state = [], []
    try:
        for b in sub:
            u.extend(b["u"])
            state.extend(unpack_flags(b["flags"])[1])
            if u and u[-1] == 0.0:
                break
    except TimeoutError:
        pass
    assert u and u[-1] == 0.0, "the output did not reach 0 V in telemetry"
    return np.array(u)[np.array(state) == shutdown]
