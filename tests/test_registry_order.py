"""Trajectories play in the order they are queued, not by id: an upload loaded first and
started last is running while it plays (not done at once), so nothing plans around it as if
it had ended.  A real RtLoop on the simulated plant, handlers called in-process."""

from __future__ import annotations

import time

import numpy as np
import pytest

from helpers import in_process_daemon, wait_for
from piezod.daemon.registry import TrajState
from piezod.protocol import Code, ProtocolError, array_frame
from piezod.trajectory import quintic

RATE = 1000.0


def until(pred, d, timeout=10.0, what=""):
    """pred()'s first true value, with the serve loop's periodic work between asks."""
    return wait_for(pred, timeout, what, poll=0.002, each=d.periodic)


@pytest.fixture
def d(tmp_path):
    with in_process_daemon(tmp_path, rate=RATE) as daemon:
        yield daemon


def call(d, command, frames=(), **params):
    until(lambda: not d.settling(), d, what="settled")
    return d.commands[command].handler(d, params, list(frames))


def upload(d, x):
    head, buf = array_frame(np.asarray(x, dtype="<f8"))
    return call(d, "load_trajectory", [buf], x={"frame": 1, **head})["id"]


def test_an_older_upload_started_after_a_newer_one_runs_until_it_ends(d):
    call(d, "enable_output")
    until(lambda: d.loop.state == "running", d)
    old = upload(d, quintic((15e-6, 0, 0), (16e-6, 0, 0), 1.5, RATE)[0])
    new = upload(d, quintic((15e-6, 0, 0), (14e-6, 0, 0), 0.3, RATE)[0])
    assert old < new
    call(d, "start_trajectory", id=new, approach=True)
    until(lambda: d.registry.get(new).state is TrajState.DONE, d, what="the newer one done")
    call(d, "start_trajectory", id=old, approach=True)
    until(lambda: d.registry.get(old).state is TrajState.RUNNING, d, what="the older one runs")
    # while it plays: running, and the controller may not change under it
    for _ in range(5):
        d.periodic()
        assert d.loop.progress()[0] == old
        if d.loop.progress()[1] < d.registry.get(old).n - 100:
            assert d.registry.get(old).state is TrajState.RUNNING
        with pytest.raises(ProtocolError) as e:
            call(d, "set_controller", lambda1=d.cp.lambda1)
        assert e.value.code == Code.BUSY
        time.sleep(0.05)
    # the loop still has its arrays (not dropped as if an older id meant finished), so a
    # stop continues from where it is
    assert old in [k[0] for k in d.loop._keep]
    stop = call(d, "stop")["id"]
    until(lambda: d.registry.get(stop).state is TrajState.DONE, d, what="the stop done")
    assert d.registry.get(old).state is TrajState.CANCELLED      # the stop superseded it
    assert d.loop.envelope_cuts() == {"setpoint_cuts": 0, "output_cuts": 0}


def test_a_fault_or_a_shutdown_cuts_the_playing_trajectory_where_it_is(d):
    from piezod.records import RECORD_FIELDS

    col = {f: i for i, (f, _unit) in enumerate(RECORD_FIELDS)}
    call(d, "enable_output")
    until(lambda: d.loop.state == "running", d)
    long = upload(d, quintic((15e-6, 0, 0), (25e-6, 0, 0), 5.0, RATE)[0])
    call(d, "start_trajectory", id=long, approach=True)
    until(lambda: d.registry.get(long).state is TrajState.RUNNING, d, what="running")
    d.loop.stall(0.3)                                  # an overrun fault mid-trajectory
    until(lambda: d.loop.state == "fault", d, what="the fault")
    until(lambda: d.registry.get(long).state is TrajState.CANCELLED, d, what="cut: cancelled")
    seq = d.loop.seq
    until(lambda: d.loop.seq > seq + 50, d)
    rows = d.loop.records(seq, d.loop.seq)
    assert (rows[:, col["traj"]] == 0).all()             # nothing plays on in fault
    assert np.ptp(rows[:, col["x_d"]]) == 0.0            # the setpoint held where it was cut
    # and a shutdown with a trajectory playing holds it first
    call(d, "clear_fault")
    call(d, "enable_output")
    until(lambda: d.loop.state == "running", d)
    again = upload(d, quintic((15e-6, 0, 0), (25e-6, 0, 0), 5.0, RATE)[0])
    call(d, "start_trajectory", id=again, approach=True)
    until(lambda: d.registry.get(again).state is TrajState.RUNNING, d, what="running")
    until(lambda: d.loop.records(d.loop.seq - 1, d.loop.seq)[0, col["u"]] > 20.0, d,
          what="well on its way (the approach from 0 V)")
    seq = d.loop.seq
    d.loop.shutdown()
    assert d.loop.join(10.0)
    rows = d.loop.records(seq, d.loop.seq)
    state = (rows[:, col["flags"]].astype(int) >> 8) & 15
    down = rows[state == 3]                                             # the shutdown state
    assert len(down) > 10                               # a ramp down from over 20 V
    assert (down[:, col["traj"]] == 0).all()
    assert np.ptp(down[:, col["x_d"]]) == 0.0


def test_a_load_with_both_a_name_and_samples_is_refused(d):
    head, buf = array_frame(np.full(10, 15e-6))
    n = len(d.registry)
    with pytest.raises(ProtocolError) as e:
        call(d, "load_trajectory", [buf], name="sine", x={"frame": 1, **head})
    assert e.value.code == Code.BAD_PARAMS and "not both" in str(e.value)
    assert len(d.registry) == n
