"""`piezod bench telemetry`: whether every subscriber gets every sample while another one
stalls (figures, no pass/fail)."""

from __future__ import annotations

import subprocess
import tempfile
import threading
import time
from typing import Any

import zmq

from piezod.client import Client
from piezod.testing.daemon import start_daemon

__all__ = ["bench_telemetry"]


def _read_until(rd: str, t_end: float) -> dict[str, Any]:
    """One subscriber reading every batch until `t_end` (monotonic): rows, batches, the rows
    its sequence gaps missed, and the span of sequence numbers it saw."""
    rows = gaps = blocks = 0
    first = last = None
    with Client(runtime_dir=rd) as s:
        for b in s.subscribe(timeout=5.0):
            if first is None:
                first = b.seq
            elif b.gap:
                gaps += b.gap
            rows += len(b.data)
            blocks += 1
            last = b.seq + len(b.data)
            if time.monotonic() >= t_end:
                break
    return {"rows": rows, "blocks": blocks, "gap_rows": gaps,
            "span_rows": (last - first) if first is not None else 0}


def _stalled_subscriber(rd: str) -> zmq.Socket:
    """A raw SUB socket with a small high-water mark, connected; it reads one message and then
    nothing until the end."""
    stalled = zmq.Context.instance().socket(zmq.SUB)
    stalled.setsockopt(zmq.RCVHWM, 10)
    stalled.setsockopt(zmq.SUBSCRIBE, b"telemetry/")
    with Client(runtime_dir=rd) as c:
        stalled.connect(c.telemetry_endpoint)
    return stalled


def _drain(sock: zmq.Socket) -> int:
    queued = 0
    while sock.poll(0):
        sock.recv_multipart()
        queued += 1
    return queued


def bench_telemetry(rate: float = 10000.0, seconds: float = 60.0, subscribers: int = 4
                    ) -> dict[str, Any]:
    """Telemetry completeness: `subscribers` clients read every batch for `seconds` while one
    more subscribes and stalls (reads nothing after its first block); sequence gaps per
    subscriber, from the batches' sequence numbers."""
    rd = tempfile.mkdtemp(prefix="piezod-bench-tel-")
    proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd], rd, quiet=True)
    try:
        results: list[dict[str, Any]] = [{} for _ in range(subscribers)]
        t_end = time.monotonic() + seconds

        def reader(k: int) -> None:
            results[k] = _read_until(rd, t_end)

        stalled = _stalled_subscriber(rd)
        threads = [threading.Thread(target=reader, args=(k,)) for k in range(subscribers)]
        for t in threads:
            t.start()
        stalled.recv_multipart()
        for t in threads:
            t.join(seconds + 30)
        queued = _drain(stalled)     # all the stalled one will ever get of the run
        stalled.close(0)
        with Client(runtime_dir=rd) as c:
            st = c.status()
        return {"rate_hz": rate, "seconds": seconds, "subscribers": results,
                "complete": all(r.get("gap_rows", 1) == 0 and r.get("rows", 0) >= r.get("span_rows", 1)
                                for r in results),
                "stalled_messages_kept": queued, "loop_misses": st["timing"]["misses"],
                "server": st["server"]}
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
