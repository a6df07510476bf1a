"""The envelope from telemetry, over random command sequences against a real daemon on the
simulated plant: while running the setpoint never moves faster than the trajectory speed
limit, the output never faster than the slew limit nor outside its range, whatever the
order of enable, disable, moves, stops, aborts, uploads started now or later, cancels,
faults, fault clears and controller changes; and the daemon's own plans never needed the
envelope to cut them (status `envelope` counts 0)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from piezod.testing.daemon import start_daemon, stop_daemon
from piezod.client import Client
from piezod.testing.envelope import ACTIONS, Recorder, play, violations

RATE = 1000.0          # Hz
SLEW = 2000.0          # V/s: tighter than the default, so a step would show
V_MAX = 1e-3           # m/s, the default trajectory speed limit


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    rd = tmp_path_factory.mktemp("rt")
    os.environ["PIEZOD_TEST_HOOKS"] = "1"
    try:
        proc = start_daemon(["--sim", "--rate", str(RATE), "--runtime-dir", str(rd),
                             "--set", f"limits.slew={SLEW:g} V/s"], rd)
    finally:
        del os.environ["PIEZOD_TEST_HOOKS"]
    with Client(runtime_dir=rd, timeout=5.0) as c:
        yield c
    stop_daemon(proc)


@settings(max_examples=6, deadline=None, suppress_health_check=list(HealthCheck),
          derandomize=True, database=None, phases=(Phase.generate,))  # no shrinking:
# each example is seconds of a real daemon; a failure reports its actions as they were
@given(actions=st.lists(st.sampled_from(sorted(ACTIONS)), min_size=6, max_size=14),
       seed=st.integers(0, 2**32 - 1))
def test_random_sequences_keep_the_envelope_on_the_sim(sim, actions, seed):
    c = sim
    rec = Recorder(c)
    try:
        play(c, ["enable", *actions, "enable", "move"], np.random.default_rng(seed), RATE)
    finally:
        blocks = rec.stop()
    st_ = c.status()
    assert sum(len(b.data) for b in blocks) > 100
    bad = violations(blocks, RATE, V_MAX, SLEW, 0.0, 150.0)
    assert not bad, f"{actions}: " + "; ".join(bad[:5])
    assert st_["envelope"] == {"setpoint_cuts": 0, "output_cuts": 0}, actions
