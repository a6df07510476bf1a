"""The `piezod` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Sequence

import numpy as np

from piezod.errors import PiezodError

__all__ = ["main"]


class CliError(PiezodError):
    """A bad argument: printed as `piezod: error: ...`, exit status 2."""


def _positive(kind: type, what: str):
    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
        if not v > 0 or not np.isfinite(v):
            raise argparse.ArgumentTypeError(f"{what} must be positive, got {text!r}")
        return v
    return conv


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres, got {text!r}") from None
    if not (v >= 0 and np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be >= 0 m, got {text!r}")
    return v


def _cmd_simulate(a: argparse.Namespace) -> int:
    from piezod.gains import default_gains
    from piezod.params import PlantOptions, load_preset
    from piezod.offline.simulate import simulate

    preset = load_preset(a.plant)
    cp = preset.gains.get(a.controller) or default_gains(a.controller)
    if a.no_hysteresis:
        cp = cp.with_(hysteresis_compensation=False)
    if a.switching:
        cp = cp.with_(switching=a.switching)
    if a.eta is not None:
        cp = cp.with_(eta=a.eta)
    opts = PlantOptions(noise_rms=a.noise, delay_ticks=a.delay, dac_lsb=a.dac_lsb,
                        sensor_lsb=a.sensor_lsb)
    r = simulate(preset, cp, a.reference, a.rate, seed=a.seed, options=opts)
    m = r.metrics
    if a.out:
        tr = r.trace
        np.savez_compressed(a.out, t=tr.t, x=tr.x, x_true=tr.x_true, x_d=tr.x_d, e=tr.e, s=tr.s,
                            u=tr.u, h=tr.h, p_est=tr.p_est, rate=tr.rate,
                            units=json.dumps({"t": "s", "x": "m", "x_true": "m", "x_d": "m",
                                              "e": "m", "s": "m/s", "u": "V", "h": "m",
                                              "p_est": "N", "rate": "Hz"}))
    if a.plot:
        from piezod.offline.plots import plot_run

        tr = r.trace
        plot_run(tr.t, tr.x, tr.x_d, tr.u, a.plot,
                 title=f"{a.reference}: {a.controller} on {preset.name} at {a.rate:g} Hz")
    if a.json:
        print(json.dumps({**m, "plant": preset.name, "controller": a.controller,
                          "reference": a.reference, "rate": a.rate, "noise": a.noise,
                          "seed": a.seed}))
    else:
        print(f"{a.reference} | {a.controller} | {preset.name} | {a.rate:g} Hz | "
              f"noise {a.noise:g} m RMS | seed {a.seed}")
        print(f"  IAE            {m['iae']:.4e} m s")
        print(f"  RMS error      {m['rms'] * 1e6:.4f} um")
        print(f"  max |e|        {m['max_abs'] * 1e6:.4f} um  (after {m['settle']:g} s)")
        print(f"  peak-to-peak   {m['p2p'] * 1e6:.4f} um")
        print(f"  du RMS         {m['du_rms']:.4f} V per tick (chattering)")
        print(f"  voltage range  {m['u_min']:.2f} .. {m['u_max']:.2f} V")
    return 0


def _cmd_experiments(a: argparse.Namespace) -> int:
    from piezod.offline.experiments import format_table, run_experiments

    rows = run_experiments(plant=a.plant, rate=a.rate, noise=a.noise, seed=a.seed,
                           plot_dir=a.plot_dir)
    if a.json:
        print(json.dumps(rows))
    else:
        print(f"Section 3 on {a.plant} at {a.rate:g} Hz, {a.noise:g} m RMS sensor noise")
        print(format_table(rows))
    return 0


def _period_line(name: str, v: dict, width: int) -> str:
    return (f"  {name:{width}s} p50 {v['p50_us']:8.3g} us  p99 {v['p99_us']:8.3g} us  "
            f"max {v['max_us']:9.1f} us  misses {v['misses']:6d} / {v['ticks']}")


def _show_core(r: dict) -> None:
    print(f"C controller step      {r['step_ns']:8.1f} ns   (target <= 500 ns)")
    print(f"pure-Python step       {r['python_step_ns']:8.1f} ns")
    print(f"speed-up C / Python    {r['speedup']:8.1f} x  (target >= 50 x)")
    print(f"batch plant+controller {r['batch_ns_per_tick']:8.1f} ns/tick, "
          f"{r['realtime_factor']:.0f} x real time at {r['rate_hz']:g} Hz (target >= 1000 x), "
          f"the {r['batch_isa']} build")
    print(f"  the baseline build    {r['batch_baseline_ns_per_tick']:8.1f} ns/tick, "
          f"{r['baseline_realtime_factor']:.0f} x (what a CPU without AVX2 and FMA runs)")
    print(f"  of which the plant    {r['plant_ns_per_tick']:8.1f} ns/tick (with its sensor noise; "
          f"the same voltages open loop)")
    print(f"  the plant without noise {r['plant_noiseless_ns_per_tick']:6.1f} ns/tick (so the "
          f"noise generator: {r['plant_ns_per_tick'] - r['plant_noiseless_ns_per_tick']:.1f} ns)")
    print(f"  into new arrays       {r['batch_fresh_ns_per_tick']:8.1f} ns/tick (a new block each "
          f"run, its page faults included; above: the caller's block, reused)")
    print(f"medians of {r['repeats']} runs of {r['ticks']} ticks; {r['substeps']} plant substeps/tick")


def _show_loop(r: dict) -> None:
    print(f"period error at {r['rate_hz']:g} Hz over {r['seconds']:g} s "
          f"(|interval between wake-ups - period|):")
    for k in ("daemon", "c_reference", "naive"):
        print(_period_line(k, r[k], 12))
    print(f"  daemon p99 / C p99 = {r['p99_ratio']:.2f} (median of {len(r['p99_ratios'])} runs: "
          f"{', '.join(f'{x:.2f}' for x in r['p99_ratios'])})")
    print(f"  real-time settings: {r['daemon']['rt']}")


def _show_loop_load(r: dict) -> None:
    rounds = f"{r['rounds']} round{'s' * (r['rounds'] != 1)}"
    print(f"daemon at {r['rate_hz']:g} Hz, {rounds} of {r['seconds']:g} s unloaded, control "
          f"(unloaded again), loaded; period error (p50, p99: median of the rounds; max, "
          f"misses: all):")
    for k in ("unloaded", "control", "loaded"):
        print(_period_line(k, r[k], 9) + "   p99 per round: "
              + ", ".join(f"{v:.3g}" for v in r[k]["p99_us_per_round"]) + " us")
    print(f"  loaded p99 / unloaded p99 = {r['p99_ratio']:.2f}  (4 subscribers, "
          f"1e6-sample uploads, status at 100 Hz)")
    print(f"  control p99 / unloaded p99 = {r['control_ratio']:.2f}  (no load in either: "
          f"what this machine alone does to the p99 in this run)")
    if r["unloaded"]["interrupts_per_round"][0]:       # the loop's CPU was given (--cpu)
        print("  interrupts on the loop's CPU per round (function-call IPIs + TLB shootdowns):")
        for k in ("unloaded", "control", "loaded"):
            print(f"    {k:9s} " + ", ".join(f"{i['function_call']} + {i['tlb']}"
                                         for i in r[k]["interrupts_per_round"]))
    for k, what in (("status_rtt_unloaded_ms", "unloaded"), ("status_rtt_ms", "under load")):
        q = r[k]
        print(f"  status round trip {what}: median {q['p50']:.2f} ms, p99 {q['p99']:.2f} ms "
              f"({q['n']} calls)")
    print(f"  real-time settings: {r['rt']}")
    print(f"  memory: {r['memory']}")


def _show_apt(r: dict) -> None:
    print(f"APT emulator, 115200 baud, {r['latency_timer_s'] * 1e3:g} ms latency timer; "
          f"{r['seconds_per_rate']:g} s held at each rate:")
    for t in r["trials"]:
        print(f"  {t['rate_hz']:6.0f} Hz  misses {t['misses']:4d}  lost replies "
              f"{t['no_reply']:4d}  samples/ticks {t['samples'] / max(1, t['ticks']):.3f}  "
              f"{'held' if t['held'] else 'NOT held'}"
              + (f"  sine IAE {t['iae_sine']:.2e} m s, max |e| {t['max_abs_sine'] * 1e6:.2f} um"
                 if "iae_sine" in t else ""))
    print(f"highest rate held {r['max_rate_hz']:.0f} Hz, bound from the wire and latency "
          f"{r['bound_hz']:.0f} Hz: ratio {r['ratio']:.2f} (target >= 0.8)")
    if r["iae_sine"] is not None:
        print(f"paper's sine at {r['max_rate_hz']:.0f} Hz over APT: IAE {r['iae_sine']:.3e} m s, "
              f"max |e| {r['max_abs_sine'] * 1e6:.3f} um; simulated plant at 1 kHz: "
              f"IAE {r['iae_sim_1khz']:.3e} m s")
    print(f"real-time settings of the daemon's loop: {r['rt']}")
    q = r["parser"]
    print(f"parser: {q['frames_per_s']:.0f} frames/s; after {q['garbage_bytes']} random bytes: "
          f"{q['dropped_bytes']} dropped, {q['frames_after_garbage']}/{q['frames_sent_after']} "
          f"frames recovered, {q['spurious_frames']} spurious")


def _show_identify(r: dict) -> None:
    print("recovery from three 15 s records at 1 kHz, 2 nm noise (error %, true k given):")
    print("  " + " ".join(f"{n:>8s}" for n in r["parameters"]) + "   fit%    verify%   seconds")
    for key in ("pk4fyc2", "paper_passive", "paper_non_passive"):
        v = r[key]
        print(f"  {key}\n  " + " ".join(f"{v['error_pct'][n]:8.2f}" for n in r["parameters"])
              + f"  {v['fit_nrmse_pct']:.4f}  {v['verify_nrmse_pct']:.4f}  {v['seconds']:6.1f}")
    for c in r["closed_loop"]:
        print(f"  SMCPE-PID on pk4fyc2, sine at {c['rate_hz']:g} Hz: IAE nominal model "
              f"{c['iae_nominal']:.3e}, identified {c['iae_identified']:.3e} m s "
              f"(ratio {c['ratio']:.2f})")


def _show_telemetry(r: dict) -> None:
    print(f"telemetry at {r['rate_hz']:g} Hz for {r['seconds']:g} s, "
          f"{len(r['subscribers'])} subscribers reading, 1 stalled:")
    for k, v in enumerate(r["subscribers"]):
        print(f"  subscriber {k}: {v['rows']} rows in {v['blocks']} batches, "
              f"{v['gap_rows']} rows missed")
    print(f"  every sample to every reader: {'yes' if r['complete'] else 'NO'}; the stalled "
          f"one kept {r['stalled_messages_kept']} batches (its high-water mark), the loop "
          f"missed {r['loop_misses']} ticks")


def _bench_loop_repeated(a: argparse.Namespace) -> dict:
    """Repeated runs on a noisy machine: the run with the median ratio, and every ratio."""
    from piezod.bench import bench_loop

    runs = sorted((bench_loop(rate=a.rate or 1000.0, seconds=a.seconds or 5.0,
                              rt_priority=a.rt_priority, spin=a.spin)
                   for _ in range(a.repeats or 3)),
                  key=lambda r: r["p99_ratio"])
    return {**runs[len(runs) // 2], "p99_ratios": [x["p99_ratio"] for x in runs]}


def _cmd_bench(a: argparse.Namespace) -> int:
    from piezod.bench import apt as bench_apt, identify as bench_identify
    import piezod.bench as bench

    what = "loop-load" if a.what == "loop" and a.load else a.what
    if a.keep_awake and (what != "loop-load" or a.cpu < 0):
        raise CliError("--keep-awake is for bench loop --load with --cpu (the CPU it keeps awake)")
    run, show = {
        "core": (lambda: bench.bench_core(repeats=a.repeats or 7), _show_core),
        "loop": (lambda: _bench_loop_repeated(a), _show_loop),
        "loop-load": (lambda: bench.bench_loop_load(
            rate=a.rate or 1000.0, seconds=a.seconds or 5.0, rt_priority=a.rt_priority,
            mlock=a.mlock, cpu=a.cpu, spin=a.spin, rounds=a.repeats or 3,
            keep_awake=a.keep_awake), _show_loop_load),
        "apt": (lambda: bench_apt.bench_apt(seconds=min(a.seconds or 5.0, 30.0),
                                            rt_priority=a.rt_priority or 50), _show_apt),
        "identify": (bench_identify.bench_identify, _show_identify),
        "telemetry": (lambda: bench.bench_telemetry(rate=a.rate or 10000.0,
                                                    seconds=a.seconds or 60.0), _show_telemetry),
    }[what]
    r = run()
    if a.json:
        print(json.dumps(r))
    else:
        show(r)
    return 0


def _runtime_dir(a: argparse.Namespace):
    from pathlib import Path

    from piezod.paths import default_runtime_dir

    return Path(a.runtime_dir) if a.runtime_dir else default_runtime_dir()


def _run_config(a: argparse.Namespace):
    """The configuration file (or the defaults) with the command-line flags over it."""
    from piezod.daemon.config import load_config, parse_config

    if not a.config and not a.sim:
        raise CliError("say which plant: --sim for the simulated one, or --config FILE")
    cfg = load_config(a.config) if a.config else parse_config("", "<defaults>")
    return cfg.override(**{
        "daemon.backend": "sim" if a.sim else None, "daemon.rate": a.rate,
        "daemon.runtime_dir": a.runtime_dir, "sim.plant": a.plant, "sim.noise": a.noise,
        "sim.seed": a.seed, "controller.kind": a.controller, "realtime.priority": a.rt_priority,
        "realtime.mlock": True if a.mlock else None, "realtime.cpu": a.cpu,
        "realtime.spin": a.spin, "realtime.keep_awake": True if a.keep_awake else None})


def _cmd_run(a: argparse.Namespace) -> int:
    import logging

    from piezod.daemon.server import Daemon, DaemonConfig

    logging.basicConfig(level=logging.INFO, format="piezod: %(message)s")
    from piezod.hw.apt.devices import AptDeviceError

    cfg = _run_config(a)
    try:
        d = Daemon(DaemonConfig.from_config(cfg))
    except AptDeviceError as exc:
        raise CliError(str(exc)) from None
    try:
        return d.serve(on_ready=lambda: _ready(d))
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{exc.filename or d.cfg.runtime_dir}: {exc.strerror} "
                       f"(choose another place with --runtime-dir)") from None


def _ready(d) -> None:
    from piezod.core.rtloop import rt_settings

    rt = rt_settings(d.loop.rt_status)   # known once the loop has ticked
    what = (f"{d.cfg.plant} (simulated)" if d.backend.name == "sim" else
            f"KPZ101 {d.backend.kpz.link.path} + KSG101 {d.backend.ksg.link.path}")
    who = "" if d.cfg.name == "piezod" else f"{d.cfg.name}: "
    print(f"piezod: {who}serving {what} at {d.rate:g} Hz in {d.cfg.runtime_dir}", flush=True)
    for k, v in rt.items():
        if v == "refused":
            print(f"piezod: warning: {k} was refused; running without it", file=sys.stderr,
                  flush=True)


def _cmd_excite(a: argparse.Namespace) -> int:
    from piezod.offline.identify import excite_offline, save_record

    if a.offline:
        rec = excite_offline(a.plant, a.signal, a.rate, a.noise, a.seed)
    else:
        from piezod.offline.excite import excite_daemon

        with _client(a) as c:
            rec = excite_daemon(c, a.signal, progress=lambda s: print(s, file=sys.stderr, flush=True))
    path = save_record(rec, a.out)
    print(f"{a.signal}: {len(rec.t)} samples at {rec.rate:g} Hz "
          f"({'simulated ' + rec.meta['plant'] if a.offline else 'through the daemon'}) -> {path}")
    return 0


def _cmd_identify(a: argparse.Namespace) -> int:
    from piezod.offline.identify import IdentifyError, identify, load_record, model_toml

    try:
        recs = [load_record(p) for p in a.files]
        ver = [load_record(p) for p in a.verify or []]
        say = (lambda s: print(s, file=sys.stderr, flush=True)) if not a.json else None
        fit = identify(recs, ver, k=a.k, starts=a.starts, passive=not a.non_passive, progress=say)
    except IdentifyError as exc:
        raise CliError(str(exc)) from None
    from pathlib import Path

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
            print(f"  {kind:6s} {name:14s} NRMSE {q['nrmse_pct']:.4f} %  max |e| {q['max_abs_m'] * 1e9:.1f} nm")
    for n in s["notes"]:
        print(f"  note: {n}")
    for p in plots:
        print(f"  plot: {p}")
    return 0


def _cmd_plot(a: argparse.Namespace) -> int:
    """The figure set of a recorded or simulated run: `piezod record`, `simulate --out` or
    `excite` files."""
    import zipfile

    from piezod.offline.plots import plot_run

    if not zipfile.is_zipfile(a.file):
        raise CliError(f"{a.file}: not an npz file (plot takes piezod record, simulate --out "
                       f"or excite files)")
    try:
        z = np.load(a.file, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CliError(f"{a.file}: not a readable npz file ({exc})") from None
    with z:
        if "data" in z.files and "fields" in z.files:          # piezod record
            f = [str(v) for v in z["fields"]]
            d = z["data"]
            if not len(d):
                raise CliError(f"{a.file}: the record is empty")
            t, x, xd, u = (d[:, f.index(k)] for k in ("t", "x", "x_d", "u"))
        elif all(k in z.files for k in ("t", "x", "x_d", "u")):   # simulate --out
            t, x, xd, u = z["t"], z["x"], z["x_d"], z["u"]
        elif all(k in z.files for k in ("t", "x", "u")):          # excite: open loop
            t, x, u = z["t"], z["x"], z["u"]
            xd = x
        else:
            raise CliError(f"{a.file}: has neither data+fields (piezod record) nor t, x, u "
                           f"arrays (found {', '.join(z.files)})")
    out = plot_run(t, x, xd, u, a.out, title=a.title or str(a.file))
    print(f"{a.file}: {len(t)} samples -> {out}")
    return 0


def _param(text: str) -> tuple[str, object]:
    """KEY=VALUE for a named reference: a number, or numbers separated by commas."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        vals = [float(p) for p in v.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{k}: {v!r} is not a number or a list of numbers") from None
    return k.strip(), (vals if "," in v else vals[0])


