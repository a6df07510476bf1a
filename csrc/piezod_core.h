/* piezod C core: the one header, used both by the C sources and as the cffi cdef.
 *
 * Units are SI throughout: metres, volts, seconds, kilograms, newtons.
 * Every function works on caller-owned structs; nothing here allocates, does I/O or
 * touches globals.  The header is kept free of preprocessor conditionals so that
 * cffi can read it as it is (the build strips nothing but comments); array lengths are the
 * constants' expressions, which cffi evaluates.
 */

#define PZ_OK 0
#define PZ_EINVAL -1
#define PZ_ERANGE -2

#define PZ_MAX_DELAY 64       /* ticks of delay the plant and the predictor can model */
#define PZ_NOISE_BLOCK 64     /* sensor noise samples drawn at a time (pz_plant_measure) */

/* controller kinds */
#define PZ_CTRL_OPEN 0
#define PZ_CTRL_PI 1
#define PZ_CTRL_SMCPE 2
#define PZ_CTRL_SMCPE_PID 3

/* switching functions, eq. (8) and (9) */
#define PZ_SW_SAT 0
#define PZ_SW_SGN 1

/* flags set in pz_ctrl.flags on each step */
#define PZ_FLAG_SAT_HIGH 1
#define PZ_FLAG_SAT_LOW 2
#define PZ_FLAG_SLEW 4
#define PZ_FLAG_ENVELOPE 8      /* the loop's envelope cut the setpoint or the output (loop only) */
#define PZ_FLAG_ON_TARGET 16    /* on target (loop only): closed loop, no trajectory playing, and
                                 * |e| within the tolerance for the settle ticks in a row */

/* ---- voltage -> displacement curve (paper 2.2.1): x = p1 u^3 + p2 u^2 + p3 u + p4 ---- */
typedef struct {
    double p1, p2, p3, p4;   /* m/V^3, m/V^2, m/V, m */
    double u_min, u_max;     /* drive range, V */
} pz_curve;

double pz_curve_eval(const pz_curve *c, double u);    /* m */
double pz_curve_slope(const pz_curve *c, double u);   /* m/V */
/* Inverse on [u_min, u_max]; x outside the curve's image is clamped to the end voltage
 * and *status (if not NULL) is set to PZ_ERANGE, else PZ_OK. */
double pz_curve_inverse(const pz_curve *c, double x, int *status);
/* The same, starting Newton's iteration from a guess (V) such as the last answer. */
double pz_curve_inverse_near(const pz_curve *c, double x, double guess, int *status);
/* PZ_OK when the curve is strictly increasing on the drive range, else PZ_EINVAL. */
int pz_curve_check(const pz_curve *c);

/* ---- Bouc-Wen hysteresis, eq. (2): h' = a d u' - b |u'| |h|^(n-1) h - g u' |h|^n ---- */
typedef struct {
    double alpha;   /* 1 */
    double beta;    /* 1/(V m^(n-1)) */
    double gamma;   /* 1/(V m^(n-1)) */
    double n;       /* >= 1 */
    double d;       /* m/V, the linear piezo coefficient in alpha*d*u' */
} pz_bw;

/* h after the input moves monotonically by du volts from a state h (m).  Eq. (2) is
 * rate-independent, so only du matters: exact for n = 1, RK4 in u for other n. */
double pz_bw_advance(const pz_bw *p, double h, double du);
/* The same as the ticks take it: the inline step of piezod_inline.h, and pz_bw_advance for
 * the steps it leaves.  The same h to rounding (exported for the tests). */
double pz_bw_tick(const pz_bw *p, double h, double du);

/* ---- third-order state-variable filter: y, y', y'' of a Butterworth-filtered input ---- */
typedef struct {
    double z[3];       /* y (input unit), y' (per s), y'' (per s^2) */
    double phi[9];     /* exact zero-order-hold transition over one tick, row-major */
    double gam[3];
} pz_svf;

/* omega: bandwidth, rad/s; T: tick, s; y0: initial (steady) value. */
int pz_svf_init(pz_svf *f, double omega, double T, double y0);
void pz_svf_update(pz_svf *f, double input);

