"""piezod.bluesky (issue 20, part 1): the ophyd-async device of a piezod axis and its flyer,
run by a real bluesky RunEngine against real daemons on the simulated plant."""

from __future__ import annotations

import asyncio
import os
import threading
import time

import numpy as np
import pytest

pytest.importorskip("ophyd_async", reason="the bluesky extra is not installed: "
                    "pip install 'piezod[bluesky]'")
pytest.importorskip("bluesky", reason="the bluesky extra is not installed: "
                    "pip install 'piezod[bluesky]'")

import bluesky.plan_stubs as bps  # noqa: E402
import bluesky.plans as bp  # noqa: E402
import bluesky.preprocessors as bpp  # noqa: E402
from bluesky import RunEngine  # noqa: E402
from bluesky.run_engine import call_in_bluesky_event_loop  # noqa: E402
from bluesky.utils import FailedStatus  # noqa: E402
from ophyd_async.core import init_devices  # noqa: E402

from piezod.bluesky import AxisFault, MoveStopped, PiezodAxis, PiezodFlyer  # noqa: E402
from piezod.client import Client  # noqa: E402
from helpers import RATE, start_sim_daemon, stop_daemon, wait_for  # noqa: E402

pytestmark = pytest.mark.e2e

HOME = 20e-6             # m: inside the simulated plant's limits


# consecutive late ticks that fault: 200, not 50, so that a busy machine (a shared VM) does
# not fault the loop under these tests; debug_stall's 0.5 s (500 ticks) still does
OVERRUN_LIMIT = 200
STALL = 0.5              # s


def _start(rd):
    os.environ["PIEZOD_TEST_HOOKS"] = "1"          # debug_stall, for the fault test
    try:
        return start_sim_daemon(rd, "--set", f"safety.overrun_limit={OVERRUN_LIMIT}")
    finally:
        del os.environ["PIEZOD_TEST_HOOKS"]


def _ready(rd):
    with Client(runtime_dir=rd) as c:
        c.enable()
        wait_for(lambda: c.status()["state"] == "running", what="closed loop")
        c.move_to(HOME, on_target=True)


@pytest.fixture(scope="module")
def daemons(tmp_path_factory):
    rds = [tmp_path_factory.mktemp("bs-a"), tmp_path_factory.mktemp("bs-b")]
    procs = []
    try:
        for rd in rds:
            procs.append(_start(rd))        # kept first: stopped whatever fails next
            _ready(rd)
        yield rds
    finally:
        for p in procs:
            stop_daemon(p)


@pytest.fixture(scope="module")
def rig(daemons):
    """A RunEngine, its documents, the two axes, a flyer of one and of both, and a Client
    of each daemon."""
    RE = RunEngine({}, call_returns_result=True)
    docs: list[tuple[str, dict]] = []
    RE.subscribe(lambda name, doc: docs.append((name, doc)))
    with init_devices():
        x = PiezodAxis(runtime_dir=daemons[0])
        y = PiezodAxis(runtime_dir=daemons[1])
        fx = PiezodFlyer(x)
        fxy = PiezodFlyer([x, y])
    clients = [Client(runtime_dir=rd) for rd in daemons]
    yield type("Rig", (), dict(RE=RE, docs=docs, x=x, y=y, fx=fx, fxy=fxy, cx=clients[0],
                               cy=clients[1], rds=daemons))
    for c in clients:
        c.close()


@pytest.fixture
def rig_(rig):
    """The rig with its document list emptied, each axis home and on target."""
    rig.docs.clear()
    for c in (rig.cx, rig.cy):
        st = c.status()
        if st["state"] == "fault":
            c.call("clear_fault")
            wait_for(lambda: c.status()["state"] == "idle", what="fault cleared")
        if c.status()["state"] != "running":
            c.enable()
            wait_for(lambda: c.status()["state"] == "running", what="closed loop")
        c.move_to(HOME, on_target=True)
    return rig


def _events(docs, stream="primary"):
    desc = {d["uid"] for n, d in docs if n == "descriptor" and d["name"] == stream}
    return [d for n, d in docs if n == "event" and d["descriptor"] in desc]


def _quiet(c: Client) -> bool:
    """Nothing playing or queued on the daemon (by one status)."""
    st = c.status()
    return not (st["trajectory"] or st["queued"])


def _cause(exc: BaseException) -> BaseException:
    """The device's own exception behind the RunEngine's FailedStatus."""
    while isinstance(exc, FailedStatus) and exc.__cause__ is not None:
        exc = exc.__cause__
    return exc