def _cmd_check_config(a: argparse.Namespace) -> int:
    from piezod.daemon.config import ConfigError, load_config

    try:
        cfg = load_config(a.file)
    except ConfigError as exc:
        for p in exc.problems:
            print(p.format(exc.path), file=sys.stderr)
        n = len(exc.problems)
        print(f"{exc.path}: {n} problem{'s' if n != 1 else ''}", file=sys.stderr)
        return 1
    v = cfg.values
    print(f"{a.file}: ok ({v['daemon']['name']}: backend {v['daemon']['backend']}, "
          f"{v['daemon']['rate']:g} Hz, {cfg.controller.kind})")
    return 0


def _cmd_safe_off(a: argparse.Namespace) -> int:
    """The unit's ExecStopPost= backstop: the output ramped to 0 V and disabled, even after a
    crash (the daemon is gone, so the port is free)."""
    from piezod.daemon.config import load_config, parse_config

    cfg = load_config(a.config) if a.config else parse_config("", "<defaults>")
    if cfg.get("daemon.backend") == "sim":
        print("piezod: safe-off: the simulated plant ends with its daemon; nothing to drive")
        return 0
    from piezod.hw.apt.backend import AptBackend
    from piezod.hw.apt.devices import AptDeviceError, Kpz101

    spec = cfg.get("apt.kpz101")
    try:
        kpz = Kpz101(AptBackend._link(spec, "KPZ101", cfg.get("apt.timeout")).open(),
                     cfg.get("apt.voltage_limit"))
        u = kpz.read_volts()
        rate = cfg.get("safety.ramp_rate")
        t0 = time.monotonic()
        while u > 0.0:                       # down at the configured ramp rate
            time.sleep(0.01)
            u = max(0.0, u - rate * (time.monotonic() - t0))
            t0 = time.monotonic()
            kpz.link.send(kpz.set_volts_bytes(u))
        kpz.link.send(kpz.set_volts_bytes(0.0))
        kpz.enable(False)
        left = kpz.read_volts()
        kpz.link.close()
    except AptDeviceError as exc:
        raise CliError(f"safe-off: {exc}") from None
    print(f"piezod: safe-off: KPZ101 at {spec}: output {left:.3f} V, disabled")
    return 0


