"""The only importer of the cffi extension: typed wrappers over the C core.

Everything in SI units (metres, volts, seconds).  C status codes become exceptions; the
structs are allocated here once and passed to C, which never allocates.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from piezod._core import ffi, lib
from piezod.params import (CONTROLLER_KINDS, MAX_DELAY_TICKS, MAX_PI_OPERATORS,
                           OPEN_OFFSET_RATE, ControllerParams,
                           Curve, Hysteresis, ModelParams, ParamError, PlantOptions,
                           PrandtlIshlinskii)
from piezod.errors import PiezodError

__all__ = [
    "CoreError",
    "Kind",
    "Switching",
    "Flags",
    "curve_eval",
    "curve_slope",
    "curve_inverse",
    "bw_advance",
    "bw_tick",
    "pi_update",
    "rest_position",
    "run_isa",
    "TRACE_SIGNALS",
    "switching",
    "Plant",
    "Controller",
    "Trace",
    "run_closed_loop",
    "run_controller",
    "run_open_loop",
    "oscillation_trip",
]


class CoreError(PiezodError, ValueError):
    """The C core refused its arguments (it names no key: the Python layer checks first)."""


class Kind(IntEnum):
    OPEN = lib.PZ_CTRL_OPEN
    PI = lib.PZ_CTRL_PI
    SMCPE = lib.PZ_CTRL_SMCPE
    SMCPE_PID = lib.PZ_CTRL_SMCPE_PID


class Switching(IntEnum):
    SAT = lib.PZ_SW_SAT
    SGN = lib.PZ_SW_SGN


class Flags(IntEnum):
    SAT_HIGH = lib.PZ_FLAG_SAT_HIGH
    SAT_LOW = lib.PZ_FLAG_SAT_LOW
    SLEW = lib.PZ_FLAG_SLEW


KIND_NAMES = {"open": Kind.OPEN, "pi": Kind.PI, "smcpe": Kind.SMCPE, "smcpe-pid": Kind.SMCPE_PID}
# the Python layer's constants are the header's
if tuple(KIND_NAMES) != CONTROLLER_KINDS:
    raise ImportError(f"piezod.params.CONTROLLER_KINDS {CONTROLLER_KINDS} != the core's {tuple(KIND_NAMES)}")
if lib.PZ_MAX_DELAY != MAX_DELAY_TICKS:
    raise ImportError(f"piezod.params.MAX_DELAY_TICKS {MAX_DELAY_TICKS} != PZ_MAX_DELAY {lib.PZ_MAX_DELAY}")
if lib.PZ_PI_MAX != MAX_PI_OPERATORS:
    raise ImportError(f"piezod.params.MAX_PI_OPERATORS {MAX_PI_OPERATORS} != PZ_PI_MAX {lib.PZ_PI_MAX}")
if lib.PZ_OPEN_OFFSET_RATE != OPEN_OFFSET_RATE:
    raise ImportError(f"piezod.params.OPEN_OFFSET_RATE {OPEN_OFFSET_RATE} != "
                      f"PZ_OPEN_OFFSET_RATE {lib.PZ_OPEN_OFFSET_RATE}")


def _check(status: int, what: str) -> None:
    if status != lib.PZ_OK:
        raise CoreError(f"{what}: C core returned status {status}")


def _fill_curve(dst, c: Curve) -> None:
    dst.p1, dst.p2, dst.p3, dst.p4 = c.p1, c.p2, c.p3, c.p4
    dst.u_min, dst.u_max = c.u_min, c.u_max


def _fill_bw(dst, hy: Hysteresis) -> None:
    dst.alpha, dst.beta, dst.gamma, dst.n, dst.d = hy.alpha, hy.beta, hy.gamma, hy.n, hy.d


def _curve_struct(c: Curve):
    s = ffi.new("pz_curve *")
    _fill_curve(s, c)
    return s


def curve_eval(c: Curve, u: float) -> float:
    """Displacement (m) of the curve at voltage u (V)."""
    return lib.pz_curve_eval(_curve_struct(c), u)


def curve_slope(c: Curve, u: float) -> float:
    """Slope (m/V) of the curve at u (V)."""
    return lib.pz_curve_slope(_curve_struct(c), u)


def curve_inverse(c: Curve, x: float, strict: bool = True) -> float:
    """Voltage (V) whose curve value is x (m); outside the curve's image raises when strict."""
    st = ffi.new("int *")
    u = lib.pz_curve_inverse(_curve_struct(c), x, st)
    if strict and st[0] != lib.PZ_OK:
        lo, hi = curve_eval(c, c.u_min), curve_eval(c, c.u_max)
        raise CoreError(f"position {x:.6g} m is outside the curve's range [{lo:.6g}, {hi:.6g}] m")
    return u


