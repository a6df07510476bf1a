"""End to end: a real daemon subprocess on the simulated plant, real ZeroMQ sockets."""

import os
import signal
import subprocess
import sys
import tempfile
import time

import msgpack
from piezod.records import RECORD_FIELDS
import numpy as np
import pytest
import zmq

from piezod.client import Client, DaemonError
from piezod.testing.daemon import start_daemon as _start, stop_daemon
from piezod.protocol import Code, encode_request
from helpers import sigterm_and_watch_the_ramp

RATE = 1000.0


def start_daemon(runtime_dir, *extra):
    return _start(["--sim", "--rate", str(RATE), "--runtime-dir", str(runtime_dir), *extra],
                  runtime_dir)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    rd = tmp_path_factory.mktemp("rt")
    proc = start_daemon(rd)
    yield rd
    stop_daemon(proc)


@pytest.fixture
def client(daemon):
    with Client(runtime_dir=daemon, timeout=5.0) as c:
        if c.status()["state"] != "running":
            c.enable()
        yield c


def test_hello_describes_protocol_units_limits(client):
    h = client.hello()
    assert h["protocol"] == 1 and h["backend"] == "sim" and h["rate_hz"] == RATE
    assert h["units"]["position"] == "m" and h["limits"]["u_max"] == 150.0
    assert "move_to" in h["commands"] and "smcpe-pid" in h["controllers"]


def test_move_to_arrives(client):
    r = client.move_to(20e-6, wait=True)
    assert r["duration"] < 4.0
    st = client.status()
    assert st["state"] == "running"
    assert abs(st["setpoint"] - 20e-6) < 1e-12
    assert abs(st["position"] - 20e-6) < 0.1e-6


@pytest.mark.parametrize("name,bound", [("sine", 5e-7), ("ramp", 3e-7)])
def test_paper_references_track(client, name, bound):
    r = client.run_trajectory(name)
    assert r.state == "done"
    assert len(r.x) == pytest.approx(15.0 * RATE, rel=0.02)
    # simulated at 1 kHz the daemon tracks like `piezod simulate` (~1e-7 m s); loose bound
    assert r.iae < bound
    assert r.max_abs < 0.2e-6


def test_telemetry_is_gap_free_and_ordered(client):
    blocks = []
    client.move_to(10e-6, wait=False)
    for b in client.subscribe(timeout=2.0):
        blocks.append(b)
        if len(blocks) >= 15:
            break
    assert all(b.gap == 0 for b in blocks[1:])
    seqs = [b.seq for b in blocks]
    assert seqs == sorted(seqs)
    t = np.concatenate([b["t"] for b in blocks])
    np.testing.assert_allclose(np.diff(t), 1.0 / RATE, rtol=1e-6)


def raw(daemon, frames):
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(f"ipc://{daemon}/command.sock")
    s.send_multipart(frames)
    assert s.poll(5000), "no reply"
    rep = msgpack.unpackb(s.recv_multipart()[0], raw=False)
    s.close()
    return rep


@pytest.mark.parametrize("frames,code", [
    ([b"\xc1\xc1garbage"], Code.BAD_MESSAGE),
    ([msgpack.packb([1, 2, 3])], Code.BAD_MESSAGE),
    ([msgpack.packb({"v": 9, "id": 1, "cmd": "status"})], Code.BAD_VERSION),
    ([msgpack.packb({"v": 1, "id": 1.5, "cmd": "status"})], Code.BAD_MESSAGE),
    ([encode_request(7, "teleport")], Code.UNKNOWN_COMMAND),
    ([encode_request(8, "move_to", {})], Code.BAD_PARAMS),
    ([encode_request(9, "move_to", {"x": "far"})], Code.BAD_PARAMS),
    ([encode_request(10, "move_to", {"x": 1.0})], Code.LIMIT),
    ([encode_request(11, "load_trajectory", {"name": "zigzag"})], Code.BAD_PARAMS),
    ([encode_request(12, "load_trajectory", {"x": {"frame": 1, "dtype": "<f8", "shape": [4]}}),
      b"\x00" * 31], Code.BAD_PARAMS),
    ([encode_request(13, "start_trajectory", {"id": 99999})], Code.NOT_FOUND),
    ([encode_request(14, "set_controller", {"lambda2": -1.0})], Code.BAD_PARAMS),
    ([encode_request(15, "set_controller", {"warp": 9})], Code.BAD_PARAMS),
])
def test_bad_input_gets_its_error_and_the_daemon_stays_healthy(daemon, client, frames, code):
    before = client.status()
    rep = raw(daemon, frames)
    assert rep["ok"] is False and rep["error"]["code"] == int(code), rep
    after = client.status()
    assert after["state"] == before["state"] == "running"
    deadline = time.monotonic() + 2.0            # the loop keeps ticking
    while client.status()["seq"] <= before["seq"]:
        assert time.monotonic() < deadline


