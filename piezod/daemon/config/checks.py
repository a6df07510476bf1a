"""Cross-checks: what single values cannot say (files that load, limits that agree, gains
that work, endpoints that can both bind), and the values that follow from others.

Checks only report; the `derive_*` steps only fill values.  A derivation runs before the
checks that read what it fills (the apt default rate before the period and filter checks,
position limits that follow the voltage limits before the sensor-range check).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import os
import re
from typing import TYPE_CHECKING, Any, Callable

from piezod.daemon.config.schema import GAIN_UNITS
from piezod.params import ControllerParams, Curve, ParamError, load_preset

if TYPE_CHECKING:
    from piezod.daemon.config.load import Config

Key = tuple[str, ...]
Add = Callable[..., None]          # add(key, message, at=()) records a problem
Check = Callable[["Config", Add, set[str]], None]


def cross_check(cfg: Config, add: Add, bad: set[str]) -> None:
    """Every cross-check in reporting order; `bad` holds the keys whose value was refused."""
    derive_rate(cfg, bad)
    for check in _CHECKS_BEFORE_PRESETS:
        check(cfg, add, bad)
    load_presets(cfg, add, bad)
    derive_limits(cfg)
    for check in _CHECKS_AFTER_PRESETS:
        check(cfg, add, bad)
    derive_controller(cfg, bad)


# ---------------------------------------------------------------- derivations

def _apt_max_rate(v: dict[str, dict[str, Any]]) -> float:
    from piezod.hw.apt.link_budget import LinkBudget
    return LinkBudget(latency_timer=v["apt"]["latency_timer"]).max_rate


def derive_rate(cfg: Config, bad: set[str]) -> None:
    """With the apt backend the default rate is 80 % of what the links carry."""
    d = cfg.values["daemon"]
    if d["backend"] == "apt" and "daemon.rate" not in bad and "rate" not in cfg.given["daemon"]:
        d["rate"] = float(int(0.8 * _apt_max_rate(cfg.values)))


def _volts_ok(cfg: Config) -> bool:
    lim = cfg.values["limits"]
    return lim["u_min"] < lim["u_max"]


def _curve_in_range(cfg: Config) -> Curve | None:
    """The model's curve when the voltage limits are ordered and inside its drive range."""
    if cfg.model is None or not _volts_ok(cfg):
        return None
    c, lim = cfg.model.model.curve, cfg.values["limits"]
    return None if lim["u_min"] < c.u_min or lim["u_max"] > c.u_max else c


def derive_limits(cfg: Config) -> None:
    """A safe voltage not given is clamped into the voltage limits; position limits not
    given follow the voltage limits on the model's curve, 5 % of travel inside."""
    lim, safe, given = cfg.values["limits"], cfg.values["safety"], cfg.given
    if _volts_ok(cfg) and "safe_voltage" not in given["safety"]:
        safe["safe_voltage"] = min(max(safe["safe_voltage"], lim["u_min"]), lim["u_max"])
    c = _curve_in_range(cfg)
    if c is not None:
        lo, hi = c(lim["u_min"]), c(lim["u_max"])
        if "x_max" not in given["limits"]:
            lim["x_max"] = min(lim["x_max"], hi - 0.05 * (hi - lo))
        if "x_min" not in given["limits"]:
            lim["x_min"] = max(lim["x_min"], lo + 0.05 * (hi - lo))


def _controller_ready(cfg: Config, bad: set[str]) -> bool:
    return _curve_in_range(cfg) is not None and not any(k.startswith("controller.") for k in bad)


def controller_params(cfg: Config) -> ControllerParams:
    """The model preset's gains for the kind (else the defaults), the file's keys over them,
    the output limits from [limits]."""
    ct, lim = cfg.values["controller"], cfg.values["limits"]
    kind = ct["kind"]
    base = cfg.model.gains.get(kind) if cfg.model is not None else None
    if base is None:
        from piezod.gains import default_gains
        base = default_gains(kind, link=cfg.values["daemon"]["backend"] == "apt")
    kw = {k: ct[k] for k in ("switching", "hysteresis_compensation", "hysteresis_mode")
          if k in cfg.given["controller"]}
    kw.update({k: ct[k] for k in GAIN_UNITS if ct[k] is not None})
    kw.update(u_min=lim["u_min"], u_max=lim["u_max"], slew=lim["slew"])
    kw.update(predictor=ct["predictor"], **link_delays(cfg))
    return dataclasses.replace(base, **kw)


