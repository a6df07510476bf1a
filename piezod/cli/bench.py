"""`piezod bench`: runs piezod.bench and prints its figures (or the JSON of them)."""

from __future__ import annotations

import argparse
import json
import statistics

from piezod.cli._common import CliError, add_commands, nonneg, positive

__all__ = ["register"]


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
    print(f"  hysteresis_mode law   {r['batch_law_ns_per_tick']:8.1f} ns/tick, "
          f"{r['law_realtime_factor']:.0f} x (the paper's h; the default, reference, also "
          f"inverts the model along the reference each tick)")
    print(f"  of which the plant    {r['plant_ns_per_tick']:8.1f} ns/tick (with its sensor noise; "
          f"the same voltages open loop)")
    print(f"  the plant without noise {r['plant_noiseless_ns_per_tick']:6.1f} ns/tick (so the "
          f"noise generator: {r['plant_ns_per_tick'] - r['plant_noiseless_ns_per_tick']:.1f} ns)")
    print(f"  into new arrays       {r['batch_fresh_ns_per_tick']:8.1f} ns/tick (a new block each "
          f"run, its page faults included; above: the caller's block, reused)")
    print(f"medians of {r['repeats']} runs of {r['ticks']} ticks; {r['substeps']} plant substeps/tick")
    print(f"run_many on {r['parallel_cpus']} CPUs {r['parallel_speedup']:8.2f} x one thread's "
          f"throughput (target >= 1.8 x on 2 cores; {r['parallel_runs']} runs of the sine at "
          f"{r['parallel_rate_hz']:g} Hz, {r['parallel_ms_per_run']:.1f} against "
          f"{r['parallel_one_thread_ms_per_run']:.1f} ms a run; the threads held "
          f"{r['parallel_cpu_per_wall']:.2f} CPUs; as many processes: "
          f"{r['parallel_process_speedup']:.2f} x; load average "
          f"{' '.join(f'{v:.2f}' for v in r['load_average'])})")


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


