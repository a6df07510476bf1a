"""`piezod emulate`: a simulated KPZ101 + KSG101 pair speaking APT on pseudo-terminals.

It prints `<model> <serial> <path>` for each device, then serves them.  Faults are typed on
stdin as `<fault> [kpz|ksg|both] [value]`; each is answered `ok ...` or `error ...`.
Queries: `state` (`ok` and one line of JSON: Emulator.state), `log FILE` (the KPZ101's
output events, every PZ_SET_OUTPUTVOLTS and enable with its time, as CSV), `samples FILE
[N]` (the KSG101's last N readings, each with the instant it was taken and the true position
then) and `truth FILE [SECONDS]` (the stage's true position at every plant step of the last
SECONDS, default 30).  Each file query answers `ok <rows written>`.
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
from piezod.hw.apt.emulator.wire import LATENCY_MODES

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
    p.add_argument("--latency-mode", choices=LATENCY_MODES, default="periodic",
                   help="periodic: the chip's timer fires every period, a reply waits 0 to a "
                        "period for it; fixed: every reply waits a whole period")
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
        if words[0] == "samples" and len(words) in (2, 3):   # the KSG101's readings
            return f"ok {write_samples(emu, words[1], int(words[2]) if len(words) > 2 else None)}"
        if words[0] == "truth" and len(words) in (2, 3):     # the stage's true position
            return f"ok {write_truth(emu, words[1], float(words[2]) if len(words) > 2 else 30.0)}"
    except (ValueError, OSError) as exc:
        return f"error {exc}"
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


def write_samples(emu: Emulator, path: str, n: int | None) -> int:
    """Emulator.samples(n) as CSV (t_ns monotonic, when the reading was taken; reading, its
    code; x_m, the true position then); how many rows."""
    rows = emu.samples(n)
    with open(path, "w") as f:
        f.write("t_ns,reading,x_m\n")
        f.writelines(f"{round(t * 1e9)},{r},{x:.6e}\n" for t, r, x in rows)
    return len(rows)


def write_truth(emu: Emulator, path: str, seconds: float) -> int:
    """Emulator.truth(seconds) as CSV (t_ns monotonic, x_m true position); how many rows."""
    t, x = emu.truth(seconds)
    with open(path, "w") as f:
        f.write("t_ns,x_m\n")
        f.writelines(f"{round(a * 1e9)},{b:.6e}\n" for a, b in zip(t.tolist(), x.tolist()))
    return len(t)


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
                               latency_mode=a.latency_mode,
                               firmware_delay=a.firmware_delay))
    for line in emu.lines():
        print(line, flush=True)
    emu.start()
    print(f"commands: <fault> [kpz|ksg|both] [value]  ({', '.join(FAULTS)}), state, "
          "log FILE, samples FILE [N], truth FILE [SECONDS], quit",
          file=sys.stderr, flush=True)
    try:
        serve_stdin(emu, sys.stdin)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    return 0
