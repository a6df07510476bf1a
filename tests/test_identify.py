"""Model identification: recovery on synthetic records, the curve fit, bad input, the round
trip identify -> model file -> simulate, and excitation through a real daemon."""

import json
import signal
import time

import numpy as np
import pytest

from piezod import references
from piezod.client import Client
from piezod.offline.identify import (IdentifyError, Record, excite_offline, fit_curve, identify,
                             load_record, model_toml, save_record)
from piezod.params import Curve, load_model_file, load_preset
from helpers import piezod_cli, piezod_popen, start_sim_daemon, stop_daemon


@pytest.fixture(scope="module")
def pk4_records():
    recs = [excite_offline("pk4fyc2", s, 1000.0, 2e-9, seed=i)
            for i, s in enumerate(("ramp", "sine", "stepped-sine"))]
    ver = [excite_offline("pk4fyc2", "verify-sine", 1000.0, 2e-9, seed=9)]
    return recs, ver


def test_recovers_pk4fyc2_from_noisy_records(pk4_records):
    recs, ver = pk4_records
    true = load_preset("pk4fyc2").plant
    fit = identify(recs, ver, k=true.k, starts=1)
    p = {n: v["value"] for n, v in fit.parameters.items()}
    h, c = true.hysteresis, true.curve
    for name, want in (("m/k", true.m / true.k), ("b/k", true.b / true.k), ("alpha", h.alpha),
                       ("beta", h.beta), ("gamma", h.gamma), ("p1", c.p1), ("p2", c.p2),
                       ("p3", c.p3), ("p4", c.p4)):
        assert p[name] == pytest.approx(want, rel=0.02), name
    # the 95 % intervals cover the truth to within a few of their widths, and are not zero
    assert 0 < fit.parameters["alpha"]["ci95"] < 0.01
    s = fit.summary()
    assert s["fit"]["nrmse_pct"] < 0.05 and s["verify"]["nrmse_pct"] < 0.05
    assert fit.parameters["m"]["value"] == pytest.approx(true.m, rel=0.02)
    assert "not identifiable" in s["notes"][0]


def test_curve_fit_on_a_known_cubic():
    c = Curve(p1=1.2e-13, p2=-7e-10, p3=3.1e-7, p4=5e-7, u_min=0.0, u_max=150.0)
    t = np.arange(20000) / 1000.0
    u = 75 - 75 * np.cos(2 * np.pi * 0.1 * t)          # up and down, no hysteresis
    rec = Record(t, u, np.array([c(v) for v in u]), {"signal": "cubic", "rate_hz": 1000.0})
    got = fit_curve(rec)
    for v in (5.0, 40.0, 75.0, 110.0, 145.0):
        assert got(v) == pytest.approx(c(v), abs=2e-9)      # 2 nm of a 32 um range


def test_model_file_round_trip_and_simulate(tmp_path, pk4_records):
    recs, _ = pk4_records
    fit = identify(recs, k=294.31, starts=1)
    path = tmp_path / "id.toml"
    path.write_text(model_toml(fit.model, fit))
    m = load_model_file(path).plant
    assert m.hysteresis.alpha == pytest.approx(fit.model.hysteresis.alpha, rel=1e-7)
    assert m.curve.p3 == pytest.approx(fit.model.curve.p3, rel=1e-7)
    r = piezod_cli("simulate", "--plant", path, "--reference", "sine", "--rate", "1000",
                   "--noise", "2e-9", "--json", timeout=120)
    assert r.returncode == 0, r.stderr
    assert 0 < json.loads(r.stdout)["iae"] < 1e-6


