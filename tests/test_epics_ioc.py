"""`piezod epics-ioc` end to end: a daemon on the simulated plant, the IOC as a subprocess on
loopback CA ports of its own, and real clients: an unmodified ophyd.EpicsMotor (caproto
control layer), the caproto-get/caproto-put tools, caproto's threading client."""

from __future__ import annotations

import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

caproto = pytest.importorskip("caproto", reason="the EPICS IOC needs caproto (piezod[epics])")
pytest.importorskip("ophyd", reason="the EpicsMotor tests need ophyd")

from helpers import Client, piezod_popen, start_sim_daemon, stop_daemon, wait_for  # noqa: E402

pytestmark = pytest.mark.e2e

PREFIX = "PZT:"
MAX_SAMPLES = 5000        # the test daemon's limits.max_samples
DAEMON_ARGS = ("--set", f"limits.max_samples={MAX_SAMPLES}")


def _free_port() -> int:
    """A port free on 127.0.0.1 for both TCP and UDP (CA uses both)."""
    for _ in range(50):
        with socket.socket() as t:
            t.bind(("127.0.0.1", 0))
            port = t.getsockname()[1]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u, \
                    socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u2:
                try:
                    u.bind(("127.0.0.1", port))
                    u2.bind(("127.0.0.1", port + 1))
                except OSError:
                    continue
        return port
    raise RuntimeError("no free port pair")


@pytest.fixture(scope="module")
def ioc(tmp_path_factory):
    rd = tmp_path_factory.mktemp("epics") / "rd"
    rd.mkdir(mode=0o700)
    port = _free_port()
    env = {"EPICS_CA_SERVER_PORT": str(port), "EPICS_CAS_SERVER_PORT": str(port),
           "EPICS_CA_REPEATER_PORT": str(port + 1), "EPICS_CAS_BEACON_PORT": str(port + 1),
           "EPICS_CA_ADDR_LIST": "127.0.0.1", "EPICS_CA_AUTO_ADDR_LIST": "NO",
           "OPHYD_CONTROL_LAYER": "caproto"}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        mp.setenv("PIEZOD_TEST_HOOKS", "1")
        daemon = start_sim_daemon(rd, *DAEMON_ARGS)
        mp.delenv("PIEZOD_TEST_HOOKS")
        state = {"rd": rd, "daemon": daemon, "port": port, "env": {**os.environ, **env}}
        proc = piezod_popen("epics-ioc", "--prefix", PREFIX, "--axis", f"X={rd}")
        try:
            from caproto.threading.client import Context

            ctx = Context()
            (val,) = ctx.get_pvs(f"{PREFIX}X", timeout=2.0)
            wait_for(lambda: proc.poll() is not None or _connected(val), 20.0, "the IOC's PVs")
            assert proc.poll() is None, proc.communicate(timeout=5)
            state.update(ctx=ctx, proc=proc)
            yield state
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            stop_daemon(state["daemon"])


def _connected(pv) -> bool:
    try:
        pv.wait_for_connection(timeout=0.5)
        return True
    except TimeoutError:
        return False


def pv(ioc, suffix: str):
    (p,) = ioc["ctx"].get_pvs(PREFIX + "X" + suffix, timeout=2.0)
    p.wait_for_connection(timeout=5.0)
    return p


def read(ioc, suffix: str, data_type="time"):
    return pv(ioc, suffix).read(data_type=data_type, timeout=5.0)


def value(ioc, suffix: str):
    d = read(ioc, suffix).data
    v = d[0] if len(d) == 1 else d
    return v.decode() if isinstance(v, bytes) else v


def text(ioc, suffix: str) -> str:
    """A message PV (a char waveform: `caproto-get -S` prints it as a string)."""
    d = read(ioc, suffix, "native").data
    return bytes(np.asarray(d, dtype=np.uint8)).rstrip(b"\0").decode()


def severity(ioc, suffix: str = ".RBV") -> int:
    return int(read(ioc, suffix).metadata.severity)


