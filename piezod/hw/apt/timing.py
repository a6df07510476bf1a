"""When each KSG101 reading was taken, and the loop's two delays over the links; no I/O, all
times CLOCK_MONOTONIC in ns (the loop's clock, piezod.core.mailbox.now_ns).

`SampleClock`: a reading's instant, from its request's send time (see docs/apt.md, "When
was a sample taken?").  APT replies carry no time stamp.  The reading lies between
- the request's send time + its wire time (6 bytes): the device has the request then, and
- the reply's arrival - its wire time (12 bytes) - the firmware's turnaround - the wait for
  the FTDI latency timer (anything from 0 to a whole period: the chip's timer runs on its
  own and sends whatever it holds when it fires).
The estimate is the first, + SAMPLE_AFTER_REQUEST.  The way out has no latency timer (the
chip puts what the host writes on the wire at once), and the host times the send itself,
just before the write; so its error is the request's transit to the device (on a pty: the
emulator's wake-up; on USB: the bulk OUT transfer) and whatever the firmware does before it
reads.  The second carries the latency timer's spread (up to its period, 1 ms at the udev
rule's setting) and the host's wake-up on the reply, so it is the worse by about a period;
it serves only when no send time is known (a reply with nothing in flight), with the
timer's mean wait.  Either way the estimate is kept inside the bounds.

`AgeMeter`: each sample's age at the tick that first reads it (the first tick instant
t0 + k * period at or after its posting: a sample posted just after a tick waits for the
next); a sample superseded before any tick reads it is not counted.  `DelayMeter`: from each
tick to the instant its voltage is applied by the KPZ101: when the I/O thread has written it
(the voltage is taken from the loop just before) + the SET_OUTPUTVOLTS wire time (10 bytes)
+ KPZ_APPLY_GUESS.
"""

from __future__ import annotations

import collections
import math
from typing import Any

from piezod.hw.apt.link_budget import LinkBudget
from piezod.hw.apt.pipeline import MARGIN

__all__ = ["SampleClock", "AgeMeter", "DelayMeter", "SAMPLE_AFTER_REQUEST", "KPZ_APPLY_GUESS",
           "WRITE_OFFSET", "expected_delays", "percentile", "summary"]

SAMPLE_AFTER_REQUEST = 0     # ns from the request's last byte to the reading: the emulator
                             # reads its stage then; the real firmware's is undocumented
KPZ_APPLY_GUESS = 100_000    # ns from SET_OUTPUTVOLTS's last byte to the new voltage out: a
                             # guess (parsing and the DAC; the emulator applies it at once)
MIN_SAMPLES = 50             # before this many in the window, delays() says None
WRITE_OFFSET = 100_000       # ns after a tick: its voltage is in the mailbox by then, and
                             # the I/O thread writes it to the KPZ101


def expected_delays(budget: LinkBudget) -> tuple[float, float]:
    """The loop's two delays (s) as the links' timing sets them, before any is measured (and
    without the host's lateness): a sample's age at its tick (the reply's wire time, the
    latency timer it waits for, and the MARGIN its request is aimed ahead of the tick by),
    and a tick's voltage to the output (WRITE_OFFSET, the SET_OUTPUTVOLTS wire time,
    KPZ_APPLY_GUESS): what AgeMeter and DelayMeter measure."""
    sensor = budget.KSG_IN * budget.byte_time + budget.latency_timer + MARGIN * 1e-9
    actuator = (WRITE_OFFSET + KPZ_APPLY_GUESS) * 1e-9 + budget.kpz_wire
    return sensor, actuator


def percentile(xs: list[float] | list[int], q: float) -> float:
    """The q-quantile (0..1) of xs, nearest rank; nan for none."""
    if not xs:
        return math.nan
    s = sorted(xs)
    return float(s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))])


