"""Offline simulation: plant + controller + reference, run entirely in the C core."""

from __future__ import annotations

from dataclasses import dataclass


from piezod import core, references
from piezod.gains import default_gains
from piezod.metrics import metrics, recovery_metrics, step_metrics
from piezod.params import ControllerParams, PlantOptions, Preset, load_preset

__all__ = ["SimResult", "simulate"]


@dataclass
class SimResult:
    trace: core.Trace
    metrics: dict[str, float]
    preset: str
    controller: ControllerParams
    reference: str
    rate: float
    options: PlantOptions


def simulate(plant: str | Preset = "pk4fyc2", controller: str | ControllerParams = "smcpe-pid",
             reference: str | references.Reference = "sine", rate: float = 1000.0,
             noise: float = 0.0, seed: int = 0, options: PlantOptions | None = None,
             settle: float = 0.5, predictor: bool = True, tell_delay: bool = True
             ) -> SimResult:
    """One closed-loop run from rest at the reference's first position.

    rate in Hz, noise the sensor noise in metres RMS (overrides options.noise_rms).  A
    delayed plant (options' delay_ticks, actuator_delay, sensor_delay) tells the controller
    its delays (tell_delay), as the daemon knows them from its measurements, unless the
    controller's own are set; predictor=False runs the law without its predictor."""
    preset = load_preset(plant) if isinstance(plant, str) else plant
    cp = preset.gains.get(controller) if isinstance(controller, str) else controller
    if cp is None:
        cp = default_gains(controller)  # type: ignore[arg-type]
    ref = references.make(reference) if isinstance(reference, str) else reference
    opts = options or PlantOptions()
    if noise:
        opts = PlantOptions(**{**opts.__dict__, "noise_rms": noise})
    opts.validate()
    if tell_delay and cp.sensor_delay == 0.0 and cp.actuator_delay == 0.0:
        cp = cp.with_(sensor_delay=opts.sensor_delay / rate,
                      actuator_delay=opts.total_actuator_delay / rate)
    if not predictor:
        cp = cp.with_(predictor=False)
    t, xd, xd1, xd2 = ref.sample(rate)
    pl = core.Plant(preset.plant, opts, rate, x0=float(xd[0]), seed=seed)
    # the controller starts from what a real loop knows: the voltage being applied
    ctrl = core.Controller(cp, preset.model, rate, x0=float(xd[0]), u0=pl.u0)
    tr = core.run_closed_loop(pl, ctrl, xd, xd1, xd2)
    m = metrics(tr.t, tr.e, tr.u, rate, settle=settle)
    # the truth beside the record: the stage's position against the reference at the same
    # instant (tr.e is the sample against the reference at the sample's instant)
    mt = metrics(tr.t, tr.x_true - tr.x_d, tr.u, rate, settle=settle)
    m.update(true_iae=mt["iae"], true_max_abs=mt["max_abs"], true_rms=mt["rms"])
    rec = recovery_metrics(tr.t, tr.x_true, tr.x_d, tr.u, cp.u_min, cp.u_max)
    if rec is not None:                        # the reference left the stage's reach
        m.update(rec)
    if isinstance(ref, references.Step):      # the stage's true response to each step
        m.update(step_metrics(tr.t, tr.x_true, [(t0, lo * ref.d, hi * ref.d)
                                                for t0, lo, hi in ref.edges()]))
    name = reference if isinstance(reference, str) else type(reference).__name__.lower()
    return SimResult(trace=tr, metrics=m, preset=preset.name, controller=cp, reference=name,
                     rate=rate, options=opts)
