"""One clock for several axes (issue 19, part 5): `hello`'s clock maps daemon time to the
host's CLOCK_MONOTONIC and CLOCK_REALTIME, `start_trajectory` takes `at_monotonic` and
`at_realtime`, and a `Group` starts two daemons on the simulated plant on ticks within one
period of each other, checked from each daemon's own record."""

from __future__ import annotations

import time

import numpy as np
import pytest

from piezod.bench.events import group_starts
from piezod.client import Client, ClientError, DaemonError
from piezod.client.group import Group
from piezod.protocol import Code
from helpers import RATE, start_sim_daemon, stop_daemon, wait_for

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    rds = [tmp_path_factory.mktemp(f"axis{k}") for k in range(2)]
    procs = [start_sim_daemon(rd) for rd in rds]
    for rd in rds:
        with Client(runtime_dir=rd) as c:
            c.enable()
            wait_for(lambda: c.status()["state"] == "running", what="closed loop")
            c.move_to(20e-6)
    yield rds
    for p in procs:
        stop_daemon(p)


def test_a_group_starts_two_daemons_within_one_period_in_20_of_20(two):
    spreads = group_starts([str(rd) for rd in two], tries=20, lead=0.5)
    assert len(spreads) == 20
    assert max(spreads) <= 1.0 / RATE + 1e-9, spreads


def test_start_at_a_host_instant_lands_on_the_nearest_tick(two):
    with Client(runtime_dir=two[0]) as c:
        clock = c.hello()["clock"]
        assert clock["period"] == pytest.approx(1.0 / RATE)
        assert abs(clock["realtime_drift"]) < 0.01
        # the mapping: now on both clocks against daemon time now
        st = c.status()
        assert clock["tick0_realtime"] - clock["tick0_monotonic"] == pytest.approx(
            time.time() - time.monotonic(), abs=0.01)
        for key, now in (("at_monotonic", time.monotonic), ("at_realtime", time.time)):
            x = np.full(20, c.status()["setpoint"])
            tid = c.load_trajectory(x=x)["id"]
            at = now() + 0.3
            r = c.call("start_trajectory", {"id": tid, key: at})
            got = r["start_monotonic" if key == "at_monotonic" else "start_realtime"]
            assert abs(got - at) <= 0.5 / RATE + 1e-6, (key, got - at)
            assert r["start_monotonic"] == pytest.approx(
                clock["tick0_monotonic"] + r["start_time"], abs=1e-9)
            c.wait_trajectory(tid, timeout=5)
        assert st["clock"]["tick0_monotonic"] == clock["tick0_monotonic"]


def test_more_than_one_start_time_is_refused(two):
    with Client(runtime_dir=two[0], retries=0) as c:
        tid = c.load_trajectory(x=np.full(20, c.status()["setpoint"]))["id"]
        with pytest.raises(DaemonError) as ei:
            c.call("start_trajectory", {"id": tid, "at": 1.0, "at_monotonic": time.monotonic()})
        assert ei.value.code == Code.BAD_PARAMS and "at_monotonic" in ei.value.message
        with pytest.raises(DaemonError) as ei:
            c.call("start_trajectory", {"id": tid, "at_realtime": time.time() + 1e6})
        assert ei.value.code == Code.LIMIT
        assert c.call("trajectory_status", {"id": tid})["state"] == "loaded"


def test_a_group_refuses_what_it_cannot_do_before_sending(two):
    with Client(runtime_dir=two[0]) as a:
        g = Group([a])
        with pytest.raises(ClientError, match="lead"):
            g.start([1], lead=0.0)
        with pytest.raises(ClientError, match="clock"):
            g.start([1], clock="gps")
        with pytest.raises(ClientError, match="2 ids for 1"):
            g.start([1, 2])
