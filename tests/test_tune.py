"""piezod tune (issue 21): the objective, the search, the file it writes, its refusals.
Small samples and few evaluations at 390 Hz keep it quick."""

import json
import re
from pathlib import Path

import pytest

pytest.importorskip("scipy")

from piezod import cli                                        # noqa: E402
from piezod.daemon.config.schema import GAIN_UNITS            # noqa: E402
from piezod.offline import tune as T                          # noqa: E402
from piezod.params import load_preset                         # noqa: E402

PRESETS = Path(__file__).resolve().parent.parent / "piezod" / "presets"


def _spec(**kw) -> T.TuneSpec:
    base = dict(preset=load_preset("pk4fyc2"), rate=390.0, samples=2, maxiter=4,
                references=("sine",), uncertainty=T.Uncertainty(0.2, 0.0), threads=2)
    return T.TuneSpec(**{**base, **kw})


def test_the_tuned_gains_beat_the_defaults_on_their_objective():
    r = T.tune(_spec())
    d, t = r["default"], r["tuned"]
    assert t["J"] < 0.9 * d["J"], (d["J"], t["J"])
    # J is the worst case over the sample: recomputed from the figures it reports (one
    # reference: its worst IAE over the plants over the defaults' nominal, the worst du's
    # excess over the defaults', the worst share of ticks at a rail x 10)
    norm = d["figures"][0]["sine"]
    col = [f["sine"] for f in t["figures"]]
    j = (max(f["true_iae"] for f in col) / norm["true_iae"]
         + max(0.0, max(f["du_rms"] for f in col) / norm["du_rms"] - 1.0)
         + 10.0 * max(f["saturated"] for f in col))
    assert t["J"] == pytest.approx(j, rel=1e-12)
    assert len(t["figures"]) == 3 and all(f["sine"]["stable"] for f in t["figures"])
    assert T.worst(t["figures"], "sine") < T.worst(d["figures"], "sine")


def test_the_sample_is_seeded_valid_and_the_verify_set_is_new():
    spec = _spec(samples=5)
    a, b = T.sample_plants(spec, 5, 0), T.sample_plants(spec, 5, 0)
    assert [c.factors for c in a] == [c.factors for c in b] and a[0].factors == {}
    for c in a[1:]:
        c.plant.validate()
        assert all(0.8 <= f <= 1.2 for k, f in c.factors.items() if k != "gain")
    v = T.sample_plants(spec, 5, 1, nominal=False)
    assert not any(c.factors == w.factors for c in a for w in v)
    # +-delay ticks of unmodelled sensor delay, never below 0 in all
    d = T.sample_plants(_spec(uncertainty=T.Uncertainty(0.2, 0.5)), 20, 3)
    assert all(0.0 <= c.extra_delay <= 0.5 for c in d) and max(c.extra_delay for c in d) > 0.2


