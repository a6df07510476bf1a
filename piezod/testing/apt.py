"""Hardware-in-the-loop runs: `piezod emulate` in a subprocess, and a daemon configuration
for its ptys (the daemon itself: piezod.testing.daemon).  Used by `piezod bench apt` and the HIL
tests."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["EmulatorProcess", "OutputEvent", "Readings", "apt_config"]


@dataclass(frozen=True)
class OutputEvent:
    """One thing the host did to the emulated KPZ101's output (KpzDevice.output_log)."""

    t: float            # s, CLOCK_MONOTONIC (the same clock as the daemon's and the test's)
    event: str          # "volts" (a PZ_SET_OUTPUTVOLTS), "enable", "disable", "limit", "inject"
    set_v: float        # V: the voltage set (held while disabled)
    enabled: bool
    out_v: float        # V: what the output is at afterwards (0 V while disabled)


@dataclass(frozen=True)
class Readings:
    """The emulated KSG101's readings (KsgDevice.samples), oldest first."""

    t_ns: np.ndarray    # int64, ns CLOCK_MONOTONIC: when each was taken
    reading: np.ndarray  # int64: the reading code sent
    x: np.ndarray       # m: the stage's true position then (in the reading's frame)


class EmulatorProcess:
    """`piezod emulate` in a subprocess; faults go to its stdin (see piezod.hw.apt.emulator)."""

    def __init__(self, link_dir: str | Path, *extra: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "piezod.cli", "emulate", "--link-dir", str(link_dir), *extra],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=tempfile.gettempdir())
        self.paths: dict[str, str] = {}
        for _ in range(2):
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"emulator did not start: {self.proc.stderr.read()}")
            model, _serial, path = line.split()
            self.paths[model] = path

    def inject(self, *words: object) -> str:
        self.proc.stdin.write(" ".join(map(str, words)) + "\n")
        self.proc.stdin.flush()
        reply = self.proc.stdout.readline().strip()
        if not reply.startswith("ok"):
            raise RuntimeError(f"emulator: {reply}")
        return reply

    def state(self) -> dict:
        """The emulator's view of both devices (Emulator.state)."""
        return json.loads(self.inject("state")[3:])

    def output_log(self, path: str | Path) -> list[OutputEvent]:
        """Every output event the emulated KPZ101 has seen, via the file `path`."""
        self.inject("log", path)
        with open(path) as f:
            return [OutputEvent(float(r["t_s"]), r["event"], float(r["set_v"]),
                                r["enabled"] == "1", float(r["out_v"]))
                    for r in csv.DictReader(f)]

    def samples(self, path: str | Path, n: int | None = None) -> Readings:
        """The emulated KSG101's last n readings (all it keeps if None), via the file `path`."""
        self.inject("samples", path, *([] if n is None else [int(n)]))
        a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2,
                       dtype=[("t", np.int64), ("r", np.int64), ("x", np.float64)])
        return Readings(a["t"].ravel(), a["r"].ravel(), a["x"].ravel())

    def truth(self, path: str | Path, seconds: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
        """The stage's true position (m) at every plant step of the last `seconds`, with each
        step's instant (int64 ns, CLOCK_MONOTONIC), via the file `path`."""
        self.inject("truth", path, seconds)
        a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2,
                       dtype=[("t", np.int64), ("x", np.float64)])
        return a["t"].ravel(), a["x"].ravel()

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
                self.proc.wait(5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def apt_config(dir: Path, emu: EmulatorProcess, rate: float, kpz: str | None = None,
               extra: str = "") -> Path:
    """A daemon configuration for the emulator's devices; runtime directory dir/rt."""
    text = (f'[daemon]\nbackend = "apt"\nrate = "{rate:g} Hz"\nruntime_dir = "{dir / "rt"}"\n'
            f'[apt]\nkpz101 = "{kpz or emu.paths["KPZ101"]}"\nksg101 = "{emu.paths["KSG101"]}"\n'
            + extra)
    p = dir / "piezod.toml"
    p.write_text(text)
    return p
