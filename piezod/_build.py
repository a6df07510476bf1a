"""cffi build script: the cdef is the C core's own header, read as it is."""

from pathlib import Path
import platform
import re

from cffi import FFI

CSRC = Path(__file__).resolve().parent.parent / "csrc"
HEADER = CSRC / "piezod_core.h"
SOURCES = sorted(str(p.relative_to(CSRC.parent)) for p in CSRC.glob("*.c"))


def _cdef_text() -> str:
    text = HEADER.read_text()
    return re.sub(r"/\*.*?\*/", "", text, flags=re.S)


# pz_run's AVX2 + FMA build (csrc/piezod_ctrl.c) fuses a * b + c only with contraction on,
# which -std=c11 turns off.  Baseline x86-64 has no FMA, so nothing else changes; other
# machines, whose baseline may have it, keep contraction off and one build.
CONTRACT = ["-ffp-contract=fast"] if platform.machine().lower() in ("x86_64", "amd64") else []

ffibuilder = FFI()
ffibuilder.cdef(_cdef_text())
ffibuilder.set_source(
    "piezod._core",
    '#include "piezod_core.h"',
    sources=SOURCES,
    include_dirs=[str(CSRC.relative_to(CSRC.parent))],
    extra_compile_args=["-O2", "-std=c11", "-Wall", "-Wextra", "-fno-math-errno",
                        "-fno-semantic-interposition", "-flto", *CONTRACT],
    extra_link_args=["-flto", "-O2", *CONTRACT],
    libraries=["m", "pthread"],
)

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