def switching(kind: str, s: float, delta: float) -> float:
    """sgn(s), eq. (8), or sat(s/delta), eq. (9); s and delta in m/s."""
    return lib.pz_switching(int(Switching.SGN if kind == "sgn" else Switching.SAT), s, delta)


def bw_advance(hy: Hysteresis, h: float, du: float) -> float:
    """Bouc-Wen state h (m) after a monotonic input change du (V)."""
    s = ffi.new("pz_bw *")
    _fill_bw(s, hy)
    return lib.pz_bw_advance(s, h, du)


def bw_tick(hy: Hysteresis, h: float, du: float) -> float:
    """bw_advance as the plant's and the controller's ticks take it (their inline step for
    n = 1 and small steps, bw_advance for the rest): the same h (m) to rounding."""
    s = ffi.new("pz_bw *")
    _fill_bw(s, hy)
    return lib.pz_bw_tick(s, h, du)


def _fill_pi(dst, hy: PrandtlIshlinskii) -> None:
    dst.n = len(hy.thresholds)
    for i, (r, w) in enumerate(zip(hy.thresholds, hy.weights)):
        dst.r[i], dst.w[i] = r, w
    dst.offset = hy.offset


def _bouc_wen_only(model: ModelParams) -> None:
    """The controller's nominal model (its law, its predictor) is Bouc-Wen only."""
    if not model.bouc_wen:
        raise ParamError(f"model {model.name!r}: the controller's nominal model must be Bouc-Wen, "
                         f"not {model.hysteresis.kind!r} (a plant class only: give the "
                         f"controller the preset's [model])")


def pi_update(hy: PrandtlIshlinskii, s: np.ndarray, du: float) -> float:
    """The stop operators' outputs s (V, updated in place, a float64 array of one per
    threshold) after the input moves monotonically by du (V); returns h (m)."""
    if not (isinstance(s, np.ndarray) and s.dtype == np.float64 and s.flags.c_contiguous
            and s.shape == (len(hy.thresholds),)):
        raise CoreError(f"s must be a C-contiguous float64 array of {len(hy.thresholds)} states")
    st = ffi.new("pz_pi *")
    _fill_pi(st, hy)
    return lib.pz_pi_update(st, _ptr(s), du)


def rest_position(model: ModelParams, u: float, opts: PlantOptions | None = None) -> float:
    """Where the virgin plant rests at voltage u (V), m: curve(u) (1 + creep_gain) - h0 +
    p_const / k, h0 = 0 with Bouc-Wen and the offset with a PI hysteresis."""
    o = opts or PlantOptions()
    return lib.pz_plant_rest_position(_plant_params(model, o, 1.0), u)


