"""Hardware-in-the-loop runs: `piezod emulate` in a subprocess, and a daemon configuration
for its ptys (the daemon itself: piezod.testing.daemon).  Used by `piezod bench apt` and the HIL
tests."""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ["EmulatorProcess", "apt_config"]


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