def _cmd_record(a: argparse.Namespace) -> int:
    with _client(a) as c:
        path = c.record(a.seconds, a.file)
    print(f"recorded {a.seconds:g} s to {path}")
    return 0


def _client(a: argparse.Namespace):
    from piezod.client import Client

    return Client(a.endpoint, runtime_dir=_runtime_dir(a), timeout=a.timeout,
                  telemetry_endpoint=a.telemetry_endpoint, server_key=a.server_key,
                  client_key=a.client_key)


def _cmd_status(a: argparse.Namespace) -> int:
    with _client(a) as c:
        st = c.status()
    if a.json:
        print(json.dumps(st))
    else:
        tm = st["timing"]
        print(f"{st['state']} | {st['controller']} at {st['rate_hz']:g} Hz | "
              f"position {st['position'] * 1e6:.4f} um, setpoint {st['setpoint'] * 1e6:.4f} um, "
              f"{st['voltage']:.2f} V | jitter p99 {tm['p99_us']:.0f} us, misses {tm['misses']}"
              + (f" | FAULT: {st['fault']}" if st["fault"] else ""))
    return 0


def _metres(text: str) -> float:
    from piezod.units import UnitError, parse_quantity

    try:
        return float(text)
    except ValueError:
        pass
    try:
        return parse_quantity("position", text, "m")
    except UnitError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _cmd_move(a: argparse.Namespace) -> int:
    from piezod.client import DaemonError

    with _client(a) as c:
        try:
            if c.status()["state"] == "idle":
                c.enable()
            r = c.move_to(a.x, wait=not a.no_wait)
        except DaemonError as exc:
            raise CliError(str(exc)) from None
    print(f"moved to {a.x * 1e6:.4f} um in {r['duration']:.3f} s")
    return 0


