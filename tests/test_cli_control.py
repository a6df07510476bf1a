"""The commands that steer a running daemon from the command line (issue 19, part 6): stop,
abort, enable, disable, clear-fault, controller get/set, move --by, reference fields with
units, trajectory --file, the progress bar, list-devices and monitor.  The CLI runs as a
subprocess against one real daemon on the simulated plant for the whole module (with the
test hooks, for a fault); every wait polls the daemon with a deadline."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import select
import struct
import subprocess
import termios

import numpy as np
import pytest

from helpers import (RATE, Client, piezod_cli, python_c, start_sim_daemon, stop_daemon,
                     wait_for)
from piezod import references
from piezod.client import DaemonError
from piezod.params import D_LINEAR
from piezod.testing.daemon import piezod_command


@pytest.fixture(scope="module")
def rd(tmp_path_factory):
    """The runtime directory of a daemon (sim, 1 kHz, test hooks on) shared by the module."""
    path = tmp_path_factory.mktemp("rd")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PIEZOD_TEST_HOOKS", "1")
        proc = start_sim_daemon(path, "--set", f"recording.directory={path / 'rec'}")
    try:
        yield path
    finally:
        stop_daemon(proc)


@pytest.fixture
def c(rd):
    with Client(runtime_dir=rd) as client:
        yield client


def cli(rd, *args, check=False):
    return piezod_cli(*args, "--runtime-dir", rd, check=check)


def cli_each(rd, cases) -> list[dict]:
    """`piezod ARGS --runtime-dir RD` for each ARGS of `cases`, one after another in one fresh
    interpreter (piezod.cli.main, the console script's function): {rc, out, err} each."""
    argvs = [[*map(str, args), "--runtime-dir", str(rd)] for args in cases]
    code = ("import contextlib, io, json, piezod.cli\n"
            "res = []\n"
            f"for argv in {argvs!r}:\n"
            "    out, err = io.StringIO(), io.StringIO()\n"
            "    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):\n"
            "        try:\n"
            "            rc = piezod.cli.main(argv)\n"
            "        except SystemExit as e:\n"
            "            rc = e.code\n"
            "    res.append({'rc': rc, 'out': out.getvalue(), 'err': err.getvalue()})\n"
            "print(json.dumps(res))")
    r = python_c(code)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.splitlines()[-1])


def assert_refused(rd, command: tuple, cases) -> None:
    """Each (args, said) of `cases`: `piezod COMMAND ARGS` exits 2 with `said` on stderr and
    prints nothing on stdout."""
    results = cli_each(rd, [(*command, *args) for args, _ in cases])
    for (args, said), r in zip(cases, results):
        assert r["rc"] == 2 and said in r["err"] and r["out"] == "", (args, r)


def state(c) -> str:
    return c.status()["state"]


def ready(c) -> None:
    """The loop running, holding inside the position limits, nothing playing or queued."""
    if state(c) == "fault":
        c.call("clear_fault")
        wait_for(lambda: state(c) == "idle", 5.0, "idle after clear_fault")
    if state(c) == "idle":
        c.enable()
        wait_for(lambda: state(c) == "running", 5.0, "running")
    wait_for(lambda: (s := c.status())["trajectory"] is None and not s["queued"], 30.0,
             "nothing playing")
    if not 5e-6 <= c.status()["setpoint"] <= 30e-6:
        c.move_to(10e-6)


def played(c, tid: int) -> np.ndarray:
    """x_d (m) of every row of the ring the trajectory `tid` set (its approach first)."""
    snap = c.call("snapshot", {"seconds": 10.0})
    data = np.frombuffer(snap["data"], dtype=snap["dtype"]).reshape(snap["shape"])
    f = snap["fields"]
    return data[data[:, f.index("traj")] == tid, f.index("x_d")]


def assert_played(c, tid: int, want: np.ndarray) -> None:
    """The trajectory's own samples (after its approach) are `want`, to 1e-12 m."""
    got = played(c, tid)
    assert len(got) >= len(want)                 # its approach first, if any
    np.testing.assert_allclose(got[-len(want):], want, rtol=0, atol=1e-12)


