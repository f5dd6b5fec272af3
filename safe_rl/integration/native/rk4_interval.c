/* Fixed-step RK4 over one decision interval with goal-entry location, one lane at a time.
 *
 * The same arithmetic as safe_rl/integration/rk4.py and events.py (same step formula, the
 * same cubic Hermite interpolant, 10 bisections then 4 false-position steps), written as a
 * plain loop: no per-call tensor machinery, so an interval costs what its arithmetic costs.
 *
 * A system supplies, above this file (see NativeSystem in native.py):
 *   #define STATE_DIM n      number of state coordinates
 *   #define PREP_DIM p       columns of the prepared parameter (system.prepare_param)
 *   static void rhs(const double *c, const double *x, const double *q, double *dx);
 *   static double event(const double *c, const double *x);   -- <= 0 inside the goal
 *   static double lyapunov(const double *c, const double *x);  -- the CLF L(x)
 * where c are the system's constants and q the lane's prepared parameter.
 */
#include <math.h>
#include <stdint.h>

#define BISECTIONS 10
#define SECANTS 4

static void hermite(const double *x0, const double *f0, const double *x1, const double *f1,
                    double h, double s, double *out) {
    double s2 = s * s, s3 = s2 * s;
    double a = 2 * s3 - 3 * s2 + 1, b = s3 - 2 * s2 + s, c = 3 * s2 - 2 * s3, d = s3 - s2;
    for (int i = 0; i < STATE_DIM; i++)
        out[i] = a * x0[i] + b * h * f0[i] + c * x1[i] + d * h * f1[i];
}

static double event_at(const double *c, const double *x0, const double *f0, const double *x1,
                       const double *f1, double h, double s) {
    double xs[STATE_DIM];
    hermite(x0, f0, x1, f1, h, s, xs);
    return event(c, xs);
}

/* Fraction of the step [x0, x1] at the first entry (events.first_crossing, one lane). */
static double first_crossing(const double *c, const double *x0, const double *f0, const double *x1,
                             const double *f1, double h, double g0) {
    double g_mid = event_at(c, x0, f0, x1, f1, h, 0.5), g_end = event(c, x1);
    int in_first = g_mid <= 0;
    double a = in_first ? 0.0 : 0.5, b = in_first ? 0.5 : 1.0;
    double ga = in_first ? g0 : g_mid, gb = in_first ? g_mid : g_end;
    (void)g_end;
    for (int i = 0; i < BISECTIONS + SECANTS; i++) {
        double s;
        if (i < BISECTIONS) {
            s = 0.5 * (a + b);
        } else {
            double denom = (ga - gb == 0) ? 1.0 : ga - gb;
            s = a + (b - a) * ga / denom;
            s = s < 0.0 ? 0.0 : (s > 1.0 ? 1.0 : s);
        }
        double gs = event_at(c, x0, f0, x1, f1, h, s);
        if (gs <= 0) { b = s; gb = gs; } else { a = s; ga = gs; }
    }
    return g0 <= 0 ? 0.0 : b;
}

/* One lane over [0, duration] in `substeps` RK4 steps with q held: writes the end state (or the
 * state at the goal entry) to x and the entry time (duration if none) to t_hit; returns hit. */
static int rk4_lane(const double *c, const double *x0, const double *ql, double duration, int64_t substeps,
                    double *x, double *t_hit) {
    const double h = duration / (double)substeps;
    double k1[STATE_DIM], k2[STATE_DIM], k3[STATE_DIM], k4[STATE_DIM];
    double xn[STATE_DIM], kn[STATE_DIM], tmp[STATE_DIM];
    for (int i = 0; i < STATE_DIM; i++) x[i] = x0[i];
    rhs(c, x, ql, k1);
    double g0 = event(c, x), t = 0.0;
    *t_hit = duration;
    for (int64_t step = 0; step < substeps; step++) {
        for (int i = 0; i < STATE_DIM; i++) tmp[i] = x[i] + 0.5 * h * k1[i];
        rhs(c, tmp, ql, k2);
        for (int i = 0; i < STATE_DIM; i++) tmp[i] = x[i] + 0.5 * h * k2[i];
        rhs(c, tmp, ql, k3);
        for (int i = 0; i < STATE_DIM; i++) tmp[i] = x[i] + h * k3[i];
        rhs(c, tmp, ql, k4);
        for (int i = 0; i < STATE_DIM; i++)
            xn[i] = x[i] + (h / 6.0) * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
        rhs(c, xn, ql, kn);
        double g1 = event(c, xn);
        if (event_at(c, x, k1, xn, kn, h, 0.5) <= 0 || g1 <= 0 || g0 <= 0) {
            double s = first_crossing(c, x, k1, xn, kn, h, g0);
            hermite(x, k1, xn, kn, h, s, tmp);
            for (int i = 0; i < STATE_DIM; i++) x[i] = tmp[i];
            *t_hit = t + s * h;
            return 1;
        }
        for (int i = 0; i < STATE_DIM; i++) { x[i] = xn[i]; k1[i] = kn[i]; }
        g0 = g1;
        t = t + h;
    }
    return 0;
}

/* Integrate n lanes over [0, duration] in `substeps` RK4 steps with each lane's q held.
 * x0: (n, STATE_DIM), q: (n, PREP_DIM), row-major. Writes the end state (or the state at the
 * goal entry), whether the lane entered the goal, and the entry time (duration if not).
 * With use_clf, a lane whose end (or entry) is not within clf.descent_allowance of L at its start
 * is integrated again with twice the substeps, up to RK4_REFINEMENTS times (written above this
 * file from rk4.REFINEMENTS), and ends NaN (no hit) if it still is not: integrate_rk4's rule. */
void safe_rl_rk4_interval(int64_t n, const double *x0, const double *q, const double *c,
                          double duration, int64_t substeps, int64_t use_clf, double slack,
                          double *x_out, uint8_t *hit_out, double *time_out) {
    for (int64_t lane = 0; lane < n; lane++) {
        const double *ql = q + lane * PREP_DIM, *xl = x0 + lane * STATE_DIM;
        double *x = x_out + lane * STATE_DIM, t_hit;
        int hit = rk4_lane(c, xl, ql, duration, substeps, x, &t_hit);
        if (use_clf) {
            double l_start = lyapunov(c, xl);
            double l_floor = isnan(l_start) || l_start > 0.0 ? l_start : 0.0;  /* torch.clamp_min */
            for (int r = 1; !(lyapunov(c, x) <= l_floor + slack * (t_hit / duration)); r++) {
                if (r > RK4_REFINEMENTS) {  /* no refinement keeps L within its allowance */
                    for (int i = 0; i < STATE_DIM; i++) x[i] = NAN;
                    hit = 0;
                    t_hit = duration;
                    break;
                }
                hit = rk4_lane(c, xl, ql, duration, substeps << r, x, &t_hit);
            }
        }
        hit_out[lane] = (uint8_t)hit;
        time_out[lane] = t_hit;
    }
}
