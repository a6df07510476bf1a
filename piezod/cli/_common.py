"""What the command groups share: CliError, the argument converters, the client's flags.

Nothing heavy is imported here: every command's parser is built on every run.
"""

from __future__ import annotations

import argparse
import math
import sys

from piezod.errors import PiezodError

__all__ = ["CliError", "add_commands", "client", "client_opts", "metres", "nonneg", "param",
           "pairs", "positive", "quantity", "runtime_dir", "say", "unknown", "value_in"]


class CliError(PiezodError):
    """A bad argument: printed as `piezod: error: ...`, exit status 2."""


def add_commands(table: dict, subparsers, names: tuple[str, ...]) -> None:
    """Add the commands `names` of a group's `table` (name: adder), all of them if none."""
    for name in names or table:
        table[name](subparsers)


def positive(kind: type, what: str):
    """A converter to a finite `kind` (int or float) > 0; `what` names it in the errors."""
    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
        if not v > 0 or not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{what} must be positive, got {text!r}")
        return v
    return conv


def nonneg(units: str, symbol: str):
    """A converter to a finite float >= 0 in `units` ("metres", symbol "m")."""
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {units}, got {text!r}") from None
        if not (v >= 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"must be >= 0 {symbol}, got {text!r}")
        return v
    return conv


def delay(flag: str):
    """A converter for a delay: ticks as a bare number ("1.8"), or a time with its unit
    ("4.6 ms"), kept as (value, "ticks" | "s") until the rate is known (`ticks_at`)."""
    def conv(text: str) -> tuple[float, str]:
        from piezod.units import UnitError, parse_quantity

        try:
            v, unit = float(text), "ticks"
        except ValueError:
            try:
                v, unit = parse_quantity(flag, text, "s"), "s"
            except UnitError as e:
                raise argparse.ArgumentTypeError(
                    f"{flag} takes ticks (a bare number, e.g. 1.8) or a time (e.g. '4.6 ms'): "
                    f"{e}") from None
        if not (math.isfinite(v) and v >= 0):
            raise argparse.ArgumentTypeError(f"{flag} must be a finite number >= 0, got {text!r}")
        return v, unit
    return conv


def ticks_at(value: tuple[float, str], rate: float, flag: str = "") -> float:
    """A `delay` in ticks at `rate` (Hz); CliError beyond what the plant models."""
    from piezod.params import MAX_DELAY_TICKS

    v, unit = value
    ticks = v * rate if unit == "s" else v
    if ticks > MAX_DELAY_TICKS:
        said = f"{v * 1e3:g} ms is {ticks:.4g} ticks at {rate:g} Hz" if unit == "s" else \
            f"{ticks:g} ticks"
        raise CliError(f"{flag or 'the delay'}: {said}; the plant models at most "
                       f"{MAX_DELAY_TICKS} ticks")
    return ticks


def metres(text: str) -> float:
    """A position: metres as a bare number, or with a unit ("20 um")."""
    from piezod.units import UnitError, parse_quantity

    try:
        return float(text)
    except ValueError:
        pass
    try:
        return parse_quantity("position", text, "m")
    except UnitError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def quantity(kind: str, what: str, positive: bool = False):
    """A converter to a finite float in `kind` (an SI unit of piezod.units: "Hz", "s"): a
    bare number in that unit, or a quantity with one ("1 kHz"); > 0 with `positive`."""
    def conv(text: str) -> float:
        try:
            v = value_in(what, text, kind)
        except CliError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        if positive and not v > 0:
            raise argparse.ArgumentTypeError(f"{what} must be positive, got {text!r}")
        return v
    return conv


def value_in(key: str, text: str, unit: str) -> float:
    """The finite SI value of `text` for `key`, whose unit is `unit`: a bare number is in
    `unit`; a quantity ("2 ms") needs a unit piezod.units knows for it.  CliError naming
    `key` if not."""
    from piezod.units import UNITS, UnitError, parse_quantity

    try:
        v = float(text)
    except ValueError:
        if unit not in UNITS or unit == "1":
            raise CliError(f"{key}: {text!r} is not a number"
                           + (f" ({unit}, without a unit)" if unit and unit != "1" else "")) \
                from None
        try:
            v = parse_quantity(key, text, unit)
        except UnitError as exc:
            raise CliError(str(exc)) from None
    if not math.isfinite(v):
        raise CliError(f"{key}: {text!r} is not a finite number")
    return v


