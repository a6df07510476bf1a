"""Reading the file: TOML, the line of every key, each value to SI, then the cross-checks."""

from __future__ import annotations

import difflib
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piezod.daemon.config.checks import Key, cross_check
from piezod.daemon.config.schema import REMOVED, SCHEMA, Opt
from piezod.errors import PiezodError
from piezod.params import ControllerParams, Preset
from piezod.trajectory import Limits
from piezod.units import UnitError, parse_quantity

__all__ = ["Config", "ConfigError", "Problem", "load_config", "parse_config", "key_lines"]


@dataclass(frozen=True)
class Problem:
    line: int | None      # 1-based line in the file, None when it has none
    key: str              # dotted key, "" for the file as a whole
    message: str

    def format(self, path: str) -> str:
        where = f"{path}:{self.line}" if self.line else path
        return f"{where}: {self.key + ': ' if self.key else ''}{self.message}"


class ConfigError(PiezodError, ValueError):
    def __init__(self, path: str, problems: list[Problem]) -> None:
        self.path, self.problems = path, problems
        super().__init__("\n".join(p.format(path) for p in problems))


@dataclass
class Config:
    """The validated file, SI units; `values[table][key]`."""

    values: dict[str, dict[str, Any]]
    path: str = "<defaults>"
    plant: Preset | None = None       # the simulated plant's preset
    model: Preset | None = None       # the controller's nominal model
    controller: ControllerParams = field(default_factory=ControllerParams)
    given: dict[str, set[str]] = field(default_factory=dict)   # keys set by the file or flags

    def get(self, dotted: str) -> Any:
        table, key = dotted.split(".")
        return self.values[table][key]

    def override(self, **flags: Any) -> "Config":
        """A copy with command-line flags (`"daemon.rate": 5000.0`, ... ; None = not given)
        put over the file; the result is validated again."""
        values = {t: dict(v) for t, v in self.values.items()}
        given = {t: set(v) for t, v in self.given.items()}
        problems: list[Problem] = []
        for dotted, v in flags.items():
            if v is None:
                continue
            t, k = dotted.split(".")
            opt = SCHEMA[t][k]
            if opt.kind not in ("str", "bool", "choice"):     # SI numbers from the flags
                v = v if opt.kind == "int" else float(v)
                try:
                    _check_number(opt, v)
                except ValueError as exc:
                    problems.append(Problem(None, dotted, str(exc)))
            values[t][k] = v
            given[t].add(k)
        return _finish(values, given, self.path + " + command line", {}, problems)

    def with_settings(self, settings: list[str]) -> "Config":
        """A copy with `table.key=value` settings (the command line's --set) over the file:
        the value as the file would have it (TOML, e.g. `2000`, `true`, `"-3 um"`; a bare word
        such as `-3 um` is taken as a string), checked as the file's values are."""
        flags: dict[str, Any] = {}
        problems: list[Problem] = []
        for item in settings:
            dotted, eq, text = item.partition("=")
            dotted = dotted.strip()
            t, _, k = dotted.partition(".")
            if not eq or t not in SCHEMA or k not in SCHEMA[t]:
                what = ("expected table.key=value" if not eq else
                        f"unknown table{_near(t, list(SCHEMA))}" if t not in SCHEMA else
                        _unknown_key(t, k))
                problems.append(Problem(None, dotted or item, what))
                continue
            try:
                raw: Any = tomllib.loads(f"v = {text.strip()}")["v"]
            except tomllib.TOMLDecodeError:
                raw = text.strip()
            try:
                flags[dotted] = _value(SCHEMA[t][k], dotted, raw)
            except ValueError as exc:
                problems.append(Problem(None, dotted, str(exc)))
        if problems:
            raise ConfigError(self.path + " + --set", problems)
        return self.override(**flags)

    @property
    def limits(self) -> Limits:
        lim = self.values["limits"]
        return Limits(x_min=lim["x_min"], x_max=lim["x_max"], v_max=lim["v_max"],
                      a_max=lim["a_max"], j_max=lim["j_max"], max_samples=lim["max_samples"])


# ---------------------------------------------------------------- key lines

