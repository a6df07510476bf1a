"""TCP endpoints: loopback without keys, CURVE with an authorised-keys directory, refusal of
public addresses without CURVE.  Real daemon subprocesses, real sockets."""

import socket

import pytest
import zmq.auth

from piezod.client import Client
from helpers import piezod_cli, start_config_daemon, stop_daemon, write_config


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(cfg_text, tmp_path):
    return start_config_daemon(write_config(tmp_path, cfg_text), tmp_path / "rt")


def test_loopback_tcp_without_keys(tmp_path):
    pc, pt = free_port(), free_port()
    proc = start(f'[daemon]\nruntime_dir = "{tmp_path / "rt"}"\n[endpoints]\n'
                 f'tcp_command = "tcp://127.0.0.1:{pc}"\ntcp_telemetry = "tcp://127.0.0.1:{pt}"\n',
                 tmp_path)
    try:
        with Client(f"tcp://127.0.0.1:{pc}", telemetry_endpoint=f"tcp://127.0.0.1:{pt}") as c:
            assert c.hello()["rate_hz"] == 1000.0
            block = next(c.subscribe(timeout=3.0))
            assert block.data.shape[0] >= 1
    finally:
        stop_daemon(proc)


def test_curve_admits_only_authorised_keys(tmp_path):
    keys = tmp_path / "keys"
    allowed = tmp_path / "allowed"
    keys.mkdir()
    allowed.mkdir()
    srv_pub, srv_sec = zmq.auth.create_certificates(str(keys), "server")
    cli_pub, cli_sec = zmq.auth.create_certificates(str(keys), "client")
    _, bad_sec = zmq.auth.create_certificates(str(keys), "intruder")
    (allowed / "client.key").write_bytes(open(cli_pub, "rb").read())
    pc, pt = free_port(), free_port()
    proc = start(f'[daemon]\nruntime_dir = "{tmp_path / "rt"}"\n[endpoints]\n'
                 f'tcp_command = "tcp://127.0.0.1:{pc}"\ntcp_telemetry = "tcp://127.0.0.1:{pt}"\n'
                 f'curve_secret_key = "{srv_sec}"\ncurve_clients = "{allowed}"\n', tmp_path)
    try:
        ep, tel = f"tcp://127.0.0.1:{pc}", f"tcp://127.0.0.1:{pt}"
        with Client(ep, telemetry_endpoint=tel, server_key=srv_pub, client_key=cli_sec) as c:
            assert c.hello()["protocol"] >= 1
            assert next(c.subscribe(timeout=3.0)).data.shape[0] >= 1
        # a key not in the directory, and no key at all: no answer, no telemetry
        with Client(ep, telemetry_endpoint=tel, server_key=srv_pub, client_key=bad_sec,
                    timeout=1.0, retries=0) as c:
            with pytest.raises(TimeoutError):
                c.hello()
            with pytest.raises(TimeoutError):
                next(c.subscribe(timeout=1.0))
        with Client(ep, timeout=1.0, retries=0) as c:
            with pytest.raises(TimeoutError):
                c.hello()
        # the ipc endpoint in the runtime directory is unaffected
        with Client(runtime_dir=tmp_path / "rt") as c:
            assert c.status()["state"] in ("idle", "running")
    finally:
        stop_daemon(proc)


def test_public_address_without_curve_is_refused(tmp_path):
    cfg = write_config(tmp_path, f'[daemon]\nruntime_dir = "{tmp_path / "rt"}"\n[endpoints]\n'
                                 f'tcp_command = "tcp://0.0.0.0:{free_port()}"\n')
    r = piezod_cli("run", "--config", cfg)
    assert r.returncode == 2
    assert f"{cfg}:4: endpoints.tcp_command" in r.stderr and "needs CURVE" in r.stderr
