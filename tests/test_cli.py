"""The command line, run as a real subprocess."""

import json
import re
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest


def piezod(*args, check=True):
    # run away from the checkout, so the installed package (with its compiled core) is used
    r = subprocess.run([sys.executable, "-m", "piezod.cli", *args], capture_output=True,
                       text=True, timeout=300, cwd=tempfile.gettempdir())
    if check:
        assert r.returncode == 0, r.stderr
    return r


def test_simulate_json_and_files(tmp_path):
    out, png = tmp_path / "run.npz", tmp_path / "run.png"  # absolute paths
    r = piezod("simulate", "--plant", "pk4fyc2", "--controller", "smcpe-pid", "--reference",
               "ramp", "--rate", "2000", "--noise", "2e-9", "--seed", "4", "--json",
               "--out", str(out), "--plot", str(png))
    m = json.loads(r.stdout)
    assert {"iae", "rms", "max_abs", "duration"} <= set(m)
    assert 0 < m["iae"] < 1e-6 and abs(m["duration"] - 15.103) < 1e-3
    d = np.load(out)
    assert len(d["e"]) == round(m["duration"] * 2000) and float(d["rate"]) == 2000.0
    assert json.loads(str(d["units"]))["u"] == "V"
    # the same sum, to rounding (numpy's pairwise sum follows the array's alignment)
    assert np.sum(np.abs(d["e"])) / 2000.0 == pytest.approx(m["iae"], rel=1e-12)
    assert png.stat().st_size > 10000


def test_simulate_is_deterministic_for_a_seed():
    a = piezod("simulate", "--rate", "1000", "--noise", "2e-9", "--seed", "9", "--json").stdout
    b = piezod("simulate", "--rate", "1000", "--noise", "2e-9", "--seed", "9", "--json").stdout
    c = piezod("simulate", "--rate", "1000", "--noise", "2e-9", "--seed", "8", "--json").stdout
    assert a == b and json.loads(a)["iae"] != json.loads(c)["iae"]


def test_bad_arguments_are_named():
    r = piezod("simulate", "--rate", "-5", check=False)
    assert r.returncode == 2 and "--rate must be positive" in r.stderr
    r = piezod("simulate", "--noise", "lots", check=False)
    assert r.returncode == 2 and "expected metres" in r.stderr
    r = piezod("simulate", "--plant", "/no/such/model.toml", check=False)
    assert r.returncode == 2 and "No such file" in r.stderr
    r = piezod("simulate", "--rate", "100", check=False)  # 50 Hz filter needs > 111 Hz
    assert r.returncode == 2 and "filter_hz" in r.stderr
    for args in (["loop", "--keep-awake"], ["loop", "--load", "--keep-awake"]):   # no --cpu
        r = piezod("bench", *args, check=False)
        assert r.returncode == 2 and "--keep-awake is for bench loop --load with --cpu" in r.stderr
    r = piezod("run", "--sim", "--keep-awake", check=False)
    assert r.returncode == 2 and "realtime.keep_awake: needs the loop's CPU" in r.stderr


def test_experiments_json_rows():
    rows = json.loads(piezod("experiments", "--rate", "2000", "--json").stdout)
    exps = {r["experiment"] for r in rows}
    assert exps == {"hysteresis", "switching", "ramp", "ramp-hold", "sine"}
    ramp = {r["controller"]: r for r in rows if r["experiment"] == "ramp"}
    assert ramp["pi"]["paper_iae"] == 1.9734e-6 and ramp["smcpe-pid"]["paper_iae"] == 5.4097e-7
    assert all(r["iae"] > 0 for r in rows)
    # chattering grows with eta under sgn (Section 3.2)
    sgn = {r["variant"]: r["du_rms"] for r in rows if r["variant"].startswith("sgn")}
    assert sgn["sgn eta=25 V"] > sgn["sgn eta=3 V"] > sgn["sgn eta=0.2 V"]


