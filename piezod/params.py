"""Model parameters, simulation options and controller gains, with validation.

All values are SI.  Files are TOML with a unit on every dimensional quantity; anything
unknown, unitless where a unit is due, or non-physical is rejected with the key named.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

from piezod.units import UnitError, parse_quantity
from piezod.errors import PiezodError

__all__ = [
    "ParamError",
    "Curve",
    "Hysteresis",
    "PrandtlIshlinskii",
    "HYSTERESIS_KINDS",
    "MAX_PI_OPERATORS",
    "ModelParams",
    "PlantOptions",
    "ControllerParams",
    "Preset",
    "PRESETS",
    "load_preset",
    "load_model_file",
    "model_from_dict",
    "controller_from_dict",
    "CONTROLLER_KINDS",
    "HYSTERESIS_MODES",
    "D_LINEAR",
    "MAX_DELAY_TICKS",
    "OPEN_OFFSET_RATE",
    "FILTER_MAX_FRACTION",
]

D_LINEAR = 38.5e-6 / 150.0   # m/V: the paper's d, 38.5 um over 150 V
MAX_DELAY_TICKS = 64         # the longest transport delay the plant models, ticks (PZ_MAX_DELAY)
MAX_PI_OPERATORS = 32        # play operators a Prandtl-Ishlinskii plant may have (PZ_PI_MAX)
# V/s: the open kind starts from the voltage applied and its offset to the feedforward
# goes to 0 at this rate (PZ_OPEN_OFFSET_RATE; docs/controller.md, "Laws")
OPEN_OFFSET_RATE = 10.0
# The C core refuses a filter at or above the loop's Nyquist frequency (filter_omega T >= pi,
# half the rate); the Python layer keeps this margin below it.
FILTER_MAX_FRACTION = 0.45   # of the loop rate


class ParamError(PiezodError, ValueError):
    """A parameter is missing, unknown, of the wrong unit or non-physical (the key is named)."""


@dataclass(frozen=True)
class Curve:
    """x = p1 u^3 + p2 u^2 + p3 u + p4 (m, u in V) on the drive range [u_min, u_max] (V)."""

    p1: float
    p2: float
    p3: float
    p4: float
    u_min: float = 0.0
    u_max: float = 150.0

    def slope(self, u: float) -> float:
        return 3 * self.p1 * u * u + 2 * self.p2 * u + self.p3

    def __call__(self, u: float) -> float:
        """x (m) at u (V); u may be a numpy array."""
        return ((self.p1 * u + self.p2) * u + self.p3) * u + self.p4

    def flattest(self) -> float:
        """The voltage (V) of the least slope on the drive range (an end, or the vertex)."""
        c = self
        return min((c.u_min, c.u_max) + ((-c.p2 / (3 * c.p1),) if c.p1 else ()),
                   key=lambda u: c.slope(u) if c.u_min <= u <= c.u_max else math.inf)

    def validate(self, where: str = "curve") -> None:
        if not self.u_min < self.u_max:
            raise ParamError(f"{where}.u_min must be below {where}.u_max")
        pts = [self.u_min, self.u_max]
        if self.p1 != 0.0:
            uv = -self.p2 / (3 * self.p1)
            if self.u_min < uv < self.u_max:
                pts.append(uv)
        bad = [u for u in pts if not self.slope(u) > 0.0]
        if bad:
            raise ParamError(
                f"{where}: not strictly increasing on {self.u_min:g}-{self.u_max:g} V "
                f"(slope {self.slope(bad[0]):.3g} m/V at {bad[0]:.4g} V)")


@dataclass(frozen=True)
class Hysteresis:
    """Bouc-Wen, eq. (2): alpha (1), beta and gamma (1/(V m^(n-1))), n (1), d (m/V)."""

    alpha: float
    beta: float
    gamma: float
    n: float = 1.0
    d: float = D_LINEAR

    def validate(self, where: str = "hysteresis") -> None:
        if not self.n >= 1.0:
            raise ParamError(f"{where}.n must be >= 1 (got {self.n:g})")
        if not self.d > 0.0:
            raise ParamError(f"{where}.d must be positive (got {self.d:g} m/V)")
        if not self.alpha >= 0.0:
            raise ParamError(f"{where}.alpha must be >= 0 (got {self.alpha:g})")
        if not self.beta + self.gamma > 0.0:
            raise ParamError(f"{where}: beta + gamma must be positive (the loop would not close)")

    kind: ClassVar[str] = "bouc-wen"

    def bound(self) -> float:
        """|h| never exceeds this (m) from h = 0, for n = 1 and a passive model."""
        return self.alpha * self.d / (self.beta + self.gamma)

    def scaled(self, factor: float) -> "Hysteresis":
        """The hysteresis of a plant whose displacement per volt is `factor` times this
        one's: d times factor (h scales with d for n = 1)."""
        return replace(self, d=self.d * factor)


