"""piezod tune --daemon: the rate, delays and noise from a running daemon, and --apply
(set_controller), refused BUSY while a trajectory runs (issue 21 part 3)."""

import json
import time

import pytest

pytest.importorskip("scipy")

from piezod.client import Client                          # noqa: E402
from piezod.testing.daemon import start_daemon, stop_daemon  # noqa: E402
from helpers import piezod_cli, wait_for                  # noqa: E402

pytestmark = pytest.mark.e2e

SMALL = ("--samples", "1", "--maxiter", "2", "--no-margins", "--json")


def test_tune_reads_the_daemon_and_applies_the_gains_unless_a_trajectory_runs(tmp_path):
    rt = tmp_path / "rt"
    cfg = tmp_path / "piezod.toml"
    cfg.write_text(f'[daemon]\nrate = "390 Hz"\nruntime_dir = "{rt}"\n'
                   f'[sim]\nnoise = "3e-9 m"\nsensor_delay = "2.6 ms"\nactuator_delay = "1.26 ms"\n')
    proc = start_daemon(["--config", str(cfg)], rt)
    try:
        with Client(runtime_dir=rt, timeout=5.0) as c:
            c.enable()
            time.sleep(1.5)                         # a second of record at hold
            before = c.call("get_controller")
            r = piezod_cli("tune", "--daemon", "--runtime-dir", rt, *SMALL, "--apply",
                           timeout=120, check=True)
            out = json.loads(r.stdout)
            s = out["spec"]
            assert s["rate"] == 390.0
            assert s["sensor_delay"] == pytest.approx(2.6e-3 * 390) and \
                s["actuator_delay"] == pytest.approx(1.26e-3 * 390)
            # the sim measures no delay: the controller's (the [sim] delays), said so
            assert out["daemon"]["delays_from"] == {"sensor": "get_controller",
                                                    "actuator": "get_controller"}
            # measured at hold: the sensor noise (3 nm) from the record's tick-to-tick steps
            assert 1.5e-9 < out["daemon"]["noise"] < 6e-9 and s["noise"] == out["daemon"]["noise"]
            # the tuned gains beside those the daemon ran, which --apply replaced
            assert all(out["default"]["gains"][k] == before[k] for k in out["default"]["gains"])
            got = c.call("get_controller")
            for k, v in out["tuned"]["gains"].items():
                assert got[k] == pytest.approx(v, rel=1e-12), k
            # while a trajectory runs, set_controller is refused: said, exit 2, nothing changed
            info = c.load_trajectory("sine")
            c.call("start_trajectory", {"id": info["id"], "approach": True})
            wait_for(lambda: c.status()["trajectory"] is not None, what="the sine running")
            r = piezod_cli("tune", "--daemon", "--runtime-dir", rt, *SMALL, "--apply",
                           "--bound", "lambda1=100:120", timeout=120)
            assert r.returncode == 2
            assert "refused the gains (BUSY)" in r.stderr and "not applied" in r.stderr
            assert c.call("get_controller")["lambda1"] == pytest.approx(got["lambda1"])
    finally:
        stop_daemon(proc)
