"""The daemon's own recordings to HDF5 (issue 19): record_start / record_stop /
record_status, start_trajectory record=true, the files' layout, gaps, refusals; and
piezod.records.load, the one reader of every record the project writes.

Most run against an in-process daemon (a real RtLoop on the simulated plant at 1 kHz, the
handlers called through the command table with their declared parameters checked, the
serve loop's periodic work done while waiting); the last one against a daemon subprocess
through the CLI.  Waits are for conditions, with deadlines."""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
import pytest

from piezod import __version__, records
from piezod.daemon.commands.params import check
from piezod.protocol import Code, ProtocolError
from piezod.records import RECORD_FIELDS, BadRecord
from helpers import RATE, Client, in_process_daemon, piezod_cli, start_sim_daemon, stop_daemon, \
    wait_for


@contextmanager
def daemon_in(tmp_path: Path, recdir: Path | str, **overrides):
    """An in-process daemon recording to `recdir`; its recorder closed after the block."""
    with in_process_daemon(tmp_path / "rt", **{"recording.directory": str(recdir),
                                                **overrides}) as d:
        try:
            yield d
        finally:
            d.recorder.close(timeout=10.0)


def call(d, cmd, **params):
    """A command as the dispatcher runs it: its parameters checked, then its handler."""
    c = d.commands[cmd]
    return c.handler(d, check(c.params, params, d), [])


def refused(code: Code, d, cmd, **params) -> ProtocolError:
    with pytest.raises(ProtocolError) as ei:
        call(d, cmd, **params)
    assert ei.value.code is code, ei.value.message
    return ei.value


def closed(d, path: str, timeout: float = 15.0) -> dict:
    """record_status.last for `path` once its writer has closed it."""
    def done():
        last = call(d, "record_status")["last"]
        return last if last and last["path"] == path and last["state"] != "recording" else None
    return wait_for(done, timeout, f"the recording {path} is closed", each=d.periodic)


def enabled(d, x: float = 10e-6):
    """The output enabled, the setpoint moved to `x` (m), inside the position limits, at rest."""
    if d.loop.state != "running":
        call(d, "enable_output")
        wait_for(lambda: d.loop.state == "running", 10, "running", each=d.periodic)
    m = call(d, "move_to", x=x)
    wait_for(lambda: call(d, "trajectory_status", id=m["id"])["state"] == "done", 20,
             "the move is done", each=d.periodic)


@pytest.fixture
def recdir(tmp_path):
    return tmp_path / "recordings"


def test_a_recording_has_every_row_in_seq_order_and_the_file_says_what_ran(tmp_path, recdir):
    with daemon_in(tmp_path, recdir) as d:
        r = call(d, "record_start", name="run-1", seconds=0.5)
        assert r["path"] == str(recdir / "run-1.h5") and r["seconds"] == 0.5
        assert Path(r["part"]).exists() and not Path(r["path"]).exists()
        st = wait_for(lambda: d.status()["recording"], 5, "status.recording",
                      each=d.periodic)
        assert st["path"] == r["path"] and st["gap_rows"] == 0
        refused(Code.BUSY, d, "record_start", name="run-2")        # one at a time
        last = closed(d, r["path"])
        assert last["state"] == "closed" and last["rows"] == 500 and last["gap_rows"] == 0
        assert d.status()["recording"] is None
        assert sorted(p.name for p in recdir.iterdir()) == ["run-1.h5"]     # no .part left
        rec = records.load(r["path"])
    assert rec.layout == "h5" and rec.rate == RATE and len(rec) == 500 and rec.gaps == 0
    seq = rec["seq"]
    assert seq.dtype == np.int64 and seq[0] == r["started_seq"]
    assert np.all(np.diff(seq) == 1)                                # contiguous
    # row seq is tick seq: t as the loop computes it, (seq * period_ns) * 1e-9
    assert rec.attrs["period_ns"] == 1_000_000
    assert np.array_equal(rec["t"], (seq * rec.attrs["period_ns"]) * 1e-9)
    assert rec.units == {**dict(RECORD_FIELDS), "seq": "1"}
    a = rec.attrs
    assert a["piezod_version"] == __version__ and a["complete"] and a["rows"] == 500
    assert a["gap_rows"] == 0 and a["gaps"] == [] and a["ended"] == "seconds recorded"
    assert a["config"]["loop"]["rate"] == RATE and a["controller"]["kind"] == "smcpe-pid"
    assert a["model"]["name"] == "pk4fyc2-model" and len(a["model"]["sha256"]) == 64
    assert a["backend"] == "sim" and a["backend_serials"] is None
    # the clock mapping: tick 0's CLOCK_REALTIME, so the rows' wall-clock times are recent
    wall = a["t0_realtime_ns"] * 1e-9 + rec["t"]
    now = __import__("time").time()
    assert 0 < now - wall[-1] < 60
    assert a["t0_monotonic_ns"] > 0 and a["t0_realtime"].endswith("Z")