class SampleClock:
    """The instants (ns) KSG101 readings were taken, from their requests' send times."""

    def __init__(self, budget: LinkBudget) -> None:
        self.request_wire = round(budget.ksg_request_wire * 1e9)
        self.reply_wire = round(budget.ksg_reply_wire * 1e9)
        self.firmware = round(budget.firmware * 1e9)
        self.latency = round(budget.latency_timer * 1e9)
        self._wire_free = 0               # when the request wire is free again, ns

    def sent(self, t_send: int) -> int:
        """A request written at t_send (ns, just before the write): when its reading is
        taken, estimated.  A request queues behind one still on the wire."""
        start = max(t_send, self._wire_free)
        self._wire_free = start + self.request_wire
        return self._wire_free + SAMPLE_AFTER_REQUEST

    def taken(self, t_est: int, t_arrival: int) -> int:
        """The estimate of a reading that arrived at t_arrival: t_est from its request
        (0: none known, then from the arrival), never later than its reply could start."""
        latest = t_arrival - self.reply_wire
        if t_est <= 0:
            return latest - self.firmware - self.latency // 2
        return min(t_est, latest)

    def from_arrival(self, t_arrival: int) -> int:
        """The estimate from the arrival alone (the reply's wire, the firmware, the latency
        timer's mean wait): for comparison."""
        return self.taken(0, t_arrival)


class AgeMeter:
    """The age (ns) of each sample at the tick that first reads it, the last `keep`; the
    loop's clock (tick k at t0 + k * period, ns) is given by `clock`."""

    def __init__(self, keep: int) -> None:
        self.ages: collections.deque[int] = collections.deque(maxlen=keep)
        self.t0, self.period = 0, 1
        self._open: tuple[int, int] | None = None      # (tick index, sample time) not yet read

    def clock(self, t0: int, period: int) -> None:
        self.t0, self.period = t0, period
        self._open = None

    def posted(self, t_sample: int, t_post: int) -> None:
        """A sample taken at t_sample was posted at t_post: the first tick at or after t_post
        reads it, unless a newer one is posted before that tick (then it is never read)."""
        k = -((self.t0 - t_post) // self.period)        # ceil((t_post - t0) / period)
        if self._open is not None and self._open[0] < k:
            self._add(*self._open)
        self._open = (k, t_sample)

    def flush(self, now: int) -> None:
        """Count the open sample once its tick is past at `now` (ns)."""
        if self._open is not None and self.t0 + self._open[0] * self.period <= now:
            self._add(*self._open)
            self._open = None

    def _add(self, k: int, t_sample: int) -> None:
        self.ages.append(self.t0 + k * self.period - t_sample)


class DelayMeter:
    """From each tick to its voltage applied (ns), the last `keep` writes."""

    def __init__(self, budget: LinkBudget, keep: int) -> None:
        self.after_write = round(budget.kpz_wire * 1e9) + KPZ_APPLY_GUESS
        self.delays: collections.deque[int] = collections.deque(maxlen=keep)

    def written(self, tick_ns: int, t_written: int) -> None:
        """Tick tick_ns's voltage was written by t_written (ns, after the write)."""
        self.delays.append(t_written - tick_ns + self.after_write)


def summary(ages: AgeMeter, delays: DelayMeter, period_ns: int) -> dict[str, Any]:
    """The status's `sample_age` and `actuator_delay` (ms and ticks), None before
    MIN_SAMPLES of each."""
    out: dict[str, Any] = {"sample_age": None, "actuator_delay": None}
    a = list(ages.ages)
    if len(a) >= MIN_SAMPLES:
        p50, p99 = percentile(a, 0.5), percentile(a, 0.99)
        out["sample_age"] = {"p50_ms": p50 / 1e6, "p99_ms": p99 / 1e6,
                             "p50_ticks": p50 / period_ns, "p99_ticks": p99 / period_ns,
                             "n": len(a)}
    d = list(delays.delays)
    if len(d) >= MIN_SAMPLES:
        p50 = percentile(d, 0.5)
        out["actuator_delay"] = {"ms": p50 / 1e6, "ticks": p50 / period_ns,
                                 "p99_ms": percentile(d, 0.99) / 1e6, "n": len(d)}
    return out
