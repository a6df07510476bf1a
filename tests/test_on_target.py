"""On target (issue 19, part 2): the loop says the axis is in position when it holds (no
trajectory playing) with |e| within the tolerance for the settle time, by the configured
[on_target] values or a move's own; status, trajectory_status and telemetry flag 16 say so,
and Client.move_to(on_target=True) waits for it.  Against a real daemon on the simulated
plant (2 nm of sensor noise), checked row by row from the daemon's own record."""

from __future__ import annotations

import re

import numpy as np
import pytest

from piezod.client import Client, DaemonError, NotOnTarget
from piezod.protocol import Code
from piezod.records import FIELD_NAMES, STATE_NAMES, on_target, unpack_flags
from helpers import RATE, start_sim_daemon, stop_daemon, wait_for, write_config

pytestmark = pytest.mark.e2e

TOL = 50e-9              # m: the daemon's configured tolerance here
SETTLE = 0.02            # s: and settle time
COL = {n: i for i, n in enumerate(FIELD_NAMES)}


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    rd = tmp_path_factory.mktemp("ontarget")
    cfg = write_config(rd, f'[on_target]\ntolerance = "{TOL * 1e9:g} nm"\n'
                           f'settle = "{SETTLE * 1e3:g} ms"\n')
    proc = start_sim_daemon(rd, "--config", str(cfg))
    with Client(runtime_dir=rd) as c:
        c.enable()
        wait_for(lambda: c.status()["state"] == "running", what="closed loop")
    yield rd
    stop_daemon(proc)


def rows_since(c: Client, t0: float) -> np.ndarray:
    """The ring's rows from daemon time t0 (s) on."""
    snap = c.call("snapshot", {"seconds": c.status()["time"] - t0 + 0.1})
    data = np.frombuffer(snap["data"], dtype=snap["dtype"]).reshape(snap["shape"])
    return data[data[:, COL["t"]] >= t0 - 1e-9]


def check_definition(rows: np.ndarray, tol: float, settle_ticks: int) -> None:
    """Row by row: flag 16 exactly where the last `settle_ticks` rows (this one with them)
    were all closed loop, holding, and within `tol`."""
    _, state, _ = unpack_flags(rows[:, COL["flags"]])
    ok = ((state == STATE_NAMES.index("running")) & (rows[:, COL["traj"]] == 0)
          & (np.abs(rows[:, COL["e"]]) <= tol))
    run = np.zeros(len(ok), dtype=int)       # consecutive ok rows up to each
    for i, v in enumerate(ok):
        run[i] = (run[i - 1] + 1 if i else 1) if v else 0
    flag = on_target(rows[:, COL["flags"]])
    known = np.flatnonzero(np.cumsum(~ok) > 0)    # from the first row whose run is known
    if len(known):
        k = known[0]
        np.testing.assert_array_equal(flag[k:], run[k:] >= settle_ticks)


def test_a_move_waited_for_on_target_ends_in_position(daemon):
    with Client(runtime_dir=daemon) as c:
        t0 = c.status()["time"]
        r = c.move_to(20e-6, on_target=True, timeout=10)
        st = c.status()
        assert st["on_target"] is True
        assert st["on_target_tolerance"] == pytest.approx(TOL)
        assert st["on_target_settle"] == pytest.approx(SETTLE)
        ts = c.call("trajectory_status", {"id": r["id"]})
        assert ts["state"] == "done" and ts["on_target"] is True
        rows = rows_since(c, t0)
        # never on target while the move plays; on target by the end, by the definition
        playing = rows[:, COL["traj"]] == r["id"]
        assert playing.sum() == r["samples"]
        assert not on_target(rows[playing, COL["flags"]]).any()
        assert on_target(rows[-1:, COL["flags"]])[0]
        check_definition(rows, TOL, round(SETTLE * RATE))
        assert abs(rows[-1, COL["x"]] - 20e-6) <= TOL


