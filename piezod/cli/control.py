"""Commands that steer a running daemon's loop and controller, and look at the hardware:
stop, abort, enable, disable, clear-fault, controller, list-devices, monitor."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from piezod.cli._common import (CliError, add_commands, client, client_opts, pairs, param,
                                positive, unknown, value_in)

__all__ = ["register", "controller_values", "thorlabs_devices"]


# ------------------------------------------------------------------ the loop's state

# command: (protocol command, what the loop does when it takes the request)
_STATE_CMDS = {
    "enable": ("enable_output", "it closes at its next tick, where the actuator is "
                                "(`piezod status` shows whether it did)"),
    "disable": ("disable_output", "at its next tick it holds the setpoint, then ramps the "
                                  "output to the safe voltage"),
    "clear-fault": ("clear_fault", "it goes idle at its next tick (the output stays "
                                   "disabled)"),
}


_IS = {"fault": "in fault", "shutdown": "shutting down"}


def _state_line(name: str, r: dict) -> str:
    """One line for a {requested, state, reached} reply."""
    state = r["state"]
    now = f"the loop is {_IS.get(state, state)}"
    if r.get("requested") is None:
        return f"{name}: no fault to clear; {now}"
    if r.get("reached"):
        return f"{name} requested: {now} already"
    if state == "fault" and name != "clear-fault":
        return f"{name} requested: {now}; clear-fault takes it to idle"
    return f"{name} requested: {now} -> {_STATE_CMDS[name][1]}"


def _cmd_state(a: argparse.Namespace) -> int:
    with client(a) as c:
        r = c.call(_STATE_CMDS[a.command][0])
    print(json.dumps(r) if a.json else _state_line(a.command, r))
    return 0


def _cmd_stop(a: argparse.Namespace) -> int:
    with client(a) as c:
        r = c.stop()
    print(json.dumps(r) if a.json else
          f"stop: decelerating to rest in {r['duration']:.3f} s (trajectory {r['id']})")
    return 0


def _cmd_abort(a: argparse.Namespace) -> int:
    with client(a) as c:
        r = c.abort()
    print(json.dumps(r) if a.json else
          "abort: holding the present setpoint; a trajectory queued before does not play")
    return 0


# ------------------------------------------------------------------ controller

def _format(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def controller_values(given: dict[str, str], decls: list[dict]) -> dict[str, object]:
    """set_controller's params from KEY=VALUE texts, each checked against the daemon's
    declarations (hello's params.set_controller): its name, type (a bool is true or false, a
    string one of its choices), unit (a bare number is in it; a quantity with a unit is
    converted) and range.  CliError naming the key and what is wrong."""
    by_name = {d["name"]: d for d in decls}
    out: dict[str, object] = {}
    for k, text in given.items():
        d = by_name.get(k)
        if d is None:
            raise unknown("the controller", k, by_name)
        if d["type"] == "bool":
            if text.lower() not in ("true", "false"):
                raise CliError(f"{k} must be true or false, got {text!r}")
            out[k] = text.lower() == "true"
        elif d["type"] == "string":
            if d.get("choices") and text not in d["choices"]:
                raise CliError(f"{k} must be one of {', '.join(d['choices'])}, got {text!r}")
            out[k] = text
        else:
            out[k] = v = value_in(k, text, d["unit"])
            lo, hi = d.get("min"), d.get("max")
            if (lo is not None and (v < lo or (d.get("above_min") and v == lo))) or \
                    (hi is not None and v > hi):
                rng = ("(" if d.get("above_min") else "[") + \
                    f"{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]"
                raise CliError(f"{k} must be in {rng} {d['unit']}, got {text!r}")
    return out


def _cmd_controller_get(a: argparse.Namespace) -> int:
    with client(a) as c:
        gains = c.call("get_controller")
        units = {} if a.json else {d["name"]: d["unit"]
                                   for d in c.hello()["params"]["set_controller"]}
    if a.json:
        print(json.dumps(gains))
    else:
        for k, v in gains.items():
            print(f"{k} = {_format(v)}" + (f" {units[k]}" if units.get(k) else ""))
    return 0


def _cmd_controller_set(a: argparse.Namespace) -> int:
    given = pairs(a.assign)
    with client(a) as c:
        decls = c.hello()["params"]["set_controller"]
        params = controller_values(given, decls)        # CliError: nothing is sent
        gains = c.call("set_controller", params)
    if a.json:
        print(json.dumps(gains))
    else:
        units = {d["name"]: d["unit"] for d in decls}
        said = ", ".join(f"{k} = {_format(gains[k])}" + (f" {units[k]}" if units.get(k) else "")
                         for k in params)
        print(f"controller set: {said}; applied at the loop's next tick (`piezod status` "
              f"shows controller_refused if the controller refuses them)")
    return 0


# ------------------------------------------------------------------ devices

def thorlabs_devices(ports, configs: dict[str, object] | None = None) -> list[dict]:
    """The KPZ101/KSG101 cubes among pyserial's `ports` (ListPortInfo; VID:PID 0403:faf0):
    {port, serial, model (from the serial's prefix, piezod.hw.apt.codec.SERIAL_PREFIX; None
    if it names neither), named_by: [(config path, "apt.kpz101"), ...]} for the loaded
    daemon `configs` (path: Config) whose [apt] kpz101/ksg101 name it by serial or path."""
    from piezod.hw.apt.codec import SERIAL_PREFIX, serial_matches
    from piezod.hw.apt.devices import PID, VID

    out = []
    for p in ports:
        if p.vid != VID or p.pid != PID:
            continue
        sn = p.serial_number or ""
        model = next((m for m in SERIAL_PREFIX if serial_matches(sn, m)), None)
        named = [(path, f"apt.{key}") for path, cfg in (configs or {}).items()
                 for key, spec in _apt_specs(cfg) if _names(spec, p.device, sn)]
        out.append({"port": p.device, "serial": sn or None, "model": model,
                    "named_by": named})
    return out


def _apt_specs(cfg) -> list[tuple[str, str]]:
    return [(k, cfg.values["apt"][k]) for k in ("kpz101", "ksg101") if cfg.values["apt"][k]]


def _names(spec: str, device: str, serial: str) -> bool:
    """Whether a config's device spec (a /dev path, or an 8-digit serial) is this port."""
    if spec.startswith("/"):
        return spec == device or os.path.realpath(spec) == os.path.realpath(device)
    return bool(serial) and spec == serial