/* ---- Prandtl-Ishlinskii hysteresis (plant only): a weighted sum of stop operators ----
 * Each stop (elastic-plastic) operator of threshold r (V) has an output s (V) that follows
 * the input's changes and saturates at +-r: s <- min(max(s + du, -r), r), exact for any
 * monotonic move du however large (the operator is rate-independent), so one update per
 * change of the held voltage.  The plant's hysteresis is
 *   h = offset + sum_i w_i s_i   (m)
 * and, as with Bouc-Wen, x is driven by curve(u) - h: the curve is the loop's average (h
 * averages to 0 over the two branches of a loop away from its ends).  Since s = u - z for the
 * play operator's state z, the drive is curve(u) - (sum w) u - offset + sum_i w_i play_i[u]:
 * a Prandtl-Ishlinskii (play) model with a memoryless cubic, which a loop bent by a
 * nonlinear curve needs (the pure play sum's branches are point-symmetric).  Right after a
 * reversal every stop moves, so dh/du <= the sum of the positive weights; the loop is
 * monotonic when the curve's slope exceeds it everywhere (checked in piezod.params).  The
 * model has return-point memory and the wiping-out property; Bouc-Wen has neither. */
#define PZ_PI_MAX 32          /* operators a Prandtl-Ishlinskii hysteresis may have */

typedef struct {
    int n;                   /* operators in use, 1..PZ_PI_MAX */
    double r[PZ_PI_MAX];     /* thresholds, V, strictly ascending, >= 0 */
    double w[PZ_PI_MAX];     /* weights, m/V */
    double offset;           /* m */
} pz_pi;

/* the plant's hysteresis kinds (pz_plant_params.hyst_kind); 0 so that a zeroed struct is
 * Bouc-Wen */
#define PZ_HYST_BW 0          /* h by eq. (2) (pz_plant_params.bw) */
#define PZ_HYST_PI 1          /* h by the stop operators (pz_plant_params.pi) */

/* PZ_OK for 1..PZ_PI_MAX operators, finite thresholds strictly ascending from >= 0, finite
 * weights and a finite offset (the loop's monotonicity needs the curve: piezod.params). */
int pz_pi_check(const pz_pi *p);
/* The stops' outputs s (V, p->n of them) after the input moves monotonically by du (V);
 * returns h (m). */
double pz_pi_update(const pz_pi *p, double *s, double du);
/* h (m) of the stops' outputs s (V) without moving them. */
double pz_pi_output(const pz_pi *p, const double *s);

/* ---- simulated plant, eq. (1) + (2) with the cubic curve ---- */
typedef struct {
    double m, b, k;          /* kg, N s/m, N/m */
    pz_curve curve;          /* replaces d*u in eq. (1) */
    pz_bw bw;                /* hyst_kind PZ_HYST_BW */
    int hyst_kind;           /* PZ_HYST_*: what drives x (0, Bouc-Wen, in a zeroed struct) */
    pz_pi pi;                /* hyst_kind PZ_HYST_PI */
    int substeps;            /* substeps per tick (exact steps, inputs held in each) */
    double noise_rms;        /* sensor noise, m (Gaussian, seeded) */
    double sensor_lsb;       /* sensor quantum, m; 0 = none */
    double dac_lsb;          /* output quantum, V; 0 = none */
    double actuator_delay;   /* transport delay of the command, ticks, 0..PZ_MAX_DELAY; a
                                fraction f changes the voltage f of a tick after the tick */
    double sensor_delay;     /* age of each sample, ticks, 0..PZ_MAX_DELAY: the position
                                that long before the tick (cubic Hermite between ticks) */
    double creep_gain;       /* creep: static extra displacement as a fraction of the curve, 1 */
    double creep_tau;        /* creep time constant, s */
    double p_const;          /* constant perturbation force, N */
    double p_amp, p_freq;    /* sinusoidal perturbation force, N, Hz */
} pz_plant_params;

