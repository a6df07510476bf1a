"""`Emulator`: the two devices on their ptys, served from one thread.

Link realism: every frame takes its wire time at the baud rate in each direction, the device
answers after a firmware delay, and a reply reaches the host only when the FTDI latency timer
fires (wire.py).  Faults can be injected at any time (`inject`, faults.py).
"""

from __future__ import annotations

import os
import random
import select
import threading
import time
from pathlib import Path

import numpy as np

from piezod.hw.apt import codec
from piezod.hw.apt.codec import Frame
from piezod.hw.apt.emulator import faults
from piezod.hw.apt.emulator.devices import DEFAULT_SERIALS, Device, KpzDevice, KsgDevice, Stage
from piezod.hw.apt.emulator.faults import LinkOptions
from piezod.hw.apt.emulator.wire import Schedule, ftdi_delivery

__all__ = ["Emulator"]

UPDATE_INTERVAL = 0.1          # s between status updates while a device sends them
IDLE_WAIT = 0.05               # s: the longest the thread sleeps without an event


class Emulator:
    """The devices and the plant behind them; `start()` serves them from a thread."""

    def __init__(self, kpz_serial: int = DEFAULT_SERIALS["KPZ101"],
                 ksg_serial: int = DEFAULT_SERIALS["KSG101"],
                 plant: str = "pk4fyc2", noise: float = 2e-9, seed: int = 0,
                 max_travel: float = 40e-6, link_dir: str | os.PathLike | None = None,
                 opts: LinkOptions | None = None, plant_rate: float = 10000.0) -> None:
        for s, model in ((kpz_serial, "KPZ101"), (ksg_serial, "KSG101")):
            if not codec.serial_matches(s, model):
                raise ValueError(f"serial {s} must have 8 digits starting "
                                 f"{codec.SERIAL_PREFIX[model]}")
        base = opts or LinkOptions()
        self.schedule = Schedule()
        self.stage = Stage(plant, noise, seed, plant_rate)
        self.kpz = KpzDevice(kpz_serial, self.stage, self.schedule, LinkOptions(**vars(base)))
        self.ksg = KsgDevice(ksg_serial, self.stage, self.schedule, LinkOptions(**vars(base)),
                             max_travel=max_travel)
        self.devices: list[Device] = [self.kpz, self.ksg]
        for d in self.devices:
            d.rng = random.Random(f"{seed}/{d.model}")
        self.link_dir = Path(link_dir) if link_dir else None
        self._lock = threading.RLock()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()
        for d in self.devices:
            d.port.open(self.link_dir, str(d.serial))

    def lines(self) -> list[str]:
        return [f"{d.model} {d.serial} {d.port.path}" for d in self.devices]

    # ------------------------------------------------------------------ replies
    def _reply(self, d: Device, now: float, data: bytes) -> None:
        """A reply on its way: faults, then the firmware delay, the wire, the latency timer."""
        o = d.opts
        sent = faults.as_sent(o, d.rng, data)
        if sent is None:
            return
        end = d.port.transmit(now + o.firmware_delay + o.extra_delay, len(sent), o.byte_time)
        self.schedule.push(ftdi_delivery(end, len(sent), o.latency_timer, o.latency_mode,
                                         d.port.opened), d.port, sent)

    def _handle(self, d: Device, f: Frame, now: float) -> None:
        reply = d.handle(f, now)
        if reply is not None:
            d.replies += 1
            self._reply(d, now, reply)
        if d.opts.flap and f.msg_id == codec.MsgId.HW_STOP_UPDATEMSGS:
            d.opts.flap = False
            self.unplug(d)

    # ------------------------------------------------------------------ faults
    def inject(self, what: str, device: str = "both", value: float | None = None) -> str:
        """drop P | corrupt P | delay S | stuck 0/1 | silent 0/1 | unrequested 0/1 |
        garbage N | unplug | replug, on 'kpz', 'ksg' or 'both'."""
        with self._lock:
            devs = {"kpz": [self.kpz], "ksg": [self.ksg], "both": self.devices}.get(device)
            if devs is None:
                raise ValueError(f"device {device!r}: kpz, ksg or both")
            for d in devs:
                faults.inject(self, d, what, value)
            os.write(self._wake_w, b"x")
        return f"{what} {device} {'' if value is None else value}".strip()

    def unplug(self, d: Device) -> None:
        d.port.close()
        d.unplugs += 1

    # ------------------------------------------------------------------ queries
    def output_log(self) -> list[tuple[float, str, float, bool, float]]:
        """The KPZ101's output events so far (KpzDevice.output_log)."""
        with self._lock:
            return list(self.kpz.output_log)

    def samples(self, n: int | None = None) -> list[tuple[float, int, float]]:
        """The KSG101's last n readings (all kept if None): (t s monotonic, when it was
        taken; the reading code; the true position then, m) (KsgDevice.samples)."""
        with self._lock:
            out = list(self.ksg.samples)
        return out if n is None else out[len(out) - min(n, len(out)):]

    def truth(self, seconds: float) -> tuple[np.ndarray, np.ndarray]:
        """The stage's true position (m) at every plant step (10 kHz) of the last `seconds`,
        in the KSG101's frame (less its zero), and each step's instant (s, monotonic)."""
        with self._lock:
            t, x = self.stage.truth(seconds)
            return t, x - self.ksg.zero_offset

    def state(self) -> dict:
        """What each device is doing: plugged in, unplugs so far, requests; the KPZ101's
        output (enabled, volts out V, volts set V, mode, input source, limit V)."""
        with self._lock:
            k = self.kpz
            return {
                "kpz": {"plugged": k.port.is_open, "unplugs": k.unplugs,
                        "requests": k.requests, "enabled": k.enabled, "volts": k.volts,
                        "volts_set": codec.code_to_volts(k.code, k.voltage_limit),
                        "mode": k.mode, "input_src": k.input_src,
                        "voltage_limit": k.voltage_limit},
                "ksg": {"plugged": self.ksg.port.is_open, "unplugs": self.ksg.unplugs,
                        "requests": self.ksg.requests},
            }

    def replug(self, d: Device) -> None:
        if not d.port.is_open:
            d.port.open(self.link_dir, str(d.serial))

    # ------------------------------------------------------------------ serving
    def start(self) -> None:
        self._thread = threading.Thread(target=self.serve, name="apt-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop = True
        os.write(self._wake_w, b"x")
        if self._thread:
            self._thread.join(2.0)
        for d in self.devices:
            d.port.close()

    def serve(self) -> None:
        while not self._stop:
            with self._lock:
                fds = {d.port.master: d for d in self.devices if d.port.is_open}
                timeout = self.schedule.timeout(time.monotonic(), IDLE_WAIT)
            r, _, _ = select.select([*fds, self._wake_r], [], [], timeout)
            now = time.monotonic()
            with self._lock:
                if self._wake_r in r:
                    os.read(self._wake_r, 1024)
                for fd in r:
                    d = fds.get(fd)
                    if d is not None and d.port.master == fd:
                        self._receive(d, now)
                for port, data in self.schedule.due(time.monotonic):
                    port.write(data)
                self._send_updates(now)

    def _receive(self, d: Device, now: float) -> None:
        """What the host wrote, handled when its last byte has crossed the wire."""
        data = d.port.read()
        if data is None:
            return
        done = d.port.received(now, len(data), d.opts.byte_time)
        for f in d.port.parser.feed(data):
            self._handle(d, f, done)
            if not d.port.is_open:             # pulled (flap): the rest is lost
                return

    def _send_updates(self, now: float) -> None:
        for d in self.devices:
            if d.updates and d.port.is_open and now - d.last_update >= UPDATE_INTERVAL:
                d.last_update = now
                self._reply(d, now, d.status())
