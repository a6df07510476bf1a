# cffi has no pyproject key for its modules yet (python-cffi/cffi#55); this file passes them,
# copies the service files into the package and tags the wheel abi3 (cffi builds the core
# against the limited API, so one wheel serves every CPython >= 3.11).
from pathlib import Path
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


class BuildPyWithService(build_py):
    """The top-level systemd/ (units, sysusers, udev rule, example configuration) shipped as
    package data piezod/_systemd/, for `piezod systemd install` from a wheel."""

    def run(self) -> None:
        super().run()
        dst = Path(self.build_lib) / "piezod" / "_systemd"
        dst.mkdir(parents=True, exist_ok=True)
        for f in sorted((HERE / "systemd").iterdir()):
            if f.is_file():
                shutil.copy2(f, dst / f.name)


setup(cffi_modules=["piezod/_build.py:ffibuilder"],
      cmdclass={"build_py": BuildPyWithService},
      options={"bdist_wheel": {"py_limited_api": "cp311"}})