def param(text: str) -> tuple[str, str]:
    """KEY=VALUE, both kept as text (what VALUE may be depends on KEY: the command reads it)."""
    k, eq, v = text.partition("=")
    if not eq or not k.strip() or not v.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return k.strip(), v.strip()


def pairs(given: list[tuple[str, str]] | None) -> dict[str, str]:
    """The KEY=VALUE arguments as a dict; CliError for a key given twice."""
    out: dict[str, str] = {}
    for k, v in given or ():
        if k in out:
            raise CliError(f"{k} is given twice ({out[k]!r} and {v!r})")
        out[k] = v
    return out


def unknown(what: str, key: str, names) -> CliError:
    """The error for a `key` that is none of `names`: "WHAT has no parameter 'KEY' (did you
    mean ...?); it has ..." (a name it begins, else a close one)."""
    import difflib

    names = list(names)
    near = [n for n in names if n.startswith(key)] or \
        difflib.get_close_matches(key, names, n=1)
    return CliError(f"{what} has no parameter {key[:40]!r}"
                    + (f" (did you mean {near[0]!r}?)" if len(near) == 1 else "")
                    + f"; it has {', '.join(names)}")


def gains_file(path: str, base, flag: str = "--gains"):
    """The gains of a [controller] table (piezod tune --out's, or a daemon config's): keys
    not in the table keep base's (ControllerParams), or, when the table names another kind,
    that kind's defaults."""
    import tomllib

    from piezod.gains import default_gains
    from piezod.params import ParamError, controller_from_dict

    try:
        data = tomllib.loads(open(path, encoding="utf-8").read())
        table = data.get("controller")
        if not isinstance(table, dict):
            raise ParamError("no [controller] table")
        kind = table.get("kind")
        if isinstance(kind, str) and kind != base.kind:
            try:
                base = default_gains(kind)
            except ValueError:
                raise ParamError(f"controller.kind {kind!r}: not a controller kind") from None
        return controller_from_dict(table, base, where="controller.")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, ParamError) as exc:
        raise CliError(f"{flag} {path}: {exc}") from None


def say(msg: str) -> None:
    """Progress, on stderr (stdout carries the result)."""
    print(msg, file=sys.stderr, flush=True)


def client_opts(q: argparse.ArgumentParser) -> None:
    """The flags of every command that talks to a daemon."""
    q.add_argument("--runtime-dir", help="the daemon's runtime directory "
                   "(default $RUNTIME_DIRECTORY, $XDG_RUNTIME_DIR/piezod, /run/piezod)")
    q.add_argument("--timeout", type=positive(float, "--timeout"), default=5.0,
                   help="seconds to wait for an answer")
    q.add_argument("--endpoint", help="command endpoint instead of the runtime directory's, "
                   "e.g. tcp://127.0.0.1:5555")
    q.add_argument("--telemetry-endpoint", help="telemetry endpoint, e.g. tcp://127.0.0.1:5556")
    q.add_argument("--server-key", metavar="FILE", help="CURVE: the server's public key file")
    q.add_argument("--client-key", metavar="FILE", help="CURVE: this client's secret key file")


def runtime_dir(a: argparse.Namespace):
    """--runtime-dir, else the default one (piezod.paths), as a Path."""
    from pathlib import Path

    from piezod.paths import default_runtime_dir

    return Path(a.runtime_dir) if a.runtime_dir else default_runtime_dir()


def client(a: argparse.Namespace):
    """A piezod.client.Client from the flags of client_opts."""
    from piezod.client import Client

    try:
        return Client(a.endpoint, runtime_dir=runtime_dir(a), timeout=a.timeout,
                      telemetry_endpoint=a.telemetry_endpoint, server_key=a.server_key,
                      client_key=a.client_key)
    except ValueError as exc:
        # the key files are the user's: Client and zmq.auth.load_certificate refuse one with
        # a plain ValueError (one key without the other, no key in the file)
        if not (a.server_key or a.client_key):
            raise
        raise CliError(str(exc)) from None
