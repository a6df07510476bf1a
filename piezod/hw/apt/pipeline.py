"""The apt I/O thread's bookkeeping, no I/O: `ReadingPipeline`, when to ask the KSG101 for a
reading (the requests in flight, the measured round trip, the next request's time, on the
loop's clock in ns), and `RateMeter`, the update rates reported in the status.

A request goes out a round trip plus MARGIN before the tick that should read its reply.  At
most two are in flight: when the period is close to the round trip, the next request goes
out before the last reply is in (the link is full duplex; the device answers in order).
"""

from __future__ import annotations

import collections

from piezod.hw.apt.link_budget import LinkBudget

__all__ = ["ReadingPipeline", "RateMeter", "MARGIN"]

MARGIN = 300_000             # ns before a tick its sample should be in
FIRMWARE_GUESS = 0.3e-3      # s added to the wire's round trip until one is measured
MAX_IN_FLIGHT = 2


class ReadingPipeline:
    def __init__(self, budget: LinkBudget, period: float) -> None:
        self.rt_est = (budget.ksg_round_trip + FIRMWARE_GUESS) * 1e9   # ns, refined as measured
        # a reply not back within twice the round trip (or a tick) is lost: ask again; the
        # loop's stale-sensor fault (apt.timeout) decides when that has gone on too long
        self.retry_after = int(max(2.0 * budget.ksg_round_trip, period) * 1e9)
        self.pending: collections.deque[int] = collections.deque()   # send times, ns

    def first_request(self, tick_ns: int) -> int:
        """The time of the request for the tick at tick_ns."""
        return tick_ns - int(self.rt_est) - MARGIN

    def next_request(self, now: int, t0: int, period: int) -> int:
        """After a request at `now`: a round trip and the margin before the tick after it."""
        rt = self.rt_est
        k = (now + int(rt) + MARGIN - t0) // period + 1
        return t0 + k * period - int(min(rt, period - MARGIN)) - MARGIN

    def expire(self, now: int) -> int:
        """Forget the requests too old to be answered; how many were lost."""
        lost = 0
        while self.pending and now - self.pending[0] > self.retry_after:
            self.pending.popleft()
            lost += 1
        return lost

    @property
    def can_send(self) -> bool:
        return len(self.pending) < MAX_IN_FLIGHT

    def sent(self, now: int) -> None:
        self.pending.append(now)

    def replied(self, now: int) -> None:
        """A reading arrived at `now`: the oldest request's round trip refines the estimate."""
        if self.pending:
            self.rt_est += 0.1 * ((now - self.pending.popleft()) - self.rt_est)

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
