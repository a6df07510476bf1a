"""The checks every KSG101 reading passes before the loop sees it: pure, no I/O.

- Stuck: a reading identical to the one before, `stuck_samples` times in a row, is a sensor
  that stopped (a live strain gauge always has some noise).
- Jump: APT has no checksum, so a bit error in a reading is a jump no stage makes between
  two samples.  A sample further than `max_jump` from the line through the last two accepted
  ones is held back, and accepted only when the next one confirms it (a real step).
- Plausibility: the bit errors the jump check catches are the few in a reading's high bits;
  those in the low bits pass as motion.  So the share of replies seen corrupted (held back,
  or garbled on the wire) over the last second of replies measures how many corrupted ones
  pass unseen: above IMPLAUSIBLE_SHARE, the readings as a whole are not to be trusted
  (`Plausibility`), and that is a fault.
"""

from __future__ import annotations

import collections
from enum import Enum

__all__ = ["SampleFilter", "Verdict", "Plausibility", "IMPLAUSIBLE_SHARE", "PLAUSIBILITY_WINDOW"]

# Of the replies in the last PLAUSIBILITY_WINDOW seconds' worth (at the loop rate, one reply
# a tick), more than this share seen corrupted is a fault.  A bit flipped in a 12-byte reply
# is seen when the parser drops the frame (its id, length, addresses or channel: one garbage
# run, Parser.runs) or the jump check holds it (reading bits 9-15); bits 0-8 of the reading
# (up to 0.31 um at 40 um travel) and the unused smoothed word pass unseen.  Through the
# emulator's corruption (faults.as_sent, seeded), the parser and the filter, a share p of
# corrupted replies shows as 3.5 % at p = 5 % and 13.2 % at 20 % (20 seeds x 2000 replies).
# Over 250-reply windows (1 s at 250 Hz), 40 seeds: at 5 % the worst window held 18 of 250
# (7.2 %), never above 10 %; at 20 % every seed faulted within 455 replies (1.8 s at 250 Hz).
IMPLAUSIBLE_SHARE = 0.10
PLAUSIBILITY_WINDOW = 1.0      # s of replies at the loop rate


class Verdict(Enum):
    ACCEPT = "accept"      # post it
    HOLD = "hold"          # a doubtful jump: the loop keeps the last sample
    STUCK = "stuck"        # stuck_samples identical readings: a fault


class SampleFilter:
    """Judges readings (m) one at a time; `restart(x)` after a (re)connect."""

    def __init__(self, stuck_samples: int = 500, max_jump: float = 0.5e-6) -> None:
        self.stuck_samples = stuck_samples     # 0: never stuck
        self.max_jump = max_jump               # m off the line before a sample is doubted; 0: off
        self.stuck_streak = 0                  # readings in a row equal to the one before
        self.rejected_jumps = 0
        self.accepted = 0
        self._last_reading: float | None = None
        self._last_x: float | None = None      # the last two accepted samples
        self._prev_x: float | None = None
        self._suspect: float | None = None     # the held-back one, waiting for confirmation

    def restart(self, x: float) -> None:
        """A first sample from a freshly opened device: both checks start over from it."""
        self._last_reading, self.stuck_streak = None, 0
        self._last_x, self._prev_x, self._suspect = x, None, None

    @property
    def moving(self) -> bool:
        """The last reading differed from the one before (a stuck fault may be cleared)."""
        return self.stuck_streak == 0

    def check(self, x: float) -> Verdict:
        self.stuck_streak = self.stuck_streak + 1 if x == self._last_reading else 0
        self._last_reading = x
        if self.stuck_samples and self.stuck_streak >= self.stuck_samples:
            return Verdict.STUCK
        last = self._last_x
        if self.max_jump and last is not None:
            prev = self._prev_x if self._prev_x is not None else last
            pred = last + (last - prev)
            if abs(x - pred) > self.max_jump and (self._suspect is None
                                                  or abs(x - self._suspect) > self.max_jump):
                self._suspect = x
                self.rejected_jumps += 1
                return Verdict.HOLD
        self._suspect = None
        self._prev_x, self._last_x = last, x
        self.accepted += 1
        return Verdict.ACCEPT


class Plausibility:
    """The share of KSG101 replies seen corrupted over the last `window` replies: `note(bad)`
    once a reply (a reading, accepted or held; or a garbled frame), and `implausible` once
    the window is full and more than `limit` of it was bad."""

    def __init__(self, window: int, limit: float = IMPLAUSIBLE_SHARE) -> None:
        if window < 1 or not 0.0 < limit < 1.0:
            raise ValueError(f"plausibility window {window} replies, limit {limit}")
        self.window, self.limit = window, limit
        self._seen: collections.deque[bool] = collections.deque(maxlen=window)
        self.bad = 0                   # in the window
        self.total_bad = 0             # since start

    def note(self, bad: bool) -> None:
        if len(self._seen) == self.window and self._seen[0]:
            self.bad -= 1
        self._seen.append(bad)
        if bad:
            self.bad += 1
            self.total_bad += 1

    @property
    def seen(self) -> int:
        return len(self._seen)

    @property
    def implausible(self) -> bool:
        return len(self._seen) == self.window and self.bad > self.limit * self.window
