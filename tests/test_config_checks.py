"""The configuration's cross-checks: endpoints that cannot both bind, removed keys, checks that
read derived values, and constants taken from their one source."""

from pathlib import Path

import pytest

from piezod.daemon.config import SCHEMA, ConfigError, parse_config
from piezod.daemon.config.checks import bind_address
from piezod.hw.apt.codec import VOLTAGE_LIMITS
from piezod.params import CONTROLLER_KINDS
from helpers import python_c

ROOT = Path(__file__).resolve().parent.parent
APT = '[daemon]\nbackend = "apt"\n[apt]\nkpz101 = "29000001"\nksg101 = "59000001"\n'


def problems(text):
    with pytest.raises(ConfigError) as ei:
        parse_config(text, "f.toml")
    return [(p.line, p.key, p.message) for p in ei.value.problems]


def endpoints(cmd, tel):
    return f'[endpoints]\ntcp_command = "{cmd}"\ntcp_telemetry = "{tel}"\n'


@pytest.mark.parametrize("cmd,tel", [
    ("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5555"),
    ("tcp://*:5555", "tcp://127.0.0.1:5555"),
    ("tcp://127.0.0.1:5555", "tcp://0.0.0.0:5555"),
    ("tcp://[::]:5555", "tcp://[::1]:5555"),
    ("tcp://localhost:5555", "tcp://127.0.0.1:5555"),
    ("tcp://[::1]:5555", "tcp://[0:0::1]:5555"),
])
def test_command_and_telemetry_on_one_address_and_port_are_refused(cmd, tel):
    got = [p for p in problems(endpoints(cmd, tel)) if "same address and port" in p[2]]
    assert len(got) == 1, got
    line, key, msg = got[0]
    assert (line, key) == (3, "endpoints.tcp_telemetry")
    assert "endpoints.tcp_command" in msg and cmd in msg and tel in msg


@pytest.mark.parametrize("cmd,tel", [
    ("tcp://127.0.0.1:5555", "tcp://127.0.0.1:5556"),
    ("tcp://127.0.0.1:5555", "tcp://127.0.0.2:5555"),
    ("tcp://127.0.0.1:5555", ""),
])
def test_distinct_endpoints_pass(cmd, tel):
    cfg = parse_config(endpoints(cmd, tel))
    assert cfg.get("endpoints.tcp_command") == cmd


def test_the_collision_message_in_full():
    (_, _, a), (line, key, b) = problems(endpoints("tcp://*:5555", "tcp://127.0.0.1:5555"))
    assert "needs CURVE" in a          # the wildcard is off loopback: reported too
    assert (line, key) == (3, "endpoints.tcp_telemetry")
    assert b == ("tcp://127.0.0.1:5555 binds the same address and port as endpoints.tcp_command "
                 "(tcp://*:5555): the second bind would fail; give them different ports")


def test_bind_address():
    assert bind_address("tcp://*:5555") == ("*", 5555)
    assert bind_address("tcp://[::]:1") == ("*", 1)
    assert bind_address("tcp://LOCALHOST:7") == ("127.0.0.1", 7)
    assert bind_address("tcp://stage-x.lan:7") == ("stage-x.lan", 7)
    assert bind_address("127.0.0.1:5555") is None


def test_state_dir_is_gone_with_a_clear_message():
    assert "state_dir" not in SCHEMA["daemon"]
    assert "state_dir" not in (ROOT / "systemd" / "piezod.toml.example").read_text()
    [(line, key, msg)] = problems('[daemon]\nname = "x"\nstate_dir = "/var/lib/piezod"\n')
    assert (line, key) == (3, "daemon.state_dir")
    assert msg.startswith("unknown key") and "removed" in msg and "did you mean" not in msg


def test_checks_read_the_derived_apt_rate():
    assert parse_config(APT).get("daemon.rate") == 558.0
    [(_, key, msg)] = problems(APT + '[realtime]\nspin = "5 ms"\n')
    assert key == "realtime.spin" and "at 558 Hz" in msg
    [(_, key, msg)] = problems(APT + '[controller]\nfilter_hz = "400 Hz"\n')
    assert key == "controller.filter_hz" and "at 558 Hz" in msg


def test_checks_read_the_derived_position_limits():
    cfg = parse_config('[limits]\nu_max = "20 V"\n[safety]\nsensor_max = "10 um"\n')
    assert cfg.limits.x_max < 10e-6
    assert cfg.get("safety.safe_voltage") == 0.0


def test_constants_come_from_their_one_source():
    assert SCHEMA["controller"]["kind"].choices is CONTROLLER_KINDS
    assert SCHEMA["apt"]["voltage_limit"].choices == tuple(VOLTAGE_LIMITS)


def test_checking_a_file_does_not_load_the_compiled_core():
    code = ("import sys; from piezod.daemon.config import load_config; "
            f"load_config({str(ROOT / 'systemd' / 'piezod.toml.example')!r}); "
            "assert 'piezod._core' not in sys.modules, 'the core was loaded'")
    r = python_c(code)            # from a neutral directory: the installed package, not the tree
    assert r.returncode == 0, r.stderr


def test_a_simulated_delay_beyond_what_the_plant_models_is_refused_on_its_own_key():
    # 100 ms at 1 kHz is 100 ticks; the plant models 64 (check-config and run agree)
    [(line, key, msg)] = problems('[sim]\nsensor_delay = "0.1 s"\n'
                                  '[controller]\nsensor_delay = "0 s"\nactuator_delay = "0 s"\n')
    assert (line, key) == (2, "sim.sensor_delay") and "100 ticks at 1000 Hz" in msg
    [(line, key, msg)] = problems('[daemon]\nrate = "10 kHz"\n[sim]\nactuator_delay = "7 ms"\n')
    assert key == "sim.actuator_delay" and "at most 64 ticks (6.4 ms" in msg
