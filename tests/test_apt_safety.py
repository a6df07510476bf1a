"""The apt backend never steps the output and its I/O never dies (issue 16, items 4, 5, 6, 8).

Hardware in the loop without the hardware, as tests/test_apt_hil.py: the daemon (a real
subprocess) on the APT emulator's pseudo-terminals (another), commanded over ZeroMQ.  What
reached the KPZ101 is read from the emulator's own log of every PZ_SET_OUTPUTVOLTS and
enable it received, with its time (`log FILE`), so each step is measured where the
actuator would feel it.  The I/O thread's own failure paths are driven in-process (the
backend on the in-process emulator, a stand-in for the loop), where an exception can be put
exactly where it is wanted.

Every wait polls with a deadline; the bounds are loose for this noisy 2-core VM, but each
fails on the code before the change (the figures are in the tests' comments).
"""

import threading
import time

import pytest

from piezod.client import Client, DaemonError, DaemonTimeout, NotOnTarget
from piezod.core.mailbox import now_ns
from piezod.core.rtloop import State
from piezod.hw.apt.backend import AptBackend
from piezod.hw.apt.devices import AptDeviceError
from piezod.hw.apt.emulator import Emulator as InProcessEmulator
from piezod.protocol import Code
from piezod.testing.apt import EmulatorProcess, apt_config
from piezod.testing.daemon import start_daemon, stop_daemon
from helpers import wait_for

pytestmark = pytest.mark.hil

RATE = 250.0                 # Hz, as test_apt_hil.py
RAMP = 300.0                 # V/s: safety.ramp_rate, set in the configuration below
SLEW = 1e4                   # V/s: limits.slew (the default), set below
STEP = RAMP / RATE           # V: the most the output may move a write outside closed loop
TOL = 0.02                   # V: a code is 4.6 mV at 150 V; the ramp's own rounding
# apt.timeout 200 ms, not 50: this VM stalls the I/O thread past 50 ms now and then, and a
# stale-sensor fault in the set-up is not what these tests are about (it lands in [apt])
EXTRA = (f'timeout = "200 ms"\n[safety]\nramp_rate = "{RAMP:g} V/s"\n'
         f'[limits]\nslew = "{SLEW:g} V/s"\n')


# ---------------------------------------------------------------- fixtures (as test_apt_hil.py)

def start(tmp, emu):
    cfg = apt_config(tmp, emu, RATE, extra=EXTRA)
    return start_daemon(["--config", str(cfg)], tmp / "rt")


@pytest.fixture
def emu(tmp_path):
    e = EmulatorProcess(tmp_path / "dev")
    try:
        yield e
    finally:
        e.close()


@pytest.fixture
def rig(tmp_path, emu):
    proc = start(tmp_path, emu)
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            yield emu, c, proc
    finally:
        stop_daemon(proc)


def set_controller(c, params):
    """set_controller, again while the daemon is still applying the previous change (BUSY)."""
    def once():
        try:
            c.call("set_controller", params)
            return True
        except DaemonError as exc:
            if exc.code != Code.BUSY:
                raise
            return False
    wait_for(once, 3.0, f"set_controller {params}")


ON = 0.5e-6             # m: on target here (a loose tolerance: the loop at 250 Hz, noise)


def hold_steady(c, x):
    """Output enabled, at x (m), then held in open loop: the voltage stays where it is, so
    every change after this is the backend's or the fault ramp's.  The setting up is tried
    again once after a stale-sensor fault: this VM can stall the I/O thread for longer than
    apt.timeout (50 ms), which is not what these tests are about."""
    for attempt in range(2):
        set_controller(c, {"kind": "smcpe-pid", "lambda1": 300.0})  # holds (test_apt_hil)
        c.enable()
        try:
            c.move_to(x, on_target=True, tolerance=ON, timeout=10.0)
        except (NotOnTarget, DaemonTimeout):      # a fault cut the move: looked at below
            if attempt or c.status()["state"] != "fault":
                raise
        set_controller(c, {"kind": "open"})
        st = c.status()
        if st["state"] == "running" or attempt or "stale sensor" not in (st["fault"] or ""):
            break
        c.call("clear_fault")
    assert st["state"] == "running", st["fault"]
    return st["voltage"]