def tool(ioc, name: str, *args: str) -> subprocess.CompletedProcess:
    exe = shutil.which(name, path=str(Path(sys.executable).parent)) or name
    return subprocess.run([exe, "--no-repeater", *args], capture_output=True, text=True,
                          timeout=30, env=ioc["env"])


def hello(ioc):
    with Client(runtime_dir=ioc["rd"]) as c:
        return c.hello()


def daemon_status(ioc):
    with Client(runtime_dir=ioc["rd"]) as c:
        return c.status()


def motor(ioc):
    import ophyd

    ophyd.set_cl("caproto")
    m = ophyd.EpicsMotor(PREFIX + "X", name="pzt_x")
    m.wait_for_connection(timeout=10)
    return m


def test_caproto_get_and_put_from_a_subprocess(ioc):
    lim = hello(ioc)["limits"]
    r = tool(ioc, "caproto-get", "-t", f"{PREFIX}X.EGU", f"{PREFIX}X.HLM", f"{PREFIX}X.LLM")
    assert r.returncode == 0, r.stderr
    egu, hlm, llm = r.stdout.split()
    assert egu == "m" and float(hlm) == lim["x_max"] and float(llm) == lim["x_min"]
    target = 15e-6
    r = tool(ioc, "caproto-put", f"{PREFIX}X", repr(target))
    assert r.returncode == 0, r.stderr
    wait_for(lambda: value(ioc, ".DMOV") == 1 and value(ioc, "") == target, 10.0, "DMOV 1")
    rdbd = value(ioc, ".RDBD")
    assert abs(value(ioc, ".RBV") - target) <= rdbd
    assert abs(daemon_status(ioc)["position"] - target) <= rdbd
    assert severity(ioc) == 0


@pytest.mark.parametrize("bad", ["nan", "inf", "1e-3", "-1e-3"])
def test_a_non_finite_or_out_of_limit_val_is_refused_with_an_alarm_and_moves_nothing(ioc, bad):
    before = daemon_status(ioc)
    val = value(ioc, "")
    r = tool(ioc, "caproto-put", f"{PREFIX}X", bad)
    assert r.returncode != 0 or "Old" not in r.stdout or "New" not in r.stdout
    wait_for(lambda: severity(ioc) == 2, 5.0, "a MAJOR alarm")
    assert int(read(ioc, ".RBV").metadata.status) == 2          # WRITE
    assert value(ioc, "") == val                               # VAL unchanged
    after = daemon_status(ioc)
    assert after["setpoint"] == before["setpoint"] and after["trajectory"] is None
    assert value(ioc, ".DMOV") == 1


def test_an_ophyd_epicsmotor_reads_the_limits_moves_and_scans(ioc):
    lim = hello(ioc)["limits"]
    m = motor(ioc)
    assert m.limits == (lim["x_min"], lim["x_max"])
    assert m.egu == "m"
    rdbd = value(ioc, ".RDBD")
    for target in (10e-6, 11e-6, 12e-6, 13e-6):
        st = m.set(target)
        st.wait(timeout=10)
        assert st.success
        assert m.motor_done_move.get(use_monitor=False) == 1
        # RBV as the IOC has it once DMOV is 1 (the monitors of RBV and DMOV may reach
        # ophyd's callbacks in either order: m.position can be the RBV before)
        rbv = m.user_readback.get(use_monitor=False)
        assert abs(rbv - target) <= rdbd, (rbv, target)
        assert abs(daemon_status(ioc)["position"] - target) <= rdbd
        assert severity(ioc) == 0
    with pytest.raises(Exception):
        m.set(lim["x_max"] + 1e-6)                             # ophyd checks the limits too


