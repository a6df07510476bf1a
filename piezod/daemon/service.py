"""The service's files (systemd units, sysusers entry, udev rule, example configuration) as
the package ships them, rendered for the `piezod` actually installed, and written in place.

The files' source is the repository's systemd/; a wheel carries them as piezod/_systemd/
(setup.py copies them there), an editable install or a source tree reads systemd/ itself.
The units name the documented /usr/local/bin/piezod; rendering puts the installed command
(a venv's or the system's) in its place.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from piezod.errors import PiezodError

__all__ = ["ServiceError", "ServiceFile", "FILES", "source_dir", "installed_piezod", "render",
           "install"]

DOCUMENTED_EXE = "/usr/local/bin/piezod"


class ServiceError(PiezodError):
    """A service file that cannot be found, rendered or written."""


@dataclass(frozen=True)
class ServiceFile:
    name: str                 # in systemd/
    target: str               # where it goes, relative to the root
    keep: bool = False        # an existing file there is left as it is (a user's edits)


FILES = (
    ServiceFile("piezod.service", "etc/systemd/system/piezod.service"),
    ServiceFile("piezod@.service", "etc/systemd/system/piezod@.service"),
    ServiceFile("piezod.sysusers", "usr/lib/sysusers.d/piezod.conf"),
    ServiceFile("70-piezod.rules", "etc/udev/rules.d/70-piezod.rules"),
    ServiceFile("piezod.toml.example", "etc/piezod/piezod.toml.example", keep=True),
)
NAMES = tuple(f.name for f in FILES)
AFTER = ("systemd-sysusers", "udevadm control --reload", "systemctl daemon-reload")


def source_dir() -> Path:
    """Where this installation's service files are."""
    pkg = Path(__file__).resolve().parent.parent
    for d in (pkg / "_systemd", pkg.parent / "systemd"):
        if (d / "piezod.service").is_file():
            return d
    raise ServiceError(f"no service files in {pkg / '_systemd'} or {pkg.parent / 'systemd'}: "
                       f"this installation of piezod is incomplete")


def installed_piezod() -> Path:
    """The `piezod` command of this interpreter's installation (absolute)."""
    beside = Path(sys.executable).parent / "piezod"
    if beside.is_file() and os.access(beside, os.X_OK):
        return beside.absolute()
    found = shutil.which("piezod")
    if found:
        return Path(found).absolute()
    raise ServiceError("cannot find the installed piezod command (not beside "
                       f"{sys.executable}, not on PATH): give it with --exe")


def render(name: str, exe: Path | None = None) -> str:
    """The text of service file `name`, its ExecStart lines naming `exe`."""
    if name not in NAMES:
        raise ServiceError(f"no service file {name!r} (there are: {', '.join(NAMES)})")
    text = (source_dir() / name).read_text()
    exe = exe or installed_piezod()
    if not exe.is_absolute():
        raise ServiceError(f"--exe must be an absolute path (got {exe})")
    return text.replace(DOCUMENTED_EXE, str(exe)) if name.endswith(".service") else text


def install(root: Path, exe: Path | None = None, dry_run: bool = False) -> list[str]:
    """Write every service file under `root` (a file is written whole or not at all); the
    lines say what was (or, dry, would be) done."""
    exe = exe or installed_piezod()
    out = []
    for f in FILES:
        dst = root / f.target
        if f.keep and dst.exists():
            out.append(f"kept {dst} (it exists)")
            continue
        text = render(f.name, exe)
        out.append(f"{'would write' if dry_run else 'wrote'} {dst}")
        if not dry_run:
            _write(dst, text)
    return out


def _write(dst: Path, text: str) -> None:
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.")
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.chmod(tmp, 0o644)
            os.replace(tmp, dst)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError as exc:
        raise ServiceError(f"cannot write {dst}: {exc.strerror or exc}") from None