def _plant_params(model: ModelParams, opts: PlantOptions, rate: float):
    p = ffi.new("pz_plant_params *")
    p.m, p.b, p.k = model.m, model.b, model.k
    _fill_curve(p.curve, model.curve)
    if isinstance(model.hysteresis, PrandtlIshlinskii):
        p.hyst_kind = lib.PZ_HYST_PI
        _fill_pi(p.pi, model.hysteresis)
    else:
        p.hyst_kind = lib.PZ_HYST_BW
        _fill_bw(p.bw, model.hysteresis)
    p.substeps = opts.substeps_for(model, rate)
    p.noise_rms = opts.noise_rms
    p.sensor_lsb = opts.sensor_lsb
    p.dac_lsb = opts.dac_lsb
    p.actuator_delay = opts.total_actuator_delay
    p.sensor_delay = opts.sensor_delay
    p.creep_gain = opts.creep_gain
    p.creep_tau = opts.creep_tau
    p.p_const = opts.p_const
    p.p_amp = opts.p_amp
    p.p_freq = opts.p_freq
    return p


class Plant:
    """Simulated actuator, eq. (1) + (2) with the cubic curve (or its Prandtl-Ishlinskii
    hysteresis in place of curve(u) - h), advanced one tick at a time.  It starts at rest in
    its virgin state at position x0 (m), or at voltage u0 (V) when that is given instead."""

    def __init__(self, model: ModelParams, opts: PlantOptions, rate: float,
                 x0: float | None = None, seed: int = 0, *, u0: float | None = None) -> None:
        self.model, self.opts, self.rate = model, opts, float(rate)
        self._params = _plant_params(model, opts, rate)
        _check(lib.pz_plant_check(self._params), "plant parameters")
        if (x0 is None) == (u0 is None):
            raise CoreError("Plant: give the start position x0 (m) or the rest voltage u0 (V)")
        if u0 is None:
            st = ffi.new("int *")
            u0 = lib.pz_plant_rest_voltage(self._params, x0, st)
            if st[0] != lib.PZ_OK:
                raise CoreError(f"start position {x0:.6g} m cannot be held at rest on this plant")
        self.struct = ffi.new("pz_plant *")
        _check(lib.pz_plant_init(self.struct, self._params, 1.0 / rate, u0, seed & (2**64 - 1)),
               "plant init")
        self.u0 = float(self.struct.u)   # the rest voltage it started at, V

    @property
    def u(self) -> float:
        """Voltage applied now, V."""
        return self.struct.u

    @property
    def x(self) -> float:
        return self.struct.x

    @property
    def h(self) -> float:
        """The plant's hysteresis, m: Bouc-Wen's h, or the stops' sum for a PI plant; the
        quasi-static position is curve(u) - h (no creep or force)."""
        return self.struct.h

    @property
    def t(self) -> float:
        return self.struct.t

    def measure(self) -> float:
        return lib.pz_plant_measure(self.struct)

    def quantize(self, u: float) -> float:
        return lib.pz_plant_quantize(self.struct, u)

    def step(self, u: float) -> None:
        lib.pz_plant_step(self.struct, u)


def _ctrl_params(cp: ControllerParams, model: ModelParams):
    _bouc_wen_only(model)
    p = ffi.new("pz_ctrl_params *")
    p.kind = int(KIND_NAMES[cp.kind])
    p.switching = int(Switching.SGN if cp.switching == "sgn" else Switching.SAT)
    p.hyst_comp = 1 if cp.hysteresis_compensation else 0
    p.m, p.b, p.k = model.m, model.b, model.k
    _fill_curve(p.curve, model.curve)
    _fill_bw(p.bw, model.hysteresis)
    p.lambda1, p.lambda2 = cp.lambda1, cp.lambda2
    p.eta, p.delta, p.reach = cp.eta, cp.delta, cp.reach
    p.kp, p.ki = cp.kp, cp.ki
    p.filter_omega = 2.0 * np.pi * cp.filter_hz
    p.u_min, p.u_max = cp.u_min, cp.u_max
    p.slew = cp.slew
    p.sensor_delay, p.actuator_delay = cp.sensor_delay, cp.actuator_delay
    p.predict = 1 if cp.predictor else 0
    p.hyst_mode = int(lib.PZ_HCOMP_REFERENCE if cp.hysteresis_mode == "reference"
                      else lib.PZ_HCOMP_LAW)
    p.accel_omega = 2.0 * np.pi * cp.accel_filter_hz
    return p


