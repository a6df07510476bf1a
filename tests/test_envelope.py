"""The loop's envelope (pz_envelope): the configured setpoint range and speed, output range
and slew bound every setpoint and output in C, whatever is handed to the loop; outside
closed loop the output ramps from the voltage the device reports (backend readback).

A real RtLoop on the simulated plant (or on a mailbox the test serves), no daemon."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from helpers import wait_for
from piezod import core
from piezod._core import lib
from piezod.core.mailbox import Mailbox
from piezod.core.rtloop import LoopConfig, RtLoop
from piezod.gains import default_gains
from piezod.hw.base import Backend
from piezod.hw.sim import SimBackend
from piezod.loop_config import Envelope
from piezod.params import PlantOptions, load_preset
from piezod.records import RECORD_FIELDS

RATE = 1000.0                          # Hz
T = 1.0 / RATE                         # s
ENV = Envelope(x_min=2e-6, x_max=30e-6, v_max=2e-3, u_min=0.0, u_max=100.0, slew=2000.0)
COL = {f: i for i, (f, _unit) in enumerate(RECORD_FIELDS)}


def until(pred, timeout=10.0, what="", each=None):
    return wait_for(pred, timeout, what, poll=0.002, each=each)


def sim_loop(env=ENV, gains=None, x0=10e-6, **kw):
    preset = load_preset("pk4fyc2")
    pl = core.Plant(preset.plant, PlantOptions(), RATE, x0=x0)
    ct = core.Controller(gains or default_gains("smcpe-pid"), preset.model, RATE, x0, pl.u0)
    cfg = LoopConfig(rate=RATE, ring_seconds=20.0, safe_u=0.0, envelope=env, **kw)
    return RtLoop(cfg, SimBackend(pl), ct)


@pytest.fixture
def running():
    loop = sim_loop()
    loop.start()
    loop.enable()
    until(lambda: loop.state == "running", what="running")
    yield loop
    loop.shutdown()
    assert loop.join(10.0)


def rows_from(loop, seq0):
    until(lambda: loop.seq > seq0 + 10)
    return loop.records(seq0, loop.seq)


def test_a_trajectory_that_steps_is_cut_to_the_speed_limit_and_flagged(running):
    loop = running
    seq0 = loop.seq
    # 20 um in one tick and out of range, then back: nothing upstream checked it
    x = np.concatenate([np.full(200, 25e-6), np.full(200, 40e-6), np.full(200, 12e-6)])
    z = np.zeros_like(x)
    assert loop.queue(x, z, z, loop.tick + 20, 1)
    until(lambda: loop.L.traj_done_id == 1, what="done")
    r = rows_from(loop, seq0)
    xd = r[:, COL["x_d"]]
    assert np.abs(np.diff(xd)).max() <= ENV.v_max * T * (1 + 1e-12)
    assert xd.max() <= ENV.x_max                       # the 40 um never reached
    flags = r[:, COL["flags"]].astype(int)
    assert (flags & lib.PZ_FLAG_ENVELOPE).any()
    assert loop.envelope_cuts()["setpoint_cuts"] > 0
    # the setpoint ends where it was cut to, and rests there: no step after the end
    assert abs(xd[-1] - 12e-6) < 1e-12


def test_the_output_keeps_the_envelope_when_the_gains_allow_more(running):
    loop = running
    # gains asking for 150 V and 10 kV/s: handed straight to the loop
    wide = dataclasses.replace(default_gains("smcpe-pid"), u_max=150.0, slew=1e4)
    assert loop.set_params(loop.ctrl.params_struct(wide))
    seq0 = loop.seq
    x = np.full(1500, 29.9e-6)                           # a fast climb to the top
    v = np.zeros_like(x)
    x[:100] = np.linspace(10e-6, 29.9e-6, 100)
    assert loop.queue(x, v, v, loop.tick + 20, 2)
    until(lambda: loop.L.traj_done_id == 2, what="done")
    u = rows_from(loop, seq0)[:, COL["u"]]
    assert u.max() <= ENV.u_max
    assert np.abs(np.diff(u)).max() <= ENV.slew * T * (1 + 1e-9)


def test_an_envelope_that_is_not_ordered_or_finite_is_refused():
    for bad in (dict(x_min=5e-6, x_max=1e-6), dict(v_max=0.0), dict(slew=float("inf")),
                dict(u_min=float("nan"))):
        with pytest.raises(core.CoreError):
            sim_loop(env=dataclasses.replace(ENV, **bad))
    with pytest.raises(core.CoreError, match="safe voltage"):
        sim_loop(env=dataclasses.replace(ENV, u_min=10.0))       # safe_u 0 V outside


class MailboxBackend(Backend):
    """The apt backend's mailbox, served by the test: a fixed sample, and the voltage the
    'device' reports it is at."""

    name = "mailbox"

    def __init__(self) -> None:
        self.mailbox = Mailbox(stale_limit=0)
        self.c_read, self.c_write, self.c_ctx = (self.mailbox.c_read, self.mailbox.c_write,
                                                 self.mailbox.c_ctx)
        self.c_readback = self.mailbox.c_readback


def test_outside_closed_loop_the_output_ramps_from_the_voltage_read_back():
    # a device found (or come back) at 60 V while the loop thinks 0 V: the loop ramps the
    # 60 V down at the ramp rate, it never writes 0 V at once
    import threading

    preset = load_preset("pk4fyc2")
    be = MailboxBackend()
    be.mailbox.post(10e-6)
    be.mailbox.post_actual(60.0)
    ct = core.Controller(default_gains("smcpe-pid"), preset.model, RATE, 10e-6, 0.0)
    loop = RtLoop(LoopConfig(rate=RATE, ring_seconds=10.0, safe_u=0.0, ramp_rate=300.0,
                             envelope=ENV), be, ct)
    stop = threading.Event()

    def device() -> None:          # the I/O thread's part: what was written is what it is at
        last = -1
        while not stop.is_set():
            u, seq = be.mailbox.take()
            if seq != last and seq > 0:
                be.mailbox.post_actual(u)
                last = seq
            time.sleep(0.0005)

    io = threading.Thread(target=device)
    loop.start()
    io.start()
    try:
        until(lambda: loop.seq > 0 and loop.records(loop.seq - 1, loop.seq)[0, COL["u"]] == 0.0,
              what="ramped down to the safe voltage")
        u = loop.records(0, loop.seq)[:, COL["u"]]
        assert u[0] >= 60.0 - 300.0 * T - 1e-9        # from the device's voltage, not 0 V
        assert np.abs(np.diff(u)).max() <= 300.0 * T + 1e-9
        assert loop.seq >= 60.0 / (300.0 * T)         # a ramp, not a step
    finally:
        stop.set()
        io.join()
        loop.shutdown()
        assert loop.join(10.0)


# ---------------------------------------------------------------- set_controller tightens only

@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    from piezod.daemon.config import parse_config
    from piezod.daemon.server import Daemon, DaemonConfig

    cfg = parse_config("[limits]\nu_max = \"100 V\"\nslew = \"100 V/s\"\n").override(
        **{"daemon.runtime_dir": str(tmp_path_factory.mktemp("rt")), "daemon.rate": RATE})
    d = Daemon(DaemonConfig.from_config(cfg))
    d.start_loop()
    yield d
    d.stop_loop()


def set_controller(d, **params):
    d.refresh()
    until(lambda: d.retune is None, what="the last retune taken", each=d.periodic)
    return d.commands["set_controller"].handler(d, params, [])


def test_a_kind_change_keeps_the_configured_output_limits(daemon):
    assert (daemon.cp.u_max, daemon.cp.slew) == (100.0, 100.0)
    for kind in ("pi", "smcpe", "smcpe-pid"):
        g = set_controller(daemon, kind=kind)
        assert (g["kind"], g["u_max"], g["slew"]) == (kind, 100.0, 100.0)


@pytest.mark.parametrize("params", [{"slew": 1e300}, {"slew": 101.0}, {"u_max": 150.0},
                                    {"u_min": -1.0}, {"kind": "pi", "u_max": 120.0}])
def test_set_controller_cannot_widen_the_configured_limits(daemon, params):
    from piezod.protocol import Code, ProtocolError

    before = daemon.cp
    with pytest.raises(ProtocolError) as e:
        set_controller(daemon, **params)
    assert e.value.code == Code.LIMIT
    assert "never widen" in str(e.value)
    assert daemon.cp == before


def test_set_controller_may_tighten_the_limits(daemon):
    g = set_controller(daemon, u_max=80.0, slew=50.0)
    assert (g["u_max"], g["slew"]) == (80.0, 50.0)
    g = set_controller(daemon, u_max=100.0, slew=100.0)     # and back, up to the configured
    assert (g["u_max"], g["slew"]) == (100.0, 100.0)


def test_excite_refuses_a_signal_beyond_the_position_limits(tmp_path):
    # 0-150 V is -2.6 to 41 um on pk4fyc2's curve; the default limits are 0.5-37.5 um
    from piezod.daemon.config import parse_config
    from piezod.daemon.server import Daemon, DaemonConfig
    from piezod.protocol import Code, ProtocolError

    cfg = parse_config("").override(**{"daemon.runtime_dir": str(tmp_path), "daemon.rate": RATE})
    daemon = Daemon(DaemonConfig.from_config(cfg))
    daemon.start_loop()
    try:
        _excite_refused(daemon, Code, ProtocolError)
    finally:
        daemon.stop_loop()


def _excite_refused(daemon, Code, ProtocolError):
    daemon.loop.enable()
    until(lambda: daemon.loop.state == "running", what="running")
    n = len(daemon.registry)
    with pytest.raises(ProtocolError) as e:
        daemon.commands["excite"].handler(daemon, {"signal": "sine", "settle": 0.0}, [])
    assert e.value.code == Code.LIMIT and "limits.x_min" in str(e.value)
    assert len(daemon.registry) == n and daemon.cp.kind == "smcpe-pid"


def test_a_trajectory_handed_over_after_its_start_tick_plays_on_its_own_clock(running):
    # planned to start 200 ticks ago (the owner was late): it plays from the sample of the
    # present tick, as planned, not from its first
    loop = running
    n = 1000
    x = 10e-6 + np.arange(n) * 0.5e-6 / RATE * 1000 / n     # a slow line from the hold
    v = np.full(n, 0.5e-6)
    start = loop.tick - 200
    seq0 = loop.seq
    assert loop.queue(x, v, np.zeros(n), start, 7)
    until(lambda: loop.L.traj_id == 7, what="taken")
    _, index, _, active_start = loop.progress()
    assert active_start == start and index >= 200
    until(lambda: loop.L.traj_done_id == 7, what="done")
    r = rows_from(loop, seq0)
    played = r[r[:, COL["traj"]] == 7]
    assert played[0, COL["x_d"]] >= x[200] - 1e-15      # not x[0]: the missed ticks skipped
    assert len(played) <= n - 200


def test_a_disable_right_after_an_enable_is_not_lost():
    """enable then disable before the loop's next tick: the later one wins (the loop takes a
    tick's requests together, disabling before enabling)."""
    loop = sim_loop()
    loop.start()
    try:
        for _ in range(20):
            loop.enable()
            loop.disable()
            t = loop.tick
            until(lambda: loop.tick > t + 2 and not loop.requests_pending, what="requests taken")
            assert loop.state == "idle"
    finally:
        loop.shutdown()


