"""Hardware in the loop without the hardware: the daemon with the `apt` backend, a real
subprocess, on the APT emulator's pseudo-terminals (another real subprocess, 115200-baud wire
timing, 1 ms latency timer), commanded over real ZeroMQ sockets."""

import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

from piezod.bench.apt import true_tracking
from piezod.gains import default_gains
from piezod.hw.apt.link_budget import LinkBudget
from piezod.testing.apt import EmulatorProcess, apt_config
from piezod.testing.daemon import start_daemon, stop_daemon
from piezod.client import Client, DaemonError
from piezod.protocol import Code
from helpers import wait_for

RATE = 250.0      # Hz: well below the 699 Hz the links carry, with room for a loaded CI machine


def Emulator(link_dir):
    return EmulatorProcess(link_dir)


# apt.timeout 200 ms (as test_apt_safety.py): a VM stall of the I/O thread past 50 ms is not
# a stale-sensor fault these tests are about.  The controller is the daemon's default on apt:
# the link gains with the predictor over each sample's measured age (issue 17; before it the
# default gains limit-cycled over these links, and a hold after a fault missed by 2.4 um)
EXTRA = 'timeout = "200 ms"\n'


def config(tmp, emu, rate=RATE, kpz=None):
    return apt_config(tmp, emu, rate, kpz=kpz, extra=EXTRA)


def start(cfg, rd):
    return start_daemon(["--config", str(cfg)], rd)


@pytest.fixture
def rig(tmp_path):
    emu = Emulator(tmp_path / "dev")
    proc = start(config(tmp_path, emu), tmp_path / "rt")
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            yield emu, c, proc
    finally:
        stop_daemon(proc)
        emu.close()


ON = 0.5e-6             # m: on target here (a loose tolerance: the loop at 250 Hz, noise)


def hold_at(c, x):
    """Output enabled, moved to x (m) and holding there: on target within ON, not merely the
    setpoint there (the stage may still lag it by a micrometre after a long move)."""
    c.enable()
    c.move_to(x, on_target=True, tolerance=ON, timeout=10.0)


def fault_within(c, timeout, what):
    """The status once the loop is in fault."""
    return wait_for(lambda: (s := c.status())["state"] == "fault" and s, timeout, what)


def clear_and_move(c, x):
    """Clear the fault, enable, move to x (m), and check it gets there."""
    c.call("clear_fault")
    hold_at(c, x)
    assert abs(c.status()["position"] - x) < 1e-6


def test_paper_sine_and_ramp_track_over_the_apt_links(rig, tmp_path):
    emu, c, _ = rig
    tmp = tmp_path
    hello = c.hello()
    assert hello["backend"] == "apt" and hello["rate_hz"] == RATE
    cp = c.call("get_controller")
    link = default_gains("smcpe-pid", link=True)
    assert (cp["lambda1"], cp["lambda2"], cp["predictor"]) == (link.lambda1, link.lambda2, True)
    c.enable()
    # Loose bounds for a loop at 250 Hz on this VM, whose stalls hold up the I/O thread now
    # and then: simulated over the link's delays (0.65 + 0.3 ticks) the sine gives 2.2e-7 m s
    # and 37 nm true (piezod robustness --rate 250 --sensor-delay 0.65 --actuator-delay 0.3).
    # Recorded: each sample against the reference at its own instant; true: the emulated
    # stage's position against the reference at the same instant (the emulator's truth).
    for name in ("sine", "ramp"):
        r = c.run_trajectory(name)
        t0_ns = c.status()["backend"]["loop_clock"]["t0_ns"]
        tt, tx = emu.truth(tmp / f"truth-{name}.csv", float(r.t[-1] - r.t[0]) + 5.0)
        true_iae, true_max = true_tracking(r.t, r.x_d, t0_ns, tt, tx)
        print(f"{name}: recorded IAE {r.iae:.3g} m s, max {r.max_abs * 1e9:.1f} nm; true IAE "
              f"{true_iae:.3g} m s, max {true_max * 1e9:.1f} nm")
        assert r.iae < 3e-6 and r.max_abs < 1e-6, (name, r.iae, r.max_abs)
        assert true_iae < 3e-6 and true_max < 1e-6, (name, true_iae, true_max)
    st = c.status()
    b = st["backend"]
    assert st["state"] == "running" and b["connected"] and b["output_enabled"], (
        st["state"], st["fault"], {k: b.get(k) for k in ("connected", "output_enabled",
                                                         "error", "io_errors", "last_io_error",
                                                         "no_reply", "reconnects")},
        st["timing"]["misses"])
    # a reading a tick and at most a write a tick, counted over the whole run: the last
    # second's rates (sensor_hz, actuator_hz) swing by 3-20 % with this VM's stalls (256.9
    # and 205 Hz seen at 250 Hz in clean-clone CI runs); a write is skipped when it is late
    ticks = st["timing"]["ticks"]
    assert 0.85 * ticks <= b["samples"] <= 1.05 * ticks, (b["samples"], ticks)
    assert 0.5 * ticks <= b["writes"] <= 1.05 * ticks, (b["writes"], ticks)
    assert b["unrequested"] >= 1               # the frame after enabling was routed, not taken as a reply


