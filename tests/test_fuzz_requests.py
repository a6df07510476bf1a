"""Requests checked before they run (issue 16: items 1, 9, 10, 11, 12, 13), and a fuzz of
every command and declared parameter in every loop state.

An in-process daemon on the simulated plant at 1 kHz; every request goes through the real
Dispatcher over a real ZeroMQ socket pair (a ROUTER bound to inproc, a DEALER client), and
the test does the serve loop's periodic work while it waits for each reply."""

from __future__ import annotations

import itertools
import math
import time
from collections import Counter

import msgpack
import numpy as np
import pytest
import zmq

from piezod.daemon.dispatch import ReplyCache
from piezod.daemon.registry import Registry, TrajState
from piezod.daemon.server import Daemon
from piezod.protocol import PROTOCOL_VERSION, Code, ProtocolError, decode_reply, encode_request
from piezod.testing.fuzz import Fuzzer
from helpers import in_process_daemon

RATE = 1000.0                         # Hz
FUZZ_REQUESTS = 3000                  # at least 2000, over the states below
ROUNDS = 4                            # times each state is reached
STATES = ("idle", "enabled", "moving", "queued", "running", "fault")


class Link:
    """A DEALER talking to a ROUTER that the daemon's Dispatcher answers; `ask` pumps the
    serve loop's periodic work until the reply comes."""

    def __init__(self, d: Daemon) -> None:
        self.d = d
        self.ctx = zmq.Context.instance()
        self.router = self.ctx.socket(zmq.ROUTER)
        ep = f"inproc://fuzz-{id(self)}"
        self.router.bind(ep)
        self.dealer = self.ctx.socket(zmq.DEALER)
        self.dealer.connect(ep)
        self.ids = itertools.count(1)
        self.slowest = 0.0               # s: the longest a request held the serving thread

    def close(self) -> None:
        self.dealer.close(0)
        self.router.close(0)

    def exchange(self, frames: list[bytes], timeout: float = 5.0) -> list[dict]:
        """Send one message; every reply it gets (exactly one expected)."""
        self.dealer.send_multipart(frames)
        assert self.router.poll(1000), "the ROUTER did not receive the request"
        t0 = time.perf_counter()
        self.d.dispatch.handle(self.router, self.router.recv_multipart())
        self.slowest = max(self.slowest, time.perf_counter() - t0)
        deadline = time.monotonic() + timeout
        while not self.dealer.poll(0):
            assert time.monotonic() < deadline, f"no reply within {timeout} s"
            self.d.periodic()
            t0 = time.perf_counter()
            self.d.dispatch.run_parked()
            self.slowest = max(self.slowest, time.perf_counter() - t0)
            time.sleep(0.0002)
        replies = [decode_reply(self.dealer.recv_multipart()[-1])]
        while self.dealer.poll(0):
            replies.append(decode_reply(self.dealer.recv_multipart()[-1]))
        return replies

    def ask(self, cmd: str, params: dict | None = None, frames: list[bytes] = (),
            rid=None) -> dict:
        rid = f"t{next(self.ids)}" if rid is None else rid
        (rep,) = self.exchange([encode_request(rid, cmd, params), *frames])
        assert rep["id"] == rid
        return rep

    def ok(self, cmd: str, params: dict | None = None, frames: list[bytes] = ()) -> dict:
        rep = self.ask(cmd, params, frames)
        assert rep["ok"], (cmd, params, rep)
        return rep["result"]


def until(pred, d: Daemon, timeout: float = 10.0, what: str = ""):
    deadline = time.monotonic() + timeout
    while not (v := pred()):
        assert time.monotonic() < deadline, f"not within {timeout} s: {what}"
        d.periodic()
        d.dispatch.run_parked()
        time.sleep(0.002)
    return v


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    # its valid record_start requests record into a directory of the test's own
    rec = tmp_path_factory.mktemp("recordings")
    with in_process_daemon(tmp_path_factory.mktemp("rt"), rate=RATE, test_hooks=True,
                           **{"recording.directory": str(rec)}) as daemon:
        yield daemon


