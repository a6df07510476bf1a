/* The real-time loop: absolute deadlines, backend read -> controller -> write, records.
 * Runs without the Python GIL (cffi releases it), so client traffic cannot delay a tick. */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stddef.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <time.h>
#include "piezod_core.h"

_Static_assert(PZ_REC_AGE + 1 == PZ_REC_FIELDS, "PZ_REC_* name every column of a record");
_Static_assert((PZ_FLAG_SAT_HIGH | PZ_FLAG_SAT_LOW | PZ_FLAG_SLEW | PZ_FLAG_ENVELOPE |
                PZ_FLAG_ON_TARGET)
                   <= PZ_REC_FLAG_MASK &&
               PZ_REC_FLAG_MASK < (1 << PZ_REC_STATE_SHIFT) &&
               PZ_STATE_DONE <= PZ_REC_STATE_MASK &&
               (PZ_REC_STATE_MASK << PZ_REC_STATE_SHIFT) < (1 << PZ_REC_FAULT_SHIFT) &&
               PZ_FAULT_STALE <= PZ_REC_FAULT_MASK,
               "the flags column packs controller flags, state and fault without overlap");

long long pz_now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void sleep_until(long long t_ns)
{
    struct timespec ts = {(time_t)(t_ns / 1000000000LL), (long)(t_ns % 1000000000LL)};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
}

/* Sleep to spin_ns before the deadline, then busy-wait on the clock.  The wake-up's latency
 * (a kernel that cannot preempt the task running there, a halted virtual CPU the host must
 * schedule again) then falls inside the spin instead of on the tick, as long as it is
 * shorter; the price is spin_ns per period of one CPU. */
static void wait_until(long long t_ns, long long spin_ns)
{
    if (spin_ns <= 0) {
        sleep_until(t_ns);
        return;
    }
    if (pz_now_ns() < t_ns - spin_ns)
        sleep_until(t_ns - spin_ns);
    while (pz_now_ns() < t_ns) {
#if defined(__x86_64__) || defined(__i386__)
        __builtin_ia32_pause();
#endif
    }
}

int pz_sim_read(void *plant, double *x)
{
    *x = pz_plant_measure((pz_plant *)plant);
    return 0;
}

int pz_sim_write(void *plant, double u)
{
    pz_plant_step((pz_plant *)plant, u);   /* the plant advances one tick under u */
    return 0;
}

void pz_mailbox_post_at(pz_mailbox *mb, double x, long long t_ns)
{
    /* a sequence lock with one writer: the number is odd while x and its instant are being
     * written, even (twice the samples posted) once they are; the loop takes a pair only
     * between two equal even readings of it, so never a new x with an old instant */
    long long s = __atomic_load_n(&mb->x_seq, __ATOMIC_RELAXED);
    __atomic_store_n(&mb->x_seq, s + 1, __ATOMIC_RELAXED);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    __atomic_store(&mb->x, &x, __ATOMIC_RELAXED);
    __atomic_store_n(&mb->x_t_ns, t_ns, __ATOMIC_RELAXED);
    __atomic_store_n(&mb->x_seq, s + 2, __ATOMIC_RELEASE);
}

void pz_mailbox_post(pz_mailbox *mb, double x)
{
    pz_mailbox_post_at(mb, x, 0);
}

int pz_mailbox_sample_time(void *ctx, long long *t_ns)
{
    pz_mailbox *mb = ctx;
    *t_ns = mb->seen_t_ns;
    return mb->seen_t_ns > 0 ? 0 : PZ_BACKEND_STALE;
}

void pz_mailbox_set_error(pz_mailbox *mb, int error)
{
    __atomic_store_n(&mb->error, error, __ATOMIC_RELEASE);
}

double pz_mailbox_take(pz_mailbox *mb, long long *seq)
{
    long long s = __atomic_load_n(&mb->u_seq, __ATOMIC_ACQUIRE);
    double u;
    __atomic_load(&mb->u, &u, __ATOMIC_RELAXED);
    if (seq)
        *seq = s;
    return u;
}