def nothing_loaded_since(c, tid: int) -> None:
    with pytest.raises(DaemonError, match="NOT_FOUND"):
        c.call("trajectory_status", {"id": tid + 1})


# ---------------------------------------------------------------- the loop's state

def test_the_state_commands_say_what_the_loop_does_and_reached(rd, c):
    ready(c)
    r = cli(rd, "enable", check=True)
    assert r.stdout == "enable requested: the loop is running already\n"
    assert json.loads(cli(rd, "abort", "--json", check=True).stdout) == {"held": True}
    r = cli(rd, "stop", check=True)
    assert re.fullmatch(r"stop: decelerating to rest in \d+\.\d{3} s \(trajectory \d+\)\n",
                        r.stdout)
    r = cli(rd, "disable", check=True)
    assert r.stdout == ("disable requested: the loop is running -> at its next tick it holds "
                        "the setpoint, then ramps the output to the safe voltage\n")
    wait_for(lambda: state(c) == "idle", 10.0, "idle after disable")
    assert json.loads(cli(rd, "disable", "--json", check=True).stdout) == {
        "requested": "idle", "state": "idle", "reached": True}
    r = cli(rd, "stop")
    assert r.returncode == 2 and "NOT_ENABLED" in r.stderr
    assert cli(rd, "clear-fault", check=True).stdout == \
        "clear-fault: no fault to clear; the loop is idle\n"
    r = cli(rd, "enable", check=True)
    assert r.stdout.startswith("enable requested: the loop is idle -> it closes at its next "
                               "tick")
    wait_for(lambda: state(c) == "running", 5.0, "running after enable")
    c.call("debug_stall", {"seconds": 0.3})             # 300 late ticks: an overrun fault
    wait_for(lambda: state(c) == "fault", 5.0, "fault")
    r = cli(rd, "enable")
    assert r.returncode == 2 and "FAULT" in r.stderr and "clear_fault first" in r.stderr
    r = cli(rd, "clear-fault", check=True)
    assert r.stdout.startswith("clear-fault requested: the loop is in fault -> it goes idle "
                               "at its next tick")
    wait_for(lambda: state(c) == "idle", 5.0, "idle after clear-fault")


# ---------------------------------------------------------------- controller

def test_controller_get_lists_the_gains_with_units_and_set_changes_them(rd, c):
    ready(c)
    before = c.call("get_controller")
    lines = dict(line.split(" = ", 1) for line in
                 cli(rd, "controller", "get", check=True).stdout.splitlines())
    assert list(lines) == list(before)
    assert lines["lambda1"] == f"{before['lambda1']:g} 1/s"
    assert lines["lambda2"] == f"{before['lambda2']:g} 1/s^2"
    assert lines["ki"] == f"{before['ki']:g} V/(m s)" and lines["delta"].endswith(" m/s")
    assert lines["sensor_delay"].endswith(" s") and lines["slew"].endswith(" V/s")
    assert lines["kind"] == before["kind"]
    assert lines["predictor"] == str(before["predictor"]).lower()
    assert json.loads(cli(rd, "controller", "get", "--json", check=True).stdout) == before
    try:
        r = cli(rd, "controller", "set", "lambda1=500", "slew=5 V/ms", "sensor_delay=2 ms",
                "predictor=false", "eta=4", check=True)
        assert r.stdout.startswith("controller set: lambda1 = 500 1/s, slew = 5000 V/s, "
                                   "sensor_delay = 0.002 s, predictor = false, eta = 4 V")
        now = c.call("get_controller")
        assert (now["lambda1"], now["slew"], now["sensor_delay"], now["predictor"],
                now["eta"]) == (500.0, 5000.0, 2e-3, False, 4.0)
        # checked against the daemon's declarations before anything is sent
        assert_refused(rd, ("controller", "set"), (
                            (["bogus=1"], "the controller has no parameter 'bogus'"),
                            (["lamda1=3"], "'lamda1' (did you mean 'lambda1'?)"),
                            (["lambda1=fast"], "lambda1: 'fast' is not a number"),
                            (["eta=3 m"], "eta: unit 'm' is not one of 'V', 'mV'"),
                            (["kind=pid"], "kind must be one of open, pi, smcpe, smcpe-pid"),
                            (["predictor=yes"], "predictor must be true or false, got 'yes'"),
                            (["eta=-1"], "eta must be in [0, 10000] V, got '-1'"),
                            (["delta=0"], "delta must be in (0, 1] m/s"),
                            (["eta=nan"], "eta: 'nan' is not a finite number"),
                            (["lambda1=600", "bogus=1"], "'bogus'"),
                            (["eta=1", "eta=2"], "eta is given twice"),
                            (["eta"], "expected KEY=VALUE, got 'eta'")))
        assert c.call("get_controller") == now                  # lambda1 500, not 600
    finally:
        c.call("set_controller", before)
    assert c.call("get_controller") == before