def test_tune_writes_a_controller_table_that_check_config_takes(tmp_path, capsys):
    out, png = tmp_path / "gains.toml", tmp_path / "tune.png"
    rc = cli.main(["tune", "--rate", "390", "--samples", "1", "--maxiter", "2",
                   "--no-margins", "--verify", "2", "--out", str(out), "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["verify"] and len(r["verify"]["tuned"]) == 2
    text = out.read_text()
    assert "[controller]" in text and 'kind = "smcpe-pid"' in text
    for k in ("lambda1", "lambda2", "eta", "delta", "filter_hz"):
        m = re.search(rf'^{k} = "(\S+) (\S+)"$', text, re.M)
        assert m and m.group(2) == GAIN_UNITS[k]
        assert float(m.group(1)) == pytest.approx(r["tuned"]["gains"][k], rel=1e-5)
    assert cli.main(["check-config", str(out)]) == 0
    assert "ok" in capsys.readouterr().out
    del png


def _half_travel(tmp_path) -> Path:
    """pk4fyc2 with half its displacement per volt: 19 um of travel, the sine needs 36."""
    text = (PRESETS / "pk4fyc2.toml").read_text()
    for key in ("p1", "p2", "p3", "p4", "d"):
        text = re.sub(rf'^{key} = "(\S+) ', lambda m: f'{key} = "{float(m.group(1)) / 2:g} ',
                      text, flags=re.M)
    p = tmp_path / "short.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("args, said", [
    (["--plant", "{short}"], r"cannot reach the ramp reference: it spans 2.57 .. 35.9 um"),
    (["--rate", "20000", "--sensor-delay", "3ms", "--actuator-delay", "1ms"],
     r"rate 20000 Hz is infeasible for the delay: .* more than the 64 ticks"),
    (["--bound", "lambda1=500:100"], r"bounds of lambda1: need 0 < low < high"),
    (["--bound", "filter_hz=200:300", "--rate", "390"], r"bounds of filter_hz: 200 Hz and above"),
    (["--bound", "gamma=1:2"], r"--bound gamma: not a tuned gain"),
    (["--uncertainty", "1.5"], r"--uncertainty 1.5: a fraction in \[0, 1\)"),
    (["--apply"], r"--apply sends the gains to a daemon: give --daemon too"),
    (["--references", "sinus"], r"--references sinus: known references are ramp, "),
    (["--references", "sine", "sine"], r"--references: sine given more than once"),
    (["--seed", "-1"], r"--seed -1: 0 or more"),
    (["--layer-starts", "1,0"], r"--layer-starts takes positive factors"),
    (["--verify", "-1"], r"--verify must be positive"),
    (["--plant", "nosuch"], r"nosuch: not a preset \(paper, pk4fyc2, pk4fyc2-pi\)"),
    # a gains file is read and checked at the rate before the search, not after it
    (["--rate", "390", "--gains", "{fast}"], r"--gains .*fast.toml: filter_hz \(1e\+06 Hz\) "
                                             r"must be below 0.45 x the loop rate"),
    (["--gains", "{nocontroller}"], r"--gains .*none.toml: no \[controller\] table"),
])
def test_bad_input_exits_2_naming_the_problem(tmp_path, capsys, monkeypatch, args, said):
    (tmp_path / "fast.toml").write_text('[controller]\nfilter_hz = "1e6 Hz"\n')
    (tmp_path / "none.toml").write_text('[model]\nfile = "m.toml"\n')
    files = {"{fast}": tmp_path / "fast.toml", "{nocontroller}": tmp_path / "none.toml"}
    args = [a.replace("{short}", str(_half_travel(tmp_path))) if a == "{short}"
            else str(files.get(a, a)) for a in args]
    # every closed-loop run of a search goes through T.evaluate: counted, not replaced
    evaluated = []
    real = T.evaluate
    monkeypatch.setattr(T, "evaluate", lambda *a, **k: evaluated.append(1) or real(*a, **k))
    try:
        code = cli.main(["tune", "--samples", "1", "--maxiter", "1", *args])
    except SystemExit as exc:                      # argparse's own refusals
        code = exc.code
    assert code == 2
    assert evaluated == []                         # refused before any search
    err = capsys.readouterr().err
    assert re.search(said, err), err


def test_gains_toml_units_are_the_config_schemas():
    cp = T.base_gains(_spec())
    text = T.gains_toml(cp, "a note")
    for k, u in re.findall(r'^(\w+) = "\S+ (\S+)"$', text, re.M):
        assert GAIN_UNITS[k] == u


def test_the_objective_takes_each_references_worst_plant():
    """J is the mean over the references of each one's worst plant, not the worst plant's
    mean: a plant bad on the sine cannot hide behind its good ramp."""
    def fig(iae, du=0.1, sat=0.0, stable=True):
        return {"true_iae": iae, "du_rms": du, "saturated": sat, "stable": stable}

    norm = {"ramp": fig(1.0), "sine": fig(1.0)}
    cases = [{"ramp": fig(1.0), "sine": fig(1.0)},
             {"ramp": fig(0.5), "sine": fig(3.0)},      # bad on the sine
             {"ramp": fig(2.0), "sine": fig(0.5)}]      # bad on the ramp
    spec = _spec(references=("ramp", "sine"))
    assert T.objective(spec, cases, norm) == pytest.approx((2.0 + 3.0) / 2)
    # the worst du over the plants, beyond the defaults', per reference (ramp and sine)
    cases[2]["sine"] = fig(0.5, du=0.15)
    assert T.objective(spec, cases, norm) == pytest.approx(2.5 + 0.5)
    # a quantile below 1: per reference, the quantile over the plants ("higher")
    q = _spec(references=("ramp", "sine"), quantile=0.5)
    assert T.objective(q, cases, norm) == pytest.approx((1.0 + 1.0) / 2 + 0.0)
    # a limit cycle on any plant, any reference
    cases[0]["ramp"] = fig(1.0, stable=False)
    assert T.objective(spec, cases, norm) > T.UNSTABLE