def link_delays(cfg: Config) -> dict[str, float]:
    """The controller's sensor and actuator delays (s): the file's, else on apt the link's
    estimates (each sample's own age replaces the sensor's at run time), else the simulated
    plant's ([sim])."""
    ct, d = cfg.values["controller"], cfg.values["daemon"]
    sensor, actuator = cfg.values["sim"]["sensor_delay"], cfg.values["sim"]["actuator_delay"]
    if d["backend"] == "apt":
        from piezod.hw.apt.link_budget import LinkBudget
        from piezod.hw.apt.timing import expected_delays

        # the sensor's until the loop has each sample's own time
        sensor, actuator = expected_delays(
            LinkBudget(latency_timer=cfg.values["apt"]["latency_timer"]))
    return {"sensor_delay": sensor if ct["sensor_delay"] is None else ct["sensor_delay"],
            "actuator_delay": actuator if ct["actuator_delay"] is None else ct["actuator_delay"]}


def derive_controller(cfg: Config, bad: set[str]) -> None:
    """cfg.controller from the checked values."""
    if _controller_ready(cfg, bad):
        cfg.controller = controller_params(cfg)


# ---------------------------------------------------------------- backend and rate

def check_apt_devices(cfg: Config, add: Add, bad: set[str]) -> None:
    """The apt backend names both devices, by serial or /dev path."""
    v = cfg.values
    if v["daemon"]["backend"] != "apt":
        return
    from piezod.hw.apt.codec import SERIAL_PREFIX

    for dev in ("kpz101", "ksg101"):
        prefix = str(SERIAL_PREFIX[dev.upper()])
        s = v["apt"][dev]
        if not s:
            add(("apt", dev), f"required when daemon.backend = \"apt\" "
                              f"(serial {prefix}xxxxxx or a /dev path)", at=("daemon", "backend"))
        elif not s.startswith("/") and not re.fullmatch(prefix + r"\d{6}", s):
            add(("apt", dev), f"{s!r} is neither a /dev path nor an 8-digit serial "
                              f"starting with {prefix}")


def check_rate_vs_backend(cfg: Config, add: Add, bad: set[str]) -> None:
    """The apt links carry the loop rate."""
    v = cfg.values
    d = v["daemon"]
    if d["backend"] != "apt" or "daemon.rate" in bad:
        return
    max_rate = _apt_max_rate(v)
    if d["rate"] > max_rate:
        add(("daemon", "rate"), f"{d['rate']:g} Hz is more than the APT links carry: "
                                f"{max_rate:.0f} Hz at 115200 baud with a "
                                f"{v['apt']['latency_timer'] * 1e3:g} ms latency timer")


def check_rate_finite(cfg: Config, add: Add, bad: set[str]) -> None:
    if not math.isfinite(cfg.values["daemon"]["rate"]):
        add(("daemon", "rate"), "not finite")


# ---------------------------------------------------------------- realtime

def check_spin(cfg: Config, add: Add, bad: set[str]) -> None:
    """The busy-wait is shorter than the period (in ns, as the loop has it)."""
    rate, spin = cfg.values["daemon"]["rate"], cfg.values["realtime"]["spin"]
    if ("daemon.rate" not in bad and "realtime.spin" not in bad
            and round(spin * 1e9) >= round(1e9 / rate)):
        add(("realtime", "spin"), f"{spin * 1e6:g} us is not shorter than the loop's "
                                  f"period ({1e6 / rate:g} us at {rate:g} Hz)")


def check_keep_awake(cfg: Config, add: Add, bad: set[str]) -> None:
    rt = cfg.values["realtime"]
    if rt["keep_awake"] and rt["cpu"] < 0 and "realtime.cpu" not in bad:
        add(("realtime", "keep_awake"), "needs the loop's CPU: set realtime.cpu")


# ---------------------------------------------------------------- presets

def load_presets(cfg: Config, add: Add, bad: set[str]) -> None:
    """cfg.plant and cfg.model from their preset names or files; those that do not load."""
    v = cfg.values
    try:
        cfg.plant = load_preset(v["sim"]["plant"])
    except ParamError as exc:
        add(("sim", "plant"), str(exc))
    mfile = v["model"]["file"]
    if not mfile:
        cfg.model = cfg.plant
        return
    try:
        cfg.model = load_preset(mfile)
    except ParamError as exc:
        add(("model", "file"), str(exc))


# ---------------------------------------------------------------- limits and safety

def check_voltage_limits(cfg: Config, add: Add, bad: set[str]) -> None:
    """u_min below u_max, and u_max within what the KPZ101 is set to."""
    v = cfg.values
    lim = v["limits"]
    if not _volts_ok(cfg):
        add(("limits", "u_max"), f"must be above limits.u_min ({lim['u_min']:g} V)")
    if v["daemon"]["backend"] == "apt" and lim["u_max"] > v["apt"]["voltage_limit"]:
        add(("limits", "u_max"), f"{lim['u_max']:g} V is above apt.voltage_limit "
                                 f"({v['apt']['voltage_limit']:g} V)")