@dataclass(frozen=True)
class PrandtlIshlinskii:
    """A plant-only hysteresis class, Prandtl-Ishlinskii: h = offset + sum_i weights[i] *
    stop_{thresholds[i]}[u] (m), u in V, and x is driven by curve(u) - h as with Bouc-Wen.

    The stop operator of threshold r (V) follows the input's changes and saturates at +-r:
    s <- min(max(s + du, -r), r); it is u - play_r[u], so the drive is a play-operator
    Prandtl-Ishlinskii model plus a memoryless cubic (the curve less (sum w) u), which a loop
    bent by a nonlinear curve needs.  thresholds are V, strictly ascending, >= 0; weights
    m/V; offset m.  Virgin (at rest, the start) every stop is at 0, h = offset.  The curve is
    the loop's average (h averages to 0 over the two branches away from the loop's ends).
    The model has return-point memory and the wiping-out property (a small dither leaves the
    loop as it is); the controller's nominal model is always Bouc-Wen, so this class is
    refused there."""

    thresholds: tuple[float, ...]
    weights: tuple[float, ...]
    offset: float = 0.0

    kind: ClassVar[str] = "prandtl-ishlinskii"

    def validate(self, where: str = "hysteresis") -> None:
        r, w = self.thresholds, self.weights
        if not 1 <= len(r) <= MAX_PI_OPERATORS:
            raise ParamError(f"{where}.thresholds: 1 to {MAX_PI_OPERATORS} operators "
                             f"(got {len(r)})")
        if len(w) != len(r):
            raise ParamError(f"{where}.weights: one per threshold ({len(r)}), got {len(w)}")
        for i, v in enumerate(r):
            if not (math.isfinite(v) and v >= 0.0):
                raise ParamError(f"{where}.thresholds[{i}] must be finite and >= 0 (got {v:g} V)")
            if i and not v > r[i - 1]:
                raise ParamError(f"{where}.thresholds must be strictly ascending "
                                 f"([{i - 1}] {r[i - 1]:g} V, [{i}] {v:g} V)")
        for i, v in enumerate(w):
            if not math.isfinite(v):
                raise ParamError(f"{where}.weights[{i}] is not finite")
        if not math.isfinite(self.offset):
            raise ParamError(f"{where}.offset is not finite")

    def steepest(self) -> float:
        """The most h can rise per volt (m/V): right after a reversal every stop moves, so
        the sum of the positive weights."""
        return sum(w for w in self.weights if w > 0.0)

    def scaled(self, factor: float) -> "PrandtlIshlinskii":
        """The same loop with `factor` times the displacement per volt (weights, offset)."""
        return replace(self, weights=tuple(w * factor for w in self.weights),
                       offset=self.offset * factor)


HYSTERESIS_KINDS = {"bouc-wen": Hysteresis, "prandtl-ishlinskii": PrandtlIshlinskii}