def test_start_trajectory_record_true_spans_the_trajectory_and_x_d_is_its_setpoints(
        tmp_path, recdir):
    with daemon_in(tmp_path, recdir) as d:
        enabled(d)
        x0 = d.status()["setpoint"]
        n = 800
        tt = np.arange(n) / RATE
        x = x0 + 0.5e-6 * (1 - np.cos(2 * np.pi * tt / tt[-1]))
        t = d.registry.new("upload", x, *(np.gradient(x, 1 / RATE), np.zeros(n)))
        t.v[0] = 0.0
        out = call(d, "start_trajectory", id=t.id, record=True)
        path = out["recording"]
        assert Path(path).name.startswith(f"trajectory-{t.id}-") and path.endswith(".h5")
        last = closed(d, path)
        assert last["state"] == "closed" and last["trajectory"] == t.id
        rec = records.load(path)
    assert len(rec) == n and rec.gaps == 0
    assert rec["seq"][0] == t.start_tick and np.all(np.diff(rec["seq"]) == 1)
    assert np.array_equal(rec["x_d"], x)                 # exactly the setpoints played
    assert np.all(rec["traj"] == t.id)
    assert rec.attrs["trajectory"] == t.id and rec.attrs["ended"] == "trajectory played"


def test_a_refused_trajectory_makes_no_file_and_a_recording_refuses_record_true(
        tmp_path, recdir):
    with daemon_in(tmp_path, recdir) as d:
        enabled(d)
        x0 = d.status()["setpoint"]
        far = np.full(100, x0 + 1e-6)                         # does not start at the setpoint
        t = d.registry.new("upload", far, np.zeros(100), np.zeros(100))
        refused(Code.LIMIT, d, "start_trajectory", id=t.id, record=True)
        assert t.state.value == "loaded" and list(recdir.iterdir()) == []
        r = call(d, "record_start", name="busy")
        near = np.full(100, x0)
        t2 = d.registry.new("upload", near, np.zeros(100), np.zeros(100))
        refused(Code.BUSY, d, "start_trajectory", id=t2.id, record=True)
        assert t2.state.value == "loaded"                     # nothing started
        stop = call(d, "record_stop")
        assert stop["path"] == r["path"] and stop["state"] == "closing"
        refused(Code.BUSY, d, "record_stop")                  # nothing recorded now
        last = closed(d, r["path"])
        assert last["ended"] == "record_stop" and last["rows"] == stop["rows"]
        assert records.load(r["path"]).attrs["ended"] == "record_stop"


def test_a_stalled_writer_shows_its_gap_in_the_file(tmp_path, recdir):
    """The writer stalls (a test hook) with a queue of 2 blocks and a ring of 1024 rows: the
    rows the ring overwrote before the serve loop copied them are a gap, in `gaps`."""
    with daemon_in(tmp_path, recdir, **{"telemetry.ring": 1.0}) as d:
        assert d.loop.capacity == 1024
        d.recorder.queue_blocks = 2
        d.recorder.stall = threading.Event()                  # clear: the writer waits
        r = call(d, "record_start", name="gappy", seconds=2.5)
        wait_for(lambda: d.recorder.status()["gap_rows"] >= 300, 10, "a gap of 300 rows",
                 each=d.periodic)
        d.recorder.stall.set()
        last = closed(d, r["path"])
        rec = records.load(r["path"])
    assert last["gap_rows"] == rec.gaps > 0 and rec.attrs["gap_rows"] == rec.gaps
    seq = rec["seq"]
    assert len(rec) + rec.gaps == 2500                        # every row is there or a gap
    jumps = np.flatnonzero(np.diff(seq) != 1)
    assert len(jumps) == len(rec.attrs["gaps"]) >= 1
    for j, (first, count) in zip(jumps, rec.attrs["gaps"]):
        assert seq[j] + 1 == first and seq[j + 1] == first + count
    assert rec.gaps >= 300 and len(rec) >= 100     # the queue's 2 blocks were kept
    assert seq[0] == r["started_seq"] and seq[-1] == r["started_seq"] + 2499
    with h5py.File(r["path"]) as f:
        assert f["gaps"].attrs["columns"] == "first_missing_seq, count"


