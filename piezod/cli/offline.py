"""Commands without a daemon (except `excite`'s default): simulate, experiments, excite,
identify, plot."""

from __future__ import annotations

import argparse
import json
import sys

from piezod.cli._common import (CliError, add_commands, client, client_opts, delay,
                                gains_file, nonneg, positive, say, ticks_at)
from piezod.params import CONTROLLER_KINDS, MAX_DELAY_TICKS

__all__ = ["register"]

_TRACE_UNITS = {"t": "s", "x": "m", "x_true": "m", "x_d": "m", "e": "m", "s": "m/s", "u": "V",
                "h": "m", "p_est": "N", "rate": "Hz"}


def _cmd_simulate(a: argparse.Namespace) -> int:
    from piezod.gains import default_gains
    from piezod.offline.simulate import simulate
    from piezod.params import PlantOptions, load_preset

    preset = load_preset(a.plant)
    cp = preset.gains.get(a.controller) or default_gains(a.controller)
    if a.gains:
        # a [controller] table (piezod tune --out's): its kind, if it names one, wins
        cp = gains_file(a.gains, cp)
    if a.no_hysteresis:
        cp = cp.with_(hysteresis_compensation=False)
    if a.switching:
        cp = cp.with_(switching=a.switching)
    if a.eta is not None:
        cp = cp.with_(eta=a.eta)
    if a.reach is not None:
        cp = cp.with_(reach=a.reach)
    if a.hysteresis_mode:
        cp = cp.with_(hysteresis_mode=a.hysteresis_mode)
    if a.accel_filter is not None:
        cp = cp.with_(accel_filter_hz=a.accel_filter)
    opts = PlantOptions(noise_rms=a.noise, delay_ticks=a.delay, dac_lsb=a.dac_lsb,
                        sensor_lsb=a.sensor_lsb,
                        actuator_delay=ticks_at(a.actuator_delay, a.rate, "--actuator-delay"),
                        sensor_delay=ticks_at(a.sensor_delay, a.rate, "--sensor-delay"))
    r = simulate(preset, cp, a.reference, a.rate, seed=a.seed, options=opts,
                 predictor=not a.no_predictor)
    m = r.metrics
    if a.out:
        import numpy as np

        tr = r.trace
        np.savez_compressed(a.out, t=tr.t, x=tr.x, x_true=tr.x_true, x_d=tr.x_d, e=tr.e, s=tr.s,
                            u=tr.u, h=tr.h, p_est=tr.p_est, rate=tr.rate,
                            units=json.dumps(_TRACE_UNITS))
    if a.plot:
        from piezod.offline.plots import plot_run

        tr = r.trace
        plot_run(tr.t, tr.x, tr.x_d, tr.u, a.plot,
                 title=f"{a.reference}: {cp.kind} on {preset.name} at {a.rate:g} Hz")
    if a.json:
        print(json.dumps({**m, "plant": preset.name, "controller": cp.kind,
                          "reference": a.reference, "rate": a.rate, "noise": a.noise,
                          "seed": a.seed, "sensor_delay_ticks": opts.sensor_delay,
                          "actuator_delay_ticks": opts.total_actuator_delay,
                          "predictor": r.controller.predictor}))
    else:
        print(f"{a.reference} | {cp.kind} | {preset.name} | {a.rate:g} Hz | "
              f"noise {a.noise:g} m RMS | seed {a.seed}")
        if opts.sensor_delay or opts.total_actuator_delay:
            print(f"  delays         sensor {opts.sensor_delay:g}, actuator "
                  f"{opts.total_actuator_delay:g} ticks; predictor "
                  f"{'on' if r.controller.predictor else 'off'}")
        print(f"  IAE            {m['iae']:.4e} m s")
        print(f"  RMS error      {m['rms'] * 1e6:.4f} um")
        print(f"  max |e|        {m['max_abs'] * 1e6:.4f} um  (after {m['settle']:g} s)")
        print(f"  peak-to-peak   {m['p2p'] * 1e6:.4f} um")
        print(f"  du RMS         {m['du_rms']:.4f} V per tick (chattering)")
        print(f"  voltage range  {m['u_min']:.2f} .. {m['u_max']:.2f} V")
        print(f"  true IAE       {m['true_iae']:.4e} m s  (the stage against the reference at "
              f"the same instant)")
        print(f"  true max |e|   {m['true_max_abs'] * 1e6:.4f} um")
        for r_ in m.get("returns", ()):
            rec = ("never below 20 nm for good in 0.5 s" if r_["recover"] is None else
                   f"below 20 nm for good after {r_['recover'] * 1e3:.0f} ms")
            print(f"  back in reach  at {r_['t']:.3f} s ({r_['side']}): peak |e| "
                  f"{r_['peak'] * 1e9:.0f} nm, {rec}")
        for st in m.get("steps", ()):
            def ms(v: float | None, what: str) -> str:
                return f"never {what}" if v is None else f"{what} in {v * 1e3:.1f} ms"
            t90 = ("never at 90 %" if st["t90"] is None else f"t90 {st['t90'] * 1e3:.1f} ms")
            print(f"  step {st['height'] * 1e6:+.2f} um  {t90}, overshoot "
                  f"{st['overshoot'] * 100:.1f} %, {ms(st['settle'], 'settled to 2 %')}")
    return 0