def _cmd_list_devices(a: argparse.Namespace) -> int:
    from serial.tools.list_ports import comports

    from piezod.daemon.config import load_config

    configs = {path: load_config(path) for path in a.config or ()}   # ConfigError: status 2
    found = thorlabs_devices(comports(), configs)
    named = {(path, key) for d in found for path, key in d["named_by"]}
    missing = [{"config": path, "key": f"apt.{k}", "value": spec}
               for path, cfg in configs.items() for k, spec in _apt_specs(cfg)
               if (path, f"apt.{k}") not in named]
    if a.json:
        print(json.dumps({"devices": [{**d, "named_by": [{"config": p, "key": k}
                                                         for p, k in d["named_by"]]}
                                      for d in found], "not_found": missing}))
        return 0
    if not found:
        print("no Thorlabs KPZ101/KSG101 found")
    for d in found:
        model = d["model"] or f"unknown model (serial prefixes: {', '.join(_prefixes())})"
        by = "; ".join(f"{k} in {p}" for p, k in d["named_by"])
        print(f"{d['port']}  serial {d['serial'] or '?'}  {model}"
              + (f"  ({by})" if by else ""))
    for m in missing:
        print(f"{m['config']}: {m['key']} = {m['value']!r} is not connected")
    return 0


def _prefixes() -> list[str]:
    from piezod.hw.apt.codec import SERIAL_PREFIX

    return [f"{p} {m}" for m, p in SERIAL_PREFIX.items()]


