"""Python client of the daemon: `with Client() as c: c.move_to(20e-6)`.

All quantities SI (metres, seconds, volts).  Requests go over a DEALER socket with a
timeout; after a timeout the socket is reopened (a daemon that restarted is reconnected to)
and the request is retried with the same id from the same ZeroMQ routing id (one random id
per Client, kept across reopenings), so the daemon recognises the retry and does not execute
it twice.
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import zmq

from piezod.client.recordfile import RecordError, record_target, save_npz
from piezod.client.replies import BadReply, DaemonError, new_routing_id, read_reply
from piezod.client.wire import (EVENTS, ClientError, DaemonTimeout, NotOnTarget,
                                TelemetryBlock, curve_keys, dealer, followed, load_request,
                                on_target_reached, read_event, secure, telemetry_block)
from piezod.protocol import encode_request
from piezod.paths import default_runtime_dir, endpoints

__all__ = ["BadReply", "ClientError", "Client", "DaemonError", "DaemonTimeout", "NotOnTarget",
           "RecordError",
           "TelemetryBlock", "TrajectoryResult"]


@dataclass
class TrajectoryResult:
    id: int
    state: str
    t: np.ndarray         # s
    x: np.ndarray         # m
    x_d: np.ndarray       # m
    u: np.ndarray         # V
    # m: the daemon's recorded error, each sample against the setpoint at the sample's own
    # instant (its age back from the tick: the same instant); None: x - x_d
    e_sample: np.ndarray | None = None

    @property
    def e(self) -> np.ndarray:
        """The tracking error, m: each sample against the setpoint at the instant the sample
        was taken (x - x_d compares it with the setpoint of the tick that used it, a sample
        age later)."""
        return self.e_sample if self.e_sample is not None else self.x - self.x_d

    @property
    def iae(self) -> float:
        """Integral of |e| over the run, m s."""
        dt = float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.0
        return float(np.sum(np.abs(self.e)) * dt)

    @property
    def max_abs(self) -> float:
        return float(np.max(np.abs(self.e))) if len(self.e) else 0.0


class Client:
    def __init__(self, endpoint: str | None = None, runtime_dir: str | os.PathLike | None = None,
                 timeout: float = 5.0, retries: int = 2, telemetry_endpoint: str | None = None,
                 server_key: str | os.PathLike | None = None,
                 client_key: str | os.PathLike | None = None) -> None:
        """A client of the daemon owning `runtime_dir` (ipc), or of `endpoint` (e.g.
        "tcp://127.0.0.1:5555") and `telemetry_endpoint`.  Over CURVE: `server_key` is the
        server's public key file, `client_key` this client's secret key file (both as written
        by zmq.auth.create_certificates)."""
        rd = Path(runtime_dir) if runtime_dir else default_runtime_dir()
        cmd, tel = endpoints(rd)
        self.endpoint = endpoint or cmd
        self.telemetry_endpoint = telemetry_endpoint or tel
        self._curve = curve_keys(server_key, client_key)
        self.timeout, self.retries = timeout, retries
        self.ctx = zmq.Context.instance()
        self._ids = itertools.count(1)
        self.routing_id = new_routing_id()     # kept by every socket this client opens
        # request ids unique to this client (the daemon knows a retry by such an id alone)
        self._prefix = f"{self.routing_id.hex()}-"
        self.sock: zmq.Socket | None = None
        self._lock = threading.RLock()         # calls from several threads take turns
        self._open()

    def _open(self) -> None:
        if self.sock is not None:
            self.sock.close(0)
        self.sock = dealer(self.ctx, self.routing_id, self.endpoint, self._curve)

    def _secure(self, sock: zmq.Socket) -> None:
        secure(sock, self._curve)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close(0)
            self.sock = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ requests
    def call(self, cmd: str, params: dict[str, Any] | None = None,
             frames: list[bytes] | None = None, timeout: float | None = None) -> Any:
        """Send one command, return its result or raise DaemonError / DaemonTimeout
        (BadReply for an answer that is not the protocol's).  Each try waits `timeout` s
        (default the client's); a retry sends the same request id from the same routing id.
        Safe to call from several threads: their calls take turns on the client's socket
        (subscriptions each have a socket of their own, for the thread that iterates it)."""
        with self._lock:                  # one request out at a time on the one socket
            return self._call(cmd, params, frames, timeout)

    def _call(self, cmd: str, params: dict[str, Any] | None, frames: list[bytes] | None,
              timeout: float | None) -> Any:
        rid = self._prefix + str(next(self._ids))
        msg = [encode_request(rid, cmd, params), *(frames or [])]
        wait = self.timeout if timeout is None else timeout
        for attempt in range(self.retries + 1):
            assert self.sock is not None
            self.sock.send_multipart(msg, copy=False)
            deadline = time.monotonic() + wait
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or not self.sock.poll(int(left * 1000) + 1):
                    break
                mine, result = read_reply(self.sock.recv_multipart(), rid, self.endpoint)
                if mine:                  # else a late answer to an earlier, timed-out request
                    return result
            self._open()                  # Lazy Pirate: a fresh socket, then retry
        raise DaemonTimeout(f"no answer to {cmd!r} from {self.endpoint} in {wait:g} s "
                            f"({self.retries + 1} tries)")

    def hello(self) -> dict[str, Any]:
        return self.call("hello")

    def status(self) -> dict[str, Any]:
        return self.call("status")

    def enable(self) -> dict[str, Any]:
        return self.call("enable_output")

    def disable(self) -> dict[str, Any]:
        return self.call("disable_output")

    def wait_trajectory(self, tid: int, timeout: float, poll: float = 0.02) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            st = self.call("trajectory_status", {"id": tid})
            if st["state"] in ("done", "cancelled"):
                return st
            if time.monotonic() > deadline:
                raise DaemonTimeout(f"trajectory {tid} still {st['state']} after {timeout:g} s")
            time.sleep(poll)

    def wait_on_target(self, tid: int, timeout: float, poll: float = 0.02) -> dict[str, Any]:
        """Wait until the axis is on target after trajectory `tid` (it played to its end and
        |e| stayed within the tolerance for the settle time); its trajectory_status then.
        DaemonTimeout after `timeout` s; NotOnTarget if it was cancelled or another
        trajectory followed it."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.call("trajectory_status", {"id": tid})
            after = st["state"] == "done" and followed(self.call("status"))
            if on_target_reached(st, after):
                return st
            if time.monotonic() > deadline:
                raise DaemonTimeout(f"trajectory {tid} {st['state']}, not on target after "
                                    f"{timeout:g} s")
            time.sleep(poll)

    def move_to(self, x: float, wait: bool = True, timeout: float = 30.0,
                on_target: bool = False, tolerance: float | None = None,
                settle: float | None = None) -> dict[str, Any]:
        """Move the setpoint to x (m) along a smooth profile; with wait, until the setpoint
        is there, or with on_target also until the position is (|e| within `tolerance` m for
        `settle` s; the daemon's [on_target] values for those not given).  `timeout` (s) is
        on top of the move's duration."""
        p: dict[str, Any] = {"x": float(x)}
        if tolerance is not None:
            p["tolerance"] = float(tolerance)
        if settle is not None:
            p["settle"] = float(settle)
        r = self.call("move_to", p)
        if wait and on_target:
            self.wait_on_target(r["id"], timeout=r["duration"] + timeout)
        elif wait:
            self.wait_trajectory(r["id"], timeout=r["duration"] + timeout)
        return r

    def stop(self) -> dict[str, Any]:
        return self.call("stop")

    def abort(self) -> dict[str, Any]:
        return self.call("abort")

    def load_trajectory(self, name: str | None = None, x: np.ndarray | None = None,
                        v: np.ndarray | None = None, a: np.ndarray | None = None,
                        **params: Any) -> dict[str, Any]:
        """A named reference (with its parameters) or sampled positions x (m) at the loop
        rate, optionally with x' (m/s) and x'' (m/s^2)."""
        p, frames = load_request(name, x, v, a, params)
        # an upload's frames may take long to send and check: a longer wait for those
        return self.call("load_trajectory", p, frames=frames,
                         timeout=max(self.timeout, 30.0) if frames else None)

    def run_trajectory(self, name: str | None = None, x: np.ndarray | None = None,
                       approach: bool = True, timeout: float = 60.0,
                       progress: Callable[[str], None] | None = None,
                       tolerance: float | None = None, settle: float | None = None,
                       **params: Any) -> TrajectoryResult:
        """Upload, start, wait, and return the recorded tracking of the run; `progress`
        gets a line about once a second; `tolerance` (m) and `settle` (s): its own on
        target (wait_on_target(result.id) waits for it)."""
        info = self.load_trajectory(name, x=x, **params)
        own = {k: float(v) for k, v in (("tolerance", tolerance), ("settle", settle))
               if v is not None}
        sub = self.subscribe(timeout=max(2.0, self.timeout))
        try:
            started = self.call("start_trajectory", {"id": info["id"], "approach": approach,
                                                     **own})
            data, f, state, _ = self.collect(sub, info["id"], started["samples"],
                                             started["duration"], timeout, progress,
                                             f"trajectory {info['id']}")
        finally:
            sub.close()
        data = data[int(started.get("approach", 0) or 0):]
        return TrajectoryResult(id=info["id"], state=state, t=data[:, f.index("t")],
                                x=data[:, f.index("x")], x_d=data[:, f.index("x_d")],
                                u=data[:, f.index("u")],
                                e_sample=data[:, f.index("e")] if "e" in f else None)

    def collect(self, sub: Iterator[TelemetryBlock], tid: int, samples: int, duration: float,
                timeout: float = 60.0, progress: Callable[[str], None] | None = None,
                label: str = "") -> tuple[np.ndarray, list[str], str, int]:
        """The telemetry rows of trajectory `tid` (the daemon's own record of the run) from the
        subscription `sub`, until its `samples` rows are in or it ended: rows, field names,
        its state, and the rows lost to gaps.  `progress` gets a line about once a second:
        "LABEL: STATE, PLAYED of DURATION s, |e| E nm max over the last second"."""
        rows: list[np.ndarray] = []
        fields: list[str] = []
        state, gaps, got = "queued", 0, 0
        e_max = -1.0                  # m: the largest |e| since the last progress line
        now = time.monotonic()
        deadline, check, say = now + duration + timeout, now, now + 1.0
        for block in sub:
            fields = block.fields
            gaps += block.gap
            mine = block.data[block["traj"] == tid]
            rows.append(mine)
            got += len(mine)
            if len(mine) and "e" in fields:
                e_max = max(e_max, float(np.abs(mine[:, fields.index("e")]).max()))
            if got >= samples:
                state = "done"
                break
            now = time.monotonic()
            if now >= check:
                state = self.call("trajectory_status", {"id": tid})["state"]
                check = now + 0.2
            if state in ("done", "cancelled") and not len(mine):
                break
            if progress and now >= say:
                e = (f", |e| {e_max * 1e9:.1f} nm max over the last second" if e_max >= 0
                     else "")
                progress(f"{label}: {state}, {got / samples * duration:.1f} of "
                         f"{duration:.1f} s{e}")
                say, e_max = now + 1.0, -1.0
            if now > deadline:
                raise DaemonTimeout(f"{label or f'trajectory {tid}'} still {state} after its deadline")
        data = np.concatenate(rows) if rows else np.empty((0, len(fields)))
        return data, fields, state, gaps

    # ------------------------------------------------------------------ telemetry
    def subscribe(self, topic: bytes = b"telemetry/", timeout: float | None = None
                  ) -> Iterator[TelemetryBlock]:
        """Telemetry blocks as they arrive; `gap` says how many rows were missed before each."""
        sub = self.ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVHWM, 100000)
        sub.setsockopt(zmq.SUBSCRIBE, topic)
        self._secure(sub)
        sub.connect(self.telemetry_endpoint)
        expect: int | None = None
        try:
            while True:
                if timeout is not None and not sub.poll(int(timeout * 1000)):
                    raise DaemonTimeout(f"no telemetry in {timeout:g} s")
                parts = sub.recv_multipart()
                if parts[0] != b"telemetry/":
                    continue
                block = telemetry_block(parts, expect)
                expect = block.seq + len(block.data)
                yield block
        finally:
            sub.close(0)

    def events(self, timeout: float | None = None) -> Iterator[dict[str, Any]]:
        """The daemon's events (docs/protocol.md, "Telemetry": started, done, cancelled,
        state, fault, on_target) as maps, as they arrive; DaemonTimeout after `timeout` s
        without one."""
        sub = self.ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, EVENTS)
        self._secure(sub)
        sub.connect(self.telemetry_endpoint)
        try:
            while True:
                if timeout is not None and not sub.poll(int(timeout * 1000)):
                    raise DaemonTimeout(f"no event in {timeout:g} s")
                ev = read_event(sub.recv_multipart())
                if ev is not None:
                    yield ev
        finally:
            sub.close(0)

    def record_start(self, name: str | None = None, seconds: float | None = None
                     ) -> dict[str, Any]:
        """The daemon records every row of its loop to NAME.h5 in its recording directory
        (on its machine): `seconds` (s) of them, or until record_stop."""
        params: dict[str, Any] = {}
        if name is not None:
            params["name"] = name
        if seconds is not None:
            params["seconds"] = seconds
        return self.call("record_start", params)

    def record_stop(self) -> dict[str, Any]:
        return self.call("record_stop")

    def record_status(self) -> dict[str, Any]:
        return self.call("record_status")

    def wait_recording(self, path: str, timeout: float, poll: float = 0.2) -> dict[str, Any]:
        """The summary of the daemon's recording to `path` once its file is closed (or the
        recording failed): {path, rows, gap_rows, seconds, state, ended, error, ...}."""
        deadline = time.monotonic() + timeout
        while True:
            last = self.record_status().get("last")
            if isinstance(last, dict) and last.get("state") in ("closed", "failed") and \
                    str(last.get("path", "")).startswith(path):
                return last
            if time.monotonic() > deadline:
                raise DaemonTimeout(f"the daemon's recording to {path} is not closed after "
                                    f"{timeout:g} s")
            time.sleep(poll)

    def record_h5(self, seconds: float, name: str | None = None,
                  progress: Callable[[str], None] | None = None) -> dict[str, Any]:
        """Have the daemon record `seconds` (s) to HDF5 and wait until its file is closed;
        its summary (`path` is on the daemon's machine).  Ctrl-C stops the recording there
        (the rows so far are kept) and waits for the file."""
        if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
            raise ClientError(f"seconds must be a positive number of seconds, got {seconds!r}")
        r = self.record_start(name=name, seconds=float(seconds))
        path = str(r["path"])
        if progress:
            progress(f"recording {seconds:g} s to {path} (on the daemon's machine)")
        try:
            return self.wait_recording(path, timeout=seconds + 60.0)
        except KeyboardInterrupt:
            self.record_stop()
            if progress:
                progress("interrupted: the recording is stopped; waiting for its file")
            return self.wait_recording(path, timeout=60.0)

    def record(self, seconds: float, path: str | os.PathLike) -> Path:
        """Record `seconds` (s) of every tick's telemetry to an npz file: `data` (rows x
        fields), `fields`, `units`, `rate` (Hz) and `gaps` (rows missed, 0 when complete).
        `.npz` is appended to a `path` with another suffix; the file written is returned.
        The file is whole or not there: a directory that is missing or not writable is a
        RecordError before anything is collected, and a write that fails (a full disk)
        is a RecordError that leaves no file (piezod.client.recordfile)."""
        from piezod.records import RECORD_FIELDS

        if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
            raise ClientError(f"seconds must be a positive number of seconds, got {seconds!r}")
        target = record_target(path)
        info = self.hello()
        rate = info.get("rate_hz") if isinstance(info, dict) else None      # Hz
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise BadReply(f"{self.endpoint} gave rate_hz {rate!r}, not a positive rate")
        rate = float(rate)
        want = max(1, int(round(seconds * rate)))
        blocks, gaps, have = [], 0, 0
        sub = self.subscribe(timeout=max(2.0, self.timeout))
        try:
            for b in sub:
                if blocks:
                    gaps += max(0, b.gap)
                blocks.append(b.data)
                have += len(b.data)
                if have >= want:
                    break
        finally:
            sub.close()
        data = np.concatenate(blocks)[:want]
        return save_npz(target, data=data, fields=np.array([f for f, _ in RECORD_FIELDS]),
                        units=np.array([u for _, u in RECORD_FIELDS]), rate=rate, gaps=gaps)
