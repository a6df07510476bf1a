"""The owner of the C real-time loop: a thread inside which the loop runs without the GIL.

Python talks to the loop only through lock-free requests and a trajectory mailbox; it reads
per-tick records from a preallocated ring (`PZ_REC_FIELDS` doubles a tick).
"""

from __future__ import annotations

import logging
import subprocess
import threading
import time
from enum import IntEnum
from typing import TYPE_CHECKING, Any

import numpy as np

from piezod import records
from piezod._core import ffi, lib
from piezod.core.model import Controller, CoreError
from piezod.loop_config import LoopConfig
from piezod.core.realtime import (keep_cpu_awake, keep_cpu_for_loop, numpy_hugepages_off,
                                   stop_keep_awake)

if TYPE_CHECKING:                   # a backend (piezod.hw) is handed in, never imported
    from piezod.hw.base import Backend

__all__ = ["LoopConfig", "RtLoop", "State", "Fault", "STATES", "FAULTS", "RECORD_FIELDS",
           "rt_settings"]

log = logging.getLogger("piezod.core.rtloop")

class State(IntEnum):
    """The loop's state (PZ_STATE_*)."""
    IDLE = lib.PZ_STATE_IDLE          # output held at (or ramping to) the safe voltage
    RUNNING = lib.PZ_STATE_RUNNING    # closed loop
    FAULT = lib.PZ_STATE_FAULT        # ramping to the safe voltage until cleared
    SHUTDOWN = lib.PZ_STATE_SHUTDOWN  # ramping to the safe voltage, then the loop returns
    DONE = lib.PZ_STATE_DONE


class Fault(IntEnum):
    """Why the loop is in fault (PZ_FAULT_*)."""
    NONE = lib.PZ_FAULT_NONE
    SENSOR_NAN = lib.PZ_FAULT_SENSOR_NAN
    SENSOR_RANGE = lib.PZ_FAULT_SENSOR_RANGE
    OVERRUN = lib.PZ_FAULT_OVERRUN
    BACKEND = lib.PZ_FAULT_BACKEND
    STALE = lib.PZ_FAULT_STALE
    OSCILLATION = lib.PZ_FAULT_OSCILLATION


STATES = {s.value: s.name.lower() for s in State}
FAULTS = {Fault.NONE: None, Fault.SENSOR_NAN: "sensor reading is not a number",
          Fault.SENSOR_RANGE: "sensor reading outside the plausible range",
          Fault.OVERRUN: "overrun streak", Fault.BACKEND: "backend error",
          Fault.STALE: "no new sensor sample (stale sensor)",
          Fault.OSCILLATION: "the closed loop oscillates (oscillation guard, [safety])"}


def _check_record_layout() -> None:
    """piezod.records (what clients read without the core) must be the header's layout."""
    want = {"x_d": "XD"}
    for i, name in enumerate(records.FIELD_NAMES):
        c = getattr(lib, "PZ_REC_" + want.get(name, name.upper()))
        if c != i:
            raise ImportError(f"piezod.records column {name!r} is {i}, the C core's is {c}")
    pairs = (("FIELDS", len(records.RECORD_FIELDS)), ("FLAG_MASK", records.FLAG_MASK),
             ("STATE_SHIFT", records.STATE_SHIFT), ("STATE_MASK", records.STATE_MASK),
             ("FAULT_SHIFT", records.FAULT_SHIFT), ("FAULT_MASK", records.FAULT_MASK))
    if lib.PZ_FLAG_ON_TARGET != records.FLAG_ON_TARGET:
        raise ImportError(f"piezod.records FLAG_ON_TARGET is {records.FLAG_ON_TARGET}, the C "
                          f"core's is {lib.PZ_FLAG_ON_TARGET}")
    for name, value in pairs:
        if getattr(lib, "PZ_REC_" + name) != value:
            raise ImportError(f"piezod.records {name} is {value}, the C core's "
                              f"PZ_REC_{name} is {getattr(lib, 'PZ_REC_' + name)}")
    if records.STATE_NAMES != tuple(STATES[i] for i in range(len(STATES))):
        raise ImportError("piezod.records STATE_NAMES differ from the C core's states")


