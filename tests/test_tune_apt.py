"""piezod tune --daemon against the apt backend (issue 21 part 3): a daemon subprocess on the
APT emulator's pseudo-terminals (another subprocess), and `piezod tune --daemon --apply` a
third.  The rate is hello's, the delays the link's measured sample age and actuator delay
from status (not the controller's configured estimates), the noise measured at the hold, the
baseline the link gains the daemon runs, and --apply leaves the tuned gains in the daemon.
(BUSY while a trajectory runs: tests/test_tune_daemon.py, on the sim backend.)"""

import json
import math
import threading

import pytest

pytest.importorskip("scipy")

from piezod.client import Client                          # noqa: E402
from piezod.gains import LINK_GAINS                       # noqa: E402
from piezod.testing.apt import EmulatorProcess, apt_config  # noqa: E402
from piezod.testing.daemon import start_daemon, stop_daemon  # noqa: E402
from helpers import piezod_cli, wait_for                  # noqa: E402

pytestmark = pytest.mark.hil

RATE = 390.0            # Hz: the rate the docs' APT delays (2.6 + 1.26 ms) were measured at
SMALL = ("--samples", "1", "--maxiter", "2", "--no-margins", "--json")
# a read of status every 50 ms: the medians over the last second move less than this between
TOL = 0.1e-3            # s


def _measured(st):
    b = st["backend"]
    age, act = b["sample_age"], b["actuator_delay"]
    return (None if age is None or act is None
            else (age["p50_ms"] * 1e-3, act["ms"] * 1e-3))


def test_tune_reads_the_apt_daemons_measured_delays_and_applies_the_gains(tmp_path):
    emu = EmulatorProcess(tmp_path / "dev")
    rt = tmp_path / "rt"
    # apt.timeout 200 ms (as test_apt_hil.py): the tune's search shares the 2 CPUs with the
    # daemon's loop and the emulator, and a stall of the I/O thread is not what this is about
    cfg = apt_config(tmp_path, emu, RATE, extra='timeout = "200 ms"\n')
    proc = start_daemon(["--config", str(cfg)], rt)
    try:
        with Client(runtime_dir=rt, timeout=5.0) as c:
            c.enable()
            c.move_to(20e-6, wait=True)
            # a second and a half of ticks at the hold (the status's windows, 1 s of samples
            # and of writes, and the second of record tune measures the noise on) with both
            # delays measured
            t_hold = c.status()["timing"]["ticks"]
            before_st = wait_for(lambda: (s := c.status())["timing"]["ticks"] >= t_hold
                                 + 1.5 * RATE and _measured(s) is not None and s,
                                 15.0, "1.5 s of ticks at the hold, the delays measured")
            before = c.call("get_controller")
            # the status's delays while tune runs (it reads them once, at its start): the
            # medians over the last second move with the load tune itself puts on the CPUs
            seen, stop = [_measured(before_st)], threading.Event()

            def watch():
                with Client(runtime_dir=rt, timeout=5.0) as w:
                    while not stop.wait(0.05):
                        seen.append(_measured(w.status()))

            watcher = threading.Thread(target=watch)
            watcher.start()
            try:
                r = piezod_cli("tune", "--daemon", "--runtime-dir", rt, *SMALL, "--apply",
                               timeout=120, check=True)
            finally:
                stop.set()
                watcher.join()
            got = c.call("get_controller")
    finally:
        stop_daemon(proc)
        emu.close()
    out = json.loads(r.stdout)
    s, src = out["spec"], out["daemon"]
    ages, acts = [v[0] for v in seen], [v[1] for v in seen]
    print(f"\ntune read: {s['rate']:g} Hz, sensor {src['sensor_delay_s'] * 1e3:.3f} ms + "
          f"actuator {src['actuator_delay_s'] * 1e3:.3f} ms (status while it ran, "
          f"{len(seen)} reads: {min(ages) * 1e3:.3f}-{max(ages) * 1e3:.3f} + "
          f"{min(acts) * 1e3:.3f}-{max(acts) * 1e3:.3f} ms; the controller's "
          f"{before['sensor_delay'] * 1e3:.3f} + {before['actuator_delay'] * 1e3:.3f} ms), "
          f"noise {src['noise']:.3g} m RMS")
    assert src["backend"] == "apt" and s["rate"] == RATE
    # the delays: the link's measured medians from the status tune read, in the spec (ticks)
    assert src["delays_from"] == {"sensor": "status", "actuator": "status"}
    m = src["measured"]
    assert s["sensor_delay"] == pytest.approx(m["sample_age"]["p50_ms"] * 1e-3 * RATE,
                                              rel=1e-9)
    assert s["actuator_delay"] == pytest.approx(m["actuator_delay"]["ms"] * 1e-3 * RATE,
                                                rel=1e-9)
    # ... and that status is the daemon's: within what the test's own reads saw meanwhile
    for what, v, vs in (("sample age", src["sensor_delay_s"], ages),
                        ("actuator delay", src["actuator_delay_s"], acts)):
        assert min(vs) - TOL <= v <= max(vs) + TOL, (what, v, min(vs), max(vs))
    # the noise, measured at the hold: the emulator's 2 nm gauge noise, through the KSG101's
    # quantisation and the ticks that hold the last sample
    assert src["noise"] is not None and math.isfinite(src["noise"]) and 0.0 < src["noise"] < 20e-9
    assert s["noise"] == src["noise"]
    # the baseline is what the daemon ran: on apt the link gains
    link = LINK_GAINS["smcpe-pid"]
    for k, v in out["default"]["gains"].items():
        assert v == pytest.approx(getattr(link, k), rel=1e-12) and v == before[k], k
    # --apply: the daemon now runs the tuned gains (and keeps the link's delays)
    assert out["applied"] is not None
    for k, v in out["tuned"]["gains"].items():
        assert got[k] == pytest.approx(v, rel=1e-12), k
    assert got["sensor_delay"] == before["sensor_delay"]
    assert got["actuator_delay"] == before["actuator_delay"]