int pz_mailbox_read(void *ctx, double *x)
{
    pz_mailbox *mb = ctx;
    if (__atomic_load_n(&mb->error, __ATOMIC_ACQUIRE) != 0)
        return PZ_BACKEND_ERROR;
    /* two tries at most (the loop never waits): a post under way (odd number) or one that
     * came in between leaves this tick the sample it had, as a tick without a new one */
    for (int tries = 0; tries < 2; tries++) {
        long long s = __atomic_load_n(&mb->x_seq, __ATOMIC_ACQUIRE);
        if (s & 1)
            continue;
        double xv;
        __atomic_load(&mb->x, &xv, __ATOMIC_RELAXED);
        long long t = __atomic_load_n(&mb->x_t_ns, __ATOMIC_RELAXED);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        if (__atomic_load_n(&mb->x_seq, __ATOMIC_RELAXED) != s)
            continue;
        if (s != mb->seen_seq) {
            mb->seen_seq = s;
            mb->seen_x = xv;
            mb->seen_t_ns = t;
            mb->stale = -1;                       /* counted back to 0 below */
        }
        break;
    }
    *x = mb->seen_x;
    if (++mb->stale >= mb->stale_limit && mb->stale_limit > 0)
        return PZ_BACKEND_STALE;
    return mb->seen_seq > 0 ? 0 : PZ_BACKEND_STALE;
}

void pz_mailbox_post_actual_held(pz_mailbox *mb, double u, int held)
{
    /* a sequence lock with one writer, as the sample's: odd while the voltage and its held
     * flag are being written, so the loop never takes a new voltage with an old flag */
    long long s = __atomic_load_n(&mb->u_actual_seq, __ATOMIC_RELAXED);
    __atomic_store_n(&mb->u_actual_seq, s + 1, __ATOMIC_RELAXED);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    __atomic_store(&mb->u_actual, &u, __ATOMIC_RELAXED);
    __atomic_store_n(&mb->actual_held, held != 0, __ATOMIC_RELAXED);
    __atomic_store_n(&mb->u_actual_seq, s + 2, __ATOMIC_RELEASE);
}

void pz_mailbox_post_actual(pz_mailbox *mb, double u)
{
    pz_mailbox_post_actual_held(mb, u, 0);
}

int pz_mailbox_readback(void *ctx, double *u)
{
    pz_mailbox *mb = ctx;
    /* two tries at most (the loop never waits): a posting under way, or one that came in
     * between, leaves this tick without one (the loop goes on from its own voltage) */
    for (int tries = 0; tries < 2; tries++) {
        long long s = __atomic_load_n(&mb->u_actual_seq, __ATOMIC_ACQUIRE);
        if (s & 1)
            continue;
        double ua;
        __atomic_load(&mb->u_actual, &ua, __ATOMIC_RELAXED);
        int held = __atomic_load_n(&mb->actual_held, __ATOMIC_RELAXED);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        if (__atomic_load_n(&mb->u_actual_seq, __ATOMIC_RELAXED) != s)
            continue;
        /* nothing new: the loop goes on from its own, unless the last posting holds */
        if (s == mb->seen_actual_seq && !held)
            return PZ_BACKEND_STALE;
        mb->seen_actual_seq = s;
        *u = ua;
        return held ? PZ_BACKEND_HELD : 0;
    }
    return PZ_BACKEND_STALE;
}

int pz_envelope_check(const pz_envelope *e)
{
    return (isfinite(e->x_min) && isfinite(e->x_max) && e->x_min < e->x_max &&
            isfinite(e->v_max) && e->v_max > 0.0 && isfinite(e->u_min) &&
            isfinite(e->u_max) && e->u_min < e->u_max && isfinite(e->slew) && e->slew > 0.0)
               ? PZ_OK : PZ_EINVAL;
}

double pz_bound(double want, double last, double lo, double hi, double step, int *cut)
{
    double v = isfinite(want) ? want : last;
    double a = last < lo ? last : lo, b = last > hi ? last : hi;   /* never farther out */
    if (v < a)
        v = a;
    else if (v > b)
        v = b;
    if (v > last + step)
        v = last + step;
    else if (v < last - step)
        v = last - step;
    if (!(v == want))
        *cut = 1;
    return v;
}

int pz_mailbox_write(void *ctx, double u)
{
    pz_mailbox *mb = ctx;
    __atomic_store(&mb->u, &u, __ATOMIC_RELAXED);
    __atomic_fetch_add(&mb->u_seq, 1, __ATOMIC_RELEASE);
    return 0;
}