# ------------------------------------------------------------------ monitor

def _monitor_line(row, fields: list[str]) -> str:
    from piezod.records import STATE_NAMES, unpack_flags

    v = {f: float(row[i]) for i, f in enumerate(fields)}
    code = int(unpack_flags(v["flags"])[1])
    state = STATE_NAMES[code] if code < len(STATE_NAMES) else f"state {code}"
    from piezod.records import on_target

    ont = " | on target" if on_target(v["flags"]) else ""
    return (f"t {v['t']:.3f} s | {state:<8} | x {v['x'] * 1e6:9.4f} um | x_d "
            f"{v['x_d'] * 1e6:9.4f} um | e {v['e'] * 1e9:+8.1f} nm | u {v['u']:7.3f} V{ont}")


def _cmd_monitor(a: argparse.Namespace) -> int:
    tty = sys.stdout.isatty()
    end = time.monotonic() + a.seconds if a.seconds is not None else math.inf
    shown, width = -math.inf, 0
    with client(a) as c:
        sub = c.subscribe(timeout=max(2.0, a.timeout))
        try:
            for block in sub:
                now = time.monotonic()
                if now - shown >= a.interval and len(block.data):
                    line = _monitor_line(block.data[-1], block.fields)
                    if tty:        # the line redrawn in place, padded over a longer one
                        sys.stdout.write("\r" + line.ljust(width))
                        width = len(line)
                    else:
                        sys.stdout.write(line + "\n")
                    sys.stdout.flush()
                    shown = now
                if now >= end:
                    break
        except KeyboardInterrupt:
            pass
        finally:
            sub.close()
            if tty and width:
                sys.stdout.write("\n")
    return 0


# ------------------------------------------------------------------ parsers

def _json(q: argparse.ArgumentParser, what: str) -> None:
    q.add_argument("--json", action="store_true", help=f"print {what} as JSON")


def _add_state(name: str, summary: str, description: str):
    def add(sub) -> None:
        q = sub.add_parser(name, help=summary, description=description)
        client_opts(q)
        _json(q, f"the daemon's {_STATE_CMDS[name][0]} reply {{requested, state, reached}}")
        q.set_defaults(func=_cmd_state)
    return add


def _add_stop(sub) -> None:
    q = sub.add_parser("stop", help="decelerate smoothly to rest",
                       description="Decelerate the setpoint smoothly to rest (the protocol's "
                       "stop: a move planned within the move limits; what was queued does "
                       "not play). Prints how long it takes (s). NOT_ENABLED (status 2) when "
                       "the output is idle.")
    client_opts(q)
    _json(q, "the stop reply {id, start_time (s), duration (s), samples}")
    q.set_defaults(func=_cmd_stop)


def _add_abort(sub) -> None:
    q = sub.add_parser("abort", help="hold the present setpoint now",
                       description="Hold the present setpoint now, without a deceleration "
                       "(the protocol's abort); a trajectory queued before does not play.")
    client_opts(q)
    _json(q, "the abort reply {held: true}")
    q.set_defaults(func=_cmd_abort)