def test_bench_core_json():
    r = json.loads(piezod("bench", "core", "--repeats", "1", "--json").stdout)
    assert {"step_ns", "python_step_ns", "speedup", "realtime_factor"} <= set(r)
    assert r["step_ns"] > 0 and r["speedup"] > 1 and r["realtime_factor"] > 1
    assert 0 < r["plant_ns_per_tick"] < r["batch_ns_per_tick"]
    assert r["batch_fresh_ns_per_tick"] > 0
    assert 0 < r["plant_noiseless_ns_per_tick"] < r["batch_ns_per_tick"]
    assert r["batch_isa"] in ("avx2+fma", "baseline")
    assert r["batch_baseline_ns_per_tick"] > 0 and r["baseline_realtime_factor"] > 1
    assert r["parallel_speedup"] > 0 and r["parallel_cpus"] >= 1 and r["parallel_cpu_per_wall"] > 0
    assert r["parallel_process_speedup"] > 0


def test_bench_loop_load_alternates_rounds_and_takes_the_median_p99():
    # with the loop's CPU given (where there are two to share), each round also counts
    # that CPU's interrupts, and the daemon keeps that CPU awake
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[-1] if len(cpus) > 1 else -1
    r = json.loads(piezod("bench", "loop", "--load", "--seconds", "0.3", "--repeats", "2",
                          *(["--cpu", str(cpu), "--keep-awake"] if cpu >= 0 else []),
                          "--json").stdout)
    assert r["rounds"] == 2
    assert r["rt"]["keep_awake"] == ("in force" if cpu >= 0 else "not asked")
    m = r["memory"]
    assert set(m) == {"free_page_reporting_order", "transparent_hugepage"}
    assert m["free_page_reporting_order"] is None or m["free_page_reporting_order"] >= 0
    for k in ("unloaded", "control", "loaded"):
        per = r[k]["p99_us_per_round"]
        assert len(per) == 2 and r[k]["ticks"] == 2 * 300
        assert r[k]["p99_us"] == pytest.approx(float(np.median(per)))
        assert 0 <= r[k]["p50_us"] <= r[k]["max_us"] and max(per) <= r[k]["max_us"]
        irq = r[k]["interrupts_per_round"]
        assert len(irq) == 2
        if cpu >= 0:
            # the loop sleeps to each of its 300 deadlines a round: its CPU's timer fires
            assert all(set(i) == {"timer", "reschedule", "function_call", "tlb", "devices"}
                       and i["timer"] >= 100 and min(i.values()) >= 0 for i in irq)
        else:
            assert irq == [{}, {}]
    assert r["p99_ratio"] == pytest.approx(r["loaded"]["p99_us"] / r["unloaded"]["p99_us"])
    assert r["control_ratio"] == pytest.approx(r["control"]["p99_us"] / r["unloaded"]["p99_us"])
    assert min(r["subscriber_rows"]) > 0 and r["status_rtt_ms"]["n"] > 0
    q = r["status_rtt_unloaded_ms"]
    assert q["n"] == 500 and 0 < q["p50"] <= q["p99"]


def test_cpu_interrupts_counts_one_cpus_rows_and_nothing_for_a_cpu_not_there():
    from piezod.bench import cpu_interrupts

    assert cpu_interrupts(-1) == {} and cpu_interrupts((os.cpu_count() or 1) + 1000) == {}
    a = cpu_interrupts(0)
    b = cpu_interrupts(0)
    assert set(a) == {"timer", "reschedule", "function_call", "tlb", "devices"}
    assert all(b[k] >= a[k] >= 0 for k in a)     # counters only grow
    assert a["timer"] > 0


def test_plot_cli_draws_a_recorded_file_and_refuses_others(tmp_path):
    from piezod.records import RECORD_FIELDS

    f = [n for n, _ in RECORD_FIELDS]
    d = np.zeros((500, len(f)))
    d[:, f.index("t")] = np.arange(500) / 1000.0
    d[:, f.index("x")] = 1e-5
    rec = tmp_path / "r.npz"
    np.savez(rec, data=d, fields=np.array(f))
    r = piezod("plot", str(rec), "--out", str(tmp_path / "r.png"))
    assert r.returncode == 0 and (tmp_path / "r.png").stat().st_size > 10000
    txt = tmp_path / "x.toml"
    txt.write_text("not npz")
    r = piezod("plot", str(txt), "--out", str(tmp_path / "x.png"), check=False)
    assert r.returncode == 2 and "not an npz file" in r.stderr
    assert not (tmp_path / "x.png").exists()