@pytest.mark.timing            # the fit's own wall-clock time is bounded (out["seconds"])
def test_cli_excite_identify_json(tmp_path):
    files = []
    for s in ("ramp", "sine", "stepped-sine", "verify-sine"):
        f = tmp_path / f"{s}.npz"
        r = piezod_cli("excite", "--offline", "--signal", s, "--out", f)
        assert r.returncode == 0, r.stderr
        files.append(str(f))
    r = piezod_cli("identify", *files[:3], "--verify", files[3], "--out", tmp_path / "m.toml",
                   "--json", "--starts", "1", "--k", "294.31", "--plot", tmp_path / "plots",
                   timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["fit"]["nrmse_pct"] < 0.05 and out["verify"]["nrmse_pct"] < 0.05
    assert out["parameters"]["alpha"]["value"] == pytest.approx(0.45, rel=0.02)
    assert out["seconds"] < 60
    assert sorted(p.split("/")[-1] for p in out["plots"]) == [
        "curve.png", "identification-loops.png", "verification-loops.png"]


def _write(tmp_path, name, **arrays):
    p = tmp_path / name
    meta = arrays.pop("meta", None)
    if meta is not None:
        arrays["meta"] = json.dumps(meta)
    np.savez(p, **arrays)
    return p


@pytest.mark.parametrize("case,words", [
    ("missing", "missing channel(s) x"),
    ("units", "channel x is in 'um'"),
    ("short", "too short"),
    ("constant_u", "no excitation"),
    ("constant_x", "constant, or not connected"),
    ("nan", "x is not finite at sample 123"),
    ("saturated", "saturated"),
    ("rate", "fixed rate"),
    ("lengths", "different lengths"),
])
def test_bad_records_are_refused_with_the_reason(tmp_path, case, words):
    t = np.arange(5000) / 1000.0
    u = 75 - 75 * np.cos(2 * np.pi * 0.2 * t)
    x = 2.5e-7 * u
    kw = {"t": t, "u": u, "x": x}
    if case == "missing":
        kw.pop("x")
    elif case == "units":
        kw["meta"] = {"units": {"t": "s", "u": "V", "x": "um"}}
    elif case == "short":
        kw = {k: v[:500] for k, v in kw.items()}
    elif case == "constant_u":
        kw["u"] = np.full_like(u, 20.0)
    elif case == "constant_x":
        kw["x"] = np.full_like(x, 1e-6)
    elif case == "nan":
        kw["x"] = x.copy()
        kw["x"][123] = np.nan
    elif case == "saturated":
        kw["x"] = np.minimum(x, 20e-6)
    elif case == "rate":
        kw["t"] = t.copy()
        kw["t"][100:] += 0.0005
    elif case == "lengths":
        kw["u"] = u[:-1]
    with pytest.raises(IdentifyError, match=words.replace("(", r"\(").replace(")", r"\)")):
        load_record(_write(tmp_path, "r.npz", **kw))


def test_identify_cli_refuses_bad_files_with_exit_2(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    r = piezod_cli("identify", bad, "--out", tmp_path / "m.toml")
    assert r.returncode == 2 and "not a readable npz record" in r.stderr
    assert not (tmp_path / "m.toml").exists()


ID_LIMITS = ("--set", "limits.x_min=-2.6 um", "--set", "limits.x_max=41.04 um")   # admit 0-150 V


def test_excite_through_a_real_daemon_applies_the_signal_in_open_loop(tmp_path):
    from piezod.offline.excite import excite_daemon

    proc = start_sim_daemon(tmp_path, *ID_LIMITS)
    try:
        with Client(runtime_dir=tmp_path) as c:
            before = c.call("get_controller")
            rec = excite_daemon(c, "sine")
            ref = references.make("id-sine")
            want = ref.volts(np.arange(len(rec.u)) / 1000.0)[0]
            assert len(rec.u) == 15000 and rec.meta["source"] == "daemon"
            assert np.max(np.abs(rec.u - want)) < 1e-6           # volts, exactly the signal
            assert np.ptp(rec.x) > 30e-6                          # the stage went through its loop
            # the controller comes back once the run is over
            deadline = time.monotonic() + 5
            while c.call("get_controller")["kind"] != before["kind"]:
                assert time.monotonic() < deadline
            p = save_record(rec, tmp_path / "d.npz")
            back = load_record(p)
            assert back.rate == 1000.0 and back.meta["units"] == {"t": "s", "u": "V", "x": "m"}
            assert back.meta["daemon"]["limits"]["u_max"] == 150.0
    finally:
        stop_daemon(proc)


def test_interrupted_excitation_disables_the_output(tmp_path):
    proc = start_sim_daemon(tmp_path, *ID_LIMITS)
    try:
        # Ctrl-C's default action for the child, whatever this run inherited: a shell runs a
        # background job with SIGINT ignored, and Python then leaves it ignored
        ex = piezod_popen("excite", "--signal", "sine", "--out", tmp_path / "x.npz",
                          "--runtime-dir", tmp_path,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        with Client(runtime_dir=tmp_path) as c:
            deadline = time.monotonic() + 20
            while not (c.status()["trajectory"] and c.status()["voltage"] > 20.0):
                assert time.monotonic() < deadline, "the excitation did not start"
                time.sleep(0.05)
            ex.send_signal(signal.SIGINT)
            assert ex.wait(20) == 130
            st = c.status()
            assert st["state"] == "idle" and not st["output_enabled"]
            while c.status()["voltage"] > 0.0:             # ramping down at 300 V/s
                assert time.monotonic() < deadline + 5
                time.sleep(0.05)
        assert "interrupted: output disabled" in ex.stderr.read()
        assert not (tmp_path / "x.npz").exists()
    finally:
        stop_daemon(proc)


def test_an_excitation_cut_short_writes_no_record_and_fails(tmp_path):
    """An excitation another client aborts (or a fault cuts) is an error, not a short
    record written as if it had run."""
    proc = start_sim_daemon(tmp_path, *ID_LIMITS)
    try:
        ex = piezod_popen("excite", "--signal", "sine", "--out", tmp_path / "x.npz",
                          "--runtime-dir", tmp_path)
        with Client(runtime_dir=tmp_path) as c:
            deadline = time.monotonic() + 20
            while not (c.status()["trajectory"] and c.status()["voltage"] > 20.0):
                assert time.monotonic() < deadline, "the excitation did not start"
                time.sleep(0.05)
            c.abort()
            assert ex.wait(30) == 2
        err = ex.stderr.read()
        assert "the excitation was cancelled after" in err and "no record written" in err, err
        assert not (tmp_path / "x.npz").exists()
    finally:
        stop_daemon(proc)