# ---------------------------------------------------------------- move --by

def test_move_by_moves_relative_to_the_setpoint(rd, c):
    ready(c)
    cli(rd, "move", "10 um", check=True)
    r = cli(rd, "move", "--by", "-2 um", check=True)
    assert r.stdout.startswith("moved by -2.0000 um to 8.0000 um in ")
    assert abs(c.status()["setpoint"] - 8e-6) < 1e-9
    cli(rd, "move", "--by=5e-7", check=True)                     # a bare number: metres
    assert abs(c.status()["setpoint"] - 8.5e-6) < 1e-9
    assert_refused(rd, ("move",), (([], "one of the arguments X --by is required"),
                                   (["9 um", "--by", "1 um"], "not allowed with argument X"),
                                   (["--by", "2 kg"], "unit 'kg' is not one of")))
    assert abs(c.status()["setpoint"] - 8.5e-6) < 1e-9


# ---------------------------------------------------------------- reference fields with units

def test_reference_fields_take_quantities_and_positions(rd, c):
    ready(c)
    r = cli(rd, "trajectory", "sine", "-p", "amplitude=1 um", "-p", "offset=10 um",
            "-p", "freq=2 Hz", "-p", "cycles=1", "--wait", "--json", check=True)
    res = json.loads(r.stdout)
    assert res["state"] == "done" and res["max_abs"] < 0.2e-6
    want = references.build("sine", {"amplitude": 1e-6 / D_LINEAR, "offset": 10e-6 / D_LINEAR,
                                      "freq": 2.0, "cycles": 1.0}, RATE, 10**7).sample(RATE)[1]
    assert len(want) == 500 and abs(want.min() - 9e-6) < 1e-12
    assert_played(c, res["id"], want)
    # a list of positions, a velocity for the V/s field, a time in ms; without --wait
    r = cli(rd, "trajectory", "ramp", "-p", "levels=12 um, 14 um,12 um", "-p",
            "slope=10 um/s", "-p", "corner=50 ms", "--json", check=True)
    tid = json.loads(r.stdout)["id"]
    c.wait_trajectory(tid, timeout=10.0)
    want = references.build("ramp", {"levels": [12e-6 / D_LINEAR, 14e-6 / D_LINEAR,
                                                12e-6 / D_LINEAR],
                                     "slope": 10e-6 / D_LINEAR, "corner": 0.05},
                            RATE, 10**7).sample(RATE)[1]
    assert len(want) == 450
    assert_played(c, tid, want)


def test_bad_reference_fields_are_named_and_nothing_is_loaded(rd, c):
    ready(c)
    sp = c.status()["setpoint"]
    mark = c.load_trajectory(x=np.full(2, sp))["id"]
    assert_refused(rd, ("trajectory",), (
                        (["sine", "-p", "amp=1"],
                         "sine has no parameter 'amp' (did you mean 'amplitude'?)"),
                        (["sine", "-p", "amplitude=2 kg"],
                         "amplitude: '2 kg' is neither V (a bare number, or 'V', 'mV') nor a "
                         "position"),
                        (["sine", "-p", "freq=1 um"], "freq: unit 'um' is not one of 'Hz'"),
                        (["sine", "-p", "phase=1 rad"], "phase: '1 rad' is not a number"),
                        (["sine", "-p", "freq=1,2"], "freq takes one value (Hz)"),
                        (["ramp", "-p", "levels=5 um,x"], "levels[1]: 'x' is neither V"),
                        (["ramp", "-p", "slope=3 um"], "slope: '3 um' is neither V/s"),
                        (["sine", "-p", "freq=1", "-p", "freq=2"], "freq is given twice"),
                        (["sine", "-p", "cycles"], "expected KEY=VALUE, got 'cycles'"),
                        (["sine", "--file-rate", "5"], "--file-rate is for --file")))
    nothing_loaded_since(c, mark)
    st = c.status()
    assert st["setpoint"] == sp and st["trajectory"] is None and not st["queued"]


