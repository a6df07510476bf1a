"""The KPZ101's high-voltage output policy: on only while the loop runs without a backend
fault, or while it ramps down to the safe voltage; off once it is there."""

from __future__ import annotations

from piezod.hw.apt.devices import Kpz101

__all__ = ["HvOutput"]


class HvOutput:
    def __init__(self, voltage_limit: float, safe_u: float) -> None:
        self.voltage_limit, self.safe_u = voltage_limit, safe_u
        self.on = False                    # as last commanded (or found at start)

    def clip(self, u: float) -> float:
        return min(max(u, 0.0), self.voltage_limit)

    def drive(self, kpz: Kpz101, u: float, new: bool, running: bool, faulted: bool) -> bool:
        """One tick's voltage out (sent when `new`); enabled when the loop starts running
        (never while faulted), disabled when it is stopped at the safe voltage.  Whether a
        voltage was written."""
        u = self.clip(u)
        if running and not self.on and not faulted:
            kpz.link.send(kpz.set_volts_bytes(u))
            kpz.enable(True)
            self.on = True
        if new:
            kpz.link.send(kpz.set_volts_bytes(u))
        if self.on and not running and u <= self.safe_u + 1e-6:
            kpz.enable(False)
            self.on = False
        return new

    def shut(self, kpz: Kpz101, u: float) -> None:
        """The last (safe) voltage out and the output disabled, at shutdown."""
        kpz.link.send(kpz.set_volts_bytes(self.clip(u)))
        kpz.enable(False)
        self.on = False