def test_each_quantity_is_named_with_its_unit():
    r = piezod("simulate", "--dac-lsb", "-1", check=False)
    assert r.returncode == 2 and "argument --dac-lsb: must be >= 0 V, got '-1'" in r.stderr
    r = piezod("run", "--sim", "--spin", "x", check=False)
    assert r.returncode == 2 and "argument --spin: expected seconds, got 'x'" in r.stderr
    r = piezod("bench", "loop", "--spin", "-1", check=False)
    assert r.returncode == 2 and "argument --spin: must be >= 0 s, got '-1'" in r.stderr
    r = piezod("simulate", "--sensor-lsb", "inf", check=False)
    assert r.returncode == 2 and "argument --sensor-lsb: must be >= 0 m, got 'inf'" in r.stderr


def test_emulate_hands_every_argument_to_the_emulator():
    r = piezod("emulate", "--help")
    assert r.stdout.startswith("usage: piezod emulate") and "--link-dir" in r.stdout
    r = piezod("emulate", "--latency", "1", check=False)
    assert r.returncode == 2 and "usage: piezod emulate" in r.stderr and "--latency" in r.stderr


def test_a_bug_is_not_reported_as_a_user_error(monkeypatch, capsys):
    import piezod.cli
    from piezod.cli import daemon

    for exc in (ValueError("a bug"), KeyError("a bug"), RuntimeError("a bug")):
        def handler(a, exc=exc):
            raise exc
        monkeypatch.setattr(daemon, "_cmd_check_config", handler)
        with pytest.raises(type(exc), match="a bug"):
            piezod.cli.main(["check-config", "any.toml"])
        assert "piezod: error" not in capsys.readouterr().err