# ---------------------------------------------------------------- trajectory --file

def smooth(t, span):
    """10 um up 1 um and back, at rest at both ends (m) at times t (s) over span (s)."""
    return 10e-6 + 0.5e-6 * (1 - np.cos(2 * np.pi * t / span))


def test_a_npy_file_plays_resampled_to_the_loop_rate_with_plain_progress(rd, c, tmp_path):
    ready(c)
    fr, n = 400.0, 481                                 # 1.2 s at 400 Hz
    x = smooth(np.arange(n) / fr, (n - 1) / fr)
    f = tmp_path / "x.npy"
    np.save(f, x)
    # stderr is not a terminal: plain progress lines, and tqdm is never imported
    code = ("import json, sys, piezod.cli\n"
            f"rc = piezod.cli.main(['trajectory', '--file', {str(f)!r}, '--file-rate', "
            f"'0.4 kHz', '--wait', '--runtime-dir', {str(rd)!r}])\n"
            "print(json.dumps({'rc': rc, 'tqdm': 'tqdm' in sys.modules}))")
    r = python_c(code)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert json.loads(out[-1]) == {"rc": 0, "tqdm": False}
    tid = int(re.fullmatch(r"trajectory (\d+) done: IAE \S+ m s, max \|e\| \S+ um", out[0])[1])
    assert f"{f}: 481 samples, 1201 at the loop's 1000 Hz (1.200 s)" in r.stderr
    assert re.search(rf"trajectory {tid}: running, \d+\.\d of \d+\.\d s, \|e\| \d+\.\d nm "
                     rf"max over the last second", r.stderr), r.stderr
    assert_played(c, tid, np.interp(np.arange(1201) / RATE, np.arange(n) / fr, x))


def test_csv_files_of_x_and_of_uneven_t_x_play_resampled(rd, c, tmp_path):
    ready(c)
    rng = np.random.default_rng(7)
    t = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 0.6, 200)), [0.6]]) + 3.0
    x = smooth(t - 3.0, 0.6)
    f = tmp_path / "tx.csv"
    np.savetxt(f, np.c_[t, x], delimiter=",", header="t,x", comments="", fmt="%.17g")
    r = cli(rd, "trajectory", "--file", f, "--wait", "--json", check=True)
    res = json.loads(r.stdout)
    assert res["state"] == "done"
    assert_played(c, res["id"], np.interp(t[0] + np.arange(601) / RATE, t, x))
    # one column, no header, at 250 Hz
    x1 = smooth(np.arange(101) / 250.0, 0.4)
    g = tmp_path / "x.csv"
    np.savetxt(g, x1, fmt="%.17g")
    r = cli(rd, "trajectory", "--file", g, "--file-rate", "250", "--wait", "--json",
            check=True)
    tid = json.loads(r.stdout)["id"]
    assert_played(c, tid, np.interp(np.arange(401) / RATE, np.arange(101) / 250.0, x1))


