"""The daemon's own commands: run, check-config (the unit's ExecStartPre=) and safe-off (its
ExecStopPost=).  Each handler imports what it needs, so check-config loads no ZeroMQ and no
C core."""

from __future__ import annotations

import argparse
import math
import sys
import time

from piezod.cli._common import CliError, add_commands, nonneg, positive
from piezod.params import CONTROLLER_KINDS

__all__ = ["register"]


def _run_config(a: argparse.Namespace):
    """The configuration file (or the defaults) with the command-line flags over it."""
    from piezod.daemon.config import load_config, parse_config

    if not a.config and not a.sim:
        raise CliError("say which plant: --sim for the simulated one, or --config FILE")
    cfg = load_config(a.config) if a.config else parse_config("", "<defaults>")
    cfg = cfg.with_settings(a.set or [])
    return cfg.override(**{
        "daemon.backend": "sim" if a.sim else None, "daemon.rate": a.rate,
        "daemon.runtime_dir": a.runtime_dir, "sim.plant": a.plant, "sim.noise": a.noise,
        "sim.seed": a.seed, "controller.kind": a.controller, "realtime.priority": a.rt_priority,
        "realtime.mlock": True if a.mlock else None, "realtime.cpu": a.cpu,
        "realtime.spin": a.spin, "realtime.keep_awake": True if a.keep_awake else None})


def _cmd_run(a: argparse.Namespace) -> int:
    import logging

    from piezod.daemon.server import Daemon, DaemonConfig

    logging.basicConfig(level=logging.INFO, format="piezod: %(message)s")
    from piezod.hw.apt.devices import AptDeviceError

    from piezod.daemon.runtime_dir import RuntimeLock

    dcfg = DaemonConfig.from_config(_run_config(a))
    try:
        lock = RuntimeLock(dcfg.runtime_dir)   # before the hardware is touched
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{exc.filename or dcfg.runtime_dir}: {exc.strerror} "
                       f"(choose another place with --runtime-dir)") from None
    from piezod.daemon.sockets import Sockets

    try:
        net = Sockets(dcfg)                   # bound before the hardware is touched too
    except BaseException as exc:
        lock.release()
        if isinstance(exc, RuntimeError):
            raise CliError(str(exc)) from None
        raise
    try:
        d = Daemon(dcfg)
    except BaseException as exc:
        net.close()
        lock.release()
        if isinstance(exc, AptDeviceError):
            raise CliError(str(exc)) from None
        raise
    try:
        return d.serve(on_ready=lambda: _ready(d), lock=lock, net=net)
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{exc.filename or d.cfg.runtime_dir}: {exc.strerror} "
                       f"(choose another place with --runtime-dir)") from None


def _ready(d) -> None:
    from piezod.core.rtloop import rt_settings

    rt = rt_settings(d.loop.rt_status)   # known once the loop has ticked
    what = (f"{d.cfg.plant} (simulated)" if d.backend.name == "sim" else
            f"KPZ101 {d.backend.kpz.link.path} + KSG101 {d.backend.ksg.link.path}")
    who = "" if d.cfg.name == "piezod" else f"{d.cfg.name}: "
    print(f"piezod: {who}serving {what} at {d.rate:g} Hz in {d.cfg.runtime_dir}", flush=True)
    refused = [k for k, v in rt.items() if v == "refused"]
    if refused:                           # one line, whatever was refused
        print(f"piezod: warning: {', '.join(refused)} refused (no privilege for real time?); "
              f"running without {'it' if len(refused) == 1 else 'them'}", file=sys.stderr,
              flush=True)


def _cmd_check_config(a: argparse.Namespace) -> int:
    from piezod.daemon.config import ConfigError, load_config

    try:
        cfg = load_config(a.file)
    except ConfigError as exc:
        for p in exc.problems:
            print(p.format(exc.path), file=sys.stderr)
        n = len(exc.problems)
        print(f"{exc.path}: {n} problem{'s' if n != 1 else ''}", file=sys.stderr)
        return 1
    v = cfg.values
    print(f"{a.file}: ok ({v['daemon']['name']}: backend {v['daemon']['backend']}, "
          f"{v['daemon']['rate']:g} Hz, {cfg.controller.kind})")
    return 0