typedef struct {
    pz_plant_params p;
    double T;                 /* tick, s */
    double t;                 /* time, s */
    double x, v, h;           /* m, m/s, m.  h is the hysteresis, what the quasi-static
                                 position falls short of the curve (the loop average) by:
                                 eq. (2)'s state, or the stops' sum (PZ_HYST_PI) */
    double pi_s[PZ_PI_MAX];   /* the stop operators' outputs, V (PZ_HYST_PI) */
    double creep;             /* creep state, m */
    double u;                 /* voltage applied now, V */
    double line[PZ_MAX_DELAY + 1];   /* delay line of commands, V */
    int head;
    int delay_n;                     /* actuator_delay's whole ticks, and its fraction */
    double delay_f;
    double seg_phi[18], seg_gam[18]; /* exact steps over the two parts of a tick that a
                                        fractional actuator delay splits it into */
    double past_x[PZ_MAX_DELAY + 2], past_v[PZ_MAX_DELAY + 2];  /* true x, v at past ticks */
    int past_head;
    double phi[9], gam[9];    /* exact step of one substep: states (x, v, creep), inputs
                                 (curve(u), h, force), row-major */
    unsigned long long rng;
    double zig_x[129];        /* ziggurat of the sensor noise: layer widths (standard */
    double zig_r[128];        /* deviates) and the inner share of each layer */
    double ahead[PZ_NOISE_BLOCK];    /* sensor noise drawn ahead, m */
    int ahead_n, ahead_i;     /* samples in it, next one */
} pz_plant;

/* PZ_OK for positive finite m, b, k, a monotonic curve and a Bouc-Wen model with n >= 1. */
int pz_model_check(double m, double b, double k, const pz_curve *curve, const pz_bw *bw);
int pz_plant_check(const pz_plant_params *p);
/* At rest at voltage u0 (creep settled) in the virgin state: h = 0 with Bouc-Wen; with a
 * PI hysteresis every stop at s = 0 (the demagnetised state, at mid-range the loop's
 * centre), h = offset; T the tick. */
int pz_plant_init(pz_plant *pl, const pz_plant_params *p, double T, double u0,
                  unsigned long long seed);
/* The rest voltage that puts the virgin plant at position x; *status as for the inverse. */
double pz_plant_rest_voltage(const pz_plant_params *p, double x, int *status);
/* The position (m) of the virgin plant at rest at voltage u (V, clamped to the drive range). */
double pz_plant_rest_position(const pz_plant_params *p, double u);
/* Position with noise and quantisation, m.  The seeded noise stream is drawn PZ_NOISE_BLOCK
 * samples at a time (the same stream in the same order), so that in a batch run its
 * generator runs apart from the closed loop's chain of dependent steps. */
double pz_plant_measure(pz_plant *pl);
double pz_plant_quantize(const pz_plant *pl, double u); /* what the DAC makes of u, V */
/* The value `age` ticks before the newest of the past ticks' values xs (with their
 * derivatives vs, per s) in a ring of PZ_MAX_DELAY + 2 whose newest is at head: cubic
 * Hermite between the two ticks around it; T the tick, s.  age in [0, PZ_MAX_DELAY]. */
double pz_past_hermite(const double *xs, const double *vs, int head, double T, double age);
/* The plant's present x, v into its ring of past ticks (pz_plant_step does it when
 * sensor_delay > 0; the controller's predictor, for its model, always) */
void pz_plant_remember(pz_plant *pl);
void pz_plant_step(pz_plant *pl, double u_cmd);          /* one tick with u_cmd held */

/* ---- controllers (paper 2.3) ---- */
typedef struct {
    int kind;                /* PZ_CTRL_* */
    int switching;           /* PZ_SW_* */
    int hyst_comp;           /* 1: the law uses the model's h (Section 3.1), 0: h left out */
    double m, b, k;          /* nominal model, kg, N s/m, N/m */
    pz_curve curve;
    pz_bw bw;
    double lambda1;          /* 1/s (lambda of the PD surface, lambda1 of the PID one) */
    double lambda2;          /* 1/s^2 (PID surface only) */
    double eta;              /* switching gain, V */
    double delta;            /* boundary layer, m/s */
    double reach;            /* reaching rate beyond the boundary layer, 1/s (0: none) */
    double kp;               /* PI: V/m */
    double ki;               /* PI: V/(m s) */
    double filter_omega;     /* differentiator / estimator bandwidth, rad/s */
    double u_min, u_max;     /* output clamp, V */
    double slew;             /* slew limit, V/s */
    /* the loop's delays, s: each sample's age when the law uses it, and from the tick to
     * the instant its voltage reaches the actuator.  The error the law reports is the
     * sample against the reference at the sample's instant; with predict = 1 the law acts
     * on the position predicted at the actuation instant (a Smith predictor over the
     * nominal model) against the reference at that instant.  All 0: the undelayed law. */
    double sensor_delay, actuator_delay;
    int predict;
    /* how the law takes the model's h when hyst_comp = 1 (docs/controller.md, "Hysteresis
     * compensation"): PZ_HCOMP_LAW, the implicit solve curve(u) - h(u) = w with h along the
     * applied voltage; PZ_HCOMP_REFERENCE, h along the model's inverse of the reference
     * (x_d + (b/k) x_d' + (m/k) x_d''), a known signal added to the inverse and to the
     * estimator's input, so the feedback's inverse gain stays 1/curve'(u) */
    int hyst_mode;
    /* bandwidth of a second position filter whose x'' the law uses in place of F's, rad/s
     * (0: F's own, filter_omega); the estimator's F is unchanged */
    double accel_omega;
} pz_ctrl_params;

