"""A simulated KPZ101 + KSG101 pair speaking APT byte for byte on pseudo-terminals.

One pty per device, like two USB cables.  The KPZ101's output voltage drives the C plant,
which advances in wall-clock time; the KSG101 reports the plant's position as a gauge
reading (i16 fraction of its max travel, so quantised to max_travel / codec.CODE_FULL, with
the plant's sensor noise).

- `wire`: the ptys, byte timing at the baud rate, the FTDI latency timer, the event schedule;
- `devices`: the two devices' state machines, a handler per message id;
- `faults`: the link options and the faults that can be injected (`Emulator.inject`);
- `server`: `Emulator`, the devices on their ptys, served from a thread;
- `main`: `piezod emulate`, faults typed on stdin.

A pseudo-terminal has no modem-control lines, so RTS/CTS ioctls fail on it with ENOTTY; the
drivers tolerate that and say so.
"""

from piezod.hw.apt.emulator.faults import LinkOptions
from piezod.hw.apt.emulator.server import Emulator
from piezod.hw.apt.emulator.main import main

__all__ = ["LinkOptions", "Emulator", "main"]