def test_garbage_and_dropped_replies_are_absorbed(rig):
    emu, c, _ = rig
    hold_at(c, 20e-6)
    before = c.status()["backend"]
    emu.inject("garbage", "ksg", 500)
    emu.inject("drop", "ksg", 0.2)
    wait_for(lambda: c.status()["backend"]["no_reply"] >= before["no_reply"] + 20, 10.0,
             "20 replies dropped")
    emu.inject("drop", "ksg", 0)
    st = c.status()
    assert st["state"] == "running", st["fault"]
    assert st["backend"]["garbage_bytes"] >= before["garbage_bytes"] + 400
    assert st["backend"]["no_reply"] > before["no_reply"]
    assert abs(st["position"] - 20e-6) < 1e-6


def test_a_silent_device_is_a_stale_sensor_fault_and_recovers_after_clear(rig):
    emu, c, _ = rig
    hold_at(c, 25e-6)
    emu.inject("silent", "ksg", 1)
    st = fault_within(c, 2.0, "stale fault")
    assert "stale sensor" in st["fault"]
    # the output goes to the safe voltage on the device still reachable, then is disabled
    wait_for(lambda: c.status()["voltage"] == 0.0, 3.0, "ramp to 0 V")
    wait_for(lambda: not c.status()["backend"]["output_enabled"], 2.0, "output disabled")
    with pytest.raises(DaemonError) as ei:
        c.move_to(20e-6)                   # refused while in fault
    assert ei.value.code == Code.FAULT
    s0 = c.status()["backend"]["samples"]
    emu.inject("silent", "ksg", 0)
    wait_for(lambda: c.status()["backend"]["samples"] > s0 + 50, 4.0, "samples again")
    assert c.status()["state"] == "fault"      # stays until cleared
    clear_and_move(c, 15e-6)


def test_a_stuck_reading_faults(rig):
    emu, c, _ = rig
    hold_at(c, 18e-6)
    emu.inject("stuck", "ksg", 1)
    st = fault_within(c, 5.0, "stuck fault")
    assert "stuck" in st["fault"]
    emu.inject("stuck", "ksg", 0)
    wait_for(lambda: c.status()["backend"]["error"] is None, 3.0, "reading moves again")
    clear_and_move(c, 19e-6)
    assert c.status()["state"] == "running"


def test_unplug_and_replug_recover_without_a_restart(rig):
    emu, c, proc = rig
    hold_at(c, 22e-6)
    emu.inject("unplug", "ksg")
    st = fault_within(c, 2.0, "fault on unplug")
    assert "KSG101" in st["fault"] and not st["backend"]["connected"]
    wait_for(lambda: c.status()["voltage"] == 0.0, 3.0, "ramp to 0 V on the KPZ101")
    emu.inject("replug", "ksg")
    wait_for(lambda: c.status()["backend"]["connected"], 5.0, "reconnected")
    st = c.status()
    assert st["state"] == "fault" and not st["backend"]["output_enabled"]   # not re-enabled
    assert st["backend"]["reconnects"] == 1 and proc.poll() is None
    clear_and_move(c, 12e-6)