# ---------------------------------------------------------------------- describe, read
def test_describe_gives_units_precision_and_the_daemons_limits(rig_):
    x, hello = rig_.x, rig_.cx.hello()
    dk = call_in_bluesky_event_loop(x.describe())
    assert set(dk) == {"x", "x-setpoint", "x-error", "x-voltage"}
    lim = hello["limits"]
    assert dk["x"]["units"] == "m" and dk["x"]["precision"] == 9
    assert dk["x"]["limits"]["control"] == {"low": lim["x_min"], "high": lim["x_max"]}
    assert dk["x-voltage"]["units"] == "V"
    assert x.hints == {"fields": ["x"]}
    conf = call_in_bluesky_event_loop(x.read_configuration())
    gains = rig_.cx.call("get_controller")
    assert conf["x-controller"]["value"] == gains["kind"]
    assert conf["x-kp"]["value"] == gains["kp"] and conf["x-lambda1"]["value"] == gains["lambda1"]
    assert conf["x-rate"]["value"] == RATE and conf["x-backend"]["value"] == "sim"
    cdk = call_in_bluesky_event_loop(x.describe_configuration())
    assert cdk["x-lambda1"]["units"] == "1/s" and cdk["x-rate"]["units"] == "Hz"


def test_a_read_is_the_daemons_position_now_stamped_with_its_clock(rig_):
    x, c = rig_.x, rig_.cx
    clock = c.hello()["clock"]
    before = c.status()
    r = call_in_bluesky_event_loop(x.read())
    after = c.status()
    t0 = clock["tick0_realtime"]
    # stamped with daemon time mapped to the wall clock, between the two statuses asked
    assert t0 + before["time"] <= r["x"]["timestamp"] <= t0 + after["time"]
    assert abs(r["x"]["timestamp"] - time.time()) < 1.0
    assert abs(r["x"]["value"] - HOME) <= before["on_target_tolerance"]
    assert r["x-setpoint"]["value"] == pytest.approx(HOME, abs=1e-15)
    loc = call_in_bluesky_event_loop(x.locate())
    assert loc["setpoint"] == pytest.approx(HOME, abs=1e-15)
    assert abs(loc["readback"] - HOME) <= before["on_target_tolerance"]


def test_a_subscribed_readback_follows_telemetry_until_cleared(rig_):
    x = rig_.x
    seen: list[dict] = []

    async def watch():
        x.position.subscribe_reading(seen.append)
        try:
            await x.set(HOME + 1e-6)
            wait = time.monotonic() + 2
            while len(seen) < 12 and time.monotonic() < wait:   # ~20 blocks a second
                await asyncio.sleep(0.02)
        finally:
            x.position.clear_sub(seen.append)
        return x._feeding

    feeding = call_in_bluesky_event_loop(watch())
    assert feeding is None                       # cleared: telemetry no longer fed
    values = [r["x"]["value"] for r in seen]
    stamps = [r["x"]["timestamp"] for r in seen]
    assert len(seen) >= 12 and len(set(values)) >= 5
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))
    assert abs(values[-1] - (HOME + 1e-6)) <= rig_.cx.status()["on_target_tolerance"]


# ---------------------------------------------------------------------- moves
def test_mv_returns_on_target_at_the_point_with_progress_in_metres(rig_):
    x, c = rig_.x, rig_.cx
    target = HOME + 1.3e-6
    updates = []

    async def move():
        st = x.set(target)
        st.watch(lambda **kw: updates.append(kw))
        await st
        return c.status()         # right away: the daemon must say on target already

    st = call_in_bluesky_event_loop(move())
    assert st["on_target"] is True
    assert st["setpoint"] == pytest.approx(target, abs=1e-15)
    assert abs(st["position"] - target) <= st["on_target_tolerance"]
    assert updates and all(u["unit"] == "m" and u["target"] == target for u in updates)
    assert updates[0]["initial"] == pytest.approx(HOME, abs=st["on_target_tolerance"])
    assert abs(updates[-1]["current"] - target) <= st["on_target_tolerance"]
    # and through the RunEngine
    rig_.RE(bps.mv(x, HOME))
    st = c.status()
    assert st["on_target"] is True and st["setpoint"] == pytest.approx(HOME, abs=1e-15)


def test_a_move_not_on_target_in_time_fails_with_a_timeout(rig_):
    from piezod.client import DaemonTimeout

    # 1 us past its planned duration: it starts 20 ms after the request and settles 10 ms
    with pytest.raises(FailedStatus) as ei:
        rig_.RE(bps.abs_set(rig_.x, HOME + 1e-6, timeout=1e-6, wait=True))
    assert isinstance(_cause(ei.value), DaemonTimeout), repr(_cause(ei.value))
    with pytest.raises(FailedStatus) as ei:
        rig_.RE(bps.abs_set(rig_.x, HOME, timeout=-1, wait=True))
    assert "timeout must be a positive number of seconds" in str(_cause(ei.value))