_HEADER = re.compile(r"^\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEYLINE = re.compile(r'^((?:"[^"]*"|[A-Za-z0-9_-]+)(?:\s*\.\s*(?:"[^"]*"|[A-Za-z0-9_-]+))*)\s*=')


def _split_key(text: str) -> Key:
    return tuple(p.strip().strip('"') for p in re.findall(r'"[^"]*"|[^.]+', text))


def key_lines(text: str) -> dict[Key, int]:
    """The line of every table header and key (tomllib gives values, not positions)."""
    out: dict[Key, int] = {}
    table: Key = ()
    for i, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        m = _HEADER.match(s)
        if m:
            table = _split_key(m.group(1))
            out.setdefault(table, i)
            continue
        m = _KEYLINE.match(s)
        if m:
            out.setdefault(table + _split_key(m.group(1)), i)
    return out


# ---------------------------------------------------------------- reading

def load_config(path: str | os.PathLike[str]) -> Config:
    """The validated file at `path`, or ConfigError naming every problem with its line."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(str(p), [Problem(None, "", exc.strerror or str(exc))]) from None
    except UnicodeDecodeError:
        raise ConfigError(str(p), [Problem(None, "", "not UTF-8 text")]) from None
    return parse_config(text, str(p))


def parse_config(text: str, path: str = "<config>") -> Config:
    """The validated TOML `text`; `path` names it in the problems."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column \d+\)", msg)
        line = int(m.group(1)) if m else None
        raise ConfigError(path, [Problem(line, "", f"not valid TOML: {msg}")]) from None
    return _build(data, path, key_lines(text))


def _near(word: str, options: list[str]) -> str:
    close = difflib.get_close_matches(word, options, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _unknown_key(table: str, key: str) -> str:
    why = REMOVED.get(table, {}).get(key)
    return f"unknown key ({why})" if why else f"unknown key{_near(key, list(SCHEMA[table]))}"


def _value(opt: Opt, dotted: str, raw: Any) -> Any:
    """The SI value of one option, or raise ValueError with the reason."""
    if opt.kind == "str":
        if not isinstance(raw, str):
            raise ValueError(f"expected a string, got {type(raw).__name__}")
        return raw
    if opt.kind == "bool":
        if not isinstance(raw, bool):
            raise ValueError(f"expected true or false, got {type(raw).__name__}")
        return raw
    if opt.kind == "choice":
        if raw not in opt.choices or isinstance(raw, bool):
            raise ValueError(f"{raw!r} is not one of {', '.join(map(repr, opt.choices))}")
        return raw
    if opt.kind == "int":
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ValueError(f"expected an integer, got {type(raw).__name__}")
        v: Any = raw
    else:
        try:
            v = parse_quantity(dotted, raw, opt.kind)
        except UnitError as exc:
            raise ValueError(str(exc).removeprefix(f"{dotted}: ")) from None
    return _check_number(opt, v)


def _check_number(opt: Opt, v: Any) -> Any:
    """A number (SI) against the option's choices and bounds, or ValueError saying why."""
    unit = "" if opt.kind == "int" else f" {opt.kind}"
    if opt.choices and v not in opt.choices:
        raise ValueError(f"{v:g}{unit} is not one of {', '.join(f'{c:g}' for c in opt.choices)}{unit}")
    if opt.lo is not None and v < opt.lo or opt.hi is not None and v > opt.hi:
        lo = "-inf" if opt.lo is None else f"{opt.lo:g}"
        hi = "inf" if opt.hi is None else f"{opt.hi:g}"
        raise ValueError(f"{v:g}{unit} is outside {lo} .. {hi}{unit}")
    return v


def _adder(problems: list[Problem], lines: dict[Key, int]):
    """add(key, message, at=()): a problem on the key's own line, else the related key's
    (`at`), else its table's."""
    def add(key: Key, msg: str, at: Key = ()) -> None:
        cands = [key, at] + [key[:n] for n in range(len(key) - 1, 0, -1)]
        line = next((lines[k] for k in cands if k and k in lines), None)
        problems.append(Problem(line, ".".join(key), msg))
    return add


def _build(data: dict[str, Any], path: str, lines: dict[Key, int]) -> Config:
    """Each table and key of the parsed file against the schema, then `_finish`."""
    problems: list[Problem] = []
    add = _adder(problems, lines)
    values: dict[str, dict[str, Any]] = {}
    given: dict[str, set[str]] = {}
    for table in data:
        if table not in SCHEMA:
            add((table,), f"unknown table{_near(table, list(SCHEMA))}")
    for table, opts in SCHEMA.items():
        raw = data.get(table, {})
        values[table] = {k: o.default for k, o in opts.items()}
        given.setdefault(table, set())
        if not isinstance(raw, dict):
            add((table,), "expected a table")
            continue
        for key, v in raw.items():
            if key not in opts:
                add((table, key), _unknown_key(table, key))
                continue
            try:
                values[table][key] = _value(opts[key], f"{table}.{key}", v)
                given[table].add(key)
            except ValueError as exc:
                add((table, key), str(exc))
    return _finish(values, given, path, lines, problems)


def _finish(values: dict[str, dict[str, Any]], given: dict[str, set[str]], path: str,
            lines: dict[Key, int], problems: list[Problem]) -> Config:
    """The cross-checks over single values already read; ConfigError in line order if any
    problem was found."""
    cfg = Config(values=values, path=path, given=given)
    bad = {p.key for p in problems if not p.message.startswith("unknown")}
    cross_check(cfg, _adder(problems, lines), bad)
    if problems:
        problems.sort(key=lambda p: p.line or 1 << 30)
        raise ConfigError(path, problems)
    return cfg
