/* Hot-path helpers shared by the core's sources; not part of the cdef.  Include after
 * piezod_core.h, which has no include guard (cffi reads it as its cdef). */

/* pz_bw_advance(p, h, du) for the step the tick takes nearly always, inline: n = 1, h
 * not crossing 0 on the way, and |C du| < 0.05 (every per-tick step of the drive up to a
 * volt).  Eq. (2) is then dh/dw = A - C h along the progress w = |du|, with A = a d sgn(du)
 * and C = beta + gamma sgn(h du), solved exactly: (A - C h) w G(C w), G(x) = (1 - e^-x) / x
 * summed to x^8 (the remainder, below x^9 / 10!, is under 6e-19 relative).  Written so
 * that the dependency chain from du is short: C w = beta |du| + gamma sgn(h) du and
 * (A - C h) w = (a d - gamma sgn(h) h) du - beta h |du| need no sign of du.  A branch on
 * that sign was mispredicted on about half the plant's ticks under sensor noise.  Any
 * other step (h = 0, crossing, large, n != 1, not finite) goes to pz_bw_advance. */
static inline double pz_bw_step(const pz_bw *p, double h, double du)
{
    double gs = h > 0.0 ? p->gamma : -p->gamma;
    double w = fabs(du);
    double x = p->beta * w + gs * du;
    if (p->n == 1.0 && h != 0.0 && fabs(x) < 0.05) {
        double kw = (p->alpha * p->d - gs * h) * du - p->beta * h * w;
        double x2 = x * x, x4 = x2 * x2;
        /* Estrin's scheme: a chain three multiplies deep */
        double hn = h + kw * (((1.0 - x * 0.5) + x2 * (1.0 / 6 - x * (1.0 / 24))) +
                              x4 * (((1.0 / 120 - x * (1.0 / 720)) +
                                     x2 * (1.0 / 5040 - x * (1.0 / 40320))) +
                                    x4 * (1.0 / 362880)));
        if ((hn > 0.0) == (h > 0.0))        /* h has not crossed 0 */
            return hn;
    }
    return pz_bw_advance(p, h, du);
}
