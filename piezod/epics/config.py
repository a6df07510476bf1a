"""The IOC's axes: `--axis NAME=RUNTIME_DIR` (repeatable) or a TOML file, checked before
anything is served.  Nothing here imports caproto.

The file:

    prefix = "PZ:"                 # optional; the command line's --prefix wins
    interfaces = ["127.0.0.1"]     # optional; the command line's --interfaces wins
    [[axis]]
    name = "X"                     # the motor record is PZ:X
    runtime_dir = "/run/piezod-x"  # the daemon's runtime directory
"""

from __future__ import annotations

import ipaddress
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from piezod.errors import PiezodError

__all__ = ["Axis", "EpicsConfigError", "axis_arg", "check_interfaces", "check_prefix",
           "load_file", "DEFAULT_PREFIX", "LOOPBACK"]

DEFAULT_PREFIX = "piezod:"
LOOPBACK = "127.0.0.1"
# the characters of an EPICS record name, without the field separator "."
_NAME = re.compile(r"[A-Za-z0-9_\-+:\[\]<>;]+")
MAX_PV_NAME = 60          # characters: the record name plus the longest suffix stays < 80


class EpicsConfigError(PiezodError, ValueError):
    """A bad prefix, axis, interface or configuration file."""


@dataclass(frozen=True)
class Axis:
    name: str             # the motor record's name after the prefix
    runtime_dir: Path     # the daemon's runtime directory


def check_prefix(prefix: str) -> str:
    if prefix and not _NAME.fullmatch(prefix):
        raise EpicsConfigError(f"prefix {prefix!r}: use letters, digits and _-+:[]<>; only")
    return prefix


def _check_name(name: str, where: str) -> str:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise EpicsConfigError(f"{where}: axis name {name!r}: use letters, digits and "
                               f"_-+:[]<>; only (no '.', it separates a record's fields)")
    return name


def axis_arg(text: str) -> Axis:
    """NAME=RUNTIME_DIR."""
    name, eq, rd = text.partition("=")
    if not eq or not rd:
        raise EpicsConfigError(f"--axis takes NAME=RUNTIME_DIR, got {text!r}")
    return Axis(_check_name(name, "--axis"), Path(rd))


def check_interfaces(addrs: list[str]) -> list[str]:
    """IPv4 addresses to serve on."""
    out = []
    for a in addrs:
        try:
            out.append(str(ipaddress.IPv4Address(a)))
        except ValueError:
            raise EpicsConfigError(f"interface {a!r} is not an IPv4 address") from None
    if not out:
        raise EpicsConfigError("no interface to serve on")
    return out


def check_axes(axes: list[Axis], prefix: str) -> list[Axis]:
    names = [a.name for a in axes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise EpicsConfigError(f"axis names given twice: {', '.join(dup)}")
    for a in axes:
        if len(prefix + a.name) > MAX_PV_NAME:
            raise EpicsConfigError(f"{prefix + a.name}: a record name of at most {MAX_PV_NAME}"
                                   f" characters")
    return axes


def load_file(path: Path) -> tuple[str | None, list[str] | None, list[Axis]]:
    """(prefix or None, interfaces or None, axes) from a TOML file."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as exc:
        raise EpicsConfigError(f"{path}: {exc}") from None
    unknown = set(data) - {"prefix", "interfaces", "axis"}
    if unknown:
        raise EpicsConfigError(f"{path}: unknown keys {', '.join(sorted(unknown))} "
                               f"(prefix, interfaces, [[axis]])")
    prefix = data.get("prefix")
    if prefix is not None and not isinstance(prefix, str):
        raise EpicsConfigError(f"{path}: prefix must be a string")
    interfaces = data.get("interfaces")
    if interfaces is not None and not (isinstance(interfaces, list)
                                       and all(isinstance(i, str) for i in interfaces)):
        raise EpicsConfigError(f"{path}: interfaces must be a list of addresses")
    axes = []
    for i, entry in enumerate(data.get("axis", [])):
        where = f"{path}: axis {i + 1}"
        if not isinstance(entry, dict) or set(entry) != {"name", "runtime_dir"}:
            raise EpicsConfigError(f"{where}: give exactly name and runtime_dir")
        if not isinstance(entry["runtime_dir"], str):
            raise EpicsConfigError(f"{where}: runtime_dir must be a string")
        axes.append(Axis(_check_name(entry["name"], where), Path(entry["runtime_dir"])))
    return prefix, interfaces, axes