#define PZ_HCOMP_LAW 0
#define PZ_HCOMP_REFERENCE 1

/* V/s: the rate at which the open kind's offset (the voltage it started from less its
 * feedforward) goes to 0, so that it arrives at its feedforward without a step */
#define PZ_OPEN_OFFSET_RATE 10

typedef struct {
    pz_ctrl_params p;
    double T;
    pz_svf fx;               /* position filter: x, x', x'' */
    pz_svf fv;               /* the same filter on curve(u) - h: the "delayed input" of eq. (3) */
    double u;                /* last applied voltage, V */
    double h;                /* model hysteresis at u, m */
    double integ;            /* integral of e, m s (PID surface), PI integrator, V, or the
                                open kind's offset to its feedforward, V (to 0 at
                                PZ_OPEN_OFFSET_RATE) */
    double e, e1, s, p_est;  /* m, m/s, m/s, N (last step) */
    double u_raw;            /* law output before the clamps, V */
    double u_prev, h_prev;   /* applied voltage and model h one tick before, V, m */
    double u_sol;            /* last inverse the law solved for (in the drive range), V */
    double x_last;           /* last measured position, m */
    double m_k, inv_delta, integ_lim;  /* from p, set with it: m/k (s^2), 1/delta (s/m),
                                          delta/lambda2 (m s); divisions off the tick */
    int flags;               /* PZ_FLAG_* of the last step */
    /* the predictor: the nominal model driven by the voltages applied, run actuator_delay
     * ahead of the ticks, with its past positions (model.past_x, newest at past_head) */
    pz_plant model;
    double ds_ticks, da_ticks;   /* the delays in ticks, from p */
    int model_ready;             /* the model is built (predict, with a delay in p) */
    double age;              /* the next sample's age, ticks (pz_ctrl_set_age), < 0: ds_ticks */
    double x_pred;           /* the position the law used last, m */
    /* PZ_HCOMP_REFERENCE: the model's inverse of the reference, V, and its h there, m */
    double u_ref, h_ref;
    int ref_seed;            /* 1: the next step seeds u_ref where the reference is, h_ref held */
    /* 1: the open kind's next step takes its offset (integ), so that it starts from the
     * voltage applied (at enable and at every retune); the offset then goes to 0 */
    int open_seed;
    pz_svf fa;               /* accel_omega > 0: the second position filter (its x'') */
} pz_ctrl;

/* The switching function of eq. (8) (PZ_SW_SGN) or (9) (PZ_SW_SAT, layer delta, m/s). */
double pz_switching(int kind, double s, double delta);
int pz_ctrl_check(const pz_ctrl_params *p, double T);
/* At rest: position x0 (m) measured, voltage u0 (V) applied, model h = 0. */
int pz_ctrl_init(pz_ctrl *c, const pz_ctrl_params *p, double T, double x0, double u0);
/* One tick: measured x, reference x_d, x_d', x_d'' (m, m/s, m/s^2) -> voltage (V). */
double pz_ctrl_step(pz_ctrl *c, double x, double xd, double xd1, double xd2);
/* The age (s) of the sample the next step is given, as measured (the loop sets it from
 * the backend's sample times); it stands for sensor_delay in that one step. */
void pz_ctrl_set_age(pz_ctrl *c, double age_s);
/* Tell the controller what was really applied (e.g. after DAC quantisation), V. */
void pz_ctrl_set_applied(pz_ctrl *c, double u);
/* Change parameters while running, keeping u continuous (bumpless).  A change of the
 * predictor or of its delays shifts the predicted position by what the model moved over the
 * delay: nothing at rest, a step in the law's input while moving (the daemon retunes only
 * while holding). */