def test_a_moves_own_tolerance_and_settle_replace_the_configured_ones(daemon):
    with Client(runtime_dir=daemon) as c:
        t0 = c.status()["time"]
        r = c.move_to(18e-6, on_target=True, tolerance=200e-9, settle=0.005, timeout=10)
        st = c.status()
        assert st["on_target_tolerance"] == pytest.approx(200e-9)
        assert st["on_target_settle"] == pytest.approx(0.005)
        check_definition(rows_since(c, t0), 200e-9, 5)
        # a tolerance no sample can meet (the sensor's noise is 2 nm): never on target
        r = c.move_to(18.5e-6, tolerance=1e-12, wait=True)
        end = r["start_time"] + r["duration"]
        wait_for(lambda: c.status()["time"] > end + 0.2, what="0.2 s of hold")
        st = c.status()
        assert st["on_target"] is False and st["on_target_tolerance"] == pytest.approx(1e-12)
        rows = rows_since(c, end)
        assert len(rows) > 150 and not on_target(rows[:, COL["flags"]]).any()
        assert c.call("trajectory_status", {"id": r["id"]})["on_target"] is False
        # the next move without its own goes back to the configured ones
        c.move_to(19e-6, on_target=True, timeout=10)
        assert c.status()["on_target_tolerance"] == pytest.approx(TOL)


@pytest.mark.parametrize("params", [{"tolerance": 0.0}, {"tolerance": -1e-9},
                                    {"tolerance": 2e-3}, {"settle": -0.1}, {"settle": 11.0},
                                    {"tolerance": "5 nm"}, {"settle": True}])
def test_bad_tolerances_are_refused_and_queue_nothing(daemon, params):
    with Client(runtime_dir=daemon, retries=0) as c:
        before = c.status()
        with pytest.raises(DaemonError) as ei:
            c.call("move_to", {"x": 21e-6, **params})
        assert ei.value.code == Code.BAD_PARAMS
        assert next(iter(params)) in ei.value.message
        after = c.status()
        assert after["trajectory"] is None and after["queued"] == []
        assert after["setpoint"] == before["setpoint"]
        assert after["on_target_tolerance"] == before["on_target_tolerance"]


def test_waiting_on_a_cancelled_trajectory_is_not_on_target(daemon):
    with Client(runtime_dir=daemon) as c:
        info = c.load_trajectory("sine")
        s = c.call("start_trajectory", {"id": info["id"], "approach": True,
                                        "tolerance": 100e-9})
        wait_for(lambda: c.status()["trajectory"] is not None, what="the sine plays")
        c.call("cancel_trajectory", {"id": info["id"]})
        with pytest.raises(NotOnTarget, match="cancelled"):
            c.wait_on_target(s["id"], timeout=s["duration"] + 10)
        assert c.call("trajectory_status", {"id": info["id"]})["on_target"] is False


def test_the_cli_moves_and_waits_on_target(daemon):
    from helpers import piezod_cli

    rd = ("--runtime-dir", str(daemon))
    r = piezod_cli("move", "19.5 um", "--on-target", "--tolerance", "30 nm", *rd, check=True)
    got = re.search(r"on target: position (\d+\.\d+) um, \|e\| within 30 nm", r.stdout)
    assert got and abs(float(got[1]) - 19.5) <= 0.03 + 1e-4, r.stdout
    with Client(runtime_dir=daemon) as c:
        st = c.status()
        assert st["on_target"] and st["on_target_tolerance"] == pytest.approx(30e-9)
        assert abs(st["position"] - 19.5e-6) <= 30e-9
    r = piezod_cli("wait", "--on-target", *rd, check=True)          # nothing plays
    got = re.fullmatch(r"on target at (\d+\.\d+) um\n", r.stdout)
    assert got and abs(float(got[1]) - 19.5) <= 0.03 + 1e-4, r.stdout
    r = piezod_cli("trajectory", "sine", "-p", "freq=1 Hz", "-p", "cycles=1", "-p",
                   "amplitude=2 um", "-p", "offset=20 um", "--settle", "5 ms", *rd, check=True)
    tid = int(r.stdout.split()[1])
    r = piezod_cli("wait", "--on-target", *rd, check=True)
    assert r.stdout.strip() == f"trajectory {tid} done, on target"
    with Client(runtime_dir=daemon) as c:
        assert c.call("trajectory_status", {"id": tid})["on_target"] is True
        assert c.status()["on_target_settle"] == pytest.approx(0.005)
    for args, msg in ((("move", "20 um", "--on-target", "--no-wait"), "--no-wait"),
                      (("move", "20 um", "--tolerance", "0 nm"), "--tolerance"),
                      (("trajectory", "ramp", "--on-target"), "--wait")):
        r = piezod_cli(*args, *rd)
        assert r.returncode == 2 and msg in r.stderr, (args, r.stderr)