@pytest.mark.parametrize("params,words", [
    ({"name": "../x"}, "name must be a file stem"),
    ({"name": "a/b"}, "name must be a file stem"),
    ({"name": ""}, "name must be a file stem"),
    ({"name": "x" * 65}, "name must be a file stem"),
    ({"name": ".hidden"}, "name must be a file stem"),
    ({"name": 5}, "name must be a string"),
    ({"seconds": 0}, "seconds must be in (0, 86400] s"),
    ({"seconds": 86401}, "seconds must be in (0, 86400] s"),
    ({"seconds": float("nan")}, "seconds must be a finite number"),
    ({"path": "/tmp/x"}, "unknown parameter 'path'"),
])
def test_bad_record_start_params_are_bad_params_and_make_nothing(tmp_path, recdir, params,
                                                                  words):
    with daemon_in(tmp_path, recdir) as d:
        e = refused(Code.BAD_PARAMS, d, "record_start", **params)
        assert words in e.message
        assert not recdir.exists() and d.recorder.report()["recording"] is None
    assert not (tmp_path / "x").exists() and not Path("/tmp/x.h5").exists()


def test_a_directory_that_cannot_be_made_is_a_clear_error(tmp_path):
    """check-config refuses it (below); one that goes bad while the daemon runs is refused at
    record_start, naming it."""
    blocker = tmp_path / "file"
    with daemon_in(tmp_path, blocker / "sub") as d:
        blocker.write_text("not a directory")
        e = refused(Code.BAD_PARAMS, d, "record_start", name="x")
        assert f"cannot record in {blocker / 'sub'}" in e.message
        assert "Not a directory (ENOTDIR)" in e.message and "[recording] directory" in e.message
        assert d.recorder.report()["recording"] is None
    assert blocker.read_text() == "not a directory"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only directory anyway")
