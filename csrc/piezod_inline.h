/* Hot-path helpers shared by the core's sources; not part of the cdef.  Include after
 * piezod_core.h, which has no include guard (cffi reads it as its cdef). */

/* The change of h that pz_bw_advance(p, h, du) gives, for the step the ticks take nearly
 * always, inline: n = 1, h not crossing 0 on the way, and |C du| < 2^-6 (per-tick steps
 * of the drive up to about a third of a volt; pk4fyc2's closed loop at 10 kHz takes
 * 0.07 V at the median, 0.27 V at the 99th percentile).  Eq. (2) is then dh/dw = A - C h
 * along the progress w = |du|, with A = a d sgn(du) and C = beta + gamma sgn(h du), solved
 * exactly: (A - C h) w G(C w), G(x) = (1 - e^-x) / x summed to x^6 (the remainder, below
 * x^7 / 8!, is under 6e-18 relative).  Written so that the dependency chain from du is
 * short: C w = beta |du| + gamma sgn(h) du and (A - C h) w = (a d - gamma sgn(h) h) du -
 * beta h |du| need no sign of du (a branch on it was mispredicted on about half the
 * plant's ticks under sensor noise), and Estrin's scheme keeps G three multiplies deep.
 * The degree is what that range needs, since each term lengthens the chain every tick
 * waits on.  1 with *dh set, or 0 for any other step (h = 0 with the wrong side guessed,
 * crossing, large, n != 1, not finite), which pz_bw_advance takes. */
static inline int pz_bw_fast(const pz_bw *p, double h, double du, double *dh)
{
    double gs = h > 0.0 ? p->gamma : -p->gamma;
    double w = fabs(du);
    double x = p->beta * w + gs * du;
    if (!(fabs(x) < 0x1p-6 && p->n == 1.0))
        return 0;
    double kw = (p->alpha * p->d - gs * h) * du - p->beta * h * w;
    double x2 = x * x, x4 = x2 * x2;
    double d = kw * (((1.0 - x * 0.5) + x2 * (1.0 / 6 - x * (1.0 / 24))) +
                     x4 * ((1.0 / 120 - x * (1.0 / 720)) + x2 * (1.0 / 5040)));
    /* h + d keeps the sign taken for h (h = 0 was taken as negative: right only when
     * the step takes it below 0) */
    if (!(h > 0.0 ? d > -h : d < -h))
        return 0;
    *dh = d;
    return 1;
}

/* pz_bw_advance(p, h, du) */
static inline double pz_bw_step(const pz_bw *p, double h, double du)
{
    double dh;
    return pz_bw_fast(p, h, du, &dh) ? h + dh : pz_bw_advance(p, h, du);
}

/* pz_bw_advance(p, h, du) - h, without adding h and taking it away on the fast path */
static inline double pz_bw_change(const pz_bw *p, double h, double du)
{
    double dh;
    return pz_bw_fast(p, h, du, &dh) ? dh : pz_bw_advance(p, h, du) - h;
}
