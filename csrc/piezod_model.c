/* Curve, Bouc-Wen integrator, state-variable filter and the simulated plant. */
#include <math.h>
#include <stddef.h>
#include "piezod_core.h"
#include "piezod_inline.h"

/* ---------------------------------------------------------------- curve */

double pz_curve_eval(const pz_curve *c, double u)
{
    return ((c->p1 * u + c->p2) * u + c->p3) * u + c->p4;
}

double pz_curve_slope(const pz_curve *c, double u)
{
    return (3.0 * c->p1 * u + 2.0 * c->p2) * u + c->p3;
}

int pz_curve_check(const pz_curve *c)
{
    if (!(isfinite(c->p1) && isfinite(c->p2) && isfinite(c->p3) && isfinite(c->p4)))
        return PZ_EINVAL;
    if (!(isfinite(c->u_min) && isfinite(c->u_max) && c->u_min < c->u_max))
        return PZ_EINVAL;
    /* the slope is a quadratic: its minimum on the range is at an end or at its vertex */
    if (pz_curve_slope(c, c->u_min) <= 0.0 || pz_curve_slope(c, c->u_max) <= 0.0)
        return PZ_EINVAL;
    if (c->p1 != 0.0) {
        double uv = -c->p2 / (3.0 * c->p1);
        if (uv > c->u_min && uv < c->u_max && pz_curve_slope(c, uv) <= 0.0)
            return PZ_EINVAL;
    }
    return PZ_OK;
}

/* safeguarded Newton on [lo, hi] from the guess u: the curve is monotonic there */
static double inverse_newton(const pz_curve *c, double x, double lo, double hi, double u)
{
    for (int i = 0; i < 60; i++) {
        double f = pz_curve_eval(c, u) - x;
        if (fabs(f) <= 1e-16)   /* 0.1 fm: ~1 nV on the flattest slope */
            break;
        if (f > 0.0)
            hi = u;
        else
            lo = u;
        double un = u - f / pz_curve_slope(c, u);
        if (!(un >= lo && un <= hi))
            un = 0.5 * (lo + hi);
        if (fabs(un - u) <= 1e-13 * (1.0 + fabs(u))) {
            u = un;
            break;
        }
        u = un;
    }
    return u;
}

double pz_curve_inverse_near(const pz_curve *c, double x, double guess, int *status)
{
    double lo = c->u_min, hi = c->u_max;
    double xlo = pz_curve_eval(c, lo), xhi = pz_curve_eval(c, hi);
    if (status)
        *status = PZ_OK;
    if (!(x > xlo)) {           /* also catches NaN: the safe end */
        if (status && !(x == xlo))
            *status = PZ_ERANGE;
        return lo;
    }
    if (x >= xhi) {
        if (status && x > xhi)
            *status = PZ_ERANGE;
        return hi;
    }
    if (!(guess > lo && guess < hi))
        guess = lo + (hi - lo) * (x - xlo) / (xhi - xlo);
    return inverse_newton(c, x, lo, hi, guess);
}

double pz_curve_inverse(const pz_curve *c, double x, int *status)
{
    return pz_curve_inverse_near(c, x, NAN, status);
}

/* ---------------------------------------------------------------- Bouc-Wen */

/* (1 - exp(-c w)) / c, with its limit w at c = 0.  For |x| = |c w| < 0.05 (every per-tick
 * step of the drive: millivolts to a volt) the Taylor series to x^8, whose remainder
 * x^9/10! is below 6e-19 relative, evaluated by Estrin's scheme so that its dependency chain
 * is three multiplies deep; one branch, taken the same way tick after tick. */
static double one_minus_exp_over(double c, double w)
{
    double x = c * w;
    if (fabs(x) < 0.05) {
        double x2 = x * x, x4 = x2 * x2;
        /* multiplied by reciprocals: x / 24 would be a division (exact rounding) */
        return w * (((1.0 - x * 0.5) + x2 * (1.0 / 6 - x * (1.0 / 24))) +
                    x4 * (((1.0 / 120 - x * (1.0 / 720)) +
                           x2 * (1.0 / 5040 - x * (1.0 / 40320))) +
                          x4 * (1.0 / 362880)));
    }
    return -expm1(-x) / c;
}