def _ramp(kpz, u: float, target: float, rate: float) -> None:
    """Ramp the KPZ101's output from u to target (V) at rate (V/s), as the daemon's loop does."""
    t0 = time.monotonic()
    while u != target:
        time.sleep(0.01)
        now = time.monotonic()
        step, t0 = rate * (now - t0), now                    # V
        u = target if abs(target - u) <= step else u + math.copysign(step, target - u)
        kpz.link.send(kpz.set_volts_bytes(u))


def _cmd_safe_off(a: argparse.Namespace) -> int:
    """The unit's ExecStopPost= backstop: the output ramped down to the configured safe voltage
    (never up to it) and, if that is 0 V, disabled, as the daemon leaves it, even after a
    crash (the daemon is gone, so the port is free).  A safe voltage above 0 V is left
    enabled: a disabled KPZ101 outputs 0 V, so disabling it there would step it."""
    from piezod.daemon.config import load_config, parse_config

    cfg = load_config(a.config) if a.config else parse_config("", "<defaults>")
    if cfg.get("daemon.backend") == "sim":
        print("piezod: safe-off: the simulated plant ends with its daemon; nothing to drive")
        return 0
    from piezod.hw.apt.connect import make_link
    from piezod.hw.apt.devices import AptDeviceError, Kpz101

    spec, limit = cfg.get("apt.kpz101"), cfg.get("apt.voltage_limit")      # limit: V
    safe = min(max(cfg.get("safety.safe_voltage"), 0.0), limit)            # V
    try:
        kpz = Kpz101(make_link(spec, "KPZ101", cfg.get("apt.timeout")).open(), limit)
        u = kpz.read_volts()
        target = min(u, safe)               # down to the safe voltage, never up to it
        _ramp(kpz, u, target, cfg.get("safety.ramp_rate"))
        kpz.link.send(kpz.set_volts_bytes(target))
        off = target <= 1e-6 or not kpz.status().has("enabled")
        if off:
            kpz.enable(False)
        left = kpz.read_volts()
        kpz.link.close()
    except AptDeviceError as exc:
        raise CliError(f"safe-off: {exc}") from None
    state = "disabled" if off else "enabled (the safe voltage; disabling would step it to 0 V)"
    print(f"piezod: safe-off: KPZ101 at {spec}: output {left:.3f} V, {state}")
    return 0


def _add_run(sub) -> None:
    r = sub.add_parser("run", help="run the daemon (flags override --config)")
    r.add_argument("--config", metavar="FILE", help="configuration file (TOML)")
    r.add_argument("--sim", action="store_true", help="on the simulated plant")
    r.add_argument("--set", action="append", metavar="TABLE.KEY=VALUE",
                   help="a configuration value over the file's, as the file would give it "
                        "(repeatable), e.g. --set 'limits.x_min=-3 um'")
    r.add_argument("--rate", type=positive(float, "--rate"), help="loop rate, Hz (default 1000)")
    r.add_argument("--plant", help="simulated plant: preset or model file (default pk4fyc2)")
    r.add_argument("--controller", choices=CONTROLLER_KINDS)
    r.add_argument("--noise", type=nonneg("metres", "m"),
                   help="sensor noise, m RMS (default 2e-9)")
    r.add_argument("--seed", type=int)
    r.add_argument("--runtime-dir")
    r.add_argument("--rt-priority", type=int,
                   help="SCHED_FIFO priority for the loop thread (0: do not ask); refused -> warning")
    r.add_argument("--mlock", action="store_true", help="mlockall (refused -> warning)")
    r.add_argument("--cpu", type=int, help="pin the loop thread to this CPU")
    r.add_argument("--spin", type=nonneg("seconds", "s"), metavar="SECONDS",
                   help="busy-wait this long before each deadline (e.g. 2e-4)")
    r.add_argument("--keep-awake", action="store_true",
                   help="keep the --cpu from going idle between ticks (costs that CPU)")
    r.set_defaults(func=_cmd_run)


def _add_check_config(sub) -> None:
    cc = sub.add_parser("check-config", help="validate a configuration file")
    cc.add_argument("file")
    cc.set_defaults(func=_cmd_check_config)


def _add_safe_off(sub) -> None:
    so = sub.add_parser("safe-off", help="ramp the output down to the configured "
                        "safety.safe_voltage, and disable it there if that is 0 V (backstop)")
    so.add_argument("--config", metavar="FILE")
    so.set_defaults(func=_cmd_safe_off)


COMMANDS = {"run": _add_run, "check-config": _add_check_config, "safe-off": _add_safe_off}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all, in this order) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
