"""The configuration file: schema, every problem with its line, flags over the file."""

import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from piezod.daemon.config import ConfigError, SCHEMA, example_text, parse_config
from piezod.daemon.config.example import SERVICE

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "systemd" / "piezod.toml.example"


def problems(text):
    with pytest.raises(ConfigError) as ei:
        parse_config(text, "f.toml")
    return [(p.line, p.key, p.message) for p in ei.value.problems]


def test_defaults_are_valid_and_si():
    cfg = parse_config("")
    assert cfg.get("daemon.rate") == 1000.0
    assert cfg.get("sim.noise") == pytest.approx(2e-9)
    assert cfg.controller.kind == "smcpe-pid" and cfg.controller.u_max == 150.0


def test_units_are_converted():
    cfg = parse_config('[daemon]\nrate = "2.5 kHz"\n[sim]\nnoise = "5 nm"\n'
                       '[limits]\nx_max = "30 um"\nslew = "2 V/ms"\n[controller]\neta = "500 mV"\n')
    assert cfg.get("daemon.rate") == 2500.0
    assert cfg.get("sim.noise") == pytest.approx(5e-9)
    assert cfg.limits.x_max == pytest.approx(30e-6)
    assert cfg.controller.slew == pytest.approx(2000.0)
    assert cfg.controller.eta == pytest.approx(0.5)


def test_example_file_is_current_and_valid_uncommented():
    text = EXAMPLE.read_text()
    assert text.strip() == example_text().strip(), "regenerate with piezod.daemon.config.example_text()"
    for table, opts in SCHEMA.items():
        assert f"[{table}]" in text
        for key in opts:
            want = f"{key} = " if (table, key) in SERVICE else f"#{key} = "
            assert f"\n{want}" in text, f"{table}.{key} missing from the example"
    uncommented = re.sub(r"(?m)^#([a-z0-9_]+ = )", r"\1", text)
    cfg = parse_config(uncommented, str(EXAMPLE))
    # the service asks for real time; everything else is at its default
    assert cfg.get("realtime.priority") == 50 and cfg.get("realtime.mlock") is True
    defaults = parse_config("").values
    for (table, key), (v, _) in SERVICE.items():
        defaults[table][key] = v
    for k, v in vars(parse_config("").controller).items():
        got = getattr(cfg.controller, k)
        assert got == (pytest.approx(v, rel=1e-12) if isinstance(v, float) else v), k
    for table, vals in defaults.items():
        for key, v in vals.items():
            if v is None:
                continue
            assert cfg.values[table][key] == (pytest.approx(v, rel=1e-12) if isinstance(v, float)
                                              else v), f"{table}.{key}"


# a corpus of broken files: (text, [(line, key, words in the message)])
CORPUS = [
    ("[daemon]\nrate = 1000\n", [(2, "daemon.rate", "missing unit")]),
    ('[daemon]\nrate = "1 kHz"\nbackend = "usb"\n', [(3, "daemon.backend", "not one of")]),
    ('[daemon]\nrate = "50 kHz"\n', [(2, "daemon.rate", "outside 100 .. 20000 Hz")]),
    ('[daemon]\nrate = "1 km"\n', [(2, "daemon.rate", "unit 'km'")]),
    ('[deamon]\nrate = "1 kHz"\n', [(1, "deamon", "did you mean 'daemon'")]),
    ('[controller]\nlamda1 = "300 1/s"\n', [(2, "controller.lamda1", "did you mean 'lambda1'")]),
    ('[controller]\nkind = "pid"\n', [(2, "controller.kind", "not one of")]),
    ('[controller]\nhysteresis_compensation = "yes"\n',
     [(2, "controller.hysteresis_compensation", "true or false")]),
    ('[controller]\nfilter_hz = "900 Hz"\n', [(None, "controller.filter_hz", "0.45")]),
    ('[controller]\nkind = "smcpe-pid"\nlambda2 = "0 1/s^2"\n', [(3, "controller.lambda2", "Hurwitz")]),
    ('[limits]\nu_min = "100 V"\nu_max = "50 V"\n', [(3, "limits.u_max", "above limits.u_min")]),
    ('[limits]\nx_min = "20 um"\nx_max = "10 um"\n', [(3, "limits.x_max", "above limits.x_min")]),
    ('[limits]\nx_max = "45 um"\n', [(2, "limits.x_max", "beyond what limits.u_max reaches")]),
    ('[limits]\nu_min = "20 V"\nx_min = "1 um"\n', [(3, "limits.x_min", "below what limits.u_min")]),
    ('[limits]\nu_max = "100 V"\n[safety]\nsafe_voltage = "120 V"\n',
     [(4, "safety.safe_voltage", "outside limits.u_min")]),
    ('[safety]\noverrun_limit = 2.5\n', [(2, "safety.overrun_limit", "integer")]),
    ('[realtime]\npriority = 120\n', [(2, "realtime.priority", "outside 0 .. 99")]),
    ('[daemon]\nrate = "5 kHz"\n[realtime]\nspin = "200 us"\n',
     [(4, "realtime.spin", "not shorter than the loop's period (200 us at 5000 Hz)")]),
    ('[realtime]\nkeep_awake = true\n', [(2, "realtime.keep_awake", "needs the loop's CPU")]),
    ('[daemon]\nbackend = "apt"\n', [(2, "apt.kpz101", "required"), (2, "apt.ksg101", "required")]),
    ('[daemon]\nbackend = "apt"\n[apt]\nkpz101 = "59000001"\nksg101 = "/dev/ttyUSB1"\n',
     [(4, "apt.kpz101", "starting with 29")]),
    ('[daemon]\nbackend = "apt"\n[apt]\nkpz101 = "29000001"\nksg101 = "59000001"\n'
     'voltage_limit = "100 V"\n', [(None, "limits.u_max", "above apt.voltage_limit")]),
    ('[apt]\nvoltage_limit = "120 V"\n', [(2, "apt.voltage_limit", "one of 75, 100, 150")]),
    ('[sim]\nplant = "no-such-preset"\n', [(2, "sim.plant", "no-such-preset")]),
    ('[endpoints]\ntcp_command = "tcp://0.0.0.0:5555"\n', [(2, "endpoints.tcp_command", "needs CURVE")]),
    ('[endpoints]\ntcp_command = "127.0.0.1:5555"\n', [(2, "endpoints.tcp_command", "tcp://HOST:PORT")]),
    ('[endpoints]\ncurve_secret_key = "/nonexistent.key_secret"\n',
     [(2, "endpoints.curve_secret_key", "/nonexistent"), (2, "endpoints.curve_clients", "both")]),
    ("[daemon\nrate = 1\n", [(1, "", "not valid TOML")]),
    ("daemon = 3\n", [(1, "daemon", "expected a table")]),
    # several problems at once: every one reported, in line order
    ('[daemon]\nrate = 5\n[limits]\nx_maxx = "1 um"\n[realtime]\nmlock = 1\n',
     [(2, "daemon.rate", "missing unit"), (4, "limits.x_maxx", "did you mean 'x_max'"),
      (6, "realtime.mlock", "true or false")]),
]


