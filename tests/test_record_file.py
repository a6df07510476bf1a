"""`piezod record` / Client.record cannot leave a corrupt file (issue 16, item 15): a
missing directory is refused before anything is collected, and a write that fails leaves
no file (and an older record of the same name as it was), with one line naming the path
and the OS error, exit status 2, no traceback.

A full disk is stood in for by RLIMIT_FSIZE in the recording process: its writes past the
limit fail with EFBIG, as they would with ENOSPC on a full filesystem (mounting a small
tmpfs needs privileges a test run does not have), through the same code path."""

from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

from piezod.client import Client, RecordError
from piezod.errors import PiezodError
from piezod.records import RECORD_FIELDS
from helpers import RATE, piezod_cli, python_c, start_sim_daemon, stop_daemon

FSIZE = 4096         # bytes a file may grow to in the recording process (RLIMIT_FSIZE)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    rd = tmp_path_factory.mktemp("rec")
    proc = start_sim_daemon(rd)
    yield rd
    stop_daemon(proc)


def test_record_to_a_missing_directory_is_refused_before_collecting(daemon, tmp_path):
    out = tmp_path / "nowhere" / "rec.npz"
    # --timeout 0.3 s: a client that went to the daemon first would end in a timeout
    # message (no daemon answers on this runtime directory), not in the path's
    r = piezod_cli("record", "--seconds", "0.5", "--runtime-dir", tmp_path, "--timeout", "0.3",
                   out, timeout=30)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert f"cannot record to {out}" in r.stderr
    assert "No such file or directory" in r.stderr and "ENOENT" in r.stderr
    assert not out.parent.exists()
    with Client(runtime_dir=daemon) as c, pytest.raises(RecordError) as ei:
        c.record(0.5, out)
    assert isinstance(ei.value, PiezodError) and ei.value.errno == errno.ENOENT
    assert ei.value.filename == str(out) and str(out) in str(ei.value)


def test_a_failed_write_leaves_no_file_and_the_old_record_as_it_was(daemon, tmp_path):
    out = tmp_path / "rec.npz"
    out.write_bytes(b"the previous record")
    argv = ["record", "--seconds", "1", "--runtime-dir", str(daemon), str(out)]
    code = (f"import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, "
            f"({FSIZE}, {FSIZE})); from piezod.cli import main; sys.exit(main({json.dumps(argv)}))")
    r = python_c(code)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert f"cannot write {out}: File too large (EFBIG)" in r.stderr
    assert out.read_bytes() == b"the previous record"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.npz"]     # no temporary left


def test_a_record_is_written_whole_under_the_name_returned(daemon, tmp_path):
    with Client(runtime_dir=daemon) as c:
        path = c.record(0.2, tmp_path / "run")
    assert path == tmp_path / "run.npz"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]
    d = np.load(path)
    assert d["data"].shape == (round(0.2 * RATE), len(RECORD_FIELDS)) and float(d["rate"]) == RATE


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only directory anyway")
def test_record_to_a_directory_not_writable_is_refused(daemon, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    with Client(runtime_dir=daemon) as c, pytest.raises(RecordError, match="Permission denied"):
        c.record(0.2, ro / "rec.npz")
    assert list(ro.iterdir()) == []


def test_bad_seconds_are_refused_by_the_client(daemon, tmp_path):
    with Client(runtime_dir=daemon) as c:
        for bad in (0, -1.0, float("nan"), float("inf"), "1"):
            with pytest.raises(PiezodError, match="seconds"):
                c.record(bad, tmp_path / "x.npz")
    assert list(tmp_path.iterdir()) == []
