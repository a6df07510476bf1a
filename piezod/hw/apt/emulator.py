"""A simulated KPZ101 + KSG101 pair speaking APT byte for byte on pseudo-terminals.

One pty per device, like two USB cables.  The KPZ101's output voltage drives the C plant,
which advances in wall-clock time; the KSG101 reports the plant's position as a gauge
reading (i16 fraction of its max travel, so quantised to max_travel / 32767, with the plant's
sensor noise).

Link realism: every frame takes its wire time at the baud rate in each direction, the device
answers after a firmware delay, and a reply reaches the host only when the FTDI latency timer
fires.  Faults can be injected at any time (`Emulator.inject`, or lines on stdin when run as
`piezod emulate`): dropped replies, corrupted bytes, delayed replies, unrequested frames, a
stuck reading, a device that stops answering, garbage bytes, unplug and replug.

A pseudo-terminal has no modem-control lines, so RTS/CTS ioctls fail on it with ENOTTY; the
drivers tolerate that and say so.
"""

from __future__ import annotations

import heapq
import os
import random
import select
import sys
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piezod import core
from piezod.hw.apt import codec
from piezod.hw.apt.codec import USB_UNIT, MsgId, Frame, Parser
from piezod.params import PlantOptions, load_preset

__all__ = ["LinkOptions", "Emulator", "main"]


@dataclass
class LinkOptions:
    baud: float = 115200.0
    latency_timer: float = 1e-3       # FTDI latency timer, s (1-16 ms)
    firmware_delay: float = 0.3e-3    # from a whole request to the start of the reply, s
    # fault injection
    drop: float = 0.0                 # probability of dropping a reply
    corrupt: float = 0.0              # probability of one corrupted byte in a reply
    extra_delay: float = 0.0          # added to every reply, s
    unrequested: bool = True          # GET_INPUTVOLTSSRC some time after an enable (pitfall 1)
    stuck: bool = False               # the gauge reading stops changing
    silent: bool = False              # the device stops answering

    @property
    def byte_time(self) -> float:
        return 10.0 / self.baud           # 8N1: ten bits a byte


@dataclass
class Device:
    model: str                        # "KPZ101" or "KSG101"
    serial: int
    firmware: tuple[int, int, int] = (1, 0, 3)
    opts: LinkOptions = field(default_factory=LinkOptions)
    master: int | None = None
    slave: int | None = None
    pts: str = ""
    link: Path | None = None
    parser: Parser = field(default_factory=Parser)
    rx_free: float = 0.0              # when the host->device wire is next free
    tx_free: float = 0.0
    requests: int = 0
    replies: int = 0
    updates: bool = False
    # fault injection draws from the device's own generator, seeded from the emulator's seed,
    # so a run with the same --seed corrupts and drops the same replies
    rng: random.Random = field(default_factory=random.Random)

    @property
    def path(self) -> str:
        return str(self.link) if self.link else self.pts


