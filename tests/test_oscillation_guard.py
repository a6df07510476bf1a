"""The loop's oscillation guard (pz_osc_step, the C code the loop runs), over simulated closed
loops: it never trips on the paper's references at the default gains, with 2 or 20 nm of
sensor noise, at 1 and 10 kHz and over the APT link's delay; it trips on a destabilised loop
within a stated time; its rail-to-rail test counts swings."""

import numpy as np
import pytest

from piezod import core
from piezod.gains import default_gains
from piezod.loop_config import LoopConfig
from piezod.offline.robustness import guard_trip
from piezod.offline.simulate import simulate
from piezod.params import PlantOptions

LINK = PlantOptions(sensor_delay=1.47, actuator_delay=0.68)    # ticks at 558 Hz (bench apt)
OLD_LINK = PlantOptions(sensor_delay=1.8, actuator_delay=0.4)   # at 390 Hz, before issue 17
CASES = [(1000.0, PlantOptions(), False), (10000.0, PlantOptions(), False), (558.0, LINK, True)]


@pytest.mark.parametrize("reference", ["sine", "ramp", "ramp-hold"])
@pytest.mark.parametrize("rate,opts,link", CASES, ids=["1kHz", "10kHz", "558Hz-link"])
@pytest.mark.parametrize("noise", [2e-9, 20e-9])
def test_never_on_the_paper_references_at_the_default_gains(reference, rate, opts, link, noise):
    r = simulate(controller=default_gains("smcpe-pid", link=link), reference=reference,
                 rate=rate, noise=noise, options=opts)
    assert guard_trip(r) is None


@pytest.mark.parametrize("rate,opts,link,within", [(1000.0, PlantOptions(), False, 1.0),
                                                    (558.0, LINK, True, 4.0)],
                         ids=["1kHz", "558Hz-link"])
def test_a_loop_destabilised_by_gains_x5_trips_it(rate, opts, link, within):
    cp = default_gains("smcpe-pid", link=link)
    cp = cp.with_(lambda1=5 * cp.lambda1, lambda2=5 * cp.lambda2, eta=5 * cp.eta)
    r = simulate(controller=cp, reference="sine", rate=rate, noise=2e-9, options=opts)
    t = guard_trip(r)
    print(f"gains x 5 at {rate:g} Hz: the guard trips at {t} s")   # pytest -s: 0.57, 0.85
    assert t is not None and t < within, t


def test_the_delayed_loop_without_its_predictor_trips_it_within_a_second():
    r = simulate(reference="sine", rate=390.0, noise=2e-9, options=OLD_LINK, predictor=False)
    t = guard_trip(r)
    print(f"the delayed loop without its predictor: the guard trips at {t} s")   # 0.55
    assert t is not None and t < 1.0, t


def test_rail_to_rail_swings_are_counted_and_a_slow_excursion_is_not():
    lc = LoopConfig()
    rate = 1000.0
    # a square wave between the rails at 5 Hz: a swing every 0.1 s; the 4th trips
    t = np.arange(0, 2.0, 1 / rate)
    u = np.where((t * 10).astype(int) % 2 == 0, 149.0, 1.0)
    zero = np.zeros_like(u)
    i = core.oscillation_trip(u, zero, zero, rate, 0.0, 0.0, lc.osc_time, lc.osc_swings, 0.0, 150.0)
    assert i is not None and i / rate == pytest.approx(0.4, abs=2e-3)
    # the same swings, a second apart: never
    t2 = np.arange(0, 6.0, 1 / rate)
    u_slow = np.where(t2.astype(int) % 2 == 0, 149.0, 1.0)
    z2 = np.zeros_like(u_slow)
    assert core.oscillation_trip(u_slow, z2, z2, rate, 0.0, 0.0, lc.osc_time, lc.osc_swings,
                                 0.0, 150.0) is None
    # with an error limit, only swings while the error is large count: a scan that tracks
    # (10 nm) is no fault, one 0.5 um off is
    small, large = np.full_like(u, 10e-9), np.full_like(u, 0.5e-6)
    assert core.oscillation_trip(u, small, zero, rate, 0.0, lc.osc_e_rms, lc.osc_time,
                                 lc.osc_swings, 0.0, 150.0) is None
    i = core.oscillation_trip(u, large, zero, rate, 0.0, lc.osc_e_rms, lc.osc_time,
                              lc.osc_swings, 0.0, 150.0)
    assert i is not None and i / rate == pytest.approx(0.4, abs=2e-3)
    # limits 0: off
    assert core.oscillation_trip(u, zero, zero, rate, 0.0, 0.0, lc.osc_time, 0, 0.0, 150.0) is None