def _cmd_experiments(a: argparse.Namespace) -> int:
    from piezod.offline.experiments import format_table, run_experiments

    from piezod.params import PlantOptions

    opts = PlantOptions(delay_ticks=a.delay, actuator_delay=ticks_at(a.actuator_delay, a.rate, "--actuator-delay"),
                        sensor_delay=ticks_at(a.sensor_delay, a.rate, "--sensor-delay"))
    opts.validate()
    rows = run_experiments(plant=a.plant, rate=a.rate, noise=a.noise, seed=a.seed,
                           plot_dir=a.plot_dir, options=opts, predictor=not a.no_predictor)
    if a.json:
        print(json.dumps(rows))
    else:
        print(f"Section 3 on {a.plant} at {a.rate:g} Hz, {a.noise:g} m RMS sensor noise")
        if opts.sensor_delay or opts.total_actuator_delay:
            print(f"delays: sensor {opts.sensor_delay:g}, actuator {opts.total_actuator_delay:g} "
                  f"ticks; predictor {'off' if a.no_predictor else 'on'}")
        print(format_table(rows))
    return 0


def _cmd_robustness(a: argparse.Namespace) -> int:
    from piezod.gains import default_gains
    from piezod.offline.robustness import format_robustness, robustness
    from piezod.params import load_preset

    preset = load_preset(a.plant)
    if a.gains in ("default", "link"):
        cp = (preset.gains.get(a.controller) if a.gains == "default" else None) or \
            default_gains(a.controller, link=a.gains == "link")
    else:
        cp = gains_file(a.gains, preset.gains.get(a.controller) or default_gains(a.controller))
    if a.no_predictor:
        cp = cp.with_(predictor=False)
    r = robustness(preset, cp, a.rate, ticks_at(a.sensor_delay, a.rate, "--sensor-delay"),
                   ticks_at(a.actuator_delay, a.rate, "--actuator-delay"), noise=a.noise)
    print(json.dumps(r) if a.json else format_robustness(r))
    return 0


def _cmd_excite(a: argparse.Namespace) -> int:
    from piezod.offline.identify import excite_offline, save_record

    if a.offline:
        rec = excite_offline(a.plant, a.signal, a.rate, a.noise, a.seed)
    else:
        from piezod.offline.excite import excite_daemon

        with client(a) as c:
            rec = excite_daemon(c, a.signal, progress=say)
    path = save_record(rec, a.out)
    print(f"{a.signal}: {len(rec.t)} samples at {rec.rate:g} Hz "
          f"({'simulated ' + rec.meta['plant'] if a.offline else 'through the daemon'}) -> {path}")
    return 0


def _cmd_identify(a: argparse.Namespace) -> int:
    from pathlib import Path

    from piezod.offline.identify import IdentifyError, identify, load_record, model_toml

    try:
        recs = [load_record(p) for p in a.files]
        ver = [load_record(p) for p in a.verify or []]
        fit = identify(recs, ver, k=a.k, starts=a.starts, passive=not a.non_passive,
                       progress=None if a.json else say)
    except IdentifyError as exc:
        raise CliError(str(exc)) from None
    Path(a.out).write_text(model_toml(fit.model, fit))
    try:
        fit.model.validate()
    except Exception as exc:      # still written: the user decides, but is told
        print(f"piezod: warning: the identified model fails a check: {exc}", file=sys.stderr)
    plots = []
    if a.plot:
        from piezod.offline.plots import plot_identification

        plots = [str(p) for p in plot_identification(fit, recs, ver, a.plot)]
    s = fit.summary()
    if a.json:
        print(json.dumps({**s, "out": a.out, "plots": plots}))
        return 0
    print(f"identified from {len(recs)} record(s) in {s['seconds']:.1f} s -> {a.out}")
    for name, p in fit.parameters.items():
        print(f"  {name:6s} {p['value']: .6g} {p['unit']:6s} +- {p['ci95']:.2g} (95 %)")
    for kind in ("fit", "verify"):
        for name, q in s[kind]["records"].items():
            print(f"  {kind:6s} {name:14s} NRMSE {q['nrmse_pct']:.4f} %  "
                  f"max |e| {q['max_abs_m'] * 1e9:.1f} nm")
    for n in s["notes"]:
        print(f"  note: {n}")
    for p in plots:
        print(f"  plot: {p}")
    return 0


