"""The apt backend's timing (issue 17): when each KSG101 reading was taken, the loop's delays
over the links, and the request aim that keeps the readings young.

The estimates are checked against the emulator's truth: it records the instant it took each
reading (`samples FILE`) and every voltage the KPZ101 received (`log FILE`), on
CLOCK_MONOTONIC like the backend.  The emulator is a real subprocess on real ptys; the
backend runs in-process beside a stand-in for the loop (its clock: t0_ns, period_ns) where
its own records of each reading are wanted, and inside a daemon subprocess otherwise.
The bounds are loose for this noisy 2-core VM; the figures are printed (pytest -s).
"""

import bisect
import threading

import numpy as np
import pytest

from piezod._core import lib
from piezod.client import Client
from piezod.core.mailbox import now_ns
from piezod.core.rtloop import State
from piezod.hw.apt.backend import AptBackend
from piezod.hw.apt.emulator.wire import ftdi_delivery
from piezod.hw.apt.link_budget import LinkBudget
from piezod.hw.apt.pipeline import MARGIN, ReadingPipeline
from piezod.hw.apt.timing import KPZ_APPLY_GUESS, AgeMeter, SampleClock
from piezod.testing.apt import EmulatorProcess, apt_config
from piezod.testing.daemon import start_daemon, stop_daemon
from helpers import wait_for

RATE = 390.0                 # Hz: the old bound, where the round trip is longer than a tick
MS = 1_000_000               # ns


# ---------------------------------------------------------------- no I/O

def test_the_link_bound_is_the_busiest_wire_or_two_round_trips_a_tick():
    b = LinkBudget()                                   # 115200 baud, 1 ms latency timer
    assert b.byte_time == pytest.approx(86.8e-6, rel=1e-3)
    assert b.wire_rate == pytest.approx(960.0)         # 12 reply bytes a tick
    # 2 requests in flight, each out for 18 bytes + 0.3 ms firmware + 1 ms latency timer
    assert b.ksg_round_trip == pytest.approx(2.8625e-3)
    assert b.max_rate == pytest.approx(2 / 2.8625e-3) == pytest.approx(698.7, abs=0.1)
    # the default 16 ms latency timer: the pipeline bounds it
    assert LinkBudget(latency_timer=16e-3).max_rate == pytest.approx(2 / 17.8625e-3)


def test_requests_are_aimed_a_round_trip_before_their_tick_even_past_a_period():
    P = round(1e9 / RATE)
    pipe = ReadingPipeline(LinkBudget(), 1 / RATE)
    t0 = 10 * P
    # replies measured at 3.1 ms (longer than the 2.56 ms tick)
    now = t0
    for _ in range(40):
        pipe.sent(now, 0)
        assert pipe.replied(now + 3_100_000) != [None]
        now += P
    assert pipe.rt_aim == 3_100_000 and pipe.lead == 3_100_000 + MARGIN
    t = pipe.next_request(t0 + 5 * P, t0, P)
    # after a request at tick 5: the lead (1.33 ticks) before tick 7, the first tick more
    # than the lead away, so before tick 6, whose reply is still out (two in flight); the
    # old aim (at most a period ahead) sent it at tick 6, and its reply missed tick 7
    assert t == t0 + 7 * P - (3_100_000 + MARGIN)
    assert t0 + 5 * P < t < t0 + 6 * P


def test_after_a_late_reply_whose_request_expired_the_replies_pair_again():
    P = round(1e9 / RATE)
    pipe = ReadingPipeline(LinkBudget(), 1 / RATE)
    pipe.sent(0, 1)
    pipe.sent(P, 2)
    assert pipe.expire(5_800_000) == 1                 # the first is given up (5.7 ms)
    pipe.sent(2 * P, 3)
    # its reply comes anyway, at 6 ms, and the next one a reply's wire time (1.04 ms)
    # after it: nothing tells them from the replies of the two requests still out
    assert pipe.replied(6_000_000) == [(P, 2)]
    assert pipe.replied(7_050_000) == [(2 * P, 3)]
    pipe.sent(3 * P, 4)
    # the third's reply: the fourth request went out 0.5 ms before, too recently for any
    # reply (both wire times: 1.56 ms), so it answers none, and the pairs are right again
    assert pipe.replied(8_200_000) == [None]
    assert pipe.replied(3 * P + 3_000_000) == [(3 * P, 4)]
    assert not pipe.pending
    # two replies read together, one request old enough: the first is the late one
    pipe.sent(10 * P, 5)
    assert pipe.replied(10 * P + 3_000_000, 2) == [None, (10 * P, 5)]


