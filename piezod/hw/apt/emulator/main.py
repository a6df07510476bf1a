"""`piezod emulate`: a simulated KPZ101 + KSG101 pair speaking APT on pseudo-terminals.

It prints `<model> <serial> <path>` for each device, then serves them.  Faults are typed on
stdin as `<fault> [kpz|ksg|both] [value]`; each is answered `ok ...` or `error ...`.
Two queries: `state` (`ok` and one line of JSON: Emulator.state) and `log FILE` (the
KPZ101's output events, every PZ_SET_OUTPUTVOLTS and enable with its time, as CSV).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TextIO

from piezod.hw.apt import codec
from piezod.hw.apt.emulator.devices import DEFAULT_SERIALS
from piezod.hw.apt.emulator.faults import FAULTS, LinkOptions
from piezod.hw.apt.emulator.server import Emulator

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="piezod emulate", description=(
        "A simulated KPZ101 + KSG101 pair speaking APT byte for byte on pseudo-terminals."))
    for flag, model in (("--kpz", "KPZ101"), ("--ksg", "KSG101")):
        p.add_argument(flag, type=int, default=DEFAULT_SERIALS[model],
                       help=f"{model} serial ({codec.SERIAL_PREFIX[model]}xxxxxx)")
    p.add_argument("--plant", default="pk4fyc2")
    p.add_argument("--noise", type=float, default=2e-9, help="gauge noise, m RMS")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-travel", type=float, default=40e-6, help="KSG101 max travel, m")
    p.add_argument("--latency", type=float, default=1e-3, help="FTDI latency timer, s")
    p.add_argument("--firmware-delay", type=float, default=0.3e-3, help="s")
    p.add_argument("--baud", type=float, default=115200.0)
    p.add_argument("--link-dir", help="keep stable symlinks DIR/<serial> to the ptys")
    return p


def command(emu: Emulator, line: str) -> str | None:
    """One stdin line: the answer to print, "" for a blank line, None to quit."""
    words = line.split()
    if not words:
        return ""
    if words[0] in ("quit", "exit"):
        return None
    if words[0] == "state":                      # one line of JSON (Emulator.state)
        return f"ok {json.dumps(emu.state())}"
    if words[0] == "log" and len(words) == 2:    # the KPZ101's output events to a CSV file
        return f"ok {write_output_log(emu, words[1])}"
    try:
        dev = words[1] if len(words) > 1 else "both"
        val = float(words[2]) if len(words) > 2 else None
        return f"ok {emu.inject(words[0], dev, val)}"
    except ValueError as exc:
        return f"error {exc}"


def write_output_log(emu: Emulator, path: str) -> int:
    """Emulator.output_log() as CSV (t_s monotonic, event, set_v, enabled, out_v); how many
    events."""
    events = emu.output_log()
    with open(path, "w") as f:
        f.write("t_s,event,set_v,enabled,out_v\n")
        for t, ev, set_v, on, out_v in events:
            f.write(f"{t:.6f},{ev},{set_v:.6f},{int(on)},{out_v:.6f}\n")
    return len(events)


def serve_stdin(emu: Emulator, stdin: TextIO) -> None:
    """Commands until quit; when stdin closes (started in the background), serve until
    killed."""
    for line in stdin:
        answer = command(emu, line)
        if answer is None:
            return
        if answer:
            print(answer, flush=True)
    while True:
        time.sleep(3600)


def main(argv: list[str]) -> int:
    p = _parser()
    a = p.parse_args(argv)
    if not 1e-3 <= a.latency <= 16e-3:
        p.error("--latency must be 1-16 ms (0.001-0.016 s)")
    emu = Emulator(a.kpz, a.ksg, a.plant, a.noise, a.seed, a.max_travel, a.link_dir,
                   LinkOptions(baud=a.baud, latency_timer=a.latency,
                               firmware_delay=a.firmware_delay))
    for line in emu.lines():
        print(line, flush=True)
    emu.start()
    print(f"commands: <fault> [kpz|ksg|both] [value]  ({', '.join(FAULTS)}), state, "
          "log FILE, quit",
          file=sys.stderr, flush=True)
    try:
        serve_stdin(emu, sys.stdin)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    return 0