def test_rejected_trajectory_names_the_first_bad_sample_and_changes_nothing(client):
    x = np.full(500, 15e-6)
    x[123] = np.nan
    with pytest.raises(DaemonError) as ei:
        client.load_trajectory(x=x)
    assert ei.value.code == Code.LIMIT and "sample 123" in ei.value.message
    x[123] = 99e-6
    with pytest.raises(DaemonError, match="sample 123 .* outside the position limits"):
        client.load_trajectory(x=x)
    st = client.status()
    assert st["trajectory"] is None and st["queued"] == []


def test_uploaded_samples_run_with_an_approach(client):
    client.move_to(12e-6, wait=True)
    t = np.arange(2000) / RATE
    x = 15e-6 + 2e-6 * (1 - np.cos(2 * np.pi * 0.5 * t))
    with pytest.raises(DaemonError, match="approach=true"):
        info = client.load_trajectory(x=x)
        client.call("start_trajectory", {"id": info["id"]})
    r = client.run_trajectory(x=x, approach=True)
    assert r.state == "done" and len(r.x) == 2000 and r.max_abs < 0.2e-6


def test_retried_request_is_not_executed_twice(daemon, client):
    req = encode_request("same-id-1", "load_trajectory", {"name": "sine"})
    a, b = raw(daemon, [req]), raw(daemon, [req])
    # one DEALER per call has a new identity, so use one socket for the retry
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(f"ipc://{daemon}/command.sock")
    ids = []
    for _ in range(2):
        s.send_multipart([encode_request("same-id-2", "load_trajectory", {"name": "sine"})])
        assert s.poll(5000)
        ids.append(msgpack.unpackb(s.recv(), raw=False)["result"]["id"])
    s.close()
    assert ids[0] == ids[1]
    assert a["result"]["id"] != b["result"]["id"]   # different clients: two uploads


def test_req_clients_work_too(daemon):
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(f"ipc://{daemon}/command.sock")
    s.send(encode_request(1, "hello"))
    assert s.poll(5000)
    assert msgpack.unpackb(s.recv(), raw=False)["result"]["protocol"] == 1
    s.close()


def test_controller_changes_only_while_holding(client):
    info = client.load_trajectory("sine")
    client.call("start_trajectory", {"id": info["id"], "approach": True})
    with pytest.raises(DaemonError) as ei:
        client.call("set_controller", {"eta": 3.0})
    assert ei.value.code == Code.BUSY
    client.call("cancel_trajectory", {"id": info["id"]})
    deadline = time.monotonic() + 5
    while True:
        st = client.status()
        if st["trajectory"] is None and not st["queued"]:
            break
        assert time.monotonic() < deadline
        time.sleep(0.05)
    r = client.call("set_controller", {"kind": "smcpe"})
    assert r["kind"] == "smcpe" and client.call("get_controller")["kind"] == "smcpe"
    client.move_to(18e-6, wait=True)
    assert abs(client.status()["position"] - 18e-6) < 0.1e-6
    client.call("set_controller", {"kind": "smcpe-pid"})


def test_second_daemon_on_the_same_runtime_dir_fails_clearly(daemon):
    r = subprocess.run([sys.executable, "-m", "piezod.cli", "run", "--sim", "--runtime-dir",
                        str(daemon)], capture_output=True, text=True, timeout=30,
                       cwd=tempfile.gettempdir())
    assert r.returncode == 2 and "another piezod holds" in r.stderr


def test_sigterm_ramps_the_output_down_and_exits_0(tmp_path):
    proc = start_daemon(tmp_path)
    try:
        with Client(runtime_dir=tmp_path) as c:
            c.enable()
            c.move_to(30e-6, wait=True)
            assert c.status()["voltage"] > 60.0
            down = sigterm_and_watch_the_ramp(proc, c)
        assert proc.wait(timeout=10) == 0
        assert down[0] > 60.0
        # ramped at the configured 300 V/s, not dropped in one tick
        assert np.max(np.abs(np.diff(down))) <= 300.0 / RATE + 1e-9
        assert len(down) >= 0.2 * RATE
    finally:
        stop_daemon(proc)