def test_a_wrong_serial_number_is_refused_at_start(tmp_path):
    emu = Emulator(tmp_path / "dev")
    try:
        # a stable link named for another serial, pointing at the emulated KPZ101
        wrong = tmp_path / "29000002"
        os.symlink(os.path.realpath(emu.paths["KPZ101"]), wrong)
        cfg = config(tmp_path, emu, kpz=str(wrong))
        r = subprocess.run([sys.executable, "-m", "piezod.cli", "run", "--config", str(cfg)],
                           capture_output=True, text=True, timeout=60, cwd=tempfile.gettempdir())
        assert r.returncode == 2
        assert "serial 29000001, not the configured 29000002" in r.stderr
        # the KSG101's path given as the KPZ101: refused by model
        cfg = config(tmp_path, emu, kpz=emu.paths["KSG101"])
        r = subprocess.run([sys.executable, "-m", "piezod.cli", "run", "--config", str(cfg)],
                           capture_output=True, text=True, timeout=60, cwd=tempfile.gettempdir())
        assert r.returncode == 2 and "not the configured KPZ101" in r.stderr
    finally:
        emu.close()


def test_a_rate_the_links_cannot_carry_is_refused(tmp_path):
    emu = Emulator(tmp_path / "dev")
    try:
        cfg = config(tmp_path, emu, rate=1000.0)
        r = subprocess.run([sys.executable, "-m", "piezod.cli", "check-config", str(cfg)],
                           capture_output=True, text=True, timeout=60, cwd=tempfile.gettempdir())
        assert r.returncode == 1
        assert f"more than the APT links carry: {LinkBudget().max_rate:.0f} Hz" in r.stderr
    finally:
        emu.close()


def test_safe_off_after_a_crash_ramps_the_kpz101_down_and_disables_it(tmp_path):
    emu = Emulator(tmp_path / "dev")
    cfg = config(tmp_path, emu)
    proc = start(cfg, tmp_path / "rt")
    try:
        with Client(runtime_dir=tmp_path / "rt") as c:
            c.enable()
            c.move_to(30e-6, wait=True)
            assert c.status()["voltage"] > 80.0
        proc.kill()                          # a crash: no ramp, the output stays high
        proc.wait(10)
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "piezod.cli", "safe-off", "--config", str(cfg)],
                           capture_output=True, text=True, timeout=60, cwd=tempfile.gettempdir())
        took = time.monotonic() - t0
        assert r.returncode == 0, r.stderr
        assert "output 0.000 V, disabled" in r.stdout
        assert took > 80.0 / 300.0           # ramped at 300 V/s, not dropped at once
    finally:
        stop_daemon(proc)
        emu.close()


def test_zero_sensor_only_while_holding_the_output_off(rig):
    emu, c, _ = rig
    hold_at(c, 10e-6)
    with pytest.raises(DaemonError) as ei:
        c.call("zero_sensor")
    assert ei.value.code == 6                      # BUSY while running
    c.call("disable_output")
    wait_for(lambda: c.status()["voltage"] == 0.0, 3.0, "ramp to 0 V")
    # at rest at 0 V (on the descending branch of the loop: below zero)
    hist = []

    def settled():          # 25 readings 20 ms apart (0.5 s) within 30 nm
        hist.append(c.status()["position"])
        return len(hist) > 25 and max(hist[-25:]) - min(hist[-25:]) < 30e-9
    wait_for(settled, 10.0, "at rest at 0 V")
    # -0.52 um when it ran alone, -0.17 um in a loaded CI run (the rest creeps on): below
    # zero, and far enough from it that the zeroing below shows
    assert hist[-1] < -0.1e-6
    assert c.call("zero_sensor") == {"zeroing": True}
    wait_for(lambda: abs(c.status()["position"]) < 0.05e-6, 3.0, "gauge reads zero here")


