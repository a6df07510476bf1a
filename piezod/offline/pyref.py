"""Pure-Python reference implementation of the C core's equations.

Written separately from csrc/ (plain floats, no cffi) so the tests can check the C core's
whole trajectories against it, and `piezod bench core` can time the same controller step in
Python.  Same discretisation, same units (SI); slow by design.
"""

from __future__ import annotations

import math

import numpy as np

from piezod.params import (MAX_DELAY_TICKS, OPEN_OFFSET_RATE, ControllerParams, Hysteresis,
                           ModelParams, PlantOptions, PrandtlIshlinskii)

__all__ = ["bw_advance", "curve_inverse", "past_hermite", "Svf", "PyController", "PyPlant",
           "run", "play", "stop", "pi_h", "play_states"]

_MASK = (1 << 64) - 1
_RING = MAX_DELAY_TICKS + 2      # past ticks' states kept (PZ_MAX_DELAY + 2)


def past_hermite(xs, vs, head: int, T: float, age: float) -> float:
    """pz_past_hermite: the value `age` ticks before the newest of the ring xs (newest at
    head, derivatives vs per s), by cubic Hermite between the two ticks around it."""
    n = min(int(math.floor(age)), MAX_DELAY_TICKS)
    s = 1.0 - (age - n)              # 0 at the older end, 1 at the newer
    i1, i0 = (head - n) % _RING, (head - n - 1) % _RING
    s2 = s * s
    s3 = s2 * s
    return ((2 * s3 - 3 * s2 + 1) * xs[i0] + (s3 - 2 * s2 + s) * T * vs[i0] +
            (3 * s2 - 2 * s3) * xs[i1] + (s3 - s2) * T * vs[i1])


def bw_advance(hy: Hysteresis, h: float, du: float) -> float:
    """Eq. (2) over a monotonic input change du (V).  n = 1 solved in closed form, piece by
    piece on each side of h = 0; other n by RK4 in u with steps of at most 0.05 V."""
    if du == 0.0 or not math.isfinite(du):
        return h
    sig = 1.0 if du > 0 else -1.0
    if hy.n != 1.0:
        ns = min(100000, max(1, math.ceil(abs(du) / 0.05)))
        st = du / ns

        def f(hh: float) -> float:
            a = abs(hh)
            return hy.alpha * hy.d - hy.beta * sig * a ** (hy.n - 1) * hh - hy.gamma * a ** hy.n

        for _ in range(ns):
            k1 = f(h)
            k2 = f(h + 0.5 * st * k1)
            k3 = f(h + 0.5 * st * k2)
            k4 = f(h + st * k3)
            h += st * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        return h
    rest = abs(du)
    for _ in range(3):
        # on this side of zero: dh/du = alpha d - (beta sig + gamma sgn h) h ... in w = |du|
        upper = h > 0 or (h == 0 and sig > 0)
        c = hy.beta + (hy.gamma if upper else -hy.gamma) * sig
        a = sig * hy.alpha * hy.d
        if abs(c * rest) < 1e-12:
            hn = h + (a - c * h) * rest
        else:
            hn = a / c + (h - a / c) * math.exp(-c * rest)
        if h != 0 and hn != 0 and (hn > 0) != (h > 0):
            w0 = (-h / a) if abs(c * h) < 1e-300 else math.log1p(-c * h / a) / c
            if w0 < rest:
                rest -= max(w0, 0.0)
                h = 0.0
                continue
        return hn
    return h


# ---------------------------------------------------------------- Prandtl-Ishlinskii

def play(z: float, u: float, r: float) -> float:
    """The play (backlash) operator of threshold r (V): its state z (V) after the input
    moves monotonically to u (V).  z stays put while |u - z| <= r, else trails u by r."""
    if u - r > z:
        return u - r
    if u + r < z:
        return u + r
    return z


def stop(s: float, du: float, r: float) -> float:
    """The stop (elastic-plastic) operator of threshold r (V): its output s (V) after a
    monotonic input change du (V); s follows the input until it saturates at +-r.  With
    the matching start (s0 = u0 - z0) it is u - play[u]."""
    return min(max(s + du, -r), r)