def test_record_cli_writes_every_tick(daemon, tmp_path):
    out = tmp_path / "rec.npz"
    r = subprocess.run([sys.executable, "-m", "piezod.cli", "record", "--seconds", "0.5",
                        "--runtime-dir", str(daemon), str(out)], capture_output=True, text=True,
                       timeout=30, cwd=tempfile.gettempdir())
    assert r.returncode == 0, r.stderr
    d = np.load(out)
    assert d["data"].shape == (500, len(RECORD_FIELDS)) and int(d["gaps"]) == 0 and float(d["rate"]) == RATE
    t = d["data"][:, list(d["fields"]).index("t")]
    np.testing.assert_allclose(np.diff(t), 1 / RATE, rtol=1e-6)
    assert list(d["units"])[list(d["fields"]).index("u")] == "V"


def test_client_commands_without_a_daemon_time_out_clearly(tmp_path):
    r = subprocess.run([sys.executable, "-m", "piezod.cli", "status", "--runtime-dir",
                        str(tmp_path), "--timeout", "0.3"], capture_output=True, text=True,
                       timeout=30, cwd=tempfile.gettempdir())
    assert r.returncode == 2 and "no answer to 'status'" in r.stderr


def test_named_reference_parameters_and_unknown_ones(client):
    info = client.load_trajectory("sine", freq=0.4, cycles=1.0)
    assert info["duration"] == pytest.approx(2.5, abs=0.01)        # one cycle at 0.4 Hz
    with pytest.raises(DaemonError) as ei:
        client.load_trajectory("sine", fre=0.4)
    assert ei.value.code == Code.BAD_PARAMS and "did you mean 'freq'" in str(ei.value)


def test_a_client_reconnects_to_a_restarted_daemon(tmp_path):
    proc = start_daemon(tmp_path)
    try:
        with Client(runtime_dir=tmp_path, timeout=1.0, retries=5) as c:
            assert c.status()["state"] == "idle"
            stop_daemon(proc)
            proc = start_daemon(tmp_path)          # same runtime directory, new process
            st = c.status()                         # the same client object, no reopen by hand
            assert st["state"] == "idle" and st["seq"] >= 0
            c.enable()
            c.move_to(12e-6, wait=True)
            assert abs(c.status()["position"] - 12e-6) < 0.2e-6
    finally:
        stop_daemon(proc)


def test_zero_sensor_is_refused_on_the_simulated_plant(client):
    with pytest.raises(DaemonError) as ei:
        client.call("zero_sensor")
    assert ei.value.code == Code.BAD_PARAMS and "has no sensor to zero" in str(ei.value)


def _allowed_cpus(pid, tid):
    with open(f"/proc/{pid}/task/{tid}/status") as f:
        text = next(x for x in f if x.startswith("Cpus_allowed_list")).split(":")[1].strip()
    cpus = set()
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def _cpu_seconds(pid, tid):
    with open(f"/proc/{pid}/task/{tid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")   # utime + stime


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_pinned_loop_has_its_cpu_to_itself_and_spins_to_its_deadlines(tmp_path):
    cpu = max(os.sched_getaffinity(0))
    proc = start_daemon(tmp_path, "--cpu", str(cpu), "--spin", "2e-4")
    try:
        with Client(runtime_dir=tmp_path) as c:
            rt = c.status()["timing"]["rt"]
            assert rt["affinity"] == "in force" and rt["others_off_cpu"] == "in force"
            assert rt["spin_us"] == pytest.approx(200.0)
            masks = [_allowed_cpus(proc.pid, tid) for tid in os.listdir(f"/proc/{proc.pid}/task")]
            # the loop thread alone on its CPU; the main thread, ZeroMQ's I/O threads and the
            # rest elsewhere
            assert len(masks) >= 3
            assert masks.count({cpu}) == 1
            assert all(cpu not in m for m in masks if m != {cpu})
            # it controls, and it spins: 200 us of each 1 ms period on the clock, i.e. about
            # 20 % of a CPU for the loop thread (sleeping to each deadline it uses ~1 %)
            c.enable()
            c.move_to(12e-6, wait=True)
            loop_tid = next(t for t in os.listdir(f"/proc/{proc.pid}/task")
                            if _allowed_cpus(proc.pid, t) == {cpu})
            t0, cpu0 = time.monotonic(), _cpu_seconds(proc.pid, loop_tid)
            time.sleep(1.0)   # the measuring window, not a wait for something to happen
            share = (_cpu_seconds(proc.pid, loop_tid) - cpu0) / (time.monotonic() - t0)
            assert 0.05 < share < 0.9
            # numpy no longer advises huge pages for the daemon's large arrays (a stored
            # 600,000-sample trajectory is 3 x 4.8 MB), so khugepaged has none of its memory
            # to collapse on the loop's CPU: no mapping carries the kernel's "hg" flag
            assert rt["numpy_hugepages_off"] == "in force"
            c.load_trajectory(x=np.full(600_000, 12e-6))
            with open(f"/proc/{proc.pid}/smaps") as f:
                flags = [x.split()[1:] for x in f if x.startswith("VmFlags:")]
            assert flags and not any("hg" in fl for fl in flags)
    finally:
        stop_daemon(proc)


