/* Adaptive Dormand-Prince RK5(4) over one decision interval with goal-entry location, one lane
 * at a time: the accelerator of safe_rl/integration/dopri5.py (integrate_dopri5 with h0 = None).
 *
 * Lane for lane the same arithmetic as the batched torch version: the same tableau and sums in
 * the same order, the scaled RMS error, the controller (dopri5.py's safety and factor range, error
 * floored at 1e-10), the step clipped to the interval's end and floored at MIN_STEP, the entry test
 * of events.detect_entry on each accepted step and the entry located by first_crossing (shared
 * with rk4_interval.c, which is compiled above this file). The tests hold it to the torch
 * version to rounding.
 *
 * The system's rhs/event/lyapunov and STATE_DIM/PREP_DIM come from above (see NativeSystem in
 * native.py). With use_clf, a step is accepted only if L at its end (or goal entry) lies within
 * the allowance of clf.descent_allowance, max(L(start), 0) + slack * elapsed / duration, and a
 * step rejected for L shrinks by DP_CLF_SHRINK at least (integrate_dopri5's lyapunov argument).
 */
#include <math.h>
#include <stdint.h>

/* DP_SAFETY, DP_MIN_FACTOR, DP_MAX_FACTOR, DP_MIN_STEP, DP_PACE_START and DP_CLF_SHRINK are written above this
 * file by native.kernel_source from the constants of dopri5.py (one definition of the controller). */

static const double DP_A[5][5] = {
    {1.0 / 5},
    {3.0 / 40, 9.0 / 40},
    {44.0 / 45, -56.0 / 15, 32.0 / 9},
    {19372.0 / 6561, -25360.0 / 2187, 64448.0 / 6561, -212.0 / 729},
    {9017.0 / 3168, -355.0 / 33, 46732.0 / 5247, 49.0 / 176, -5103.0 / 18656},
};
static const double DP_B5[6] = {35.0 / 384, 0.0, 500.0 / 1113, 125.0 / 192, -2187.0 / 6784, 11.0 / 84};
static const double DP_E[7] = {71.0 / 57600, 0.0, -71.0 / 16695, 71.0 / 1920, -17253.0 / 339200,
                               22.0 / 525, -1.0 / 40};

/* Integrate n lanes over [0, duration] with each lane's q held; returns 0. A lane that cannot
 * proceed ends NaN, as in integrate_dopri5: its state or first derivative is not finite (no
 * attempts), its next step would be no larger than DP_MIN_STEP, or it falls behind pace (behind_pace in
 * dopri5.py: past a tenth of max_attempts, less of the interval covered than its share of them). attempts_out[0]: the
 * largest number of attempts of any lane (the batched loop's count); attempts_out[1]: their sum. */
