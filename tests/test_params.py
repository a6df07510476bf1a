"""Every rejected-parameter case names the key at fault."""

import textwrap

import pytest

from piezod.params import ControllerParams, ParamError, load_model_file, load_preset

GOOD = textwrap.dedent('''
    [plant]
    m = "0.1343 kg"
    b = "67.899 N s/m"
    k = "262.78 N/m"
    [plant.curve]
    p1 = "1.553e-13 m/V^3"
    p2 = "-8.621e-10 m/V^2"
    p3 = "3.567e-7 m/V"
    p4 = "0.6765 um"
    u_min = "0 V"
    u_max = "150 V"
    [plant.hysteresis]
    n = 1
    alpha = 0.0284
    beta = "0.0207 1/V"
    gamma = "0.0727 1/V"
    d = "2.5667e-7 m/V"
''')


def _write(tmp_path, text):
    p = tmp_path / "model.toml"
    p.write_text(text)
    return p


def test_good_file_loads_in_si(tmp_path):
    pre = load_model_file(_write(tmp_path, GOOD))
    paper = load_preset("paper").plant
    assert pre.plant.curve.p4 == pytest.approx(6.765e-7, rel=1e-12)   # given in um
    assert pre.model is pre.plant
    assert (pre.plant.m, pre.plant.b, pre.plant.k) == (paper.m, paper.b, paper.k)
    assert pre.plant.hysteresis == paper.hysteresis
    assert (pre.plant.curve.p1, pre.plant.curve.u_max) == (paper.curve.p1, paper.curve.u_max)


@pytest.mark.parametrize("old,new,message", [
    ('m = "0.1343 kg"', 'mass = "0.1343 kg"', r"unknown key plant\.mass"),
    ('m = "0.1343 kg"', 'm = 0.1343', r"plant\.m: missing unit"),
    ('m = "0.1343 kg"', 'm = "0.1343 N"', r"plant\.m: unit 'N' is not one of"),
    ('m = "0.1343 kg"', 'm = "-0.1343 kg"', r"plant\.m must be positive"),
    ('m = "0.1343 kg"', 'm = "heavy"', r"plant\.m: 'heavy' is not a number"),
    ('k = "262.78 N/m"', '', r"missing key plant\.k"),
    ('n = 1', 'n = 0.5', r"plant\.hysteresis\.n must be >= 1"),
    ('p2 = "-8.621e-10 m/V^2"', 'p2 = "-3e-9 m/V^2"', r"plant\.curve: not strictly increasing"),
    ('u_max = "150 V"', 'u_max = "0 V"', r"plant\.curve\.u_min must be below"),
    ('alpha = 0.0284', 'alpha = 2.0', r"plant\.hysteresis: the loop is not monotonic"),
    ('gamma = "0.0727 1/V"', 'gamma = "-0.0727 1/V"', r"beta \+ gamma must be positive"),
    ('[plant.curve]', '[plant.curv]', r"unknown key plant\.curv|missing table plant\.curve"),
])
def test_bad_file_is_rejected_naming_the_key(tmp_path, old, new, message):
    assert old in GOOD
    with pytest.raises(ParamError, match=message):
        load_model_file(_write(tmp_path, GOOD.replace(old, new, 1)))


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ParamError, match="not valid TOML"):
        load_model_file(_write(tmp_path, "m = = 3"))
    with pytest.raises(ParamError, match="No such file"):
        load_model_file(tmp_path / "absent.toml")


def test_gains_tables_in_files(tmp_path):
    text = GOOD + '\n[gains.smcpe-pid]\nlambda1 = "450 1/s"\nlambda2 = "-300 1/s^2"\n'
    with pytest.raises(ParamError, match=r"gains\.smcpe-pid\.lambda2 must be positive .*Hurwitz"):
        load_model_file(_write(tmp_path, text))
    text = GOOD + '\n[gains.smcpe-pid]\nlambda1 = 450\n'
    with pytest.raises(ParamError, match=r"gains\.smcpe-pid\.lambda1: missing unit"):
        load_model_file(_write(tmp_path, text))
    text = GOOD + '\n[gains.smcpe-pid]\nlambda_1 = "450 1/s"\n'
    with pytest.raises(ParamError, match=r"did you mean 'lambda1'"):
        load_model_file(_write(tmp_path, text))
    text = GOOD + '\n[gains.smcpe-pid]\ndelta = "30 um/s"\neta = "2 V"\n'
    g = load_model_file(_write(tmp_path, text)).gains["smcpe-pid"]
    assert (g.delta, g.eta, g.lambda1) == (pytest.approx(30e-6), 2.0, 450.0)


@pytest.mark.parametrize("kw,message", [
    (dict(kind="pid"), "kind must be one of"),
    (dict(lambda2=0.0), "Hurwitz"),
    (dict(lambda1=-1.0), "lambda1 must be positive"),
    (dict(delta=0.0), "delta must be positive"),
    (dict(switching="tanh"), "switching must be"),
    (dict(slew=0.0), "slew must be positive"),
    (dict(u_min=150.0), "u_min must be below u_max"),
])
def test_controller_params_rejected(kw, message):
    with pytest.raises(ParamError, match=message):
        ControllerParams(**kw).validate()


def test_filter_must_sit_below_the_loop_rate():
    with pytest.raises(ParamError, match="filter_hz .* below 0.45"):
        ControllerParams(filter_hz=500.0).check_rate(1000.0)
    ControllerParams(filter_hz=50.0).check_rate(1000.0)