def check_safe_voltage(cfg: Config, add: Add, bad: set[str]) -> None:
    lim, safe = cfg.values["limits"], cfg.values["safety"]
    if _volts_ok(cfg) and not lim["u_min"] <= safe["safe_voltage"] <= lim["u_max"]:
        add(("safety", "safe_voltage"), f"{safe['safe_voltage']:g} V is outside limits.u_min .. "
                                        f"limits.u_max ({lim['u_min']:g} .. {lim['u_max']:g} V)")


def check_drive_range(cfg: Config, add: Add, bad: set[str]) -> None:
    """The voltage limits lie inside the model's drive range."""
    if cfg.model is not None and _volts_ok(cfg) and _curve_in_range(cfg) is None:
        c = cfg.model.model.curve
        add(("limits", "u_max"), f"the voltage limits must lie inside the model's drive "
                                 f"range {c.u_min:g} .. {c.u_max:g} V")


def check_position_reach(cfg: Config, add: Add, bad: set[str]) -> None:
    """The position limits are reachable within the voltage limits on the model's curve."""
    c = _curve_in_range(cfg)
    if c is None:
        return
    lim = cfg.values["limits"]
    lo, hi = c(lim["u_min"]), c(lim["u_max"])
    # a limit given at the reach as printed (to 0.01 um) passes: 1e-3 of the travel
    slack = 1e-3 * (hi - lo)
    lo, hi = lo - slack, hi + slack
    if "limits.x_max" not in bad and lim["x_max"] > hi:
        add(("limits", "x_max"), f"{lim['x_max'] * 1e6:g} um is beyond what limits.u_max "
                                 f"reaches on the model's curve ({hi * 1e6:.2f} um at "
                                 f"{lim['u_max']:g} V)")
    if "limits.x_min" not in bad and lim["x_min"] < lo:
        add(("limits", "x_min"), f"{lim['x_min'] * 1e6:g} um is below what limits.u_min "
                                 f"reaches on the model's curve ({lo * 1e6:.2f} um at "
                                 f"{lim['u_min']:g} V)")


def check_position_order(cfg: Config, add: Add, bad: set[str]) -> None:
    lim = cfg.values["limits"]
    if not lim["x_min"] < lim["x_max"]:
        add(("limits", "x_max"), f"must be above limits.x_min ({lim['x_min'] * 1e6:g} um)")


def check_sensor_range(cfg: Config, add: Add, bad: set[str]) -> None:
    """The plausible sensor range is ordered and holds the position limits."""
    lim, safe = cfg.values["limits"], cfg.values["safety"]
    if not safe["sensor_min"] < safe["sensor_max"]:
        add(("safety", "sensor_max"), "must be above safety.sensor_min")
    elif not (safe["sensor_min"] <= lim["x_min"] and lim["x_max"] <= safe["sensor_max"]):
        add(("limits", "x_max" if lim["x_max"] > safe["sensor_max"] else "x_min"),
            f"the position limits ({lim['x_min'] * 1e6:g} .. {lim['x_max'] * 1e6:g} um) must lie "
            f"inside the plausible sensor range safety.sensor_min .. sensor_max "
            f"({safe['sensor_min'] * 1e6:g} .. {safe['sensor_max'] * 1e6:g} um)")


def check_sim_delays(cfg: Config, add: Add, bad: set[str]) -> None:
    """The simulated plant models at most MAX_DELAY_TICKS of each delay at the loop rate."""
    from piezod.params import MAX_DELAY_TICKS

    rate = cfg.values["daemon"]["rate"]
    for key in ("sensor_delay", "actuator_delay"):
        v = cfg.values["sim"][key]
        if f"sim.{key}" in bad or not (isinstance(rate, float) and rate > 0):
            continue
        if v * rate > MAX_DELAY_TICKS:
            add(("sim", key), f"{v * 1e3:g} ms is {v * rate:.4g} ticks at {rate:g} Hz; the "
                              f"simulated plant models at most {MAX_DELAY_TICKS} ticks "
                              f"({MAX_DELAY_TICKS / rate * 1e3:.4g} ms at this rate)")
            bad.add(f"sim.{key}")           # the controller's check would repeat it


# ---------------------------------------------------------------- controller

def check_controller(cfg: Config, add: Add, bad: set[str]) -> None:
    """The gains the controller would run with are valid at the loop rate (the kinds and
    bounds are ControllerParams.check_rate's, not restated here)."""
    if not _controller_ready(cfg, bad) or any(k.startswith("sim.") and k.endswith("_delay")
                                               for k in bad):
        return
    try:
        controller_params(cfg).check_rate(cfg.values["daemon"]["rate"])
    except ParamError as exc:
        msg = str(exc)
        keys = (*GAIN_UNITS, "sensor_delay", "actuator_delay")
        key = next((k for k in keys if msg.startswith(k)), "kind")
        add(("controller", key), msg)