def pi_h(hy: PrandtlIshlinskii, u: float, z) -> float:
    """The hysteresis h = offset + sum w_i (u - z_i) (m) of play states z (V) at input u
    (V): each u - z_i is the stop operator's output (written here from the play operator,
    while the C core steps stops, so that comparing the two checks the identity too)."""
    h = hy.offset
    for w, zi in zip(hy.weights, z):
        h += w * (u - zi)
    return h


def play_states(thresholds, u: np.ndarray, z0=None) -> np.ndarray:
    """The play operators' states (V), shape (len(u), len(thresholds)), over the input
    sequence u (V), each sample a monotonic move from the last; z0 the states before u[0]
    (default every operator at u[0], the virgin state).  Vectorised over the operators: the
    regressors of a fit."""
    r = np.asarray(thresholds, dtype=float)
    z = np.full(r.shape, float(u[0])) if z0 is None else np.array(z0, dtype=float)
    out = np.empty((len(u), len(r)))
    for i, ui in enumerate(np.asarray(u, dtype=float)):
        z = np.minimum(np.maximum(z, ui - r), ui + r)
        out[i] = z
    return out


def curve_inverse(c, x: float) -> float:
    """Bisection on the monotonic curve, clamped to the drive range (V)."""
    lo, hi = c.u_min, c.u_max
    if not x > c(lo):
        return lo
    if x >= c(hi):
        return hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if c(mid) > x:
            hi = mid
        else:
            lo = mid
        if hi - lo < 1e-13 * (1 + abs(mid)):
            break
    return 0.5 * (lo + hi)


def _inverse_ext(c, x: float) -> float:
    xlo, xhi = c(c.u_min), c(c.u_max)
    if x > xhi:
        return c.u_max + (x - xhi) / c.slope(c.u_max)
    if x < xlo:
        return c.u_min + (x - xlo) / c.slope(c.u_min)
    return curve_inverse(c, x)


class Svf:
    """Third-order Butterworth state-variable filter; exact ZOH step from eigenvectors."""

    def __init__(self, omega: float, T: float, y0: float) -> None:
        w = omega
        # balanced states (y, y'/w, y''/w^2): the matrix is w T times a constant one
        A = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [-1, -2, -2, 1], [0, 0, 0, 0]],
                     dtype=float) * (w * T)
        # diagonalisable (distinct poles 0, -w, -w(1 +- i sqrt 3)/2): expm = V e^D V^-1
        vals, vecs = np.linalg.eig(A)
        E = (vecs @ np.diag(np.exp(vals)) @ np.linalg.inv(vecs)).real
        sc = [1.0, w, w * w]
        self.P = [[float(E[i, j]) * sc[i] / sc[j] for j in range(3)] for i in range(3)]
        # a constant input is a fixed point: the input column follows from the first
        self.G = [(1.0 if i == 0 else 0.0) - self.P[i][0] for i in range(3)]
        self.z = [y0, 0.0, 0.0]

    def update(self, x: float) -> None:
        z, P, G = self.z, self.P, self.G
        self.z = [P[i][0] * z[0] + P[i][1] * z[1] + P[i][2] * z[2] + G[i] * x for i in range(3)]


