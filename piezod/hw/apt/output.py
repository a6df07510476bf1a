"""When the KPZ101's high-voltage output is enabled, and what it is at.

The output is enabled when the loop starts running (never while faulted), and disabled when
the loop, not running, has brought it to the safe voltage, if that is 0 V: a disabled KPZ101
outputs 0 V, so disabling it at a safe voltage above 0 would step it there.  Such a safe
voltage is held with the output enabled (idle, fault, and after the daemon has stopped).  After every write and every
enable or disable, `post(u)` gets the voltage the output is now at (V): the voltage written
with the output enabled; 0 V with it disabled (a disabled KPZ101 outputs 0 V whatever voltage
is set, as the emulator models it; docs/apt.md).  The backend posts it to the loop
(Mailbox.post_actual), which outside closed loop takes each posting once and ramps from it;
with the output disabled the posting is held (taken at every tick), so the loop's own voltage
stays at the 0 V the output is at, and a loop that closes starts from there (bumpless).

Outside closed loop, with the output enabled, a write is also kept within one ramp step
(`ramp_step`, V: the loop's ramp rate times its period) of the voltage the output is at.  The
loop goes on ramping from its own voltage between postings, so after writes skipped (the I/O
thread late by a tick or more, or started after the loop) its voltage can be several steps
past the device's; the write then moves one step, and the posting brings the loop back to
it.  The output so never moves more than a ramp step a write, whatever the I/O thread's
timing.  In closed loop the voltage is written as the loop computed it (its envelope bounds
each tick), but never more than one tick of the slew limit (`slew_step`, V: the envelope's
slew times the period) from the last voltage written: after a write skipped (the I/O thread
late) the output follows the loop a tick behind until it catches up, instead of moving two ticks'
worth at once.  Enabling is such a write too, from the voltage the output is at (0 V: it was
disabled), whatever voltage the loop had ramped its own to meanwhile.  So every write, in
every state, moves the KPZ101 at most one tick of the slew limit, whatever the I/O thread's
timing.
"""

from __future__ import annotations

import time
from typing import Callable

from piezod.hw.apt.devices import Kpz101, OutputState

__all__ = ["HvOutput"]


class HvOutput:
    def __init__(self, voltage_limit: float, safe_u: float,
                 post: Callable[[float, bool], None] = lambda u, held=False: None,
                 ramp_step: float = float("inf"), slew_step: float = float("inf")) -> None:
        self.voltage_limit, self.safe_u = voltage_limit, safe_u
        self.post = post
        self.on = False                    # as last commanded (or found at start)
        self.volts = 0.0                   # V the output is at, as last written or read back
        self.ramp_step = ramp_step         # V a write outside closed loop (ramp rate x period)
        self.slew_step = slew_step         # V a write in closed loop (slew limit x period)

    def clip(self, u: float) -> float:
        return min(max(u, 0.0), self.voltage_limit)

    def _within(self, u: float, step: float) -> float:
        """u, kept within `step` (V) of the voltage the output is at."""
        return min(max(u, self.volts - step), self.volts + step)

    def _at(self, u: float) -> None:
        # held while disabled: the output is at 0 V whatever is written, so the loop's own
        # voltage stays there (and a loop that closes starts from it: bumpless)
        self.volts = u
        self.post(u, not self.on)

    def found(self, state: OutputState) -> None:
        """The output as read back from a device just (re)opened."""
        self.on = state.enabled
        self._at(state.volts if state.enabled else 0.0)

    def lost(self) -> None:
        """The link went: the device holds what it had, unknown until it is read back.
        Nothing is posted, so the loop goes on ramping from the last voltage it was told."""
        self.on = False

    def drive(self, kpz: Kpz101, u: float, new: bool, running: bool, faulted: bool) -> bool:
        """One tick's voltage out (sent when `new`); enabled when the loop starts running
        (never while faulted), disabled when it is stopped with the output at the safe
        voltage (as written: `u` itself may be further on).  Whether a voltage was written."""
        u = self.clip(u)
        if running and not self.on and not faulted:
            # from the voltage the output is at (0 V while disabled), at most a tick of the
            # slew limit: the loop's own voltage may be ramps ahead of the device's (it ramps
            # between postings, and the I/O thread may have been late for several ticks)
            u = self._within(u, self.slew_step)
            # posted, no longer held, before the enable goes out: a loop that stops meanwhile
            # ramps from it to the safe voltage, never takes the disabled 0 V as where it ends
            self.on = True
            self._at(u)
            kpz.link.send(kpz.set_volts_bytes(u))
            kpz.enable(True)
            return True                  # this tick's write (the next moves on from it)
        if new:
            if self.on and not running:
                step = self.ramp_step
            elif self.on:
                step = self.slew_step
            else:
                step = float("inf")
            u = self._within(u, step)
            kpz.link.send(kpz.set_volts_bytes(u))
            self._at(u if self.on else 0.0)
        if self.on and not running and self.volts <= min(self.safe_u, 0.0) + 1e-6:
            kpz.enable(False)
            self.on = False
            self._at(0.0)
        return new

    def ramp_down(self, kpz: Kpz101, rate: float, period: float,
                  sleep: Callable[[float], None] = time.sleep) -> None:
        """Without the loop (stopped, never started, or its I/O thread dead): an enabled
        output from the voltage last written to the safe voltage at `rate` (V/s), a step
        every `period` (s), then disabled if that is 0 V (else held there, enabled:
        disabling would step it to 0 V).  From below too: an output the loop enabled just
        before it stopped (the I/O thread late) may be short of a safe voltage above 0 V.
        Blocks for as long as the ramp takes (nothing to ramp when the loop has brought it
        there)."""
        if self.on:
            u = self.volts
            step = rate * period                                          # V
            while abs(u - self.safe_u) > 1e-9:
                u = (max(self.safe_u, u - step) if u > self.safe_u
                     else min(self.safe_u, u + step))
                kpz.link.send(kpz.set_volts_bytes(self.clip(u)))
                self._at(u)
                sleep(period)
            if self.safe_u > 1e-6:
                return                   # held at the safe voltage, enabled
        kpz.enable(False)
        self.on = False
        self._at(0.0)