def recovers_to(c, x):
    """After the fault: cleared, closed loop again (the gains that hold on apt), moved to x
    (m) and there."""
    c.call("clear_fault")
    set_controller(c, {"kind": "smcpe-pid", "lambda1": 300.0})
    c.enable()
    c.move_to(x, on_target=True, tolerance=ON, timeout=10.0)
    st = c.status()
    assert st["state"] == "running" and abs(st["position"] - x) < 1e-6, st["fault"]


def fault_within(c, timeout, what):
    return wait_for(lambda: (s := c.status())["state"] == "fault" and s, timeout, what)


def disabled_within(emu, timeout, what):
    wait_for(lambda: not emu.state()["kpz"]["enabled"], timeout, what)


def output_since(emu, tmp, t0):
    """The output events from the one in force at t0 (s, monotonic) on."""
    ev = emu.output_log(tmp / "output.csv")
    before = [e for e in ev if e.t < t0]
    return before[-1:] + [e for e in ev if e.t >= t0]


def largest_step(events):
    """(V, the two events) of the largest change of the output between two events."""
    pairs = list(zip(events, events[1:]))
    if not pairs:
        return 0.0, None
    a, b = max(pairs, key=lambda p: abs(p[1].out_v - p[0].out_v))
    return abs(b.out_v - a.out_v), (a, b)


def largest_write_gap(events, t0, t1):
    """s: the longest time between two PZ_SET_OUTPUTVOLTS the KPZ101 received in [t0, t1]."""
    t = [e.t for e in events if e.event == "volts" and t0 <= e.t <= t1]
    assert len(t) > 2, "no writes in the window"
    return max(b - a for a, b in zip(t, t[1:]))


# ---------------------------------------------------------------- (a) takeover

def test_an_output_left_enabled_is_taken_over_and_ramped_down_at_the_ramp_rate(tmp_path, emu):
    # Before: Kpz101.configure() disabled it first, 60 V -> 0 V in one step.
    emu.inject("output", "kpz", 60)                 # as another program left it
    t0 = time.monotonic()
    proc = start(tmp_path, emu)
    try:
        disabled_within(emu, 10.0, "ramped down and disabled")
        ev = output_since(emu, tmp_path, t0)
        assert ev[0].event == "inject" and ev[0].out_v > 59.9
        step, where = largest_step(ev)
        assert step <= STEP + TOL, where
        writes = [e for e in ev if e.event == "volts" and e.enabled]
        assert writes[0].out_v >= 60.0 - STEP - TOL           # from where it was
        assert len(writes) >= 60.0 / STEP - 1                 # a write a step all the way down
        off = next(e for e in ev if e.event == "disable")
        assert off.set_v <= TOL                               # disabled at the safe voltage (0 V)
        assert off.t - writes[0].t >= 0.9 * (60.0 - STEP) / RAMP   # no faster than the ramp rate
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            st = c.status()
            # idle; or a stale-sensor fault, when this VM stalled the daemon's start (the
            # loop ticks before the I/O thread runs) for longer than apt.timeout
            assert st["state"] == "idle" or "stale sensor" in st["fault"], st["fault"]
            assert not st["backend"]["output_enabled"]
    finally:
        stop_daemon(proc)


def test_an_enabled_output_with_an_external_input_is_refused_untouched(tmp_path):
    """Switching the input source to software only would drop the external input's share of
    the output, which the device does not report: refused, and nothing is written."""
    emu = InProcessEmulator(link_dir=tmp_path / "dev")
    emu.start()
    try:
        emu.inject("output", "kpz", 40)
        emu.kpz.input_src = 1                                 # EXT IN + software
        b = AptBackend(emu.kpz.port.path, emu.ksg.port.path, RATE)
        with pytest.raises(AptDeviceError, match="input source EXT IN.*not taken over"):
            b.configure()
        st = emu.state()["kpz"]
        assert st["enabled"] and abs(st["volts"] - 40.0) < 0.01 and st["input_src"] == 1
        assert [e[1] for e in emu.output_log()] == ["inject"]
    finally:
        emu.stop()


# ---------------------------------------------------------------- (b), (c) reconnects

def reconnected(emu, c, timeout: float = 20.0) -> None:
    """Wait until the backend says both links are connected (a loose bound: attempts every
    0.5 s, each within the link's timeouts, slower on a loaded machine); on a timeout, say
    what the backend and the emulator report."""
    try:
        wait_for(lambda: c.status()["backend"]["connected"], timeout, "reconnected")
    except AssertionError as exc:
        b = c.status()["backend"]
        keys = ("connected", "reconnects", "io_thread", "connect_thread", "io_errors",
                "last_io_error", "error", "notes")
        raise AssertionError(f"{exc}: backend {({k: b.get(k) for k in keys})}, emulator "
                             f"{emu.state()}") from None


