/* The pendulum's closed loop for the native kernels: Pendulum.closed_loop_columns,
 * Pendulum.goal_event_columns and Pendulum.lyapunov in C, operation for operation (see pendulum.py).
 * Constants c: a = g/l, b = 1/(m l^2), damping, u_max, eps_dot, dissipation gain k,
 * M_top, goal_radius^2, taper (0/1). Prepared parameter q: (w, phi, eps) of eq. 14. */
#include <math.h>

#define PI 3.14159265358979323846  /* math.pi */

#define STATE_DIM 2
#define PREP_DIM 3

static double wrap_angle(double v) {  /* torch.remainder(v + pi, 2 pi) - pi */
    const double period = 2 * PI;
    double m = v + PI;
    if (!(m >= 0 && m < period)) m = fmod(m, period);  /* fmod is the identity on [0, period) */
    if (m != 0 && (m < 0) != (period < 0)) m += period;
    return m - PI;
}
static double sign_of(double v) { return (double)((v > 0) - (v < 0)); }
static double clamp(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

static void rhs(const double *c, const double *x, const double *q, double *dx) {
    const double a = c[0], b = c[1], damping = c[2], u_max = c[3], eps_dot = c[4], k = c[5];
    const double energy_top = c[6];
    const int taper = c[8] != 0;
    const double theta = wrap_angle(x[0]), theta_dot = x[1];
    const double w = q[0], phi = q[1], eps = q[2];
    double excess = a * (1.0 + cos(theta)) + 0.5 * (theta_dot * theta_dot) - energy_top;
    /* MEA (eq. 13-14), then the clip */
    int in_e1 = fabs(theta - (phi - PI)) <= eps || fabs(theta + phi) <= eps;
    double d2a = theta - phi, d2b = theta - (PI - phi);
    int in_e2 = (d2a > -eps && d2a <= eps) || (d2b > -eps && d2b <= eps);
    int slow = fabs(theta_dot) < eps_dot;
    int half = slow && ((theta_dot > 0 && in_e1) || (theta_dot < 0 && in_e2));
    double direction = theta_dot == 0 ? sign_of(theta) : sign_of(theta_dot);
    double pump = clamp(direction * w * (half ? 0.5 : 1.0), -u_max, u_max);
    double law;
    if (taper) {
        double level = -k * excess;
        if (fabs(pump) < level) level = fabs(pump);
        if (level < -u_max) level = -u_max;
        law = (theta_dot == 0 ? sign_of(pump) : sign_of(theta_dot)) * level;
    } else {
        double bleed = -k * sign_of(theta_dot) * excess;
        law = clamp(excess >= 0 ? bleed : pump, -u_max, u_max);
    }
    double u = law;
    if (damping != 0) {
        u = clamp(law + damping * theta_dot, -u_max, u_max);
        u = u - damping * theta_dot;
    }
    dx[0] = theta_dot;
    dx[1] = a * sin(x[0]) + b * u;
}

static double lyapunov(const double *c, const double *x) {  /* Pendulum.lyapunov: M_top - M */
    return c[6] - (c[0] * (1.0 + cos(x[0])) + 0.5 * (x[1] * x[1]));
}

static double event(const double *c, const double *x) {
    double theta = wrap_angle(x[0]);
    return theta * theta + x[1] * x[1] - c[7];
}
