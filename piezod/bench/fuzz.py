"""`piezod bench fuzz`: fuzzed requests (piezod.testing.fuzz) to a daemon subprocess on the
simulated plant, over its ipc command socket, a window of them in flight.

Counts requests, replies, missing replies, INTERNAL replies and every error code, and the
requests a second.  Every `RESET_EVERY` requests it also sends, outside the counts, the
requests that bring the daemon back to a known state (abort, the gains it started with,
clear_fault, enable_output), so that fuzzed gains do not stay in force for the whole run.
"""

from __future__ import annotations

import collections
import tempfile
import time
from pathlib import Path
from typing import Any

import zmq

from piezod.paths import endpoints
from piezod.protocol import decode_reply, encode_request
from piezod.testing.daemon import start_daemon, stop_daemon
from piezod.testing.fuzz import Fuzzer

__all__ = ["bench_fuzz"]

WINDOW = 16              # requests in flight
RESET_EVERY = 2000       # requests between resets to a known state
REPLY_S = 10.0           # s to wait for the last replies


class _Wire:
    def __init__(self, endpoint: str) -> None:
        self.ctx = zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)
        self.n = 0

    def call(self, cmd: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """One request outside the fuzz, answered before anything else is sent."""
        self.n += 1
        rid = f"bench-{self.n}"
        self.sock.send_multipart([encode_request(rid, cmd, params)])
        while self.sock.poll(int(REPLY_S * 1000)):
            rep = decode_reply(self.sock.recv_multipart()[-1])
            if rep.get("id") == rid:
                return rep
        raise TimeoutError(f"no reply to {cmd} in {REPLY_S:g} s")


def _reset(w: _Wire, gains: dict[str, Any]) -> None:
    w.call("abort")
    w.call("clear_fault")
    deadline = time.monotonic() + 5.0
    while not w.call("set_controller", gains)["ok"] and time.monotonic() < deadline:
        time.sleep(0.01)
    w.call("enable_output")


def bench_fuzz(requests: int = 100_000, seed: int = 0, rate: float = 1000.0) -> dict[str, Any]:
    rd = tempfile.mkdtemp(prefix="piezod-fuzz-")
    # its valid record_start requests record into the bench's own directory, not the default
    proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd, "--set",
                         f"recording.directory={rd}/recordings"], rd, quiet=True)
    try:
        return _run(_Wire(endpoints(Path(rd))[0]), requests, seed)
    finally:
        stop_daemon(proc)


def _run(w: _Wire, requests: int, seed: int) -> dict[str, Any]:
    hello = w.call("hello")["result"]
    gains = w.call("get_controller")["result"]
    t_start = time.monotonic()
    t_daemon = w.call("status")["result"]["time"]
    ids: collections.deque[int] = collections.deque(maxlen=20)
    fz = Fuzzer(hello, seed=seed, no_valid=frozenset({"shutdown", "debug_stall"}),
                context=lambda: {"ids": list(ids),
                                 "time": t_daemon + time.monotonic() - t_start},
                id_prefix="f")
    codes: collections.Counter[str] = collections.Counter()
    internal: list[str] = []
    waiting: dict[Any, int] = collections.defaultdict(int)    # rid -> replies owed
    sent = replies = unexpected = 0

    def take(timeout_ms: int) -> bool:
        nonlocal replies, unexpected
        if not w.sock.poll(timeout_ms):
            return False
        rep = decode_reply(w.sock.recv_multipart()[-1])
        rid = rep.get("id")
        if isinstance(rid, str) and rid.startswith("bench-"):
            return True                                       # a late reset reply
        if waiting.get(rid, 0) <= 0:
            unexpected += 1
            return True
        waiting[rid] -= 1
        replies += 1
        name = "OK" if rep.get("ok") else rep.get("error", {}).get("name", "?")
        codes[name] += 1
        if name == "INTERNAL" and len(internal) < 20:
            internal.append(rep["error"]["message"])
        res = rep.get("result")
        if isinstance(res, dict) and isinstance(res.get("id"), int):
            ids.append(res["id"])
        return True

    t0 = time.monotonic()
    for i in range(requests):
        if i and i % RESET_EVERY == 0:
            while sum(waiting.values()) and take(int(REPLY_S * 1000)):
                pass
            _reset(w, gains)
        f = fz.next()
        while waiting.get(f.rid, 0) or sum(waiting.values()) >= WINDOW:
            if not take(int(REPLY_S * 1000)):
                break                                         # counted missing at the end
        w.sock.send_multipart(f.frames)
        waiting[f.rid] += 1
        sent += 1
        while take(0):
            pass
    deadline = time.monotonic() + REPLY_S
    while sum(waiting.values()) and time.monotonic() < deadline:
        take(100)
    elapsed = time.monotonic() - t0
    missing = sum(waiting.values())
    return {"requests": sent, "replies": replies, "missing": missing,
            "unexpected": unexpected, "internal": codes["INTERNAL"], "codes": dict(codes),
            "internal_messages": internal, "seconds": elapsed,
            "requests_per_s": sent / elapsed if elapsed > 0 else 0.0, "seed": seed,
            "window": WINDOW}