int pz_ctrl_retune(pz_ctrl *c, const pz_ctrl_params *p, double x, double xd);

/* ---- batch runner: plant + controller for n ticks, every signal into caller arrays ---- */
typedef struct {
    double *x;        /* measured position, m */
    double *x_true;   /* true position, m */
    double *e;        /* m */
    double *s;        /* m/s */
    double *u;        /* applied voltage, V */
    double *h;        /* controller's hysteresis estimate, m */
    double *p_est;    /* perturbation estimate, N */
} pz_trace;           /* any pointer may be NULL */

int pz_run(pz_plant *pl, pz_ctrl *c, const double *xd, const double *xd1,
           const double *xd2, long n, pz_trace *out);
/* The same, always in the build for the baseline instruction set.  pz_run takes a build
 * for AVX2 with FMA where the CPU has them ("avx2+fma" from pz_run_isa, else "baseline"):
 * its results differ from this one's in the last bits, FMA rounding once where a multiply
 * and an add round twice. */
int pz_run_base(pz_plant *pl, pz_ctrl *c, const double *xd, const double *xd1,
                const double *xd2, long n, pz_trace *out);
const char *pz_run_isa(void);
/* The controller alone over recorded measurements x[i] (m): u[i] (V) out. */
int pz_ctrl_run(pz_ctrl *c, const double *x, const double *xd, const double *xd1,
                const double *xd2, long n, double *u);
/* Open loop: voltages u[i] (V) applied tick by tick; x_meas, x_true, h may be NULL. */
int pz_run_open(pz_plant *pl, const double *u, long n, double *x_meas, double *x_true,
                double *h);

/* ---- the real-time loop (piezod_loop.c) ----
 * pz_loop_run() is called once from a thread of the owner's and returns when shut down.
 * It sleeps to absolute deadlines on CLOCK_MONOTONIC; per tick: backend read -> controller
 * step -> backend write -> one record into the telemetry ring.  The owner talks to it only
 * through the request/trajectory calls below (lock-free, one owner thread). */

#define PZ_STATE_IDLE 0       /* output held at (or ramping to) the safe voltage */
#define PZ_STATE_RUNNING 1    /* closed loop */
#define PZ_STATE_FAULT 2      /* ramping to the safe voltage until the fault is cleared */
#define PZ_STATE_SHUTDOWN 3   /* ramping to the safe voltage, then the loop returns */
#define PZ_STATE_DONE 4

#define PZ_FAULT_NONE 0
#define PZ_FAULT_SENSOR_NAN 1
#define PZ_FAULT_SENSOR_RANGE 2
#define PZ_FAULT_OVERRUN 3
#define PZ_FAULT_BACKEND 4
#define PZ_FAULT_STALE 6      /* no new sensor sample for stale_limit ticks */
#define PZ_FAULT_OSCILLATION 7    /* the closed loop oscillates or swings rail to rail */

#define PZ_REQ_ENABLE 1
#define PZ_REQ_DISABLE 2
#define PZ_REQ_CLEAR_FAULT 4
#define PZ_REQ_SHUTDOWN 8
#define PZ_REQ_HOLD 16        /* abort: hold the present setpoint */
#define PZ_REQ_STALL 32       /* test hook: the next tick sleeps stall_ns (0: 20 periods) */
#define PZ_REQ_WITHDRAW 64    /* take back the mailbox's trajectory (a newer one supersedes it) */

/* one record a tick in the ring: PZ_REC_FIELDS doubles, columns PZ_REC_* (units in
 * piezod/records.py, which piezod.core.rtloop checks against these) */
#define PZ_REC_T 0            /* tick time since the loop started, s */
#define PZ_REC_X 1            /* position read, m */
#define PZ_REC_XD 2           /* setpoint, m */
#define PZ_REC_E 3            /* x - x_d, m: the sample against the setpoint at the sample's
                                 instant (its age back from the tick) */
