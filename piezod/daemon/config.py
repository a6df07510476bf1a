"""The daemon's configuration file: one TOML schema, every problem reported with its line.

`load_config(path)` returns a `Config` or raises `ConfigError`, whose `problems` list names
each unknown key (with a did-you-mean), wrong type, missing unit, out-of-range value and
inconsistent limit, with the line it is on.  `piezod check-config` prints them; the daemon
refuses to start on the same errors.  Command-line flags override the file (`Config.override`).

Values with a physical unit are strings such as "1 kHz", "2 nm", "150 V"; SI inside.
The commented example with every option is systemd/piezod.toml.example.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piezod.params import (CONTROLLER_KINDS, ControllerParams, ParamError, Preset,
                           load_preset)
from piezod.trajectory import Limits
from piezod.units import UnitError, parse_quantity
from piezod.errors import PiezodError

__all__ = ["Config", "ConfigError", "Problem", "load_config", "parse_config", "SCHEMA"]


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


@dataclass(frozen=True)
class Opt:
    """One option: its unit (a `units.UNITS` kind) or Python type, default, and bounds."""

    kind: str                    # a unit kind, or "str", "int", "bool", "choice"
    default: Any
    lo: float | None = None
    hi: float | None = None
    choices: tuple[Any, ...] = ()
    help: str = ""


_GAIN_UNITS = {"lambda1": "1/s", "lambda2": "1/s^2", "eta": "V", "delta": "m/s", "kp": "V/m",
               "ki": "V/(m s)", "filter_hz": "Hz"}

SCHEMA: dict[str, dict[str, Opt]] = {
    "daemon": {
        "name": Opt("str", "piezod", help="instance name, shown in status"),
        "backend": Opt("choice", "sim", choices=("sim", "apt")),
        "rate": Opt("Hz", 1000.0, 100.0, 20000.0, help="control loop rate; with the apt "
                                                    "backend the default is 80 % of what the "
                                                    "links carry (312 Hz at a 1 ms latency timer)"),
        "runtime_dir": Opt("str", "", help="sockets and lock; default $RUNTIME_DIRECTORY"),
        "state_dir": Opt("str", "", help="recordings; default $STATE_DIRECTORY"),
    },
    "sim": {
        "plant": Opt("str", "pk4fyc2", help="preset name or model file of the simulated plant"),
        "noise": Opt("m", 2e-9, 0.0, 1e-6, help="sensor noise, RMS"),
        "seed": Opt("int", 0, 0, 2**63 - 1),
    },
    "apt": {
        "kpz101": Opt("str", "", help="KPZ101 serial (29xxxxxx) or device path"),
        "ksg101": Opt("str", "", help="KSG101 serial (59xxxxxx) or device path"),
        "voltage_limit": Opt("V", 150.0, choices=(75.0, 100.0, 150.0)),
        "timeout": Opt("s", 0.05, 1e-3, 1.0, help="reply timeout; this long without a new "
                                                  "gauge sample is a stale-sensor fault"),
        "latency_timer": Opt("s", 1e-3, 1e-3, 16e-3, help="the FTDI latency timer the udev rule "
                                                        "sets; bounds the loop rate"),
        "max_jump": Opt("m", 0.5e-6, 0.0, 1e-4, help="a reading this far from the line through "
                                                    "the last two is held back until the next "
                                                    "confirms it (APT has no checksum); 0 = off"),
        "stuck_samples": Opt("int", 500, 0, 1_000_000, help="identical gauge readings in a row "
                                                            "that fault; 0 = never"),
    },
    "model": {
        "file": Opt("str", "", help="the controller's nominal model: preset name or model "
                                    "file; default the simulated plant's preset"),
    },
    "controller": {
        "kind": Opt("choice", "smcpe-pid", choices=CONTROLLER_KINDS),
        "switching": Opt("choice", "sat", choices=("sat", "sgn")),
        "hysteresis_compensation": Opt("bool", True),
        **{k: Opt(u, None, 0.0) for k, u in _GAIN_UNITS.items()},
    },
    "limits": {
        "u_min": Opt("V", 0.0, 0.0, 150.0),
        "u_max": Opt("V", 150.0, 0.0, 150.0),
        "slew": Opt("V/s", 1e4, 1.0, 1e6),
        "x_min": Opt("m", Limits.x_min, -1e-3, 1e-3),
        "x_max": Opt("m", Limits.x_max, -1e-3, 1e-3),
        "v_max": Opt("m/s", Limits.v_max, 1e-9, 1.0),
        "a_max": Opt("m/s^2", Limits.a_max, 1e-9, 1e4),
        "j_max": Opt("m/s^3", Limits.j_max, 1e-9, 1e9),
        "max_samples": Opt("int", Limits.max_samples, 2, 100_000_000),
    },
    "safety": {
        "safe_voltage": Opt("V", 0.0, 0.0, 150.0, help="where the output rests and ramps to"),
        "ramp_rate": Opt("V/s", 300.0, 1.0, 1e5, help="ramp towards the safe voltage"),
        "overrun_limit": Opt("int", 50, 1, 1_000_000, help="consecutive late ticks that fault"),
        "sensor_min": Opt("m", -5e-6, -1e-3, 1e-3, help="plausible sensor range"),
        "sensor_max": Opt("m", 45e-6, -1e-3, 1e-3),
    },
    "endpoints": {
        "tcp_command": Opt("str", "", help="extra command endpoint, e.g. \"tcp://127.0.0.1:5555\"; "
                                           "the ipc sockets in daemon.runtime_dir are always there"),
        "tcp_telemetry": Opt("str", "", help="extra telemetry endpoint, e.g. \"tcp://127.0.0.1:5556\""),
        "curve_secret_key": Opt("str", "", help="the server's zmq.auth secret key file; required for "
                                                "a non-loopback address; $CREDENTIALS_DIRECTORY "
                                                "expands (LoadCredential=)"),
        "curve_clients": Opt("str", "", help="directory of authorised client public keys (*.key)"),
    },
    "realtime": {
        "priority": Opt("int", 0, 0, 99, help="SCHED_FIFO priority, 0 = do not ask"),
        "mlock": Opt("bool", False),
        "cpu": Opt("int", -1, -1, 4095, help="pin the loop thread, -1 = no"),
        "spin": Opt("s", 0.0, 0.0, 0.01, help="busy-wait this long before each deadline: "
                                              "wake-up latency shorter than this leaves the tick "
                                              "on time; costs this share of each period of one "
                                              "CPU; below the period"),
        "keep_awake": Opt("bool", False, help="keep the loop's CPU from going idle between "
                                              "ticks (a helper process spins there at "
                                              "SCHED_IDLE); needs cpu; costs that whole CPU"),
    },
    "telemetry": {
        "rate": Opt("Hz", 20.0, 1.0, 1000.0, help="telemetry batches per second"),
        "status_rate": Opt("Hz", 2.0, 0.1, 100.0),
        "ring": Opt("s", 10.0, 1.0, 600.0, help="per-tick history kept in memory"),
    },
}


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

    @property
    def limits(self) -> Limits:
        lim = self.values["limits"]
        return Limits(x_min=lim["x_min"], x_max=lim["x_max"], v_max=lim["v_max"],
                      a_max=lim["a_max"], j_max=lim["j_max"], max_samples=lim["max_samples"])


# ---------------------------------------------------------------- reading

_HEADER = re.compile(r"^\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEYLINE = re.compile(r'^((?:"[^"]*"|[A-Za-z0-9_-]+)(?:\s*\.\s*(?:"[^"]*"|[A-Za-z0-9_-]+))*)\s*=')


def _split_key(text: str) -> tuple[str, ...]:
    return tuple(p.strip().strip('"') for p in re.findall(r'"[^"]*"|[^.]+', text))


def key_lines(text: str) -> dict[tuple[str, ...], int]:
    """The line of every table header and key (tomllib gives values, not positions)."""
    out: dict[tuple[str, ...], int] = {}
    table: tuple[str, ...] = ()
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


def load_config(path: str | os.PathLike[str]) -> Config:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(str(p), [Problem(None, "", exc.strerror or str(exc))]) from None
    except UnicodeDecodeError:
        raise ConfigError(str(p), [Problem(None, "", "not UTF-8 text")]) from None
    return parse_config(text, str(p))


def parse_config(text: str, path: str = "<config>") -> Config:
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


def _adder(problems: list[Problem], lines: dict[tuple[str, ...], int]):
    def add(key: tuple[str, ...], msg: str, at: tuple[str, ...] = ()) -> None:
        # the key's own line, else the related key's, else its table's
        cands = [key, at] + [key[:n] for n in range(len(key) - 1, 0, -1)]
        line = next((lines[k] for k in cands if k and k in lines), None)
        problems.append(Problem(line, ".".join(key), msg))
    return add


def _build(data: dict[str, Any], path: str, lines: dict[tuple[str, ...], int]) -> Config:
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
                add((table, key), f"unknown key{_near(key, list(opts))}")
                continue
            try:
                values[table][key] = _value(opts[key], f"{table}.{key}", v)
                given[table].add(key)
            except ValueError as exc:
                add((table, key), str(exc))

    return _finish(values, given, path, lines, problems)


def _finish(values: dict[str, dict[str, Any]], given: dict[str, set[str]], path: str,
            lines: dict[tuple[str, ...], int], problems: list[Problem]) -> Config:
    cfg = Config(values=values, path=path, given=given)
    bad = {p.key for p in problems if not p.message.startswith("unknown")}
    _cross_checks(cfg, _adder(problems, lines), bad)
    if problems:
        problems.sort(key=lambda p: p.line or 1 << 30)
        raise ConfigError(path, problems)
    return cfg


def _cross_checks(cfg: Config, add, bad: set[str]) -> None:
    """What single values cannot say: files that load, limits that agree, gains that work."""
    v, given = cfg.values, cfg.given
    d = v["daemon"]
    if d["backend"] == "apt":
        for dev, prefix in (("kpz101", "29"), ("ksg101", "59")):
            s = v["apt"][dev]
            if not s:
                add(("apt", dev), f"required when daemon.backend = \"apt\" "
                                  f"(serial {prefix}xxxxxx or a /dev path)", at=("daemon", "backend"))
            elif not s.startswith("/") and not re.fullmatch(prefix + r"\d{6}", s):
                add(("apt", dev), f"{s!r} is neither a /dev path nor an 8-digit serial "
                                  f"starting with {prefix}")
        if "daemon.rate" not in bad:
            from piezod.hw.apt.devices import LinkBudget
            budget = LinkBudget(latency_timer=v["apt"]["latency_timer"])
            if "rate" not in given["daemon"]:      # the default: 80 % of what the links carry
                d["rate"] = float(int(0.8 * budget.max_rate))
            if d["rate"] > budget.max_rate:
                add(("daemon", "rate"), f"{d['rate']:g} Hz is more than the APT links carry: "
                                        f"{budget.max_rate:.0f} Hz at 115200 baud with a "
                                        f"{v['apt']['latency_timer'] * 1e3:g} ms latency timer")
    rt = v["realtime"]
    if ("daemon.rate" not in bad and "realtime.spin" not in bad
            and round(rt["spin"] * 1e9) >= round(1e9 / d["rate"])):   # in ns, as the loop has it
        add(("realtime", "spin"), f"{rt['spin'] * 1e6:g} us is not shorter than the loop's "
                                  f"period ({1e6 / d['rate']:g} us at {d['rate']:g} Hz)")
    if rt["keep_awake"] and rt["cpu"] < 0 and "realtime.cpu" not in bad:
        add(("realtime", "keep_awake"), "needs the loop's CPU: set realtime.cpu")
    # presets and model files
    try:
        cfg.plant = load_preset(v["sim"]["plant"])
    except ParamError as exc:
        add(("sim", "plant"), str(exc))
    mfile = v["model"]["file"]
    if mfile:
        try:
            cfg.model = load_preset(mfile)
        except ParamError as exc:
            add(("model", "file"), str(exc))
    else:
        cfg.model = cfg.plant
    # limits that must agree with each other
    lim, safe = v["limits"], v["safety"]
    volts_ok = lim["u_min"] < lim["u_max"]
    if not volts_ok:
        add(("limits", "u_max"), f"must be above limits.u_min ({lim['u_min']:g} V)")
        bad.add("limits.u_max")
    if d["backend"] == "apt" and lim["u_max"] > v["apt"]["voltage_limit"]:
        add(("limits", "u_max"), f"{lim['u_max']:g} V is above apt.voltage_limit "
                                 f"({v['apt']['voltage_limit']:g} V)")
    if volts_ok and "safe_voltage" not in given["safety"]:
        safe["safe_voltage"] = min(max(safe["safe_voltage"], lim["u_min"]), lim["u_max"])
    if volts_ok and not lim["u_min"] <= safe["safe_voltage"] <= lim["u_max"]:
        add(("safety", "safe_voltage"), f"{safe['safe_voltage']:g} V is outside limits.u_min .. "
                                        f"limits.u_max ({lim['u_min']:g} .. {lim['u_max']:g} V)")
    model = cfg.model
    if model is not None and volts_ok:
        c = model.model.curve
        if lim["u_min"] < c.u_min or lim["u_max"] > c.u_max:
            add(("limits", "u_max"), f"the voltage limits must lie inside the model's drive "
                                     f"range {c.u_min:g} .. {c.u_max:g} V")
            volts_ok = False
        else:
            # position limits not given follow the voltage limits: 5 % of travel inside
            lo, hi = c(lim["u_min"]), c(lim["u_max"])
            if "x_max" not in given["limits"]:
                lim["x_max"] = min(lim["x_max"], hi - 0.05 * (hi - lo))
            if "x_min" not in given["limits"]:
                lim["x_min"] = max(lim["x_min"], lo + 0.05 * (hi - lo))
            if "limits.x_max" not in bad and lim["x_max"] > hi:
                add(("limits", "x_max"), f"{lim['x_max'] * 1e6:g} um is beyond what limits.u_max "
                                         f"reaches on the model's curve ({hi * 1e6:.2f} um at "
                                         f"{lim['u_max']:g} V)")
            if "limits.x_min" not in bad and lim["x_min"] < lo:
                add(("limits", "x_min"), f"{lim['x_min'] * 1e6:g} um is below what limits.u_min "
                                         f"reaches on the model's curve ({lo * 1e6:.2f} um at "
                                         f"{lim['u_min']:g} V)")
    if not lim["x_min"] < lim["x_max"]:
        add(("limits", "x_max"), f"must be above limits.x_min ({lim['x_min'] * 1e6:g} um)")
    if not safe["sensor_min"] < safe["sensor_max"]:
        add(("safety", "sensor_max"), "must be above safety.sensor_min")
    elif not (safe["sensor_min"] <= lim["x_min"] and lim["x_max"] <= safe["sensor_max"]):
        add(("limits", "x_max" if lim["x_max"] > safe["sensor_max"] else "x_min"),
            f"the position limits ({lim['x_min'] * 1e6:g} .. {lim['x_max'] * 1e6:g} um) must lie "
            f"inside the plausible sensor range safety.sensor_min .. sensor_max "
            f"({safe['sensor_min'] * 1e6:g} .. {safe['sensor_max'] * 1e6:g} um)")
    # the controller: the preset's gains for the kind, then the file's keys over them
    ct = v["controller"]
    if model is not None and volts_ok and not any(k.startswith("controller.") for k in bad):
        kind = ct["kind"]
        base = model.gains.get(kind)
        if base is None:
            from piezod.gains import default_gains
            base = default_gains(kind)
        kw = {k: ct[k] for k in ("switching", "hysteresis_compensation") if k in given["controller"]}
        kw.update({k: ct[k] for k in _GAIN_UNITS if ct[k] is not None})
        kw.update(u_min=lim["u_min"], u_max=lim["u_max"], slew=lim["slew"])
        cp = dataclasses.replace(base, **kw)
        try:
            cp.check_rate(d["rate"])
            cfg.controller = cp
        except ParamError as exc:
            msg = str(exc)
            key = next((k for k in _GAIN_UNITS if msg.startswith(k)), "kind")
            add(("controller", key), msg)
    _check_endpoints(v["endpoints"], add)
    if not math.isfinite(d["rate"]):
        add(("daemon", "rate"), "not finite")


def _check_endpoints(ep: dict[str, Any], add) -> None:
    from piezod.protocol import is_loopback

    for key in ("tcp_command", "tcp_telemetry"):
        e = ep[key]
        if not e:
            continue
        if not re.match(r"^tcp://(\[[^\]]+\]|[^:/]+):\d{1,5}$", e):
            add(("endpoints", key), f"{e!r} is not tcp://HOST:PORT")
        elif not is_loopback(e) and not (ep["curve_secret_key"] and ep["curve_clients"]):
            add(("endpoints", key), f"{e} is not a loopback address: binding it needs CURVE "
                                    f"(endpoints.curve_secret_key and endpoints.curve_clients)")
    key_file = os.path.expandvars(ep["curve_secret_key"])
    if key_file:
        try:
            from zmq.auth import load_certificate
            _, secret = load_certificate(key_file)
            if not secret:
                add(("endpoints", "curve_secret_key"), f"{key_file} holds no secret key")
        except (OSError, ValueError) as exc:
            add(("endpoints", "curve_secret_key"), f"{key_file}: {exc}")
    clients = os.path.expandvars(ep["curve_clients"])
    if clients and not os.path.isdir(clients):
        add(("endpoints", "curve_clients"), f"{clients} is not a directory")
    if bool(key_file) != bool(clients):
        add(("endpoints", "curve_clients" if key_file else "curve_secret_key"),
            "CURVE needs both curve_secret_key and curve_clients",
            at=("endpoints", "curve_secret_key" if key_file else "curve_clients"))


_TABLE_HELP = {
    "daemon": "the daemon itself",
    "sim": "the simulated plant (daemon.backend = \"sim\")",
    "apt": "Thorlabs KPZ101 + KSG101 over serial APT (daemon.backend = \"apt\")",
    "model": "the nominal model the controller uses",
    "controller": "control law and gains; gains not given come from the model preset "
                  "for the kind (see docs/controller.md)",
    "limits": "output voltage, slew and trajectory limits",
    "safety": "safe state and fault thresholds",
    "endpoints": "TCP endpoints and CURVE security (ipc sockets need neither)",
    "realtime": "real-time settings, tried at start, a warning when refused",
    "telemetry": "what the daemon publishes and keeps",
}


def _show(opt: Opt, v: Any) -> str:
    if opt.kind == "str" or opt.kind == "choice":
        return f'"{v}"'
    if opt.kind == "bool":
        return "true" if v else "false"
    if opt.kind == "int":
        return str(v)
    if opt.kind.startswith("m") and v != 0 and not opt.kind.startswith("m/V"):
        for f, p in ((1.0, ""), (1e-3, "m"), (1e-6, "u"), (1e-9, "n")):
            if abs(v) >= f:
                break
        return f'"{v / f:g} {p}{opt.kind}"'
    return f'"{v:g} {opt.kind}"'


def example_text() -> str:
    """systemd/piezod.toml.example: every option, commented out at its default."""
    out = ["# piezod configuration: every option, at its default (uncomment to change).",
           "# Quantities are strings with a unit (\"1 kHz\", \"2 nm\", \"150 V\"); SI inside.",
           "# Check a file with `piezod check-config FILE`; command-line flags override it.",
           "# (generated by piezod.daemon.config.example_text)", ""]
    for table, opts in SCHEMA.items():
        out.append(f"# {_TABLE_HELP[table]}")
        out.append(f"[{table}]")
        for key, opt in opts.items():
            notes = []
            if opt.help:
                notes.append(opt.help)
            if opt.choices:
                notes.append("one of " + ", ".join(_show(opt, c) for c in opt.choices))
            elif opt.lo is not None and opt.kind not in ("str", "bool"):
                if opt.hi is not None:
                    notes.append(f"{_show(opt, opt.lo)} .. {_show(opt, opt.hi)}")
                else:
                    notes.append(f">= {_show(opt, opt.lo)}")
            if opt.default is None:    # a gain: show the smcpe-pid default
                from piezod.gains import default_gains
                v = getattr(default_gains("smcpe-pid"), key)
                notes.insert(0, f"smcpe-pid default {_show(opt, v)}")
                out.append(f"#{key} = {_show(opt, v)}   # {'; '.join(notes)}")
            else:
                out.append(f"#{key} = {_show(opt, opt.default)}" + (f"   # {'; '.join(notes)}" if notes else ""))
        out.append("")
    return "\n".join(out)