def test_h5_files_a_recording_and_a_dataset_x_play_resampled(rd, c, tmp_path):
    h5py = pytest.importorskip("h5py")
    ready(c)
    # a piezod recording of a trajectory plays its setpoints x_d again
    x0 = c.status()["setpoint"]
    first = c.load_trajectory(x=smooth(np.arange(601) / RATE, 0.6) - 10e-6 + x0)["id"]
    r = c.call("start_trajectory", {"id": first, "record": True, "approach": True})
    c.wait_trajectory(first, timeout=10)
    path = wait_for(lambda: (c.call("record_status")["last"] or {}).get("state") == "closed"
                    and c.call("record_status")["last"]["path"], 10, "the recording closed")
    assert path == r["recording"]
    from piezod.records import load

    rec = load(path)
    out = cli(rd, "trajectory", "--file", path, "--wait", check=True)
    tid = int(re.match(r"trajectory (\d+) done", out.stdout)[1])
    assert_played(c, tid, np.interp(rec["t"][0] + np.arange(len(rec)) / RATE, rec["t"],
                                     rec["x_d"]))
    # another HDF5 file: a dataset x (m) at --file-rate
    ready(c)
    f = tmp_path / "x.h5"
    x = smooth(np.arange(241) / 200.0, 1.2)
    with h5py.File(f, "w") as h:
        h["x"] = x
    out = cli(rd, "trajectory", "--file", f, "--file-rate", "200", "--wait", check=True)
    tid = int(re.match(r"trajectory (\d+) done", out.stdout)[1])
    assert_played(c, tid, np.interp(np.arange(1201) / RATE, np.arange(241) / 200.0, x))
    with h5py.File(tmp_path / "none.h5", "w") as h:
        h["y"] = x
    bad = cli(rd, "trajectory", "--file", tmp_path / "none.h5", "--file-rate", "200")
    assert bad.returncode == 2 and "neither a piezod recording nor" in bad.stderr


def test_bad_files_are_refused_before_anything_is_loaded(rd, c, tmp_path):
    ready(c)
    sp = c.status()["setpoint"]
    cap = c.hello()["limits"]["max_samples"]
    mark = c.load_trajectory(x=np.full(2, sp))["id"]

    def write(name, text):
        (tmp_path / name).write_text(text)
        return tmp_path / name

    np.save(tmp_path / "2d.npy", np.full((3, 2), 1e-5))
    np.save(tmp_path / "int.npy", np.arange(3))
    np.save(tmp_path / "three.npy", np.full(3, 1e-5))
    with open(tmp_path / "big.npy", "wb") as f:           # sparse: 801 MB, nothing on disk
        f.truncate(801_000_000)
    assert_refused(rd, ("trajectory", "--file"), (
        ([write("back.csv", "t,x\n0,1e-5\n0.1,1e-5\n0.1,1e-5\n")],
         "back.csv: t must increase strictly: t = 0.1 s at line 4 follows t = 0.1 s"),
        ([write("nan.csv", "x\n1e-5\nnan\n"), "--file-rate", "1"],
         "nan.csv: x at line 3 is nan: every x must be a finite number (m)"),
        ([write("inf.csv", "0,1e-5\ninf,1e-5\n")], "inf.csv: t at line 2 is inf"),
        ([write("head.csv", "time,pos\n0,1e-5\n")], "header 'time,pos'"),
        ([write("three.csv", "0,1e-5,1\n")], "three.csv has 3 columns"),
        ([write("word.csv", "x\n1e-5\nabc\n"), "--file-rate", "1"],
         "word.csv: line 3, column 1: 'abc' is not a number"),
        ([write("ragged.csv", "1e-5\n1e-5\n3,4\n"), "--file-rate", "1"],
         "ragged.csv: line 3 has 2 columns, the lines before it 1"),
        ([write("one.csv", "1e-5\n"), "--file-rate", "1"], "holds 1 sample(s): at least 2"),
        ([write("empty.csv", "t,x\n")], "empty.csv holds 0 samples: at least 2"),
        ([write("short.csv", "t,x\n0\n1\n")], "the header names 2 columns (t,x), the rows "
                                               "have 1"),
        ([tmp_path / "back.csv", "--file-rate", "1"], "has a t column"),
        ([tmp_path / "three.npy"], "holds no times (t): give its sample rate, --file-rate"),
        ([tmp_path / "2d.npy", "--file-rate", "1"],
         "a 1-D array of floats (positions, m) is needed, got float64 of shape (3, 2)"),
        ([tmp_path / "int.npy", "--file-rate", "1"], "got int64 of shape (3,)"),
        # 2 intervals at this rate are cap ticks: cap + 1 samples, one too many
        ([tmp_path / "three.npy", "--file-rate", repr(2 * RATE / cap)],
         f"{cap + 1} samples at the loop's 1000 Hz, over the daemon's max_samples ({cap})"),
        ([tmp_path / "big.npy", "--file-rate", "1"],
         "big.npy is 801 MB: a trajectory file may be at most 800 MB"),
        ([write("x.txt", "1e-5\n1e-5\n"), "--file-rate", "1"], "a trajectory file is .npy, .csv or .h5"),
        ([tmp_path / "none.csv"], "No such file or directory"),
        ([tmp_path / "three.npy", "--file-rate", "0"], "--file-rate must be positive"),
        ([tmp_path / "three.npy", "--file-rate", "1", "-p", "freq=1"],
         "-p/--param is for a named reference, not --file"),
        ([tmp_path / "three.npy", "sine"], "not allowed with argument --file")))
    nothing_loaded_since(c, mark)
    st = c.status()
    assert st["setpoint"] == sp and st["trajectory"] is None and not st["queued"]