#define PZ_REC_S 4            /* sliding variable, m/s */
#define PZ_REC_U 5            /* output, V */
#define PZ_REC_H 6            /* Bouc-Wen state, m */
#define PZ_REC_P_EST 7        /* perturbation estimate, N */
#define PZ_REC_LATE 8         /* wake-up lateness, s */
#define PZ_REC_COMPUTE 9      /* read to record, s */
#define PZ_REC_FLAGS 10       /* PZ_FLAG_* | state << PZ_REC_STATE_SHIFT | fault << PZ_REC_FAULT_SHIFT */
#define PZ_REC_TRAJ 11        /* id of the trajectory playing, 0 = none */
#define PZ_REC_AGE 12         /* age of the sample read at the tick, s (backend sample times;
                                 else the controller's sensor_delay) */
#define PZ_REC_FIELDS 13
#define PZ_REC_FLAG_MASK 255
#define PZ_REC_STATE_SHIFT 8
#define PZ_REC_STATE_MASK 15
#define PZ_REC_FAULT_SHIFT 12
#define PZ_REC_FAULT_MASK 15
#define PZ_HIST_BINS 4096     /* lateness histogram, 1 us bins */

#define PZ_RT_FIFO_OK 1
#define PZ_RT_FIFO_REFUSED 2
#define PZ_RT_MLOCK_OK 4
#define PZ_RT_MLOCK_REFUSED 8
#define PZ_RT_AFFINITY_OK 16
#define PZ_RT_AFFINITY_REFUSED 32
#define PZ_RT_SLACK_OK 64

typedef struct {
    int (*read)(void *ctx, double *x);   /* position, m; 0 = ok */
    int (*write)(void *ctx, double u);   /* voltage, V; 0 = ok */
    /* optional: the voltage the actuator is at, as the device reports it (V); 0 = known,
     * PZ_BACKEND_HELD = known and staying there whatever is written.  Outside closed loop
     * the loop ramps from it (holds it, when held), so a device that was reset, replugged or
     * left enabled by someone else never sees a step, and a loop that closes starts from
     * it.  NULL: what was last written. */
    int (*readback)(void *ctx, double *u);
    /* optional: the instant the sample last read was taken, ns on CLOCK_MONOTONIC; 0 = known.
     * The loop gives the controller each sample's age from it.  NULL: sensor_delay. */
    int (*sample_time)(void *ctx, long long *t_ns);
    void *ctx;
} pz_backend;

/* The actuator's hard bounds, from the configuration, applied by the loop to every setpoint
 * and every output whatever their source (trajectory, move, hold, ramp, enable, fault,
 * shutdown).  A value outside a range only moves back towards it (a setpoint may start
 * outside, at rest at 0 V), and never faster than the rate limit: no step, by construction. */
typedef struct {
    double x_min, x_max;     /* setpoint range, m */
    double v_max;            /* setpoint speed, m/s: a larger change in one tick is cut */
    double u_min, u_max;     /* output range, V */
    double slew;             /* output slew, V/s */
} pz_envelope;
/* PZ_OK if the bounds are finite, ordered and the rates positive */
int pz_envelope_check(const pz_envelope *e);
/* `want` bounded against `last`: into [lo, hi] (never farther out than last), within
 * `step` of last; a non-finite want gives last.  *cut is set when it was changed. */
double pz_bound(double want, double last, double lo, double hi, double step, int *cut);

typedef struct {
    const double *x, *x1, *x2;   /* m, m/s, m/s^2, one sample per tick (owner-owned) */
    long n;
    long long start_tick;        /* the tick it takes over at (the present one plays on) */
    long long id;
    double tol;                  /* on target after it: |e| within tol (m) for settle ticks */
    long long settle;            /* in a row; tol <= 0 or settle <= 0: the loop's own */
} pz_traj;

/* The oscillation guard, run on each closed-loop tick by the loop: it trips when, for
 * lim.time s in a row, the output above 5 Hz (first-order high-pass) has an RMS over lim.u_rms
 * and the error above 5 Hz (second-order high-pass: a slow tracking error is no oscillation)
 * an RMS over lim.e_rms and over twice the setpoint's own (a reference the loop is asked to
 * follow fast is no oscillation either), each RMS an exponential average over 0.2 s; or when
 * the output reaches within 5 % of each end of [u_lo, u_hi] in turn lim.swings times, each
 * within 0.5 s of the last with the error's own RMS over lim.e_rms.  A limit 0 turns its test
 * off.  The loop runs it on closed-loop ticks of a closed-loop kind (not PZ_CTRL_OPEN), over
 * the output range the controller and the envelope leave. */
