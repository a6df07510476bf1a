"""Every place a plant is built from a preset takes the Prandtl-Ishlinskii preset pk4fyc2-pi:
simulate and experiments (in-process and through the CLI), robustness's perturbed plants, the
daemon's simulated backend and its configuration, the APT emulator's stage, and excite +
identify on records made on it (a Bouc-Wen model fitted to a PI plant).  Short runs."""

from __future__ import annotations

import json
import time
import types
from importlib import resources

import numpy as np
import pytest

from piezod import core
from piezod.daemon.config import ConfigError, parse_config
from piezod.daemon.server import Daemon, DaemonConfig
from piezod.hw.apt.emulator.devices import Stage
from piezod.offline import fit_pi
from piezod.offline.experiments import _cases, run_experiments
from piezod.offline.identify import excite_offline, identify
from piezod.offline.robustness import perturbed
from piezod.offline.simulate import simulate
from piezod.params import PlantOptions, load_preset
from helpers import piezod_cli

PLANT = "pk4fyc2-pi"


def test_simulate_runs_the_pi_plant_against_the_bouc_wen_model():
    r = simulate(PLANT, "smcpe-pid", "sine", 1000.0)
    assert r.preset == PLANT
    assert r.trace.x.size == 15000 and np.all(np.isfinite(r.trace.x))
    # tracks the paper's sine to well under its 1.5441e-6 m s (Table 4) on this plant too
    assert 0 < r.metrics["iae"] < 2e-7


def test_experiments_keep_the_papers_ordering_on_the_pi_plant():
    rows = run_experiments(plant=PLANT, rate=1000.0)
    for exp in ("ramp", "sine"):
        iae = {r["controller"]: r["iae"] for r in rows if r["experiment"] == exp}
        assert iae["pi"] > iae["smcpe"] > iae["smcpe-pid"], (exp, iae)


def test_cli_simulate_and_experiments_take_the_preset():
    r = piezod_cli("simulate", "--plant", PLANT, "--rate", "1000", "--json", check=True)
    out = json.loads(r.stdout)
    assert out["plant"] == PLANT and 0 < out["iae"] < 2e-7
    r = piezod_cli("experiments", "--plant", PLANT, "--rate", "1000", "--json", check=True)
    rows = json.loads(r.stdout)
    # every case the module runs (the paper's Sections 3.1-3.3), each on this plant
    want = [(exp, kind, variant) for exp, kind, variant, *_ in _cases()]
    assert [(r["experiment"], r["controller"], r["variant"]) for r in rows] == want
    assert {"without h", "with h (law)", "with h (ref)"} <= {r["variant"] for r in rows}
    r = piezod_cli("simulate", "--help", check=True)
    assert PLANT in r.stdout


def test_robustness_scales_a_pi_plants_gain():
    plant = load_preset(PLANT).plant
    p = perturbed(plant, "gain", 1.3)
    assert p.hysteresis.weights == pytest.approx(tuple(1.3 * w for w in plant.hysteresis.weights))
    _, x0, h0 = fit_pi.major_loop(plant)
    _, x1, h1 = fit_pi.major_loop(p)
    np.testing.assert_allclose(h1, 1.3 * h0, rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(x1, 1.3 * x0, rtol=1e-9, atol=1e-15)


def test_the_daemon_config_takes_the_preset_and_refuses_a_pi_model(tmp_path):
    cfg = parse_config(f'[sim]\nplant = "{PLANT}"\n', "f.toml")
    assert cfg.plant.plant.hysteresis.kind == "prandtl-ishlinskii"
    assert cfg.model.model.bouc_wen           # the controller gets the preset's [model]
    # a model file that is a PI plant alone would hand the controller a PI model: refused
    text = resources.files("piezod").joinpath(f"presets/{PLANT}.toml").read_text()
    f = tmp_path / "pi-only.toml"
    f.write_text(text.split("\n[model]\n")[0])
    with pytest.raises(ConfigError) as ei:
        parse_config(f'[model]\nfile = "{f}"\n', "f.toml")
    assert any(p.key == "model.file" and "Bouc-Wen" in p.message for p in ei.value.problems)


def test_the_daemons_simulated_backend_runs_the_pi_plant(tmp_path):
    cfg = parse_config(f'[sim]\nplant = "{PLANT}"\n').override(
        **{"daemon.runtime_dir": str(tmp_path), "daemon.rate": 1000.0})
    d = Daemon(DaemonConfig.from_config(cfg))
    try:
        assert d.backend.plant.model.hysteresis.kind == "prandtl-ishlinskii"
        # at rest at the safe voltage, virgin
        assert d.backend.plant.u0 == pytest.approx(cfg.get("safety.safe_voltage"), abs=1e-9)
        d.start_loop()
        d.commands["enable_output"].handler(d, {}, [])
        deadline = time.monotonic() + 10.0
        while d.loop.state != "running":
            d.periodic()
            assert time.monotonic() < deadline, f"not running: {d.loop.state}"
            time.sleep(0.005)
        r = d.commands["move_to"].handler(d, {"x": 15e-6}, [])
        deadline = time.monotonic() + 15.0
        while True:
            d.periodic()
            st = d.commands["trajectory_status"].handler(d, {"id": r["id"]}, [])
            if st["state"] == "done":
                break
            assert time.monotonic() < deadline, "the move did not finish"
            time.sleep(0.005)
        deadline = time.monotonic() + 5.0
        while abs(d.backend.plant.x - 15e-6) > 20e-9:     # settles on the PI plant
            assert time.monotonic() < deadline, f"x = {d.backend.plant.x:.4g} m"
            time.sleep(0.01)
    finally:
        d.stop_loop()


def test_the_apt_emulators_stage_is_the_pi_plant():
    stage = Stage(PLANT, noise=0.0, seed=0, rate=10000.0)
    plant = load_preset(PLANT).plant
    assert stage.plant.model.hysteresis.kind == "prandtl-ishlinskii"
    assert stage.plant.u0 == 0.0 and stage.plant.x == pytest.approx(plant.curve(0.0), abs=1e-15)
    stage.output = types.SimpleNamespace(volts=75.0, enabled=True)
    stage.advance(stage.t0 + 4.0)              # 4 s of plant steps at 75 V, at once
    # settled (slow pole 5 rad/s) on the virgin branch: x = curve(75 V) - h
    assert stage.plant.x == pytest.approx(plant.curve(75.0) - stage.plant.h, abs=1e-10)
    assert stage.plant.h > 1e-6


def test_excite_and_identify_on_the_pi_plant():
    recs = [excite_offline(PLANT, s, 1000.0) for s in ("ramp", "sine")]
    assert recs[0].meta["plant"] == PLANT
    fit = identify(recs, starts=1, k=294.31)
    fit.model.validate()                       # a Bouc-Wen model, fitted to a PI plant
    assert fit.model.bouc_wen
    nrmse = fit.summary()["fit"]["nrmse_pct"]
    print(f"\nBouc-Wen identified on {PLANT}'s records: NRMSE {nrmse:.3f} %")
    assert nrmse < 0.5                         # the classes differ: not the 0.005 % of pk4fyc2


def test_the_plant_wrapper_reports_its_hysteresis():
    p = core.Plant(load_preset(PLANT).plant, PlantOptions(), 1000.0, u0=0.0)
    _, _, h = core.run_open_loop(p, np.linspace(0.0, 150.0, 1500))
    assert p.h == p.struct.h and p.h > 2e-6         # at the top of the virgin rise
    assert np.all(np.diff(h) >= 0)                  # h rises along a rising input