/* n = 1: dh/du = a d - c h on each side of h = 0, with c = beta*sgn(du) +/- gamma */
static double bw_advance_n1(const pz_bw *p, double h, double du)
{
    double ad = p->alpha * p->d;
    /* du != 0 here.  Its sign is no branch: under sensor noise the drive's step changes
     * sign on most ticks, so a branch on it would be mispredicted about half the time */
    double sig = copysign(1.0, du);
    double w = fabs(du);                  /* progress along u, V */
    for (int pass = 0; pass < 3 && w > 0.0; pass++) {
        int pos = h > 0.0 || (h == 0.0 && ad * sig > 0.0);
        double c = p->beta + (pos ? p->gamma : -p->gamma) * sig;
        /* along the progress w = |u - u0|: dh/dw = A - C h, solved exactly */
        double A = sig * ad, C = c;
        double hn = h + (A - C * h) * one_minus_exp_over(C, w);
        if (h != 0.0 && (hn > 0.0) != (h > 0.0) && hn != 0.0) {
            /* crossed h = 0: find the progress w0 at which it did, then go on */
            /* exp(-C w0) = A / (A - C h0), i.e. w0 = log1p(-C h0 / A) / C */
            double w0 = (fabs(C * h) < 1e-300) ? -h / A : log1p(-C * h / A) / C;
            if (!(w0 < w))
                return hn;
            if (!(w0 > 0.0))
                w0 = 0.0;   /* h0 was a rounding away from zero: cross at once */
            w -= w0;
            h = 0.0;
            continue;
        }
        return hn;
    }
    return h;
}

static double bw_rate(const pz_bw *p, double h, double sig)
{
    /* dh/du = a d - beta sgn(du) |h|^(n-1) h - gamma |h|^n */
    double ah = fabs(h);
    double hn1 = pow(ah, p->n - 1.0);
    return p->alpha * p->d - p->beta * sig * hn1 * h - p->gamma * hn1 * ah;
}

/* cold: the ticks take pz_bw_step's inline path and come here only for the rare steps (h
 * crossing 0, large steps, n != 1); so marked, the compiler lays their calls out of the
 * hot path */
__attribute__((cold)) double pz_bw_advance(const pz_bw *p, double h, double du)
{
    if (du == 0.0 || !isfinite(du))
        return h;
    if (p->n == 1.0)
        return bw_advance_n1(p, h, du);
    /* general n: RK4 in u with substeps no larger than 0.05 V */
    double sig = du > 0.0 ? 1.0 : -1.0;
    int ns = (int)ceil(fabs(du) / 0.05);
    if (ns < 1)
        ns = 1;
    if (ns > 100000)
        ns = 100000;
    double step = du / ns;
    for (int i = 0; i < ns; i++) {
        double k1 = bw_rate(p, h, sig);
        double k2 = bw_rate(p, h + 0.5 * step * k1, sig);
        double k3 = bw_rate(p, h + 0.5 * step * k2, sig);
        double k4 = bw_rate(p, h + step * k3, sig);
        h += step * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0;
    }
    return h;
}

double pz_bw_tick(const pz_bw *p, double h, double du)
{
    return pz_bw_step(p, h, du);
}

/* ---------------------------------------------------------------- Prandtl-Ishlinskii */

int pz_pi_check(const pz_pi *p)
{
    if (p->n < 1 || p->n > PZ_PI_MAX || !isfinite(p->offset))
        return PZ_EINVAL;
    for (int i = 0; i < p->n; i++) {
        if (!(isfinite(p->r[i]) && p->r[i] >= 0.0 && isfinite(p->w[i])))
            return PZ_EINVAL;
        if (i > 0 && !(p->r[i] > p->r[i - 1]))
            return PZ_EINVAL;
    }
    return PZ_OK;
}

double pz_pi_output(const pz_pi *p, const double *s)
{
    double h = p->offset;
    for (int i = 0; i < p->n; i++)
        h += p->w[i] * s[i];
    return h;
}

double pz_pi_update(const pz_pi *p, double *s, double du)
{
    /* the stop operator: s follows the input until it saturates at +-r; a monotonic move
     * however large gives the same as any path of small steps along it */
    for (int i = 0; i < p->n; i++) {
        double si = s[i] + du, r = p->r[i];
        s[i] = si > r ? r : (si < -r ? -r : si);
    }
    return pz_pi_output(p, s);
}