def test_the_sample_clock_times_a_reading_from_its_request_and_keeps_it_in_the_bounds():
    b = LinkBudget()
    c = SampleClock(b)
    wire = round(6 * b.byte_time * 1e9)
    assert c.sent(1000 * MS) == 1000 * MS + wire
    # a request written while the last is still on the wire queues behind it
    assert c.sent(1000 * MS + 100_000) == 1000 * MS + 2 * wire
    # never later than the reply's start
    reply = round(12 * b.byte_time * 1e9)
    assert c.taken(1000 * MS + wire, 1000 * MS + wire + reply) == 1000 * MS + wire
    assert c.taken(1000 * MS + wire, 1000 * MS + reply) == 1000 * MS
    # no request known: from the arrival, with the timer's mean wait
    assert c.taken(0, 1000 * MS) == 1000 * MS - reply - 300_000 - 500_000


def test_a_samples_age_is_taken_at_the_first_tick_after_its_posting():
    a = AgeMeter(10)
    a.clock(0, 4 * MS)
    a.posted(1 * MS, 3 * MS)          # read by tick 1 (4 ms): 3 ms old
    a.posted(3 * MS, 5 * MS)          # superseded before tick 2 ...
    a.posted(5 * MS, 7 * MS)          # ... by this one: 3 ms old at 8 ms
    a.flush(9 * MS)
    assert list(a.ages) == [3 * MS, 3 * MS]


def test_the_latency_timer_fires_on_its_own_period_or_waits_a_whole_one():
    assert ftdi_delivery(10.0003, 12, 1e-3, "periodic", phase=0.0) == pytest.approx(10.001)
    assert ftdi_delivery(10.0003, 12, 1e-3, "fixed") == pytest.approx(10.0013)
    assert ftdi_delivery(10.0003, 62, 1e-3, "periodic") == 10.0003   # a full packet goes


# ---------------------------------------------------------------- against the emulator

class _Loop:
    """What the I/O thread reads of the loop (piezod.core.rtloop.RtLoop): its clock and
    state."""

    def __init__(self, rate):
        self.period_ns = int(1e9 / rate)
        self.t0_ns = now_ns()
        self.state_code = State.IDLE


def _pct(a, qs=(1, 50, 99)):
    return [round(float(v), 1) for v in np.percentile(a, qs)]


