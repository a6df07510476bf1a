"""The checks every KSG101 reading passes before the loop sees it: pure, no I/O.

- Stuck: a reading identical to the one before, `stuck_samples` times in a row, is a sensor
  that stopped (a live strain gauge always has some noise).
- Jump: APT has no checksum, so a bit error in a reading is a jump no stage makes between
  two samples.  A sample further than `max_jump` from the line through the last two accepted
  ones is held back, and accepted only when the next one confirms it (a real step).
"""

from __future__ import annotations

from enum import Enum

__all__ = ["SampleFilter", "Verdict"]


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