def test_a_kpz101_replugged_mid_run_is_read_back_and_ramped_down_without_a_step(rig, tmp_path):
    # Before: the reopened KPZ101 was sent 0 V at once, 60-90 V -> 0 V in one step.
    emu, c, _ = rig
    u = hold_steady(c, 20e-6)
    assert u > 20.0
    t0 = time.monotonic()
    emu.inject("unplug", "kpz")
    st = fault_within(c, 3.0, "fault on unplug")
    assert "KPZ101" in st["fault"]
    wait_for(lambda: c.status()["voltage"] < 1.0, 3.0, "the loop's own ramp, nothing written")
    assert emu.state()["kpz"]["enabled"]                     # the device holds its voltage
    t_replug = time.monotonic()
    emu.inject("replug", "kpz")
    reconnected(emu, c)
    disabled_within(emu, 5.0, "ramped down from the voltage read back, then disabled")
    ev = output_since(emu, tmp_path, t0)
    step, where = largest_step(ev)
    assert step <= STEP + TOL, where
    back = [e for e in ev if e.event == "volts" and e.t > t_replug]
    assert back[0].out_v >= u - 1.0 - STEP - TOL             # the ramp began where it was
    st = c.status()
    assert st["state"] == "fault" and st["backend"]["reconnects"] == 1
    assert st["backend"]["io_thread"] == "running"


def test_a_ksg101_reconnect_never_holds_up_the_kpz101_writes(rig, tmp_path):
    # Before: the I/O thread opened the KSG101 itself, 73 ms without a KPZ101 write (three
    # runs: 73.1-73.5 ms), and then wrote the loop's voltage of then: 2.4-5.0 V in a write.
    emu, c, _ = rig
    hold_steady(c, 22e-6)
    t0 = time.monotonic()
    emu.inject("unplug", "ksg")
    fault_within(c, 3.0, "fault on unplug")
    emu.inject("replug", "ksg")
    reconnected(emu, c)
    t1 = time.monotonic() + 0.2
    wait_for(lambda: time.monotonic() > t1, 1.0, "writes after the reconnect")
    ev = output_since(emu, tmp_path, t0)
    gap = largest_write_gap(ev, t0, t1)
    assert gap < 0.05, f"{gap * 1e3:.1f} ms without a KPZ101 write"
    print(f"KSG101 reconnect: longest gap between KPZ101 writes {gap * 1e3:.1f} ms")
    step, where = largest_step(ev)
    assert step <= STEP + TOL, where
    st = c.status()
    assert st["backend"]["reconnects"] == 1 and not st["backend"]["output_enabled"]
    recovers_to(c, 12e-6)


# ---------------------------------------------------------------- (d) exceptions

def test_a_termios_error_while_reopening_does_not_stop_the_reconnects(rig):
    # The cable goes again between the reopen's two purges: its second tcflush raises
    # termios.error (not an OSError).  Before, that killed the I/O thread, which did the
    # reopening: never reconnected, the daemon deaf for good.
    emu, c, _ = rig
    hold_steady(c, 18e-6)
    emu.inject("unplug", "ksg")
    fault_within(c, 3.0, "fault on unplug")
    emu.inject("flap", "ksg", 1)                 # pulled again as the host opens it
    emu.inject("replug", "ksg")
    wait_for(lambda: (s := emu.state()["ksg"])["unplugs"] == 2 and not s["plugged"], 5.0,
             "pulled during the reopen")
    emu.inject("replug", "ksg")
    reconnected(emu, c)
    b = c.status()["backend"]
    # the reopen's termios.error, counted (the emulator pulls the cable within the host's
    # 50 ms wait between the purges)
    assert b.get("io_errors", 0) >= 1 and "error" in b["last_io_error"], b
    assert b["io_thread"] == "running" and b["reconnects"] == 1
    recovers_to(c, 15e-6)


class _Loop:
    """What the I/O thread reads of the loop (piezod.core.rtloop.RtLoop): its clock and
    state.  The voltages are the test's: mailbox writes."""

    def __init__(self, rate):
        self.period_ns = int(1e9 / rate)
        self.t0_ns = now_ns()
        self.state_code = State.IDLE


