"""The motor record's alarms and status bits, as plain data (no caproto).

An axis has up to three reasons for an alarm at once; the record shows the worst:
- `comm`: the daemon does not answer (INVALID, COMM);
- `fault`: the daemon's loop is in fault (INVALID, STATE);
- `move`: the last move did not succeed: refused (MAJOR, WRITE), stopped or superseded by a
  stop part-way (MAJOR, STATE), not on target in time (MAJOR, TIMEOUT).
A move accepted clears `move`; `fault` clears when the daemon leaves the fault state, `comm`
when it answers again.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Sev", "Stat", "worst", "msta", "REFUSED", "STOPPED", "TIMED_OUT", "FAULT", "COMM",
           "NONE", "MSTA"]


class Sev(IntEnum):          # menuAlarmSevr
    NO_ALARM = 0
    MINOR = 1
    MAJOR = 2
    INVALID = 3


class Stat(IntEnum):         # menuAlarmStat (the ones used)
    NO_ALARM = 0
    WRITE = 2
    STATE = 7
    COMM = 9
    TIMEOUT = 10


NONE = (Sev.NO_ALARM, Stat.NO_ALARM)
REFUSED = (Sev.MAJOR, Stat.WRITE)
STOPPED = (Sev.MAJOR, Stat.STATE)
TIMED_OUT = (Sev.MAJOR, Stat.TIMEOUT)
FAULT = (Sev.INVALID, Stat.STATE)
COMM = (Sev.INVALID, Stat.COMM)
_RANK = {COMM: 2, FAULT: 1}  # at equal severity, these come first


def worst(alarms: dict[str, tuple[Sev, Stat]]) -> tuple[Sev, Stat]:
    """The alarm to show of those in force."""
    if not alarms:
        return NONE
    return max(alarms.values(), key=lambda a: (a[0], _RANK.get(a, 0)))


class MSTA(IntEnum):         # the motor record's MSTA bits (value = 1 << bit)
    DIRECTION = 1 << 0       # last direction: 1 positive
    DONE = 1 << 1
    PLUS_LS = 1 << 2
    HOMELS = 1 << 3
    POSITION = 1 << 5        # closed-loop position control
    SLIP_STALL = 1 << 6
    HOME = 1 << 7
    PRESENT = 1 << 8         # encoder (position sensor) present
    PROBLEM = 1 << 9
    MOVING = 1 << 10
    GAIN_SUPPORT = 1 << 11
    COMM_ERR = 1 << 12
    MINUS_LS = 1 << 13
    HOMED = 1 << 14


def msta(*, positive: bool, done: bool, closed_loop: bool, problem: bool, moving: bool,
         comm_err: bool) -> int:
    bits = MSTA.PRESENT
    for flag, bit in ((positive, MSTA.DIRECTION), (done, MSTA.DONE),
                      (closed_loop, MSTA.POSITION), (problem, MSTA.PROBLEM),
                      (moving, MSTA.MOVING), (comm_err, MSTA.COMM_ERR)):
        if flag:
            bits |= bit
    return int(bits)
