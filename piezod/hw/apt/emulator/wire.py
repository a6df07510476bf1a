"""The emulated cables: one pseudo-terminal per device, bytes timed at the baud rate in each
direction, the FTDI latency timer on the way to the host, and the schedule of bytes due out.

The latency timer, as an FTDI chip runs it: a timer of its own that fires every period
(from when the port was opened), and sends what the chip holds when it fires ("periodic",
the default); a reply then waits anything from 0 to a whole period.  "fixed": every reply
waits a whole period (the worst case, as the emulator had it before).
"""

from __future__ import annotations

import heapq
import math
import os
import time
import tty
from pathlib import Path
from typing import Callable, Iterator

from piezod.hw.apt.codec import Parser

__all__ = ["Port", "ftdi_delivery", "Schedule", "FTDI_PACKET", "LATENCY_MODES"]

FTDI_PACKET = 62       # payload bytes in an FTDI USB packet
LATENCY_MODES = ("periodic", "fixed")


def ftdi_delivery(end: float, n: int, latency_timer: float, mode: str = "fixed",
                  phase: float = 0.0) -> float:
    """When n bytes whose last left the device at `end` (s) reach the host: an FTDI chip
    sends a packet when it holds FTDI_PACKET bytes, or when its latency timer fires: in
    "periodic" mode at phase + m * latency_timer, the first such instant at or after `end`;
    in "fixed" mode a whole latency_timer after `end`."""
    if not n % FTDI_PACKET:
        return end
    if mode == "periodic":
        m = math.ceil((end - phase) / latency_timer)
        return phase + m * latency_timer
    return end + latency_timer


class Port:
    """One device's pty (the host opens `path`), its parser and when each direction of the
    wire is next free."""

    def __init__(self) -> None:
        self.master: int | None = None
        self.slave: int | None = None
        self.pts = ""
        self.link: Path | None = None        # a stable symlink to pts, when asked for
        self.parser = Parser()
        self.rx_free = 0.0                   # host -> device
        self.tx_free = 0.0                   # device -> host
        self.opened = 0.0                    # s (monotonic): the latency timer's phase

    @property
    def path(self) -> str:
        return str(self.link) if self.link else self.pts

    @property
    def is_open(self) -> bool:
        return self.master is not None

    def open(self, link_dir: Path | None, name: str) -> None:
        """A fresh pty (raw, non-blocking), with link_dir/name pointing at it if link_dir."""
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.pts = os.ttyname(self.slave)
        self.parser = Parser()
        self.rx_free = self.tx_free = 0.0
        self.opened = time.monotonic()
        if link_dir:
            link_dir.mkdir(parents=True, exist_ok=True)
            self.link = link_dir / name
            tmp = link_dir / f".{name}.tmp"
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            tmp.symlink_to(self.pts)
            os.replace(tmp, self.link)

    def close(self) -> None:
        """Both ends closed and the symlink gone: the cable pulled."""
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None
        if self.link and (self.link.is_symlink() or self.link.exists()):
            self.link.unlink()

    def read(self) -> bytes | None:
        """What the host wrote; None when nobody has the slave open (EIO)."""
        assert self.master is not None
        try:
            return os.read(self.master, 4096)
        except OSError:
            return None

    def write(self, data: bytes) -> None:
        if self.master is not None:
            try:
                os.write(self.master, data)
            except OSError:
                pass

    def received(self, now: float, n: int, byte_time: float) -> float:
        """When n bytes read at `now` finished arriving: one wire time after the link was free."""
        done = max(now, self.rx_free) + n * byte_time
        self.rx_free = done
        return done

    def transmit(self, ready: float, n: int, byte_time: float) -> float:
        """When n bytes the device has ready at `ready` have left it (they queue behind
        what is still on the wire)."""
        end = max(ready, self.tx_free) + n * byte_time
        self.tx_free = end
        return end


class Schedule:
    """Bytes due out on a port at a time, in time order (ties: in the order pushed)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Port, bytes]] = []
        self._order = 0

    def push(self, t: float, port: Port, data: bytes) -> None:
        self._order += 1
        heapq.heappush(self._heap, (t, self._order, port, data))

    def timeout(self, now: float, longest: float) -> float:
        """How long to wait for the next event, at most `longest`."""
        if not self._heap:
            return longest
        return max(0.0, min(longest, self._heap[0][0] - now))

    def due(self, clock: Callable[[], float]) -> Iterator[tuple[Port, bytes]]:
        """The events due by clock(), taken off one at a time (the clock read before each)."""
        while self._heap and self._heap[0][0] <= clock():
            _, _, port, data = heapq.heappop(self._heap)
            yield port, data