@pytest.fixture
def backend(tmp_path):
    """The backend on the in-process emulator, its I/O thread running beside a stand-in
    loop; the KPZ101 found enabled at 30 V."""
    emu = InProcessEmulator(link_dir=tmp_path / "dev")
    emu.start()
    emu.inject("output", "kpz", 30)
    b = AptBackend(emu.kpz.port.path, emu.ksg.port.path, RATE, ramp_rate=RAMP, slew=SLEW)
    b.configure()
    b.activate(_Loop(RATE))
    try:
        yield b, emu
    finally:
        b.deactivate()
        b.close()
        emu.stop()


def _read_error(b):
    from piezod._core import ffi, lib
    return lib.pz_mailbox_read(b.mailbox.c_ctx, ffi.new("double *"))


def test_any_exception_in_the_io_thread_is_counted_and_the_link_reopened(backend):
    b, emu = backend
    wait_for(lambda: b.counts["samples"] > 20, 3.0, "samples")
    ksg = b.ksg
    real = ksg.link.read_frames
    calls = []

    def read_frames():
        if not calls:
            calls.append(1)
            import termios
            raise termios.error(5, "Input/output error")
        return real()
    ksg.link.read_frames = read_frames
    wait_for(lambda: b.counts["io_errors"] == 1, 3.0, "the error counted")
    assert "KSG101: error" in b.last_io_error
    assert b.status()["error"] is not None and _read_error(b) != 0     # the loop faults
    wait_for(lambda: b.counts["reconnects"] == 1 and b.ksg is not None, 5.0, "reopened")
    assert b.ksg is not ksg and b.status()["error"] is None and _read_error(b) in (0, 2)
    assert b.io_thread == "running" and b._thread.is_alive()
    n = b.counts["samples"]
    wait_for(lambda: b.counts["samples"] > n + 20, 3.0, "samples again")
    # a ValueError in the KPZ101's work: the same
    kpz = b.kpz
    kpz.set_volts_bytes = lambda u: (_ for _ in ()).throw(ValueError("garbled"))
    from piezod._core import lib
    lib.pz_mailbox_write(b.mailbox.c_ctx, 29.0)                       # a new voltage to write
    wait_for(lambda: b.counts["io_errors"] == 2 and b.kpz is not kpz and b.kpz is not None,
             5.0, "the KPZ101 reopened")
    assert "KPZ101: ValueError: garbled" in b.last_io_error and b._thread.is_alive()
    assert b.output.on and abs(b.output.volts - emu.kpz.volts) < 0.01   # as read back


class _Bug(BaseException):
    """Gets past every `except Exception`: the I/O thread dies of it."""


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_io_thread_faults_for_good_and_ramps_the_output_down(backend):
    b, emu = backend
    wait_for(lambda: b.counts["writes"] >= 1, 3.0, "a write")
    u0 = emu.kpz.volts
    assert u0 > 25.0 and emu.kpz.enabled
    t0 = time.monotonic()
    died = threading.Event()
    real = b._housekeeping

    def housekeeping(now):
        died.set()
        raise _Bug("a bug")
    b._housekeeping = housekeeping
    wait_for(lambda: not b._thread.is_alive(), 5.0, "the thread ends")
    assert b.io_thread == "dead: _Bug: a bug"
    assert b.fault_reason().startswith("the apt I/O thread died (_Bug: a bug)")
    assert _read_error(b) != 0                                         # the loop faults
    assert not emu.kpz.enabled and emu.kpz.volts == 0.0
    ev = [e for e in emu.output_log() if e[0] >= t0 - 1.0]
    outs = [e[4] for e in ev]
    assert max(abs(y - x) for x, y in zip(outs, outs[1:])) <= STEP + TOL
    ramp = [e for e in ev if e[1] == "volts" and e[0] >= t0]
    assert ramp[-1][2] <= TOL and ramp[-1][0] - ramp[0][0] >= 0.9 * (u0 - 2 * STEP) / RAMP
    b._housekeeping = real
    b._clear()                                                          # nothing clears it
    assert _read_error(b) != 0 and b.status()["io_thread"].startswith("dead")