def test_a_move_stopped_part_way_is_not_a_success(ioc):
    m = motor(ioc)
    st = m.set(10e-6)
    st.wait(timeout=10)
    st = m.set(35e-6)
    wait_for(lambda: daemon_status(ioc)["trajectory"] is not None, 5.0, "the move playing")
    # another client (a circuit of its own, not ophyd's) stops it
    from caproto.threading.client import Context

    (stop,) = Context().get_pvs(f"{PREFIX}X.STOP", timeout=2.0)
    stop.wait_for_connection(timeout=5)
    stop.write([1], wait=True, timeout=5)
    with pytest.raises(Exception):
        st.wait(timeout=10)
    assert st.done and not st.success
    assert severity(ioc) == 2 and int(read(ioc, ".RBV").metadata.status) == 7   # MAJOR, STATE
    x = daemon_status(ioc)["position"]
    assert 10e-6 < x < 34e-6, x                                # it stopped part-way
    assert value(ioc, ".DMOV") == 1
    # VAL is where it came to rest, and the next move clears the alarm
    st = m.set(12e-6)
    st.wait(timeout=10)
    assert st.success and severity(ioc) == 0


def put_refused(ioc, suffix: str, v) -> bool:
    """Whether the IOC refuses a write: the value read after it (the server takes a circuit's
    requests in order) is not the one written.  (A refused put is an ErrorResponse, which
    caproto's client does not match to a write waiting for its answer: no wait here.)"""
    pv(ioc, suffix).write([v], wait=False)
    got = value(ioc, suffix)
    return not (got == v or (isinstance(v, float) and math.isnan(v) and math.isnan(got)))


def test_rdbd_is_the_moves_tolerance_and_velo_and_wider_limits_are_refused(ioc):
    assert not put_refused(ioc, ".RDBD", 1e-8)
    m = motor(ioc)
    st = m.set(14e-6)
    st.wait(timeout=10)
    assert st.success
    assert daemon_status(ioc)["on_target_tolerance"] == 1e-8
    for bad in (math.nan, 0.0, 1.0):
        assert put_refused(ioc, ".RDBD", bad), bad
        assert value(ioc, ".RDBD") == 1e-8
    lim = hello(ioc)["limits"]
    assert put_refused(ioc, ".VELO", 1e-5) and value(ioc, ".VELO") == lim["v_max"]
    assert put_refused(ioc, ".HLM", 1.0) and value(ioc, ".HLM") == lim["x_max"]
    assert put_refused(ioc, ".LLM", -1.0) and value(ioc, ".LLM") == lim["x_min"]
    assert severity(ioc) == 0            # refused field writes leave the motor's alarm as it was


def test_the_trajectory_waveform_builds_executes_and_reads_back(ioc):
    rate = hello(ioc)["rate_hz"]
    n = 800
    t = np.arange(n) / rate
    x = 15e-6 + 2e-6 * (1 - np.cos(2 * np.pi * t / t[-1])) / 2      # m, at rest at both ends
    pos = pv(ioc, ":Traj:Positions")
    pos.write(x, wait=True, timeout=5)
    assert value(ioc, ":Traj:Nelements") == n
    pv(ioc, ":Traj:Build").write([1], wait=True, timeout=35)
    msg = text(ioc, ":Traj:BuildMessage")
    assert read(ioc, ":Traj:BuildStatus", "native").data[0] == 1, msg     # Success
    tid = value(ioc, ":Traj:Id")
    assert tid > 0 and f"trajectory {tid}" in msg
    pv(ioc, ":Traj:Execute").write([1], wait=True, timeout=5)
    assert value(ioc, ".DMOV") == 0
    wait_for(lambda: value(ioc, ":Traj:Execute") == 0, 15.0, "Execute back to 0")
    exec_msg = text(ioc, ":Traj:ExecMessage")
    assert read(ioc, ":Traj:ExecStatus", "native").data[0] == 1, exec_msg  # Success
    assert value(ioc, ":Traj:Nread") == n
    rb = np.asarray(read(ioc, ":Traj:Readback").data)
    assert len(rb) == n and np.max(np.abs(rb - x)) < 0.5e-6, np.max(np.abs(rb - x))
    wait_for(lambda: value(ioc, ".DMOV") == 1, 5.0, "DMOV 1 after the trajectory")
    assert severity(ioc) == 0