@pytest.fixture(scope="module")
def link(d):
    lk = Link(d)
    yield lk
    lk.close()


def code(rep: dict) -> str:
    return "OK" if rep["ok"] else rep["error"]["name"]


# --------------------------------------------------------------------- getting to a state
def _settled(link: Link) -> None:
    d = link.d
    until(lambda: not d.settling() and d.retune is None and d.excite is None, d,
          what="the loop took every request, gains restored")


def _restore_gains(link: Link, gains: dict) -> None:
    d = link.d
    if d.cp.to_dict() == gains:
        return
    link.ok("abort")
    _settled(link)
    until(lambda: link.ask("set_controller", gains)["ok"], d, what="the gains back")
    _settled(link)
    assert d.cp.to_dict() == gains and d.controller_refused is None


def _recover(link: Link) -> None:
    """Out of a fault: once the late ticks have caught up, clear it."""
    d = link.d
    if d.loop.state != "fault":
        return
    tick = d.loop.tick
    until(lambda: d.loop.tick > tick + 300 and d.loop.records(d.loop.seq - 1, d.loop.seq)[0][8]
          < 1e-3, d, what="on time again")
    link.ok("clear_fault")
    until(lambda: d.loop.state == "idle", d, what="idle after the fault")


def _enabled(link: Link) -> None:
    d = link.d
    if d.loop.state != "running":
        link.ok("enable_output")
        until(lambda: d.loop.state == "running", d, what="running")
    link.ok("abort")
    _settled(link)
    lim = d.cfg.limits
    if not lim.x_min + 1e-7 < d.loop.setpoint_state(d.loop.tick)[0] < lim.x_max - 1e-7:
        m = link.ok("move_to", {"x": 0.5 * (lim.x_min + lim.x_max)})
        until(lambda: link.ok("trajectory_status", {"id": m["id"]})["state"] == "done", d,
              what="at mid travel")


def reach(link: Link, state: str, gains: dict) -> None:
    d = link.d
    # the last round's requests taken first: a disable_output still in the loop's request
    # bits would otherwise be taken after _enabled saw "running" (seen once: the queued
    # state's start_trajectory then got NOT_ENABLED)
    _settled(link)
    _recover(link)
    _restore_gains(link, gains)
    lim = d.cfg.limits
    mid = 0.5 * (lim.x_min + lim.x_max)
    if state == "idle":
        link.ok("disable_output")
        until(lambda: d.loop.state == "idle", d, what="idle")
        _settled(link)
        return
    if state == "fault":
        link.ok("debug_stall", {"seconds": 0.3})
        until(lambda: d.loop.state == "fault", d, what="fault")
        return
    _enabled(link)
    if state == "moving":
        x = d.loop.setpoint_state(d.loop.tick)[0]
        link.ok("move_to", {"x": lim.x_min + 1e-6 if x > mid else lim.x_max - 1e-6})
    elif state == "queued":
        x = d.loop.setpoint_state(d.loop.tick)[0]
        up = link.ok("load_trajectory", {"x": {"frame": 1, "dtype": "<f8", "shape": [300]}},
                     [np.full(300, x).tobytes()])
        link.ok("start_trajectory", {"id": up["id"], "at": d.loop.tick / RATE + 5.0})
        assert d.registry.get(up["id"]).state is TrajState.QUEUED
    elif state == "running":
        up = link.ok("load_trajectory", {"name": "sine", "params": {"cycles": 1.0}})
        link.ok("start_trajectory", {"id": up["id"], "approach": True})


# --------------------------------------------------------------------- what must not change
NATURAL = {TrajState.LOADED: {TrajState.LOADED},
           TrajState.QUEUED: set(TrajState),
           TrajState.RUNNING: {TrajState.RUNNING, TrajState.DONE},
           TrajState.DONE: {TrajState.DONE}, TrajState.CANCELLED: {TrajState.CANCELLED}}


