"""Commands to a running daemon: status, move, trajectory, record, shutdown."""

from __future__ import annotations

import argparse
import json
import re
import sys
import time

from piezod.cli._common import (CliError, add_commands, client, client_opts, metres, pairs,
                                param, positive, quantity, say)
from piezod.cli.trajinput import read_positions, reference_params, resample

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


def _closed(c, timeout: float) -> dict:
    """The status once the loop runs after an enable_output (polled until `timeout` s)."""
    deadline = time.monotonic() + timeout
    while True:
        st = c.status()
        if st["state"] == "running":
            return st
        if time.monotonic() > deadline:
            raise CliError(f"the loop did not close within {timeout:g} s (state {st['state']}"
                           + (", the controller refused the enable" if st.get("enable_refused")
                              else "") + ")")
        time.sleep(0.01)


def _cmd_move(a: argparse.Namespace) -> int:
    # a DaemonError is a PiezodError: main reports it as one line, status 2
    with client(a) as c:
        st = c.status()
        if st["state"] == "idle":
            c.enable()
            if a.by is not None:         # from the setpoint the loop closes at
                st = _closed(c, a.timeout)
        x = a.x if a.by is None else st["setpoint"] + a.by
        if a.no_wait and a.on_target:
            raise CliError("--on-target waits: it cannot go with --no-wait")
        r = c.move_to(x, wait=not a.no_wait, on_target=a.on_target, tolerance=a.tolerance,
                      settle=a.settle, timeout=a.wait_timeout)
        if a.on_target:
            st = c.status()
    by = "" if a.by is None else f"by {a.by * 1e6:+.4f} um "
    print(f"moved {by}to {x * 1e6:.4f} um in {r['duration']:.3f} s"
          + (f", on target: position {st['position'] * 1e6:.4f} um, |e| within "
             f"{st['on_target_tolerance'] * 1e9:g} nm for {st['on_target_settle'] * 1e3:g} ms"
             if a.on_target else ""))
    return 0


def on_target_opts(q: argparse.ArgumentParser, what: str) -> None:
    """--on-target, --tolerance, --settle and --wait-timeout for a command that waits."""
    q.add_argument("--on-target", action="store_true",
                   help=f"wait until the axis is on target after {what}: holding with |e| "
                        f"within the tolerance for the settle time (docs/protocol.md)")
    q.add_argument("--tolerance", type=quantity("m", "--tolerance", positive=True),
                   help="on target within this: metres or e.g. '10 nm' (default: the "
                        "daemon's [on_target] tolerance)")
    q.add_argument("--settle", type=quantity("s", "--settle"),
                   help="for this long: seconds or e.g. '5 ms' (default: the daemon's "
                        "[on_target] settle)")
    q.add_argument("--wait-timeout", type=positive(float, "--wait-timeout"), default=30.0,
                   help="seconds to wait beyond the duration before giving up (default 30)")


# ------------------------------------------------------------------ trajectory

_PROGRESS = re.compile(r"^(?P<label>.*): (?P<state>\w+), (?P<done>[\d.]+) of "
                       r"(?P<total>[\d.]+) s(, \|e\| (?P<e>[\d.]+) nm max over the last "
                       r"second)?$")


class _Bar:
    """A tqdm bar (the time played and the time left, s: a trajectory plays in real time;
    the live error, nm) fed by Client.run_trajectory's progress lines ("trajectory 3:
    running, 1.2 of 5.0 s, |e| 12.3 nm max over the last second", about one a second); a
    line of another form is written as it is."""

    def __init__(self, tqdm) -> None:
        self._tqdm, self.bar = tqdm, None

    def __call__(self, line: str) -> None:
        m = _PROGRESS.match(line)
        if m is None:
            return self.bar.write(line, file=sys.stderr) if self.bar else say(line)
        total = float(m["total"])
        done = min(float(m["done"]), total)
        left = f"{m['state']}, {total - done:.1f} s left"
        if m["e"] is not None:
            left += f", |e| {m['e']} nm"
        if self.bar is None:
            self.bar = self._tqdm(total=total, initial=done, desc=m["label"], postfix=left,
                                  file=sys.stderr, leave=True,
                                  bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/"
                                             "{total:.1f} s{postfix}")
            return
        self.bar.set_postfix_str(left, refresh=False)
        self.bar.update(done - self.bar.n)
        self.bar.refresh()

    def close(self, done: bool) -> None:
        if self.bar is not None:
            if done:
                self.bar.set_postfix_str("done, 0.0 s left", refresh=False)
                self.bar.update(self.bar.total - self.bar.n)
            self.bar.close()


def _progress(a: argparse.Namespace):
    """The progress callback of a --wait: a tqdm bar when stderr is a terminal and tqdm is
    installed (imported only then), else plain lines on stderr; none with --json."""
    if a.json:
        return None
    if sys.stderr.isatty():
        try:
            from tqdm import tqdm
        except ImportError:
            return say
        return _Bar(tqdm)
    return say


