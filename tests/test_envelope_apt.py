"""The envelope over the real link, from the actuator's side: random command sequences with
unplugs and replugs of either device, against a daemon (a real subprocess) on the APT
emulator (another) that took over a KPZ101 left enabled at 60 V.  Every voltage the emulated
KPZ101 received is in its own log; no command moved its output more than one tick of the
slew limit (outside closed loop one tick of the ramp rate, which is less), however the
writes were timed; the daemon's telemetry keeps the envelope too (as on the sim)."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from piezod.client import Client
from piezod.testing.apt import EmulatorProcess, apt_config
from piezod.testing.daemon import start_daemon, stop_daemon
from piezod.testing.envelope import ACTIONS, Recorder, play, violations

RATE = 250.0                 # Hz, as the other HIL tests
SLEW = 400.0                 # V/s: limits.slew, tight enough that a step would show
RAMP = 300.0                 # V/s: safety.ramp_rate
V_MAX = 1e-3                 # m/s, the trajectory speed limit (default)
TOL = 0.02                   # V: a KPZ101 code is 4.6 mV at 150 V
# apt.timeout 200 ms, not 50: this VM stalls the I/O thread past 50 ms now and then, and a
# stale-sensor fault in the set-up is not what these tests are about (it lands in [apt])
EXTRA = (f'timeout = "200 ms"\n[safety]\nramp_rate = "{RAMP:g} V/s"\n'
         f'[limits]\nslew = "{SLEW:g} V/s"\n')

@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("apt-envelope")
    emu = EmulatorProcess(tmp / "dev")
    emu.inject("output", "kpz", 60)              # left enabled by another program
    os.environ["PIEZOD_TEST_HOOKS"] = "1"
    try:
        proc = start_daemon(["--config", str(apt_config(tmp, emu, RATE, extra=EXTRA))],
                            tmp / "rt")
    finally:
        del os.environ["PIEZOD_TEST_HOOKS"]
    try:
        with Client(runtime_dir=tmp / "rt", timeout=5.0) as c:
            yield emu, c, tmp
    finally:
        stop_daemon(proc)
        emu.close()


def device_steps(events, rate: float) -> list[str]:
    """Where the KPZ101's output moved more between two commands it received than one tick
    of the slew limit (each write may move it that much, whenever it arrives)."""
    out = []
    for a, b in zip(events, events[1:]):
        if abs(b.out_v - a.out_v) > SLEW / rate + TOL:
            out.append(f"{b.event} at {b.t:.4f} s: {a.out_v:.3f} -> {b.out_v:.3f} V "
                       f"({(b.t - a.t) * 1e3:.2f} ms after the last)")
    return out


def _plug(emu, what, dev):
    def act(c, rng, rate, ids):
        emu.inject(what, dev)
    return act


def test_the_takeover_ramp_is_in_the_log(rig):
    # the module's daemon took over 60 V: its first writes ramp down from there
    emu, c, tmp = rig
    deadline = time.monotonic() + 10.0
    while emu.state()["kpz"]["enabled"]:                    # ramped down, then disabled
        assert time.monotonic() < deadline, "the taken-over output was not ramped down"
        time.sleep(0.05)
    ev = emu.output_log(tmp / "takeover.csv")
    assert ev[0].event == "inject" and ev[0].out_v > 59.9
    off = next(i for i, e in enumerate(ev) if e.event == "disable")    # at the safe voltage
    writes = [e for e in ev[:off] if e.event == "volts"]
    assert writes and writes[0].out_v >= 60.0 - RAMP / RATE - TOL
    assert len(writes) >= 60.0 / (RAMP / RATE) - 1                      # a ramp, not a step
    assert not device_steps(ev[:off + 1], RATE)


@settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck),
          derandomize=True, database=None, phases=(Phase.generate,))  # no shrinking:
# each example is seconds of a real daemon; a failure reports its actions as they were
@given(actions=st.lists(st.sampled_from(sorted([*ACTIONS, "unplug_kpz", "replug_kpz",
                                                "unplug_ksg", "replug_ksg"])),
                        min_size=6, max_size=12),
       seed=st.integers(0, 2**32 - 1))
def test_random_sequences_with_replugs_never_step_the_kpz101(rig, actions, seed):
    emu, c, tmp = rig
    plugs = {f"{w}_{d}": _plug(emu, w, d) for w in ("unplug", "replug") for d in ("kpz", "ksg")}
    rec = Recorder(c)
    t0 = time.monotonic()
    try:
        play(c, ["clear", "enable", *actions, "replug_kpz", "replug_ksg"],
             np.random.default_rng(seed), RATE, extra=plugs)
        deadline = time.monotonic() + 10.0
        while not c.status()["backend"]["connected"]:       # both back before the next
            assert time.monotonic() < deadline, "the devices did not come back"
            time.sleep(0.05)
    finally:
        blocks = rec.stop()
    ev = emu.output_log(tmp / "output.csv")
    bad = device_steps([e for e in ev if e.t < t0][-1:] + [e for e in ev if e.t >= t0], RATE)
    assert not bad, f"{actions}: " + "; ".join(bad[:5])
    bad = violations(blocks, RATE, V_MAX, SLEW, 0.0, 150.0, readback=True)
    assert not bad, f"{actions}: " + "; ".join(bad[:5])