def test_stopping_short_of_the_safe_voltage_is_ramped_down_not_dropped(backend):
    # Before: deactivate() wrote the loop's last voltage and disabled the output, so a loop
    # stopped short of the safe voltage (here: one that never ramped the 30 V it was found
    # at) stepped the KPZ101 to 0 V in one write.
    b, emu = backend
    wait_for(lambda: b.counts["writes"] >= 1, 3.0, "a write")
    u0 = emu.kpz.volts
    assert u0 > 25.0 and emu.kpz.enabled
    t0 = time.monotonic()
    b.deactivate()
    wait_for(lambda: not emu.kpz.enabled and emu.kpz.volts == 0.0, 3.0, "disabled at 0 V")
    outs = [e[4] for e in emu.output_log() if e[0] >= t0 - 1.0]
    assert max(abs(y - x) for x, y in zip(outs, outs[1:])) <= STEP + TOL
    assert len(outs) >= (u0 - STEP) / STEP                   # a ramp, a step a write


# ---------------------------------------------------------------- (e) corruption

def test_sustained_corruption_faults_and_the_output_ramps_down(rig, tmp_path):
    # Before: one bit flipped in 20 % of the replies swung the output with no fault at all.
    emu, c, _ = rig
    set_controller(c, {"lambda1": 300.0})
    c.enable()
    c.move_to(20e-6, wait=True)
    t0 = time.monotonic()
    emu.inject("corrupt", "ksg", 0.2)
    st = fault_within(c, 5.0, "an implausible-readings fault")
    t_fault = time.monotonic() - t0
    assert "the KSG101 readings are implausible" in st["fault"], st["fault"]
    assert " rejected in the last 1 s" in st["fault"]
    t_seen = time.monotonic()
    disabled_within(emu, 5.0, "ramped down and disabled")
    emu.inject("corrupt", "ksg", 0)
    ev = output_since(emu, tmp_path, t0)
    # closed loop until the fault: within the slew limit over each write's interval
    for a, b in zip(ev, ev[1:]):
        assert abs(b.out_v - a.out_v) <= SLEW * max(b.t - a.t, 1 / RATE) + TOL, (a, b)
    # from the fault on: the ramp, a step a write
    step, where = largest_step([e for e in ev if e.t >= t_seen])
    assert step <= STEP + TOL, where
    print(f"20 % corruption: fault after {t_fault:.2f} s: {st['fault']}")


# ---------------------------------------------------------------- one daemon per cube

