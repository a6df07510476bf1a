"""Quantities with units in configuration files: "262.78 N/m", "2 nm", "1 kHz".

Inside piezod everything is SI; these tables say which spellings a file may use for each
kind of quantity and their factor to SI.  A bare number is accepted only for quantities
without a unit.
"""

from __future__ import annotations

import math
import re

from piezod.errors import PiezodError

__all__ = ["UnitError", "UNITS", "parse_quantity"]


class UnitError(PiezodError, ValueError):
    """A value in a file has no unit, the wrong unit, or is not a number."""


_LEN = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "nm": 1e-9}

UNITS: dict[str, dict[str, float]] = {
    "1": {"": 1.0},
    "kg": {"kg": 1.0, "g": 1e-3},
    "N s/m": {"N s/m": 1.0, "N*s/m": 1.0, "Ns/m": 1.0, "kg/s": 1.0},
    "N/m": {"N/m": 1.0, "N/um": 1e6, "N/µm": 1e6},
    "N": {"N": 1.0, "mN": 1e-3},
    "m": _LEN,
    "V": {"V": 1.0, "mV": 1e-3},
    "m/V": {f"{k}/V": v for k, v in _LEN.items()},
    "m/V^2": {f"{k}/V^2": v for k, v in _LEN.items()},
    "m/V^3": {f"{k}/V^3": v for k, v in _LEN.items()},
    "1/V": {"1/V": 1.0},
    "m/s": {f"{k}/s": v for k, v in _LEN.items()},
    "m/s^2": {f"{k}/s^2": v for k, v in _LEN.items()},
    "m/s^3": {f"{k}/s^3": v for k, v in _LEN.items()},
    "s": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6},
    "Hz": {"Hz": 1.0, "kHz": 1e3},
    "1/s": {"1/s": 1.0},
    "1/s^2": {"1/s^2": 1.0},
    "V/s": {"V/s": 1.0, "V/ms": 1e3},
    "V/m": {"V/m": 1.0, "V/um": 1e6, "V/µm": 1e6},
    "V/(m s)": {"V/(m s)": 1.0, "V/(um s)": 1e6, "V/(µm s)": 1e6},
}

_NUM = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")


def parse_quantity(key: str, value: object, kind: str) -> float:
    """The SI value of `value` for the quantity `kind` ("N/m", "m", "1", ...); key names it."""
    table = UNITS[kind]
    if isinstance(value, bool):
        raise UnitError(f"{key}: expected a number with unit {kind!r}, got a boolean")
    if isinstance(value, (int, float)):
        if kind != "1":
            raise UnitError(f"{key}: missing unit (expected {kind!r}, e.g. \"{value} {kind}\")")
        v = float(value)
    elif isinstance(value, str):
        m = _NUM.match(value)
        if not m:
            raise UnitError(f"{key}: {value!r} is not a number followed by a unit")
        unit = m.group(2)
        if unit not in table:
            allowed = ", ".join(repr(u) for u in table if u) or "none"
            if not unit:
                raise UnitError(f"{key}: missing unit in {value!r} (expected one of {allowed})")
            raise UnitError(f"{key}: unit {unit!r} is not one of {allowed}")
        v = float(m.group(1)) * table[unit]
    else:
        raise UnitError(f"{key}: expected a quantity like \"1.5 {kind}\", got {type(value).__name__}")
    if not math.isfinite(v):
        raise UnitError(f"{key}: value is not finite")
    return v
