"""Opening the two APT devices for the backend, at start and again after one was lost.

Every open runs the whole start-up of piezod.hw.apt.devices (model and serial checked,
settings read back), so a device replugged is the same device or it is refused.
"""

from __future__ import annotations

import logging
from typing import Callable

from piezod.hw.apt import codec
from piezod.hw.apt.devices import AptLink, Kpz101, Ksg101, find_port

__all__ = ["Connector", "expected_serial", "make_link"]

log = logging.getLogger("piezod.hw.apt")

RETRY_INTERVAL = 0.5      # s between attempts to reopen a lost device


def expected_serial(spec: str) -> int | None:
    """The serial a device must report: the configured one, or the one a stable link names
    (/dev/thorlabs/<serial>, as the udev rule makes them)."""
    name = spec.rstrip("/").rsplit("/", 1)[-1]
    return int(name) if len(name) == 8 and name.isdigit() else None


def make_link(spec: str, model: str, timeout: float) -> AptLink:
    """The link for a configured path or serial, not yet open."""
    return AptLink(find_port(spec, model), model, expected_serial(spec), timeout)


class Connector:
    """Opens, checks and configures each device; `notes` collects what the links noted
    (no modem-control lines, the latency timer)."""

    def __init__(self, kpz_spec: str, ksg_spec: str, voltage_limit: float, timeout: float,
                 on_frame: Callable[[codec.Frame], None]) -> None:
        self.kpz_spec, self.ksg_spec = kpz_spec, ksg_spec
        self.voltage_limit, self.timeout = voltage_limit, timeout
        self.on_frame = on_frame
        self.notes: list[str] = []
        self.next_retry = 0.0

    def _open(self, spec: str, model: str, make):
        """Open, check and configure one device; `make(link)` gives its driver."""
        link = make_link(spec, model, self.timeout)
        link.on_frame = self.on_frame
        try:
            link.open()
            dev = make(link)
            dev.configure()
        except Exception:
            link.close()
            raise
        self.notes = sorted(set(self.notes + link.notes))
        return dev

    def open_kpz(self) -> Kpz101:
        return self._open(self.kpz_spec, "KPZ101", lambda link: Kpz101(link, self.voltage_limit))

    def open_ksg(self) -> Ksg101:
        return self._open(self.ksg_spec, "KSG101", Ksg101)

    def open_both(self) -> tuple[Kpz101, Ksg101]:
        kpz = self.open_kpz()
        try:
            return kpz, self.open_ksg()
        except Exception:
            kpz.link.close()
            raise

    def reopen_kpz(self) -> Kpz101:
        """A lost KPZ101 back at 0 V with its output disabled."""
        kpz = self.open_kpz()
        try:
            kpz.link.send(codec.set_output_volts(0))
            kpz.enable(False)
        except Exception:
            kpz.link.close()
            raise
        return kpz

    def reopen_ksg(self) -> tuple[Ksg101, float]:
        """A lost KSG101 back, and its first reading (m)."""
        ksg = self.open_ksg()
        try:
            return ksg, ksg.read()
        except Exception:
            ksg.link.close()
            raise

    def due(self, now: float) -> bool:
        """Whether to try again now (time.monotonic()); at most every RETRY_INTERVAL."""
        if now < self.next_retry:
            return False
        self.next_retry = now + RETRY_INTERVAL
        return True