typedef struct {
    double u_rms;                /* V */
    double e_rms;                /* m */
    double time;                 /* s */
    int swings;
} pz_osc_limits;

typedef struct {
    int primed;                  /* 0 after a reset: the next step takes its inputs as the last */
    double u_last, e_last, r_last;   /* last tick's output (V), error and setpoint (m) */
    double hu, he1, he, hr1, hr; /* the high-passed output (V), error and setpoint (m): first
                                    stage (1) and second */
    double ms_u, ms_e, ms_r;     /* their mean squares, V^2, m^2 */
    double ms_e0;                /* the error's own mean square, m^2 */
    double over;                 /* s the first test has been over its limits */
    int side, swings;            /* the end of the range reached last (+1 high, -1 low) */
    long long ticks, side_tick;  /* steps taken, the one that arrived at that end */
} pz_osc;

void pz_osc_reset(pz_osc *o);
/* One closed-loop tick of output u (V), error e and setpoint xd (m), T the tick (s), [u_lo,
 * u_hi] the output range (V): 1 when the guard trips, else 0. */
int pz_osc_step(pz_osc *o, const pz_osc_limits *lim, double T, double u, double e, double xd,
                double u_lo, double u_hi);
/* The same over a recorded run of n ticks from a reset: the first tick it trips at, or -1 */
long pz_osc_run(const pz_osc_limits *lim, double T, const double *u, const double *e,
                const double *xd, long n, double u_lo, double u_hi);

typedef struct {
    /* configuration, set before pz_loop_run */
    long long period_ns;
    int overrun_limit;           /* consecutive late ticks that fault */
    double x_min, x_max;         /* plausible sensor range, m */
    double safe_u;               /* safe voltage, V (inside env's output range) */
    double ramp_rate;            /* V/s towards the safe voltage (env.slew bounds it too) */
    pz_envelope env;             /* hard bounds on every setpoint and output */
    int rt_priority;             /* SCHED_FIFO priority, 0 = do not ask */
    int rt_mlock, rt_cpu;        /* mlockall if 1; CPU to pin to, -1 = none */
    long long spin_ns;           /* busy-wait this long before each deadline, 0 = sleep to it */
    long long stall_ns;          /* test hook: how long PZ_REQ_STALL stalls the loop */
    int measured_age;            /* 1: each sample's age, from backend.sample_time, is the
                                    controller's sensor delay for its tick */
    double ont_tol;              /* on target (PZ_FLAG_ON_TARGET): |e| within this, m, */
    long long ont_settle;        /* for this many ticks in a row (>= 1); a trajectory's own
                                    tol and settle replace them from its start */
    pz_osc_limits osc_lim;       /* the oscillation guard (PZ_FAULT_OSCILLATION) in closed
                                    loop (pz_osc_step) */
    pz_osc osc;
    pz_backend backend;
    pz_ctrl *ctrl;
    double *ring;                /* cap x PZ_REC_FIELDS doubles, owner-owned */
    long cap;
    /* loop -> owner (read with pz_loop_get) */
    long long seq;               /* records written */
    long long tick;
    int state, fault, rt_status;
    long long misses, late_max_ns, compute_max_ns, streak;
    long long hist[PZ_HIST_BINS];
    long long traj_id, traj_index, traj_done_id, active_start;
    long long traj_withdrawn_id;     /* last trajectory taken back from the mailbox unplayed
                                      * (hold, enable, fault, shutdown) */
    long long traj_cut_id;           /* last trajectory stopped before its end (hold, enable,
                                      * fault, shutdown): done, but cut short */
    double x_hold, u;
    int on_target;               /* PZ_FLAG_ON_TARGET of the last tick */
    long long ont_count;         /* ticks in a row within the tolerance (up to the settle) */
    double ont_tol_now;          /* the tolerance (m) and settle (ticks) in force: the last */
    long long ont_settle_now;    /* trajectory's, else the loop's (and after an enable) */
    double xd_last;              /* the last setpoint, as the envelope let it through, m */
    long long setpoint_cuts, output_cuts;   /* ticks the envelope changed either */
    int enable_status;           /* PZ_OK, or pz_ctrl_init's refusal of the last enable */
    int params_status;           /* PZ_OK, or pz_ctrl_retune's refusal of the last retune */
    /* owner -> loop */
    int requests;
    pz_ctrl_params pending_params;   /* bumpless retune, taken at a tick's start */
    long long params_seq, params_applied;
    pz_traj pending;
    long long pending_seq, applied_seq;
    /* the loop's own */
    pz_traj active;
    long long t0_ns;
} pz_loop;

