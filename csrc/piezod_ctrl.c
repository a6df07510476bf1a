/* Controllers of the paper's Section 2.3 and the batch runner.
 *
 * Discretisation (why the same gains work at every loop rate): the paper's incremental
 * law (12) adds its terms once per tick, which makes its gains rate-dependent.  Here the
 * time delay T of eq. (3) is replaced by a third-order Butterworth state-variable filter
 * F of bandwidth filter_omega (rad/s), applied identically to the measured position
 * (giving x, x', x'') and to the input side curve(u) - h.  Then eq. (3) reads
 *     p_est = m F[x]'' + b F[x]' + k F[x] - k F[curve(u) - h],
 * an estimate of F[p] whose lag is set in seconds, not ticks, and law (7)/(11) is applied
 * in its absolute form.  Both filters are discretised exactly (zero-order hold), so the
 * closed loop converges to the continuous-time design as the rate grows.
 */
#include <math.h>
#include <stddef.h>
#include <string.h>
#include "piezod_core.h"

#define PZ_PI 3.14159265358979323846
#include "piezod_inline.h"

static double clampd(double v, double lo, double hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

static int pos_finite(double v) { return isfinite(v) && v > 0.0; }
static int nonneg_finite(double v) { return isfinite(v) && v >= 0.0; }

/* inverse curve, extended linearly past the drive range so a demand beyond it stays
 * visible (and is then clamped, with the saturation flag, by the output stage) */
static double inverse_ext(const pz_curve *c, double x, double guess)
{
    double xlo = pz_curve_eval(c, c->u_min), xhi = pz_curve_eval(c, c->u_max);
    if (x > xhi)
        return c->u_max + (x - xhi) / pz_curve_slope(c, c->u_max);
    if (x < xlo)
        return c->u_min + (x - xlo) / pz_curve_slope(c, c->u_min);
    return pz_curve_inverse_near(c, x, guess, NULL);
}

int pz_ctrl_check(const pz_ctrl_params *p, double T)
{
    if (!pos_finite(T))
        return PZ_EINVAL;
    if (p->kind < PZ_CTRL_OPEN || p->kind > PZ_CTRL_SMCPE_PID)
        return PZ_EINVAL;
    if (p->switching != PZ_SW_SAT && p->switching != PZ_SW_SGN)
        return PZ_EINVAL;
    if (pz_model_check(p->m, p->b, p->k, &p->curve, &p->bw) != PZ_OK)
        return PZ_EINVAL;
    if (p->kind == PZ_CTRL_SMCPE || p->kind == PZ_CTRL_SMCPE_PID) {
        if (!pos_finite(p->lambda1))
            return PZ_EINVAL;
        /* s^2 + lambda1 s + lambda2 is Hurwitz iff both are positive */
        if (p->kind == PZ_CTRL_SMCPE_PID && !pos_finite(p->lambda2))
            return PZ_EINVAL;
        if (!nonneg_finite(p->eta) || !pos_finite(p->delta))
            return PZ_EINVAL;
    }
    if (!(nonneg_finite(p->kp) && nonneg_finite(p->ki)))
        return PZ_EINVAL;
    /* the filter must sit below the Nyquist frequency of the loop (piezod.params keeps
     * FILTER_MAX_FRACTION of the rate, a margin under it) */
    if (!pos_finite(p->filter_omega) || p->filter_omega * T >= PZ_PI)
        return PZ_EINVAL;
    /* reaching no faster than the estimator's bandwidth (piezod.params says why) */
    if (!(nonneg_finite(p->reach) && p->reach <= p->filter_omega))
        return PZ_EINVAL;
    if (!(isfinite(p->u_min) && isfinite(p->u_max) && p->u_min < p->u_max &&
          p->u_min >= p->curve.u_min && p->u_max <= p->curve.u_max))
        return PZ_EINVAL;
    if (!pos_finite(p->slew))
        return PZ_EINVAL;
    if (!(nonneg_finite(p->sensor_delay) && nonneg_finite(p->actuator_delay) &&
          p->sensor_delay + p->actuator_delay <= PZ_MAX_DELAY * T))
        return PZ_EINVAL;
    if (p->predict != 0 && p->predict != 1)
        return PZ_EINVAL;
    if (p->hyst_mode != PZ_HCOMP_LAW && p->hyst_mode != PZ_HCOMP_REFERENCE)
        return PZ_EINVAL;
    if (!(p->accel_omega == 0.0 || (pos_finite(p->accel_omega) && p->accel_omega * T < PZ_PI)))
        return PZ_EINVAL;
    return PZ_OK;
}

/* The predictor's model: the nominal plant (no noise, creep, delay or force) at rest at
 * u0, or, keeping its states (x, v, h, u), with new parameters */
static void model_init(pz_ctrl *c, double u0, int keep)
{
    const pz_ctrl_params *p = &c->p;
    pz_plant_params mp = {0};
    mp.m = p->m;
    mp.b = p->b;
    mp.k = p->k;
    mp.curve = p->curve;
    mp.bw = p->bw;
    mp.substeps = 1;          /* the inputs are held over the tick: one exact step */
    mp.creep_tau = 1.0;
    pz_plant *m = &c->model;
    double x = m->x, v = m->v, h = m->h, u = m->u;
    double past_x[PZ_MAX_DELAY + 2], past_v[PZ_MAX_DELAY + 2];
    int head = m->past_head;
    if (keep) {
        memcpy(past_x, m->past_x, sizeof past_x);
        memcpy(past_v, m->past_v, sizeof past_v);
    }
    pz_plant_init(m, &mp, c->T, keep ? u : u0, 0);   /* at rest, its past that rest */
    if (keep) {                   /* its states and its past go on: a retune is bumpless */
        m->x = x;
        m->v = v;
        m->h = h;
        memcpy(m->past_x, past_x, sizeof past_x);
        memcpy(m->past_v, past_v, sizeof past_v);
        m->past_head = head;
    }
}

/* the constants of the law that the tick would otherwise divide for, each time */
static void set_params(pz_ctrl *c, const pz_ctrl_params *p)
{
    c->p = *p;
    c->ds_ticks = p->sensor_delay / c->T;
    c->da_ticks = p->actuator_delay / c->T;
    c->m_k = p->m / p->k;
    c->inv_delta = 1.0 / p->delta;
    c->integ_lim = p->lambda2 > 0.0 ? p->delta / p->lambda2 : INFINITY;
}

int pz_ctrl_init(pz_ctrl *c, const pz_ctrl_params *p, double T, double x0, double u0)
{
    if (pz_ctrl_check(p, T) != PZ_OK || !isfinite(x0) || !isfinite(u0))
        return PZ_EINVAL;
    c->T = T;
    set_params(c, p);
    c->u = clampd(u0, p->u_min, p->u_max);
    c->age = -1.0;
    c->x_pred = x0;
    /* the model costs a matrix exponential (microseconds, in the loop's tick at enable):
     * built only where there is a delay to predict over */
    c->model_ready = 0;
    if (p->predict && (c->ds_ticks > 0.0 || c->da_ticks > 0.0)) {
        model_init(c, c->u, 0);
        c->model_ready = 1;
    }
    c->h = 0.0;
    c->u_prev = c->u;
    c->h_prev = 0.0;
    c->u_ref = c->u;
    c->h_ref = 0.0;
    c->ref_seed = 1;
    c->open_seed = 1;
    pz_svf_init(&c->fx, p->filter_omega, T, x0);
    pz_svf_init(&c->fa, p->accel_omega > 0.0 ? p->accel_omega : p->filter_omega, T, x0);
    pz_svf_init(&c->fv, p->filter_omega, T, pz_curve_eval(&p->curve, c->u));
    c->integ = (p->kind == PZ_CTRL_PI) ? c->u : 0.0;
    c->e = c->e1 = c->s = c->p_est = 0.0;
    c->u_raw = c->u;
    c->u_sol = c->u;
    c->x_last = x0;
    c->flags = 0;
    return PZ_OK;
}

/* sgn(s), eq. (8), or sat(s / delta), eq. (9), given 1 / delta (the law keeps it) */
static double switching_term(int kind, double s, double inv_delta)
{
    if (kind == PZ_SW_SGN)
        return s > 0.0 ? 1.0 : (s < 0.0 ? -1.0 : 0.0);
    return clampd(s * inv_delta, -1.0, 1.0);
}

double pz_switching(int kind, double s, double delta)
{
    return switching_term(kind, s, 1.0 / delta);
}

/* The inverse of the cubic near u_p, the last tick's answer (targets move little from tick
 * to tick), whose curve value f_p and slope s1 do not wait on this tick's measurement.
 * With y = (x - f_p) / s1 the curve reads y = d + a d^2 + b d^3 in the step d = u - u_p
 * (a = curve''(u_p) / (2 s1), b = p1 / s1), and the reversion of that series,
 *     d = y - a y^2 + (2a^2 - b) y^3 + (5ab - 5a^3) y^4 + O(y^5),
 * is used while |a y| <= 1e-3 and |b| y^2 <= 1e-6: the next term is then below 4e-11 |y|
 * (y is millivolts per tick: far below a picovolt).  Larger steps, and answers beyond the
 * drive range, take the safeguarded Newton iteration.  The series has no division and a
 * short dependency chain, which is what each tick waits on.  *inv_slope: 1 / slope(u). */
static double inverse_step(const pz_curve *c, double x, double u_p, double *inv_slope)
{
    double f_p = pz_curve_eval(c, u_p), inv_s1 = 1.0 / pz_curve_slope(c, u_p);
    double a = (3.0 * c->p1 * u_p + c->p2) * inv_s1, b = c->p1 * inv_s1;
    double y = (x - f_p) * inv_s1;
    double ay = a * y, y2 = y * y;
    if (fabs(ay) <= 1e-3 && fabs(b) * y2 <= 1e-6) {
        double c3 = 2.0 * a * a - b, c4 = 5.0 * a * (b - a * a);
        double d = y + y2 * ((c3 * y - a) + c4 * y2);
        double u = u_p + d;
        if (u >= c->u_min && u <= c->u_max) {
            /* 1 / slope(u) from 1 / s1: slope(u) = s1 (1 + 2a d + 3b d^2) */
            double ad = a * d;
            *inv_slope = inv_s1 * (1.0 - 2.0 * ad + (4.0 * ad * ad - 3.0 * b * d * d));
            return u;
        }
    }
    double u = inverse_ext(c, x, u_p);
    *inv_slope = 1.0 / pz_curve_slope(c, clampd(u, c->u_min, c->u_max));
    return u;
}

/* the voltage whose curve value minus the model's h (after moving there) is w, to first
 * order: the inverse with h as it is, then one correction, the change of h on the way
 * over the curve's slope.  It leaves out that h changes along the way too, so it falls
 * short of the exact root; why this form is kept: docs/controller.md, "Laws". */
static double solve_with_h(pz_ctrl *c, double w)
{
    const pz_ctrl_params *p = &c->p;
    double inv_slope;
    if (p->hyst_comp && p->hyst_mode == PZ_HCOMP_REFERENCE) {
        /* h is the reference's, a signal of time: no correction, the inverse's gain is
         * the curve's alone */
        double u0 = inverse_step(&p->curve, w + c->h_ref, c->u_sol, &inv_slope);
        c->u_sol = clampd(u0, p->curve.u_min, p->curve.u_max);
        return u0;
    }
    double u0 = inverse_step(&p->curve, w + (p->hyst_comp ? c->h : 0.0), c->u_sol, &inv_slope);
    double u0c = clampd(u0, p->curve.u_min, p->curve.u_max);
    c->u_sol = u0c;
    if (!p->hyst_comp)
        return u0;
    return u0 + pz_bw_change(&p->bw, c->h, u0c - c->u) * inv_slope;
}

/* PZ_HCOMP_REFERENCE: the model's inverse of the reference moves on by one tick, the
 * voltage u_ref with curve(u_ref) - h(u_ref) = x_d + (b/k) x_d' + (m/k) x_d'' (what the
 * nominal model needs to follow x_d), h_ref the model's h along it.  The same first-order
 * solve as the law's (here the move is the reference's own, with no switching term in it) */
static void reference_h(pz_ctrl *c, double xd, double xd1, double xd2)
{
    const pz_ctrl_params *p = &c->p;
    const pz_curve *cv = &p->curve;
    double inv_slope;
    double v = xd + (p->b / p->k) * xd1 + c->m_k * xd2;
    /* within the output's range: the model's h sees no voltage the plant cannot get */
    const double lo = p->u_min, hi = p->u_max;
    if (c->ref_seed) {
        /* at enable and when the mode is switched on: the inverse starts where the
         * reference is, h_ref as it is (no move of h for the gap to the applied voltage) */
        c->u_ref = clampd(inverse_ext(cv, v + c->h_ref, c->u_ref), lo, hi);
        c->ref_seed = 0;
        return;
    }
    double u0 = inverse_step(cv, v + c->h_ref, c->u_ref, &inv_slope);
    double u0c = clampd(u0, lo, hi);
    double u1 = clampd(u0 + pz_bw_change(&p->bw, c->h_ref, u0c - c->u_ref) * inv_slope, lo, hi);
    c->h_ref = pz_bw_step(&p->bw, c->h_ref, u1 - c->u_ref);
    c->u_ref = u1;
}

double pz_ctrl_step(pz_ctrl *c, double x, double xd, double xd1, double xd2)
{
    const pz_ctrl_params *p = &c->p;
    const double T = c->T;
    if (!isfinite(x))
        x = c->fx.z[0];   /* never feed NaN into the states; the loop owner faults on it */
    double ds = c->age >= 0.0 ? c->age : c->ds_ticks;    /* this sample's age, ticks */
    c->age = -1.0;
    const int delayed = ds > 0.0 || c->da_ticks > 0.0 || c->ds_ticks > 0.0;
    double e_sample = 0.0;
    if (delayed) {
        /* the sample against the reference at the sample's instant (what is reported) */
        double tau = -ds * T;
        e_sample = x - (xd + tau * (xd1 + 0.5 * tau * xd2));
        if (p->predict && c->model_ready) {
            /* the model, driven by the voltage applied over the tick that just ended, is
             * now at the instant this tick's voltage takes effect (it runs actuator_delay
             * ahead); the sample plus what the model moved since the sample's instant is
             * the position predicted there */
            pz_plant *m = &c->model;
            pz_plant_step(m, c->u);
            pz_plant_remember(m);
            /* (pz_past_hermite keeps the age within its ring) */
            x += m->x - pz_past_hermite(m->past_x, m->past_v, m->past_head, T, ds + c->da_ticks);
            /* and the reference at that instant */
            double ta = c->da_ticks * T;
            xd += ta * (xd1 + 0.5 * ta * xd2);
            xd1 += ta * xd2;
        }
    }
    c->x_pred = x;
    /* eq. (3) with the filter F standing in for the delay T.  Both filters advance over the
     * tick that just ended: the input side held the voltage applied then, the position is
     * taken as the mean of the samples at its ends, so neither path leads the other. */
    double xm = 0.5 * (x + c->x_last);
    pz_svf_update(&c->fx, xm);
    c->x_last = x;
    /* the h that went with the voltage of the tick that ended (in the reference mode, the
     * reference's h that tick's solve used) */
    double hin = p->hyst_comp ? c->h : 0.0;
    pz_svf_update(&c->fv, pz_curve_eval(&p->curve, c->u) - hin);
    const double xf = c->fx.z[0], xf1 = c->fx.z[1], xf2 = c->fx.z[2];
    /* the law's x'': F's, or the second (slower) filter's */
    double xa2 = xf2;
    if (p->accel_omega > 0.0) {
        pz_svf_update(&c->fa, xm);
        xa2 = c->fa.z[2];
    }
    if (p->hyst_comp && p->hyst_mode == PZ_HCOMP_REFERENCE)
        reference_h(c, xd, xd1, xd2);
    const double e = x - xd;          /* eq. (5), raw position: no filter lag in e */
    const double e1 = xf1 - xd1;
    /* reported: with a delay, the sample against the reference at its own instant */
    c->e = delayed ? e_sample : e;
    c->e1 = e1;
    c->p_est = p->m * xf2 + p->b * xf1 + p->k * xf - p->k * c->fv.z[0];

    double u_raw;
    switch (p->kind) {
    case PZ_CTRL_PI:
        c->s = 0.0;
        u_raw = c->integ - p->kp * e;
        break;
    case PZ_CTRL_SMCPE:
    case PZ_CTRL_SMCPE_PID: {
        double s, ad;
        if (p->kind == PZ_CTRL_SMCPE) {          /* eq. (6) and (7) */
            s = e1 + p->lambda1 * e;
            ad = xd2 - p->lambda1 * e1;
        } else {                                 /* eq. (10) and (11) */
            s = e1 + p->lambda1 * e + p->lambda2 * c->integ;
            ad = xd2 - p->lambda1 * e1 - p->lambda2 * e;
        }
        c->s = s;
        double sw = switching_term(p->switching, s, c->inv_delta);
        /* reaching beyond the boundary layer: s' = -reach (s - delta sat(s/delta)), exactly
         * the paper's law inside it */
        if (p->reach > 0.0 && (p->switching == PZ_SW_SGN || fabs(s) > p->delta))
            ad -= p->reach * (p->switching == PZ_SW_SAT ? s - copysign(p->delta, s) : s);
        /* (1/d)[(b/k) x' + x - p_est/k + (m/k) a_d] + h/d, with the curve for d; with
         * p_est written out, x and x' cancel: w = F[curve(u) - h] + (m/k)(a_d - F[x]'') */
        double w = c->fv.z[0] + c->m_k * (ad - xa2);
        u_raw = solve_with_h(c, w) - p->eta * sw;
        break;
    }
    default: {                                   /* open loop: inverse curve feedforward */
        c->s = 0.0;
        double uff = solve_with_h(c, xd);
        /* from the voltage applied: the offset to the feedforward found at enable or at a
         * retune (a closed loop's voltage differs from the model's inverse by what the
         * feedback corrected; without it the switch stepped the output by that), then to
         * 0 at PZ_OPEN_OFFSET_RATE: the feedforward is reached without a step */
        if (c->open_seed) {
            c->integ = c->u - uff;
            c->open_seed = 0;
        } else {
            const double r = PZ_OPEN_OFFSET_RATE * T;
            c->integ -= clampd(c->integ, -r, r);
        }
        u_raw = uff + c->integ;
        break;
    }
    }
    if (!isfinite(u_raw))
        u_raw = c->u;

    /* output stage: slew limit, then the drive range */
    double du = p->slew * T;
    double u = clampd(u_raw, c->u - du, c->u + du);
    int flags = (u != u_raw) ? PZ_FLAG_SLEW : 0;
    if (u >= p->u_max) {
        u = p->u_max;
        if (u_raw > p->u_max)
            flags |= PZ_FLAG_SAT_HIGH;
    } else if (u <= p->u_min) {
        u = p->u_min;
        if (u_raw < p->u_min)
            flags |= PZ_FLAG_SAT_LOW;
    }
    if (u == u_raw)
        flags &= ~PZ_FLAG_SLEW;
    c->flags = flags;
    c->u_raw = u_raw;

    /* anti-windup: no integration in the direction that deepens a clamp */
    int clamped = u != u_raw;
    int wants_up = u_raw > u;
    int deepens = clamped && ((wants_up && e < 0.0) || (!wants_up && e > 0.0));
    if (!deepens) {
        if (p->kind == PZ_CTRL_PI)
            c->integ -= p->ki * e * T;
        else if (p->kind == PZ_CTRL_SMCPE_PID)
            c->integ += e * T;
    }
    /* beyond |lambda2 integ| = delta the switching term is saturated whatever the integral
     * does: more would only wind up (after a large transient) and overshoot */
    if (p->kind == PZ_CTRL_SMCPE_PID && p->switching == PZ_SW_SAT)
        c->integ = clampd(c->integ, -c->integ_lim, c->integ_lim);

    /* the model h follows the voltage actually applied */
    c->u_prev = c->u;
    c->h_prev = c->h;
    if (p->hyst_comp && p->hyst_mode == PZ_HCOMP_REFERENCE)
        c->h = c->h_ref;          /* what this tick's solve took, whatever was applied */
    else if (p->hyst_comp)
        c->h = pz_bw_step(&p->bw, c->h, u - c->u);
    c->u = u;
    return u;
}

void pz_ctrl_set_age(pz_ctrl *c, double age_s)
{
    if (isfinite(age_s) && age_s >= 0.0) {
        double a = age_s / c->T;
        c->age = a < PZ_MAX_DELAY ? a : PZ_MAX_DELAY;
    }
}

void pz_ctrl_set_applied(pz_ctrl *c, double u)
{
    if (!isfinite(u))
        return;
    u = clampd(u, c->p.curve.u_min, c->p.curve.u_max);
    if (c->p.hyst_comp && c->p.hyst_mode == PZ_HCOMP_LAW)
        c->h = pz_bw_step(&c->p.bw, c->h_prev, u - c->u_prev);
    c->u = u;
}

int pz_ctrl_retune(pz_ctrl *c, const pz_ctrl_params *p, double x, double xd)
{
    if (pz_ctrl_check(p, c->T) != PZ_OK || !isfinite(x) || !isfinite(xd))
        return PZ_EINVAL;
    int old_kind = c->p.kind;
    int was_ready = c->model_ready;
    double omega_old = c->p.filter_omega;
    double accel_old = c->p.accel_omega;
    int ref_old = c->p.hyst_comp && c->p.hyst_mode == PZ_HCOMP_REFERENCE;
    int hc_old = c->p.hyst_comp;
    set_params(c, p);
    if (p->accel_omega != accel_old && p->accel_omega > 0.0) {
        /* the second filter takes its states from where it was, or from F's if it was
         * not running: its x'' continues from the one the law used */
        double za[3] = {c->fa.z[0], c->fa.z[1], c->fa.z[2]};
        if (accel_old == 0.0)
            for (int i = 0; i < 3; i++)
                za[i] = c->fx.z[i];
        pz_svf_init(&c->fa, p->accel_omega, c->T, 0.0);
        for (int i = 0; i < 3; i++)
            c->fa.z[i] = za[i];
    }
    if (p->hyst_comp && p->hyst_mode == PZ_HCOMP_REFERENCE && !ref_old) {
        /* the reference's inverse starts where the loop is, with the h the law had */
        c->u_ref = c->u;
        c->h_ref = c->h;
        c->ref_seed = 1;
    }
    if (p->filter_omega != omega_old) {
        /* new coefficients, same states: the estimates stay continuous */
        double zx[3] = {c->fx.z[0], c->fx.z[1], c->fx.z[2]};
        double zv[3] = {c->fv.z[0], c->fv.z[1], c->fv.z[2]};
        pz_svf_init(&c->fx, p->filter_omega, c->T, 0.0);
        pz_svf_init(&c->fv, p->filter_omega, c->T, 0.0);
        for (int i = 0; i < 3; i++) {
            c->fx.z[i] = zx[i];
            c->fv.z[i] = zv[i];
        }
    }
    if (!p->hyst_comp) {
        /* h leaves the law bumplessly: the input filter's output takes it in (as if its
         * input had been curve(u) all along with h held), so w + h, and the inverse, are
         * what they were; F then forgets it at its own bandwidth */
        if (hc_old)
            c->fv.z[0] += c->h;
        c->h = 0.0;
    }
    /* the predictor's model takes the new parameters from its present state; turned on,
     * it starts at rest where the controller is */
    if (p->predict && (c->ds_ticks > 0.0 || c->da_ticks > 0.0)) {
        model_init(c, c->u, was_ready);
        c->model_ready = 1;
    } else {
        c->model_ready = 0;       /* not stepped from here: built afresh if wanted again */
    }
    /* the series inverse starts from a voltage where the (new) curve is increasing */
    c->u_sol = clampd(c->u_sol, p->curve.u_min, p->curve.u_max);
    /* bumpless: the PI integrator takes the present voltage; the PID surface, entered
     * from another kind, restarts on the surface (s = 0 for the error and the stage's
     * speed now, within the integral's bound: set_controller is taken at rest), so its
     * switching term does not jump by eta sat((e' + lambda1 e) / delta) */
    if (p->kind == PZ_CTRL_PI)
        c->integ = c->u + p->kp * (x - xd);
    else if (p->kind == PZ_CTRL_SMCPE_PID && old_kind != PZ_CTRL_SMCPE_PID && p->lambda2 > 0.0)
        c->integ = clampd(-(c->fx.z[1] + p->lambda1 * (x - xd)) / p->lambda2, -c->integ_lim,
                          c->integ_lim);
    else if (p->kind != old_kind)
        c->integ = 0.0;
    if (p->kind == PZ_CTRL_OPEN)
        c->open_seed = 1;
    return PZ_OK;
}

/* The batch runner's loop, built twice below: once for the baseline instruction set and,
 * on x86-64 with GCC or clang, once for AVX2 with FMA, where everything it calls is
 * inlined (flatten) and a * b + c is one fused multiply-add: one instruction, rounded
 * once.  pz_run picks it at run time, so one compiled module serves every x86-64
 * (`piezod bench core` times both builds). */
static inline __attribute__((always_inline)) void run_loop(pz_plant *pl, pz_ctrl *c,
                                                           const double *xd,
                                                           const double *xd1,
                                                           const double *xd2, long n,
                                                           const pz_trace *out)
{
    for (long i = 0; i < n; i++) {
        double y = pz_plant_measure(pl);
        double u = pz_ctrl_step(c, y, xd[i], xd1[i], xd2[i]);
        double uq = pz_plant_quantize(pl, u);
        if (uq != u)
            pz_ctrl_set_applied(c, uq);
        if (out->x) out->x[i] = y;
        if (out->x_true) out->x_true[i] = pl->x;
        if (out->e) out->e[i] = c->e;
        if (out->s) out->s[i] = c->s;
        if (out->u) out->u[i] = c->u;
        if (out->h) out->h[i] = c->h;
        if (out->p_est) out->p_est[i] = c->p_est;
        pz_plant_step(pl, c->u);
    }
}

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define PZ_RUN_FMA 1
__attribute__((target("avx2,fma"), flatten)) static void run_fma(
    pz_plant *pl, pz_ctrl *c, const double *xd, const double *xd1, const double *xd2, long n,
    const pz_trace *out)
{
    run_loop(pl, c, xd, xd1, xd2, n, out);
}
#else
#define PZ_RUN_FMA 0
#endif

static int run_args_ok(const double *xd, const double *xd1, const double *xd2, long n,
                       const pz_trace *out)
{
    return n >= 0 && xd != NULL && xd1 != NULL && xd2 != NULL && out != NULL;
}

static int cpu_has_fma(void)
{
#if PZ_RUN_FMA
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
    return 0;
#endif
}

const char *pz_run_isa(void)
{
    return cpu_has_fma() ? "avx2+fma" : "baseline";
}

int pz_run_base(pz_plant *pl, pz_ctrl *c, const double *xd, const double *xd1,
                const double *xd2, long n, pz_trace *out)
{
    if (!run_args_ok(xd, xd1, xd2, n, out))
        return PZ_EINVAL;
    run_loop(pl, c, xd, xd1, xd2, n, out);
    return PZ_OK;
}

int pz_run(pz_plant *pl, pz_ctrl *c, const double *xd, const double *xd1,
           const double *xd2, long n, pz_trace *out)
{
    if (!run_args_ok(xd, xd1, xd2, n, out))
        return PZ_EINVAL;
#if PZ_RUN_FMA
    if (cpu_has_fma())
        run_fma(pl, c, xd, xd1, xd2, n, out);
    else
#endif
        run_loop(pl, c, xd, xd1, xd2, n, out);
    return PZ_OK;
}

int pz_ctrl_run(pz_ctrl *c, const double *x, const double *xd, const double *xd1,
                const double *xd2, long n, double *u)
{
    if (n < 0 || !x || !xd || !xd1 || !xd2 || !u)
        return PZ_EINVAL;
    for (long i = 0; i < n; i++)
        u[i] = pz_ctrl_step(c, x[i], xd[i], xd1[i], xd2[i]);
    return PZ_OK;
}