def test_a_target_outside_the_limits_fails_the_plan_and_moves_nothing(rig_):
    lim = rig_.cx.hello()["limits"]
    with pytest.raises(Exception) as ei:
        rig_.RE(bps.mv(rig_.x, lim["x_max"] + 1e-6))
    assert isinstance(_cause(ei.value), ValueError)
    assert "outside the daemon's position limits" in str(_cause(ei.value))
    with pytest.raises(Exception) as ei:
        rig_.RE(bps.mv(rig_.x, float("nan")))
    assert "finite" in str(_cause(ei.value))
    assert rig_.cx.status()["setpoint"] == pytest.approx(HOME, abs=1e-15)


def test_scan_readbacks_are_at_each_point_and_fresh_in_every_event(rig_):
    x, c = rig_.x, rig_.cx
    tol = c.status()["on_target_tolerance"]
    points = np.linspace(HOME, HOME + 0.4e-6, 5)
    rig_.RE(bp.scan([x], x, points[0], points[-1], len(points)))
    ev = _events(rig_.docs)
    assert len(ev) == len(points)
    got = np.array([e["data"]["x"] for e in ev])
    assert np.all(np.abs(got - points) <= tol), (got - points) / 1e-9
    # not stale: each event its own position, setpoint and stamp
    assert len(set(got.tolist())) == len(points)
    assert np.allclose([e["data"]["x-setpoint"] for e in ev], points, rtol=0, atol=1e-15)
    stamps = [e["timestamps"]["x"] for e in ev]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))


def test_rel_scan_is_about_the_setpoint_and_returns_there(rig_):
    x, c = rig_.x, rig_.cx
    tol = c.status()["on_target_tolerance"]
    rig_.RE(bp.rel_scan([x], x, -0.2e-6, 0.2e-6, 3))
    got = np.array([e["data"]["x"] for e in _events(rig_.docs)])
    assert np.all(np.abs(got - (HOME + np.array([-0.2e-6, 0.0, 0.2e-6]))) <= tol)
    st = c.status()
    assert st["setpoint"] == pytest.approx(HOME, abs=1e-15)     # reset_positions_wrapper


def test_a_stop_during_a_move_fails_the_plan(rig_):
    x, c = rig_.x, rig_.cx

    def playing():
        """Until the daemon plays the move (a deadline, not a guess at its timing)."""
        deadline = time.monotonic() + 5
        while not c.status()["trajectory"]:
            assert time.monotonic() < deadline, "the move did not start"
            yield from bps.sleep(0.005)

    def plan_stopped_by_the_plan():
        yield from bps.abs_set(x, HOME + 10e-6, group="m")
        yield from playing()
        yield from bps.stop(x)
        yield from bps.wait("m")

    with pytest.raises(FailedStatus) as ei:
        rig_.RE(plan_stopped_by_the_plan())
    assert isinstance(_cause(ei.value), MoveStopped), repr(_cause(ei.value))
    # quiet: nothing playing or queued (the RunEngine's own stop at the run's end queues
    # one), so the next trajectory seen playing is the next plan's move
    wait_for(lambda: _quiet(c), 5.0, "the stops played")
    st = c.status()
    assert abs(st["setpoint"] - (HOME + 10e-6)) > 1e-6     # it stopped on the way

    def plan_stopped_by_another_client():       # a move of more than 1 um: > 0.3 s
        yield from bps.abs_set(x, HOME + 10e-6, group="m")
        yield from playing()
        with Client(runtime_dir=rig_.rds[0]) as other:
            other.stop()
        yield from bps.wait("m")

    with pytest.raises(FailedStatus) as ei:
        rig_.RE(plan_stopped_by_another_client())
    assert isinstance(_cause(ei.value), MoveStopped)
    assert "cancelled on the daemon" in str(_cause(ei.value))


def test_a_stop_right_after_set_fails_it_before_anything_moves(rig_):
    x, c = rig_.x, rig_.cx

    async def set_then_stop():
        st = x.set(HOME + 5e-6)
        await x.stop()                     # before the move was sent
        try:
            await st
        except MoveStopped as exc:
            return exc
        return None

    exc = call_in_bluesky_event_loop(set_then_stop())
    assert isinstance(exc, MoveStopped) and "before it was sent" in str(exc), repr(exc)
    wait_for(lambda: _quiet(c), 5.0, "quiet")
    assert abs(c.status()["setpoint"] - HOME) < 1e-9      # it never went