def test_a_directory_not_writable_is_a_clear_error(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    with daemon_in(tmp_path, ro) as d:
        e = refused(Code.BAD_PARAMS, d, "record_start", name="x")
        assert "Permission denied (EACCES)" in e.message
    assert list(ro.iterdir()) == []


def test_an_existing_file_is_never_overwritten(tmp_path, recdir, monkeypatch):
    from piezod.daemon.commands import recording

    recdir.mkdir()
    (recdir / "keep.h5").write_bytes(b"an older recording")
    monkeypatch.setattr(recording, "_stamp", lambda: "T")
    with daemon_in(tmp_path, recdir) as d:
        e = refused(Code.BAD_PARAMS, d, "record_start", name="keep")
        assert "keep.h5 (or its .part) exists" in e.message
        paths = []
        for _ in range(2):                            # a default name gets a suffix instead
            r = call(d, "record_start", seconds=0.05)
            paths.append(Path(r["path"]).name)
            closed(d, r["path"])
    assert paths == ["piezod-T.h5", "piezod-T-1.h5"]
    assert (recdir / "keep.h5").read_bytes() == b"an older recording"


def test_without_h5py_record_start_says_how_to_get_it(tmp_path, recdir, monkeypatch):
    from piezod.daemon import recorder

    monkeypatch.setattr(recorder, "h5py_available", lambda: False)
    with daemon_in(tmp_path, recdir) as d:
        e = refused(Code.BAD_PARAMS, d, "record_start", name="x")
        assert e.message == "h5py is not installed: pip install 'piezod[record]'"
        assert not recdir.exists()


@pytest.mark.parametrize("value,words", [
    ("rec", "not an absolute path"),
    ("$PIEZOD_UNSET_FOR_TEST/rec", "names a variable that is not set"),
    ("FILE", "is not a directory"),
    ("FILE/sub", "cannot be made"),
])
def test_check_config_refuses_a_bad_recording_directory(tmp_path, value, words):
    from piezod.daemon.config import ConfigError, parse_config

    f = tmp_path / "f"
    f.write_text("x")
    value = value.replace("FILE", str(f))
    with pytest.raises(ConfigError) as ei:
        parse_config(f'[recording]\ndirectory = "{value}"\n', "p.toml")
    (p,) = ei.value.problems
    assert p.key == "recording.directory" and words in p.message and p.line == 2
    ok = parse_config(f'[recording]\ndirectory = "{tmp_path}/new/rec"\n')
    assert ok.get("recording.directory") == f"{tmp_path}/new/rec"


# ---------------------------------------------------------------- the one reader

def _excite_npz(tmp_path) -> Path:
    from piezod.offline.identify import excite_offline, save_record

    return save_record(excite_offline("pk4fyc2", "ramp", 1000.0, 2e-9, 0), tmp_path / "ex.npz")


def test_records_load_reads_every_layout_the_project_writes(tmp_path):
    from piezod.cli import main
    from piezod.client.recordfile import save_npz

    f = [n for n, _ in RECORD_FIELDS]
    data = np.zeros((300, len(f)))
    data[:, 0] = np.arange(300) / 2000.0
    client_npz = save_npz(tmp_path / "c.npz", data=data, fields=np.array(f),
                          units=np.array([u for _, u in RECORD_FIELDS]), rate=2000.0, gaps=7)
    rec = records.load(client_npz)
    assert rec.layout == "record-npz" and rec.rate == 2000.0 and rec.gaps == 7
    assert len(rec) == 300 and rec.units["p_est"] == "N" and list(rec.fields) == f

    rec = records.load(_excite_npz(tmp_path))
    assert rec.layout == "columns-npz" and rec.rate == 1000.0 and rec.gaps == 0
    assert set(rec.fields) == {"t", "u", "x"} and rec.units == {"t": "s", "u": "V", "x": "m"}
    assert rec.attrs["signal"] == "ramp"

    sim = tmp_path / "sim.npz"
    assert main(["simulate", "--reference", "step-1um", "--rate", "1000", "--out",
                 str(sim)]) == 0
    rec = records.load(sim)
    assert rec.rate == 1000.0 and {"t", "x", "x_true", "x_d", "u"} <= set(rec.fields)
    assert rec.units["x_true"] == "m" and rec.units["p_est"] == "N" and "rate" not in rec.fields


def _h5(tmp_path, edit=None) -> Path:
    """A small file of the daemon's layout, written as the writer does, then `edit`ed."""
    p = tmp_path / "r.h5"
    with h5py.File(p, "w") as f:
        f.attrs.update({"format": records.H5_FORMAT, "format_version": 1, "rate_hz": 1000.0,
                        "gap_rows": 0, "config": "{}", "backend_serials": "null"})
        for name, unit in RECORD_FIELDS:
            f.create_dataset(name, data=np.zeros(10)).attrs["units"] = unit
        f.create_dataset("seq", data=np.arange(10, dtype=np.int64)).attrs["units"] = "1"
        f.create_dataset("gaps", shape=(0, 2), maxshape=(None, 2), dtype="i8")
        if edit:
            edit(f)
    return p


@pytest.mark.parametrize("edit,words", [
    (lambda f: f.__delitem__("x_d"), "missing dataset 'x_d'"),
    (lambda f: (f.__delitem__("u"), f.create_dataset("u", data=np.zeros(9))
                .attrs.__setitem__("units", "V")), "fields of different lengths"),
    (lambda f: (f.__delitem__("u"), f.create_dataset("u", data=np.zeros((10, 2)))
                .attrs.__setitem__("units", "V")), "field u has shape (10, 2)"),
    (lambda f: f.attrs.__setitem__("rate_hz", float("nan")), "positive finite rate"),
    (lambda f: f.attrs.__setitem__("format", "other"), "not a piezod recording"),
    (lambda f: f["t"].attrs.__delitem__("units"), "dataset 't' has no units"),
    (lambda f: f.attrs.__setitem__("gap_rows", 3), "not the sum of the gaps"),
    (lambda f: f["seq"].__setitem__(5, 2), "seq must be integers that increase"),
])
def test_a_bad_hdf5_file_is_refused_naming_what_is_wrong(tmp_path, edit, words):
    assert len(records.load(_h5(tmp_path))) == 10
    with pytest.raises(BadRecord) as ei:
        records.load(_h5(tmp_path, edit))
    assert words in str(ei.value) and str(tmp_path / "r.h5") in str(ei.value)


@pytest.mark.parametrize("arrays,words", [
    ({"data": np.zeros((5, 3)), "fields": np.array(["t", "x"])}, "data has shape (5, 3)"),
    ({"data": np.zeros((5, 2)), "fields": np.array(["t", "x"]), "rate": np.nan},
     "positive finite rate"),
    ({"t": np.arange(5.0), "x": np.zeros(4)}, "fields of different lengths (t 5, x 4)"),
    ({"t": np.zeros(5), "q": np.zeros(5), "rate": 10.0}, "field q has no unit"),
    ({"x": np.zeros(5)}, "has no rate"),
])
def test_a_bad_npz_file_is_refused_naming_what_is_wrong(tmp_path, arrays, words):
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    with pytest.raises(BadRecord, match=None) as ei:
        records.load(p)
    assert words in str(ei.value)
    txt = tmp_path / "t.txt"
    txt.write_text("hello")
    with pytest.raises(BadRecord, match="not an npz file, nor an HDF5 file"):
        records.load(txt)


def test_plot_and_identify_read_the_daemon_s_recordings(tmp_path, recdir):
    """plot draws an HDF5 recording; identify reads one (and refuses a recording with a gap)."""
    from piezod.offline.identify import IdentifyError, load_record
    from piezod.cli import main

    with daemon_in(tmp_path, recdir) as d:
        r = call(d, "record_start", name="p", seconds=0.3)
        closed(d, r["path"])
    assert main(["plot", r["path"], "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").stat().st_size > 10000
    with pytest.raises(IdentifyError, match="too short|no excitation"):
        load_record(r["path"])            # read, then refused for what it holds, not its format
    gappy = _h5(tmp_path, lambda f: (f["gaps"].resize((1, 2)), f["gaps"].__setitem__(0, (3, 4)),
                                     f.attrs.__setitem__("gap_rows", 4)))
    with pytest.raises(IdentifyError, match="4 rows are missing"):
        load_record(gappy)


# ---------------------------------------------------------------- a real daemon

def test_piezod_record_format_h5_and_a_shutdown_mid_recording(tmp_path):
    """`piezod record --format h5` through a daemon subprocess prints the path the daemon
    wrote; a recording running at SIGTERM is closed whole with the rows up to the end."""
    rd, recdir = tmp_path / "rt", tmp_path / "rec"
    rd.mkdir(mode=0o700)
    proc = start_sim_daemon(rd, "--set", f"recording.directory={recdir}")
    try:
        r = piezod_cli("record", "--format", "h5", "--seconds", "0.5", "--runtime-dir", rd,
                       "cli-run", check=True)
        assert f"to {recdir / 'cli-run.h5'} (on the daemon's machine)" in r.stdout
        assert "500 rows, no gaps" in r.stdout
        rec = records.load(recdir / "cli-run.h5")
        assert len(rec) == 500 and rec.gaps == 0 and np.all(np.diff(rec["seq"]) == 1)
        bad = piezod_cli("record", "--format", "h5", "--seconds", "1", "--runtime-dir", rd,
                         "../up")
        assert bad.returncode == 2 and "the name must be a file stem" in bad.stderr
        with Client(runtime_dir=rd) as c:
            started = c.record_start(name="cut")
            wait_for(lambda: (c.status()["recording"] or {}).get("rows", 0) > 100, 10,
                     "rows recorded")
    finally:
        stop_daemon(proc)
    assert proc.returncode == 0
    rec = records.load(recdir / "cut.h5")
    assert rec.attrs["ended"] == "the daemon stopped" and rec.attrs["complete"]
    assert rec["seq"][0] == started["started_seq"] and rec.gaps == 0
    assert np.all(np.diff(rec["seq"]) == 1) and len(rec) > 100
    assert sorted(p.name for p in recdir.iterdir()) == ["cli-run.h5", "cut.h5"]