def _cmd_trajectory(a: argparse.Namespace) -> int:
    from piezod.client import DaemonError

    with _client(a) as c:
        try:
            if c.status()["state"] == "idle":
                c.enable()
            params = dict(a.param or [])
            if a.wait:
                say = None if a.json else (lambda msg: print(msg, file=sys.stderr, flush=True))
                r = c.run_trajectory(a.name, progress=say, **params)
                print(json.dumps({"id": r.id, "state": r.state, "iae": r.iae,
                                  "max_abs": r.max_abs}) if a.json else
                      f"trajectory {r.id} {r.state}: IAE {r.iae:.4e} m s, max |e| {r.max_abs * 1e6:.4f} um")
            else:
                info = c.load_trajectory(a.name, **params)
                s = c.call("start_trajectory", {"id": info["id"], "approach": True})
                print(f"trajectory {s['id']} starts at {s['start_time']:.3f} s, lasts {s['duration']:.3f} s")
        except DaemonError as exc:
            raise CliError(str(exc)) from None
    return 0


def _cmd_shutdown(a: argparse.Namespace) -> int:
    with _client(a) as c:
        c.call("shutdown")
    return 0


def _parser() -> argparse.ArgumentParser:
    from piezod import references
    from piezod.params import PRESETS

    p = argparse.ArgumentParser(prog="piezod", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="closed-loop run on the simulated plant")
    s.add_argument("--plant", default="pk4fyc2",
                   help=f"preset ({', '.join(PRESETS)}) or a model TOML file")
    s.add_argument("--controller", default="smcpe-pid", choices=["open", "pi", "smcpe", "smcpe-pid"])
    s.add_argument("--reference", default="sine", choices=references.NAMES)
    s.add_argument("--rate", type=_positive(float, "--rate"), default=10000.0, help="loop rate, Hz")
    s.add_argument("--noise", type=_nonneg_float, default=0.0, help="sensor noise, m RMS")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--delay", type=int, default=0, help="transport delay, ticks (0-64)")
    s.add_argument("--dac-lsb", type=_nonneg_float, default=0.0, help="DAC quantum, V")
    s.add_argument("--sensor-lsb", type=_nonneg_float, default=0.0, help="sensor quantum, m")
    s.add_argument("--switching", choices=["sat", "sgn"])
    s.add_argument("--eta", type=float, help="switching gain, V")
    s.add_argument("--no-hysteresis", action="store_true", help="leave h out of the law (3.1)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--plot", metavar="FILE.png")
    s.add_argument("--out", metavar="FILE.npz")
    s.set_defaults(func=_cmd_simulate)

    e = sub.add_parser("experiments", help="rerun the paper's Section 3")
    e.add_argument("--plant", default="pk4fyc2")
    e.add_argument("--rate", type=_positive(float, "--rate"), default=10000.0)
    e.add_argument("--noise", type=_nonneg_float, default=2e-9)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--json", action="store_true")
    e.add_argument("--plot-dir", metavar="DIR")
    e.set_defaults(func=_cmd_experiments)

    def client_opts(q: argparse.ArgumentParser) -> None:
        q.add_argument("--runtime-dir", help="the daemon's runtime directory "
                       "(default $RUNTIME_DIRECTORY, $XDG_RUNTIME_DIR/piezod, /run/piezod)")
        q.add_argument("--timeout", type=_positive(float, "--timeout"), default=5.0,
                       help="seconds to wait for an answer")
        q.add_argument("--endpoint", help="command endpoint instead of the runtime directory's, "
                       "e.g. tcp://127.0.0.1:5555")
        q.add_argument("--telemetry-endpoint", help="telemetry endpoint, e.g. tcp://127.0.0.1:5556")
        q.add_argument("--server-key", metavar="FILE", help="CURVE: the server's public key file")
        q.add_argument("--client-key", metavar="FILE", help="CURVE: this client's secret key file")

    r = sub.add_parser("run", help="run the daemon (flags override --config)")
    r.add_argument("--config", metavar="FILE", help="configuration file (TOML)")
    r.add_argument("--sim", action="store_true", help="on the simulated plant")
    r.add_argument("--rate", type=_positive(float, "--rate"), help="loop rate, Hz (default 1000)")
    r.add_argument("--plant", help="simulated plant: preset or model file (default pk4fyc2)")
    r.add_argument("--controller", choices=["open", "pi", "smcpe", "smcpe-pid"])
    r.add_argument("--noise", type=_nonneg_float, help="sensor noise, m RMS (default 2e-9)")
    r.add_argument("--seed", type=int)
    r.add_argument("--runtime-dir")
    r.add_argument("--rt-priority", type=int,
                   help="SCHED_FIFO priority for the loop thread (0: do not ask); refused -> warning")
    r.add_argument("--mlock", action="store_true", help="mlockall (refused -> warning)")
    r.add_argument("--cpu", type=int, help="pin the loop thread to this CPU")
    r.add_argument("--spin", type=_nonneg_float, metavar="SECONDS",
                   help="busy-wait this long before each deadline (e.g. 2e-4)")
    r.add_argument("--keep-awake", action="store_true",
                   help="keep the --cpu from going idle between ticks (costs that CPU)")
    r.set_defaults(func=_cmd_run)

    ex = sub.add_parser("excite", help="record an identification signal (open loop)")
    client_opts(ex)
    ex.add_argument("--signal", required=True,
                    choices=["ramp", "sine", "stepped-sine", "verify-ramp", "verify-sine"])
    ex.add_argument("--out", required=True, metavar="FILE.npz")
    ex.add_argument("--offline", action="store_true", help="the C simulator, no daemon")
    ex.add_argument("--plant", default="pk4fyc2", help="offline: preset or model file")
    ex.add_argument("--noise", type=_nonneg_float, default=2e-9, help="offline: m RMS")
    ex.add_argument("--seed", type=int, default=0)
    ex.add_argument("--rate", type=_positive(float, "--rate"), default=1000.0, help="offline: Hz")
    ex.set_defaults(func=_cmd_excite)

    idf = sub.add_parser("identify", help="fit the model to recorded runs")
    idf.add_argument("files", nargs="+", metavar="FILE")
    idf.add_argument("--verify", nargs="+", metavar="FILE")
    idf.add_argument("--out", required=True, metavar="MODEL.toml")
    idf.add_argument("--plot", metavar="DIR")
    idf.add_argument("--json", action="store_true")
    idf.add_argument("--k", type=_positive(float, "--k"),
                     help="stiffness to hold k at, N/m (not identifiable; default the paper's)")
    idf.add_argument("--starts", type=_positive(int, "--starts"), default=3)
    idf.add_argument("--non-passive", action="store_true",
                     help="allow beta < |gamma| (the paper's Table 1 reads so)")
    idf.set_defaults(func=_cmd_identify)

    pl = sub.add_parser("plot", help="the figure set of a recorded or simulated run")
    pl.add_argument("file")
    pl.add_argument("--out", required=True, metavar="PNG")
    pl.add_argument("--title")
    pl.set_defaults(func=_cmd_plot)

    cc = sub.add_parser("check-config", help="validate a configuration file")
    cc.add_argument("file")
    cc.set_defaults(func=_cmd_check_config)

    em = sub.add_parser("emulate", help="a simulated KPZ101 + KSG101 on pseudo-terminals",
                        add_help=False)
    em.add_argument("rest", nargs=argparse.REMAINDER)
    em.set_defaults(func=lambda a: __import__("piezod.hw.apt.emulator", fromlist=["main"]).main(a.rest))

    so = sub.add_parser("safe-off", help="drive the output to 0 V and disable it (backstop)")
    so.add_argument("--config", metavar="FILE")
    so.set_defaults(func=_cmd_safe_off)

    st = sub.add_parser("status", help="the daemon's state")
    client_opts(st)
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=_cmd_status)

    mv = sub.add_parser("move", help="move to a position (metres, or e.g. '20 um')")
    client_opts(mv)
    mv.add_argument("x", type=_metres)
    mv.add_argument("--no-wait", action="store_true")
    mv.set_defaults(func=_cmd_move)

    tj = sub.add_parser("trajectory", help="run a named reference")
    client_opts(tj)
    tj.add_argument("name", choices=references.NAMES)
    tj.add_argument("-p", "--param", type=_param, action="append", metavar="KEY=VALUE",
                    help="a parameter of the reference in its own units (volts, seconds, Hz), "
                         "e.g. -p freq=0.4 -p cycles=2, -p levels=10,140,10")
    tj.add_argument("--wait", action="store_true")
    tj.add_argument("--json", action="store_true")
    tj.set_defaults(func=_cmd_trajectory)

    rc = sub.add_parser("record", help="record telemetry to an npz file")
    client_opts(rc)
    rc.add_argument("--seconds", type=_positive(float, "--seconds"), required=True)
    rc.add_argument("file")
    rc.set_defaults(func=_cmd_record)

    sd = sub.add_parser("shutdown", help="ramp the output down and stop the daemon")
    client_opts(sd)
    sd.set_defaults(func=_cmd_shutdown)

    b = sub.add_parser("bench", help="benchmarks that print figures")
    b.add_argument("what", choices=["core", "loop", "apt", "identify", "telemetry"])
    b.add_argument("--rate", type=_positive(float, "--rate"),
                   help="loop: Hz (default 1000); telemetry: Hz (default 10000)")
    b.add_argument("--seconds", type=_positive(float, "--seconds"),
                   help="loop: s per run (default 5); apt: s per rate (5); telemetry: s (60)")
    b.add_argument("--rt-priority", type=int, default=0,
                   help="loop: SCHED_FIFO priority to ask for (default none); apt: (default 50)")
    b.add_argument("--mlock", action="store_true", help="loop --load: the daemon does mlockall")
    b.add_argument("--cpu", type=int, default=-1, help="loop --load: pin the daemon's loop thread")
    b.add_argument("--spin", type=_nonneg_float, default=0.0, metavar="SECONDS",
                   help="loop: busy-wait this long before each deadline, in every loop but "
                        "the naive one (default 0)")
    b.add_argument("--keep-awake", action="store_true",
                   help="loop --load: the daemon keeps its --cpu from going idle")
    b.add_argument("--load", action="store_true",
                   help="loop: a daemon subprocess, unloaded and under client load")
    b.add_argument("--repeats", type=_positive(int, "--repeats"),
                   help="core: runs (default 7); loop: runs (default 3); loop --load: "
                        "rounds of unloaded then loaded (default 3)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["emulate"]:              # its own parser: see piezod.hw.apt.emulator
        from piezod.hw.apt.emulator import main as emulate

        return emulate(args[1:])
    parser = _parser()
    a = parser.parse_args(args)
    from piezod.client import DaemonError
    from piezod.daemon.config import ConfigError
    from piezod.params import ParamError

    try:
        return a.func(a)
    except ConfigError as exc:
        for p in exc.problems:
            print(f"piezod: error: {p.format(exc.path)}", file=sys.stderr)
        return 2
    except (ParamError, CliError, ValueError, TimeoutError, DaemonError) as exc:
        print(f"piezod: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
