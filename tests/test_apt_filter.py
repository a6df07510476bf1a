"""The apt backend's sample filter, in-process: what it accepts, holds back and calls stuck.

Readings go through the codec as the backend's do: i16 codes of a 40 um max travel (1.22 nm a
code), with 2 nm of gauge noise as the emulator has."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezod import references
from piezod.hw.apt import codec
from piezod.hw.apt.sample_filter import SampleFilter, Verdict

TRAVEL = 40e-6
CODE = TRAVEL / codec.CODE_FULL          # m a code
MAX_JUMP = 0.5e-6


def codes(x, noise=2e-9, seed=0):
    """Positions (m) as the KSG101 reports them: noisy, quantised i16 codes."""
    x = np.asarray(x, dtype=float) + np.random.default_rng(seed).normal(0.0, noise, np.shape(x))
    return [codec.metres_to_reading(float(v), TRAVEL) for v in x]


def metres(code):
    return codec.reading_to_metres(code, TRAVEL)


def run(f, readings):
    return [f.check(metres(r)) for r in readings]


def ramp(x0, v, rate, n):
    return x0 + v * np.arange(n) / rate


@pytest.mark.parametrize("rate", [100.0, 250.0, 390.0])
def test_the_paper_references_pass_untouched(rate):
    for name in references.PAPER_NAMES:
        _, x, _, _ = references.make(name).sample(rate)
        f = SampleFilter(stuck_samples=500, max_jump=MAX_JUMP)
        verdicts = run(f, codes(x))
        assert verdicts.count(Verdict.ACCEPT) == len(x), name
        assert f.accepted == len(x) and f.rejected_jumps == 0


@settings(max_examples=60, deadline=None)
@given(rate=st.floats(100.0, 390.0), accel=st.floats(0.0, 0.8), v_max=st.floats(0.0, 1e-3),
       down=st.booleans(), seed=st.integers(0, 1000))
def test_a_ramp_from_rest_passes_at_any_speed_the_limits_allow(rate, accel, v_max, down, seed):
    # From rest (where a session starts: the first sample is the line's first point), at
    # an acceleration that moves the reading less than max_jump off the line a tick
    # (accel is that fraction of max_jump), up to Limits.v_max (1 mm/s); on a straight line
    # the prediction is exact, so the speed itself does not matter.
    dt = 1.0 / rate
    a = accel * MAX_JUMP / dt**2
    x, v, xs = 0.0, 0.0, []
    while abs(x) < 70e-6 and len(xs) < 400:
        xs.append(x)
        v = min(v + a * dt, v_max)
        x += v * dt
    x = np.asarray(xs) * (-1 if down else 1) + (35e-6 if down else -35e-6)
    f = SampleFilter(stuck_samples=500, max_jump=MAX_JUMP)
    assert set(run(f, codes(x, seed=seed))) == {Verdict.ACCEPT}
    assert f.rejected_jumps == 0 and f.accepted == len(x)


def flip(code, bit):
    """One bit of the 16-bit reading flipped, as a corrupted byte on the wire does."""
    u = (code & 0xFFFF) ^ (1 << bit)
    return u - 0x10000 if u & 0x8000 else u


@settings(max_examples=100, deadline=None)
@given(v=st.floats(-80e-6, 80e-6), rate=st.floats(200.0, 390.0), bit=st.integers(9, 15),
       at=st.integers(2, 40), seed=st.integers(0, 1000))
def test_any_flip_of_a_high_bit_in_a_smooth_ramp_is_held_back(v, rate, bit, at, seed):
    # bits >= 9 move a reading by >= 512 codes (0.62 um), more than max_jump; 80 um/s (faster
    # than the paper's sines at 0.2-0.4 Hz) moves at most 0.4 um a tick at 200 Hz, so the
    # sample after the flip is on the line again
    r = codes(ramp(0.0, v, rate, 60), seed=seed)
    r[at] = flip(r[at], bit)
    f = SampleFilter(stuck_samples=500, max_jump=MAX_JUMP)
    verdicts = run(f, r)
    assert verdicts[at] is Verdict.HOLD
    assert all(vd is Verdict.ACCEPT for i, vd in enumerate(verdicts) if i != at)
    assert f.rejected_jumps == 1 and f.accepted == len(r) - 1


def test_a_low_bit_flip_within_max_jump_passes_and_costs_one_sample_after_it():
    # bit 8 is 256 codes, 0.31 um: within max_jump, so indistinguishable from motion.  The
    # line through it then points 0.62 um off, so the next sample is held once.
    r = codes(np.full(20, 10e-6))
    r[10] = flip(r[10], 8)
    f = SampleFilter(max_jump=MAX_JUMP)
    got = run(f, r)
    assert got[10] is Verdict.ACCEPT and got[11] is Verdict.HOLD
    assert set(got[:10] + got[12:]) == {Verdict.ACCEPT}


def test_a_real_step_is_accepted_once_the_next_sample_confirms_it():
    f = SampleFilter(stuck_samples=500, max_jump=MAX_JUMP)
    before, after = codes(np.full(10, 10e-6)), codes(np.full(10, 15e-6), seed=1)
    assert set(run(f, before)) == {Verdict.ACCEPT}
    got = run(f, after)
    assert got[0] is Verdict.HOLD                   # doubted: 5 um off the line
    assert got[1] is Verdict.ACCEPT                 # confirmed by a second sample near it
    # the line through 10 um and the confirmed 15 um points at 20 um, so the sample after the
    # confirmation is doubted once more and confirmed the same way; from there on it is level
    assert got[2] is Verdict.HOLD and set(got[3:]) == {Verdict.ACCEPT}
    assert f.rejected_jumps == 2 and f.accepted == 10 + 8


def test_a_jump_that_is_not_confirmed_never_gets_through():
    f = SampleFilter(max_jump=MAX_JUMP)
    level = codes(np.full(30, 20e-6))
    noise = codes([5e-6, -12e-6, 33e-6], seed=2)       # three wild readings, all different
    got = run(f, level[:10] + noise + level[10:])
    assert got[10:13] == [Verdict.HOLD] * 3
    assert set(got[:10] + got[13:]) == {Verdict.ACCEPT}
    assert f.rejected_jumps == 3


def test_a_reading_that_stops_changing_is_stuck_after_stuck_samples():
    f = SampleFilter(stuck_samples=5, max_jump=MAX_JUMP)
    x = metres(8192)
    got = [f.check(x) for _ in range(6)]
    # the first reading, then five identical to the one before
    assert got[:5] == [Verdict.ACCEPT] * 5 and got[5] is Verdict.STUCK
    assert f.stuck_streak == 5 and not f.moving
    assert f.check(x) is Verdict.STUCK               # stays stuck while it stays the same
    assert f.check(metres(8193)) is Verdict.ACCEPT   # it moves again
    assert f.moving and f.stuck_streak == 0
    assert f.accepted == 6


def test_a_noisy_level_is_never_stuck_and_zero_turns_the_check_off():
    # 5 nm of noise on 1.22 nm codes: 20 equal readings in a row do not happen
    f = SampleFilter(stuck_samples=20, max_jump=MAX_JUMP)
    assert set(run(f, codes(np.full(2000, 10e-6), noise=5e-9))) == {Verdict.ACCEPT}
    off = SampleFilter(stuck_samples=0, max_jump=MAX_JUMP)
    assert {off.check(1e-6) for _ in range(1000)} == {Verdict.ACCEPT}


def test_restart_starts_both_checks_over():
    f = SampleFilter(stuck_samples=3, max_jump=MAX_JUMP)
    for _ in range(3):
        f.check(10e-6)
    assert f.stuck_streak == 2
    f.restart(30e-6)                                 # a reconnect, 20 um away
    assert f.stuck_streak == 0
    assert f.check(30e-6) is Verdict.ACCEPT          # judged from the new first sample
    assert f.check(30e-6) is Verdict.ACCEPT and f.stuck_streak == 1


def test_max_jump_zero_turns_the_jump_check_off():
    f = SampleFilter(stuck_samples=500, max_jump=0.0)
    assert {f.check(x) for x in (1e-6, 30e-6, -20e-6, 5e-6)} == {Verdict.ACCEPT}
    assert f.rejected_jumps == 0 and f.accepted == 4


def test_the_backend_posts_what_the_filter_accepts_and_faults_on_a_stuck_reading():
    from types import SimpleNamespace

    from piezod.hw.apt.backend import AptBackend

    b = AptBackend("/dev/kpz", "/dev/ksg", 250.0, stuck_samples=3)   # opens nothing yet
    b.ksg = SimpleNamespace(max_travel=TRAVEL, link=SimpleNamespace(path="/dev/ksg"))

    def reading(code):
        raw = codec.pack(codec.MsgId.PZ_GET_TSG_READING, code, 0, to_host=True)
        b._sample(next(codec.Parser().feed(raw)))

    for code in (8192, 8193, 8192 + 2**12, 8192, 8192, 8192):
        reading(code)
    st = b.status()
    assert st["samples"] == 5 and st["rejected_jumps"] == 1      # the flip held back
    assert st["error"] is None
    reading(8192)                                                 # a third repeat: stuck
    assert b.status()["error"].startswith("the KSG101 reading is stuck")
    reading(8193)                                                 # it moves: cleared
    assert b.status()["error"] is None and b.status()["samples"] == 6


def test_plausibility_judges_a_full_window_and_slides():
    from piezod.hw.apt.sample_filter import Plausibility

    p = Plausibility(window=100, limit=0.05)
    for _ in range(6):
        p.note(True)
    assert not p.implausible                      # 6 bad, but the window is not full yet
    for _ in range(94):
        p.note(False)
    assert p.seen == 100 and p.bad == 6 and p.implausible          # 6 of 100 > 5 %
    p.note(False)                                 # the first bad one slides out: 5 of 100
    assert p.bad == 5 and not p.implausible
    for _ in range(100):
        p.note(False)
    assert p.bad == 0 and p.total_bad == 6
    with pytest.raises(ValueError):
        Plausibility(window=0)


def _corrupted_replies(p, n, seed):
    """Plausibility's window over n KSG101 replies at a still stage, corrupted as the
    emulator corrupts them (faults.as_sent, its seeded generator), through the parser and
    the filter as the backend takes them: the reply index of the first fault, or None."""
    import random

    from piezod.hw.apt.emulator.faults import LinkOptions, as_sent
    from piezod.hw.apt.sample_filter import Plausibility

    rng, opts = random.Random(f"{seed}/KSG101"), LinkOptions(corrupt=p)
    parser, f, window = codec.Parser(), SampleFilter(500, MAX_JUMP), Plausibility(250)
    for _ in range(250):                          # a second of clean replies before
        window.note(False)
    noisy = codes(np.full(n, 20e-6), seed=seed)
    f.restart(metres(noisy[0]))
    for i, r in enumerate(noisy):
        raw = codec.pack(codec.MsgId.PZ_GET_TSG_READING, r, 0, to_host=True)
        runs = parser.runs
        frames = list(parser.feed(as_sent(opts, rng, raw)))
        for _ in range(parser.runs - runs):
            window.note(True)
        for fr in frames:
            window.note(f.check(metres(codec.decode(fr).reading)) is Verdict.HOLD)
        if window.implausible:
            return i
    return None


@pytest.mark.parametrize("seed", range(8))
def test_corruption_at_5_percent_never_faults_and_at_20_percent_faults_within_2_s(seed):
    # 3000 replies: 12 s at 250 Hz; the HIL test's 5 % runs 3 s.  At 20 %: 500 replies, 2 s.
    assert _corrupted_replies(0.05, 3000, seed) is None
    first = _corrupted_replies(0.20, 500, seed)
    assert first is not None and first < 500