/* ---------------------------------------------------------------- filter */

/* E = expm(M) for an n x n M (n <= 6, row-major) by scaling and squaring with a Taylor
 * series; used at configuration time only. */
static void expm_n(int n, const double *M, double *E)
{
    double norm = 0.0;
    for (int i = 0; i < n; i++) {
        double r = 0.0;
        for (int j = 0; j < n; j++)
            r += fabs(M[n * i + j]);
        if (r > norm)
            norm = r;
    }
    int sq = 0;
    double scale = 1.0;
    while (norm * scale > 0.25 && sq < 60) {
        scale *= 0.5;
        sq++;
    }
    double A[36], term[36], tmp[36];
    for (int i = 0; i < n * n; i++) {
        A[i] = M[i] * scale;
        E[i] = (i % (n + 1) == 0) ? 1.0 : 0.0;
        term[i] = E[i];
    }
    for (int kterm = 1; kterm <= 14; kterm++) {
        for (int i = 0; i < n; i++)
            for (int j = 0; j < n; j++) {
                double s = 0.0;
                for (int l = 0; l < n; l++)
                    s += term[n * i + l] * A[n * l + j];
                tmp[n * i + j] = s / kterm;
            }
        for (int i = 0; i < n * n; i++) {
            term[i] = tmp[i];
            E[i] += term[i];
        }
    }
    for (int q = 0; q < sq; q++) {
        for (int i = 0; i < n; i++)
            for (int j = 0; j < n; j++) {
                double s = 0.0;
                for (int l = 0; l < n; l++)
                    s += E[n * i + l] * E[n * l + j];
                tmp[n * i + j] = s;
            }
        for (int i = 0; i < n * n; i++)
            E[i] = tmp[i];
    }
}

int pz_svf_init(pz_svf *f, double omega, double T, double y0)
{
    if (!(omega > 0.0 && isfinite(omega) && T > 0.0 && isfinite(T)))
        return PZ_EINVAL;
    /* y''' = w^3 (x - y) - 2 w^2 y' - 2 w y''  (Butterworth, third order), augmented with
     * the held input so one matrix exponential gives the exact zero-order-hold step.  The
     * exponential is taken in the balanced states (y, y'/w, y''/w^2), whose matrix is w T
     * times a constant one, and scaled back; the input column is then set from the first
     * column so that a constant input is a fixed point to the last bit. */
    double w = omega, wT = omega * T;
    double M[16] = {
        0, wT, 0, 0,
        0, 0, wT, 0,
        -wT, -2 * wT, -2 * wT, wT,
        0, 0, 0, 0,
    };
    double E[16];
    expm_n(4, M, E);
    double sc[3] = {1.0, w, w * w};
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++)
            f->phi[3 * i + j] = E[4 * i + j] * sc[i] / sc[j];
        f->gam[i] = (i == 0 ? 1.0 : 0.0) - f->phi[3 * i];
    }
    f->z[0] = y0;
    f->z[1] = 0.0;
    f->z[2] = 0.0;
    return PZ_OK;
}

void pz_svf_update(pz_svf *f, double input)
{
    double z0 = f->z[0], z1 = f->z[1], z2 = f->z[2];
    const double *P = f->phi;
    f->z[0] = P[0] * z0 + P[1] * z1 + P[2] * z2 + f->gam[0] * input;
    f->z[1] = P[3] * z0 + P[4] * z1 + P[5] * z2 + f->gam[1] * input;
    f->z[2] = P[6] * z0 + P[7] * z1 + P[8] * z2 + f->gam[2] * input;
}

/* ---------------------------------------------------------------- plant */

static int pos_finite(double v) { return isfinite(v) && v > 0.0; }
static int nonneg_finite(double v) { return isfinite(v) && v >= 0.0; }

int pz_model_check(double m, double b, double k, const pz_curve *curve, const pz_bw *bw)
{
    if (!(pos_finite(m) && pos_finite(b) && pos_finite(k)))
        return PZ_EINVAL;
    if (pz_curve_check(curve) != PZ_OK)
        return PZ_EINVAL;
    if (!(bw->n >= 1.0 && isfinite(bw->alpha) && isfinite(bw->beta) && isfinite(bw->gamma) &&
          pos_finite(bw->d)))
        return PZ_EINVAL;
    return PZ_OK;
}