def _cmd_trajectory(a: argparse.Namespace) -> int:
    given = pairs(a.param)
    if a.file is None:
        if a.file_rate is not None:
            raise CliError("--file-rate is for --file")
        load: dict = {"name": a.name, **reference_params(a.name, given)}
    else:
        if given:
            raise CliError("-p/--param is for a named reference, not --file")
        t, x = read_positions(a.file, a.file_rate)
    if a.on_target and not a.wait:
        raise CliError("--on-target is for --wait")
    with client(a) as c:
        if a.file is not None:
            info = c.hello()
            xs = resample(a.file, t, x, a.file_rate, float(info["rate_hz"]),
                          int(info["limits"]["max_samples"]))
            if not a.json:
                say(f"{a.file}: {len(x)} samples, {len(xs)} at the loop's "
                    f"{info['rate_hz']:g} Hz ({(len(xs) - 1) / info['rate_hz']:.3f} s)")
            load = {"x": xs}
        if c.status()["state"] == "idle":
            c.enable()
        if a.wait:
            progress = _progress(a)
            try:
                r = c.run_trajectory(progress=progress, tolerance=a.tolerance,
                                     settle=a.settle, **load)
            except BaseException:
                if isinstance(progress, _Bar):
                    progress.close(done=False)
                raise
            if isinstance(progress, _Bar):
                progress.close(done=r.state == "done")
            if a.on_target:
                c.wait_on_target(r.id, timeout=a.wait_timeout)
            print(json.dumps({"id": r.id, "state": r.state, "iae": r.iae,
                              "max_abs": r.max_abs, "on_target": bool(a.on_target)})
                  if a.json else
                  f"trajectory {r.id} {r.state}: IAE {r.iae:.4e} m s, "
                  f"max |e| {r.max_abs * 1e6:.4f} um" + (", on target" if a.on_target else ""))
        else:
            info = c.load_trajectory(**load)
            s = c.call("start_trajectory", {"id": info["id"], "approach": True,
                                            **_own_on_target(a)})
            print(json.dumps(s) if a.json else
                  f"trajectory {s['id']} starts at {s['start_time']:.3f} s, "
                  f"lasts {s['duration']:.3f} s")
    return 0


def _own_on_target(a: argparse.Namespace) -> dict:
    """A trajectory's own on-target parameters from --tolerance and --settle."""
    return {k: v for k, v in (("tolerance", a.tolerance), ("settle", a.settle))
            if v is not None}


def _cmd_wait(a: argparse.Namespace) -> int:
    """Until the trajectory playing (or the one queued last) is done, with --on-target until
    on target after it; with none, until on target (--on-target) or at once."""
    with client(a) as c:
        st = c.status()
        tid = a.id or (st["trajectory"] or {}).get("id") or (st["queued"] or [None])[-1]
        if tid is None:
            if not a.on_target:
                print("nothing plays or waits")
                return 0
            deadline = time.monotonic() + a.wait_timeout
            while not st["on_target"]:
                if st["state"] != "running":
                    raise CliError(f"the loop is {st['state']}: it will not be on target")
                if time.monotonic() > deadline:
                    raise CliError(f"not on target after {a.wait_timeout:g} s (|e| "
                                   f"{abs(st['error']) * 1e9:.1f} nm, tolerance "
                                   f"{st['on_target_tolerance'] * 1e9:g} nm)")
                time.sleep(0.01)
                st = c.status()
            print(f"on target at {st['position'] * 1e6:.4f} um")
            return 0
        info = c.call("trajectory_status", {"id": tid})
        left = (1.0 - info["progress"]) * info["samples"] / st["rate_hz"]      # s
        if a.on_target:
            c.wait_on_target(tid, timeout=left + a.wait_timeout)
        else:
            info = c.wait_trajectory(tid, timeout=left + a.wait_timeout)
        print(f"trajectory {tid} " + ("done, on target" if a.on_target else info["state"]))
    return 0


