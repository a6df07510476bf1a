"""What the two APT links can carry per control tick: no serial port needed, so the
configuration's checks can use it without loading pyserial."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["LinkBudget"]


@dataclass
class LinkBudget:
    """What the two links can carry per control tick, from bytes on the wire and latency."""

    baud: float = 115200.0
    latency_timer: float = 1e-3      # FTDI latency timer, s

    # per tick: KSG101 REQ_TSG_READING (6) + GET_TSG_READING (12); KPZ101 SET_OUTPUTVOLTS (10)
    KSG_OUT, KSG_IN, KPZ_OUT = 6, 12, 10

    @property
    def byte_time(self) -> float:
        return 10.0 / self.baud

    @property
    def ksg_round_trip(self) -> float:
        """Request out, reply back, and the latency timer the reply waits for, s."""
        return (self.KSG_OUT + self.KSG_IN) * self.byte_time + self.latency_timer

    @property
    def kpz_wire(self) -> float:
        return self.KPZ_OUT * self.byte_time

    @property
    def max_rate(self) -> float:
        """Hz: one sample per tick on the busier link (the two links run in parallel)."""
        return 1.0 / max(self.ksg_round_trip, self.kpz_wire)

    def check(self, rate: float) -> None:
        from piezod.hw.apt.devices import AptDeviceError

        if rate > self.max_rate:
            raise AptDeviceError(
                f"the APT links cannot carry {rate:g} Hz: each tick needs "
                f"{self.KSG_OUT + self.KSG_IN} bytes on the KSG101 link "
                f"({(self.KSG_OUT + self.KSG_IN) * self.byte_time * 1e3:.2f} ms at {self.baud:g} "
                f"baud) plus the {self.latency_timer * 1e3:g} ms latency timer, so at most "
                f"{self.max_rate:.0f} Hz")