class Controller:
    """One of the paper's controllers on its nominal model, stepped once per tick."""

    def __init__(self, cp: ControllerParams, model: ModelParams, rate: float, x0: float,
                 u0: float) -> None:
        self.params, self.model, self.rate = cp, model, float(rate)
        cp.check_rate(rate)
        self._params = _ctrl_params(cp, model)
        self.struct = ffi.new("pz_ctrl *")
        _check(lib.pz_ctrl_init(self.struct, self._params, 1.0 / rate, x0, u0), "controller init")

    def step(self, x: float, xd: float, xd1: float, xd2: float) -> float:
        return lib.pz_ctrl_step(self.struct, x, xd, xd1, xd2)

    def set_applied(self, u: float) -> None:
        lib.pz_ctrl_set_applied(self.struct, u)

    def params_struct(self, cp: ControllerParams):
        """The C parameter struct for `cp` on this controller's model, checked at its rate."""
        cp.check_rate(self.rate)
        p = _ctrl_params(cp, self.model)
        _check(lib.pz_ctrl_check(p, 1.0 / self.rate), "controller parameters")
        return p

    def retune(self, cp: ControllerParams, x: float, xd: float) -> None:
        cp.check_rate(self.rate)
        p = _ctrl_params(cp, self.model)
        _check(lib.pz_ctrl_retune(self.struct, p, x, xd), "controller retune")
        self.params, self._params = cp, p

    @property
    def u(self) -> float:
        return self.struct.u

    @property
    def h(self) -> float:
        return self.struct.h

    @property
    def flags(self) -> int:
        return self.struct.flags


@dataclass
class Trace:
    """Every per-tick signal of a run: t (s), x, x_true, x_d, e, h (m), s (m/s), u (V), p_est (N)."""

    t: np.ndarray
    x: np.ndarray
    x_true: np.ndarray
    x_d: np.ndarray
    e: np.ndarray
    s: np.ndarray
    u: np.ndarray
    h: np.ndarray
    p_est: np.ndarray
    rate: float


def _ptr(a: np.ndarray):
    return ffi.cast("double *", ffi.from_buffer(a))


TRACE_SIGNALS = ("x", "x_true", "e", "s", "u", "h", "p_est")


def _out_rows(out: np.ndarray | None, names: tuple[str, ...], n: int) -> np.ndarray:
    """The caller's array for one row per signal, checked, or a new one."""
    shape = (len(names), n)
    if out is None:
        return np.empty(shape)
    if not (isinstance(out, np.ndarray) and out.dtype == np.float64 and out.shape == shape
            and out.flags.c_contiguous and out.flags.writeable):
        got = f"{out.dtype} {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
        raise CoreError(f"out must be a writeable C-contiguous float64 array of shape {shape} "
                         f"(one row per signal of {', '.join(names)}); got {got}")
    return out


def run_isa() -> str:
    """The build of the batch runner run_closed_loop takes by default on this CPU:
    "avx2+fma" or "baseline"."""
    return ffi.string(lib.pz_run_isa()).decode()


_RUNNERS = {"auto": "pz_run", "baseline": "pz_run_base"}