@dataclass(frozen=True)
class ModelParams:
    """Eq. (1) + (2): m (kg), b (N s/m), k (N/m), the curve and the hysteresis: Bouc-Wen
    (Hysteresis), or for a simulated plant only Prandtl-Ishlinskii (PrandtlIshlinskii, whose
    output replaces curve(u) - h; the curve is then its loop average and the drive range)."""

    name: str
    m: float
    b: float
    k: float
    curve: Curve
    hysteresis: Hysteresis | PrandtlIshlinskii
    description: str = ""

    @property
    def bouc_wen(self) -> bool:
        """True for a Bouc-Wen hysteresis (the only kind a controller's model may have)."""
        return isinstance(self.hysteresis, Hysteresis)

    def validate(self) -> None:
        for key in ("m", "b", "k"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0.0):
                raise ParamError(f"{key} must be positive and finite (got {v:g})")
        self.curve.validate()
        self.hysteresis.validate()
        hy, c = self.hysteresis, self.curve
        if isinstance(hy, PrandtlIshlinskii):
            # x = curve(u) - h must rise with u on every branch: h rises by up to the sum of
            # the positive weights per volt (right after a reversal); the curve must beat it
            umin = c.flattest()
            if not c.slope(umin) > hy.steepest():
                raise ParamError(
                    f"hysteresis.weights: the loop is not monotonic (after a reversal h rises "
                    f"by up to {hy.steepest():.4g} m/V, the sum of the positive weights, not "
                    f"below the curve's slope {c.slope(umin):.4g} m/V at {umin:.4g} V)")
            return
        if hy.n == 1.0:
            # x = curve(u) - h must rise with u on every branch: right after a reversal
            # dh/du reaches alpha d max(1, 2 beta/(beta + gamma)); the curve must beat it
            worst = hy.alpha * hy.d * max(1.0, 2 * hy.beta / (hy.beta + hy.gamma))
            umin = c.flattest()
            if not c.slope(umin) > worst:
                raise ParamError(
                    f"hysteresis: the loop is not monotonic (after a reversal dh/du reaches "
                    f"{worst:.3g} m/V, above the curve's slope {c.slope(umin):.3g} m/V at "
                    f"{umin:.4g} V); lower alpha or raise beta + gamma")

    @property
    def fastest_pole(self) -> float:
        """Magnitude (rad/s) of the faster pole of m s^2 + b s + k."""
        disc = self.b * self.b - 4 * self.m * self.k
        if disc <= 0:
            return math.sqrt(self.k / self.m)
        return (self.b + math.sqrt(disc)) / (2 * self.m)


