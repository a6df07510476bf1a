"""Issue 16's safety envelope, gaps the audit found (items 10 and 2).

- Item 10: in FAULT, disable_output, enable_output and clear_fault answer at once (the
  handler waited 0.5 s for a state that never comes), and a run of them does not hold up
  the serving thread: a real daemon (subprocess) on the simulated plant, raw DEALER and SUB
  sockets, a fault made with the debug_stall test hook.
- Item 2: a trajectory waiting in the loop's mailbox for a later start is withdrawn, never
  played, by stop, cancel_trajectory, disable+enable and a fault (+clear+enable): an
  in-process daemon (a real RtLoop on the simulated plant at 1 kHz), the handlers called
  through the command table, as tests/test_daemon_commands.py.

Every wait polls with a deadline; the time bounds are loose sanity bounds against what the
old code took (0.5 s a request)."""

from __future__ import annotations

import itertools
import time

import msgpack
import numpy as np
import pytest
import zmq

from piezod.paths import endpoints
from piezod.protocol import Code, encode_request
from piezod.records import FIELD_NAMES
from helpers import in_process_daemon, start_sim_daemon, stop_daemon, wait_for
from test_daemon_commands import call, enabled, finished, taken, until

RATE = 1000.0                  # Hz
PROMPT_S = 0.2                 # s: the most one request may take here (the old wait: 0.5 s)
TRAJ = FIELD_NAMES.index("traj")
XD = FIELD_NAMES.index("x_d")
LATE = FIELD_NAMES.index("late")


# ---------------------------------------------------------------- item 10, a real daemon

class Raw:
    """A DEALER on a daemon's command endpoint: one request, its reply and how long it took."""

    def __init__(self, rd) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoints(rd)[0])
        self.ids = itertools.count(1)

    def close(self) -> None:
        self.sock.close(0)

    def send(self, cmd: str, params: dict | None = None) -> str:
        rid = f"g16-{next(self.ids)}"
        self.sock.send(encode_request(rid, cmd, params))
        return rid

    def recv(self, timeout: float = 5.0) -> dict:
        assert self.sock.poll(int(timeout * 1000)), f"no reply in {timeout} s"
        return msgpack.unpackb(self.sock.recv(), raw=False)

    def ask(self, cmd: str, params: dict | None = None) -> tuple[dict, float]:
        t0 = time.perf_counter()
        rid = self.send(cmd, params)
        rep = self.recv()
        dt = time.perf_counter() - t0
        assert rep["id"] == rid, rep
        return rep, dt

    def ok(self, cmd: str, params: dict | None = None) -> dict:
        rep, _ = self.ask(cmd, params)
        assert rep["ok"], (cmd, rep)
        return rep["result"]


@pytest.fixture
def faulty(tmp_path, monkeypatch):
    """A daemon with the test hooks, and a raw socket on it."""
    monkeypatch.setenv("PIEZOD_TEST_HOOKS", "1")
    proc = start_sim_daemon(tmp_path)
    raw = Raw(tmp_path)
    try:
        yield raw, tmp_path
    finally:
        raw.close()
        stop_daemon(proc)


def _state(raw: Raw) -> str:
    return raw.ok("status")["state"]


def test_in_fault_the_output_commands_answer_at_once_and_do_not_stall_the_server(faulty):
    raw, rd = faulty
    raw.ok("enable_output")
    wait_for(lambda: _state(raw) == "running", 5.0, "running")
    raw.ok("debug_stall", {"seconds": 0.3})                # 300 late ticks: an overrun fault
    wait_for(lambda: _state(raw) == "fault", 5.0, "fault")
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"telemetry/")
    sub.connect(endpoints(rd)[1])
    try:
        assert sub.poll(3000), "no telemetry"               # subscribed, and flowing
        # one at a time: each answered at once with the documented reply
        slowest = 0.0
        for _ in range(20):
            rep, dt = raw.ask("disable_output")
            slowest = max(slowest, dt)
            assert rep["ok"] and rep["result"] == {"requested": "idle", "state": "fault",
                                                   "reached": False}, rep
            rep, dt = raw.ask("enable_output")
            slowest = max(slowest, dt)
            assert not rep["ok"] and rep["error"]["code"] == Code.FAULT, rep
            assert "clear_fault first" in rep["error"]["message"]
            rep, dt = raw.ask("status")
            slowest = max(slowest, dt)
            assert rep["ok"] and rep["result"]["state"] == "fault"
        assert slowest < PROMPT_S, f"a request in fault took {slowest * 1e3:.0f} ms"
        # twenty in a row without waiting, then a status: the serving thread is not held
        # (the old handler's 0.5 s each made this 10 s)
        while sub.poll(0):
            sub.recv_multipart()
        t0 = time.perf_counter()
        rids = [raw.send("disable_output") for _ in range(20)] + [raw.send("status")]
        replies = {r["id"]: r for r in (raw.recv() for _ in rids)}
        burst = time.perf_counter() - t0
        # (a disable is ordered: one after another waits for the loop to take the one
        # before, a tick, and the status is answered meanwhile; so in any order)
        assert sorted(replies) == sorted(rids)
        assert all(r["ok"] and r["result"]["state"] == "fault" for r in replies.values())
        assert all(replies[i]["result"]["requested"] == "idle" for i in rids[:-1])
        assert burst < 1.0, f"20 disable_output and a status in fault took {burst:.2f} s"
        assert sub.poll(1000), "no telemetry after the burst"     # still published
        # clear_fault answers at once too, asking for idle; the loop gets there
        rep, dt = raw.ask("clear_fault")
        assert dt < PROMPT_S and rep["ok"], (dt, rep)
        r = rep["result"]
        assert r["requested"] == "idle" and r["reached"] == (r["state"] == "idle"), r

        def idle() -> bool:              # the late ticks may fault it once more: clear again
            if _state(raw) == "fault":
                raw.ok("clear_fault")
            return _state(raw) == "idle"
        wait_for(idle, 5.0, "idle after clear_fault")
        assert raw.ok("clear_fault") == {"requested": None, "state": "idle", "reached": True}
        r = raw.ok("enable_output")
        assert r["requested"] == "running"
        wait_for(lambda: _state(raw) == "running", 5.0, "running again")
    finally:
        sub.close(0)