int pz_plant_check(const pz_plant_params *p)
{
    if (p->hyst_kind == PZ_HYST_PI) {
        /* the Bouc-Wen fields are unused: m, b, k, the curve (drive range, loop average)
         * and the operators */
        if (!(pos_finite(p->m) && pos_finite(p->b) && pos_finite(p->k)) ||
            pz_curve_check(&p->curve) != PZ_OK || pz_pi_check(&p->pi) != PZ_OK)
            return PZ_EINVAL;
    } else if (p->hyst_kind != PZ_HYST_BW ||
               pz_model_check(p->m, p->b, p->k, &p->curve, &p->bw) != PZ_OK) {
        return PZ_EINVAL;
    }
    if (p->substeps < 1 || p->substeps > 10000)
        return PZ_EINVAL;
    if (!(nonneg_finite(p->noise_rms) && nonneg_finite(p->sensor_lsb) &&
          nonneg_finite(p->dac_lsb)))
        return PZ_EINVAL;
    if (!(nonneg_finite(p->actuator_delay) && p->actuator_delay <= PZ_MAX_DELAY &&
          nonneg_finite(p->sensor_delay) && p->sensor_delay <= PZ_MAX_DELAY))
        return PZ_EINVAL;
    if (!(nonneg_finite(p->creep_gain) && (p->creep_gain == 0.0 || pos_finite(p->creep_tau))))
        return PZ_EINVAL;
    if (!(isfinite(p->p_const) && isfinite(p->p_amp) && nonneg_finite(p->p_freq)))
        return PZ_EINVAL;
    return PZ_OK;
}

double pz_plant_rest_voltage(const pz_plant_params *p, double x, int *status)
{
    if (p->hyst_kind == PZ_HYST_PI) {
        /* virgin, every stop at 0: k x = k (curve(u) (1 + creep_gain) - offset) + p_const */
        double target = (x - p->p_const / p->k + p->pi.offset) / (1.0 + p->creep_gain);
        return pz_curve_inverse(&p->curve, target, status);
    }
    /* at rest with h = 0: k x = k curve(u) (1 + creep_gain) + p_const */
    double target = (x - p->p_const / p->k) / (1.0 + p->creep_gain);
    return pz_curve_inverse(&p->curve, target, status);
}

static double clampd(double v, double lo, double hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

double pz_plant_rest_position(const pz_plant_params *p, double u)
{
    u = clampd(u, p->curve.u_min, p->curve.u_max);
    double h = p->hyst_kind == PZ_HYST_PI ? p->pi.offset : 0.0;   /* virgin */
    return pz_curve_eval(&p->curve, u) * (1.0 + p->creep_gain) - h + p->p_const / p->k;
}

double pz_plant_quantize(const pz_plant *pl, double u)
{
    u = clampd(u, pl->p.curve.u_min, pl->p.curve.u_max);
    if (pl->p.dac_lsb > 0.0)
        u = pl->p.curve.u_min + nearbyint((u - pl->p.curve.u_min) / pl->p.dac_lsb) * pl->p.dac_lsb;
    return clampd(u, pl->p.curve.u_min, pl->p.curve.u_max);
}

/* Exact zero-order-hold step of one substep for the linear states s = (x, v, creep) under
 * held inputs q = (curve(u), h, force):
 *   x' = v,  v' = (k (curve - h) + force + k c creep - b v - k x) / m,
 *   creep' = (curve - creep) / tau  (0 without creep).                                  */
static void transition(const pz_plant *pl, double dt, double *phi, double *gam)
{
    const pz_plant_params *p = &pl->p;
    double it = p->creep_gain > 0.0 ? 1.0 / p->creep_tau : 0.0;
    double M[36] = {
        0, 1, 0, 0, 0, 0,
        -p->k / p->m, -p->b / p->m, p->k * p->creep_gain / p->m, p->k / p->m, -p->k / p->m,
        1.0 / p->m,
        0, 0, -it, it, 0, 0,
        0, 0, 0, 0, 0, 0,
        0, 0, 0, 0, 0, 0,
        0, 0, 0, 0, 0, 0,
    };
    for (int i = 0; i < 36; i++)
        M[i] *= dt;
    double E[36];
    expm_n(6, M, E);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            phi[3 * i + j] = E[6 * i + j];
            gam[3 * i + j] = E[6 * i + 3 + j];
        }
}