def observe(d: Daemon) -> dict:
    # the loop's pending requests before its state: the loop takes a request (the state
    # changes) and then clears its bit, so read the other way round an enable taken between
    # the two reads looked like a state change with nothing pending (seen once in CI)
    pending = d.loop.requests_pending
    return {"pending": pending, "loop": d.loop.state, "cp": d.cp,
            "retune": d.retune, "excite": d.excite, "last_id": d.registry.last_id,
            "reg": {t.id: t.state for t in d.registry}, "waiting": d.registry.waiting,
            "held": d.registry.held_upto, "stopping": d.stopping}


def unchanged(before: dict, after: dict) -> list[str]:
    """What a rejected request changed, beyond what the loop does by itself meanwhile."""
    bad = []
    if after["loop"] != before["loop"] and not before["pending"] and after["loop"] != "fault":
        bad.append(f"loop {before['loop']} -> {after['loop']}")
    own_gains = before["retune"] is None and before["excite"] is None
    if own_gains and (after["cp"] is not before["cp"] or after["retune"] is not None):
        bad.append(f"gains {before['cp']} -> {after['cp']}")
    for k in ("last_id", "held", "stopping"):
        if after[k] != before[k]:
            bad.append(f"{k} {before[k]} -> {after[k]}")
    if before["waiting"] is None and after["waiting"] is not None:
        bad.append("a trajectory waits for the loop")
    for tid, st in before["reg"].items():
        now = after["reg"].get(tid)
        allowed = NATURAL[st] | ({TrajState.CANCELLED} if not own_gains
                                 or after["loop"] == "fault" else set())
        if now not in allowed:
            bad.append(f"trajectory {tid} {st.value} -> {now}")
    return bad


# --------------------------------------------------------------------- the fuzz
def test_fuzzed_requests_in_every_state_never_internal_and_change_nothing_when_refused(d, link):
    gains = d.cp.to_dict()
    hello = link.ok("hello")
    assert set(hello["params"]) == set(d.commands)

    def context():
        return {"ids": [t.id for t in d.registry][-20:], "time": d.loop.tick / RATE}

    fz = Fuzzer(hello, seed=16, context=context, no_valid=frozenset({"shutdown", "debug_stall"}))
    codes, kinds, per_cmd = Counter(), Counter(), Counter()
    first: dict = {}
    problems = []
    per_state = FUZZ_REQUESTS // (ROUNDS * len(STATES))
    link.slowest = 0.0
    t0 = time.monotonic()
    for state in STATES * ROUNDS:
        reach(link, state, gains)
        for _ in range(per_state):
            f = fz.next()
            before = observe(d)
            replies = link.exchange(f.frames)
            after = observe(d)
            assert len(replies) == 1, (f, replies)
            rep = replies[0]
            codes[code(rep)] += 1
            kinds[f.kind] += 1
            per_cmd[f.cmd] += 1
            if f.rid is not None:
                assert rep["id"] == f.rid, (f, rep)          # echoed whenever readable
            if code(rep) == "INTERNAL":
                problems.append(f"INTERNAL in {state}: {f} -> {rep}")
            if not rep["ok"]:
                why = unchanged(before, after)
                if why:
                    problems.append(f"{state}: {f.cmd} {f.kind} {rep['error']} changed {why}")
            key = repr(f.frames)
            if f.kind == "retry" and key in first and f.cmd not in (
                    "hello", "describe", "status", "get_controller", "snapshot",
                    "trajectory_status") and first[key]["ok"] is False:
                assert rep == first[key], "a retried failed request got another reply"
            first.setdefault(key, rep)
    elapsed = time.monotonic() - t0
    reach(link, "idle", gains)
    total = sum(codes.values())
    print(f"\n{total} requests in {elapsed:.1f} s, the slowest held the serving thread "
          f"{link.slowest * 1e3:.0f} ms: {dict(codes)}; kinds {dict(kinds)}")
    assert not problems, "\n".join(problems[:20])
    assert total >= 2000 and codes["INTERNAL"] == 0
    assert set(per_cmd) - {None} == set(d.commands)                 # every command
    assert codes["OK"] > 200 and codes["BAD_PARAMS"] > 300          # both sides exercised
    assert not link.dealer.poll(50)                                 # no stray replies
    assert link.slowest < 1.0             # no handler waits (issue 16 item 10); generous here
    assert d.cp.to_dict() == gains