def _children(pid):
    out = []
    for p in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{p}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:    # its parent
                    out.append(int(p))
        except (FileNotFoundError, ProcessLookupError):                 # just ended
            pass
    return out


def _gone(pid):     # no such process, or a zombie its new parent has still to reap
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


@pytest.mark.parametrize("end", ["shutdown", "SIGKILL"])
def test_keep_awake_gives_the_loop_cpu_an_idle_helper_that_ends_with_the_daemon(tmp_path, end):
    cpu = max(os.sched_getaffinity(0))
    proc = start_daemon(tmp_path, "--cpu", str(cpu), "--keep-awake")
    try:
        with Client(runtime_dir=tmp_path) as c:
            assert c.status()["timing"]["rt"]["keep_awake"] == "in force"
            (helper,) = _children(proc.pid)
            with open(f"/proc/{helper}/cmdline") as f:
                assert f.read().split("\0")[1:3] == ["-m", "piezod.core.awake"]
            # at SCHED_IDLE on the loop's CPU: it runs only when nothing else there wants to
            assert os.sched_getscheduler(helper) == os.SCHED_IDLE
            assert os.sched_getaffinity(helper) == {cpu}
            c.enable()
            c.move_to(12e-6, wait=True)       # the loop still takes its CPU and controls
            if end == "shutdown":
                c.call("shutdown")
        if end == "SIGKILL":
            proc.kill()                        # no shutdown: the orphan notices by itself
        assert proc.wait(timeout=20) == (0 if end == "shutdown" else -signal.SIGKILL)
        deadline = time.monotonic() + 10.0
        while not _gone(helper):
            assert time.monotonic() < deadline, "the keep-awake helper outlived the daemon"
            time.sleep(0.01)
    finally:
        stop_daemon(proc)


def test_keeping_a_cpu_awake_that_does_not_exist_is_refused(caplog):
    from piezod.core.rtloop import keep_cpu_awake

    cpu = (os.cpu_count() or 1) + 1000
    assert keep_cpu_awake(cpu) == (None, "refused")
    assert f"cannot keep CPU {cpu} awake" in caplog.text and "Invalid argument" in caplog.text
    assert keep_cpu_awake(-1) == (None, "refused")
    assert "needs the loop's CPU" in caplog.text


def test_a_spin_as_long_as_the_period_is_refused(tmp_path):
    r = subprocess.run([sys.executable, "-m", "piezod.cli", "run", "--sim", "--rate", "1000",
                        "--runtime-dir", str(tmp_path), "--spin", "1e-3"],
                       capture_output=True, text=True, timeout=30, cwd=tempfile.gettempdir())
    assert r.returncode != 0
    assert "realtime.spin" in r.stderr and "shorter than the loop's period" in r.stderr