/* the fraction of a tick into it at which a delayed command takes over, 0 = at its start */
static double delay_fraction(const pz_plant_params *p)
{
    return p->actuator_delay - floor(p->actuator_delay);
}

static void plant_transition(pz_plant *pl)
{
    transition(pl, pl->T / pl->p.substeps, pl->phi, pl->gam);
    pl->delay_n = (int)floor(pl->p.actuator_delay);
    pl->delay_f = delay_fraction(&pl->p);
    double f = pl->delay_f;
    if (f > 0.0) {
        transition(pl, f * pl->T, pl->seg_phi, pl->seg_gam);
        transition(pl, (1.0 - f) * pl->T, pl->seg_phi + 9, pl->seg_gam + 9);
    }
}

void pz_plant_remember(pz_plant *pl)
{
    pl->past_head = pl->past_head == PZ_MAX_DELAY + 1 ? 0 : pl->past_head + 1;
    pl->past_x[pl->past_head] = pl->x;
    pl->past_v[pl->past_head] = pl->v;
}

double pz_past_hermite(const double *xs, const double *vs, int head, double T, double age)
{
    /* the interval [t - (n + 1) T, t - n T] that holds t - age T, and where in it */
    if (!(age >= 0.0))
        age = 0.0;                       /* and NaN */
    if (age > PZ_MAX_DELAY)
        age = PZ_MAX_DELAY;
    int n = (int)floor(age);
    double s = 1.0 - (age - n);          /* 0 at the older end, 1 at the newer */
    int i1 = head - n, i0 = head - n - 1;
    if (i1 < 0)
        i1 += PZ_MAX_DELAY + 2;
    if (i0 < 0)
        i0 += PZ_MAX_DELAY + 2;
    double s2 = s * s, s3 = s2 * s;
    return (2 * s3 - 3 * s2 + 1) * xs[i0] + (s3 - 2 * s2 + s) * T * vs[i0] +
           (3 * s2 - 2 * s3) * xs[i1] + (s3 - s2) * T * vs[i1];
}

static void zig_init(pz_plant *pl);   /* the noise generator's tables, below */


int pz_plant_init(pz_plant *pl, const pz_plant_params *p, double T, double u0,
                  unsigned long long seed)
{
    if (pz_plant_check(p) != PZ_OK || !pos_finite(T) || !isfinite(u0))
        return PZ_EINVAL;
    pl->p = *p;
    pl->T = T;
    pl->t = 0.0;
    pl->u = pz_plant_quantize(pl, u0);
    double xc = pz_curve_eval(&p->curve, pl->u);
    pl->h = 0.0;
    pl->creep = xc;
    pl->x = xc * (1.0 + p->creep_gain) + p->p_const / p->k;
    for (int i = 0; i < PZ_PI_MAX; i++)
        pl->pi_s[i] = 0.0;
    if (p->hyst_kind == PZ_HYST_PI) {
        /* virgin: every stop at 0, h = offset */
        pl->h = pz_pi_output(&p->pi, pl->pi_s);
        pl->x -= pl->h;
    }
    pl->v = 0.0;
    for (int i = 0; i <= PZ_MAX_DELAY; i++)
        pl->line[i] = pl->u;
    pl->head = 0;
    for (int i = 0; i <= PZ_MAX_DELAY + 1; i++) {
        pl->past_x[i] = pl->x;
        pl->past_v[i] = 0.0;
    }
    pl->past_head = 0;
    plant_transition(pl);
    pl->rng = seed ^ 0x9E3779B97F4A7C15ULL;
    if (p->noise_rms > 0.0)       /* the tables only a noisy sensor draws from (the
                                     controller's predictor model has none) */
        zig_init(pl);
    pl->ahead_n = pl->ahead_i = 0;
    return PZ_OK;
}