int pz_loop_init(pz_loop *L)
{
    if (L->period_ns <= 0 || !L->ctrl || !L->ring || L->cap < 2 || !L->backend.read ||
        !L->backend.write || L->overrun_limit < 1 || !(L->ramp_rate > 0.0) ||
        L->spin_ns < 0 || L->spin_ns >= L->period_ns || pz_envelope_check(&L->env) != PZ_OK ||
        !(L->safe_u >= L->env.u_min && L->safe_u <= L->env.u_max) || !isfinite(L->ctrl->u) ||
        !isfinite(L->ctrl->fx.z[0]) || !(L->ont_tol > 0.0) || L->ont_settle < 1)
        return PZ_EINVAL;
    L->seq = L->tick = 0;
    L->state = PZ_STATE_IDLE;
    L->fault = PZ_FAULT_NONE;
    L->misses = L->late_max_ns = L->compute_max_ns = L->streak = 0;
    memset(L->hist, 0, sizeof L->hist);
    L->traj_id = L->traj_done_id = L->traj_withdrawn_id = L->traj_cut_id = 0;
    L->traj_index = 0;
    L->active_start = 0;
    L->requests = 0;
    L->pending_seq = L->applied_seq = 0;
    L->params_seq = L->params_applied = 0;
    L->enable_status = L->params_status = PZ_OK;
    memset(&L->active, 0, sizeof L->active);
    L->u = L->ctrl->u;
    L->x_hold = L->xd_last = L->ctrl->fx.z[0];
    L->setpoint_cuts = L->output_cuts = 0;
    L->on_target = 0;
    L->ont_count = 0;
    L->ont_tol_now = L->ont_tol;
    L->ont_settle_now = L->ont_settle;
    return PZ_OK;
}

void pz_loop_request(pz_loop *L, int bits)
{
    /* the later of enable and disable wins: the loop takes the bits of a tick together and
     * disables before it enables, so a disable after an enable not yet taken would be lost
     * (an enable not yet taken is withdrawn; one the loop has read is taken first, and this
     * disable at its next tick) */
    if (bits & PZ_REQ_DISABLE)
        __atomic_fetch_and(&L->requests, ~PZ_REQ_ENABLE, __ATOMIC_ACQ_REL);
    __atomic_fetch_or(&L->requests, bits, __ATOMIC_RELEASE);
}

int pz_loop_set_traj(pz_loop *L, const pz_traj *t)
{
    if (t->n < 1 || !t->x || !t->x1 || !t->x2 || !isfinite(t->tol) || t->settle < 0)
        return PZ_EINVAL;
    if (__atomic_load_n(&L->applied_seq, __ATOMIC_ACQUIRE) != L->pending_seq)
        return PZ_EINVAL;
    L->pending = *t;
    __atomic_store_n(&L->pending_seq, L->pending_seq + 1, __ATOMIC_RELEASE);
    return PZ_OK;
}

int pz_loop_set_params(pz_loop *L, const pz_ctrl_params *p)
{
    if (__atomic_load_n(&L->params_applied, __ATOMIC_ACQUIRE) != L->params_seq)
        return PZ_EINVAL;
    L->pending_params = *p;
    __atomic_store_n(&L->params_seq, L->params_seq + 1, __ATOMIC_RELEASE);
    return PZ_OK;
}

long long pz_loop_seq(const pz_loop *L)
{
    return __atomic_load_n(&L->seq, __ATOMIC_ACQUIRE);
}

static int rt_setup(pz_loop *L)
{
    int st = 0;
    if (L->rt_cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(L->rt_cpu, &set);
        st |= pthread_setaffinity_np(pthread_self(), sizeof set, &set) == 0
                  ? PZ_RT_AFFINITY_OK : PZ_RT_AFFINITY_REFUSED;
    }
    if (L->rt_mlock)
        st |= mlockall(MCL_CURRENT | MCL_FUTURE) == 0 ? PZ_RT_MLOCK_OK : PZ_RT_MLOCK_REFUSED;
    if (prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0) == 0)
        st |= PZ_RT_SLACK_OK;
    if (L->rt_priority > 0) {
        struct sched_param sp = {.sched_priority = L->rt_priority};
        st |= pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0
                  ? PZ_RT_FIFO_OK : PZ_RT_FIFO_REFUSED;
    }
    return st;
}

