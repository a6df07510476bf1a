"""Commands to a running daemon: status, move, trajectory, record, shutdown."""

from __future__ import annotations

import argparse
import json

from piezod.cli._common import (CliError, add_commands, client, client_opts, metres, param,
                                positive, say)

__all__ = ["register"]


def _cmd_status(a: argparse.Namespace) -> int:
    with client(a) as c:
        st = c.status()
    if a.json:
        print(json.dumps(st))
    else:
        tm = st["timing"]
        print(f"{st['state']} | {st['controller']} at {st['rate_hz']:g} Hz | "
              f"position {st['position'] * 1e6:.4f} um, setpoint {st['setpoint'] * 1e6:.4f} um, "
              f"{st['voltage']:.2f} V | jitter p99 {tm['p99_us']:.0f} us, misses {tm['misses']}"
              + (f" | FAULT: {st['fault']}" if st["fault"] else ""))
    return 0


def _cmd_move(a: argparse.Namespace) -> int:
    # a DaemonError is a PiezodError: main reports it as one line, status 2
    with client(a) as c:
        if c.status()["state"] == "idle":
            c.enable()
        r = c.move_to(a.x, wait=not a.no_wait)
    print(f"moved to {a.x * 1e6:.4f} um in {r['duration']:.3f} s")
    return 0


def _cmd_trajectory(a: argparse.Namespace) -> int:
    with client(a) as c:
        if c.status()["state"] == "idle":
            c.enable()
        params = dict(a.param or [])
        if a.wait:
            r = c.run_trajectory(a.name, progress=None if a.json else say, **params)
            print(json.dumps({"id": r.id, "state": r.state, "iae": r.iae,
                              "max_abs": r.max_abs}) if a.json else
                  f"trajectory {r.id} {r.state}: IAE {r.iae:.4e} m s, "
                  f"max |e| {r.max_abs * 1e6:.4f} um")
        else:
            info = c.load_trajectory(a.name, **params)
            s = c.call("start_trajectory", {"id": info["id"], "approach": True})
            print(f"trajectory {s['id']} starts at {s['start_time']:.3f} s, "
                  f"lasts {s['duration']:.3f} s")
    return 0


def _cmd_record(a: argparse.Namespace) -> int:
    # a RecordError (missing directory, full disk) is a PiezodError: one line, status 2
    if a.format == "h5":
        return _record_h5(a)
    if not a.file:
        raise CliError("record --format npz needs FILE (where to write it, on this machine)")
    with client(a) as c:
        path = c.record(a.seconds, a.file)
    print(f"recorded {a.seconds:g} s to {path}")
    return 0


def _record_h5(a: argparse.Namespace) -> int:
    """The daemon records (record_start with seconds); this waits and prints its path."""
    from piezod.records import NAME_RULE, valid_name

    if a.file is not None and not valid_name(a.file):
        raise CliError(f"record --format h5: the name must be {NAME_RULE} (got {a.file!r}); "
                       f"the file goes to the daemon's recording directory")
    name = a.file
    with client(a) as c:
        r = c.record_h5(a.seconds, name=name, progress=None if a.json else say)
    if a.json:
        print(json.dumps(r))
    elif r["state"] != "closed":
        raise CliError(f"the daemon's recording failed: {r.get('error')}; what was written "
                       f"is in {r['path']} (on the daemon's machine)")
    else:
        gaps = f", {r['gap_rows']} rows MISSING (gaps)" if r["gap_rows"] else ", no gaps"
        print(f"recorded {r['seconds']:g} s, {r['rows']} rows{gaps}, to {r['path']} "
              f"(on the daemon's machine)")
    return 0 if r["state"] == "closed" else 2


def _cmd_shutdown(a: argparse.Namespace) -> int:
    with client(a) as c:
        c.call("shutdown")
    return 0


def _add_status(sub) -> None:
    st = sub.add_parser("status", help="the daemon's state")
    client_opts(st)
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=_cmd_status)


def _add_move(sub) -> None:
    mv = sub.add_parser("move", help="move to a position (metres, or e.g. '20 um')")
    client_opts(mv)
    mv.add_argument("x", type=metres)
    mv.add_argument("--no-wait", action="store_true")
    mv.set_defaults(func=_cmd_move)


def _add_trajectory(sub) -> None:
    from piezod import references

    tj = sub.add_parser("trajectory", help="run a named reference")
    client_opts(tj)
    tj.add_argument("name", choices=references.NAMES)
    tj.add_argument("-p", "--param", type=param, action="append", metavar="KEY=VALUE",
                    help="a parameter of the reference in its own units (volts, seconds, Hz), "
                         "e.g. -p freq=0.4 -p cycles=2, -p levels=10,140,10")
    tj.add_argument("--wait", action="store_true")
    tj.add_argument("--json", action="store_true")
    tj.set_defaults(func=_cmd_trajectory)


def _add_record(sub) -> None:
    rc = sub.add_parser("record", help="record every tick: telemetry to npz here, or the "
                                       "daemon to HDF5",
                        description="--format npz (the default): record every tick's telemetry "
                        "to FILE on this machine (.npz appended if it has another suffix). The "
                        "file is written whole or not at all: a missing directory is refused "
                        "before recording, and a failed write (a full disk) leaves no file and "
                        "an older FILE as it was. Telemetry may drop rows under load (the npz "
                        "counts them in `gaps`). --format h5: the daemon records from its own "
                        "ring, gap-free unless its writer falls a whole ring behind, to "
                        "FILE.h5 in its recording directory on its machine ([recording] "
                        "directory; FILE is then a name, default piezod-DATE-TIME); this "
                        "waits until the file is closed and prints its path.")
    client_opts(rc)
    rc.add_argument("--seconds", type=positive(float, "--seconds"), required=True,
                    help="how long to record, s")
    rc.add_argument("--format", choices=("npz", "h5"), default="npz",
                    help="npz: telemetry to FILE here (default); h5: the daemon records")
    rc.add_argument("--json", action="store_true", help="h5: print the summary as JSON")
    rc.add_argument("file", nargs="?", help="npz: the file to write; h5: the recording's name")
    rc.set_defaults(func=_cmd_record)


def _add_shutdown(sub) -> None:
    sd = sub.add_parser("shutdown", help="ramp the output down and stop the daemon")
    client_opts(sd)
    sd.set_defaults(func=_cmd_shutdown)


COMMANDS = {"status": _add_status, "move": _add_move, "trajectory": _add_trajectory,
            "record": _add_record, "shutdown": _add_shutdown}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all, in this order) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