int64_t safe_rl_dopri5_interval(int64_t n, const double *x0, const double *q, const double *c,
                                double duration, double rtol, double atol, int64_t max_attempts,
                                int64_t use_clf, double slack, double *x_out, uint8_t *hit_out,
                                double *time_out, int64_t *attempts_out) {
    int64_t most = 0, total = 0;
    for (int64_t lane = 0; lane < n; lane++) {
        const double *ql = q + lane * PREP_DIM;
        double x[STATE_DIM], xs[STATE_DIM], xn[STATE_DIM], k[7][STATE_DIM];
        for (int i = 0; i < STATE_DIM; i++) x[i] = x0[lane * STATE_DIM + i];
        double t = 0.0, h = duration / 4, t_hit = duration;
        int hit = 0;
        rhs(c, x, ql, k[0]);
        int finite = 1;
        for (int i = 0; i < STATE_DIM; i++) finite = finite && isfinite(x[i]) && isfinite(k[0][i]);
        double l_start = use_clf ? lyapunov(c, x) : 0.0;
        finite = finite && isfinite(l_start);
        const double l_floor = isnan(l_start) || l_start > 0.0 ? l_start : 0.0;  /* torch.clamp_min */
        if (!finite) {  /* a state no step size can integrate: NaN out, not an endless loop */
            for (int i = 0; i < STATE_DIM; i++) x_out[lane * STATE_DIM + i] = NAN;
            hit_out[lane] = 0;
            time_out[lane] = duration;
            continue;
        }
        double g0 = event(c, x);
        int64_t attempts = 0;
        int active = 1;
        int stuck = 0;
        while (active) {
            ++attempts;
            double h_try = h < duration - t ? h : duration - t;
            if (h_try < DP_MIN_STEP) h_try = DP_MIN_STEP;
            for (int s = 0; s < 5; s++) {
                for (int i = 0; i < STATE_DIM; i++) {
                    double incr = 0.0;
                    for (int j = 0; j <= s; j++)
                        if (DP_A[s][j] != 0.0) incr += DP_A[s][j] * k[j][i];
                    xs[i] = x[i] + h_try * incr;
                }
                rhs(c, xs, ql, k[s + 1]);
            }
            for (int i = 0; i < STATE_DIM; i++) {
                double sum = 0.0;
                for (int j = 0; j < 6; j++)
                    if (DP_B5[j] != 0.0) sum += DP_B5[j] * k[j][i];
                xn[i] = x[i] + h_try * sum;
            }
            rhs(c, xn, ql, k[6]);
            double sq = 0.0;
            for (int i = 0; i < STATE_DIM; i++) {
                double e = 0.0;
                for (int j = 0; j < 7; j++)
                    if (DP_E[j] != 0.0) e += DP_E[j] * k[j][i];
                e = h_try * e;
                double scale = atol + rtol * fmax(fabs(x[i]), fabs(xn[i]));
                double r = e / scale;
                sq += r * r;
            }
            double err = sqrt(sq / STATE_DIM);
            int clf_reject = 0;
            if (err <= 1.0) {  /* the error is met: where the step leaves the lane */
                double g1 = event(c, xn);
                int enter = event_at(c, x, k[0], xn, k[6], h_try, 0.5) <= 0 || g1 <= 0 || g0 <= 0;
                double s = 1.0, t_end = t + h_try;
                if (enter) {
                    s = first_crossing(c, x, k[0], xn, k[6], h_try, g0);
                    hermite(x, k[0], xn, k[6], h_try, s, xs);
                    t_end = t + s * h_try;
                }
                if (use_clf && !(lyapunov(c, enter ? xs : xn) <= l_floor + slack * (t_end / duration)))
                    clf_reject = 1;  /* L would leave its allowance: rejected */
                else if (enter) {
                    t_hit = t_end;
                    hit = 1;
                    for (int i = 0; i < STATE_DIM; i++) x[i] = xs[i];
                } else {
                    for (int i = 0; i < STATE_DIM; i++) { x[i] = xn[i]; k[0][i] = k[6][i]; }
                    g0 = g1;
                }
                if (!clf_reject) t = t + h_try;
            }
            if (isnan(err)) err = INFINITY;  /* a non-finite error shrinks the step the most */
            double factor = DP_SAFETY * pow(err > 1e-10 ? err : 1e-10, -0.2);
            factor = factor < DP_MIN_FACTOR ? DP_MIN_FACTOR : (factor > DP_MAX_FACTOR ? DP_MAX_FACTOR : factor);
            if (clf_reject && factor > DP_CLF_SHRINK) factor = DP_CLF_SHRINK;
            h = h_try * factor;
            active = !hit && t < duration * (1 - 1e-12);
            int behind = (double)attempts * DP_PACE_START > (double)max_attempts
                         && t * (double)max_attempts < duration * (double)attempts;
            if (active && (h <= DP_MIN_STEP || behind)) {
                stuck = 1;  /* cannot proceed (no larger step meets the error) or it crawls */
                break;
            }
        }
        if (stuck)
            for (int i = 0; i < STATE_DIM; i++) x[i] = NAN;
        for (int i = 0; i < STATE_DIM; i++) x_out[lane * STATE_DIM + i] = x[i];
        hit_out[lane] = (uint8_t)hit;
        time_out[lane] = t_hit;
        if (attempts > most) most = attempts;
        total += attempts;
    }
    attempts_out[0] = most;
    attempts_out[1] = total;
    return 0;
}
