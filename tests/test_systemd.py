"""systemd integration: unit files verified by systemd-analyze, and the notify protocol spoken
to a real AF_UNIX datagram socket by a real daemon subprocess."""

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from piezod.client import Client
from piezod.daemon.sdnotify import Notifier
from helpers import piezod_popen, sigterm_and_watch_the_ramp

ROOT = Path(__file__).resolve().parent.parent
UNITS = ["piezod.service", "piezod@.service"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_units_pass_systemd_analyze_verify(tmp_path):
    exe = Path(sys.executable).parent / "piezod"
    assert exe.exists(), "the piezod console script is installed next to the interpreter"
    for name in UNITS:
        text = (ROOT / "systemd" / name).read_text()
        assert "/usr/local/bin/piezod" in text
        # the installed command in place of the documented /usr/local/bin path
        target = tmp_path / (name.replace("@.", "@stage-x.") if "@." in name else name)
        target.write_text(text.replace("/usr/local/bin/piezod", str(exe)))
        r = subprocess.run(["systemd-analyze", "verify", str(target)], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0 and not r.stderr.strip(), f"{name}: {r.stderr}"


def test_unit_directives_the_service_depends_on():
    for name in UNITS:
        text = (ROOT / "systemd" / name).read_text()
        lines = {ln.strip() for ln in text.splitlines()}
        for want in ("Type=notify", "Restart=on-failure", "LimitMEMLOCK=infinity",
                     "DevicePolicy=closed", "DeviceAllow=char-ttyUSB rw", "User=piezod",
                     "SupplementaryGroups=dialout", "ProtectSystem=strict", "NoNewPrivileges=yes"):
            assert want in lines, f"{name}: {want}"
        assert any(ln.startswith("WatchdogSec=") for ln in lines)
        assert any(ln.startswith("ExecStopPost=") and "safe-off" in ln for ln in lines)
        assert not any(ln.startswith("RestrictRealtime=yes") for ln in lines)
        assert not any(ln.startswith("PrivateDevices=yes") for ln in lines)


def test_notifier_is_silent_outside_systemd_and_strips_the_environment():
    env = {"PATH": "/bin"}
    n = Notifier(env)
    assert not n.enabled and n.send(ready=1) is False and n.watchdog_s is None
    env = {"NOTIFY_SOCKET": "@piezod-test-none", "WATCHDOG_USEC": "250000",
           "WATCHDOG_PID": str(os.getpid())}
    n = Notifier(env)
    assert n.enabled and n.watchdog_s == 0.25
    assert env == {}                      # children do not inherit the notify socket
    n.close()
    n = Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert n.watchdog_s is None           # the watchdog is another process's
    n.close()


def test_abstract_namespace_socket_receives(tmp_path):
    name = f"piezod-test-{os.getpid()}"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind("\0" + name)
    rx.settimeout(5)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready("serving")
        assert rx.recv(4096) == b"READY=1\nSTATUS=serving"
        n.close()
    finally:
        rx.close()


class NotifySocket:
    """The manager's side: a datagram socket collecting (time, message) pairs."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.msgs: list[tuple[float, str]] = []
        self.cv = threading.Condition()
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            with self.cv:
                self.msgs.append((time.monotonic(), data.decode()))
                self.cv.notify_all()

    def wait_for(self, text: str, timeout: float, after: float = 0.0) -> float:
        deadline = time.monotonic() + timeout
        with self.cv:
            while True:
                for t, m in self.msgs:
                    if t >= after and any(ln.startswith(text) for ln in m.splitlines()):
                        return t
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {text!r} in {timeout} s: {self.msgs[-5:]}")
                self.cv.wait(left)

    def times(self, text: str) -> list[float]:
        with self.cv:
            return [t for t, m in self.msgs if text in m.splitlines()]

    def close(self) -> None:
        self._stop = True
        self.thread.join(2)
        self.sock.close()


def test_daemon_speaks_the_notify_protocol(tmp_path):
    wd = 0.4                                   # WatchdogSec, s
    ns = NotifySocket(tmp_path / "notify")
    rd = tmp_path / "rt"
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify"),
               WATCHDOG_USEC=str(int(wd * 1e6)), PIEZOD_TEST_HOOKS="1")
    env.pop("WATCHDOG_PID", None)
    proc = piezod_popen("run", "--sim", "--rate", "1000", "--runtime-dir", rd, env=env)
    try:
        ns.wait_for("READY=1", 30)
        # READY means the command socket answers now, without retries
        with Client(runtime_dir=rd, timeout=2.0, retries=0) as c:
            assert c.hello()["protocol"] >= 1
            ready_msg = next(m for _, m in ns.msgs if "READY=1" in m.splitlines())
            assert "STATUS=idle, 1000 Hz" in ready_msg
            ns.wait_for("WATCHDOG=1", 2 * wd)
            ns.wait_for("STATUS=idle, 1000 Hz", 2.0, after=time.monotonic())   # more arrive
            status = [m for _, m in ns.msgs if m.startswith("STATUS=")]
            assert all("jitter p99" in m and "smcpe-pid" in m and "fault:" in m for m in status)

            # a stalled loop stops the pings within one watchdog period
            c.enable()
            c.move_to(20e-6, wait=True)
            for _ in range(3):                  # pings while healthy, one after another
                ns.wait_for("WATCHDOG=1", 2 * wd, after=time.monotonic())
            t0 = time.monotonic()
            c.call("debug_stall", {"seconds": 2.0})
            t1 = time.monotonic()
            after = ns.wait_for("WATCHDOG=1", 10.0, after=t0 + 2.0)   # pings resume
            pings = ns.times("WATCHDOG=1")
            during = [t for t in pings if t1 + wd < t < t0 + 2.0]
            assert during == [], f"pings while stalled at {[round(t - t0, 3) for t in during]}"
            healthy = np.diff([t for t in pings if t < t0])
            assert healthy.size >= 2 and healthy.max() < wd   # pinged often enough before
            assert after > t0 + 2.0
            # the stall's overrun streak faulted the loop, and status says so
            ns.wait_for("STATUS=fault, 1000 Hz", 5.0, after=t0)  # state in the STATUS line
            st = c.status()
            assert st["state"] == "fault" and "overrun" in st["fault"]
            c.call("clear_fault")
            c.enable()
            c.move_to(25e-6, wait=True)
            assert c.status()["voltage"] > 60.0

            down = sigterm_and_watch_the_ramp(proc, c)
        ns.wait_for("STOPPING=1", 10)
        assert proc.wait(timeout=15) == 0
        assert down[0] > 60.0                               # ramped down in telemetry
        assert np.max(np.abs(np.diff(down))) <= 300.0 / 1000.0 + 1e-9
        # the order of the life cycle
        first = [next(t for t, m in ns.msgs if k in m.splitlines()) for k in ("READY=1", "STOPPING=1")]
        assert first[0] < first[1]
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        ns.close()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_install_writes_units_for_this_installation_that_verify(tmp_path):
    """`piezod systemd install --root DIR`: every file in its place, the units' ExecStart
    naming the piezod beside this interpreter, and systemd-analyze content with them."""
    exe = Path(sys.executable).parent / "piezod"
    root = tmp_path / "root"
    dry = subprocess.run([str(exe), "systemd", "install", "--root", str(root), "--dry-run"],
                         capture_output=True, text=True, timeout=60)
    assert dry.returncode == 0, dry.stderr
    assert dry.stdout.count("would write") == 5 and not root.exists()
    r = subprocess.run([str(exe), "systemd", "install", "--root", str(root)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for rel in ("etc/systemd/system/piezod.service", "etc/systemd/system/piezod@.service",
                "usr/lib/sysusers.d/piezod.conf", "etc/udev/rules.d/70-piezod.rules",
                "etc/piezod/piezod.toml.example"):
        assert (root / rel).is_file(), rel
    for name in UNITS:
        text = (root / "etc/systemd/system" / name).read_text()
        assert "/usr/local/bin/piezod" not in text
        assert f"ExecStart={exe} run --config" in text
        target = tmp_path / (name.replace("@.", "@stage-x.") if "@." in name else name)
        target.write_text(text)
        v = subprocess.run(["systemd-analyze", "verify", str(target)], capture_output=True,
                           text=True, timeout=60)
        assert v.returncode == 0 and not v.stderr.strip(), f"{name}: {v.stderr}"
    # a user's edited example is kept; the units are rewritten
    (root / "etc/piezod/piezod.toml.example").write_text("# mine\n")
    r = subprocess.run([str(exe), "systemd", "install", "--root", str(root)],
                       capture_output=True, text=True, timeout=60)
    assert "kept" in r.stdout
    assert (root / "etc/piezod/piezod.toml.example").read_text() == "# mine\n"


def test_systemd_show_names_a_given_exe_and_refuses_a_relative_one():
    exe = Path(sys.executable).parent / "piezod"
    r = subprocess.run([str(exe), "systemd", "show", "piezod@.service",
                        "--exe", "/opt/pz/bin/piezod"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    assert "ExecStart=/opt/pz/bin/piezod run --config /etc/piezod/%i.toml" in r.stdout
    r = subprocess.run([str(exe), "systemd", "show", "piezod.service", "--exe", "bin/piezod"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "absolute" in r.stderr


def test_version_is_the_package_metadata():
    from importlib.metadata import version

    import piezod

    exe = Path(sys.executable).parent / "piezod"
    r = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == f"piezod {version('piezod')}" == f"piezod {piezod.__version__}"