_check_record_layout()
RECORD_FIELDS = records.RECORD_FIELDS


def rt_settings(bits: int) -> dict[str, str]:
    """Which real-time settings were asked for and what the kernel said."""
    out = {}
    for name, ok, no in (("sched_fifo", lib.PZ_RT_FIFO_OK, lib.PZ_RT_FIFO_REFUSED),
                         ("mlockall", lib.PZ_RT_MLOCK_OK, lib.PZ_RT_MLOCK_REFUSED),
                         ("affinity", lib.PZ_RT_AFFINITY_OK, lib.PZ_RT_AFFINITY_REFUSED)):
        out[name] = "in force" if bits & ok else ("refused" if bits & no else "not asked")
    out["timer_slack"] = "1 ns" if bits & lib.PZ_RT_SLACK_OK else "default"
    return out


def _sample(arrs: list[np.ndarray], i: int) -> tuple[float, float, float]:
    """Sample i (m, m/s, m/s^2) of a trajectory's (x, v, a); past its end, at rest at the last."""
    x, v, a = arrs
    if i < len(x):
        return float(x[i]), float(v[i]), float(a[i])
    return float(x[-1]), 0.0, 0.0


class RtLoop:
    """The C loop over a backend (piezod.hw.sim), run in a thread of its own."""

    def __init__(self, cfg: LoopConfig, backend: Backend, ctrl: Controller) -> None:
        if not 100.0 <= cfg.rate <= 20000.0:
            raise CoreError(f"rate {cfg.rate:g} Hz is outside 100-20000 Hz")
        if not (cfg.spin >= 0.0 and round(cfg.spin * 1e9) < round(1e9 / cfg.rate)):
            raise CoreError(f"spin {cfg.spin * 1e6:g} us must be >= 0 and shorter than the "
                             f"period ({1e6 / cfg.rate:g} us)")
        if cfg.keep_awake and cfg.rt_cpu < 0:
            raise CoreError("keep_awake needs the loop's CPU (rt_cpu)")
        self.cfg, self.backend, self.ctrl = cfg, backend, ctrl
        cap = max(1024, int(cfg.ring_seconds * cfg.rate))
        # written now, page by page: zeros from calloc are pages still to be faulted in, and
        # the loop's first pass would fault one every 4096 bytes (42 ticks at 1 kHz), the
        # kernel allocating on the tick path
        self.ring = np.full((cap, lib.PZ_REC_FIELDS), 0.0)
        L = ffi.new("pz_loop *")
        L.period_ns = int(round(1e9 / cfg.rate))
        L.overrun_limit = cfg.overrun_limit
        L.x_min, L.x_max = cfg.sensor_min, cfg.sensor_max
        L.safe_u, L.ramp_rate = cfg.safe_u, cfg.ramp_rate
        L.rt_priority, L.rt_mlock, L.rt_cpu = cfg.rt_priority, int(cfg.rt_mlock), cfg.rt_cpu
        L.spin_ns = int(round(cfg.spin * 1e9))
        L.backend.read = backend.c_read
        L.backend.write = backend.c_write
        L.backend.readback = backend.c_readback if backend.c_readback is not None else ffi.NULL
        st = backend.c_sample_time
        L.backend.sample_time = st if st is not None else ffi.NULL
        L.measured_age = int(cfg.measured_age)
        if not (cfg.on_target_tolerance > 0 and cfg.on_target_settle >= 0):
            raise CoreError(f"on-target tolerance {cfg.on_target_tolerance!r} m must be > 0 "
                            f"and settle {cfg.on_target_settle!r} s >= 0")
        L.ont_tol = cfg.on_target_tolerance
        L.ont_settle = self.settle_ticks(cfg.on_target_settle, cfg.rate)
        L.osc_lim.u_rms, L.osc_lim.e_rms = cfg.osc_u_rms, cfg.osc_e_rms
        L.osc_lim.time, L.osc_lim.swings = cfg.osc_time, cfg.osc_swings
        L.backend.ctx = backend.c_ctx
        env = cfg.envelope
        L.env.x_min, L.env.x_max, L.env.v_max = env.x_min, env.x_max, env.v_max
        L.env.u_min, L.env.u_max, L.env.slew = env.u_min, env.u_max, env.slew
        L.ctrl = ctrl.struct
        L.ring = ffi.cast("double *", ffi.from_buffer(self.ring))
        L.cap = cap
        if lib.pz_envelope_check(ffi.addressof(L, "env")) != lib.PZ_OK:
            raise CoreError(f"the envelope {env} is not finite, ordered and positive")
        if not env.u_min <= cfg.safe_u <= env.u_max:
            raise CoreError(f"the safe voltage {cfg.safe_u:g} V is outside the envelope's "
                            f"{env.u_min:g}-{env.u_max:g} V")
        if lib.pz_loop_init(L) != lib.PZ_OK:
            raise CoreError("loop configuration refused by the C core")
        self.L = L
        self._keep: list[Any] = []     # trajectory arrays the loop may still read
        self._thread: threading.Thread | None = None
        self.ticks_run = 0
        self.others_off_cpu = "not asked"
        self.numpy_hugepages_off = "not asked"
        self.keep_awake = "not asked"
        self._awake: subprocess.Popen | None = None

    # -- life cycle
    def start(self) -> None:
        """Start the loop thread; with rt_cpu set, the rest of the process leaves that CPU;
        asked for real time, numpy stops advising huge pages (see numpy_hugepages_off); with
        keep_awake, a helper keeps rt_cpu from going idle until the loop ends (piezod.core.awake)."""
        self.others_off_cpu = keep_cpu_for_loop(self.cfg.rt_cpu)
        if self.cfg.rt_cpu >= 0 or self.cfg.rt_priority > 0:
            self.numpy_hugepages_off = numpy_hugepages_off()
        if self.cfg.keep_awake:
            self._awake, self.keep_awake = keep_cpu_awake(self.cfg.rt_cpu)

        def run() -> None:
            self.ticks_run = lib.pz_loop_run(self.L)   # cffi releases the GIL here

        self._thread = threading.Thread(target=run, name="piezod-loop", daemon=True)
        self._thread.start()

    def join(self, timeout: float | None = None) -> bool:
        if self._thread is None:
            return True
        self._thread.join(timeout)
        if self._thread.is_alive():
            return False
        stop_keep_awake(self._awake)      # the loop has ended: its CPU may idle again
        self._awake = None
        return True

    def wait_ticking(self, timeout: float) -> bool:
        """True once the loop has run its first tick (its real-time settings are then known)."""
        deadline = time.monotonic() + timeout
        while self.L.tick == 0:
            if not self.alive or time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- requests
    def request(self, bits: int) -> None:
        lib.pz_loop_request(self.L, bits)

    def enable(self) -> None:
        """Ask for closed loop from where the actuator is (taken at the next tick)."""
        self.request(lib.PZ_REQ_ENABLE)

    def disable(self) -> None:
        """Hold the setpoint and ramp to the safe voltage."""
        self.request(lib.PZ_REQ_HOLD | lib.PZ_REQ_DISABLE)

    def hold(self) -> None:
        """Abort what plays: hold the present setpoint."""
        self.request(lib.PZ_REQ_HOLD)

    def withdraw(self) -> None:
        """Take back the trajectory waiting in the mailbox (at the next tick, if it has not
        started by then); withdrawn_id then names it."""
        self.request(lib.PZ_REQ_WITHDRAW)

    def clear_fault(self) -> None:
        self.request(lib.PZ_REQ_CLEAR_FAULT)

    def shutdown(self, hold: bool = True) -> None:
        """Ramp to the safe voltage and end the loop (holding the setpoint first)."""
        self.request((lib.PZ_REQ_HOLD if hold else 0) | lib.PZ_REQ_SHUTDOWN)

    def stall(self, seconds: float) -> None:
        """Test hook: the next tick sleeps `seconds` (s)."""
        self.L.stall_ns = int(seconds * 1e9)
        self.request(lib.PZ_REQ_STALL)

    @staticmethod
    def settle_ticks(settle: float, rate: float) -> int:
        """A settle time (s) as the ticks in a row the loop counts (at least 1)."""
        return max(1, int(round(settle * rate)))

    def queue(self, x: np.ndarray, v: np.ndarray, a: np.ndarray, start_tick: int,
              traj_id: int, on_target: tuple[float, float] | None = None) -> bool:
        """Hand a trajectory to the loop; False while the previous one is still queued.
        `on_target`: its own (tolerance m, settle s) for the hold after it; None: the
        loop's."""
        arrs = [np.ascontiguousarray(q, dtype=np.float64) for q in (x, v, a)]
        t = ffi.new("pz_traj *")
        t.x, t.x1, t.x2 = (ffi.cast("double *", ffi.from_buffer(q)) for q in arrs)
        t.n, t.start_tick, t.id = len(arrs[0]), start_tick, traj_id
        if on_target is not None:
            t.tol, t.settle = on_target[0], self.settle_ticks(on_target[1], self.cfg.rate)
        if lib.pz_loop_set_traj(self.L, t) != lib.PZ_OK:
            return False
        self._keep.append((traj_id, arrs))
        # the mailbox was free, so the loop reads only the trajectory it plays and this one:
        # the arrays of any other go.  By id, never by id order: an older upload may be
        # queued after a newer one, and dropping its arrays while the loop reads them
        # would feed it freed memory.
        playing = int(self.L.traj_id)
        self._keep = [k for k in self._keep if k[0] in (traj_id, playing)]
        return True

    def set_params(self, params) -> bool:
        """Queue controller parameters (a `pz_ctrl_params *`); applied bumplessly at the next
        tick.  False while a previous set is still queued."""
        return lib.pz_loop_set_params(self.L, params) == lib.PZ_OK

    # -- what the loop has not taken yet
    @property
    def requests_pending(self) -> bool:
        """Requests (enable, disable, hold, clear_fault, ...) made that the loop has not taken
        yet; it takes them all at the start of its next tick."""
        return self.L.requests != 0

    @property
    def params_pending(self) -> bool:
        """A set_params the loop has not applied yet (its verdict: params_refused after)."""
        return self.L.params_seq != self.L.params_applied

    @property
    def withdrawn_id(self) -> int:
        """Id of the last trajectory the loop took back from its mailbox unplayed (a hold,
        an enable, a fault or a shutdown before its start tick)."""
        return int(self.L.traj_withdrawn_id)

    @property
    def cut_id(self) -> int:
        """Id of the last trajectory the loop stopped before its end (a hold, an enable, a
        fault or a shutdown): reported done, but cut short."""
        return int(self.L.traj_cut_id)

    def mailbox(self) -> tuple[int, int] | None:
        """(id, start tick) of the trajectory waiting in the mailbox for its start tick, None
        when the mailbox is free."""
        L = self.L
        if L.pending_seq == L.applied_seq:
            return None
        return int(L.pending.id), int(L.pending.start_tick)

    # -- reading (loop -> owner)
    @property
    def tick(self) -> int:
        """Ticks run so far."""
        return int(self.L.tick)

    @property
    def t0_ns(self) -> int:
        """CLOCK_MONOTONIC (ns) of tick 0: tick k is due at t0_ns + k * period_ns."""
        return int(self.L.t0_ns)

    @property
    def period_ns(self) -> int:
        return int(self.L.period_ns)

    @property
    def state_code(self) -> State:
        return State(self.L.state)

    @property
    def rt_status(self) -> int:
        """PZ_RT_* bits of the real-time settings (known once the loop has ticked)."""
        return int(self.L.rt_status)

    @property
    def enable_refused(self) -> bool:
        """The controller refused the last enable's parameters (the loop stayed idle)."""
        return self.L.enable_status != lib.PZ_OK

    @property
    def params_refused(self) -> bool:
        """The controller refused the last parameters applied (the old ones stay)."""
        return self.L.params_status != lib.PZ_OK

    def progress(self) -> tuple[int, int, int, int]:
        """(playing trajectory id, its index, id of the last one done, its start tick)."""
        L = self.L
        return int(L.traj_id), int(L.traj_index), int(L.traj_done_id), int(L.active_start)

    # -- reading
    @property
    def on_target(self) -> bool:
        """The last tick was on target: closed loop, holding (no trajectory playing), |e|
        within the tolerance in force for its settle time."""
        return bool(self.L.on_target)

    @property
    def on_target_limits(self) -> tuple[float, float]:
        """The on-target tolerance (m) and settle time (s) in force: the last trajectory's
        own, else the configured ones."""
        return float(self.L.ont_tol_now), int(self.L.ont_settle_now) / self.cfg.rate

    # -- reading
    @property
    def voltage(self) -> float:
        """The output the loop wrote last, V."""
        return float(self.L.u)

    @property
    def seq(self) -> int:
        return lib.pz_loop_seq(self.L)

    def records(self, start: int, stop: int) -> np.ndarray:
        """Rows start..stop-1 of the ring (copied); start must still be in the ring."""
        cap = len(self.ring)
        if stop - start > cap:
            raise ValueError("records overwritten")
        idx = np.arange(start, stop) % cap
        return self.ring[idx].copy()

    def setpoint_state(self, at_tick: int, skip_mailbox: bool = False
                       ) -> tuple[float, float, float]:
        """The setpoint (m, m/s, m/s^2) the loop will have at `at_tick` if nothing changes:
        from the mailbox's trajectory once it has taken over (unless `skip_mailbox`: it is
        to be withdrawn), else the playing one's, else the held position."""
        L = self.L
        arrays = {tid: arrs for tid, arrs in self._keep if len(arrs[0])}
        box = None if skip_mailbox else self.mailbox()
        if box is not None and at_tick >= box[1] and box[0] in arrays:
            return _sample(arrays[box[0]], at_tick - box[1])
        tid = int(L.traj_id)
        if tid in arrays and L.traj_done_id != tid and at_tick >= L.active_start:
            return _sample(arrays[tid], at_tick - int(L.active_start))
        return float(L.x_hold), 0.0, 0.0

    def envelope_cuts(self) -> dict[str, int]:
        """Ticks at which the envelope (LoopConfig.envelope) cut the setpoint or the output:
        0 unless something upstream of the loop asked for more than the limits allow."""
        return {"setpoint_cuts": int(self.L.setpoint_cuts), "output_cuts": int(self.L.output_cuts)}

    @property
    def capacity(self) -> int:
        """Rows the telemetry ring holds."""
        return len(self.ring)

    def timing(self) -> dict[str, Any]:
        """Lateness of the wake-ups (period error) p50/p99/max in us, misses, compute max."""
        hist = np.frombuffer(ffi.buffer(self.L.hist), dtype=np.int64).copy()
        n = int(hist.sum())
        out: dict[str, Any] = {"ticks": n, "misses": int(self.L.misses),
                               "max_us": self.L.late_max_ns / 1e3,
                               "compute_max_us": self.L.compute_max_ns / 1e3,
                               "rt": {**rt_settings(self.L.rt_status),
                                      "others_off_cpu": self.others_off_cpu,
                                      "numpy_hugepages_off": self.numpy_hugepages_off,
                                      "keep_awake": self.keep_awake,
                                      "spin_us": self.L.spin_ns / 1e3}}
        if n:
            c = np.cumsum(hist)
            out["p50_us"] = float(np.searchsorted(c, 0.5 * n) + 0.5)
            out["p99_us"] = float(np.searchsorted(c, 0.99 * n) + 0.5)
        else:
            out["p50_us"] = out["p99_us"] = 0.0
        return out

    @property
    def state(self) -> str:
        return STATES[self.L.state]

    @property
    def fault(self) -> str | None:
        return FAULTS.get(self.L.fault, f"fault {self.L.fault}")