def _ticks(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _show_apt(r: dict) -> None:
    print(f"APT emulator, 115200 baud, {r['latency_timer_s'] * 1e3:g} ms latency timer "
          f"({r.get('latency_mode', 'fixed')}); {r['seconds_per_rate']:g} s held at each rate:")
    for t in r["trials"]:
        print(f"  {t['rate_hz']:6.0f} Hz  misses {t['misses']:4d}  lost replies "
              f"{t['no_reply']:4d}  samples/ticks {t['samples'] / max(1, t['ticks']):.3f}  "
              f"{'held' if t['held'] else 'NOT held'}  sample age {_ticks(t.get('sample_age_ticks'))}"
              f" ticks, actuator delay {_ticks(t.get('actuator_delay_ticks'))} ticks")
        if "iae_sine" in t:
            print(f"          sine recorded: IAE {t['iae_sine']:.2e} m s, max |e| "
                  f"{t['max_abs_sine'] * 1e6:.2f} um; true: IAE {t['true_iae_sine']:.2e} m s, "
                  f"max |e| {t['true_max_abs_sine'] * 1e6:.2f} um")
    print(f"highest rate held {r['max_rate_hz']:.0f} Hz, bound from the wire and latency "
          f"{r['bound_hz']:.0f} Hz: ratio {r['ratio']:.2f} (target >= 0.8)")
    if r["iae_sine"] is not None:
        print(f"paper's sine at {r['max_rate_hz']:.0f} Hz over APT: recorded IAE "
              f"{r['iae_sine']:.3e} m s, max |e| {r['max_abs_sine'] * 1e6:.3f} um; true IAE "
              f"{r['true_iae_sine']:.3e} m s, max |e| {r['true_max_abs_sine'] * 1e6:.3f} um; "
              f"simulated plant at 1 kHz: IAE {r['iae_sim_1khz']:.3e} m s")
        print(f"  delays there (the backend's estimates): sample age "
              f"{_ticks(r['sample_age_ticks'])} ticks (p50), actuator delay "
              f"{_ticks(r['actuator_delay_ticks'])} ticks")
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


def _show_fuzz(r: dict) -> None:
    print(f"fuzzed requests to a daemon on the simulated plant (seed {r['seed']}, "
          f"{r['window']} in flight):")
    print(f"  requests {r['requests']}  replies {r['replies']}  missing {r['missing']}  "
          f"unexpected {r['unexpected']}  INTERNAL {r['internal']}")
    print("  per code: " + ", ".join(f"{k} {v}" for k, v in sorted(r["codes"].items(),
                                                                  key=lambda kv: -kv[1])))
    print(f"  {r['requests_per_s']:.0f} requests/s ({r['seconds']:.1f} s)")
    for m in r["internal_messages"]:
        print(f"  INTERNAL: {m}")


def _show_soak(r: dict) -> None:
    mib = r["rss_mib"]
    print(f"soak: {r['seconds']:g} s at {r['rate_hz']:g} Hz on the simulated plant, random valid "
          f"commands and uploads (seed {r['seed']})")
    print(f"  requests {r['requests']}  no reply {r['no_reply']}  outcomes: "
          + ", ".join(f"{k} {v}" for k, v in sorted(r["outcomes"].items(), key=lambda kv: -kv[1])))
    print(f"  RSS {mib['start']:.1f} MiB at start, {mib['reference']:.1f} MiB once warm, "
          f"{mib['end']:.1f} MiB at the end (max {mib['max']:.1f}): growth "
          f"{r['rss_growth'] * 100:+.1f} % ({'flat' if r['rss_flat'] else 'NOT flat'} within "
          f"{r['flat_bound'] * 100:g} %)")
    print(f"  loop: {r['misses']} misses in {r['ticks']} ticks, p99 lateness {r['p99_us']:.0f} us; "
          f"envelope cuts {r['envelope']}")
    print(f"  real-time settings: {r['rt']}")


def _show_events(r: dict) -> None:
    for k, what in (("async_on_target_latency", "AsyncClient.move_to(on_target=True), on events"),
                    ("poll_on_target_latency", "Client.move_to(on_target=True), polling")):
        v = r[k]
        print(f"{what}: returns {v['p50_ms']:.1f} ms (median; {v['min_ms']:.1f}-"
              f"{v['max_ms']:.1f}) after the on-target tick, over {r['moves']} moves at "
              f"{r['rate_hz']:g} Hz (a telemetry batch: {r['telemetry_batch_ms']:g} ms)")
    g = r["group_spread_ms"]
    print(f"Group of 2 daemons: first ticks {g['p50_ms']:.3f} ms apart (median; max "
          f"{g['max_ms']:.3f}); within one period ({1e3 / r['rate_hz']:g} ms) in "
          f"{r['group_within_one_period']} of {r['group_tries']} tries")
    print(f"  real-time settings: {r['rt']}")


def _run_events(a: argparse.Namespace) -> dict:
    from piezod.bench.events import bench_events

    return bench_events(rate=a.rate or 1000.0)


def _show_record(r: dict) -> None:
    print(f"daemon recording to HDF5 at {r['rate_hz']:g} Hz, {r['repeats']} pair(s) of "
          f"{r['seconds']:g} s rounds (with a recording, then without), each with "
          f"4 subscribers and a 1e6-sample trajectory uploaded and played:")
    print(f"  rows recorded   {', '.join(map(str, r['rows']))} (expected "
          f"{r['expected_rows']} a round); seq contiguous: {'yes' if r['contiguous'] else 'NO'}")
    print(f"  gap rows        {', '.join(map(str, r['gap_rows']))}")
    print(f"  file size       {', '.join(f'{m:.1f}' for m in r['file_mib'])} MiB")
    for k in ("recording", "without"):
        rs = r["rounds"][k]
        each = ", ".join(f"{x['p99_us']:.1f}" for x in rs)
        p50 = statistics.median(x["p50_us"] for x in rs)
        print(f"  lateness {k:9s} p99 {r['p99_us'][k]:8.1f} us (median; per round: {each}), "
              f"p50 {p50:.1f} us, max {max(x['max_us'] for x in rs):.0f} us, misses "
              f"{sum(x['misses'] for x in rs)}")
    print(f"  p99 with recording / without = {r['p99_ratio']:.2f}")
    subs = [s["gap_rows"] for k in ("recording", "without") for x in r["rounds"][k]
            for s in x["subscribers"]]
    print(f"  telemetry subscribers' gap rows meanwhile: {', '.join(map(str, subs))}; the "
          f"loop missed {r['loop_misses']} ticks in all")
    print(f"  real-time settings: {r['rt']}; overrun fault off (limit {r['overrun_limit']} "
          f"late ticks in a row); faults: {', '.join(r['faults']) or 'none'}")


def _run_core(a: argparse.Namespace) -> dict:
    from piezod.bench import bench_core

    return bench_core(repeats=a.repeats or 7)


def _run_loop(a: argparse.Namespace) -> dict:
    """Repeated runs on a noisy machine: the run with the median ratio, and every ratio."""
    from piezod.bench import bench_loop

    runs = sorted((bench_loop(rate=a.rate or 1000.0, seconds=a.seconds or 5.0,
                              rt_priority=a.rt_priority, spin=a.spin)
                   for _ in range(a.repeats or 3)),
                  key=lambda r: r["p99_ratio"])
    return {**runs[len(runs) // 2], "p99_ratios": [x["p99_ratio"] for x in runs]}


def _run_loop_load(a: argparse.Namespace) -> dict:
    from piezod.bench import bench_loop_load

    return bench_loop_load(rate=a.rate or 1000.0, seconds=a.seconds or 5.0,
                           rt_priority=a.rt_priority, mlock=a.mlock, cpu=a.cpu, spin=a.spin,
                           rounds=a.repeats or 3, keep_awake=a.keep_awake)


def _run_apt(a: argparse.Namespace) -> dict:
    from piezod.bench.apt import bench_apt

    return bench_apt(seconds=min(a.seconds or 5.0, 30.0), rt_priority=a.rt_priority or 50,
                     rates=[a.rate] if a.rate else None)


def _run_identify(a: argparse.Namespace) -> dict:
    from piezod.bench.identify import bench_identify

    return bench_identify()


def _run_telemetry(a: argparse.Namespace) -> dict:
    from piezod.bench import bench_telemetry

    return bench_telemetry(rate=a.rate or 10000.0, seconds=a.seconds or 60.0)


def _run_record(a: argparse.Namespace) -> dict:
    from piezod.bench.record import bench_record

    return bench_record(rate=a.rate or 10000.0, seconds=a.seconds or 60.0,
                        repeats=a.repeats or 1, rt_priority=a.rt_priority, mlock=a.mlock,
                        cpu=a.cpu, spin=a.spin)


def _run_fuzz(a: argparse.Namespace) -> dict:
    from piezod.bench.fuzz import bench_fuzz

    return bench_fuzz(requests=a.requests, seed=a.seed, rate=a.rate or 1000.0)


def _run_soak(a: argparse.Namespace) -> dict:
    from piezod.bench.soak import bench_soak

    return bench_soak(seconds=a.seconds or 3600.0, rate=a.rate or 1000.0, seed=a.seed)


# what: (run it with the flags, print its result)
_BENCHES = {"core": (_run_core, _show_core), "loop": (_run_loop, _show_loop),
            "loop-load": (_run_loop_load, _show_loop_load), "apt": (_run_apt, _show_apt),
            "identify": (_run_identify, _show_identify),
            "telemetry": (_run_telemetry, _show_telemetry), "fuzz": (_run_fuzz, _show_fuzz),
            "soak": (_run_soak, _show_soak), "events": (_run_events, _show_events),
            "record": (_run_record, _show_record)}


def _cmd_bench(a: argparse.Namespace) -> int:
    what = "loop-load" if a.what == "loop" and a.load else a.what
    if a.keep_awake and (what != "loop-load" or a.cpu < 0):
        raise CliError("--keep-awake is for bench loop --load with --cpu (the CPU it keeps awake)")
    run, show = _BENCHES[what]
    r = run(a)
    if a.json:
        print(json.dumps(r))
    else:
        show(r)
    if what == "fuzz" and (r["internal"] or r["missing"]):
        return 1                        # fuzz: any INTERNAL or missing reply fails it
    if what == "soak" and not r["ok"]:
        return 1                        # soak: RSS not flat, or a request not answered
    return 0


def _add_bench(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks that print figures")
    b.add_argument("what", choices=["core", "loop", "apt", "identify", "telemetry", "fuzz",
                                          "soak", "events", "record"])
    b.add_argument("--rate", type=positive(float, "--rate"),
                   help="loop: Hz (default 1000); telemetry, record: Hz (default 10000); "
                        "fuzz, soak, events: Hz (default 1000); apt: only this rate (default: "
                        "60-100 %% of the bound)")
    b.add_argument("--requests", type=positive(int, "--requests"), default=100_000,
                   help="fuzz: requests to send (default 100000)")
    b.add_argument("--seed", type=int, default=0, help="fuzz, soak: the generator's seed (default 0)")
    b.add_argument("--seconds", type=positive(float, "--seconds"),
                   help="loop: s per run (default 5); apt: s per rate (5); telemetry: s (60); "
                        "soak: s (3600); record: s per round (60)")
    b.add_argument("--rt-priority", type=int, default=0,
                   help="loop: SCHED_FIFO priority to ask for (default none); apt: (default 50)")
    b.add_argument("--mlock", action="store_true",
                   help="loop --load, record: the daemon does mlockall")
    b.add_argument("--cpu", type=int, default=-1,
                   help="loop --load, record: pin the daemon's loop thread")
    b.add_argument("--spin", type=nonneg("seconds", "s"), default=0.0, metavar="SECONDS",
                   help="loop: busy-wait this long before each deadline, in every loop but "
                        "the naive one (default 0)")
    b.add_argument("--keep-awake", action="store_true",
                   help="loop --load: the daemon keeps its --cpu from going idle")
    b.add_argument("--load", action="store_true",
                   help="loop: a daemon subprocess, unloaded and under client load")
    b.add_argument("--repeats", type=positive(int, "--repeats"),
                   help="core: runs (default 7); loop: runs (default 3); loop --load: "
                        "rounds of unloaded then loaded (default 3); record: pairs of rounds "
                        "with and without a recording (default 1)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_bench)


COMMANDS = {"bench": _add_bench}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