static unsigned long long splitmix(unsigned long long *s)
{
    unsigned long long z = (*s += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

/* Standard normal deviates by the ziggurat method (Marsaglia and Tsang, 2000) in the form
 * of Doornik (2005), with 128 layers of equal area V under exp(-x^2/2): layer 0 is the
 * base with the tail beyond R, layer i >= 1 spans |x| < zig_x[i] and lies wholly under the
 * curve for |x| < zig_x[i + 1].  One 64-bit draw gives the layer (its low 7 bits) and a
 * uniform u in [-1, 1) (its top 53 bits); u zig_x[i] is accepted at once with probability
 * zig_r[i] = zig_x[i + 1] / zig_x[i] (97.2 % of draws overall), else the wedge or the
 * tail is sampled exactly: no logarithm, square root or division on the common path. */
#define ZIG_R 3.442619855899          /* start of the tail */
#define ZIG_V 9.91256303526217e-3     /* area of each layer */

static void zig_init(pz_plant *pl)
{
    double f = exp(-0.5 * ZIG_R * ZIG_R);
    pl->zig_x[0] = ZIG_V / f;         /* the base: its rectangle and the tail's area */
    pl->zig_x[1] = ZIG_R;
    pl->zig_x[128] = 0.0;
    for (int i = 2; i < 128; i++) {
        pl->zig_x[i] = sqrt(-2.0 * log(ZIG_V / pl->zig_x[i - 1] + f));
        f = exp(-0.5 * pl->zig_x[i] * pl->zig_x[i]);
    }
    for (int i = 0; i < 128; i++)
        pl->zig_r[i] = pl->zig_x[i + 1] / pl->zig_x[i];
}

static double uniform01(pz_plant *pl)     /* in (0, 1]: fit for a logarithm */
{
    return ((splitmix(&pl->rng) >> 11) + 1) * (1.0 / 9007199254740992.0);
}

static double gauss(pz_plant *pl)
{
    for (;;) {
        unsigned long long z = splitmix(&pl->rng);
        int i = (int)(z & 0x7F);
        double u = (z >> 11) * (2.0 / 9007199254740992.0) - 1.0;
        if (fabs(u) < pl->zig_r[i])
            return u * pl->zig_x[i];
        if (i == 0) {                  /* the tail beyond R (Marsaglia, 1964) */
            double x, y;
            do {
                x = log(uniform01(pl)) / ZIG_R;
                y = log(uniform01(pl));
            } while (-2.0 * y < x * x);
            return u < 0.0 ? x - ZIG_R : ZIG_R - x;
        }
        /* the wedge between layers i and i + 1: accept under the curve */
        double x = u * pl->zig_x[i];
        double f0 = exp(-0.5 * (pl->zig_x[i] * pl->zig_x[i] - x * x));
        double f1 = exp(-0.5 * (pl->zig_x[i + 1] * pl->zig_x[i + 1] - x * x));
        if (f1 + uniform01(pl) * (f0 - f1) < 1.0)
            return x;
    }
}

double pz_plant_measure(pz_plant *pl)
{
    double y = pl->p.sensor_delay > 0.0
                   ? pz_past_hermite(pl->past_x, pl->past_v, pl->past_head, pl->T,
                                     pl->p.sensor_delay)
                   : pl->x;
    if (pl->p.noise_rms > 0.0) {
        if (pl->ahead_i == pl->ahead_n) {
            for (int i = 0; i < PZ_NOISE_BLOCK; i++)
                pl->ahead[i] = pl->p.noise_rms * gauss(pl);
            pl->ahead_n = PZ_NOISE_BLOCK;
            pl->ahead_i = 0;
        }
        y += pl->ahead[pl->ahead_i++];
    }
    if (pl->p.sensor_lsb > 0.0)
        y = nearbyint(y / pl->p.sensor_lsb) * pl->p.sensor_lsb;
    return y;
}

/* The plant's h (m) after the held voltage jumps from pl->u to u (V): eq. (2) integrated
 * over the jump, or the stop operators moved by it */
static inline double hyst_to(pz_plant *pl, double u)
{
    const pz_plant_params *p = &pl->p;
    if (p->hyst_kind == PZ_HYST_PI)
        return pz_pi_update(&p->pi, pl->pi_s, u - pl->u);
    return pz_bw_step(&p->bw, pl->h, u - pl->u);
}

/* the perturbation force at t (s), N */
static double force_at(const pz_plant_params *p, double t)
{
    double force = p->p_const;
    if (p->p_amp != 0.0)
        force += p->p_amp * sin(6.283185307179586 * p->p_freq * t);
    return force;
}

/* one exact step (P, G) of the linear states under the held inputs curve(u) (drive, m),
 * h (m) and the force (N) */
static void step_part(pz_plant *pl, const double *P, const double *G, double drive, double h,
                      double force)
{
    double x = pl->x, v = pl->v, z = pl->creep;
    pl->x = P[0] * x + P[1] * v + P[2] * z + G[0] * drive + G[1] * h + G[2] * force;
    pl->v = P[3] * x + P[4] * v + P[5] * z + G[3] * drive + G[4] * h + G[5] * force;
    pl->creep = P[6] * x + P[7] * v + P[8] * z + G[6] * drive + G[7] * h + G[8] * force;
}

void pz_plant_step(pz_plant *pl, double u_cmd)
{
    const pz_plant_params *p = &pl->p;
    double u_in = isfinite(u_cmd) ? u_cmd : pl->u;
    int n_delay = pl->delay_n;
    if (n_delay > 0 || pl->delay_f > 0.0) {
        /* transport delay: the command enters the line, the one n_delay old comes out
         * (without a delay the line is left alone: the command goes straight through) */
        pl->line[pl->head] = u_in;
        int out = pl->head - n_delay;
        if (out < 0)
            out += PZ_MAX_DELAY + 1;
        u_in = pl->line[out];
        pl->head = (pl->head == PZ_MAX_DELAY) ? 0 : pl->head + 1;
    }
    double f = pl->delay_f;
    if (f > 0.0) {
        /* the voltage before holds for f of the tick, then the delayed command for the
         * rest: two exact steps (a force is held at each part's midpoint) */
        step_part(pl, pl->seg_phi, pl->seg_gam, pz_curve_eval(&p->curve, pl->u), pl->h,
                  force_at(p, pl->t + 0.5 * f * pl->T));
        double u = pz_plant_quantize(pl, u_in);
        pl->h = hyst_to(pl, u);
        pl->u = u;
        step_part(pl, pl->seg_phi + 9, pl->seg_gam + 9, pz_curve_eval(&p->curve, u), pl->h,
                  force_at(p, pl->t + (f + 0.5 * (1.0 - f)) * pl->T));
        pl->t += pl->T;
        if (p->sensor_delay > 0.0)
            pz_plant_remember(pl);
        return;
    }
    double u = pz_plant_quantize(pl, u_in);
    /* the held voltage jumps at the tick's start: the hysteresis taken over the jump */
    pl->h = hyst_to(pl, u);
    pl->u = u;
    const double drive = pz_curve_eval(&p->curve, u), h = pl->h;
    const double *P = pl->phi, *G = pl->gam;
    const double x = pl->x, v = pl->v;
    if (p->substeps == 1 && p->creep_gain == 0.0 && p->p_const == 0.0 && p->p_amp == 0.0) {
        /* the common plant: one substep, no creep (its column of phi is (0, 0, 1) and the
         * creep state stays put) and no force.  The terms left out are exact zeros, so
         * this is the general step below to the last bit, with a third of its work */
        pl->x = P[0] * x + P[1] * v + G[0] * drive + G[1] * h;
        pl->v = P[3] * x + P[4] * v + G[3] * drive + G[4] * h;
        pl->t += pl->T;
        if (p->sensor_delay > 0.0)
            pz_plant_remember(pl);
        return;
    }
    const double dt = pl->T / p->substeps;
    for (int i = 0; i < p->substeps; i++)     /* the force held at each substep's midpoint */
        step_part(pl, P, G, drive, h, force_at(p, pl->t + (i + 0.5) * dt));
    pl->t += pl->T;
    if (p->sensor_delay > 0.0)
        pz_plant_remember(pl);
}

int pz_run_open(pz_plant *pl, const double *u, long n, double *x_meas, double *x_true,
                double *h)
{
    if (n < 0 || u == NULL)
        return PZ_EINVAL;
    for (long i = 0; i < n; i++) {
        double y = pz_plant_measure(pl);
        if (x_meas) x_meas[i] = y;
        if (x_true) x_true[i] = pl->x;
        if (h) h[i] = pl->h;
        pz_plant_step(pl, u[i]);
    }
    return PZ_OK;
}