# ---------------------------------------------------------------- endpoints

_ENDPOINT = re.compile(r"^tcp://(\[[^\]]+\]|[^:/]+):(\d{1,5})$")
_TCP_KEYS = ("tcp_command", "tcp_telemetry")
_WILDCARD_HOSTS = {"*", "0.0.0.0", "::"}


def check_endpoint_addresses(cfg: Config, add: Add, bad: set[str]) -> None:
    """Each TCP endpoint is tcp://HOST:PORT, and one off loopback has CURVE."""
    from piezod.protocol import is_loopback

    ep = cfg.values["endpoints"]
    for key in _TCP_KEYS:
        e = ep[key]
        if not e:
            continue
        if not _ENDPOINT.match(e):
            add(("endpoints", key), f"{e!r} is not tcp://HOST:PORT")
        elif not is_loopback(e) and not (ep["curve_secret_key"] and ep["curve_clients"]):
            add(("endpoints", key), f"{e} is not a loopback address: binding it needs CURVE "
                                    f"(endpoints.curve_secret_key and endpoints.curve_clients)")


def check_curve_files(cfg: Config, add: Add, bad: set[str]) -> None:
    """The CURVE secret key loads, the clients directory exists, and both or neither are given."""
    ep = cfg.values["endpoints"]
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


def bind_address(endpoint: str) -> tuple[str, int] | None:
    """(host, port) a tcp:// endpoint binds, the host canonical and "*" for any wildcard;
    None if it is not tcp://HOST:PORT."""
    m = _ENDPOINT.match(endpoint)
    if not m:
        return None
    host = m.group(1).strip("[]").lower()
    if host == "localhost":
        host = "127.0.0.1"
    try:
        host = str(ipaddress.ip_address(host))
    except ValueError:
        pass
    return ("*" if host in _WILDCARD_HOSTS else host, int(m.group(2)))


def check_endpoint_collision(cfg: Config, add: Add, bad: set[str]) -> None:
    """The command and telemetry endpoints do not bind the same address and port (a
    wildcard host takes the port on every address)."""
    ep = cfg.values["endpoints"]
    cmd, tel = (bind_address(ep[k]) if ep[k] else None for k in _TCP_KEYS)
    if cmd is None or tel is None or cmd[1] != tel[1]:
        return
    if cmd[0] == tel[0] or "*" in (cmd[0], tel[0]):
        add(("endpoints", "tcp_telemetry"),
            f"{ep['tcp_telemetry']} binds the same address and port as endpoints.tcp_command "
            f"({ep['tcp_command']}): the second bind would fail; give them different ports",
            at=("endpoints", "tcp_command"))


# ---------------------------------------------------------------- recording

def check_recording_directory(cfg: Config, add: Add, bad: set[str]) -> None:
    """A `[recording] directory` given is an absolute path (its $VARIABLES expanded) to a
    directory this user may write in, or one that can be made (its nearest existing parent
    is); the default is only refused when something else than a directory is there (it is
    made when a recording starts)."""
    from pathlib import Path

    from piezod.paths import recording_dir

    value = cfg.values["recording"]["directory"]
    d = recording_dir(value)
    key = ("recording", "directory")
    if not value:
        if d.exists() and not d.is_dir():
            add(key, f"the default recording directory {d} is not a directory: set "
                     f"recording.directory")
        return
    if not d.is_absolute():
        unset = " (it names a variable that is not set)" if "$" in str(d) else ""
        what = repr(value) if str(d) == value else f"{value!r} (that is {str(d)!r})"
        add(key, f"{what} is not an absolute path{unset}")
        return
    who = f"this user (uid {os.geteuid()})"
    if d.exists():
        if not d.is_dir():
            add(key, f"{d} is not a directory")
        elif not os.access(d, os.W_OK | os.X_OK):
            add(key, f"{d} is not writable by {who}")
        return
    parent = Path(d.parent)
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        add(key, f"{d} cannot be made: {parent} is not a directory")
    elif not os.access(parent, os.W_OK | os.X_OK):
        add(key, f"{d} does not exist and cannot be made: {parent} is not writable by {who}")


_CHECKS_BEFORE_PRESETS: tuple[Check, ...] = (
    check_apt_devices, check_rate_vs_backend, check_spin, check_keep_awake)
_CHECKS_AFTER_PRESETS: tuple[Check, ...] = (
    check_voltage_limits, check_safe_voltage, check_drive_range, check_position_reach,
    check_position_order, check_sensor_range, check_sim_delays, check_controller,
    check_endpoint_addresses,
    check_curve_files, check_endpoint_collision, check_rate_finite, check_recording_directory)