class PyController:
    """The controller of csrc/piezod_ctrl.c, step for step, with its predictor over the
    nominal model when it is told the loop's delays (which needs scipy)."""

    def __init__(self, cp: ControllerParams, model: ModelParams, rate: float, x0: float,
                 u0: float) -> None:
        self.cp, self.mod, self.T = cp, model, 1.0 / rate
        self.u = min(max(u0, cp.u_min), cp.u_max)
        self.h = 0.0
        self.u_prev, self.h_prev, self.x_last = self.u, 0.0, x0
        om = 2 * math.pi * cp.filter_hz
        self.fx = Svf(om, self.T, x0)
        self.fv = Svf(om, self.T, model.curve(self.u))
        # the law's x'' from a second, slower position filter (accel_filter_hz > 0)
        self.fa = Svf(2 * math.pi * cp.accel_filter_hz, self.T, x0) if cp.accel_filter_hz else None
        # hysteresis_mode "reference": the model's inverse of the reference and its h
        self.ref_mode = cp.hysteresis_compensation and cp.hysteresis_mode == "reference"
        self.u_ref, self.h_ref, self.ref_seed = self.u, 0.0, True
        self.integ = self.u if cp.kind == "pi" else 0.0
        self.open_seed = True         # the open kind's first step takes its offset
        self.e = self.s = self.p_est = 0.0
        # the loop's delays in ticks; the next sample's age (set_age), < 0: ds_ticks
        self.ds_ticks = cp.sensor_delay / self.T
        self.da_ticks = cp.actuator_delay / self.T
        self.age = -1.0
        self.x_pred = x0
        # the predictor's model starts at rest at this voltage (model_init); it is built on
        # its first use (it needs scipy; nothing steps it before), which is the same
        self.model: PyPlant | None = None
        self._model_u0 = self.u

    def _model(self) -> "PyPlant":
        """The predictor's model (model_init): the nominal plant, one exact step a tick, no
        noise, creep, force or delay, at rest at the controller's first voltage, its past
        ring filled with that rest."""
        if self.model is None:
            self.model = PyPlant(self.mod, PlantOptions(substeps=1), 1.0 / self.T,
                                 self._model_u0)
        return self.model

    def set_age(self, age_s: float) -> None:
        """pz_ctrl_set_age: the age (s) of the sample the next step is given."""
        if math.isfinite(age_s) and age_s >= 0.0:
            a = age_s / self.T
            self.age = a if a < MAX_DELAY_TICKS else float(MAX_DELAY_TICKS)

    def _solve(self, w: float) -> float:
        c, hy = self.mod.curve, self.mod.hysteresis
        if not self.cp.hysteresis_compensation:
            return _inverse_ext(c, w)
        if self.ref_mode:             # the reference's h, a signal: no correction
            return _inverse_ext(c, w + self.h_ref)
        u0 = _inverse_ext(c, w + self.h)
        u0c = min(max(u0, c.u_min), c.u_max)
        # one Newton correction for how h moves on the way to u0
        return u0 + (bw_advance(hy, self.h, u0c - self.u) - self.h) / c.slope(u0c)

    def set_applied(self, u: float) -> None:
        """What was really applied (V): the model h is re-advanced from the last tick."""
        c = self.mod.curve
        u = min(max(u, c.u_min), c.u_max)
        if self.cp.hysteresis_compensation and not self.ref_mode:
            self.h = bw_advance(self.mod.hysteresis, self.h_prev, u - self.u_prev)
        self.u = u

    def _reference_h(self, xd: float, xd1: float, xd2: float) -> None:
        """The model's inverse of the reference one tick on: curve(u) - h(u) = x_d + (b/k)
        x_d' + (m/k) x_d'', with the law's one correction for h's move, h along it."""
        mod = self.mod
        c, hy = mod.curve, mod.hysteresis
        v = xd + mod.b / mod.k * xd1 + mod.m / mod.k * xd2
        lo, hi = self.cp.u_min, self.cp.u_max          # the output's range
        if self.ref_seed:             # the inverse starts where the reference is, h held
            self.u_ref = min(max(_inverse_ext(c, v + self.h_ref), lo), hi)
            self.ref_seed = False
            return
        u0 = _inverse_ext(c, v + self.h_ref)
        u0c = min(max(u0, lo), hi)
        u1 = u0 + (bw_advance(hy, self.h_ref, u0c - self.u_ref) - self.h_ref) / c.slope(u0c)
        u1 = min(max(u1, lo), hi)
        self.h_ref = bw_advance(hy, self.h_ref, u1 - self.u_ref)
        self.u_ref = u1

    def step(self, x: float, xd: float, xd1: float, xd2: float) -> float:
        cp, mod, T = self.cp, self.mod, self.T
        if not math.isfinite(x):
            x = self.fx.z[0]
        ds = self.age if self.age >= 0.0 else self.ds_ticks    # this sample's age, ticks
        self.age = -1.0
        delayed = ds > 0.0 or self.da_ticks > 0.0
        e_sample = 0.0
        if delayed:
            # reported: the sample against the reference at the sample's instant
            tau = -ds * T
            e_sample = x - (xd + tau * (xd1 + 0.5 * tau * xd2))
            if cp.predictor:
                # the model, stepped with the voltage applied over the tick that ended, is
                # at the instant this tick's voltage acts: the sample plus what the model
                # moved since the sample's instant, against the reference there
                m = self._model()
                m.step(self.u)
                m.remember()
                d = min(ds + self.da_ticks, float(MAX_DELAY_TICKS))
                x += m.x - past_hermite(m.past_x, m.past_v, m.past_head, T, d)
                ta = self.da_ticks * T
                xd += ta * (xd1 + 0.5 * ta * xd2)
                xd1 += ta * xd2
        self.x_pred = x
        xm = 0.5 * (x + self.x_last)
        self.fx.update(xm)
        self.x_last = x
        hin = self.h if cp.hysteresis_compensation else 0.0
        self.fv.update(mod.curve(self.u) - hin)
        xf, xf1, xf2 = self.fx.z
        if self.fa is not None:
            self.fa.update(xm)
        xa2 = self.fa.z[2] if self.fa is not None else xf2
        if self.ref_mode:
            self._reference_h(xd, xd1, xd2)
        e, e1 = x - xd, xf1 - xd1
        self.e = e_sample if delayed else e
        self.p_est = mod.m * xf2 + mod.b * xf1 + mod.k * xf - mod.k * self.fv.z[0]
        if cp.kind == "pi":
            self.s = 0.0
            u_raw = self.integ - cp.kp * e
        elif cp.kind in ("smcpe", "smcpe-pid"):
            if cp.kind == "smcpe":
                s = e1 + cp.lambda1 * e
                ad = xd2 - cp.lambda1 * e1
            else:
                s = e1 + cp.lambda1 * e + cp.lambda2 * self.integ
                ad = xd2 - cp.lambda1 * e1 - cp.lambda2 * e
            self.s = s
            if cp.switching == "sgn":
                sw = float(s > 0) - float(s < 0)
            else:
                sw = min(1.0, max(-1.0, s / cp.delta))
            if cp.reach > 0 and (cp.switching == "sgn" or abs(s) > cp.delta):
                # reaching beyond the boundary layer
                ad -= cp.reach * (s - math.copysign(cp.delta, s) if cp.switching == "sat" else s)
            w = xf + mod.b / mod.k * xf1 - self.p_est / mod.k + mod.m / mod.k * (ad + xf2 - xa2)
            u_raw = self._solve(w) - cp.eta * sw
        else:
            self.s = 0.0
            uff = self._solve(xd)
            if self.open_seed:         # from the voltage applied, the offset to 0 after
                self.integ, self.open_seed = self.u - uff, False
            else:
                r = OPEN_OFFSET_RATE * T
                self.integ -= min(max(self.integ, -r), r)
            u_raw = uff + self.integ
        du = cp.slew * T
        u = min(max(u_raw, self.u - du), self.u + du)
        u = min(max(u, cp.u_min), cp.u_max)
        clamped = u != u_raw
        deepens = clamped and ((u_raw > u and e < 0) or (u_raw < u and e > 0))
        if not deepens:
            if cp.kind == "pi":
                self.integ -= cp.ki * e * T
            elif cp.kind == "smcpe-pid":
                self.integ += e * T
        if cp.kind == "smcpe-pid" and cp.switching == "sat":
            lim = cp.delta / cp.lambda2     # no windup past the boundary layer
            self.integ = min(max(self.integ, -lim), lim)
        self.u_prev, self.h_prev = self.u, self.h
        if self.ref_mode:
            self.h = self.h_ref
        elif cp.hysteresis_compensation:
            self.h = bw_advance(mod.hysteresis, self.h, u - self.u)
        self.u = u
        return u


