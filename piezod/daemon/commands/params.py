"""Every command's parameters, declared once: name, type, unit, range, required or default.

The dispatcher checks a request's params against its command's declaration before the
handler runs (`check`), and `hello` lists the declarations (`describe`).  Strict types: a
`number` is a finite int or float (never a bool), an `integer` an int (never a bool), a
`bool` only true or false, a `string` one of its `choices` when it has them.  Out of a
declared range is BAD_PARAMS; out of a range taken from the configuration (`limit`, e.g. the
position limits) is LIMIT.  Unknown parameters are BAD_PARAMS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Literal

from piezod.protocol import Code, ProtocolError

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["Param", "check", "describe", "what_it_is"]

Type = Literal["number", "integer", "bool", "string", "map", "frame"]
MAX_SHOWN = 60           # characters of a bad value quoted in a message


@dataclass(frozen=True)
class Param:
    """One parameter.  `min`/`max` bound a number or integer (`above_min`: strictly above
    `min`); `limit(daemon)` gives configured bounds (lo, hi) whose breach is LIMIT; `note`
    says what the handler checks beyond this (shown by hello)."""

    name: str
    type: Type
    unit: str = ""
    min: float | None = None
    max: float | None = None
    above_min: bool = False
    required: bool = False
    default: Any = None
    choices: tuple[str, ...] | None = None
    limit: Callable[[Daemon], tuple[float, float]] | None = None
    note: str = ""

    def describe(self, d: Daemon | None = None) -> dict[str, Any]:
        lo, hi = (self.limit(d) if (self.limit and d is not None) else (self.min, self.max))
        out: dict[str, Any] = {"name": self.name, "type": self.type, "unit": self.unit,
                               "min": lo, "max": hi, "above_min": self.above_min,
                               "required": self.required, "default": self.default,
                               "limit": self.limit is not None}
        if self.choices is not None:
            out["choices"] = list(self.choices)
        if self.note:
            out["note"] = self.note
        return out


def what_it_is(v: Any) -> str:
    """A short description of a received value for an error message."""
    if isinstance(v, bool):
        return f"the bool {str(v).lower()}"
    if v is None:
        return "null"
    if isinstance(v, (int, float)):
        return f"{v!r}"
    if isinstance(v, str):
        return f"the string {v[:MAX_SHOWN]!r}" + ("..." if len(v) > MAX_SHOWN else "")
    if isinstance(v, (list, tuple)):
        return f"a list of {len(v)}"
    if isinstance(v, dict):
        return f"a map of {len(v)}"
    return f"a {type(v).__name__}"


def _bad(p: Param, must: str, got: Any, code: Code = Code.BAD_PARAMS) -> ProtocolError:
    unit = f" {p.unit}" if p.unit else ""
    return ProtocolError(code, f"{p.name} must be {must}{unit} (got {what_it_is(got)})")


def _range_text(lo: float | None, hi: float | None, above: bool) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if above else '['}{lo:g}, {hi:g}]"
    if lo is not None:
        return f"{'>' if above else '>='} {lo:g}"
    return f"<= {hi:g}"


def _number(p: Param, v: Any, d: Daemon | None) -> float | int:
    if p.type == "integer":
        if isinstance(v, bool) or not isinstance(v, int):
            raise _bad(p, "an integer", v)
    elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _bad(p, "a finite number", v)
    lo, hi, above = p.min, p.max, p.above_min
    if lo is not None or hi is not None:
        if (lo is not None and (v < lo or (above and v == lo))) or (hi is not None and v > hi):
            raise _bad(p, _range_text(lo, hi, above), v)
    if p.limit is not None and d is not None:
        lo, hi = p.limit(d)
        if not lo <= v <= hi:
            raise _bad(p, f"within the configured limits [{lo:g}, {hi:g}]", v, Code.LIMIT)
    return float(v) if p.type == "number" else v


def _value(p: Param, v: Any, d: Daemon | None) -> Any:
    if p.type in ("number", "integer"):
        return _number(p, v, d)
    if p.type == "bool":
        if not isinstance(v, bool):
            raise _bad(p, "true or false", v)
        return v
    if p.type == "string":
        if not isinstance(v, str):
            raise _bad(p, "a string" if p.choices is None else
                       f"one of {', '.join(p.choices)}", v)
        if p.choices is not None and v not in p.choices:
            raise _bad(p, f"one of {', '.join(p.choices)}", v)
        return v
    if not isinstance(v, dict):                    # map, frame: the handler reads inside
        raise _bad(p, "a map" if p.type == "map" else "a map {frame, dtype, shape}", v)
    return v


def check(decl: tuple[Param, ...], params: dict[str, Any], d: Daemon | None = None
          ) -> dict[str, Any]:
    """`params` checked against `decl`: ints made floats where a number is wanted, defaults
    filled in; ProtocolError BAD_PARAMS (or LIMIT) naming the first bad parameter."""
    known = {p.name: p for p in decl}
    for k in params:
        if k not in known:
            names = ", ".join(known) or "none"
            shown = what_it_is(k) if not isinstance(k, str) else repr(k[:MAX_SHOWN])
            raise ProtocolError(Code.BAD_PARAMS, f"unknown parameter {shown} (this command "
                                                 f"takes: {names})")
    out: dict[str, Any] = {}
    for p in decl:
        if p.name in params:
            out[p.name] = _value(p, params[p.name], d)
        elif p.required:
            raise ProtocolError(Code.BAD_PARAMS, f"missing parameter {p.name!r}")
        elif p.default is not None:
            out[p.name] = p.default
    return out


def describe(decl: tuple[Param, ...], d: Daemon | None = None) -> list[dict[str, Any]]:
    return [p.describe(d) for p in decl]