/* a trajectory waiting in the mailbox for its start tick is taken back: it never plays */
static void withdraw_pending(pz_loop *L)
{
    long long seq = __atomic_load_n(&L->pending_seq, __ATOMIC_ACQUIRE);
    if (seq != L->applied_seq) {
        L->traj_withdrawn_id = L->pending.id;
        __atomic_store_n(&L->applied_seq, seq, __ATOMIC_RELEASE);
    }
}

/* the playing trajectory stops where it is: its next sample is held, and it is reported
 * done and cut (ended before its last sample) */
static void cut_active(pz_loop *L)
{
    if (L->active.n > 0) {
        if (L->traj_index < L->active.n)
            L->x_hold = L->active.x[L->traj_index];
        L->traj_done_id = L->traj_cut_id = L->active.id;
        L->active.n = 0;
    }
}

static void fault(pz_loop *L, int why)
{
    if (L->state == PZ_STATE_RUNNING || L->state == PZ_STATE_IDLE) {
        L->state = PZ_STATE_FAULT;
        L->fault = why;
        withdraw_pending(L);
        cut_active(L);              /* nothing plays on in fault */
    }
}

#define OSC_HP_HZ 5.0         /* the oscillation guard's high-pass corner, Hz */
#define OSC_WINDOW 0.2        /* its RMS time constant, s */
#define OSC_RAIL 0.05         /* a rail's end: this fraction of the output range, 1 */
#define OSC_SWING_S 0.5       /* the longest time from one rail to the other, s */

void pz_osc_reset(pz_osc *o)
{
    memset(o, 0, sizeof *o);
}

/* a first-order high-pass step: y from its last value, the input now and last */
static double hp(double y, double in, double last, double c)
{
    return c * (y + in - last);
}

int pz_osc_step(pz_osc *o, const pz_osc_limits *lim, double T, double u, double e, double xd,
                double u_lo, double u_hi)
{
    if (!o->primed) {
        pz_osc_reset(o);
        o->u_last = u;
        o->e_last = e;
        o->r_last = xd;
        o->primed = 1;
    }
    double tau = 1.0 / (2.0 * 3.14159265358979323846 * OSC_HP_HZ), c = tau / (tau + T);
    o->hu = hp(o->hu, u, o->u_last, c);
    double he1 = hp(o->he1, e, o->e_last, c), hr1 = hp(o->hr1, xd, o->r_last, c);
    o->he = hp(o->he, he1, o->he1, c);
    o->hr = hp(o->hr, hr1, o->hr1, c);
    o->he1 = he1;
    o->hr1 = hr1;
    o->u_last = u;
    o->e_last = e;
    o->r_last = xd;
    double a = T / OSC_WINDOW;
    o->ms_u += a * (o->hu * o->hu - o->ms_u);
    o->ms_e += a * (o->he * o->he - o->ms_e);
    o->ms_r += a * (o->hr * o->hr - o->ms_r);
    o->ms_e0 += a * (e * e - o->ms_e0);
    int trip = 0;
    if (lim->u_rms > 0.0 && lim->e_rms > 0.0) {
        int over = o->ms_u > lim->u_rms * lim->u_rms && o->ms_e > lim->e_rms * lim->e_rms &&
                   o->ms_e > 4.0 * o->ms_r;
        o->over = over ? o->over + T : 0.0;
        trip |= o->over >= lim->time;
    }
    if (lim->swings > 0) {
        double span = OSC_RAIL * (u_hi - u_lo);
        int side = u >= u_hi - span ? 1 : (u <= u_lo + span ? -1 : 0);
        if (side != 0 && side != o->side) {
            /* an arrival at the other end: a swing if within OSC_SWING_S of the last one
             * and the loop is not tracking (its error's RMS over e_rms, when that is set):
             * a fast scan that follows its reference across the range is no fault */
            long long gap = o->ticks - o->side_tick;
            int astray = !(lim->e_rms > 0.0) || o->ms_e0 > lim->e_rms * lim->e_rms;
            o->swings = (o->side != 0 && gap * T <= OSC_SWING_S && astray) ? o->swings + 1 : 0;
            o->side = side;
            o->side_tick = o->ticks;
        }
        trip |= o->swings >= lim->swings;
    }
    o->ticks++;
    return trip;
}