def test_a_second_daemon_on_the_same_cubes_is_refused(rig, tmp_path):
    # Before: another runtime directory, the same devices: it started, and both wrote the
    # KPZ101 (interleaved writes 3.2 V apart).  The ports are now opened exclusively.
    import subprocess
    import sys
    import tempfile

    emu, c, _ = rig
    other = tmp_path / "other"
    other.mkdir()
    cfg = apt_config(other, emu, RATE, extra=EXTRA)
    r = subprocess.run([sys.executable, "-m", "piezod.cli", "run", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=30, cwd=tempfile.gettempdir())
    assert r.returncode == 2, r.stderr
    assert "in use by another program" in r.stderr and "Traceback" not in r.stderr
    assert c.status()["backend"]["connected"]            # the first one is untouched


# ---------------------------------------------------------------- a safe voltage above 0 V

def test_a_safe_voltage_above_0_v_is_held_enabled_never_dropped_to_0_v(tmp_path, emu):
    # Before: the output was disabled once the loop had ramped it to the safe voltage, and a
    # disabled KPZ101 outputs 0 V: with safety.safe_voltage 20 V that was a 20 V step at
    # every disable and at shutdown.  A safe voltage above 0 V is now held, enabled.
    cfg = apt_config(tmp_path, emu, RATE, extra=EXTRA.replace(
        "[safety]\n", '[safety]\nsafe_voltage = "20 V"\n'))
    proc = start_daemon(["--config", str(cfg)], tmp_path / "rt")
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            t0 = time.monotonic()
            c.enable()
            c.move_to(25e-6, wait=True)
            t_disable = time.monotonic()
            c.disable()
            wait_for(lambda: abs(c.status()["voltage"] - 20.0) < TOL, 10.0, "at the safe voltage")
            b = c.status()["backend"]
            assert b["output_enabled"]
    finally:
        stop_daemon(proc)
    st = emu.state()["kpz"]
    assert st["enabled"] and abs(st["volts"] - 20.0) < TOL, st    # the daemon left it there
    ev = [e for e in emu.output_log(tmp_path / "out.csv") if e.t >= t0]
    # from the disable on (out of closed loop, where the law may take the output to its 0 V
    # rail within the slew limit), no event takes the output from above a ramp step to 0 V,
    # and none moves it more than a ramp step
    after = [e.out_v for e in ev if e.t >= t_disable]
    assert after and abs(after[-1] - 20.0) < TOL
    drops = [(a, b) for a, b in zip(after, after[1:]) if b == 0.0 and a > STEP + TOL]
    assert not drops, drops
    assert max(abs(b - a) for a, b in zip(after, after[1:])) <= STEP + TOL
    assert not [e for e in ev if e.event == "disable"]


@pytest.fixture
def kpz(emu):
    """The emulated KPZ101 over its real APT link, for HvOutput alone (no daemon)."""
    from piezod.hw.apt.connect import make_link
    from piezod.hw.apt.devices import Kpz101

    k = Kpz101(make_link(emu.paths["KPZ101"], "KPZ101", 0.05).open(), 150.0)
    try:
        yield k
    finally:
        k.link.close()


def test_enabling_moves_the_output_at_most_a_tick_of_the_slew_from_where_it_is(tmp_path, emu,
                                                                               kpz):
    """The loop ramps its own voltage while the KPZ101's output is disabled (at 0 V, whatever
    voltage is set), and may be several ramps ahead of it when the I/O thread was late:
    enabling writes from the device's 0 V, at most one tick of the slew limit (V), and each
    write after moves on at most that much (the real KPZ101 protocol, on the emulator)."""
    from piezod.hw.apt.output import HvOutput

    posted: list[tuple[float, bool]] = []
    out = HvOutput(150.0, 0.0, lambda u, held: posted.append((u, held)), ramp_step=1.2,
                   slew_step=4.0)
    kpz.link.send(kpz.set_volts_bytes(9.0))     # set, disabled: the output is at 0 V
    out.found(kpz.configure())
    # posted held: the loop's own voltage stays at the disabled output's 0 V
    assert not out.on and posted == [(0.0, True)]
    out.drive(kpz, 1.2, new=True, running=False, faulted=False)
    assert posted[-1] == (0.0, True) and not kpz.status().has("enabled")
    # the loop closes with its own voltage at 9 V (as it could before the postings held)
    assert out.drive(kpz, 9.0, new=True, running=True, faulted=False)
    st = kpz.status()
    assert st.has("enabled") and abs(kpz.read_volts() - 4.0) < 0.01, kpz.read_volts()
    assert posted[-1][0] == pytest.approx(4.0, abs=0.01) and posted[-1][1] is False
    out.drive(kpz, 9.0, new=True, running=True, faulted=False)
    assert abs(kpz.read_volts() - 8.0) < 0.01
    out.drive(kpz, 9.0, new=True, running=True, faulted=False)
    assert abs(kpz.read_volts() - 9.0) < 0.01
    log = [e for e in emu.output_log(tmp_path / "emu-out.csv")]
    outs = [e.out_v for e in log]
    assert max(abs(b - a) for a, b in zip(outs, outs[1:])) <= 4.0 + 0.01, outs


def _idle_at_20_v(tmp_path, emu):
    """A daemon with a safe voltage of 20 V on the emulator, its KPZ101 output disabled."""
    cfg = apt_config(tmp_path, emu, RATE, extra=EXTRA.replace(
        "[safety]\n", '[safety]\nsafe_voltage = "20 V"\n'))
    return start_daemon(["--config", str(cfg)], tmp_path / "rt")


def _idle_ticks(c, seconds):
    """`seconds` of the idle loop's ticks (its ramp toward 20 V, where nothing held it), and
    the loop's voltage the disabled output's 0 V, held."""
    t_idle = c.status()["timing"]["ticks"]
    wait_for(lambda: c.status()["timing"]["ticks"] >= t_idle + seconds * RATE, 10.0,
             f"{seconds:g} s of idle ticks")
    assert c.status()["voltage"] == 0.0


def test_enabling_a_disabled_output_closes_the_loop_at_its_0_v_without_a_bump(tmp_path, emu):
    """A disabled KPZ101 is at 0 V whatever voltage is set, while the idle loop ramps toward
    the safe voltage (20 V here): the backend's postings hold it at 0 V, so the loop that
    closes starts there and holds the stage where it is, with no excursion of the output
    (before: it enabled at the loop's own ramp, 1.2 V or, under load, several ramp steps, and
    the law then took the output back down: a bump of up to 3.6 V at enable)."""
    proc = _idle_at_20_v(tmp_path, emu)
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            _idle_ticks(c, 0.3)
            t_enable = time.monotonic()
            c.enable()
            wait_for(lambda: c.status()["state"] == "running", 5.0, "running")
            t_run = c.status()["timing"]["ticks"]
            wait_for(lambda: c.status()["timing"]["ticks"] >= t_run + 0.5 * RATE, 10.0,
                     "0.5 s of closed loop at the hold")
            t_end = time.monotonic()
    finally:
        stop_daemon(proc)          # (the shutdown then ramps the enabled output to 20 V)
    ev = [e for e in emu.output_log(tmp_path / "out.csv") if t_enable <= e.t <= t_end]
    on = [e for e in ev if e.enabled]
    assert on and on[0].event == "enable"
    # enabled at 0 V, and the hold keeps it within a ramp step of it (the law at its 0 V
    # rail, the sensor's noise and quantum), where before it rose to the loop's own ramp
    assert on[0].out_v < TOL, on[0]
    assert max(e.out_v for e in on) < STEP, max(e.out_v for e in on)


def test_a_shutdown_with_the_output_never_enabled_ends_at_once_leaving_it_at_0_v(tmp_path, emu):
    """A safe voltage above 0 V and an output the daemon found disabled and never enabled: a
    disabled KPZ101 is at 0 V whatever is set, so there is nothing to ramp, and enabling it
    to ramp it up would step it.  The shutdown ends at once with exit 0, the output left
    disabled at 0 V (before: the loop ramped a voltage the device never took until the
    shutdown's deadline, 3.6 s, and the daemon exited 1)."""
    proc = _idle_at_20_v(tmp_path, emu)
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            _idle_ticks(c, 0.2)
            t0 = time.monotonic()
            c.call("shutdown")
        assert proc.wait(timeout=10) == 0
        took = time.monotonic() - t0
    finally:
        stop_daemon(proc)
    assert took < 2.0, took
    st = emu.state()["kpz"]
    assert not st["enabled"] and st["volts"] == 0.0, st
    ev = emu.output_log(tmp_path / "out.csv")
    assert not [e for e in ev if e.enabled], [e for e in ev if e.enabled][:3]


def test_enabling_posts_the_voltage_unheld_before_the_enable_goes_out(tmp_path, emu, kpz):
    """The posting that ends the hold at 0 V comes before the KPZ101 is enabled, never after:
    a loop that stops between the two (the I/O thread late) then ramps from that voltage to
    the safe voltage, and never takes the disabled 0 V as where its shutdown ends."""
    from piezod.hw.apt.output import HvOutput

    seen: list[tuple[float, bool, bool]] = []       # (V, held, the device enabled then)
    out = HvOutput(150.0, 20.0, lambda u, held: seen.append(
        (u, held, emu.state()["kpz"]["enabled"])), ramp_step=1.2, slew_step=4.0)
    out.found(kpz.configure())
    out.drive(kpz, 0.5, new=True, running=True, faulted=False)
    assert seen[0] == (0.0, True, False)
    assert seen[1] == (pytest.approx(0.5), False, False)     # unheld, and not yet enabled


def test_a_ramp_without_the_loop_reaches_a_safe_voltage_above_0_v_from_below(tmp_path, emu,
                                                                              kpz):
    """An output enabled short of a safe voltage above 0 V when the loop has stopped (it
    enabled it just before its shutdown ended): ramped up to it at the ramp rate and left
    enabled there, not left enabled below it."""
    from piezod.hw.apt.output import HvOutput

    out = HvOutput(150.0, 20.0, lambda u, held: None, ramp_step=1.2, slew_step=40.0)
    out.found(kpz.configure())
    out.drive(kpz, 0.7, new=True, running=True, faulted=False)
    t0 = time.monotonic()
    out.ramp_down(kpz, RAMP, 1 / RATE, sleep=lambda s: None)
    assert abs(kpz.read_volts() - 20.0) < TOL and kpz.status().has("enabled")
    outs = [e.out_v for e in emu.output_log(tmp_path / "emu-out.csv") if e.t >= t0]
    assert outs and abs(outs[-1] - 20.0) < TOL
    assert max(abs(b - a) for a, b in zip(outs, outs[1:])) <= STEP + TOL
