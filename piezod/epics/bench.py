"""The move-to-done latency through the IOC: `python -m piezod.epics.bench`.

Starts a daemon on the simulated plant (`piezod run --sim`) in a directory of its own and
`piezod epics-ioc` on loopback CA ports of its own, then makes `--moves` moves of `--step` m
back and forth, first with caproto's client (put VAL, wait for the DMOV monitor to be 1), then
with an ophyd.EpicsMotor (`set`, the status done).  For each move it takes, on the host's
CLOCK_MONOTONIC (s):
- t_put: just before the put / set;
- t_event: the daemon's own `on_target` event (`events/`, its `monotonic` field) after t_put;
- t_done: DMOV 1 seen by the client / the ophyd status done.
It prints the median and max of t_done - t_event (what the IOC and CA add to the daemon's
on target) and of t_done - t_put (the whole move as a client sees it).
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

__all__ = ["main"]

PREFIX = "BENCH:"


def _free_port() -> int:
    with socket.socket() as t:
        t.bind(("127.0.0.1", 0))
        return t.getsockname()[1]


class _Events(threading.Thread):
    """The daemon's on_target events (monotonic s) as they come."""

    def __init__(self, runtime_dir: Path) -> None:
        super().__init__(daemon=True)
        from piezod.client import Client

        self.client = Client(runtime_dir=runtime_dir)
        self.on_target: list[float] = []
        self.cond = threading.Condition()
        self.ready = threading.Event()

    def run(self) -> None:
        self.ready.set()
        for ev in self.client.events():
            if ev["event"] == "on_target" and ev.get("on_target"):
                with self.cond:
                    self.on_target.append(float(ev["monotonic"]))
                    self.cond.notify_all()

    def after(self, t: float, timeout: float) -> float:
        """The first on_target event at or after CLOCK_MONOTONIC `t`."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for m in self.on_target:
                    if m >= t:
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no on_target event after {t}")
                self.cond.wait(left)


def _caproto_moves(targets, events: _Events, timeout: float) -> list[tuple[float, float, float]]:
    from caproto.threading.client import Context

    ctx = Context()
    val, dmov = ctx.get_pvs(PREFIX + "X", PREFIX + "X.DMOV", timeout=2.0)
    for p in (val, dmov):
        p.wait_for_connection(timeout=10)
    seen: list[tuple[float, int]] = []         # (monotonic s, DMOV) as the monitor says
    cond = threading.Condition()

    def cb(sub, response):
        with cond:
            seen.append((time.monotonic(), int(response.data[0])))
            cond.notify_all()

    def done_after(t: float) -> float | None:
        """The first DMOV 1 after a DMOV 0 after `t` (this move's 0 then 1)."""
        zero = False
        for m, v in seen:
            if m >= t and v == 0:
                zero = True
            elif zero and v == 1:
                return m
        return None

    sub = dmov.subscribe(data_type="time")
    sub.add_callback(cb)
    out = []
    try:
        for x in targets:
            t_put = time.monotonic()
            val.write([x], wait=False)
            deadline = t_put + timeout
            with cond:
                while (t_done := done_after(t_put)) is None:
                    if not cond.wait(deadline - time.monotonic()):
                        raise TimeoutError(f"DMOV not 1 after the move to {x} m")
            out.append((t_put, events.after(t_put, timeout), t_done))
    finally:
        sub.clear()
        ctx.disconnect()
    return out


def _ophyd_moves(targets, events: _Events, timeout: float) -> list[tuple[float, float, float]]:
    import ophyd

    ophyd.set_cl("caproto")
    m = ophyd.EpicsMotor(PREFIX + "X", name="bench")
    m.wait_for_connection(timeout=10)
    out = []
    for x in targets:
        t_done: list[float] = []
        t_put = time.monotonic()
        st = m.set(x)
        st.add_callback(lambda s: t_done.append(time.monotonic()))
        st.wait(timeout)
        if not st.success:
            raise RuntimeError(f"move to {x} m failed")
        deadline = time.monotonic() + timeout
        while not t_done and time.monotonic() < deadline:   # the callback runs on its thread
            time.sleep(0.001)
        out.append((t_put, events.after(t_put, timeout), t_done[0]))
    return out


def _summary(name: str, rows: list[tuple[float, float, float]]) -> str:
    ioc = [(d - e) * 1e3 for _, e, d in rows]
    total = [(d - p) * 1e3 for p, _, d in rows]
    return (f"{name}: {len(rows)} moves; on_target event -> done: median "
            f"{statistics.median(ioc):.1f} ms, max {max(ioc):.1f} ms; put -> done: median "
            f"{statistics.median(total):.1f} ms, max {max(total):.1f} ms")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m piezod.epics.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--moves", type=int, default=20, help="moves per client (default 20)")
    p.add_argument("--step", type=float, default=1e-6, help="m between targets (default 1e-6)")
    p.add_argument("--timeout", type=float, default=15.0, help="s for one move (default 15)")
    a = p.parse_args(argv)
    if not (1 <= a.moves <= 10000 and 0 < a.step <= 10e-6 and a.timeout > 0):
        p.error("--moves 1..10000, --step in (0, 10e-6] m, --timeout > 0 s")

    from piezod.testing.daemon import piezod_command, start_daemon, stop_daemon

    port = _free_port()
    env = {"EPICS_CA_SERVER_PORT": str(port), "EPICS_CAS_SERVER_PORT": str(port),
           "EPICS_CA_REPEATER_PORT": str(port + 1), "EPICS_CAS_BEACON_PORT": str(port + 1),
           "EPICS_CA_ADDR_LIST": "127.0.0.1", "EPICS_CA_AUTO_ADDR_LIST": "NO"}
    os.environ.update(env)
    with tempfile.TemporaryDirectory(prefix="piezod-epics-bench-") as tmp:
        rd = Path(tmp) / "rd"
        rd.mkdir(mode=0o700)
        daemon = start_daemon(["--sim", "--runtime-dir", str(rd)], rd, quiet=True)
        ioc = subprocess.Popen(piezod_command("epics-ioc", "--prefix", PREFIX, "--axis",
                                              f"X={rd}"),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            events = _Events(rd)
            events.start()
            events.ready.wait(5)
            base = 15e-6
            targets = [base + a.step * (i % 2) for i in range(a.moves + 1)]
            print(f"daemon --sim at 1000 Hz in {rd}; IOC on 127.0.0.1:{port}; "
                  f"{a.moves} moves of {a.step:g} m", flush=True)
            rows = _caproto_moves(targets, events, a.timeout)[1:]     # the first: warm-up
            print(_summary("caproto put VAL / DMOV monitor", rows), flush=True)
            rows = _ophyd_moves(targets, events, a.timeout)[1:]
            print(_summary("ophyd EpicsMotor.set / status done", rows), flush=True)
        finally:
            ioc.terminate()
            try:
                ioc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                ioc.kill()
            stop_daemon(daemon)
    return 0


if __name__ == "__main__":
    sys.exit(main())
