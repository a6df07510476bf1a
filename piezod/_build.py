"""cffi build script: the cdef is the C core's own header, read as it is."""

from pathlib import Path
import re

from cffi import FFI

CSRC = Path(__file__).resolve().parent.parent / "csrc"
HEADER = CSRC / "piezod_core.h"
SOURCES = sorted(str(p.relative_to(CSRC.parent)) for p in CSRC.glob("*.c"))


def _cdef_text() -> str:
    text = HEADER.read_text()
    return re.sub(r"/\*.*?\*/", "", text, flags=re.S)


ffibuilder = FFI()
ffibuilder.cdef(_cdef_text())
ffibuilder.set_source(
    "piezod._core",
    '#include "piezod_core.h"',
    sources=SOURCES,
    include_dirs=[str(CSRC.relative_to(CSRC.parent))],
    extra_compile_args=["-O2", "-std=c11", "-Wall", "-Wextra", "-fno-math-errno",
                        "-fno-semantic-interposition", "-flto"],
    extra_link_args=["-flto", "-O2"],
    libraries=["m", "pthread"],
)

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
