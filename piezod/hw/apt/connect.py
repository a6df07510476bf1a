"""Opening the two APT devices for the backend, at start and again after one was lost.

Every open runs the whole start-up of piezod.hw.apt.devices (model and serial checked,
settings read back), so a device replugged is the same device or it is refused.  A KPZ101
is taken as it is found: an enabled output stays enabled at its voltage, which is read back
(Kpz101.configure).  Reopening runs on a thread of its own (Reopener).
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Callable

from piezod.hw.apt import codec
from piezod.hw.apt.devices import (AptDeviceError, AptLink, Kpz101, Ksg101, OutputState,
                                   find_port)

__all__ = ["Connector", "Reopener", "expected_serial", "make_link", "RETRY_INTERVAL"]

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

    def _open(self, spec: str, model: str, make):
        """Open, check and configure one device; `make(link)` gives its driver.  The driver
        and what its configure() found."""
        link = make_link(spec, model, self.timeout)
        link.on_frame = self.on_frame
        try:
            link.open()
            dev = make(link)
            found = dev.configure()
        except BaseException:
            link.close()
            raise
        self.notes = sorted(set(self.notes + link.notes))
        return dev, found

    def open_kpz(self) -> tuple[Kpz101, OutputState]:
        """The KPZ101, and its output as found (left as it was: see Kpz101.configure)."""
        return self._open(self.kpz_spec, "KPZ101", lambda link: Kpz101(link, self.voltage_limit))

    def open_ksg(self) -> tuple[Ksg101, float]:
        """The KSG101, and its first reading (m)."""
        ksg, _ = self._open(self.ksg_spec, "KSG101", Ksg101)
        try:
            return ksg, ksg.read()
        except BaseException:
            ksg.link.close()
            raise

    def open(self, model: str) -> tuple[Kpz101 | Ksg101, object]:
        return self.open_kpz() if model == "KPZ101" else self.open_ksg()


class Reopener:
    """Reopens lost devices on a thread of its own (`piezod-apt-connect`), so that the I/O
    thread, which also writes the KPZ101, never waits on an open (0.1 s or more: the start-up
    sequence's purge waits, then its replies).

    The I/O thread asks with `want(model)` when it loses a device, and takes what was opened
    (each device checked against its model and serial, configured, its state read back)
    from `ready()`, a queue; it alone touches a device once it has it.  An attempt is made at
    once, then every RETRY_INTERVAL.  Any exception in an attempt (AptDeviceError; termios.error
    when the device goes again between opening and purging; anything else) is a failed
    attempt: `on_error(model, exc)` hears of those that are not AptDeviceError, and it tries
    again."""

    def __init__(self, connector: Connector,
                 on_error: Callable[[str, BaseException], None] = lambda m, e: None) -> None:
        self.connector = connector
        self.on_error = on_error
        self._want: set[str] = set()
        self._cv = threading.Condition()
        self._ready: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.attempts = 0
        self.last_error: str | None = None        # why the last attempt failed
        self.state = "not started"                # "running", "stopped" or "dead: <reason>"

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="piezod-apt-connect",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop trying; an open under way finishes first (bounded by the link's timeouts)."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread:
            self._thread.join(timeout)
        for _model, dev, _found in self.ready():      # opened too late: closed again
            dev.link.close()

    def want(self, model: str) -> None:
        with self._cv:
            self._want.add(model)
            self._cv.notify_all()

    @property
    def wanted(self) -> set[str]:
        with self._cv:
            return set(self._want)

    def ready(self) -> list[tuple[str, Kpz101 | Ksg101, object]]:
        """What has been opened since the last call: (model, device, what it found)."""
        out = []
        while True:
            try:
                out.append(self._ready.get_nowait())
            except queue.Empty:
                return out

    def _run(self) -> None:
        self.state = "running"
        try:
            self._attempts()
            self.state = "stopped"
        except BaseException as exc:           # a bug: nothing is reopened any more
            self.state = f"dead: {type(exc).__name__}: {exc}"
            log.critical("apt: the reconnecting thread died (%s); restart the daemon", self.state)
            raise

    def _attempts(self) -> None:
        while True:
            with self._cv:
                while not self._want and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                models = sorted(self._want)
            for model in models:
                self.attempts += 1
                try:
                    dev, found = self.connector.open(model)
                except AptDeviceError as exc:
                    if str(exc) != self.last_error:
                        log.info("apt: reopening the %s: %s; trying every %g s", model, exc,
                                 RETRY_INTERVAL)
                    self.last_error = str(exc)
                    continue
                except Exception as exc:          # termios.error, OSError, ValueError, a bug
                    self.last_error = f"{model}: {type(exc).__name__}: {exc}"
                    self.on_error(model, exc)
                    continue
                self.last_error = None
                with self._cv:
                    stop = self._stop
                    self._want.discard(model)
                if stop:
                    dev.link.close()
                    return
                self._ready.put((model, dev, found))
            with self._cv:
                if self._want and not self._stop:
                    self._cv.wait(RETRY_INTERVAL)