def _read_run(path: str):
    """(t s, x m, x_d m, u V) of any record (piezod.records.load): the daemon's HDF5
    recording, a `piezod record`, `simulate --out` or `excite` file; an open-loop record
    (excite) has no x_d, and x stands for it."""
    from piezod.records import BadRecord, load

    try:
        rec = load(path)
        if not len(rec):
            raise CliError(f"{path}: the record is empty")
        if "x_d" in rec.fields:
            return tuple(rec.need("t", "x", "x_d", "u"))
        t, x, u = rec.need("t", "x", "u")
    except BadRecord as exc:
        raise CliError(str(exc)) from None
    return t, x, x, u


def _cmd_plot(a: argparse.Namespace) -> int:
    """The figure set of a recorded or simulated run: the daemon's HDF5 recordings,
    `piezod record`, `simulate --out` or `excite` files."""
    t, x, xd, u = _read_run(a.file)
    from piezod.offline.plots import plot_run

    out = plot_run(t, x, xd, u, a.out, title=a.title or str(a.file))
    print(f"{a.file}: {len(t)} samples -> {out}")
    return 0


def _add_simulate(sub) -> None:
    from piezod import references
    from piezod.params import PRESETS

    s = sub.add_parser("simulate", help="closed-loop run on the simulated plant")
    s.add_argument("--plant", default="pk4fyc2",
                   help=f"preset ({', '.join(PRESETS)}) or a model TOML file")
    s.add_argument("--controller", default="smcpe-pid", choices=CONTROLLER_KINDS)
    s.add_argument("--gains", metavar="FILE.toml",
                   help="the gains of a [controller] table (piezod tune --out's, or a daemon "
                        "config's): keys it leaves out keep the controller's defaults; its "
                        "kind, if it names one, is the controller run; the flags below apply "
                        "on top")
    s.add_argument("--reference", default="sine", choices=references.NAMES,
                   help="the paper's references, or step-1um / step-10um (ideal steps up and "
                        "back: t90, overshoot, settling) and sine-overrange (-10..160 V: the "
                        "recovery after each return into reach); default sine")
    s.add_argument("--rate", type=positive(float, "--rate"), default=10000.0, help="loop rate, Hz")
    s.add_argument("--noise", type=nonneg("metres", "m"), default=0.0, help="sensor noise, m RMS")
    s.add_argument("--seed", type=int, default=0)
    _delay_args(s)
    s.add_argument("--dac-lsb", type=nonneg("volts", "V"), default=0.0, help="DAC quantum, V")
    s.add_argument("--sensor-lsb", type=nonneg("metres", "m"), default=0.0,
                   help="sensor quantum, m")
    s.add_argument("--switching", choices=["sat", "sgn"])
    s.add_argument("--eta", type=float, help="switching gain, V")
    s.add_argument("--reach", type=nonneg("a rate", "1/s"),
                   help="reaching rate beyond the boundary layer, 1/s, at most 2 pi filter_hz "
                        "(default: the kind's, 150 for smcpe-pid; 0: the paper's law)")
    s.add_argument("--no-hysteresis", action="store_true", help="leave h out of the law (3.1)")
    s.add_argument("--hysteresis-mode", choices=["law", "reference"],
                   help="how the law takes the model's h (default reference; law: the "
                        "paper's form; docs/controller.md)")
    s.add_argument("--accel-filter", type=nonneg("Hz", "Hz"), metavar="HZ",
                   help="accel_filter_hz: the law's x'' from a second filter (0: filter_hz's)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--plot", metavar="FILE.png")
    s.add_argument("--out", metavar="FILE.npz")
    s.set_defaults(func=_cmd_simulate)


def _delay_args(s) -> None:
    """The plant's delays, which the controller is told (as the daemon measures them)."""
    s.add_argument("--delay", type=int, default=0,
                   help=f"transport delay of the command, whole ticks (0-{MAX_DELAY_TICKS})")
    s.add_argument("--actuator-delay", type=delay("--actuator-delay"), default=(0.0, "ticks"),
                   metavar="D", help="more actuator delay: ticks (fractions allowed, e.g. 0.4) "
                                     "or a time ('1 ms'); added to --delay")
    s.add_argument("--sensor-delay", type=delay("--sensor-delay"), default=(0.0, "ticks"),
                   metavar="D", help="age of each sample: ticks (e.g. 1.8) or a time ('4.6 ms')")
    s.add_argument("--no-predictor", action="store_true",
                   help="the controller is told the delays but does not predict over them "
                        "(by default it predicts the position at the actuation instant)")