@dataclass(frozen=True)
class PlantOptions:
    """What the simulated plant adds to the model: sensor noise (m RMS), quantisation of the
    sensor (m) and the DAC (V), a transport delay (ticks), creep (gain 1, time constant s),
    and perturbation forces (constant N; sine N at Hz).  substeps=None picks substeps
    so that each is at most a tenth of the fastest time constant."""

    noise_rms: float = 0.0
    sensor_lsb: float = 0.0
    dac_lsb: float = 0.0
    delay_ticks: int = 0
    substeps: int | None = None
    actuator_delay: float = 0.0      # ticks, a fraction allowed: added to delay_ticks
    sensor_delay: float = 0.0        # ticks: each sample is the position this long before
    creep_gain: float = 0.0
    creep_tau: float = 1.0
    p_const: float = 0.0
    p_amp: float = 0.0
    p_freq: float = 0.0

    @property
    def total_actuator_delay(self) -> float:
        """The command's transport delay, ticks: delay_ticks + actuator_delay."""
        return self.delay_ticks + self.actuator_delay

    def substeps_for(self, model: ModelParams, rate: float) -> int:
        if self.substeps is not None:
            return self.substeps
        return max(1, math.ceil(model.fastest_pole / (0.1 * rate)))

    def validate(self) -> None:
        for key in ("noise_rms", "sensor_lsb", "dac_lsb", "creep_gain", "p_freq"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                raise ParamError(f"{key} must be >= 0 (got {v:g})")
        if not 0 <= self.delay_ticks <= MAX_DELAY_TICKS:
            raise ParamError(f"delay_ticks must be 0..{MAX_DELAY_TICKS} (got {self.delay_ticks})")
        for key in ("actuator_delay", "sensor_delay"):
            v = getattr(self, key)
            if not (math.isfinite(v) and 0.0 <= v <= MAX_DELAY_TICKS):
                raise ParamError(f"{key} must be 0..{MAX_DELAY_TICKS} ticks (got {v:g})")
        if not self.total_actuator_delay <= MAX_DELAY_TICKS:
            raise ParamError(f"delay_ticks + actuator_delay must be at most {MAX_DELAY_TICKS} ticks "
                             f"(got {self.total_actuator_delay:g})")
        if self.creep_gain > 0 and not self.creep_tau > 0:
            raise ParamError("creep_tau must be positive when creep_gain is set")


CONTROLLER_KINDS = ("open", "pi", "smcpe", "smcpe-pid")
# how hysteresis_compensation takes the model's h (docs/controller.md)
HYSTERESIS_MODES = ("law", "reference")


@dataclass(frozen=True)
class ControllerParams:
    """Gains, in continuous-time units so that one set means the same at every rate.

    lambda1 (1/s) is lambda of the PD surface (6) or lambda1 of the PID surface (10);
    lambda2 (1/s^2); eta (V) the switching gain; delta (m/s) the boundary layer of (9);
    kp (V/m), ki (V/(m s)) the PI baseline; filter_hz (Hz) the bandwidth of the
    state-variable filter that gives x' and x'' and stands for the delay T of eq. (3);
    u_min, u_max (V) the output clamp; slew (V/s) the slew limit.
    hysteresis_mode: how hysteresis_compensation takes the model's h: "reference" (the
    default: h along the model's inverse of the reference, a known signal) or "law" (the
    paper's implicit solve along the applied voltage; docs/controller.md).  accel_filter_hz (Hz): a second
    position filter whose x'' the law takes in place of filter_hz's (0: filter_hz's own).
    """

    kind: str = "smcpe-pid"
    switching: str = "sat"
    hysteresis_compensation: bool = True
    lambda1: float = 450.0
    lambda2: float = 300.0
    eta: float = 5.0
    delta: float = 60e-6
    reach: float = 0.0
    kp: float = 0.0
    ki: float = 0.0
    filter_hz: float = 50.0
    u_min: float = 0.0
    u_max: float = 150.0
    slew: float = 1.0e4
    # the loop's delays (s): a sample's age when the law uses it, and from a tick to the
    # instant its voltage reaches the actuator; the predictor (a Smith predictor over the
    # nominal model) gives the law the position at that instant.  0, 0: no delay
    sensor_delay: float = 0.0
    actuator_delay: float = 0.0
    predictor: bool = True
    hysteresis_mode: str = "reference"
    accel_filter_hz: float = 0.0

    def validate(self) -> None:
        if self.kind not in CONTROLLER_KINDS:
            raise ParamError(f"kind must be one of {', '.join(CONTROLLER_KINDS)} (got {self.kind!r})")
        if self.switching not in ("sat", "sgn"):
            raise ParamError(f"switching must be 'sat' or 'sgn' (got {self.switching!r})")
        if self.kind in ("smcpe", "smcpe-pid"):
            if not self.lambda1 > 0:
                raise ParamError(f"lambda1 must be positive (got {self.lambda1:g} 1/s)")
            if self.kind == "smcpe-pid" and not self.lambda2 > 0:
                raise ParamError(
                    f"lambda2 must be positive so that s^2 + lambda1 s + lambda2 is Hurwitz "
                    f"(got {self.lambda2:g} 1/s^2)")
            if not self.eta >= 0:
                raise ParamError(f"eta must be >= 0 (got {self.eta:g} V)")
            if not self.delta > 0:
                raise ParamError(f"delta must be positive (got {self.delta:g} m/s)")
        for key in ("kp", "ki"):
            if not getattr(self, key) >= 0:
                raise ParamError(f"{key} must be >= 0")
        if not self.filter_hz > 0:
            raise ParamError(f"filter_hz must be positive (got {self.filter_hz:g} Hz)")
        # reaching faster than the estimator sees is a limit cycle (reach >= 500 1/s with
        # the 50 Hz filter at 1 kHz never settles a 1 um step): at most its bandwidth
        w = 2 * math.pi * self.filter_hz
        if not (math.isfinite(self.reach) and 0 <= self.reach <= w):
            raise ParamError(f"reach must be >= 0 and at most 2 pi filter_hz ({w:.4g} 1/s at "
                             f"{self.filter_hz:g} Hz) (got {self.reach:g} 1/s)")
        if self.hysteresis_mode not in HYSTERESIS_MODES:
            raise ParamError(f"hysteresis_mode must be one of {', '.join(HYSTERESIS_MODES)} "
                             f"(got {self.hysteresis_mode!r})")
        if not (math.isfinite(self.accel_filter_hz) and self.accel_filter_hz >= 0):
            raise ParamError(f"accel_filter_hz must be >= 0 Hz (0: filter_hz's x'') "
                             f"(got {self.accel_filter_hz:g} Hz)")
        if not self.u_min < self.u_max:
            raise ParamError("u_min must be below u_max")
        if not self.slew > 0:
            raise ParamError(f"slew must be positive (got {self.slew:g} V/s)")
        for key in ("sensor_delay", "actuator_delay"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                raise ParamError(f"{key} must be >= 0 s (got {v:g} s)")

    def check_rate(self, rate: float) -> None:
        self.validate()
        if not rate > 0:
            raise ParamError(f"rate must be positive (got {rate:g} Hz)")
        if not self.filter_hz < FILTER_MAX_FRACTION * rate:
            raise ParamError(
                f"filter_hz ({self.filter_hz:g} Hz) must be below {FILTER_MAX_FRACTION:g} x the "
                f"loop rate ({FILTER_MAX_FRACTION * rate:g} Hz at {rate:g} Hz)")
        if not self.accel_filter_hz < FILTER_MAX_FRACTION * rate:
            raise ParamError(
                f"accel_filter_hz ({self.accel_filter_hz:g} Hz) must be below "
                f"{FILTER_MAX_FRACTION:g} x the loop rate ({FILTER_MAX_FRACTION * rate:g} Hz "
                f"at {rate:g} Hz)")
        ticks = (self.sensor_delay + self.actuator_delay) * rate
        if not ticks <= MAX_DELAY_TICKS:
            raise ParamError(
                f"sensor_delay + actuator_delay ({(self.sensor_delay + self.actuator_delay) * 1e3:g} "
                f"ms) must be at most {MAX_DELAY_TICKS} ticks ({MAX_DELAY_TICKS / rate * 1e3:g} ms "
                f"at {rate:g} Hz); got {ticks:.3g} ticks")

    def with_(self, **kw: Any) -> "ControllerParams":
        return replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------- files

_MODEL_KEYS = {"m": "kg", "b": "N s/m", "k": "N/m"}
_CURVE_KEYS = {"p1": "m/V^3", "p2": "m/V^2", "p3": "m/V", "p4": "m", "u_min": "V", "u_max": "V"}
_HYST_KEYS = {"alpha": "1", "beta": "1/V", "gamma": "1/V", "n": "1", "d": "m/V"}
_PI_KEYS = {"thresholds": "V", "weights": "m/V"}


def _unknown(where: str, got: dict[str, Any], allowed: set[str]) -> None:
    extra = sorted(set(got) - allowed)
    if extra:
        import difflib

        hints = []
        for k in extra:
            close = difflib.get_close_matches(k, sorted(allowed), n=1)
            hints.append(f"{where}{k}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise ParamError("unknown key " + ", ".join(hints))


def _quantities(where: str, table: dict[str, Any], keys: dict[str, str]) -> dict[str, float]:
    out = {}
    for key, kind in keys.items():
        if key not in table:
            raise ParamError(f"missing key {where}{key} ({kind})")
        out[key] = parse_quantity_or_error(where + key, table[key], kind)
    return out


def parse_quantity_or_error(key: str, value: Any, kind: str) -> float:
    """parse_quantity with its UnitError turned into a ParamError."""
    try:
        return parse_quantity(key, value, kind)
    except UnitError as exc:
        raise ParamError(str(exc)) from None


def model_from_dict(d: dict[str, Any], name: str = "model", where: str = "") -> ModelParams:
    """A validated ModelParams from a TOML table (keys m, b, k, [curve], [hysteresis])."""
    _unknown(where, d, {"m", "b", "k", "curve", "hysteresis", "description", "name"})
    base = _quantities(where, d, _MODEL_KEYS)
    for sub in ("curve", "hysteresis"):
        if not isinstance(d.get(sub), dict):
            raise ParamError(f"missing table {where}{sub}")
    cd, hd = d["curve"], d["hysteresis"]
    _unknown(where + "curve.", cd, set(_CURVE_KEYS))
    curve = Curve(**_quantities(where + "curve.", cd, _CURVE_KEYS))
    kind = hd.get("kind", "bouc-wen")
    if not isinstance(kind, str) or kind not in HYSTERESIS_KINDS:
        raise ParamError(f"{where}hysteresis.kind must be one of "
                         f"{', '.join(map(repr, HYSTERESIS_KINDS))} (got {kind!r})")
    hyst: Hysteresis | PrandtlIshlinskii
    if kind == "prandtl-ishlinskii":
        hyst = _pi_from_dict(hd, where + "hysteresis.")
    else:
        hyst = _bw_from_dict(hd, where)
    m = ModelParams(name=str(d.get("name", name)), curve=curve, hysteresis=hyst,
                    description=str(d.get("description", "")), **base)
    try:
        m.validate()
    except ParamError as exc:
        raise ParamError(f"{where}{exc}") from None
    return m


def _quantity_list(key: str, value: Any, kind: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise ParamError(f"{key} must be an array of quantities like [\"1 {kind}\", ...]")
    return tuple(parse_quantity_or_error(f"{key}[{i}]", v, kind) for i, v in enumerate(value))


def _pi_from_dict(hd: dict[str, Any], where: str) -> PrandtlIshlinskii:
    """[hysteresis] with kind = "prandtl-ishlinskii": thresholds (V) and weights (m/V),
    arrays of one quantity per play operator, and offset (m, default 0 m)."""
    _unknown(where, hd, {"kind", "offset", *_PI_KEYS})
    lists = {}
    for key, unit in _PI_KEYS.items():
        if key not in hd:
            raise ParamError(f"missing key {where}{key} (an array, {unit})")
        lists[key] = _quantity_list(where + key, hd[key], unit)
    offset = parse_quantity_or_error(where + "offset", hd.get("offset", "0 m"), "m")
    return PrandtlIshlinskii(offset=offset, **lists)     # validated with its model


def _bw_from_dict(hd: dict[str, Any], where: str) -> Hysteresis:
    """[hysteresis] of the Bouc-Wen kind (kind = "bouc-wen", or no kind)."""
    hd = {k: v for k, v in hd.items() if k != "kind"}
    _unknown(where + "hysteresis.", hd, set(_HYST_KEYS))
    hkeys = dict(_HYST_KEYS)
    n = parse_quantity_or_error(where + "hysteresis.n", hd.get("n", 1), "1")
    if not n >= 1.0:
        raise ParamError(f"{where}hysteresis.n must be >= 1 (got {n:g})")
    if n != 1:
        # beta and gamma carry 1/(V m^(n-1)) for n != 1: given as plain SI numbers then
        hkeys["beta"] = hkeys["gamma"] = "1"
    return Hysteresis(**_quantities(where + "hysteresis.", hd, hkeys))


_CTRL_UNITS = {"lambda1": "1/s", "lambda2": "1/s^2", "eta": "V", "delta": "m/s", "reach": "1/s",
               "kp": "V/m",
               "ki": "V/(m s)", "filter_hz": "Hz", "u_min": "V", "u_max": "V", "slew": "V/s",
               "accel_filter_hz": "Hz"}


def controller_from_dict(d: dict[str, Any], base: ControllerParams | None = None,
                         where: str = "") -> ControllerParams:
    """ControllerParams from a TOML table; keys not given keep the values of `base`."""
    base = base or ControllerParams()
    _unknown(where, d, set(_CTRL_UNITS) | {"kind", "switching", "hysteresis_compensation",
                                           "hysteresis_mode"})
    kw: dict[str, Any] = {}
    for key, kind in _CTRL_UNITS.items():
        if key in d:
            kw[key] = parse_quantity_or_error(where + key, d[key], kind)
    for key in ("kind", "switching", "hysteresis_mode"):
        if key in d:
            if not isinstance(d[key], str):
                raise ParamError(f"{where}{key} must be a string")
            kw[key] = d[key]
    if "hysteresis_compensation" in d:
        if not isinstance(d["hysteresis_compensation"], bool):
            raise ParamError(f"{where}hysteresis_compensation must be true or false")
        kw["hysteresis_compensation"] = d["hysteresis_compensation"]
    cp = replace(base, **kw)
    try:
        cp.validate()
    except ParamError as exc:
        raise ParamError(f"{where}{exc}") from None
    return cp


@dataclass(frozen=True)
class Preset:
    """A plant and the nominal model its controller uses (equal for `paper`)."""

    name: str
    plant: ModelParams
    model: ModelParams
    description: str = ""
    gains: dict[str, ControllerParams] = field(default_factory=dict)


def _preset_from_toml(name: str, data: dict[str, Any]) -> Preset:
    _unknown("", data, {"description", "plant", "model", "gains"})
    if not isinstance(data.get("plant"), dict):
        raise ParamError("missing table plant")
    plant = model_from_dict(data["plant"], name=f"{name}-plant", where="plant.")
    model = (model_from_dict(data["model"], name=f"{name}-model", where="model.")
             if isinstance(data.get("model"), dict) else plant)
    if not model.bouc_wen:
        # the controller's law and predictor are written for Bouc-Wen only
        raise ParamError(
            "model.hysteresis.kind: the controller's nominal model must be Bouc-Wen "
            "(Prandtl-Ishlinskii is a plant class only)" if model is not plant else
            f"plant.hysteresis.kind is {plant.hysteresis.kind!r}: the preset needs a [model] "
            f"table with a Bouc-Wen hysteresis for the controller")
    from piezod.gains import DEFAULT_GAINS     # (it imports this module)

    gains: dict[str, ControllerParams] = {}
    for kind, table in (data.get("gains") or {}).items():
        if kind not in CONTROLLER_KINDS:
            raise ParamError(f"unknown key gains.{kind} (expected one of {', '.join(CONTROLLER_KINDS)})")
        # keys not given keep the kind's defaults (smcpe-pid's reach among them)
        gains[kind] = controller_from_dict(table, DEFAULT_GAINS[kind], where=f"gains.{kind}.")
    return Preset(name=name, plant=plant, model=model,
                  description=str(data.get("description", "")), gains=gains)


def load_model_file(path: str | Path) -> Preset:
    """A preset from a TOML file (a [plant] table, optional [model] and [gains.*])."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ParamError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ParamError(f"{path}: {exc.strerror}") from None
    try:
        return _preset_from_toml(path.stem, data)
    except ParamError as exc:
        raise ParamError(f"{path}: {exc}") from None


PRESETS = ("paper", "pk4fyc2", "pk4fyc2-pi")


def load_preset(name_or_path: str) -> Preset:
    """A built-in preset by name, or a model file by path."""
    if name_or_path in PRESETS:
        text = resources.files("piezod").joinpath(f"presets/{name_or_path}.toml").read_text()
        return _preset_from_toml(name_or_path, tomllib.loads(text))
    if not Path(name_or_path).exists():
        raise ParamError(f"{name_or_path}: not a preset ({', '.join(PRESETS)}) nor a model "
                         f"file (No such file or directory)")
    return load_model_file(name_or_path)