# --------------------------------------------------------------------- regressions
@pytest.mark.parametrize("fields", [
    {"f0": math.inf}, {"duration": math.inf}, {"df": math.inf}, {"f0": 1e308},
    {"df": 1e308}, {"duration": 1e308}, {"f0": 2**63}, {"df": 2**63}, {"duration": 2**63},
    {"duration": 100.0}, {"duration": 3000.0, "df": 1.0}])
def test_a_stepped_sine_that_would_never_end_is_refused_at_once(d, link, fields):
    """Issue 16 item 1: the generation looped forever (f0 Infinity) or for ~exp(duration)."""
    n = d.registry.last_id
    t0 = time.monotonic()
    rep = link.ask("load_trajectory", {"name": "stepped-sine", "params": fields})
    assert time.monotonic() - t0 < 0.5
    assert code(rep) in ("BAD_PARAMS", "LIMIT"), rep
    assert d.registry.last_id == n


def test_a_stepped_sine_is_the_same_as_stepping_cycle_by_cycle():
    from piezod.references import SteppedSine

    r = SteppedSine(f0=0.3, df=0.05, duration=100.0)
    starts, f, t = [], 0.3, 0.0
    while t < 100.0:
        starts.append((t, f))
        t += 1.0 / f
        f += 0.05
    assert np.array_equal(r._t0, [s for s, _ in starts])
    assert np.array_equal(r._fr, [f for _, f in starts])


def test_a_sine_of_6000_cycles_is_refused_before_it_is_generated(d, link, monkeypatch):
    """Issue 16 item 10: 3e7 samples (1.6 GB, 3 s) were made before the cap was checked."""
    from piezod.references import Reference

    made = []
    monkeypatch.setattr(Reference, "volts", lambda self, t: made.append(len(t)))
    t0 = time.monotonic()
    rep = link.ask("load_trajectory", {"name": "sine", "params": {"cycles": 6000}})
    assert code(rep) in ("BAD_PARAMS", "LIMIT") and "s" in rep["error"]["message"]
    assert time.monotonic() - t0 < 0.2 and made == []
    monkeypatch.undo()
    rep = link.ask("load_trajectory", {"name": "sine", "params": {"cycles": 500.0}})
    assert code(rep) == "LIMIT" and "over the cap of" in rep["error"]["message"]   # 2.5e6