def _swings(loop, seconds=3.0):
    """Play a 2 Hz sine whose open-loop voltage swings within 5 % of both ends of 0-150 V,
    and say whether the loop is in fault after it (the oscillation guard's rail test)."""
    curve = load_preset("pk4fyc2").plant.curve
    lo, hi = core.curve_eval(curve, 3.0), core.curve_eval(curve, 147.0)
    t = np.arange(int(seconds * RATE)) / RATE
    w = 2 * np.pi * 2.0
    mid, amp = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = mid - amp * np.cos(w * t)
    v, a = amp * w * np.sin(w * t), amp * w * w * np.cos(w * t)
    assert loop.queue(x, v, a, loop.tick + 20, 9)
    until(lambda: loop.progress()[2] == 9 or loop.state == "fault", timeout=seconds + 10,
          what="the sweep's end or a fault")
    return loop.state == "fault"


@pytest.mark.parametrize("kind,e_rms,faults", [("open", 0.0, False), ("smcpe-pid", 0.0, True)])
def test_the_rail_swing_test_spares_open_loop(kind, e_rms, faults):
    """The guard's rail-to-rail test never runs in open loop (excite runs the open kind with
    the loop enabled: a stepped sine swings rail to rail); the same swings in closed loop
    fault it (e_rms 0: every swing counts; with the error limit the test in
    test_oscillation_guard.py shows a tracked swing does not)."""
    loop = sim_loop(env=Envelope(x_min=0.0, x_max=40e-6, v_max=1e-3), gains=default_gains(kind),
                    x0=core.curve_eval(load_preset("pk4fyc2").plant.curve, 3.0), osc_e_rms=e_rms)
    loop.start()
    try:
        loop.enable()
        until(lambda: loop.state == "running", what="running")
        assert _swings(loop) is faults, loop.fault
        if faults:
            assert "oscillat" in loop.fault
    finally:
        loop.shutdown()