def _add_controller(sub) -> None:
    ct = sub.add_parser("controller", help="the controller's gains: get, set",
                        description="Read or change the daemon's controller gains (SI "
                        "units; each parameter's unit is in the daemon's hello and "
                        "docs/protocol.md's set_controller row).")
    cs = ct.add_subparsers(dest="controller_command", required=True, metavar="{get,set}")
    g = cs.add_parser("get", help="the gains, one line each with its unit",
                      description="The controller's gains (get_controller), one `name = "
                      "value unit` line each.")
    client_opts(g)
    _json(g, "the get_controller reply")
    g.set_defaults(func=_cmd_controller_get)
    s = cs.add_parser(
        "set", help="change gains: K=V ...",
        description="Change gains (set_controller), applied at the loop's next tick, "
        "bumplessly. Refused (BUSY) while a trajectory runs or is queued. A new kind starts "
        "from its default gains. Each K=V is checked against the daemon's declarations "
        "before anything is changed (a bad key or value: status 2, nothing sent): kind "
        "(open, pi, smcpe, smcpe-pid), switching (sat, sgn) and hysteresis_mode (law, "
        "reference) are strings; hysteresis_compensation and predictor are true or false; "
        "the others are numbers, bare in the parameter's SI unit or a quantity with a unit: "
        "lambda1 (1/s), lambda2 (1/s^2), eta (V), delta (m/s), reach (1/s), kp (V/m), "
        "ki (V/(m s)), filter_hz, accel_filter_hz (Hz), u_min, u_max (V), slew (V/s), "
        "sensor_delay, actuator_delay (s).",
        epilog="Example: piezod controller set lambda1=500 slew='100 V/s' "
               "sensor_delay='2 ms' predictor=true")
    client_opts(s)
    s.add_argument("assign", nargs="+", type=param, metavar="K=V")
    _json(s, "the new gains (the set_controller reply)")
    s.set_defaults(func=_cmd_controller_set)


def _add_list_devices(sub) -> None:
    from piezod.hw.apt.codec import SERIAL_PREFIX

    q = sub.add_parser(
        "list-devices", help="the Thorlabs KPZ101/KSG101 cubes connected",
        description="The Thorlabs KPZ101 and KSG101 K-Cubes pyserial sees (USB "
        "0403:faf0): port, serial number, and the model its serial's first two digits name "
        f"({', '.join(f'{p}: {m}' for m, p in SERIAL_PREFIX.items())}). With --config, which "
        "daemon configuration names each ([apt] kpz101 / ksg101, by serial or by path), and "
        "the ones a configuration names that are not connected. Needs no daemon.")
    q.add_argument("--config", action="append", metavar="FILE",
                   help="a daemon configuration (TOML) to match against; repeatable")
    _json(q, "{devices: [{port, serial, model, named_by: [{config, key}]}], not_found: "
             "[{config, key, value}]}")
    q.set_defaults(func=_cmd_list_devices)


def _add_monitor(sub) -> None:
    q = sub.add_parser(
        "monitor", help="a live view of position, setpoint, error and voltage",
        description="Position x and setpoint x_d (um), error e (nm: the sample against the "
        "setpoint at the sample's instant) and voltage u (V) from the daemon's telemetry, "
        "with the daemon time t (s) and the loop's state: one line redrawn in place every "
        "--interval when stdout is a terminal, else a line every --interval. Until Ctrl-C "
        "or --seconds.")
    client_opts(q)
    q.add_argument("--seconds", type=positive(float, "--seconds"),
                   help="stop after this long, s (default: until Ctrl-C)")
    q.add_argument("--interval", type=positive(float, "--interval"), default=0.25,
                   help="seconds between refreshes (default 0.25; telemetry comes about "
                        "20 times a second)")
    q.set_defaults(func=_cmd_monitor)


COMMANDS = {
    "stop": _add_stop, "abort": _add_abort,
    "enable": _add_state("enable", "close the loop (enable the output)",
                         "Ask the loop to close at rest where the actuator is (bumpless; "
                         "enable_output). The reply comes at once and says the state the loop "
                         "is in and whether it is running already; FAULT (status 2) while in "
                         "fault: clear-fault first."),
    "disable": _add_state("disable", "hold, then ramp the output to the safe voltage",
                          "Ask the loop to hold the setpoint, then ramp the output to the "
                          "safe voltage and go idle (disable_output); nothing queued plays. "
                          "The reply comes at once and says the state the loop is in."),
    "clear-fault": _add_state("clear-fault", "leave a fault: fault -> idle",
                              "Ask the loop to leave a fault for idle (clear_fault); the "
                              "output stays disabled: enable it again. Outside a fault it "
                              "says there is none."),
    "controller": _add_controller, "list-devices": _add_list_devices, "monitor": _add_monitor,
}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all, in this order) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