def run_closed_loop(plant: Plant, ctrl: Controller, xd: np.ndarray, xd1: np.ndarray,
                    xd2: np.ndarray, out: np.ndarray | None = None, isa: str = "auto"
                    ) -> Trace:
    """Run plant + controller over the reference arrays (m, m/s, m/s^2), all in C.  The
    signals are written into rows of `out`, a C-contiguous float64 array of shape
    (len(TRACE_SIGNALS), n) the caller may pass to reuse (a sweep of runs), else a new one;
    the Trace's arrays are its rows, so a later run into the same block overwrites them.
    Fresh memory costs a page fault per 4 kB as C first writes it, hence the reuse.
    isa="auto" takes the runner's AVX2 + FMA
    build where the CPU has them (run_isa()), "baseline" the build any x86-64 runs: their
    results agree but for the last bits, which FMA's single rounding changes."""
    if isa not in _RUNNERS:
        raise CoreError(f"isa must be one of {sorted(_RUNNERS)} (got {isa!r})")
    xd = np.ascontiguousarray(xd, dtype=np.float64)
    xd1 = np.ascontiguousarray(xd1, dtype=np.float64)
    xd2 = np.ascontiguousarray(xd2, dtype=np.float64)
    n = len(xd)
    if not (len(xd1) == n and len(xd2) == n):
        raise CoreError("x_d, x_d' and x_d'' must have the same length")
    bufs = dict(zip(TRACE_SIGNALS, _out_rows(out, TRACE_SIGNALS, n)))
    tr = ffi.new("pz_trace *")
    for k, a in bufs.items():
        setattr(tr, k, _ptr(a))
    t0 = plant.t
    run = getattr(lib, _RUNNERS[isa])
    _check(run(plant.struct, ctrl.struct, _ptr(xd), _ptr(xd1), _ptr(xd2), n, tr), "run")
    t = t0 + np.arange(n) / plant.rate
    return Trace(t=t, x_d=xd, rate=plant.rate, **bufs)


def run_controller(ctrl: Controller, x: np.ndarray, xd: np.ndarray, xd1: np.ndarray,
                   xd2: np.ndarray) -> np.ndarray:
    """Step the controller over recorded positions x (m) and references; voltages (V) out."""
    arrs = [np.ascontiguousarray(a, dtype=np.float64) for a in (x, xd, xd1, xd2)]
    n = len(arrs[0])
    if any(len(a) != n for a in arrs):
        raise CoreError("x, x_d, x_d' and x_d'' must have the same length")
    u = np.empty(n)
    _check(lib.pz_ctrl_run(ctrl.struct, *(_ptr(a) for a in arrs), n, _ptr(u)), "controller run")
    return u


def oscillation_trip(u: np.ndarray, e: np.ndarray, xd: np.ndarray, rate: float,
                     u_rms: float, e_rms: float, time: float, swings: int, u_lo: float,
                     u_hi: float) -> int | None:
    """The tick at which the loop's oscillation guard (pz_osc_step, the same C code) trips on
    a closed-loop run's output u (V), error e and setpoint xd (m), or None: the limits as
    piezod.loop_config.LoopConfig's osc_* (V, m, s, count), [u_lo, u_hi] the output range."""
    arrs = [np.ascontiguousarray(a, dtype=np.float64) for a in (u, e, xd)]
    n = len(arrs[0])
    if any(len(a) != n for a in arrs):
        raise CoreError("u, e and x_d must have the same length")
    lim = ffi.new("pz_osc_limits *", {"u_rms": u_rms, "e_rms": e_rms, "time": time,
                                      "swings": swings})
    i = lib.pz_osc_run(lim, 1.0 / rate, *(_ptr(a) for a in arrs), n, u_lo, u_hi)
    return None if i < 0 else int(i)


def run_open_loop(plant: Plant, u: np.ndarray, out: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply voltages u (V) tick by tick; returns measured x, true x and h (m), rows of
    `out` (shape (3, n), as for run_closed_loop) when the caller passes one."""
    u = np.ascontiguousarray(u, dtype=np.float64)
    n = len(u)
    xm, xt, h = _out_rows(out, ("x", "x_true", "h"), n)
    _check(lib.pz_run_open(plant.struct, _ptr(u), n, _ptr(xm), _ptr(xt), _ptr(h)), "open run")
    return xm, xt, h