def test_a_fault_of_the_daemon_fails_the_move(rig_):
    x, c = rig_.x, rig_.cx
    done = threading.Event()

    def stall_once_moving():
        wait_for(lambda: c.status()["trajectory"], 5.0, "the move playing")
        c.call("debug_stall", {"seconds": STALL})   # 500 late ticks: an overrun fault
        done.set()

    t = threading.Thread(target=stall_once_moving)
    t.start()
    try:
        with pytest.raises(FailedStatus) as ei:
            rig_.RE(bps.mv(x, HOME + 10e-6))
    finally:
        t.join(10)
    assert done.is_set()
    exc = _cause(ei.value)
    assert isinstance(exc, AxisFault) and "faulted" in str(exc), repr(exc)
    assert c.status()["state"] == "fault"


# ---------------------------------------------------------------------- flying
def _ring_rows(c: Client, tid: int) -> tuple[np.ndarray, list[str], int]:
    snap = c.call("snapshot", {"seconds": 5.0})
    rows = np.frombuffer(snap["data"], dtype=snap["dtype"]).reshape(snap["shape"])
    fields = list(snap["fields"])
    mine = np.flatnonzero(rows[:, fields.index("traj")] == tid)
    return rows[mine], fields, int(snap["seq"]) + mine


def _wave(n: int, x0: float, amp: float) -> np.ndarray:
    t = np.arange(n) / RATE
    return x0 + amp * (1 - np.cos(2 * np.pi * t / (n / RATE))) / 2     # at rest at both ends


def test_a_fly_plan_collects_every_tick_as_the_daemon_recorded_it(rig_):
    fx, c = rig_.fx, rig_.cx
    pos = _wave(400, HOME + 0.5e-6, 1e-6)

    def plan():
        yield from bps.prepare(fx, pos, wait=True)
        yield from bp.fly([fx])

    rig_.RE(plan())
    pages = [d for n, d in rig_.docs if n == "event_page"]
    assert len(pages) == 1
    data = {k: np.array(v) for k, v in pages[0]["data"].items()}
    assert len(data["x"]) == len(pos)
    assert np.all(np.diff(data["x-tick"]) == 1)                        # gap-free
    assert np.array_equal(data["x-setpoint"], pos)                     # the samples asked
    tid = fx._flights[0].id
    rows, fields, seqs = _ring_rows(c, tid)
    skip = len(rows) - len(pos)                                        # the approach
    assert skip >= 0
    for key, field in (("x", "x"), ("x-setpoint", "x_d"), ("x-error", "e"), ("x-voltage", "u")):
        assert np.array_equal(data[key], rows[skip:, fields.index(field)]), key
    assert np.array_equal(data["x-tick"], seqs[skip:])
    t0 = c.hello()["clock"]["tick0_realtime"]
    assert np.allclose(pages[0]["timestamps"]["x"], t0 + rows[skip:, fields.index("t")],
                       rtol=0, atol=1e-6)
    # rows lost in transit are refilled from the ring: the same rows
    f = fx._flights[0]
    f.rows, f.seqs, f.gaps = [f.rows[0][:10]], [f.seqs[0][:10]], 1
    call_in_bluesky_event_loop(fx._from_ring(f))
    again = fx.rows()["x"]
    assert np.array_equal(again["x"], data["x"]) and np.array_equal(again["seq"], data["x-tick"])


def test_two_axes_fly_from_one_start_instant(rig_):
    fxy, cx, cy = rig_.fxy, rig_.cx, rig_.cy
    n = 300
    rig_.RE(bps.prepare(fxy, [_wave(n, HOME, 1e-6), _wave(n, HOME + 1e-6, -0.5e-6)],
                        wait=True))
    rig_.RE(bp.fly([fxy]))
    page = [d for n_, d in rig_.docs if n_ == "event_page"][0]
    assert len(page["data"]["x"]) == len(page["data"]["y"]) == n
    firsts = []
    for c, f in zip((cx, cy), fxy._flights):
        rows, fields, _ = _ring_rows(c, f.id)
        skip = len(rows) - n
        firsts.append(c.hello()["clock"]["tick0_monotonic"] + rows[skip, fields.index("t")])
    assert abs(firsts[0] - firsts[1]) <= 1.0 / RATE + 1e-9      # within one period