# ---------------------------------------------------------------- on a terminal

def on_a_terminal(args, stream: str) -> tuple[str, subprocess.CompletedProcess]:
    """Run `piezod ARGS` with its stderr or stdout (`stream`) on a 100-column pseudo-terminal:
    what it wrote there, and the process (the other stream captured)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    kw = {"stderr": slave, "stdout": subprocess.PIPE} if stream == "stderr" else \
        {"stdout": slave, "stderr": subprocess.PIPE}
    p = subprocess.Popen(piezod_command(*map(str, args)), text=True, **kw)
    os.close(slave)
    seen = b""
    while select.select([master], [], [], 30)[0]:
        try:
            chunk = os.read(master, 65536)
        except OSError:               # the child closed its end
            break
        if not chunk:
            break
        seen += chunk
    os.close(master)
    out, err = p.communicate(timeout=30)
    return seen.decode(), subprocess.CompletedProcess(p.args, p.returncode, out, err)


def test_wait_on_a_terminal_draws_a_bar_with_the_time_left(rd, c, tmp_path):
    pytest.importorskip("tqdm")
    ready(c)
    f = tmp_path / "x.npy"
    np.save(f, smooth(np.arange(301) / 250.0, 1.2))
    seen, p = on_a_terminal(["trajectory", "--file", f, "--file-rate", "250", "--wait",
                             "--runtime-dir", rd], "stderr")
    assert p.returncode == 0, seen
    tid = re.match(r"trajectory (\d+) done", p.stdout)[1]
    bars = [b for b in seen.split("\r") if b.startswith(f"trajectory {tid}:")]
    assert re.search(r"\d+%\|.*\| \d+\.\d/\d+\.\d s, running, \d+\.\d s left", bars[0]), bars
    assert re.search(r"100%\|.*\| (\d+\.\d)/\1 s, done, 0\.0 s left", bars[-1]), bars
    # the live error: the largest |e| over the second before each bar update, nm
    assert any(re.search(r"s left, \|e\| \d+\.\d nm$", b) for b in bars), bars
    assert f"trajectory {tid}: running," not in seen        # no plain lines


def test_monitor_shows_position_setpoint_error_and_voltage(rd, c):
    ready(c)
    c.move_to(12e-6)
    line = re.compile(r"t +(\d+\.\d{3}) s \| running +\| x +(-?\d+\.\d{4}) um \| x_d +"
                      r"(-?\d+\.\d{4}) um \| e +([-+]\d+\.\d) nm \| u +(-?\d+\.\d{3}) V"
                      r"( \| on target)?")
    r = cli(rd, "monitor", "--seconds", "0.6", "--interval", "0.1", check=True)
    rows = [line.fullmatch(s) for s in r.stdout.splitlines()]
    assert len(rows) >= 3 and all(rows) and "\r" not in r.stdout, r.stdout
    u = c.status()["voltage"]
    times = [float(m[1]) for m in rows]
    assert times == sorted(times) and len(set(times)) == len(times)
    for m in rows:
        assert m[3] == "12.0000" and abs(float(m[2]) - 12.0) < 0.05
        assert abs(float(m[4])) < 50 and abs(float(m[5]) - u) < 1.0
    assert rows[-1][6] == " | on target"      # a hold 0.6 s after the move: flag 16
    # on a terminal: one line redrawn in place
    seen, p = on_a_terminal(["monitor", "--seconds", "0.6", "--interval", "0.1",
                             "--runtime-dir", rd], "stdout")
    assert p.returncode == 0, p.stderr
    frames = seen.rstrip("\r\n").split("\r")[1:]
    assert len(frames) >= 3 and all(line.match(s) for s in frames), seen
    assert seen.count("\n") == 1
    r = cli(rd, "monitor", "--seconds", "0")
    assert r.returncode == 2 and "--seconds must be positive" in r.stderr


# ---------------------------------------------------------------- list-devices

def test_list_devices_matches_thorlabs_ports_and_the_configs_naming_them(tmp_path):
    from serial.tools.list_ports_common import ListPortInfo

    from piezod.cli.control import thorlabs_devices
    from piezod.daemon.config import load_config

    def port(device, vid, pid, serial):
        p = ListPortInfo(device, skip_link_detection=True)
        p.vid, p.pid, p.serial_number = vid, pid, serial
        return p

    ports = [port("/dev/ttyUSB0", 0x0403, 0xFAF0, "29250001"),
             port("/dev/ttyUSB1", 0x0403, 0xFAF0, "59000002"),
             port("/dev/ttyUSB2", 0x0403, 0x6001, "29250003"),      # another FTDI device
             port("/dev/ttyS0", None, None, None),
             port("/dev/ttyUSB3", 0x0403, 0xFAF0, "83000001")]      # a Thorlabs cube of
    link = tmp_path / "kpz"                                         # another model
    link.symlink_to("/dev/ttyUSB0")
    a = tmp_path / "a.toml"
    a.write_text('[daemon]\nbackend = "apt"\n[apt]\nkpz101 = "29250001"\n'
                 'ksg101 = "/dev/ttyUSB1"\n')
    b = tmp_path / "b.toml"
    b.write_text(f'[daemon]\nbackend = "apt"\n[apt]\nkpz101 = "{link}"\nksg101 = "59999999"\n')
    found = thorlabs_devices(ports, {str(a): load_config(a), str(b): load_config(b)})
    assert [(d["port"], d["serial"], d["model"], d["named_by"]) for d in found] == [
        ("/dev/ttyUSB0", "29250001", "KPZ101", [(str(a), "apt.kpz101"), (str(b), "apt.kpz101")]),
        ("/dev/ttyUSB1", "59000002", "KSG101", [(str(a), "apt.ksg101")]),
        ("/dev/ttyUSB3", "83000001", None, [])]
    assert thorlabs_devices(ports[2:4]) == []


def test_list_devices_on_a_machine_without_cubes(tmp_path):
    from serial.tools.list_ports import comports

    from piezod.cli.control import thorlabs_devices

    if thorlabs_devices(comports()):
        pytest.skip("a Thorlabs cube is connected here")
    r = piezod_cli("list-devices", check=True)
    assert r.stdout == "no Thorlabs KPZ101/KSG101 found\n"
    cfg = tmp_path / "apt.toml"
    cfg.write_text('[daemon]\nbackend = "apt"\n[apt]\nkpz101 = "29250001"\n'
                   'ksg101 = "/dev/ttyUSB7"\n')
    r = piezod_cli("list-devices", "--config", cfg, check=True)
    assert r.stdout.splitlines() == ["no Thorlabs KPZ101/KSG101 found",
                                     f"{cfg}: apt.kpz101 = '29250001' is not connected",
                                     f"{cfg}: apt.ksg101 = '/dev/ttyUSB7' is not connected"]
    assert json.loads(piezod_cli("list-devices", "--config", cfg, "--json",
                                 check=True).stdout) == {
        "devices": [], "not_found": [
            {"config": str(cfg), "key": "apt.kpz101", "value": "29250001"},
            {"config": str(cfg), "key": "apt.ksg101", "value": "/dev/ttyUSB7"}]}
    bad = tmp_path / "bad.toml"
    bad.write_text('[apt]\nkpz101 = 5\n')
    r = piezod_cli("list-devices", "--config", bad)
    assert r.returncode == 2 and r.stderr.startswith(f"piezod: error: {bad}:")