# ---------------------------------------------------------------- item 2, in-process

@pytest.fixture(scope="module")
def d(tmp_path_factory):
    with in_process_daemon(tmp_path_factory.mktemp("rt"), rate=RATE) as daemon:
        yield daemon


def _on_time_again(d) -> None:
    """After a stall's fault: the late ticks have caught up (or faulted it again)."""
    tick = d.loop.tick
    until(lambda: d.loop.tick > tick + 300
          and d.loop.records(d.loop.seq - 1, d.loop.seq)[0][LATE] < 1e-3, d=d,
          what="on time again")


def _withdraw_by(d, how: str, tid: int) -> None:
    if how == "stop":
        assert finished(d, call(d, "stop")["id"])
    elif how == "cancel_trajectory":
        assert finished(d, call(d, "cancel_trajectory", id=tid)["id"])
    elif how == "disable+enable":
        call(d, "disable_output")
        until(lambda: d.loop.state == "idle", d=d, what="idle")
        call(d, "enable_output")
        until(lambda: d.loop.state == "running", d=d, what="running")
    elif how == "fault":
        d.loop.stall(0.2)                   # 200 late ticks in a row: an overrun fault
        until(lambda: d.loop.state == "fault", d=d, what="fault")
        _on_time_again(d)
        call(d, "clear_fault")
        until(lambda: d.loop.state == "idle", d=d, what="idle")
        call(d, "enable_output")
        until(lambda: d.loop.state == "running", d=d,
              what=f"running again (refused {d.loop.enable_refused}, fault {d.loop.fault})")
    else:
        raise ValueError(how)
    taken(d)


@pytest.mark.parametrize("how,ahead", [("stop", 1.0), ("cancel_trajectory", 1.0),
                                       ("disable+enable", 1.0), ("fault", 2.5)])
def test_a_trajectory_waiting_in_the_mailbox_never_plays_after(d, how, ahead):
    """`ahead` (s): how far after now it is queued to start; the withdrawal, and for a fault
    the clear and the enable after it, all happen before then."""
    enabled(d)
    taken(d)
    assert finished(d, call(d, "move_to", x=10e-6)["id"])
    x0 = d.loop.setpoint_state(d.loop.tick)[0]
    rise = 0.25e-6 * (1 - np.cos(np.linspace(0, np.pi, 350)))        # 0.5 um if it played
    x = np.concatenate([np.full(50, x0), x0 + rise])
    up = call(d, "load_trajectory", frames=[x.tobytes()],
              x={"frame": 1, "dtype": "<f8", "shape": [len(x)]})
    seq0 = d.loop.seq
    a = call(d, "start_trajectory", id=up["id"], at=d.loop.tick / RATE + ahead)
    start = round(a["start_time"] * RATE)
    assert d.loop.mailbox() == (a["id"], start)                   # waiting in the mailbox
    assert call(d, "trajectory_status", id=a["id"])["state"] == "queued"

    _withdraw_by(d, how, a["id"])
    withdrawn_at = d.loop.tick
    held = d.loop.setpoint_state(d.loop.tick)[0]
    x_now = d.loop.records(d.loop.seq - 1, d.loop.seq)[0][FIELD_NAMES.index("x")]
    seq1 = d.loop.seq

    until(lambda: d.loop.tick > start + len(x) + 20, d=d, what="its start and end passed")
    rows = d.loop.records(seq0, d.loop.seq)
    assert a["id"] not in rows[:, TRAJ], "it played"              # not a single sample
    assert call(d, "trajectory_status", id=a["id"])["state"] == "cancelled"
    assert d.loop.mailbox() is None and d.loop.withdrawn_id == a["id"]
    xd = d.loop.records(seq1, d.loop.seq)[:, XD]
    assert np.max(np.abs(xd - held)) < 1e-12, \
        f"the setpoint moved by {np.max(np.abs(xd - held)) * 1e9:.3f} nm"
    if how in ("stop", "cancel_trajectory"):
        assert abs(held - x0) < 1e-12                       # held where it was
    else:                                   # enabled again: held where the stage is
        assert abs(held - x_now) < 1e-6
    assert d.loop.state == "running"
    # the test's premise: the withdrawal (and the enable after it) came before its start
    assert withdrawn_at < start, f"withdrawn at tick {withdrawn_at}, its start {start}"