def test_a_waveform_over_max_samples_or_out_of_limits_is_refused_before_upload(ioc):
    lim = hello(ioc)["limits"]
    assert lim["max_samples"] == MAX_SAMPLES
    pos = pv(ioc, ":Traj:Positions")
    before = value(ioc, ":Traj:Nelements")
    pos.write(np.full(MAX_SAMPLES + 1, 15e-6), wait=False)
    assert value(ioc, ":Traj:Nelements") == before
    assert len(read(ioc, ":Traj:Positions").data) == before
    for bad, why in ((np.r_[np.full(10, 15e-6), np.nan, np.full(10, 15e-6)], "finite"),
                     (np.r_[np.full(10, 15e-6), np.full(10, lim["x_max"] + 1e-6)], "outside")):
        pos.write(bad, wait=True, timeout=5)
        pv(ioc, ":Traj:Build").write([1], wait=True, timeout=5)
        msg = text(ioc, ":Traj:BuildMessage")
        assert read(ioc, ":Traj:BuildStatus", "native").data[0] == 2, msg   # Failure
        assert why in msg and value(ioc, ":Traj:Id") == 0
    assert put_refused(ioc, ":Traj:Execute", 1)          # nothing built: Execute refuses
    assert read(ioc, ":Traj:ExecStatus", "native").data[0] == 2        # Failure


def test_state_jitter_and_a_daemon_fault_raise_an_alarm_on_the_motor(ioc):
    m = motor(ioc)
    m.set(12e-6).wait(timeout=10)
    assert value(ioc, ":State") == "running"
    assert 0 < value(ioc, ":JitterP99") < 1.0                     # s
    with Client(runtime_dir=ioc["rd"]) as c:
        c.call("debug_stall", {"seconds": 0.3})              # an overrun fault
    wait_for(lambda: severity(ioc) == 3, 5.0, "an INVALID alarm on the motor")
    assert value(ioc, ":State") == "fault"
    assert text(ioc, ":Fault")
    assert value(ioc, ".MSTA") & (1 << 9)                       # PROBLEM, at once
    st = m.set(13e-6)                                         # refused in fault: not a success
    with pytest.raises(Exception):
        st.wait(timeout=10)
    assert not st.success
    assert daemon_status(ioc)["state"] == "fault"
    tool(ioc, "caproto-put", f"{PREFIX}X:ClearFault", "1")
    wait_for(lambda: value(ioc, ":State") == "idle", 5.0, "idle after ClearFault")
    st = m.set(13e-6)
    st.wait(timeout=10)
    assert st.success and severity(ioc) == 0


def _sockets(port: int) -> set[str]:
    """The local addresses of this host's sockets on `port` (TCP and UDP, IPv4 and IPv6)."""
    found = set()
    for table in ("tcp", "udp", "tcp6", "udp6"):
        try:
            lines = Path(f"/proc/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            addr, _, hexport = line.split()[1].partition(":")
            if int(hexport, 16) == port:
                found.add(addr if len(addr) > 8 else
                          ".".join(str(b) for b in reversed(bytes.fromhex(addr))))
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads /proc/net")
def test_the_ioc_serves_on_loopback_only(ioc):
    assert _sockets(ioc["port"]) == {"127.0.0.1"}


def test_a_silent_daemon_raises_invalid_comm_and_a_restarted_one_clears_it(ioc):
    stop_daemon(ioc["daemon"])
    wait_for(lambda: severity(ioc) == 3 and int(read(ioc, ".RBV").metadata.status) == 9,
             15.0, "INVALID/COMM with the daemon gone")
    assert value(ioc, ".MSTA") & (1 << 12)                      # COMM_ERR
    ioc["daemon"] = start_sim_daemon(ioc["rd"], *DAEMON_ARGS)
    wait_for(lambda: severity(ioc) == 0, 15.0, "the alarm cleared once the daemon answers")
    assert value(ioc, ":State") == "idle"
