"""The apt I/O thread's bookkeeping, no I/O: `ReadingPipeline`, when to ask the KSG101 for a
reading (the requests in flight, the measured round trip, the next request's time, on the
loop's clock in ns), and `RateMeter`, the update rates reported in the status.

Each request goes out the aimed round trip plus MARGIN before the tick that should read its
reply, however long that is against the period: the reply then lands just before the tick,
and the reading is as young as the link allows when the loop uses it.  The aimed round trip
is a high quantile (AIM_QUANTILE) of the recent ones, not their mean: a reply later than the
tick is used a whole tick later, which costs more than aiming a little early (the latency
timer spreads the round trip over up to its period, less than a tick).  At most
MAX_IN_FLIGHT are in flight: when the round trip is longer than the period, the next
request goes out before the last reply is in (the link is full duplex; the device answers
in order).

Each request's send time gives its reading's sample time (piezod.hw.apt.timing.SampleClock);
the pipeline keeps it with the request until the reply comes.  All requests look alike, so a
reply is matched to its request by time (`replied`): the device answers in order, so a reply
answers the oldest request in flight, unless that was sent too recently: no reply arrives
sooner than both wire times (18 bytes, `min_rt`) after its request.  A reply with no request
that old answers none: its own was given up as lost (`expire`, after retry_after) and it came
late.  Without that check every reply after a late one would be paired with the next
request, for as long as requests stay in flight (at the bound: for ever), and each sample's
time, and the round trip, would be off by a period.  (With it, the pairing is right again
at the first reply whose round trip is shorter than a period plus min_rt: at once below
about 600 Hz.  The shortest round trip seen would be a tighter floor, but the latency timer
can shorten the next one by up to its period: its phase against the loop's ticks drifts.)  A reply lost
for good (dropped, garbled) pairs the next one with its request until the lost one expires
(at most retry_after); that sample is then timed a period early.
"""

from __future__ import annotations

import collections

from piezod.hw.apt.link_budget import MAX_IN_FLIGHT, LinkBudget

__all__ = ["ReadingPipeline", "RateMeter", "MARGIN", "MAX_IN_FLIGHT", "AIM_QUANTILE"]

MARGIN = 300_000             # ns before a tick its sample should be in
AIM_QUANTILE = 0.9           # of the recent round trips, the one requests are aimed by
RT_WINDOW = 100              # round trips kept for it
AIM_EVERY = 20               # replies between two updates of the aim


class ReadingPipeline:
    def __init__(self, budget: LinkBudget, period: float) -> None:
        # ns, refined as measured: the mean (the status's round_trip_ms) and the aim
        self.rt_est = budget.ksg_round_trip * 1e9
        self.rt_aim = self.rt_est
        self._rts: collections.deque[int] = collections.deque(maxlen=RT_WINDOW)
        self._since_aim = 0
        # a reply not back within twice the longest round trip (or a tick) is lost: ask
        # again; the loop's stale-sensor fault (apt.timeout) decides when that has gone on
        # too long
        self.retry_after = int(max(2.0 * budget.ksg_round_trip, period) * 1e9)
        self.period = int(period * 1e9)
        self.min_rt = int((budget.KSG_OUT + budget.KSG_IN) * budget.byte_time * 1e9)
        # (send time, estimated sample time), ns, of the requests in flight, oldest first
        self.pending: collections.deque[tuple[int, int]] = collections.deque()

    @property
    def lead(self) -> int:
        """ns before its tick a request goes out."""
        return int(self.rt_aim) + MARGIN

    def first_request(self, tick_ns: int) -> int:
        """The time of the request for the tick at tick_ns."""
        return tick_ns - self.lead

    def next_request(self, now: int, t0: int, period: int) -> int:
        """After a request at `now`: the lead before the first tick more than the lead away
        (so the time returned is after `now`, and at most a period after)."""
        lead = self.lead
        k = (now + lead - t0) // period + 1
        return t0 + k * period - lead

    def expire(self, now: int) -> int:
        """Forget the requests too old to be answered; how many were lost."""
        lost = 0
        while self.pending and now - self.pending[0][0] > self.retry_after:
            self.pending.popleft()
            lost += 1
        return lost

    @property
    def can_send(self) -> bool:
        return len(self.pending) < MAX_IN_FLIGHT

    def sent(self, now: int, t_sample: int = 0) -> None:
        """A request sent at `now` (ns), its reading estimated to be taken at t_sample."""
        self.pending.append((now, t_sample))

    def replied(self, now: int, n: int = 1) -> list[tuple[int, int] | None]:
        """n readings arrived together at `now` (one read of the link): for each, in order,
        the (send time, sample time estimate) of the request it answers, or None when none
        can be (see the module's doc).  Each match's round trip refines the estimates."""
        pend = self.pending
        old = sum(1 for ts, _ in pend if now - ts >= self.min_rt)
        matched = min(n, old)
        # in order: the first of the replies are the late ones, whose requests were given up
        out: list[tuple[int, int] | None] = [None] * (n - matched)
        for _ in range(matched):
            req = pend.popleft()
            out.append(req)
            self._round_trip(now - req[0])
        return out

    def _round_trip(self, rt: int) -> None:
        self.rt_est += 0.1 * (rt - self.rt_est)
        self._rts.append(rt)
        self._since_aim += 1
        if self._since_aim >= AIM_EVERY:
            self._since_aim = 0
            s = sorted(self._rts)
            aim = float(s[min(len(s) - 1, int(AIM_QUANTILE * len(s)))])
            # never aimed so far ahead that MAX_IN_FLIGHT would not cover it
            self.rt_aim = min(aim, MAX_IN_FLIGHT * self.period - MARGIN)

    def clear(self) -> None:
        """A link was lost: nothing is in flight any more."""
        self.pending.clear()


class RateMeter:
    """Counters' rates (per second) over windows of `window` seconds."""

    def __init__(self, window: float = 1.0) -> None:
        self.window = window
        self.start: tuple[float, dict[str, int]] | None = None

    def update(self, now: float, counts: dict[str, int]) -> dict[str, float] | None:
        """The rates of `counts` since the window began, once it is over (else None)."""
        if self.start is None:
            self.start = (now, dict(counts))
            return None
        t, c0 = self.start
        if now - t < self.window:
            return None
        self.start = (now, dict(counts))
        return {k: (counts[k] - c0[k]) / (now - t) for k in counts}