long pz_osc_run(const pz_osc_limits *lim, double T, const double *u, const double *e,
                const double *xd, long n, double u_lo, double u_hi)
{
    pz_osc o;
    o.primed = 0;
    for (long i = 0; i < n; i++)
        if (pz_osc_step(&o, lim, T, u[i], e[i], xd[i], u_lo, u_hi))
            return i;
    return -1;
}

/* toward the safe voltage at ramp_rate (and never faster than the envelope's slew) */
static double ramp_to_safe(const pz_loop *L, double T)
{
    double rate = L->ramp_rate < L->env.slew ? L->ramp_rate : L->env.slew;
    double step = rate * T, d = L->safe_u - L->u;
    return fabs(d) <= step ? L->safe_u : L->u + (d > 0 ? step : -step);
}

/* the voltage the device reports it is at, where the backend has a new or held one (V):
 * the loop's own voltage becomes it; whether it holds (PZ_BACKEND_HELD: the device stays
 * there whatever is written, a disabled output) */
static int take_actual(pz_loop *L)
{
    double ua = NAN;
    if (!L->backend.readback)
        return 0;
    int rb = L->backend.readback(L->backend.ctx, &ua);
    if ((rb != 0 && rb != PZ_BACKEND_HELD) || !isfinite(ua))
        return 0;
    L->u = ua;
    return rb == PZ_BACKEND_HELD;
}

static void take_requests(pz_loop *L, double x)
{
    /* the bits are cleared once applied, so an owner that sees none pending also sees
     * their effect (state, setpoint, trajectory) */
    int req = __atomic_load_n(&L->requests, __ATOMIC_ACQUIRE);
    if (req & PZ_REQ_SHUTDOWN) {
        withdraw_pending(L);
        if (req & PZ_REQ_HOLD)
            cut_active(L);
        L->state = PZ_STATE_SHUTDOWN;
        __atomic_fetch_and(&L->requests, ~req, __ATOMIC_RELEASE);
        return;
    }
    if ((req & PZ_REQ_CLEAR_FAULT) && L->state == PZ_STATE_FAULT) {
        L->state = PZ_STATE_IDLE;
        L->fault = PZ_FAULT_NONE;
        L->streak = 0;
    }
    if ((req & PZ_REQ_DISABLE) && L->state == PZ_STATE_RUNNING)
        L->state = PZ_STATE_IDLE;
    if ((req & PZ_REQ_ENABLE) && L->state == PZ_STATE_IDLE && isfinite(x)) {
        /* bumpless: the controller restarts at rest where the actuator is (the voltage the
         * device reports, where the backend has a new or held one: outside closed loop the
         * loop ramps its own between postings); a refusal (parameters the controller does
         * not take) leaves the loop idle */
        take_actual(L);
        L->enable_status = pz_ctrl_init(L->ctrl, &L->ctrl->p, L->ctrl->T, x, L->u);
        if (L->enable_status == PZ_OK) {
            /* a fresh start: nothing from before plays on, and what is dropped is reported */
            L->x_hold = L->xd_last = x;
            cut_active(L);
            L->x_hold = x;
            withdraw_pending(L);
            L->ont_tol_now = L->ont_tol;        /* on target by the loop's own measure */
            L->ont_settle_now = L->ont_settle;
            L->state = PZ_STATE_RUNNING;
        }
    }
    if (req & PZ_REQ_HOLD) {
        cut_active(L);
        withdraw_pending(L);
    }
    if (__atomic_load_n(&L->params_seq, __ATOMIC_ACQUIRE) != L->params_applied) {
        double xr = isfinite(x) ? x : L->x_hold;
        /* a refusal keeps the parameters in force; the owner reads params_status */
        L->params_status = pz_ctrl_retune(L->ctrl, &L->pending_params, xr, L->x_hold);
        __atomic_store_n(&L->params_applied, L->params_applied + 1, __ATOMIC_RELEASE);
    }
    if (req & PZ_REQ_WITHDRAW)
        withdraw_pending(L);
    if (req & PZ_REQ_STALL)
        sleep_until(pz_now_ns() + (L->stall_ns > 0 ? L->stall_ns : 20 * L->period_ns));
    if (req)
        __atomic_fetch_and(&L->requests, ~req, __ATOMIC_RELEASE);
    /* a queued trajectory takes over at its start tick; the present one plays until then */
    if (__atomic_load_n(&L->pending_seq, __ATOMIC_ACQUIRE) != L->applied_seq &&
        L->tick >= L->pending.start_tick) {
        if (L->active.n > 0)
            L->traj_done_id = L->active.id;   /* replaced */
        L->active = L->pending;
        /* on its own clock: taken late (the owner handed it over after its start tick), it
         * plays from the sample of this tick, as planned, not from its first */
        long long late = L->tick - L->active.start_tick;
        L->active_start = L->active.start_tick;
        L->traj_index = late < L->active.n ? late : L->active.n - 1;
        L->traj_id = L->active.id;
        int own = L->active.tol > 0.0 && L->active.settle > 0;
        L->ont_tol_now = own ? L->active.tol : L->ont_tol;
        L->ont_settle_now = own ? L->active.settle : L->ont_settle;
        __atomic_store_n(&L->applied_seq, L->applied_seq + 1, __ATOMIC_RELEASE);
    }
}