@pytest.mark.parametrize("cmd,params,want", [
    ("set_controller", {"kind": 5}, "BAD_PARAMS"),
    ("set_controller", {"kind": None}, "BAD_PARAMS"),
    ("set_controller", {"eta": True}, "BAD_PARAMS"),
    ("set_controller", {"slew": math.nan}, "BAD_PARAMS"),
    ("set_controller", {"slew": -1.0}, "BAD_PARAMS"),
    ("set_controller", {"lambda1": 1e300}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": {"freq": "0.4"}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": {"freq": {"a": 1}}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": {"freq": [0.4]}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": {"freq": None}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "ramp", "params": {"levels": "10,140"}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "ramp", "params": {"levels": [10, None]}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "ramp-hold", "params": {"hold": math.nan}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "ramp-hold", "params": {"hold": math.inf}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "ramp-hold", "params": {"hold": 2**63}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": {"cycles": math.nan}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": {"cycles": math.inf}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": {"cycles": 2**63}}, "BAD_PARAMS"),
    ("load_trajectory", {"name": ["sine"]}, "BAD_PARAMS"),
    ("load_trajectory", {"name": "sine", "params": [1]}, "BAD_PARAMS"),
    ("excite", {"signal": ["sine"]}, "BAD_PARAMS"),
    ("excite", {"signal": {"sine": 1}}, "BAD_PARAMS"),
    ("excite", {"signal": "sine", "settle": math.inf}, "BAD_PARAMS"),
    ("start_trajectory", {"id": True}, "BAD_PARAMS"),
    ("trajectory_status", {"id": True}, "BAD_PARAMS"),
    ("trajectory_status", {"id": 1.0}, "BAD_PARAMS"),
    ("cancel_trajectory", {"id": "1"}, "BAD_PARAMS"),
    ("move_to", {"x": True}, "BAD_PARAMS"),
    ("move_to", {"x": 1.0}, "LIMIT"),
    ("move_to", {"x": 10e-6, "speed": 1}, "BAD_PARAMS"),
    ("snapshot", {"seconds": math.nan}, "BAD_PARAMS"),
    ("snapshot", {"seconds": -1}, "BAD_PARAMS"),
    ("status", {"verbose": True}, "BAD_PARAMS"),
    ("debug_stall", {"seconds": 1e308}, "BAD_PARAMS"),
])
def test_wrongly_typed_or_unbounded_parameters_are_refused_naming_them(d, link, cmd, params,
                                                                        want):
    """Issue 16 item 9: these answered INTERNAL, or were taken by truthiness."""
    before = observe(d)
    rep = link.ask(cmd, params)
    assert code(rep) == want, rep
    inner = params.get("params")
    named = next(iter(inner)) if isinstance(inner, dict) else list(params)[-1]
    msg = rep["error"]["message"]
    assert named in msg and ("got" in msg or "unknown parameter" in msg), msg
    assert not unchanged(before, observe(d))


def test_approach_must_be_a_bool_and_at_bounded(d, link):
    """Issue 16 item 9: a string started an approach move; huge `at` answered INTERNAL or
    blocked the mailbox until restart."""
    reach(link, "enabled", d.cp.to_dict())
    up = link.ok("load_trajectory", {"name": "sine"})          # not at the setpoint
    for params, want in (({"approach": "yes"}, "BAD_PARAMS"), ({"approach": 1}, "BAD_PARAMS"),
                         ({"approach": None}, "BAD_PARAMS"), ({"at": 1e9}, "LIMIT"),
                         ({"at": 1e300}, "LIMIT"), ({"at": math.inf}, "BAD_PARAMS"),
                         ({"at": -1e300, "approach": False}, "LIMIT")):
        rep = link.ask("start_trajectory", {"id": up["id"], **params})
        assert code(rep) == want, (params, rep)
        assert d.loop.mailbox() is None and d.registry.get(up["id"]).state is TrajState.LOADED
    r = link.ok("start_trajectory", {"id": up["id"], "approach": True, "at": -1e300})
    assert r["approach"] > 0                                  # a past time: at once
    link.ok("abort")


def test_v_must_be_the_integer_version():
    from piezod.protocol import decode_request

    for v in (1.0, True, "1", None, 2):
        with pytest.raises(ProtocolError) as ei:
            decode_request([msgpack.packb({"v": v, "id": 3, "cmd": "status"})])
        assert ei.value.code == Code.BAD_VERSION and ei.value.rid == 3


@pytest.mark.parametrize("env,want", [
    ({"v": PROTOCOL_VERSION, "id": 41, "cmd": "status", "params": "x"}, "BAD_PARAMS"),
    ({"v": 2, "id": 42, "cmd": "status"}, "BAD_VERSION"),
    ({"v": 1.0, "id": "s43", "cmd": "status"}, "BAD_VERSION"),
    ({"v": PROTOCOL_VERSION, "id": 44, "cmd": 5}, "BAD_MESSAGE"),
    ({"v": PROTOCOL_VERSION, "id": "s45", "cmd": "nope"}, "UNKNOWN_COMMAND"),
])
def test_error_replies_echo_a_readable_id(link, env, want):
    """Issue 16 item 13: these replied with id null, and Client discarded them."""
    (rep,) = link.exchange([msgpack.packb(env)])
    assert code(rep) == want and rep["id"] == env["id"]


@pytest.mark.parametrize("rid", ["retry-1", "c" * 32 + "-1"])      # short; a Client's kind
def test_a_retried_failed_request_gets_the_same_error_and_does_not_run(d, link, rid):
    """Issue 16 item 12: error replies were not stored, so a retry ran again."""
    gains = d.cp.to_dict()
    reach(link, "idle", gains)
    msg = encode_request(rid, "move_to", {"x": 12e-6})
    (first,) = link.exchange([msg])
    assert code(first) == "NOT_ENABLED"
    reach(link, "enabled", gains)
    n = d.registry.last_id
    (again,) = link.exchange([msg])                         # the same id from the same client
    assert again == first and d.registry.last_id == n       # the stored error, no move
    rep = link.ask("move_to", {"x": 12e-6})                 # a new id runs
    assert rep["ok"] and d.registry.last_id == n + 1
    # a read-only command's retry runs again: it changes nothing
    st = encode_request("retry-2", "status")
    (a,) = link.exchange([st])
    (b,) = link.exchange([st])
    assert a["ok"] and b["ok"] and b["result"]["seq"] >= a["result"]["seq"]


def test_the_retry_cache_has_a_byte_budget_and_skips_large_replies():
    """Issue 16 item 11: it kept 1000 replies whole, snapshots included."""
    cache = ReplyCache(count=1000, size=10_000, max_reply=4000)
    for i in range(50):
        cache.put((b"c", i), [b"x" * 900])
    assert cache.bytes <= 10_000 and len(cache) < 50
    assert (b"c", 49) in cache and (b"c", 0) not in cache        # the oldest went first
    cache.put((b"c", "big"), [b"y" * 5000])
    assert (b"c", "big") in cache and cache.get((b"c", "big")) is None
    assert cache.bytes <= 10_000


def test_a_retried_large_reply_is_a_coded_error(d, link, monkeypatch):
    monkeypatch.setattr(d.dispatch, "replies", ReplyCache(max_reply=20))
    msg = encode_request("big-1", "enable_output")             # a reply over 20 bytes
    (a,) = link.exchange([msg])
    (b,) = link.exchange([msg])
    assert a["ok"] and code(b) == "BUSY" and "new id" in b["error"]["message"]


def _traj(r: Registry, n: int):
    return r.new("upload", np.zeros(n), np.zeros(n), np.zeros(n))


def test_the_registry_has_a_byte_budget_and_never_evicts_an_active_trajectory():
    """Issue 16 item 11: 100 trajectories with x, v, a were kept (4.7 GB at the cap)."""
    r = Registry(keep=100, max_bytes=24 * 1000 * 4)      # four trajectories of 1000 samples
    a, b, c = _traj(r, 1000), _traj(r, 1000), _traj(r, 1000)
    r.queue(a, 10, handed=True)                          # active: never evicted
    r.refresh(playing=0, done=0)
    b.state = TrajState.DONE                             # finished: the first to go
    _traj(r, 1000)
    e = _traj(r, 1000)
    assert r.nbytes <= r.max_bytes
    assert r.get(a.id) is a and r.get(c.id) is c and r.get(e.id) is e
    with pytest.raises(ProtocolError) as ei:
        r.get(b.id)
    assert ei.value.code == Code.NOT_FOUND
    with pytest.raises(ProtocolError) as ei:             # does not fit beside the active one
        _traj(r, 3500)
    assert ei.value.code == Code.LIMIT
    n = r.last_id
    assert r.get(a.id) is a and r.last_id == n and r.nbytes <= r.max_bytes


def test_hello_lists_every_command_s_parameters(link):
    h = link.ok("hello")
    assert set(h["params"]) == set(h["commands"])
    x, tol, settle = h["params"]["move_to"]
    assert x["name"] == "x" and x["type"] == "number" and x["unit"] == "m"
    assert (tol["name"], tol["unit"], tol["above_min"]) == ("tolerance", "m", True)
    assert (settle["name"], settle["unit"], settle["max"]) == ("settle", "s", 10.0)
    assert x["required"] and x["limit"] and x["min"] == h["limits"]["x_min"]
    st = {p["name"]: p for p in h["params"]["start_trajectory"]}
    assert st["approach"]["type"] == "bool" and st["id"]["type"] == "integer"
    sine = {p["name"]: p for p in h["reference_params"]["sine"]}
    assert sine["freq"]["unit"] == "Hz" and sine["freq"]["default"] == 0.2