def test_a_stopped_flight_fails_complete(rig_):
    fx, c = rig_.fx, rig_.cx

    @bpp.run_decorator()
    def plan():
        yield from bps.prepare(fx, _wave(3000, HOME, 2e-6), wait=True)
        yield from bps.kickoff(fx, wait=True)
        yield from bps.complete(fx, wait=False, group="c")
        yield from bps.sleep(0.3)
        c.call("abort")
        yield from bps.wait("c")

    with pytest.raises(Exception) as ei:
        rig_.RE(plan())
    assert isinstance(_cause(ei.value), MoveStopped), repr(_cause(ei.value))


@pytest.mark.parametrize("bad, what", [
    (np.array([HOME, np.nan, HOME]), "not finite"),
    (np.full((2, 5), HOME), "2 position arrays for 1 axes"),
    ([np.full((2, 2), HOME)], "1-D"),
    (np.array([HOME]), "at least 2 samples"),
    (np.array([HOME, 1.0]), "outside the daemon's limits"),
])
def test_bad_positions_are_refused_before_anything_is_sent(rig_, bad, what):
    with pytest.raises(Exception) as ei:
        rig_.RE(bps.prepare(rig_.fx, bad, wait=True))
    exc = _cause(ei.value)
    assert isinstance(exc, ValueError) and what in str(exc), repr(exc)


def test_positions_the_daemon_refuses_fail_prepare_with_its_error(rig_):
    from piezod.client import DaemonError
    from piezod.protocol import Code

    jump = np.array([HOME, HOME, HOME + 5e-6, HOME + 5e-6])   # 5 um in a tick: past v_max
    with pytest.raises(FailedStatus) as ei:
        rig_.RE(bps.prepare(rig_.fx, jump, wait=True))
    exc = _cause(ei.value)
    assert isinstance(exc, DaemonError) and exc.code == Code.LIMIT, repr(exc)


# ---------------------------------------------------------------------- the docs
def test_the_docs_example_runs(rig_):
    """docs/bluesky.md's example, run as it is written (in a fresh interpreter) against the
    first daemon, prints what the doc says it does."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "bluesky.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", doc, re.S)
    assert len(blocks) == 1, "docs/bluesky.md should hold one python example"
    r = subprocess.run([sys.executable, "-c", blocks[0]], capture_output=True, text=True,
                       timeout=60, env={**os.environ, "PZ_DIR": str(rig_.rds[0])})
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    m = re.match(r"on target: True at (\S+) m$", lines[0])
    assert m and abs(float(m.group(1)) - 20e-6) <= rig_.cx.status()["on_target_tolerance"]
    assert sum(line.startswith("x = ") for line in lines) == 5
    assert re.match(r"500 rows, gap-free: True max \|e\|: ", lines[-1]), lines[-1]


# ---------------------------------------------------------------------- bad input
GOOD_HELLO = {"protocol": 1, "units": {"position": "m"}, "rate_hz": 1000.0,
              "limits": {"x_min": 5e-7, "x_max": 3.75e-5}, "clock": {"tick0_realtime": 1.0}}


@pytest.mark.parametrize("change, what", [
    ({"protocol": 2}, "protocol 1"),
    ({"units": {"position": "um"}}, "not m"),
    ({"limits": {"x_min": 1e-5, "x_max": 1e-6}}, "position limits"),
    ({"limits": {"x_min": float("nan"), "x_max": 1e-6}}, "position limits"),
    ({"rate_hz": 0}, "rate_hz"),
    ({"clock": None}, "no clock"),
])
def test_a_hello_that_is_not_a_piezod_axis_is_refused_by_name(change, what):
    with pytest.raises(ConnectionError, match=what):
        PiezodAxis._check_hello({**GOOD_HELLO, **change}, "ipc://somewhere")
    PiezodAxis._check_hello(GOOD_HELLO, "ipc://somewhere")


def test_bad_device_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="move_timeout"):
        PiezodAxis(runtime_dir="/nonexistent", move_timeout=0)
    with pytest.raises(ValueError, match="lead"):
        PiezodFlyer(PiezodAxis(runtime_dir="/nonexistent"), lead=0.01)
    with pytest.raises(ValueError, match="PiezodAxis"):
        PiezodFlyer([])
    with pytest.raises(Exception, match="not connected"):
        PiezodAxis(runtime_dir="/nonexistent").client


@pytest.mark.parametrize("args, what", [
    (["--moves", "0"], "--moves must be at least 1"),
    (["--points", "1"], "--points must be at least 2"),
    (["--step", "1e-3"], "--step must be in"),
    (["--rate", "-5"], "--rate must be a positive"),
])
def test_the_bench_names_a_bad_argument(args, what, capsys):
    from piezod.bluesky.bench import main

    with pytest.raises(SystemExit) as ei:
        main(args)
    assert ei.value.code == 2 and what in capsys.readouterr().err
