"""What the two APT links can carry per control tick: no serial port needed, so the
configuration's checks can use it without loading pyserial.

Each direction of each link is a wire of its own (the links are full duplex, and the two
devices have a cable each).  Per tick:
- KSG101, host to device: one PZ_REQ_TSG_READING, 6 bytes (0.52 ms at 115200 baud);
- KSG101, device to host: one PZ_GET_TSG_READING, 12 bytes (1.04 ms): the busiest wire;
- KPZ101, host to device: one PZ_SET_OUTPUTVOLTS, 10 bytes (0.87 ms).
The FTDI latency timer adds delay to every reply but carries no bytes: it bounds the rate
only through the pipeline, which keeps at most MAX_IN_FLIGHT requests out, each for a round
trip (wire both ways, the firmware, and up to a whole latency-timer period).  So the bound is
the smaller of what the busiest wire carries and MAX_IN_FLIGHT round trips a tick.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["LinkBudget", "MAX_IN_FLIGHT", "FIRMWARE_GUESS"]

MAX_IN_FLIGHT = 2            # KSG101 requests out at once (the device answers in order)
FIRMWARE_GUESS = 0.3e-3      # s from a request's last byte to its reply's first: undocumented;
                             # the emulator's default (--firmware-delay)


@dataclass
class LinkBudget:
    """What the two links can carry per control tick, from bytes on the wire and latency."""

    baud: float = 115200.0
    latency_timer: float = 1e-3      # FTDI latency timer, s
    firmware: float = FIRMWARE_GUESS  # the KSG101's response time, s (a guess)

    # per tick: KSG101 REQ_TSG_READING (6) + GET_TSG_READING (12); KPZ101 SET_OUTPUTVOLTS (10)
    KSG_OUT, KSG_IN, KPZ_OUT = 6, 12, 10

    @property
    def byte_time(self) -> float:
        """s a byte takes on the wire: 10 bits (8N1)."""
        return 10.0 / self.baud

    @property
    def ksg_request_wire(self) -> float:
        """s: PZ_REQ_TSG_READING on the wire."""
        return self.KSG_OUT * self.byte_time

    @property
    def ksg_reply_wire(self) -> float:
        """s: PZ_GET_TSG_READING on the wire."""
        return self.KSG_IN * self.byte_time

    @property
    def ksg_round_trip(self) -> float:
        """The longest round trip the link itself makes, s: request out, the firmware, the
        reply back, and a whole latency-timer period (the most a reply waits for it)."""
        return (self.KSG_OUT + self.KSG_IN) * self.byte_time + self.firmware + self.latency_timer

    @property
    def kpz_wire(self) -> float:
        """s: PZ_SET_OUTPUTVOLTS on the wire."""
        return self.KPZ_OUT * self.byte_time

    @property
    def wire_rate(self) -> float:
        """Hz: one tick's bytes on the busiest wire (the KSG101's replies)."""
        return 1.0 / max(self.ksg_reply_wire, self.ksg_request_wire, self.kpz_wire)

    @property
    def pipeline_rate(self) -> float:
        """Hz: MAX_IN_FLIGHT requests out at once, each out for the longest round trip."""
        return MAX_IN_FLIGHT / self.ksg_round_trip

    @property
    def max_rate(self) -> float:
        """Hz: the smaller of the busiest wire's bound and the pipeline's."""
        return min(self.wire_rate, self.pipeline_rate)

    def check(self, rate: float) -> None:
        from piezod.hw.apt.devices import AptDeviceError

        if rate > self.max_rate:
            raise AptDeviceError(
                f"the APT links cannot carry {rate:g} Hz: at most {MAX_IN_FLIGHT} KSG101 "
                f"readings are asked for at once, each out for a round trip of "
                f"{self.ksg_round_trip * 1e3:.2f} ms ({self.KSG_OUT + self.KSG_IN} bytes at "
                f"{self.baud:g} baud, the firmware's {self.firmware * 1e3:g} ms and the "
                f"{self.latency_timer * 1e3:g} ms latency timer), and the replies' wire carries "
                f"{self.wire_rate:.0f} a second, so at most {self.max_rate:.0f} Hz")