@pytest.mark.hil
@pytest.mark.parametrize("mode", ["periodic", "fixed"])
def test_each_readings_time_is_estimated_within_bounds_of_the_emulators_truth(tmp_path, mode):
    emu = EmulatorProcess(tmp_path / "dev", "--latency-mode", mode)
    b = AptBackend(emu.paths["KPZ101"], emu.paths["KSG101"], RATE)
    stop = threading.Event()

    def loop_writes():
        """What the loop leaves a tick: a voltage (0 V, the output stays off)."""
        while not stop.wait(1 / RATE):
            lib.pz_mailbox_write(b.mailbox.c_ctx, 0.0)

    writer = threading.Thread(target=loop_writes)
    try:
        b.configure()
        b.activate(_Loop(RATE))
        writer.start()
        wait_for(lambda: b.counts["samples"] >= 1200, 20.0, "1200 samples")   # ~3 s
        log = list(b.sample_log)[100:]
        delays = b.delays()
        status = b.status()
    finally:
        stop.set()
        if writer.is_alive():
            writer.join()
        b.deactivate()
        b.close()
    try:
        truth = emu.samples(tmp_path / "samples.csv")
    finally:
        emu.close()
    # each reading the backend got is the first the emulator took after its request went
    # out (the device answers in order); the reading codes must agree
    tt = truth.t_ns.tolist()
    fwd, back, agree = [], [], 0
    for code, t_send, t_arr, t_est in log:
        i = bisect.bisect_right(tt, t_send)
        if t_send == 0 or i >= len(tt) or truth.reading[i] != code:
            continue
        agree += 1
        fwd.append((t_est - tt[i]) / 1e3)                          # us
        back.append((b.clock.from_arrival(t_arr) - tt[i]) / 1e3)
    fwd, back = np.array(fwd), np.array(back)
    print(f"\n{mode} latency timer, {RATE:g} Hz, {len(log)} readings ({agree} matched): "
          f"estimate - truth p1/p50/p99 {_pct(fwd)} us, |error| p50/p99 "
          f"{_pct(np.abs(fwd), (50, 99))} us; from the arrival instead {_pct(back)} us; "
          f"delays {delays}; sample age {status['sample_age']}")
    # loose bounds, which hold on a loaded machine too (three CPU-bound processes beside this
    # one on 2 cores: 94-97 % matched, |error| p50 33-41 us, p99 1.8-3.9 ms; quiet: p99 well
    # under a tick); `piezod bench apt` reports the figures
    assert agree >= 0.9 * len(log), (agree, len(log))
    # a tenth of a tick at the median; 95 % within half a tick (1.3 ms): a reading paired
    # with the wrong request is a whole tick (2.56 ms) off
    assert np.percentile(np.abs(fwd), 50) < 250.0
    assert np.mean(np.abs(fwd) < 1300.0) >= 0.95, np.percentile(np.abs(fwd), (90, 95, 99))
    if mode == "periodic":
        # the latency timer spreads the arrival over its period: the send-time estimate is
        # the narrower (about 0.2 ms against 1 ms from p5 to p95 on this VM)
        width = lambda a: np.percentile(a, 95) - np.percentile(a, 5)
        assert width(fwd) < width(back), (width(fwd), width(back))
    # the backend's own summary: the age at the tick, about a tick at 390 Hz (it was 1.8
    # with the request aimed at most a period ahead)
    # (1.3-1.8 ticks on the loaded machine above)
    assert delays is not None and 0.0 < delays["sample_age_s"] < 2.5 / RATE
    assert status["sample_age"]["p50_ticks"] == pytest.approx(delays["sample_age_s"] * RATE)
    # a write is due 0.1 ms after its tick, and takes 0.87 ms on the wire
    assert 0.9e-3 < delays["actuator_delay_s"] < 1 / RATE


@pytest.mark.hil
def test_the_daemon_reports_its_delays_and_the_actuator_delay_matches_the_emulator(tmp_path):
    emu = EmulatorProcess(tmp_path / "dev")
    cfg = apt_config(tmp_path, emu, RATE, extra='timeout = "200 ms"\n')
    proc = start_daemon(["--config", str(cfg)], tmp_path / "rt")
    try:
        with Client(runtime_dir=tmp_path / "rt", timeout=5.0) as c:
            c.enable()
            c.move_to(20e-6, wait=True)
            # two seconds of the loop's ticks at the hold: the status's windows (1 s of writes
            # and samples) and the emulator's last second are then all of the hold
            t_hold = c.status()["timing"]["ticks"]
            st = wait_for(lambda: (s := c.status())["timing"]["ticks"] >= t_hold + 2 * RATE
                          and s, 10.0, "two seconds of ticks at the hold")
            events = emu.output_log(tmp_path / "out.csv")
    finally:
        stop_daemon(proc)
        emu.close()
    b = st["backend"]
    age, act, clk = b["sample_age"], b["actuator_delay"], b["loop_clock"]
    P = clk["period_ns"]
    # the true delay of each write of the last second: from its tick to the emulator's
    # receipt of its last byte (the emulator applies it then); a write is due 0.1 ms after
    # its tick and takes 0.87 ms on the wire, so it lands within its own tick
    t_end = max(e.t for e in events)
    true = [((round(e.t * 1e9) - clk["t0_ns"]) % P) / 1e6 for e in events
            if e.event == "volts" and e.t > t_end - 1.0]
    true_ms = float(np.median(true))
    print(f"\nat {RATE:g} Hz: sample age {age}; actuator delay {act}; the emulator's: "
          f"median {true_ms:.3f} ms + the firmware guess {KPZ_APPLY_GUESS / 1e6:g} ms "
          f"({len(true)} writes)")
    assert st["state"] == "running"
    assert age is not None and 0.5 < age["p50_ticks"] < 1.5
    assert act["ticks"] == pytest.approx(act["ms"] * 1e6 / P)
    assert act["ms"] == pytest.approx(true_ms + KPZ_APPLY_GUESS / 1e6, abs=0.3)