def test_a_piezod_error_is_one_line_and_status_2(monkeypatch, capsys):
    import piezod.cli
    from piezod.cli import daemon
    from piezod.daemon.config import parse_config
    from piezod.errors import PiezodError
    from piezod.params import ParamError

    def raiser(exc):
        def handler(a):
            raise exc
        return handler

    for exc in (ParamError("bad gain"), PiezodError("bad gain")):
        monkeypatch.setattr(daemon, "_cmd_check_config", raiser(exc))
        assert piezod.cli.main(["check-config", "any.toml"]) == 2
        assert capsys.readouterr().err == "piezod: error: bad gain\n"
    with pytest.raises(PiezodError) as ei:       # a ConfigError: a line per problem
        parse_config('[daemon]\nrate = "1 Hz"\nbogus = 1\n', "x.toml")
    monkeypatch.setattr(daemon, "_cmd_check_config", raiser(ei.value))
    assert piezod.cli.main(["check-config", "any.toml"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(e.startswith("piezod: error: x.toml:") for e in err)
    assert "daemon.rate" in err[0] and "daemon.bogus" in err[1]


def test_safe_off_ramps_to_the_configured_safe_voltage_and_holds_it_there(tmp_path):
    # the daemon's shutdown leaves the output at safety.safe_voltage, enabled when that is
    # above 0 V (a disabled KPZ101 outputs 0 V: disabling there would step it): so does
    # safe-off
    import time

    from piezod.hw.apt.connect import make_link
    from piezod.hw.apt.devices import Kpz101
    from piezod.testing.apt import EmulatorProcess, apt_config

    emu = EmulatorProcess(tmp_path / "dev")
    try:
        cfg = apt_config(tmp_path, emu, 250.0,
                         extra='[safety]\nsafe_voltage = "20 V"\nramp_rate = "100 V/s"\n')

        def kpz101():
            return Kpz101(make_link(emu.paths["KPZ101"], "KPZ101", 0.05).open(), 150.0)

        kpz = kpz101()                       # left high and enabled, as after a crash
        kpz.link.send(kpz.set_volts_bytes(80.0))
        kpz.enable(True)
        kpz.link.close()
        t0 = time.monotonic()
        r = piezod("safe-off", "--config", str(cfg))
        took = time.monotonic() - t0
        assert "output 20.000 V, enabled (the safe voltage" in r.stdout
        assert took > 60.0 / 100.0           # ramped at 100 V/s, not set at once
        kpz = kpz101()
        assert abs(kpz.read_volts() - 20.0) < 0.01 and kpz.status().has("enabled")
        kpz.link.close()
    finally:
        emu.close()


def test_output_cut_off_by_its_reader_ends_quietly_with_141():
    """`piezod ... | head -1`: a closed pipe is no error to report (it was one line and exit
    2, "[Errno 32] Broken pipe")."""
    import subprocess

    from piezod.testing.daemon import piezod_command

    p = subprocess.Popen(piezod_command("systemd", "show", "piezod.service"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()                          # the reader is gone before anything is written
    err = p.stderr.read()
    assert p.wait(timeout=60) == 141 and err == b""


def test_simulate_and_robustness_take_a_gains_file(tmp_path):
    """--gains FILE.toml: a [controller] table (tune --out's) is the controller simulate runs
    and robustness measures; keys it leaves out keep the defaults; bad files are refused."""
    from piezod.gains import default_gains
    from piezod.offline.simulate import simulate

    g = tmp_path / "gains.toml"
    g.write_text('[controller]\nkind = "smcpe-pid"\nlambda1 = "290 1/s"\nlambda2 = "406 1/s^2"\n'
                 'eta = "0.8 V"\ndelta = "6.5 um/s"\nfilter_hz = "51 Hz"\n')
    r = json.loads(piezod("simulate", "--gains", g, "--reference", "step-1um", "--rate", "1000",
                          "--json").stdout)
    cp = default_gains("smcpe-pid").with_(lambda1=290.0, lambda2=406.0, eta=0.8, delta=6.5e-6,
                                          filter_hz=51.0)
    want = simulate("pk4fyc2", cp, "step-1um", 1000.0).metrics
    assert r["controller"] == "smcpe-pid"
    assert r["true_iae"] == want["true_iae"] and r["step_t90"] == want["step_t90"]
    # not the defaults' run (the file's gains did something)
    assert r["true_iae"] != simulate("pk4fyc2", "smcpe-pid", "step-1um", 1000.0).metrics["true_iae"]
    # the table's kind is the controller run, whatever --controller's default
    k = tmp_path / "smcpe.toml"
    k.write_text('[controller]\nkind = "smcpe"\n')
    r = json.loads(piezod("simulate", "--gains", k, "--rate", "2000", "--json").stdout)
    assert r["controller"] == "smcpe"
    assert r["true_iae"] == simulate("pk4fyc2", "smcpe", "sine", 2000.0).metrics["true_iae"]
    rb = json.loads(piezod("robustness", "--gains", g, "--rate", "1000", "--sensor-delay", "0",
                           "--actuator-delay", "0", "--json").stdout)
    assert rb["controller"]["lambda1"] == 290.0 and rb["controller"]["delta"] == 6.5e-6
    for text, msg in (("x = 1\n", "no \\[controller\\] table"),
                      ('[controller]\nkind = "foo"\n', "controller.kind 'foo'"),
                      ('[controller]\neta = "nan V"\n', "controller.eta"),
                      ("[controller\n", "Expected .\\]. at the end of a table")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        for cmd in ("simulate", "robustness"):
            p = piezod(cmd, "--gains", bad, check=False)
            assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
            assert re.search(f"--gains .*bad.toml: .*{msg}", p.stderr), p.stderr
    p = piezod("simulate", "--gains", tmp_path / "none.toml", check=False)
    assert p.returncode == 2 and "No such file" in p.stderr