int pz_loop_init(pz_loop *L);
long long pz_loop_run(pz_loop *L);      /* returns the ticks run */
void pz_loop_request(pz_loop *L, int bits);
/* Queue a trajectory (arrays must live until traj_done_id or a newer one is active);
 * PZ_EINVAL if the previous one has not been taken yet. */
int pz_loop_set_traj(pz_loop *L, const pz_traj *t);
long long pz_loop_seq(const pz_loop *L);
/* Queue new controller parameters; PZ_EINVAL if the previous set is not taken yet. */
int pz_loop_set_params(pz_loop *L, const pz_ctrl_params *p);
long long pz_now_ns(void);
/* the simulated backend over a pz_plant */
int pz_sim_read(void *plant, double *x);
int pz_sim_write(void *plant, double u);

/* A mailbox backend for devices served by an I/O thread of the owner's (the APT serial
 * links): the loop takes the newest sample and leaves the newest voltage, and never waits.
 * A tick without a new sample holds the last one; stale_limit ticks in a row without one
 * make the read fail with PZ_BACKEND_STALE.  error != 0 (set by the I/O thread: device
 * lost, no reply) makes it fail with PZ_BACKEND_ERROR. */
#define PZ_BACKEND_ERROR 1
#define PZ_BACKEND_STALE 2
/* readback only: the device is at that voltage and stays there whatever is written (a
 * disabled output): outside closed loop the loop holds it, and a shutdown ends there */
#define PZ_BACKEND_HELD 3
typedef struct {
    double x;                    /* newest sample, m (I/O thread -> loop) */
    long long x_t_ns;            /* the instant it was taken, ns, CLOCK_MONOTONIC; 0 = unknown */
    long long x_seq;             /* twice the samples posted; odd while one is being posted */
    int error;
    double u;                    /* newest voltage, V (loop -> I/O thread) */
    long long u_seq;             /* voltages left */
    long long seen_seq;          /* the loop's own: the number of the sample it read last, */
    double seen_x;               /* that sample, m, */
    long long seen_t_ns;         /* and its instant */
    int stale, stale_limit;
    double u_actual;             /* the voltage the device is at, V (I/O thread -> loop) */
    long long u_actual_seq;      /* twice the voltages posted; odd while one is being posted */
    long long seen_actual_seq;   /* the loop's own: a posting is taken once */
    int actual_held;             /* the last posting holds: taken at every readback */
} pz_mailbox;
/* The device's voltage as read back or last written with its output on (0 when off), V;
 * the loop takes each posting once (readback fails until a new one comes), so a silent I/O
 * thread leaves the loop ramping from its own last voltage */
void pz_mailbox_post_actual(pz_mailbox *mb, double u);
/* The same, held (held != 0): the loop takes it at every readback until the next posting,
 * not once; for a device that stays at that voltage whatever the loop writes (a KPZ101 with
 * its output disabled is at 0 V), so the loop's own voltage never ramps away from it */
void pz_mailbox_post_actual_held(pz_mailbox *mb, double u, int held);
int pz_mailbox_readback(void *mb, double *u);
void pz_mailbox_post(pz_mailbox *mb, double x);
/* The same with the instant the sample was taken (ns, CLOCK_MONOTONIC) */
void pz_mailbox_post_at(pz_mailbox *mb, double x, long long t_ns);
/* the instant of the sample the loop's last read took; PZ_BACKEND_STALE when unknown */
int pz_mailbox_sample_time(void *mb, long long *t_ns);
void pz_mailbox_set_error(pz_mailbox *mb, int error);
/* the newest voltage and its sequence number */
double pz_mailbox_take(pz_mailbox *mb, long long *seq);
int pz_mailbox_read(void *mb, double *x);
int pz_mailbox_write(void *mb, double u);
/* C reference loop for the benchmark: n absolute-deadline waits with the loop's timer
 * slack and spin (and SCHED_FIFO at rt_priority if > 0) on the calling thread; lateness (ns)
 * out.  Returns the PZ_RT_* bits in force. */
int pz_ref_loop(long long period_ns, long long spin_ns, long n, long long *late_ns,
                int rt_priority);