def _add_robustness(sub) -> None:
    r = sub.add_parser("robustness", help="a delayed loop's gains on perturbed plants, and "
                                          "their delay and gain margins (simulated)")
    r.add_argument("--plant", default="pk4fyc2")
    r.add_argument("--controller", default="smcpe-pid", choices=CONTROLLER_KINDS)
    r.add_argument("--gains", default="link", metavar="default|link|FILE.toml",
                   help="the default gains, those the daemon takes on apt (link, the default), "
                        "or a [controller] table (piezod tune --out's)")
    r.add_argument("--rate", type=positive(float, "--rate"), default=558.0,
                   help="loop rate, Hz (default: apt's default at a 1 ms latency timer)")
    r.add_argument("--sensor-delay", type=delay("--sensor-delay"), default=(2.63e-3, "s"),
                   metavar="D", help="age of each sample: ticks or a time (default 2.63 ms, "
                                     "1.47 ticks at 558 Hz, measured on the emulator: "
                                     "piezod bench apt)")
    r.add_argument("--actuator-delay", type=delay("--actuator-delay"), default=(1.22e-3, "s"),
                   metavar="D", help="ticks or a time (default 1.22 ms, 0.68 ticks at 558 Hz, "
                                     "as measured)")
    r.add_argument("--noise", type=nonneg("metres", "m"), default=2e-9, help="sensor noise, m RMS")
    r.add_argument("--no-predictor", action="store_true")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=_cmd_robustness)


def _add_experiments(sub) -> None:
    e = sub.add_parser("experiments", help="rerun the paper's Section 3")
    e.add_argument("--plant", default="pk4fyc2")
    e.add_argument("--rate", type=positive(float, "--rate"), default=10000.0)
    e.add_argument("--noise", type=nonneg("metres", "m"), default=2e-9)
    e.add_argument("--seed", type=int, default=0)
    _delay_args(e)
    e.add_argument("--json", action="store_true")
    e.add_argument("--plot-dir", metavar="DIR")
    e.set_defaults(func=_cmd_experiments)


def _add_excite(sub) -> None:
    from piezod.references import ID_SIGNALS

    ex = sub.add_parser("excite", help="record an identification signal (open loop)")
    client_opts(ex)
    ex.add_argument("--signal", required=True,
                    choices=list(ID_SIGNALS))
    ex.add_argument("--out", required=True, metavar="FILE.npz")
    ex.add_argument("--offline", action="store_true", help="the C simulator, no daemon")
    ex.add_argument("--plant", default="pk4fyc2", help="offline: preset or model file")
    ex.add_argument("--noise", type=nonneg("metres", "m"), default=2e-9, help="offline: m RMS")
    ex.add_argument("--seed", type=int, default=0)
    ex.add_argument("--rate", type=positive(float, "--rate"), default=1000.0, help="offline: Hz")
    ex.set_defaults(func=_cmd_excite)


def _add_identify(sub) -> None:
    idf = sub.add_parser("identify", help="fit the model to recorded runs")
    idf.add_argument("files", nargs="+", metavar="FILE")
    idf.add_argument("--verify", nargs="+", metavar="FILE")
    idf.add_argument("--out", required=True, metavar="MODEL.toml")
    idf.add_argument("--plot", metavar="DIR")
    idf.add_argument("--json", action="store_true")
    idf.add_argument("--k", type=positive(float, "--k"),
                     help="stiffness to hold k at, N/m (not identifiable; default the paper's)")
    idf.add_argument("--starts", type=positive(int, "--starts"), default=3)
    idf.add_argument("--non-passive", action="store_true",
                     help="allow beta < |gamma| (the paper's Table 1 reads so)")
    idf.set_defaults(func=_cmd_identify)


def _add_plot(sub) -> None:
    pl = sub.add_parser("plot", help="the figure set of a recorded or simulated run")
    pl.add_argument("file")
    pl.add_argument("--out", required=True, metavar="PNG")
    pl.add_argument("--title")
    pl.set_defaults(func=_cmd_plot)


COMMANDS = {"simulate": _add_simulate, "experiments": _add_experiments,
            "robustness": _add_robustness, "excite": _add_excite,
            "identify": _add_identify, "plot": _add_plot}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all, in this order) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
