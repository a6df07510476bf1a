"""`piezod bench record`: the daemon's HDF5 recording under load, and what it costs the loop
(figures, no pass/fail).

A daemon (a subprocess) on the simulated plant at 10 kHz, its overrun fault off (a 2-core VM
stalls 5 ms now and then: 50 late ticks in a row at 10 kHz); in each round 4 telemetry
subscribers read every batch while a 1,000,000-sample trajectory is uploaded and played.
Rounds with a recording of `seconds` (record_start) alternate with rounds without one, timed
alike; the loop's lateness comes from its own per-tick record (the `late` column, s past
each tick's deadline) as a fifth subscriber receives it, the same way in both kinds of
round.  The recording's rows and gap rows are read back from its file
(piezod.records.load), with its `seq` checked for continuity.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from piezod import records
from piezod.client import Client, DaemonTimeout
from piezod.testing.daemon import start_daemon

__all__ = ["bench_record"]

SUBSCRIBERS = 4
UPLOAD_SAMPLES = 1_000_000
X0 = 15e-6            # m: where the trajectory starts and ends
AMPLITUDE = 1e-6      # m, peak to peak
FREQ = 0.5            # Hz
OVERRUN_LIMIT = 1_000_000   # consecutive late ticks that fault: in effect never here


def _subscriber(rd: str, out: dict[str, int], stop: threading.Event) -> None:
    """One subscriber reading every batch until `stop`: rows, batches, rows its sequence
    gaps missed, and the waits of 5 s with no batch at all (`stalls`)."""
    with Client(runtime_dir=rd) as s:
        while not stop.is_set():
            try:
                for b in s.subscribe(timeout=5.0):
                    out["rows"] += len(b.data)
                    if out["blocks"]:
                        out["gap_rows"] += max(0, b.gap)
                    out["blocks"] += 1
                    if stop.is_set():
                        break
            except DaemonTimeout:
                out["stalls"] += 1


def _late_over(c: Client, secs: float, rate: float) -> np.ndarray:
    """The loop's per-tick lateness (s) over the next `secs`, from telemetry."""
    rows, have, want = [], 0, int(secs * rate)
    for b in c.subscribe(timeout=5.0):
        rows.append(np.array(b["late"]))
        have += len(b.data)
        if have >= want:
            break
    return np.concatenate(rows)[:want]


def _lateness(late: np.ndarray, rate: float) -> dict[str, Any]:
    us = late * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "misses": int(np.sum(late > 1.0 / rate)),
            "ticks": int(len(late))}


def _trajectory(rate: float) -> np.ndarray:
    t = np.arange(UPLOAD_SAMPLES) / rate
    return X0 + 0.5 * AMPLITUDE * (1 - np.cos(2 * np.pi * FREQ * t))     # starts at rest


def _round(c: Client, rd: str, rate: float, seconds: float, x: np.ndarray, k: int,
           record: bool) -> dict[str, Any]:
    stop = threading.Event()
    subs = [{"rows": 0, "blocks": 0, "gap_rows": 0, "stalls": 0} for _ in range(SUBSCRIBERS)]
    # daemon threads: one a stalled socket keeps reading cannot hold the bench's exit
    threads = [threading.Thread(target=_subscriber, args=(rd, s, stop), daemon=True)
               for s in subs]
    for t in threads:
        t.start()
    t0 = time.perf_counter()
    tid = c.load_trajectory(x=x)["id"]
    upload_s = time.perf_counter() - t0
    c.call("start_trajectory", {"id": tid, "approach": True})
    path = None
    if record:
        path = c.record_start(name=f"bench-{k}", seconds=seconds)["path"]
    st = _lateness(_late_over(c, seconds, rate), rate)
    out: dict[str, Any] = {**st, "upload_s": upload_s, "subscribers": subs}
    if path is not None:
        summary = c.wait_recording(path, timeout=seconds + 120.0)
        rec = records.load(summary["path"])
        seq = rec["seq"]
        out["recording"] = {"path": summary["path"], "state": summary["state"],
                            "rows": len(rec), "gap_rows": rec.gaps,
                            "contiguous": bool(len(seq) and np.all(np.diff(seq) == 1)),
                            "file_mib": Path(summary["path"]).stat().st_size / 2**20}
        Path(summary["path"]).unlink()      # 60 s at 10 kHz is 70 MB: one at a time
    if c.call("trajectory_status", {"id": tid})["state"] in ("queued", "running"):
        c.call("cancel_trajectory", {"id": tid})
    st = c.status()
    out["fault"] = st["fault"]                 # a fault cut the trajectory short: said, undone
    if st["state"] == "fault":
        c.call("clear_fault")
    if c.status()["state"] != "running":
        c.enable()
    c.move_to(X0)
    stop.set()
    for t in threads:
        t.join(30)
    out["subscribers_left"] = sum(t.is_alive() for t in threads)   # not ended in 30 s
    time.sleep(0.5)               # the stop, the daemon's queues drained, before the next round
    return out


def bench_record(rate: float = 10000.0, seconds: float = 60.0, repeats: int = 1,
                 rt_priority: int = 0, mlock: bool = False, cpu: int = -1,
                 spin: float = 0.0) -> dict[str, Any]:
    """`repeats` pairs of rounds, with a recording then without, `seconds` each, under the
    same load (4 subscribers, a 1e6-sample trajectory uploaded and played).  The p99 of each
    kind is the median of its rounds' p99s; `p99_ratio` = with / without."""
    rd = tempfile.mkdtemp(prefix="piezod-bench-rec-")
    recdir = Path(rd) / "recordings"
    # overrun fault off (OVERRUN_LIMIT): 50 late ticks in a row are 5 ms at 10 kHz, which
    # this 2-core VM stalls for now and then; the bench measures the lateness, not the fault
    proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd,
                         "--set", f"recording.directory={recdir}",
                         "--set", f"safety.overrun_limit={OVERRUN_LIMIT}", "--rt-priority",
                         str(rt_priority), *(["--mlock"] if mlock else []), "--cpu", str(cpu),
                         "--spin", repr(spin)], rd, quiet=True)
    per: dict[str, list[dict[str, Any]]] = {"recording": [], "without": []}
    try:
        c = Client(runtime_dir=rd, timeout=60.0)
        c.enable()
        c.move_to(X0)
        x = _trajectory(rate)
        rt = c.status()["timing"]["rt"]
        for k in range(repeats):
            per["recording"].append(_round(c, rd, rate, seconds, x, k, True))
            per["without"].append(_round(c, rd, rate, seconds, x, k, False))
        st = c.status()
        c.call("shutdown")
        c.close()
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    med = {k: float(np.median([r["p99_us"] for r in v])) for k, v in per.items()}
    recs = [r["recording"] for r in per["recording"]]
    return {"rate_hz": rate, "seconds": seconds, "repeats": repeats,
            "rows": [r["rows"] for r in recs], "gap_rows": [r["gap_rows"] for r in recs],
            "expected_rows": int(round(seconds * rate)),
            "contiguous": all(r["contiguous"] for r in recs),
            "file_mib": [r["file_mib"] for r in recs],
            "p99_us": med, "p99_ratio": med["recording"] / max(med["without"], 1e-3),
            "rounds": per, "rt": rt, "loop_misses": st["timing"]["misses"],
            "overrun_limit": OVERRUN_LIMIT,
            "faults": [r["fault"] for v in per.values() for r in v if r["fault"]],
            "server": st["server"]}