def _add_wait(sub) -> None:
    w = sub.add_parser("wait", help="wait for the trajectory playing to end, or for on target",
                       description="Wait until the trajectory playing (or --id, or the one "
                       "queued last) is done or cancelled; with --on-target, until the axis "
                       "is on target after it (exit 2 if it was cancelled or another "
                       "followed). With nothing playing, --on-target waits until status says "
                       "on target.")
    client_opts(w)
    w.add_argument("--id", type=positive(int, "--id"), help="the trajectory to wait for")
    w.add_argument("--on-target", action="store_true",
                   help="until on target (|e| within the tolerance for the settle time)")
    w.add_argument("--wait-timeout", type=positive(float, "--wait-timeout"), default=30.0,
                   help="seconds to wait beyond what is left to play (default 30)")
    w.set_defaults(func=_cmd_wait)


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
    mv = sub.add_parser("move", help="move to a position, or by a distance (metres, or e.g. "
                                     "'20 um')",
                        description="Move the setpoint smoothly (a quintic within the move "
                        "limits) to X, or by DX from the present setpoint (the daemon's "
                        "status setpoint when the command reads it). An idle loop is enabled "
                        "first (it closes where the actuator is; --by counts from there). "
                        "Waits until the setpoint is there unless --no-wait.")
    client_opts(mv)
    where = mv.add_mutually_exclusive_group(required=True)
    where.add_argument("x", nargs="?", type=metres, metavar="X",
                       help="the position: metres, or with a unit ('20 um', '0.5 mm')")
    where.add_argument("--by", type=metres, metavar="DX",
                       help="a relative move: metres, or with a unit ('-2 um'); a negative "
                            "bare number as --by=-2e-6")
    mv.add_argument("--no-wait", action="store_true")
    on_target_opts(mv, "the move")
    mv.set_defaults(func=_cmd_move)


def _reference_fields() -> str:
    """`name, name: field (unit), ...` for each shape of reference (piezod.references)."""
    from piezod import references

    shapes: dict[str, list[str]] = {}
    for n in references.NAMES:
        f = ", ".join(f"{d['name']} ({d['unit']}{', list' if d['type'] == 'list' else ''})"
                      for d in references.describe(n))
        shapes.setdefault(f, []).append(n)
    return "; ".join(f"{', '.join(ns)}: {f}" for f, ns in shapes.items())


def _add_trajectory(sub) -> None:
    from piezod import references

    tj = sub.add_parser(
        "trajectory", help="run a named reference, or positions from a file",
        description="Load and start a named reference (with -p fields) or the positions of "
        "a file, after a move to its first sample (an idle loop is enabled first). "
        "References are defined in drive volts and turned into positions by their d "
        f"(m/V, default D_LINEAR = {references.D_LINEAR * 1e6:.5g} um/V, 38.5 um over "
        f"150 V): x = d V. Their fields: {_reference_fields()}.",
        epilog="A file (--file) holds positions in metres: a .npy of a 1-D float array, or a "
        ".csv of one column x or of two columns t,x (t in s, strictly increasing, equally "
        "spaced or not; an optional first line `x` or `t,x`). Without t, --file-rate gives "
        "its sample rate. It is resampled to the daemon's loop rate (hello rate_hz) by "
        "linear interpolation from its first sample to its last. It is refused before it is "
        "uploaded (status 2) above 800 MB, with a value that is not finite, with fewer than "
        "2 samples, with t not increasing, or when the resampled length is above the "
        "daemon's max_samples (hello limits). The daemon then checks the position, "
        "velocity, acceleration and jerk limits.")
    client_opts(tj)
    what = tj.add_mutually_exclusive_group(required=True)
    what.add_argument("name", nargs="?", choices=references.NAMES, metavar="NAME",
                      help=f"a named reference: {', '.join(references.NAMES)}")
    what.add_argument("--file", metavar="F.npy|F.csv|F.h5",
                      help="positions (m) from a file instead of a name: .npy (1-D), .csv "
                           "(x, or t,x), .h5 (a piezod recording: its setpoints x_d played "
                           "again; or a dataset x, with t or --file-rate)")
    tj.add_argument("--file-rate", type=quantity("Hz", "--file-rate", positive=True),
                    metavar="HZ", help="the sample rate of a --file without t: Hz, or with a "
                                       "unit ('1 kHz')")
    tj.add_argument("-p", "--param", type=param, action="append", metavar="KEY=VALUE",
                    help="a field of the reference. A bare number is in the field's own unit "
                         "(V, V/s, s, Hz, rad, cycles, m/V); a quantity in that unit is "
                         "converted ('500 ms', '2 Hz', '100 mV'); a field in V (offset, "
                         "amplitude, levels, height) also takes a position ('10 um') and one "
                         "in V/s (slope) a velocity ('5 um/s'), divided by d (the d given, "
                         "else D_LINEAR) as the reference multiplies volts by d. A list "
                         "(levels) is VALUE,VALUE,...: -p freq=0.4 -p cycles=2, "
                         "-p amplitude='10 um', -p levels='5 um,30 um,5 um'")
    tj.add_argument("--wait", action="store_true",
                    help="wait for the end and print IAE (m s) and max |e| (um); progress "
                         "on stderr: a bar with the time left when stderr is a terminal and "
                         "tqdm is installed (pip install piezod[progress]), else a line a "
                         "second")
    tj.add_argument("--json", action="store_true",
                    help="print the result as JSON: {id, state, iae (m s), max_abs (m), "
                         "on_target} with --wait, else the start_trajectory reply")
    on_target_opts(tj, "the trajectory (with --wait); --tolerance and --settle are its own "
                       "on target either way")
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
            "wait": _add_wait, "record": _add_record, "shutdown": _add_shutdown}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all, in this order) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
