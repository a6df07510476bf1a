"""`piezod tune`: gains from a model, over a sample of perturbed plants (issue 21)."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from piezod.cli._common import (CliError, add_commands, client, client_opts, delay,
                                gains_file, nonneg, positive, say, ticks_at)

__all__ = ["register"]


def _bound(text: str) -> tuple[str, tuple[float, float]]:
    name, sep, rng = text.partition("=")
    lo, sep2, hi = rng.partition(":")
    try:
        if not (sep and sep2):
            raise ValueError
        return name.strip(), (float(lo), float(hi))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--bound takes NAME=LOW:HIGH in the gain's unit "
                                         f"(e.g. lambda1=100:2000), got {text!r}") from None


def _factors(text: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in text.split(","))
        if not out or not all(math.isfinite(v) and v > 0 for v in out):
            raise ValueError
        return out
    except ValueError:
        raise argparse.ArgumentTypeError(f"--layer-starts takes positive factors separated by "
                                         f"commas (e.g. 1,10,100), got {text!r}") from None


def _from_daemon(a: argparse.Namespace) -> dict[str, Any]:
    """The rate (Hz), delays (s) and sensor noise (m RMS) of the running daemon: hello's
    rate_hz; the delays the link measures where status has them (apt: `backend.sample_age`'s
    p50_ms and `backend.actuator_delay`'s ms, the medians over the last second), else the
    controller's (get_controller: the configured or simulated delays); the noise from a second
    of its record while holding (the RMS of the measured position's tick-to-tick difference
    over sqrt 2: white sensor noise)."""
    import numpy as np

    with client(a) as c:
        hello, st, cp = c.hello(), c.status(), c.call("get_controller")
        noise = None
        if st.get("trajectory") is None and st.get("state") == "running":
            snap = c.call("snapshot", {"seconds": 1.0})
            data = np.frombuffer(snap["data"], dtype=snap["dtype"]).reshape(snap["shape"])
            f = snap["fields"]
            x = data[data[:, f.index("traj")] <= 0, f.index("x")] if "traj" in f else \
                data[:, f.index("x")]
            if len(x) > 10:
                noise = float(np.std(np.diff(x)) / math.sqrt(2))
    be = st.get("backend") or {}
    age, act = be.get("sample_age"), be.get("actuator_delay")
    measured = {"sample_age": age if isinstance(age, dict) else None,
                "actuator_delay": act if isinstance(act, dict) else None}
    delay, delays_from = {}, {}
    for k, key, field in (("sensor", "sample_age", "p50_ms"), ("actuator", "actuator_delay", "ms")):
        m = measured[key]
        delay[k], delays_from[k] = ((m[field] * 1e-3, "status") if m is not None
                                    else (cp.get(f"{k}_delay") or 0.0, "get_controller"))
    return {"rate": float(hello["rate_hz"]), "sensor_delay_s": float(delay["sensor"]),
            "actuator_delay_s": float(delay["actuator"]), "noise": noise,
            "plant": hello.get("plant"), "kind": cp.get("kind"), "state": st.get("state"),
            "gains": cp, "backend": be.get("name"), "measured": measured,
            "delays_from": delays_from}


def _spec(a: argparse.Namespace):
    from piezod.offline.tune import TuneSpec, Uncertainty
    from piezod.params import ParamError, load_preset

    try:
        preset = load_preset(a.plant or "pk4fyc2")
    except (ParamError, OSError) as exc:
        raise CliError(f"--plant {exc}") from None
    rate = a.rate
    if rate is None:
        rate = 1000.0
    return TuneSpec(preset=preset, rate=rate,
                    sensor_delay=ticks_at(a.sensor_delay, rate, "--sensor-delay"),
                    actuator_delay=ticks_at(a.actuator_delay, rate, "--actuator-delay"),
                    noise=a.noise, uncertainty=Uncertainty(a.uncertainty, a.delay_uncertainty,
                                                           a.gain_uncertainty),
                    kind=a.kind, samples=a.samples, seed=a.seed, quantile=a.quantile,
                    chatter_weight=a.chatter_weight, saturation_weight=a.saturation_weight,
                    bounds=dict(a.bound or []), method=a.method, maxiter=a.maxiter,
                    starts=a.starts, references=tuple(a.references),
                    popsize=a.popsize, **({"layer_starts": a.layer_starts}
                                          if a.layer_starts else {}))


def _row(figs: list[dict], ref: str, key: str = "true_iae") -> str:
    return f"{max(f[ref][key] for f in figs):10.3e}"


def _print(r: dict[str, Any]) -> None:
    from piezod.offline.tune import TUNED_KEYS

    s = r["spec"]
    print(f"tune {s['kind']} on {s['plant']} at {s['rate']:g} Hz, delays sensor "
          f"{s['sensor_delay']:.3g} + actuator {s['actuator_delay']:.3g} ticks, noise "
          f"{s['noise']:g} m RMS; sample: the nominal plant + {s['samples']} within +-"
          f"{s['uncertainty'] * 100:g} % (m, b, k, hysteresis) and +-{s['delay_uncertainty']:g} "
          f"ticks of unmodelled sensor delay (seed {s['seed']})")
    q = "worst case" if s["quantile"] >= 1 else f"{s['quantile']:g} quantile"
    print(f"objective: W = each reference's {q} over the sample; J = mean over "
          f"{', '.join(s['references'])} of W(true IAE) / the defaults' nominal IAE, + the "
          f"sum over them of {s['chatter_weight']:g} x W(du RMS)'s excess over the defaults' "
          f"and {s['saturation_weight']:g} x W(share of ticks at a rail), + 1000 if any run "
          f"limit-cycles; {s['method']}, {r['evaluations']} gain sets in "
          f"{r['seconds']:.1f} s")
    d, t = r["default"], r["tuned"]
    if r.get("daemon"):
        print("  (default: the gains the daemon runs now)")
    units = {**TUNED_KEYS, "reach": "1/s"}
    print(f"  {'gain':10s} {'default':>11s} {'tuned':>11s}")
    for k, u in units.items():
        print(f"  {k:10s} {d['gains'][k]:11.4g} {t['gains'][k]:11.4g}  {u}")
    print(f"  {'J':10s} {d['J']:11.4g} {t['J']:11.4g}")
    print("  true IAE (m s), nominal plant / worst over the sample: default, then tuned")
    for ref in s["references"]:
        print(f"  {ref:10s} {d['figures'][0][ref]['true_iae']:10.3e} / {_row(d['figures'], ref)}"
              f"   {t['figures'][0][ref]['true_iae']:10.3e} / {_row(t['figures'], ref)}")
    print("  du RMS (V per tick), nominal / worst (a step's from 0.2 s after its last edge):")
    for ref in s["references"]:
        print(f"  {ref:10s} {d['figures'][0][ref]['du_rms']:10.3f} / "
              f"{max(f[ref]['du_rms'] for f in d['figures']):10.3f}   "
              f"{t['figures'][0][ref]['du_rms']:10.3f} / "
              f"{max(f[ref]['du_rms'] for f in t['figures']):10.3f}")
    g = r.get("given")
    if g:
        print(f"  given ({g['file']}): " + ", ".join(f"{k} {v:.4g}" for k, v in g["gains"].items())
              + f"; J {g['J']:.4g}")
        for ref in s["references"]:
            print(f"  {ref:10s} {g['figures'][0][ref]['true_iae']:10.3e} / {_row(g['figures'], ref)}")
    for w in _sets(r):
        bad = sum(not all(f[x]["stable"] for x in f) for f in r[w]["figures"])
        print(f"  {w}: {bad} of {len(r[w]['figures'])} sample plants limit-cycle")
    for w in _sets(r):
        m = r.get("margins", {}).get(w)
        if m:
            dm, gm = m["delay_margin"], m["gain_margin"]
            print(f"  margins {w:8s} delay " + ("none (unstable)" if not m["rows"][0]["stable"]
                  else (f"+{dm:g} ticks ({dm / s['rate'] * 1e3:.2f} ms)" if dm is not None else
                        f"> +{m['delay_grid_max']:g} ticks")) + ", gain " +
                  ("-" if not m["rows"][0]["stable"] else
                   (f"x {gm:g}" if gm is not None else f"> x {m['gain_grid_max']:g}")))
    v = r.get("verify")
    if v:
        print(f"verify: {len(v['cases'])} new plants (seed {v['seed']}), worst true IAE (m s):")
        for ref in s["references"]:
            print(f"  {ref:10s} " + "   ".join(f"{w} {_row(v[w], ref)}" for w in _sets(r)))
        for w in _sets(r):
            bad = [i for i, f in enumerate(v[w]) if not all(f[x]["stable"] for x in f)]
            print(f"  {w}: {len(bad)} of {len(v[w])} limit-cycle" +
                  (f" (plants {bad})" if bad else ""))


def _plot(r: dict[str, Any], spec, path: str) -> None:
    import numpy as np

    from piezod import core, references
    from piezod.offline.plots import _plt
    from piezod.params import PlantOptions

    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    ref = "sine" if "sine" in spec.references else spec.references[0]
    for w, mk in (("default", "o"), ("tuned", "s")):
        ax[0].plot([f[ref]["true_iae"] for f in r[w]["figures"]], mk, label=f"{w}, sample")
        if r.get("verify"):
            n = len(r[w]["figures"])
            ax[0].plot(np.arange(n, n + len(r["verify"][w])),
                       [f[ref]["true_iae"] for f in r["verify"][w]], mk, mfc="none",
                       label=f"{w}, verify")
    ax[0].set(yscale="log", xlabel="plant (0: nominal)", ylabel=f"true {ref} IAE (m s)",
              title=f"{ref} on each plant")
    ax[0].legend()
    t, xd, xd1, xd2 = references.make("sine").sample(spec.rate)
    opts = PlantOptions(noise_rms=spec.noise, sensor_delay=spec.sensor_delay,
                        actuator_delay=spec.actuator_delay)
    for w in ("default", "tuned"):
        if "sine" not in spec.references:
            break
        tr = core.run_one(core.Run(spec.preset.plant, spec.preset.model, r[f"{w}_params"],
                                   spec.rate, xd, xd1, xd2, opts))
        ax[1].plot(t, (tr.x_true - tr.x_d) * 1e9, lw=0.7, label=w)
    ax[1].set(xlabel="time (s)", ylabel="true error (nm)", title="nominal plant, the sine")
    ax[1].legend()
    for x in ax:
        x.grid(alpha=0.3)
    fig.suptitle(f"piezod tune: {spec.preset.name} at {spec.rate:g} Hz")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cmd_tune(a: argparse.Namespace) -> int:
    from piezod.offline import tune as T

    if a.apply and not a.daemon:
        raise CliError("--apply sends the gains to a daemon: give --daemon too")
    src = None
    if a.daemon:
        src = _from_daemon(a)
        if a.rate is None:
            a.rate = src["rate"]
        said = {"status": "measured by the link", "get_controller": "the controller's"}
        how = {}
        for k in ("sensor", "actuator"):
            if getattr(a, f"{k}_delay") == (0.0, "ticks"):
                setattr(a, f"{k}_delay", (src[f"{k}_delay_s"], "s"))
                how[k] = said[src["delays_from"][k]]
            else:
                how[k] = "given"
        if a.plant is None:
            from piezod.params import PRESETS

            if src["plant"] not in PRESETS:
                raise CliError(f"the daemon runs the model {src['plant']!r}, not a preset: "
                               f"give its file with --plant")
            a.plant = src["plant"]
        if a.noise is None and src["noise"] is not None:
            a.noise = src["noise"]
        if not a.json:
            ms = {k: ticks_at(getattr(a, f"{k}_delay"), a.rate, f"--{k}-delay") / a.rate * 1e3
                  for k in ("sensor", "actuator")}
            say(f"from the daemon: {a.rate:g} Hz, delays sensor {ms['sensor']:.3g} ms "
                f"({how['sensor']}) + actuator {ms['actuator']:.3g} ms ({how['actuator']}), "
                f"noise "
                + (f"{src['noise']:.3g} m RMS (measured at hold)" if src["noise"] is not None
                   else "not measured (not holding): --noise's"))
    if a.noise is None:
        a.noise = 2e-9
    spec = _spec(a)
    if src is not None and src["kind"] == spec.kind:
        # beside the gains the daemon runs now (on apt the link gains), not piezod's defaults
        import dataclasses

        from piezod.params import ControllerParams

        names = {f.name for f in dataclasses.fields(ControllerParams)}
        spec.base = ControllerParams(**{k: v for k, v in src["gains"].items() if k in names})
    given = None
    if a.gains:
        # read and checked before the search (at the rate it will run at), not after it
        from piezod.params import ParamError

        given = gains_file(a.gains, T.base_gains(spec))
        try:
            given.check_rate(spec.rate)
        except ParamError as exc:
            raise CliError(f"--gains {a.gains}: {exc}") from None
    r = T.tune(spec, progress=None if a.json else say)
    r["daemon"] = src
    if given is not None:
        r["given_params"] = given
        cases = T.sample_plants(spec, spec.samples, spec.seed)
        figs = T.evaluate(spec, [given], cases)[0]
        r["given"] = {"gains": T._gains_row(given), "figures": figs, "file": a.gains,
                      "J": T.objective(spec, figs, r["default"]["figures"][0])}
    if not a.no_margins:
        r["margins"] = {w: T.margins(spec, r[f"{w}_params"]) for w in _sets(r)}
    if a.verify:
        seed = spec.seed + 1_000_003
        cases, ev = T.verify(spec, [r[f"{w}_params"] for w in _sets(r)], a.verify, seed)
        r["verify"] = {"seed": seed, "cases": cases, **dict(zip(_sets(r), ev))}
    if a.out:
        from pathlib import Path

        s = r["spec"]
        note = (f"piezod tune: {s['kind']} on {s['plant']} at {s['rate']:g} Hz, delays "
                f"{s['sensor_delay']:.3g} + {s['actuator_delay']:.3g} ticks, noise "
                f"{s['noise']:g} m RMS, +-{s['uncertainty'] * 100:g} %, J {r['tuned']['J']:.4g} "
                f"(defaults {r['default']['J']:.4g})")
        Path(a.out).write_text(T.gains_toml(r["tuned_params"], note))
    if a.plot:
        _plot(r, spec, a.plot)
    applied = None
    if a.apply:
        applied = _apply(a, r["tuned_params"])
    if a.json:
        out = {k: v for k, v in r.items() if not k.endswith("_params")}
        print(json.dumps({**out, "applied": applied}, default=float))
    else:
        _print(r)
        if a.out:
            print(f"gains -> {a.out} ([controller]; `piezod check-config` takes it)")
        if a.plot:
            print(f"plot -> {a.plot}")
        if applied is not None:
            print("applied to the daemon (set_controller): " +
                  ", ".join(f"{k} = {applied[k]:.4g}" for k in T.TUNED_KEYS))
    return 0


def _sets(r: dict[str, Any]) -> tuple[str, ...]:
    return ("default", "tuned", "given") if "given" in r else ("default", "tuned")


def _apply(a: argparse.Namespace, cp) -> dict[str, Any]:
    from piezod.client import DaemonError
    from piezod.offline.tune import TUNED_KEYS

    params = {"kind": cp.kind, **{k: getattr(cp, k) for k in (*TUNED_KEYS, "reach")}}
    with client(a) as c:
        try:
            return c.call("set_controller", params)
        except DaemonError as exc:
            if exc.name == "BUSY":
                raise CliError(f"--apply: the daemon refused the gains (BUSY): {exc.message}; "
                               f"the gains are not applied (run again when no trajectory "
                               f"runs{', or use the file ' + a.out if a.out else ''})") from None
            raise CliError(f"--apply: the daemon refused the gains: {exc}") from None


def _add_tune(sub) -> None:
    from piezod.params import PRESETS

    t = sub.add_parser("tune", help="search the controller's gains over perturbed plants "
                                    "(needs scipy: the 'identify' extra)")
    t.add_argument("--plant", help=f"preset ({', '.join(PRESETS)}) or a model TOML file (piezod "
                                   f"identify's); default pk4fyc2, or with --daemon the "
                                   f"daemon's preset")
    t.add_argument("--rate", type=positive(float, "--rate"), help="loop rate, Hz (default 1000, "
                   "or the daemon's with --daemon)")
    t.add_argument("--sensor-delay", type=delay("--sensor-delay"), default=(0.0, "ticks"),
                   metavar="D", help="age of each sample: ticks or a time ('2.6 ms'); told to "
                                     "the controller")
    t.add_argument("--actuator-delay", type=delay("--actuator-delay"), default=(0.0, "ticks"),
                   metavar="D", help="ticks or a time ('1.26 ms'); told to the controller")
    t.add_argument("--noise", type=nonneg("metres", "m"), help="sensor noise, m RMS (default "
                   "2e-9, or measured at hold with --daemon)")
    t.add_argument("--uncertainty", type=nonneg("a fraction", ""), default=0.2,
                   help="+- fraction on m, b, k and the hysteresis parameters (default 0.2)")
    t.add_argument("--delay-uncertainty", type=nonneg("ticks", "ticks"), default=0.5,
                   help="+- ticks of sensor delay the controller is not told (default 0.5)")
    t.add_argument("--gain-uncertainty", type=nonneg("a fraction", ""), default=0.0,
                   help="+- fraction on the curve, the displacement per volt (default 0)")
    t.add_argument("--kind", default="smcpe-pid", choices=("smcpe", "smcpe-pid"))
    t.add_argument("--samples", type=int, default=7,
                   help="perturbed plants beside the nominal (default 7)")
    t.add_argument("--seed", type=int, default=0, help="of the sample (default 0; --verify's "
                   "plants are drawn with seed + 1000003)")
    t.add_argument("--quantile", type=float, default=1.0,
                   help="of each reference's figures over the sample (default 1: the worst "
                        "case)")
    t.add_argument("--references", nargs="+", default=["ramp", "sine", "step-1um"],
                   metavar="REF", help="the references the objective averages (and the "
                                       "report and --verify show); default ramp sine step-1um")
    t.add_argument("--chatter-weight", type=nonneg("a weight", ""), default=1.0,
                   help="on each reference's worst du RMS beyond the defaults' (default 1)")
    t.add_argument("--saturation-weight", type=nonneg("a weight", ""), default=10.0,
                   help="on each reference's worst share of ticks at a rail (default 10)")
    t.add_argument("--bound", type=_bound, action="append", metavar="NAME=LOW:HIGH",
                   help="a tuned gain's search range in its unit (lambda1 1/s, lambda2 1/s^2, "
                        "eta V, delta m/s, filter_hz Hz); repeatable")
    t.add_argument("--method", choices=("nelder-mead", "de"), default="nelder-mead",
                   help="scipy's Nelder-Mead in rounds from the defaults (default; --starts, "
                        "--layer-starts) or differential evolution from them (each "
                        "generation's runs at once)")
    t.add_argument("--maxiter", type=positive(int, "--maxiter"), default=None,
                   help="de: generations (default 30); nelder-mead: 10 x this many "
                        "evaluations a run (default 10)")
    t.add_argument("--starts", type=positive(int, "--starts"), default=3,
                   help="nelder-mead: rounds; the first a run from each --layer-starts point, "
                        "each next one run from the best so far with a fresh simplex "
                        "(default 3)")
    t.add_argument("--layer-starts", type=_factors, default=None, metavar="F,F,...",
                   help="nelder-mead's first round: a run from the defaults with eta and "
                        "delta both divided by each F (the same eta/delta, a boundary layer F "
                        "times thinner; F < 1 thicker), clipped into the search box; default "
                        "1,10,100")
    t.add_argument("--popsize", type=positive(int, "--popsize"), default=6,
                   help="de only: population per gain (default 6)")
    t.add_argument("--verify", type=positive(int, "--verify"), nargs="?", const=16, default=0,
                   metavar="N",
                   help="then run both gain sets on N new plants (default 16)")
    t.add_argument("--gains", metavar="FILE.toml",
                   help="also report these gains (a [controller] table, e.g. another tune's "
                        "--out) on the same sample, verify set and margins")
    t.add_argument("--no-margins", action="store_true",
                   help="skip the delay and gain margins (robustness.py's)")
    t.add_argument("--out", metavar="FILE.toml", help="write the tuned gains as [controller]")
    t.add_argument("--plot", metavar="FILE.png")
    t.add_argument("--json", action="store_true")
    t.add_argument("--daemon", action="store_true",
                   help="take the rate, delays and noise from the running daemon")
    t.add_argument("--apply", action="store_true",
                   help="with --daemon: send the tuned gains (set_controller; refused while a "
                        "trajectory runs)")
    client_opts(t)
    t.set_defaults(func=_cmd_tune)


COMMANDS = {"tune": _add_tune}


def register(subparsers, *names: str) -> None:
    add_commands(COMMANDS, subparsers, names)