@pytest.mark.parametrize("text,expected", CORPUS, ids=[str(i) for i in range(len(CORPUS))])
def test_each_problem_is_named_with_its_line(text, expected):
    got = problems(text)
    assert len(got) == len(expected), got
    for (line, key, msg), (eline, ekey, words) in zip(got, expected):
        assert key == ekey, got
        assert words in msg, got
        if eline is not None:
            assert line == eline, got


def test_position_limits_follow_the_voltage_limits_unless_given():
    cfg = parse_config('[limits]\nu_max = "100 V"\n')
    c = cfg.model.model.curve
    span = c(100.0) - c(0.0)
    assert cfg.limits.x_max == pytest.approx(c(100.0) - 0.05 * span)
    assert parse_config("").limits.x_max == pytest.approx(37.5e-6)


def test_flags_override_the_file_and_are_checked_again():
    cfg = parse_config('[daemon]\nrate = "2 kHz"\n[controller]\nkind = "smcpe"\n')
    over = cfg.override(**{"daemon.rate": 5000.0, "controller.kind": "pi", "sim.seed": None})
    assert over.get("daemon.rate") == 5000.0 and over.controller.kind == "pi"
    assert cfg.get("daemon.rate") == 2000.0        # the original is unchanged
    with pytest.raises(ConfigError) as ei:
        cfg.override(**{"daemon.rate": 50.0})
    assert "daemon.rate" in str(ei.value)
    with pytest.raises(ConfigError) as ei:               # integer flags are checked too
        cfg.override(**{"realtime.priority": 120})
    assert "realtime.priority: 120 is outside 0 .. 99" in str(ei.value)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "piezod.cli", *args], capture_output=True,
                          text=True, cwd=tempfile.gettempdir(), timeout=60)


def test_check_config_cli_exit_codes(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('[daemon]\nname = "stage-x"\nrate = "2 kHz"\n')
    r = _cli("check-config", str(good))
    assert r.returncode == 0 and "stage-x" in r.stdout and "2000 Hz" in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[daemon]\nrate = 5\n[limits]\nx_maxx = "1 um"\n')
    r = _cli("check-config", str(bad))
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert lines[0].startswith(f"{bad}:2: daemon.rate: missing unit")
    assert lines[1].startswith(f"{bad}:4: limits.x_maxx: unknown key")
    assert lines[2] == f"{bad}: 2 problems"
    r = _cli("check-config", str(tmp_path / "missing.toml"))
    assert r.returncode == 1 and "No such file" in r.stderr


def test_daemon_refuses_to_start_on_a_bad_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'[daemon]\nruntime_dir = "{tmp_path / "rt"}"\n[controller]\nkind = "pid"\n')
    r = _cli("run", "--config", str(bad))
    assert r.returncode == 2
    assert f"{bad}:4: controller.kind" in r.stderr
    assert not (tmp_path / "rt").exists()          # nothing was started or created