def test_keeping_a_cpu_that_does_not_exist_is_refused_and_changes_nothing(caplog):
    from piezod.core.realtime import keep_cpu_for_loop

    before = os.sched_getaffinity(0)
    assert keep_cpu_for_loop(-1) == "not asked"
    assert keep_cpu_for_loop((os.cpu_count() or 1) + 1000) == "refused"
    assert "there is no CPU" in caplog.text
    assert os.sched_getaffinity(0) == before


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_process_already_kept_off_the_loop_cpu_reports_it_in_force():
    # A parent (the load benchmark, a lab's launcher) that keeps the CPU for the loop hands
    # down a mask without it; the daemon's threads are off that CPU, so that is "in force".
    a, b = sorted(os.sched_getaffinity(0))[:2]
    code = ("import os; from piezod.core.realtime import keep_cpu_for_loop; "
            f"os.sched_setaffinity(0, {{{a}}}); "
            f"print(keep_cpu_for_loop({b}), sorted(os.sched_getaffinity(0)))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=30, cwd=tempfile.gettempdir())
    assert r.returncode == 0, r.stderr
    assert r.stdout == f"in force [{a}]\n"


def test_the_loop_takes_no_page_faults_on_its_first_pass_over_the_ring():
    # The ring is written page by page when it is made.  Left to the loop's first pass, each
    # new 4096-byte page would be a page fault on the tick path, the kernel allocating (one
    # every 42 ticks at 1 kHz for the first ring_seconds; seen in ftrace on the daemon).
    from piezod import core
    from piezod._core import lib
    from piezod.hw.sim import SimBackend
    from piezod.gains import default_gains
    from piezod.core.rtloop import LoopConfig, RtLoop, numpy_hugepages_off
    from piezod.params import PlantOptions, load_preset

    # 38 MB of ring, beyond glibc's largest mmap threshold (32 MB): always fresh pages from
    # mmap, whatever this process freed before; and 4 KB pages, not numpy's huge-page advice
    numpy_hugepages_off()
    rate = 5000.0
    preset = load_preset("pk4fyc2")
    pl = core.Plant(preset.plant, PlantOptions(), rate, x0=10e-6)
    ct = core.Controller(default_gains("smcpe-pid"), preset.model, rate, 10e-6, pl.u0)
    loop = RtLoop(LoopConfig(rate=rate, ring_seconds=80.0, safe_u=pl.u0), SimBackend(pl), ct)
    assert loop.ring.nbytes > 32 << 20
    loop.start()
    stat = f"/proc/self/task/{loop._thread.native_id}/stat"

    def minor_faults() -> int:     # field 10 of the thread's stat, after "(comm)"
        with open(stat) as f:
            return int(f.read().rsplit(")", 1)[1].split()[7])

    def until_tick(n: int) -> None:
        deadline = time.monotonic() + 30.0
        while loop.L.tick < n:
            assert loop.alive and time.monotonic() < deadline
            time.sleep(0.01)

    try:
        until_tick(100)
        f0 = minor_faults()
        until_tick(4100)           # 4000 new rows of 12 doubles: 94 pages of the ring
        assert minor_faults() - f0 <= 3
    finally:
        loop.request(lib.PZ_REQ_SHUTDOWN)
        assert loop.join(10.0)


def test_requests_during_the_shutdown_ramp_get_coded_replies(tmp_path):
    # a slow ramp (20 V/s from ~60 V: 3 s): state changes are BUSY "shutting down", status
    # is answered (state shutdown), nothing goes unanswered until the sockets close
    from piezod.client import DaemonError

    proc = start_daemon(tmp_path, "--set", "safety.ramp_rate=20 V/s")
    try:
        with Client(runtime_dir=tmp_path, timeout=2.0, retries=0) as c:
            c.enable()
            c.move_to(25e-6, wait=True)
            proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 10.0
            while c.status()["state"] != "shutdown":
                assert time.monotonic() < deadline, "the daemon did not start shutting down"
            with pytest.raises(DaemonError) as e:
                c.call("move_to", {"x": 10e-6})
            assert e.value.name == "BUSY" and "shutting down" in e.value.message
            st = c.status()
            assert st["state"] == "shutdown" and st["voltage"] > 1.0      # still ramping
        assert proc.wait(timeout=15) == 0
    finally:
        stop_daemon(proc)


def test_an_endpoint_that_cannot_be_bound_is_a_clean_error_not_a_hang(tmp_path):
    # a port another program holds: before, the failed socket kept the context open and
    # the daemon hung at start for ever (on apt after taking the hardware over)
    import socket

    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    port = holder.getsockname()[1]
    try:
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "piezod.cli", "run", "--sim", "--runtime-dir",
                            str(tmp_path / "rt"), "--set",
                            f'endpoints.tcp_command="tcp://127.0.0.1:{port}"'],
                           capture_output=True, text=True, timeout=30, cwd=tempfile.gettempdir())
        assert r.returncode == 2, r.stderr
        assert f"cannot bind tcp://127.0.0.1:{port}" in r.stderr and "Traceback" not in r.stderr
        assert time.monotonic() - t0 < 20.0
    finally:
        holder.close()