long long pz_loop_run(pz_loop *L)
{
    const double T = L->period_ns * 1e-9;
    L->rt_status = rt_setup(L);
    long long next = pz_now_ns() + L->period_ns;
    L->t0_ns = next;
    while (L->state != PZ_STATE_DONE) {
        wait_until(next, L->spin_ns);
        long long wake = pz_now_ns();
        long long late = wake - next;
        if (late < 0)
            late = 0;
        /* overruns are counted, never absorbed: the schedule stays absolute */
        if (late > L->period_ns) {
            L->misses++;
            if (++L->streak >= L->overrun_limit)
                fault(L, PZ_FAULT_OVERRUN);
        } else {
            L->streak = 0;
        }
        if (late > L->late_max_ns)
            L->late_max_ns = late;
        L->hist[late / 1000 < PZ_HIST_BINS ? late / 1000 : PZ_HIST_BINS - 1]++;

        double x = NAN;
        int rs = L->backend.read(L->backend.ctx, &x);
        if (rs == PZ_BACKEND_STALE)
            fault(L, PZ_FAULT_STALE);
        else if (rs != 0)
            fault(L, PZ_FAULT_BACKEND);
        else if (!isfinite(x))
            fault(L, PZ_FAULT_SENSOR_NAN);
        else if (x < L->x_min || x > L->x_max)
            fault(L, PZ_FAULT_SENSOR_RANGE);
        take_requests(L, x);
        /* the sample's age at this tick, s: from its instant where the backend knows it */
        double age = L->ctrl->p.sensor_delay;
        long long t_sample = 0;
        if (L->measured_age && rs == 0 && L->backend.sample_time &&
            L->backend.sample_time(L->backend.ctx, &t_sample) == 0) {
            age = (next - t_sample) * 1e-9;
            if (age < 0.0)
                age = 0.0;
            pz_ctrl_set_age(L->ctrl, age);
        }

        double xd = L->x_hold, xd1 = 0.0, xd2 = 0.0;
        long long tid = 0;   /* the trajectory this tick's setpoint came from */
        int ended = 0;
        if (L->active.n > 0) {
            tid = L->active.id;
            long i = (long)L->traj_index;
            xd = L->active.x[i];
            xd1 = L->active.x1[i];
            xd2 = L->active.x2[i];
            if (++L->traj_index >= L->active.n) {
                ended = 1;
                L->traj_done_id = L->active.id;
                L->active.n = 0;
            }
        }
        /* the envelope: whatever the source, the setpoint neither leaves the range nor
         * moves faster than v_max; a cut setpoint is followed at rest */
        int cut_x = 0, cut_u = 0;
        xd = pz_bound(xd, L->xd_last, L->env.x_min, L->env.x_max, L->env.v_max * T, &cut_x);
        if (cut_x) {
            xd1 = (xd - L->xd_last) / T;
            xd2 = 0.0;
            L->setpoint_cuts++;
        }
        if (ended)
            L->x_hold = xd;
        L->xd_last = xd;
        double u;
        if (L->state == PZ_STATE_RUNNING) {
            u = pz_ctrl_step(L->ctrl, x, xd, xd1, xd2);
            double uc = u;
            u = pz_bound(uc, L->u, L->env.u_min, L->env.u_max, L->env.slew * T, &cut_u);
            if (cut_u)
                pz_ctrl_set_applied(L->ctrl, u);    /* the law knows what was applied */
            /* the guard watches the closed loop: not the open-loop kind (excite) */
            double lo = L->ctrl->p.u_min > L->env.u_min ? L->ctrl->p.u_min : L->env.u_min;
            double hi = L->ctrl->p.u_max < L->env.u_max ? L->ctrl->p.u_max : L->env.u_max;
            if (L->ctrl->p.kind != PZ_CTRL_OPEN &&
                pz_osc_step(&L->osc, &L->osc_lim, T, u, L->ctrl->e, xd, lo, hi)) {
                fault(L, PZ_FAULT_OSCILLATION);
                u = L->u;                           /* from here the ramp to safe takes over */
            }
        } else {
            L->osc.primed = 0;             /* the guard starts afresh at the next enable */
            /* outside closed loop, from the voltage the device reports it is at; held (an
             * output disabled: the device stays there whatever is written), there is nothing
             * to ramp, and a shutdown ends there (enabling the output to ramp it to the safe
             * voltage would step it) */
            int held = take_actual(L);
            u = pz_bound(held ? L->u : ramp_to_safe(L, T), L->u, L->env.u_min, L->env.u_max,
                         L->env.slew * T, &cut_u);
            pz_ctrl_set_applied(L->ctrl, u);
            if (L->state == PZ_STATE_SHUTDOWN && (held || u == L->safe_u))
                L->state = PZ_STATE_DONE;
        }
        if (cut_u)
            L->output_cuts++;
        if (L->backend.write(L->backend.ctx, u) != 0)
            fault(L, PZ_FAULT_BACKEND);
        L->u = u;
        long long done = pz_now_ns();
        if (done - wake > L->compute_max_ns)
            L->compute_max_ns = done - wake;

        double *r = L->ring + (L->seq % L->cap) * PZ_REC_FIELDS;
        r[PZ_REC_T] = (next - L->t0_ns) * 1e-9;
        r[PZ_REC_X] = x;
        r[PZ_REC_XD] = xd;
        /* the law's own error when it ran (the sample against the setpoint at the
         * sample's instant), else the sample against the setpoint of the tick */
        r[PZ_REC_E] = L->state == PZ_STATE_RUNNING ? L->ctrl->e : x - xd;
        r[PZ_REC_S] = L->ctrl->s;
        r[PZ_REC_U] = u;
        r[PZ_REC_H] = L->ctrl->h;
        r[PZ_REC_P_EST] = L->ctrl->p_est;
        r[PZ_REC_LATE] = late * 1e-9;
        r[PZ_REC_COMPUTE] = (done - wake) * 1e-9;
        /* on target: closed loop holding (no trajectory this tick) with |e| within the
         * tolerance for the settle ticks in a row */
        if (L->state == PZ_STATE_RUNNING && tid == 0 && L->active.n == 0 &&
            fabs(r[PZ_REC_E]) <= L->ont_tol_now) {
            if (L->ont_count < L->ont_settle_now)
                L->ont_count++;
        } else {
            L->ont_count = 0;
        }
        L->on_target = L->ont_count >= L->ont_settle_now;
        r[PZ_REC_FLAGS] = (double)(L->ctrl->flags | ((cut_x | cut_u) ? PZ_FLAG_ENVELOPE : 0)
                                   | (L->on_target ? PZ_FLAG_ON_TARGET : 0)
                                   | (L->state << PZ_REC_STATE_SHIFT)
                                   | (L->fault << PZ_REC_FAULT_SHIFT));
        r[PZ_REC_TRAJ] = (double)tid;
        r[PZ_REC_AGE] = age;
        __atomic_store_n(&L->seq, L->seq + 1, __ATOMIC_RELEASE);
        L->tick++;
        next += L->period_ns;
    }
    return L->tick;
}

int pz_ref_loop(long long period_ns, long long spin_ns, long n, long long *late_ns,
                int rt_priority)
{
    if (period_ns <= 0 || n < 0 || !late_ns || spin_ns < 0 || spin_ns >= period_ns)
        return PZ_EINVAL;
    pz_loop cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.rt_priority = rt_priority;
    cfg.rt_cpu = -1;
    int st = rt_setup(&cfg);
    long long next = pz_now_ns() + period_ns;
    for (long i = 0; i < n; i++) {
        wait_until(next, spin_ns);
        long long l = pz_now_ns() - next;
        late_ns[i] = l > 0 ? l : 0;
        next += period_ns;
    }
    return st;
}