def test_corrupted_replies_neither_fault_nor_reach_the_loop_as_gross_jumps(rig):
    emu, c, _ = rig
    hold_at(c, 20e-6)
    # Held in open loop, the stage stays where it is: what the loop reads is then the gauge's
    # true reading plus whatever the sample filter let through, and nothing of the feedback
    # loop's own motion (at 250 Hz over the links it is close to its delay limit, issue 17).
    # The emulator's corruption is seeded: the same replies are corrupted every run.
    c.call("set_controller", {"kind": "open"})
    sub = c.subscribe(timeout=2.0)
    next(sub)
    emu.inject("corrupt", "ksg", 0.05)              # one flipped bit in 5 % of the replies
    x = []
    for b in sub:
        x.extend(b["x"])
        if len(x) >= 3 * RATE:
            break
    emu.inject("corrupt", "ksg", 0)
    st = c.status()
    assert st["state"] == "running", st["fault"]
    # bit errors in the high bits (up to the full 40 um) are held back; what passes is within
    # max_jump (0.5 um) of the line through the last two samples: bits up to 2^8 codes, 0.31 um.
    # Measured against a running median over 9 ticks, which follows the open loop's creep.
    x = np.asarray(x)
    trend = np.median(np.lib.stride_tricks.sliding_window_view(x, 9), axis=1)
    assert np.max(np.abs(x[4:-4] - trend)) < 0.4e-6
    assert st["backend"]["rejected_jumps"] + st["backend"]["garbage_bytes"] > 0


def test_a_third_party_apt_client_works_against_the_emulator(tmp_path):
    """yaq-project's thorlabs-apt-protocol, with pyserial, as it would talk to a KPZ101."""
    apt = pytest.importorskip("thorlabs_apt_protocol")
    import serial

    emu = Emulator(tmp_path / "dev")
    try:
        port = serial.Serial(emu.paths["KPZ101"], 115200, rtscts=True, timeout=0.5)
        port.reset_input_buffer()
        port.write(apt.hw_no_flash_programming(source=1, dest=0x50))
        port.write(apt.hw_req_info(source=1, dest=0x50))
        port.write(apt.pz_set_outputvolts(source=1, dest=0x50, chan_ident=1, voltage=16384))
        port.write(apt.pz_req_outputvolts(source=1, dest=0x50, chan_ident=1))
        got = []
        deadline = time.monotonic() + 5
        for msg in apt.Unpacker(port):
            got.append(msg)
            if len(got) == 2 or time.monotonic() > deadline:
                break
        port.close()
        info, volts = got
        assert info.msg == "hw_get_info" and info.serial_number == 29000001
        assert info.model_number.rstrip(b"\0") == b"KPZ101"
        assert volts.msg == "pz_get_outputvolts" and volts.voltage == 16384
    finally:
        emu.close()


def test_replies_later_than_the_timeout_are_a_stale_fault(rig):
    emu, c, _ = rig
    hold_at(c, 15e-6)
    emu.inject("delay", "ksg", 0.004)               # 4 ms late: samples still come, late
    s0 = c.status()["backend"]["samples"]
    wait_for(lambda: c.status()["backend"]["samples"] > s0 + 100, 5.0, "late samples")
    assert c.status()["state"] == "running"         # late but within apt.timeout: held
    emu.inject("delay", "ksg", 0.5)                 # beyond the 200 ms timeout (EXTRA)
    st = fault_within(c, 3.0, "stale fault")
    assert "stale sensor" in st["fault"]
    emu.inject("delay", "ksg", 0)
    s0 = c.status()["backend"]["samples"]
    # 1.2 s of samples again: the replies the delay held back (0.5 s of them) are through
    wait_for(lambda: c.status()["backend"]["samples"] > s0 + 300, 10.0, "samples again")
    clear_and_move(c, 16e-6)
