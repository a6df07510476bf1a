"""A loop closed over a delay, on the simulated plant with the link's delays ([sim]
sensor_delay, actuator_delay), in a real daemon: the predictor holds it, the oscillation guard
faults it when it cannot hold, and the robustness figures of the link gains (simulated)."""

import time

import numpy as np
import pytest

from piezod.client import Client, DaemonError
from piezod.gains import default_gains
from piezod.offline.robustness import robustness
from piezod.params import load_preset
from piezod.protocol import Code
from piezod.testing.daemon import start_daemon, stop_daemon
from helpers import wait_for

pytestmark = pytest.mark.e2e

RATE = 390.0      # Hz: the APT links' rate, with their delays (issue 17)
LINK = '[sim]\nsensor_delay = "4.6 ms"\nactuator_delay = "1 ms"\n'


def run(tmp, extra):
    cfg = tmp / "piezod.toml"
    cfg.write_text(f'[daemon]\nrate = "{RATE:g} Hz"\nruntime_dir = "{tmp / "rt"}"\n{LINK}{extra}')
    return start_daemon(["--config", str(cfg)], tmp / "rt")


def test_the_predictor_tracks_the_paper_references_over_the_delay_without_a_guard_trip(tmp_path):
    proc = run(tmp_path, "")
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            cp = c.call("get_controller")
            # the simulated link's delays are told to the controller (s)
            assert cp["sensor_delay"] == pytest.approx(4.6e-3) and cp["predictor"] is True
            assert cp["actuator_delay"] == pytest.approx(1e-3)
            c.enable()
            for name, iae, worst in (("sine", 3e-7, 60e-9), ("ramp", 3e-7, 60e-9)):
                r = c.run_trajectory(name)
                print(f"{name}: IAE {r.iae:.3g} m s, max |e| {r.max_abs * 1e9:.1f} nm")
                assert r.state == "done", (name, r.state)
                # the recorded error: each sample against the setpoint at its own instant
                assert r.iae < iae and r.max_abs < worst, (name, r.iae, r.max_abs)
            st = c.status()
            assert st["state"] == "running" and st["fault"] is None
            d = c.call("snapshot", {"seconds": 1.0})
            ages = np.frombuffer(d["data"], "<f8").reshape(-1, len(d["fields"]))[:, d["fields"].index("age")]
            assert np.all(ages == pytest.approx(4.6e-3))     # the configured sensor delay, s
    finally:
        stop_daemon(proc)


def test_the_guard_faults_a_loop_that_limit_cycles_and_ramps_it_to_safe(tmp_path):
    # the same delay without the predictor is past the default gains' limit
    proc = run(tmp_path, "[controller]\npredictor = false\n")
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            c.enable()
            t0 = time.monotonic()
            try:
                c.move_to(20e-6, wait=False)     # refused if the guard tripped at hold
            except DaemonError as e:
                assert e.code == Code.FAULT
            st = wait_for(lambda: (s := c.status())["state"] == "fault" and s, 10.0, "fault")
            tripped = time.monotonic() - t0
            assert "oscillat" in st["fault"]
            assert tripped < 10.0, tripped          # measured ~1 s from the enable
            wait_for(lambda: c.status()["voltage"] == 0.0, 5.0, "ramp to the safe voltage")
            with pytest.raises(DaemonError) as ei:
                c.move_to(10e-6)
            assert ei.value.code == Code.FAULT
    finally:
        stop_daemon(proc)


@pytest.mark.parametrize("rate,sensor,actuator", [(558.0, 1.47, 0.68), (663.0, 1.60, 0.77)])
def test_the_link_gains_hold_on_the_perturbed_plants_and_the_default_ones_do_not(rate, sensor,
                                                                                  actuator):
    # the emulated links' delays (ticks) as piezod bench apt measured them at these rates
    pre = load_preset("pk4fyc2")
    link = robustness(pre, default_gains("smcpe-pid", link=True), rate, sensor, actuator)
    for row in link["rows"]:
        assert row["stable"] and row["guard_trip"] is None and row["true_iae"] <= 5e-7, row
    assert link["rows"][0]["true_iae"] < 1e-7       # nominal: 2.6e-8, 4.3e-8 m s measured
    assert link["delay_margin"] is not None and link["delay_margin"] >= 3.0   # 4.1, 5.0
    assert link["gain_margin"] is not None and link["gain_margin"] >= 1.8     # 2.15
    dflt = robustness(pre, default_gains("smcpe-pid"), rate, sensor, actuator)
    assert not next(r for r in dflt["rows"] if r["plant"] == "k x 2")["stable"]