class PyPlant:
    """The plant of csrc/piezod_model.c: exact substeps with held inputs, the same seeded
    noise generator, the actuator delay (a fraction of a tick splits it in two exact steps)
    and the sensor delay (Hermite between past ticks).  A Prandtl-Ishlinskii hysteresis
    gives h from play operators (virgin at u0: h = offset).  Needs scipy (tests only)."""

    def __init__(self, model: ModelParams, opts: PlantOptions, rate: float, u0: float,
                 seed: int = 0) -> None:
        self.mod, self.o, self.T = model, opts, 1.0 / rate
        self.n = opts.substeps_for(model, rate)
        self.u = self.quantize(u0)
        xc = model.curve(self.u)
        self.h, self.creep = 0.0, xc
        self.x = xc * (1 + opts.creep_gain) + opts.p_const / model.k
        self.pi = model.hysteresis if isinstance(model.hysteresis, PrandtlIshlinskii) else None
        if self.pi is not None:
            self.z = [self.u] * len(self.pi.thresholds)     # virgin: every play at u0
            self.h = pi_h(self.pi, self.u, self.z)
            self.x -= self.h
        self.v, self.t = 0.0, 0.0
        self.delay = opts.total_actuator_delay          # ticks
        self.line = [self.u] * int(math.floor(self.delay))
        self.f = self.delay - math.floor(self.delay)    # the switch's place in the tick
        self.past_x = [self.x] * _RING                  # true x, v at past ticks
        self.past_v = [0.0] * _RING
        self.past_head = 0
        self._transition(model, opts)
        self.rng = (seed ^ 0x9E3779B97F4A7C15) & _MASK
        self._zig_init()

    def _transition(self, m: ModelParams, o: PlantOptions) -> None:
        """Exact step of one substep (scipy's Pade expm, not the C core's Taylor series)."""
        from scipy.linalg import expm

        it = 1.0 / o.creep_tau if o.creep_gain > 0 else 0.0
        A = np.zeros((6, 6))
        A[0, 1] = 1.0
        A[1, :] = [-m.k / m.m, -m.b / m.m, m.k * o.creep_gain / m.m, m.k / m.m, -m.k / m.m,
                   1.0 / m.m]
        A[2, 2], A[2, 3] = -it, it
        E = expm(A * (self.T / self.n))
        self.P = E[:3, :3].tolist()
        self.G = E[:3, 3:].tolist()
        # a fractional actuator delay: one exact step over each part of the tick
        self.seg = []
        if self.f > 0.0:
            for dt in (self.f * self.T, (1.0 - self.f) * self.T):
                E = expm(A * dt)
                self.seg.append((E[:3, :3].tolist(), E[:3, 3:].tolist()))

    def remember(self) -> None:
        """Push the true (x, v) of this tick into the past ring."""
        self.past_head = 0 if self.past_head == _RING - 1 else self.past_head + 1
        self.past_x[self.past_head] = self.x
        self.past_v[self.past_head] = self.v

    def quantize(self, u: float) -> float:
        """What the DAC makes of u (V): clamped to the drive range, rounded to its quantum."""
        c = self.mod.curve
        u = min(max(u, c.u_min), c.u_max)
        if self.o.dac_lsb > 0:
            u = c.u_min + round((u - c.u_min) / self.o.dac_lsb) * self.o.dac_lsb
        return min(max(u, c.u_min), c.u_max)

    def _next(self) -> int:
        self.rng = (self.rng + 0x9E3779B97F4A7C15) & _MASK
        z = self.rng
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        return z ^ (z >> 31)

    _ZIG_R, _ZIG_V = 3.442619855899, 9.91256303526217e-3

    def _zig_init(self) -> None:
        """The ziggurat's 128 layers of equal area under exp(-x^2/2) (Doornik, 2005)."""
        R, V = self._ZIG_R, self._ZIG_V
        f = math.exp(-0.5 * R * R)
        x = [V / f, R] + [0.0] * 127
        for i in range(2, 128):
            x[i] = math.sqrt(-2.0 * math.log(V / x[i - 1] + f))
            f = math.exp(-0.5 * x[i] * x[i])
        self.zig_x = x
        self.zig_r = [x[i + 1] / x[i] for i in range(128)]

    def _uniform01(self) -> float:
        return ((self._next() >> 11) + 1) * (1.0 / 9007199254740992.0)

    def _gauss(self) -> float:
        # the ziggurat method, as in the C plant
        X, Rt, R = self.zig_x, self.zig_r, self._ZIG_R
        while True:
            z = self._next()
            i = z & 0x7F
            u = (z >> 11) * (2.0 / 9007199254740992.0) - 1.0
            if abs(u) < Rt[i]:
                return u * X[i]
            if i == 0:
                while True:
                    x = math.log(self._uniform01()) / R
                    y = math.log(self._uniform01())
                    if not -2.0 * y < x * x:
                        return x - R if u < 0.0 else R - x
            x = u * X[i]
            f0 = math.exp(-0.5 * (X[i] * X[i] - x * x))
            f1 = math.exp(-0.5 * (X[i + 1] * X[i + 1] - x * x))
            if f1 + self._uniform01() * (f0 - f1) < 1.0:
                return x

    def measure(self) -> float:
        if self.o.sensor_delay > 0:
            y = past_hermite(self.past_x, self.past_v, self.past_head, self.T,
                             self.o.sensor_delay)
        else:
            y = self.x
        if self.o.noise_rms > 0:
            y += self.o.noise_rms * self._gauss()
        if self.o.sensor_lsb > 0:
            y = round(y / self.o.sensor_lsb) * self.o.sensor_lsb
        return y

    def _part(self, P, G, t_mid: float) -> None:
        """One exact step of the linear states under the held inputs, force at t_mid."""
        o = self.o
        force = o.p_const
        if o.p_amp != 0.0:
            force += o.p_amp * math.sin(2 * math.pi * o.p_freq * t_mid)
        drive, h = self.mod.curve(self.u), self.h
        x, v, z = self.x, self.v, self.creep
        self.x, self.v, self.creep = (
            P[i][0] * x + P[i][1] * v + P[i][2] * z + G[i][0] * drive + G[i][1] * h +
            G[i][2] * force for i in range(3))

    def _hyst_to(self, u: float) -> float:
        """h (m) after the held voltage jumps from self.u to u (V)."""
        if self.pi is None:
            return bw_advance(self.mod.hysteresis, self.h, u - self.u)
        self.z = [play(z, u, r) for z, r in zip(self.z, self.pi.thresholds)]
        return pi_h(self.pi, u, self.z)

    def step(self, u_cmd: float) -> None:
        o, m = self.o, self.mod
        self.line.append(u_cmd if math.isfinite(u_cmd) else self.u)
        u_in = self.line.pop(0)
        if self.f > 0.0:
            # the voltage before holds for f of the tick, then the delayed command
            (P1, G1), (P2, G2) = self.seg
            self._part(P1, G1, self.t + 0.5 * self.f * self.T)
            u = self.quantize(u_in)
            self.h = self._hyst_to(u)
            self.u = u
            self._part(P2, G2, self.t + (self.f + 0.5 * (1.0 - self.f)) * self.T)
            self.t += self.T
            if o.sensor_delay > 0:
                self.remember()
            return
        u = self.quantize(u_in)
        self.h = self._hyst_to(u)
        self.u = u
        drive = m.curve(u)
        dt = self.T / self.n
        s = [self.x, self.v, self.creep]
        for i in range(self.n):
            force = o.p_const
            if o.p_amp:
                force += o.p_amp * math.sin(2 * math.pi * o.p_freq * (self.t + (i + 0.5) * dt))
            q = (drive, self.h, force)
            s = [sum(pr[j] * s[j] + gr[j] * q[j] for j in range(3))
                 for pr, gr in zip(self.P, self.G)]
        self.x, self.v, self.creep = s
        self.t += self.T
        if o.sensor_delay > 0:
            self.remember()


def run(plant: PyPlant, ctrl: PyController, xd, xd1, xd2) -> dict[str, np.ndarray]:
    """The batch runner's loop (pz_run) in Python: returns x, x_true, e, s, u, h, p_est."""
    out: dict[str, list[float]] = {k: [] for k in ("x", "x_true", "e", "s", "u", "h", "p_est")}
    for i in range(len(xd)):
        y = plant.measure()
        u = ctrl.step(y, float(xd[i]), float(xd1[i]), float(xd2[i]))
        uq = plant.quantize(u)
        if uq != u:
            ctrl.set_applied(uq)
            u = ctrl.u
        out["x"].append(y)
        out["x_true"].append(plant.x)
        out["e"].append(ctrl.e)
        out["s"].append(ctrl.s)
        out["u"].append(u)
        out["h"].append(ctrl.h)
        out["p_est"].append(ctrl.p_est)
        plant.step(u)
    return {k: np.array(v) for k, v in out.items()}
