"""A link's options and the faults the emulator injects into it.

Every random choice (which reply is dropped or corrupted, garbage bytes) is drawn from the
device's own generator, seeded from the emulator's seed, so a run with the same --seed
corrupts and drops the same replies.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from piezod.hw.apt.emulator.devices import Device
    from piezod.hw.apt.emulator.server import Emulator

__all__ = ["LinkOptions", "FAULTS", "inject", "as_sent"]


@dataclass
class LinkOptions:
    baud: float = 115200.0
    latency_timer: float = 1e-3       # FTDI latency timer, s (1-16 ms)
    latency_mode: str = "periodic"    # "periodic" (the chip's timer) or "fixed" (wire.py)
    firmware_delay: float = 0.3e-3    # from a whole request to the start of the reply, s
    # fault injection
    drop: float = 0.0                 # probability of dropping a reply
    corrupt: float = 0.0              # probability of one corrupted byte in a reply
    extra_delay: float = 0.0          # added to every reply, s
    unrequested: bool = True          # GET_INPUTVOLTSSRC some time after an enable
    stuck: bool = False               # the gauge reading stops changing
    silent: bool = False              # the device stops answering
    flap: bool = False                # pulled while the host opens it (see FAULTS)

    @property
    def byte_time(self) -> float:
        return 10.0 / self.baud           # 8N1: ten bits a byte


def as_sent(o: LinkOptions, rng: random.Random, data: bytes) -> bytes | None:
    """A reply as the device sends it: None when silent or dropped, or with one bit flipped."""
    if o.silent:
        return None
    if o.drop and rng.random() < o.drop:
        return None
    if o.corrupt and rng.random() < o.corrupt:
        b = bytearray(data)
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
        data = bytes(b)
    return data


def _option(name: str, kind: Callable[[float | None], object]):
    def set_(emu: Emulator, d: Device, value: float | None) -> None:
        setattr(d.opts, name, kind(value))
    return set_


def _number(value: float | None) -> float:
    return float(value or 0.0)


def _output(emu: Emulator, d: Device, value: float | None) -> None:
    if not hasattr(d, "set_output"):
        raise ValueError("output: only the kpz has an output")
    d.set_output(float(value or 0.0))


def _garbage(emu: Emulator, d: Device, value: float | None) -> None:
    rnd = bytes(d.rng.randrange(256) for _ in range(int(value or 16)))
    emu.schedule.push(time.monotonic(), d.port, rnd)


FAULTS: dict[str, Callable[[Emulator, Device, float | None], None]] = {
    "drop": _option("drop", _number),               # P
    "corrupt": _option("corrupt", _number),         # P
    "delay": _option("extra_delay", _number),       # s
    "stuck": _option("stuck", bool),                # 0/1
    "silent": _option("silent", bool),
    "unrequested": _option("unrequested", bool),
    "garbage": _garbage,                            # N bytes (default 16)
    "unplug": lambda emu, d, value: emu.unplug(d),
    "replug": lambda emu, d, value: emu.replug(d),
    # 1: the cable is pulled the next time the host opens the device, just after its
    # HW_STOP_UPDATEMSGS (the host is then between its two purges: its second tcflush fails
    # on the hung-up pty, as after a quick unplug/replug); once, then it disarms
    "flap": _option("flap", bool),
    # V: enabled at that voltage, open loop, software input, as another program left it
    "output": _output,
}


def inject(emu: Emulator, d: Device, what: str, value: float | None) -> None:
    """One fault on one device; ValueError for a fault with no such name."""
    fault = FAULTS.get(what)
    if fault is None:
        raise ValueError(f"unknown fault {what!r}")
    fault(emu, d, value)
