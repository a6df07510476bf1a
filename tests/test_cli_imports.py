"""What the light commands import: `piezod check-config` is the systemd unit's ExecStartPre=,
so it must not load ZeroMQ, the C core or pyserial."""

import json
from pathlib import Path

from helpers import python_c


HEAVY = ("zmq", "piezod._core", "serial", "matplotlib", "scipy")
EXAMPLE = Path(__file__).resolve().parent.parent / "systemd" / "piezod.toml.example"


def loaded_after(*argv: str) -> dict:
    code = ("import json, sys, piezod.cli\n"
            f"rc = piezod.cli.main({list(argv)!r})\n"
            f"heavy = [m for m in {HEAVY!r} if m in sys.modules]\n"
            "print(json.dumps({'rc': rc, 'heavy': heavy}))")
    r = python_c(code, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.splitlines()[-1])


def test_check_config_loads_neither_zmq_nor_the_core_nor_serial(tmp_path):
    assert loaded_after("check-config", str(EXAMPLE)) == {"rc": 0, "heavy": []}
    bad = tmp_path / "bad.toml"
    bad.write_text('[daemon]\nrate = "-1 Hz"\n')
    assert loaded_after("check-config", str(bad)) == {"rc": 1, "heavy": []}


def test_safe_off_on_the_simulated_plant_loads_none_of_them():
    assert loaded_after("safe-off", "--config", str(EXAMPLE)) == {"rc": 0, "heavy": []}


def test_check_config_of_the_apt_backend_loads_none_of_them(tmp_path):
    apt = tmp_path / "apt.toml"
    apt.write_text('[daemon]\nbackend = "apt"\nrate = "250 Hz"\n'
                   '[apt]\nkpz101 = "/dev/ttyUSB0"\nksg101 = "/dev/ttyUSB1"\n')
    assert loaded_after("check-config", str(apt)) == {"rc": 0, "heavy": []}