class Emulator:
    """The devices and the plant behind them; `start()` serves them from a thread."""

    def __init__(self, kpz_serial: int = 29000001, ksg_serial: int = 59000001,
                 plant: str = "pk4fyc2", noise: float = 2e-9, seed: int = 0,
                 max_travel: float = 40e-6, link_dir: str | os.PathLike | None = None,
                 opts: LinkOptions | None = None, plant_rate: float = 10000.0) -> None:
        for s, pre in ((kpz_serial, 29), (ksg_serial, 59)):
            if s // 1000000 != pre:
                raise ValueError(f"serial {s} must have 8 digits starting {pre}")
        base = opts or LinkOptions()
        self.kpz = Device("KPZ101", kpz_serial, opts=LinkOptions(**vars(base)))
        self.ksg = Device("KSG101", ksg_serial, opts=LinkOptions(**vars(base)))
        self.devices = [self.kpz, self.ksg]
        for d in self.devices:
            d.rng = random.Random(f"{seed}/{d.model}")
        self.link_dir = Path(link_dir) if link_dir else None
        self.max_travel = max_travel           # m (KSG101 PZ_GET_MAXTRAVEL, 100 nm units)
        self.voltage_limit = 150.0             # V
        self.code = 0                          # KPZ101 output code
        self.enabled = False
        self.mode = 1                          # open loop
        self.input_src = 1
        self.display_mode = 1
        self.zero_offset = 0.0                 # m, set by PZ_SET_ZERO
        self.stuck_reading: int | None = None
        preset = load_preset(plant)
        self.plant_rate = plant_rate
        x0 = core.curve_eval(preset.plant.curve, 0.0)
        self.plant = core.Plant(preset.plant, PlantOptions(noise_rms=noise), plant_rate,
                                x0=x0, seed=seed)
        self.t0 = time.monotonic()
        self.events: list[tuple[float, int, int, bytes]] = []   # (time, order, device index, bytes)
        self._order = 0
        self._lock = threading.RLock()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()
        for d in self.devices:
            self._open(d)

    # ------------------------------------------------------------------ ptys
    def _open(self, d: Device) -> None:
        d.master, d.slave = os.openpty()
        tty.setraw(d.master)
        tty.setraw(d.slave)
        os.set_blocking(d.master, False)
        d.pts = os.ttyname(d.slave)
        d.parser = Parser()
        if self.link_dir:
            self.link_dir.mkdir(parents=True, exist_ok=True)
            d.link = self.link_dir / str(d.serial)
            tmp = self.link_dir / f".{d.serial}.tmp"
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            tmp.symlink_to(d.pts)
            os.replace(tmp, d.link)

    def _close(self, d: Device) -> None:
        for fd in (d.master, d.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        d.master = d.slave = None
        if d.link and (d.link.is_symlink() or d.link.exists()):
            d.link.unlink()

    def lines(self) -> list[str]:
        return [f"{d.model} {d.serial} {d.path}" for d in self.devices]

    # ------------------------------------------------------------------ plant
    @property
    def volts(self) -> float:
        return codec.code_to_volts(self.code, self.voltage_limit) if self.enabled else 0.0

    def _advance(self, now: float) -> None:
        """Bring the plant up to `now` under the voltage held since the last change."""
        n = int((now - self.t0) * self.plant_rate) - int(round(self.plant.t * self.plant_rate))
        if n > 0:
            core.run_open_loop(self.plant, np.full(n, self.volts))

    def position(self, now: float) -> float:
        self._advance(now)
        return self.plant.measure() - self.zero_offset

    # ------------------------------------------------------------------ devices
    def _reply(self, d: Device, now: float, data: bytes) -> None:
        o = d.opts
        if o.silent:
            return
        if o.drop and d.rng.random() < o.drop:
            return
        if o.corrupt and d.rng.random() < o.corrupt:
            b = bytearray(data)
            i = d.rng.randrange(len(b))
            b[i] ^= 1 << d.rng.randrange(8)
            data = bytes(b)
        start = max(now + o.firmware_delay + o.extra_delay, d.tx_free)
        end = start + len(data) * o.byte_time
        d.tx_free = end
        # FTDI: a packet leaves when 62 bytes are buffered or the latency timer fires
        deliver = end + (o.latency_timer if len(data) % 62 else 0.0)
        self._schedule(deliver, d, data)

    def _schedule(self, t: float, d: Device, data: bytes) -> None:
        self._order += 1
        heapq.heappush(self.events, (t, self._order, self.devices.index(d), data))

    def _status(self, d: Device) -> bytes:
        bits = 0x1 | 0x100 | 0x20000000 | (0x80000000 if self.enabled else 0) | 0x10
        pos = 0
        if d is self.ksg:
            pos = max(0, min(65535, int(self.position(time.monotonic()) / self.max_travel * 65535)))
        return codec.pack(MsgId.PZ_GET_PZSTATUSUPDATE, self.code if d is self.kpz else 0, pos,
                          bits, to_host=True)

    def _handle(self, d: Device, f: Frame, now: float) -> None:
        d.requests += 1
        m = f.msg_id
        if f.dest not in (USB_UNIT, 0x11):
            return                                   # not addressed to us
        def rep(b: bytes) -> None:
            d.replies += 1
            self._reply(d, now, b)
        if m == MsgId.HW_REQ_INFO:
            hw_type = 16
            rep(codec.encode_hw_info(codec.HwInfo(
                d.serial, d.model, hw_type, d.firmware,
                f"piezod emulated {d.model}", 1, 0, 1)))
        elif m == MsgId.HW_START_UPDATEMSGS:
            d.updates = True
        elif m == MsgId.HW_STOP_UPDATEMSGS:
            d.updates = False
        elif m in (MsgId.HW_NO_FLASH_PROGRAMMING, MsgId.HW_YES_FLASH_PROGRAMMING,
                   MsgId.PZ_ACK_PZSTATUSUPDATE, MsgId.MOD_IDENTIFY, MsgId.HW_DISCONNECT):
            pass
        elif m == MsgId.PZ_REQ_PZSTATUSUPDATE:
            rep(self._status(d))
        elif d is self.kpz:
            self._handle_kpz(f, rep, now)
        else:
            self._handle_ksg(f, rep, now)

    def _handle_kpz(self, f: Frame, rep, now: float) -> None:
        m = f.msg_id
        if m == MsgId.MOD_SET_CHANENABLESTATE:
            self._advance(now)
            self.enabled = f.param2 == 1
            if self.enabled and self.kpz.opts.unrequested:   # pitfall 1 of the notes
                self._schedule(now + 0.05, self.kpz, codec.pack(
                    MsgId.PZ_GET_INPUTVOLTSSRC, self.input_src, to_host=True))
        elif m == MsgId.MOD_REQ_CHANENABLESTATE:
            rep(codec.short_to_host(MsgId.MOD_GET_CHANENABLESTATE, 1))
        elif m == MsgId.PZ_SET_POSCONTROLMODE:
            self.mode = f.param2
        elif m == MsgId.PZ_REQ_POSCONTROLMODE:
            rep(codec.short_to_host(MsgId.PZ_GET_POSCONTROLMODE, self.mode))
        elif m == MsgId.PZ_SET_OUTPUTVOLTS and f.data is not None:
            code = codec.decode(f)
            if 0 <= code <= 32767 and self.mode in (1, 3):
                self._advance(now)
                self.code = code
        elif m == MsgId.PZ_REQ_OUTPUTVOLTS:
            rep(codec.pack(MsgId.PZ_GET_OUTPUTVOLTS, self.code, to_host=True))
        elif m == MsgId.PZ_SET_INPUTVOLTSSRC and f.data is not None:
            self.input_src = codec.decode(f)
        elif m == MsgId.PZ_REQ_INPUTVOLTSSRC:
            rep(codec.pack(MsgId.PZ_GET_INPUTVOLTSSRC, self.input_src, to_host=True))
        elif m == MsgId.PZ_SET_TPZ_IOSETTINGS and f.data is not None:
            lim = codec.decode(f)["voltage_limit"]
            if lim is not None:
                self._advance(now)
                self.voltage_limit = lim
        elif m == MsgId.PZ_REQ_TPZ_IOSETTINGS:
            rep(codec.pack(MsgId.PZ_GET_TPZ_IOSETTINGS, codec.VOLTAGE_LIMITS[self.voltage_limit],
                           3, 0, 0, to_host=True))

    def _handle_ksg(self, f: Frame, rep, now: float) -> None:
        m = f.msg_id
        if m == MsgId.PZ_REQ_TSG_READING:
            if self.ksg.opts.stuck:
                if self.stuck_reading is None:
                    self.stuck_reading = self._reading(now)
                r = self.stuck_reading
            else:
                self.stuck_reading = None
                r = self._reading(now)
            rep(codec.pack(MsgId.PZ_GET_TSG_READING, r, 0, to_host=True))
        elif m == MsgId.PZ_REQ_MAXTRAVEL:
            rep(codec.pack(MsgId.PZ_GET_MAXTRAVEL, round(self.max_travel / 100e-9), to_host=True))
        elif m == MsgId.PZ_SET_TSG_IOSETTINGS and f.data is not None:
            self.display_mode = codec.decode(f)["display_mode"]
        elif m == MsgId.PZ_REQ_TSG_IOSETTINGS:
            rep(codec.pack(MsgId.PZ_GET_TSG_IOSETTINGS, 1, self.display_mode, 0, 0, 0,
                           to_host=True))
        elif m == MsgId.PZ_SET_ZERO:
            self.zero_offset += self.position(now)

    def _reading(self, now: float) -> int:
        x = self.position(now)
        r = round(x / self.max_travel * 32767)
        return max(-32768, min(32767, r))

    # ------------------------------------------------------------------ faults
    def inject(self, what: str, device: str = "both", value: float | None = None) -> str:
        """drop P | corrupt P | delay S | stuck 0/1 | silent 0/1 | unrequested 0/1 |
        garbage N | unplug | replug, on 'kpz', 'ksg' or 'both'."""
        with self._lock:
            devs = {"kpz": [self.kpz], "ksg": [self.ksg], "both": self.devices}.get(device)
            if devs is None:
                raise ValueError(f"device {device!r}: kpz, ksg or both")
            for d in devs:
                if what in ("drop", "corrupt"):
                    setattr(d.opts, what, float(value or 0.0))
                elif what == "delay":
                    d.opts.extra_delay = float(value or 0.0)
                elif what in ("stuck", "silent", "unrequested"):
                    setattr(d.opts, what, bool(value))
                elif what == "garbage":
                    rnd = bytes(d.rng.randrange(256) for _ in range(int(value or 16)))
                    self._schedule(time.monotonic(), d, rnd)
                elif what == "unplug":
                    self._close(d)
                elif what == "replug":
                    if d.master is None:
                        self._open(d)
                        d.rx_free = d.tx_free = 0.0
                else:
                    raise ValueError(f"unknown fault {what!r}")
            os.write(self._wake_w, b"x")
        return f"{what} {device} {'' if value is None else value}".strip()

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
            self._close(d)

    def serve(self) -> None:
        while not self._stop:
            with self._lock:
                fds = {d.master: d for d in self.devices if d.master is not None}
                timeout = 0.05
                if self.events:
                    timeout = max(0.0, min(timeout, self.events[0][0] - time.monotonic()))
            r, _, _ = select.select([*fds, self._wake_r], [], [], timeout)
            now = time.monotonic()
            with self._lock:
                if self._wake_r in r:
                    os.read(self._wake_r, 1024)
                for fd in r:
                    d = fds.get(fd)
                    if d is None or d.master != fd:
                        continue
                    try:
                        data = os.read(fd, 4096)
                    except OSError:               # nobody has the slave open (EIO)
                        continue
                    o = d.opts
                    # the bytes finish arriving one wire time after the link is free
                    done = max(now, d.rx_free) + len(data) * o.byte_time
                    d.rx_free = done
                    for f in d.parser.feed(data):
                        self._handle(d, f, done)
                while self.events and self.events[0][0] <= time.monotonic():
                    _, _, i, data = heapq.heappop(self.events)
                    d = self.devices[i]
                    if d.master is not None:
                        try:
                            os.write(d.master, data)
                        except OSError:
                            pass
                for d in self.devices:                # 10 Hz status while updates are on
                    if d.updates and d.master is not None and now - getattr(d, "_last_upd", 0) >= 0.1:
                        d._last_upd = now             # type: ignore[attr-defined]
                        self._reply(d, now, self._status(d))


def main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="piezod emulate", description=__doc__.split("\n\n")[0])
    p.add_argument("--kpz", type=int, default=29000001, help="KPZ101 serial (29xxxxxx)")
    p.add_argument("--ksg", type=int, default=59000001, help="KSG101 serial (59xxxxxx)")
    p.add_argument("--plant", default="pk4fyc2")
    p.add_argument("--noise", type=float, default=2e-9, help="gauge noise, m RMS")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-travel", type=float, default=40e-6, help="KSG101 max travel, m")
    p.add_argument("--latency", type=float, default=1e-3, help="FTDI latency timer, s")
    p.add_argument("--firmware-delay", type=float, default=0.3e-3, help="s")
    p.add_argument("--baud", type=float, default=115200.0)
    p.add_argument("--link-dir", help="keep stable symlinks DIR/<serial> to the ptys")
    a = p.parse_args(argv)
    if not 1e-3 <= a.latency <= 16e-3:
        p.error("--latency must be 1-16 ms (0.001-0.016 s)")
    emu = Emulator(a.kpz, a.ksg, a.plant, a.noise, a.seed, a.max_travel, a.link_dir,
                   LinkOptions(baud=a.baud, latency_timer=a.latency,
                               firmware_delay=a.firmware_delay))
    for line in emu.lines():
        print(line, flush=True)
    emu.start()
    print("commands: <fault> [kpz|ksg|both] [value]  (drop, corrupt, delay, stuck, silent, "
          "unrequested, garbage, unplug, replug), quit", file=sys.stderr, flush=True)
    try:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] in ("quit", "exit"):
                break
            try:
                dev = words[1] if len(words) > 1 else "both"
                val = float(words[2]) if len(words) > 2 else None
                print(f"ok {emu.inject(words[0], dev, val)}", flush=True)
            except ValueError as exc:
                print(f"error {exc}", flush=True)
        else:
            # stdin closed (e.g. started in the background): serve until killed
            while True:
                time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    return 0
