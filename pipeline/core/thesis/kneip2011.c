/*
 * Kneip, Scaramuzza, Siegwart (CVPR 2011) as the thesis presents it, and the thesis's tailored
 * orthogonal solver, written literally so that the thesis's timing claim (ch. IV.F: the tailored
 * solver takes 42 % less time than the unmodified one) can be repeated in compiled code.  See
 * kneip2011.h.  The steps, in the 2011 method's order:
 *  1. tau frame: tx = f1, tz = f1 x f2 / |f1 x f2|, ty = tz x tx (eq. 3); f3 in it.  The
 *     unmodified solver swaps P1/P2 and f1/f2 when f3's z > 0 (theta >= 0) and builds the frame
 *     again; the tailored one keeps the order (ch. IV.A) and takes sin(theta) < 0 instead.
 *  2. eta frame N from the points: nx = (P2 - P1) / |P2 - P1|, nz = nx x (P3 - P1) normalised,
 *     ny = nz x nx; P3 in it gives p1, p2; d12 = |P2 - P1|.  The tailored solver takes p1 = d12 = 1,
 *     p2 = u (units of a) and builds N more cheaply (ch. IV.C: nx = P2 - P1, ny = (P3 - P2) / u,
 *     nz = nx x ny), still per call, as the thesis timed it.
 *  3. phi1 = x / z, phi2 = y / z; b = cot(beta) = +-sqrt(1 / (1 - cos^2(beta)) - 1), cos(beta) = f1.f2.
 *  4. Table 4's expanded coefficients (row 1, or row 3 with the powers of u precomputed).
 *  5. Ferrari's closed form in complex arithmetic; the real parts of the four roots cos(theta).
 *  6. per root: cot(alpha) (from eq. 4), sin(alpha) = sqrt(1 / (1 + cot^2)), cos(alpha) with the
 *     sign of cot, sin(theta) = sqrt(1 - cos^2(theta)); camera centre C_eta = d12 (sin(alpha) b +
 *     cos(alpha)) (cos(alpha), sin(alpha) cos(theta), sin(alpha) sin(theta)); the eta -> tau
 *     rotation Q; camera orientation N^T Q^T T, centre P1 + N^T C_eta.  Returned as this project's
 *     X_cam = R X + t: R = T^T Q N, t = -R C (the tailored solver scales C by a: ch. IV.B's three
 *     multiplications).
 * Only the powers of u and 1 / u are computed once (op_kneip2011_geometry).  Given no points (P NULL),
 * the tailored solver takes the canonical ones, N = I, as p3p.c's does: what computing the geometry
 * once, not per call, adds to the thesis's tailoring.
 * Nothing of p3p.c's care (homogenised, factored coefficients, real-only roots, polishing, the
 * acceptance test) is here: that is the point of the reference.
 */
#include "kneip2011.h"

#include <math.h>

typedef struct {
    double re, im;
} op_cx;

static op_cx cx(double re, double im)
{
    op_cx z;
    z.re = re;
    z.im = im;
    return z;
}

static op_cx cx_add(op_cx a, op_cx b) { return cx(a.re + b.re, a.im + b.im); }
static op_cx cx_sub(op_cx a, op_cx b) { return cx(a.re - b.re, a.im - b.im); }
static op_cx cx_scale(op_cx a, double s) { return cx(a.re * s, a.im * s); }
static op_cx cx_mul(op_cx a, op_cx b) { return cx(a.re * b.re - a.im * b.im, a.re * b.im + a.im * b.re); }

static op_cx cx_div(op_cx a, op_cx b)
{
    const double d = b.re * b.re + b.im * b.im;
    return cx((a.re * b.re + a.im * b.im) / d, (a.im * b.re - a.re * b.im) / d);
}

/* principal square root */
static op_cx cx_sqrt(op_cx z)
{
    const double r = hypot(z.re, z.im);
    double s;
    if (r == 0.0) return cx(0.0, 0.0);
    if (z.re >= 0.0) {
        s = sqrt(0.5 * (r + z.re));
        return cx(s, 0.5 * z.im / s);
    }
    s = sqrt(0.5 * (r - z.re));
    return cx(0.5 * fabs(z.im) / s, copysign(s, z.im));
}

/* principal cube root, as pow(z, 1/3) */
static op_cx cx_cbrt(op_cx z)
{
    const double m = cbrt(hypot(z.re, z.im)), ang = atan2(z.im, z.re) / 3.0;
    return cx(m * cos(ang), m * sin(ang));
}

/* Ferrari: the real parts of the four roots of A x^4 + B x^3 + C x^2 + D x + E (textbook form:
 * the depressed quartic's alpha, beta, gamma, the resolvent through P, Q, R, U) */
static void op_quartic_2011(double A, double B, double C, double D, double E, double x[4])
{
    const double A2 = A * A, B2 = B * B, A3 = A2 * A, B3 = B2 * B, A4 = A2 * A2, B4 = B2 * B2;
    const double alpha = -3.0 * B2 / (8.0 * A2) + C / A;
    const double beta = B3 / (8.0 * A3) - B * C / (2.0 * A2) + D / A;
    const double gamma = -3.0 * B4 / (256.0 * A4) + C * B2 / (16.0 * A3) - B * D / (4.0 * A2) + E / A;
    const double alpha2 = alpha * alpha, alpha3 = alpha2 * alpha;
    const op_cx P = cx(-alpha2 / 12.0 - gamma, 0.0);
    const op_cx Q = cx(-alpha3 / 108.0 + alpha * gamma / 3.0 - beta * beta / 8.0, 0.0);
    const op_cx R = cx_add(cx_scale(Q, -0.5), cx_sqrt(cx_add(cx_scale(cx_mul(Q, Q), 0.25),
                                                             cx_scale(cx_mul(P, cx_mul(P, P)), 1.0 / 27.0))));
    const op_cx U = cx_cbrt(R);
    const op_cx y = (U.re == 0.0) ? cx_sub(cx(-5.0 * alpha / 6.0, 0.0), cx_cbrt(Q))
                                  : cx_add(cx_sub(cx(-5.0 * alpha / 6.0, 0.0), cx_div(P, cx_scale(U, 3.0))), U);
    const op_cx w = cx_sqrt(cx_add(cx(alpha, 0.0), cx_scale(y, 2.0)));
    const op_cx base = cx_add(cx(3.0 * alpha, 0.0), cx_scale(y, 2.0)); /* 3 alpha + 2 y */
    const op_cx bw = cx_div(cx(2.0 * beta, 0.0), w);                   /* 2 beta / w */
    const op_cx s1 = cx_sqrt(cx_scale(cx_add(base, bw), -1.0)), s2 = cx_sqrt(cx_scale(cx_sub(base, bw), -1.0));
    const double shift = -B / (4.0 * A);
    x[0] = shift + 0.5 * (w.re + s1.re);
    x[1] = shift + 0.5 * (w.re - s1.re);
    x[2] = shift + 0.5 * (-w.re + s2.re);
    x[3] = shift + 0.5 * (-w.re - s2.re);
}

static void op_cross3(const double *u, const double *v, double *w)
{
    w[0] = u[1] * v[2] - u[2] * v[1];
    w[1] = u[2] * v[0] - u[0] * v[2];
    w[2] = u[0] * v[1] - u[1] * v[0];
}

static double op_norm3(const double *u) { return sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]); }

/* step 1: T (rows tx, ty, tz) from f1, f2, and f3 in it */
static void op_tau_2011(const double *f1, const double *f2, const double *f3, double T[9], double f3t[3])
{
    double nz;
    int k;
    for (k = 0; k < 3; k++) T[k] = f1[k];
    op_cross3(f1, f2, T + 6);
    nz = op_norm3(T + 6);
    for (k = 0; k < 3; k++) T[6 + k] /= nz;
    op_cross3(T + 6, T, T + 3);
    for (k = 0; k < 3; k++) f3t[k] = T[3 * k] * f3[0] + T[3 * k + 1] * f3[1] + T[3 * k + 2] * f3[2];
}

/* step 6 for one root, the part both solvers share: the eta -> tau rotation Q (rows) and the
 * camera centre C_eta */
static void op_eta_pose_2011(double ct, double cot_alpha, double st, double b, double d12, double Q[9],
                             double Ce[3])
{
    const double sa = sqrt(1.0 / (cot_alpha * cot_alpha + 1.0));
    const double ca = cot_alpha < 0.0 ? -sqrt(1.0 - sa * sa) : sqrt(1.0 - sa * sa);
    const double k = d12 * (sa * b + ca);
    Ce[0] = k * ca;
    Ce[1] = k * sa * ct;
    Ce[2] = k * sa * st;
    Q[0] = -ca;
    Q[1] = -sa * ct;
    Q[2] = -sa * st;
    Q[3] = sa;
    Q[4] = -ca * ct;
    Q[5] = -ca * st;
    Q[6] = 0.0;
    Q[7] = -st;
    Q[8] = ct;
}

/* R = T^T M (M row-major), t = -R C; 0 if either has a NaN (nothing else is checked) */
static int op_world_pose_2011(const double T[9], const double M[9], const double C[3], double R[9], double t[3])
{
    int i, j, ok = 1;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) R[3 * i + j] = T[i] * M[j] + T[3 + i] * M[3 + j] + T[6 + i] * M[6 + j];
    for (i = 0; i < 3; i++) t[i] = -(R[3 * i] * C[0] + R[3 * i + 1] * C[1] + R[3 * i + 2] * C[2]);
    for (i = 0; i < 9; i++)
        if (R[i] != R[i]) ok = 0;
    for (i = 0; i < 3; i++)
        if (t[i] != t[i]) ok = 0;
    return ok;
}

int op_kneip2011(const double f[9], const double P[9], double R[36], double t[12])
{
    const double *f1 = f, *f2 = f + 3, *f3 = f + 6, *P1 = P, *P2 = P + 3, *P3 = P + 6;
    double T[9], f3t[3], N[9], v12[3], v13[3], P3e[3], nn, d12, p1, p2, phi1, phi2, cos_beta, b, roots[4];
    int i, k, n = 0;
    /* collinear or coincident points: no eta frame */
    for (k = 0; k < 3; k++) {
        v12[k] = P2[k] - P1[k];
        v13[k] = P3[k] - P1[k];
    }
    op_cross3(v12, v13, N + 6);
    if (!(op_norm3(N + 6) > 0.0)) return 0;
    op_tau_2011(f1, f2, f3, T, f3t);
    if (f3t[2] > 0.0) { /* theta >= 0 by reordering P1/P2 */
        const double *tmp = f1;
        f1 = f2;
        f2 = tmp;
        tmp = P1;
        P1 = P2;
        P2 = tmp;
        op_tau_2011(f1, f2, f3, T, f3t);
        for (k = 0; k < 3; k++) {
            v12[k] = P2[k] - P1[k];
            v13[k] = P3[k] - P1[k];
        }
    }
    d12 = op_norm3(v12);
    for (k = 0; k < 3; k++) N[k] = v12[k] / d12;
    op_cross3(N, v13, N + 6);
    nn = op_norm3(N + 6);
    for (k = 0; k < 3; k++) N[6 + k] /= nn;
    op_cross3(N + 6, N, N + 3);
    for (k = 0; k < 3; k++) P3e[k] = N[3 * k] * v13[0] + N[3 * k + 1] * v13[1] + N[3 * k + 2] * v13[2];
    p1 = P3e[0];
    p2 = P3e[1];
    phi1 = f3t[0] / f3t[2];
    phi2 = f3t[1] / f3t[2];
    cos_beta = f1[0] * f2[0] + f1[1] * f2[1] + f1[2] * f2[2];
    b = 1.0 / (1.0 - cos_beta * cos_beta) - 1.0;
    b = cos_beta < 0.0 ? -sqrt(b) : sqrt(b);
    {
        /* Table 4 row 1 */
        const double f1_2 = phi1 * phi1, f2_2 = phi2 * phi2, p1_2 = p1 * p1, p1_3 = p1_2 * p1, p1_4 = p1_3 * p1;
        const double p2_2 = p2 * p2, p2_3 = p2_2 * p2, p2_4 = p2_3 * p2, d12_2 = d12 * d12, b_2 = b * b;
        const double a4 = -f2_2 * p2_4 - f1_2 * p2_4 - p2_4;
        const double a3 = 2.0 * p2_3 * d12 * b + 2.0 * f2_2 * p2_3 * d12 * b - 2.0 * phi1 * phi2 * p2_3 * d12;
        const double a2 = -f2_2 * p1_2 * p2_2 - f2_2 * p2_2 * d12_2 * b_2 - f2_2 * p2_2 * d12_2 + f2_2 * p2_4 +
                          f1_2 * p2_4 + 2.0 * p1 * p2_2 * d12 + 2.0 * phi1 * phi2 * p1 * p2_2 * d12 * b -
                          f1_2 * p1_2 * p2_2 + 2.0 * f2_2 * p1 * p2_2 * d12 - p2_2 * d12_2 * b_2 - 2.0 * p1_2 * p2_2;
        const double a1 = 2.0 * p1_2 * p2 * d12 * b + 2.0 * phi1 * phi2 * p2_3 * d12 - 2.0 * f2_2 * p2_3 * d12 * b -
                          2.0 * p1 * p2 * d12_2 * b;
        const double a0 = -2.0 * phi1 * phi2 * p1 * p2_2 * d12 * b + f2_2 * p2_2 * d12_2 + 2.0 * p1_3 * d12 -
                          p1_2 * d12_2 + f2_2 * p1_2 * p2_2 - p1_4 - 2.0 * f2_2 * p1 * p2_2 * d12 +
                          f1_2 * p1_2 * p2_2 + f2_2 * p2_2 * d12_2 * b_2;
        op_quartic_2011(a4, a3, a2, a1, a0, roots);
    }
    for (i = 0; i < 4; i++) {
        const double ct = roots[i];
        const double cot_alpha = (-phi1 * p1 / phi2 - ct * p2 + d12 * b) / (-phi1 * ct * p2 / phi2 + p1 - d12);
        double Q[9], Ce[3], QN[9], C[3];
        int r, c;
        op_eta_pose_2011(ct, cot_alpha, sqrt(1.0 - ct * ct), b, d12, Q, Ce);
        /* camera orientation N^T Q^T T, centre P1 + N^T C_eta */
        for (r = 0; r < 3; r++) {
            for (c = 0; c < 3; c++) QN[3 * r + c] = Q[3 * r] * N[c] + Q[3 * r + 1] * N[3 + c] + Q[3 * r + 2] * N[6 + c];
            C[r] = P1[r] + N[r] * Ce[0] + N[3 + r] * Ce[1] + N[6 + r] * Ce[2];
        }
        n += op_world_pose_2011(T, QN, C, R + 9 * n, t + 3 * n);
    }
    return n;
}

int op_kneip2011_geometry_init(op_kneip2011_geometry *g, double a, double b)
{
    if (!(a > 0.0 && b > 0.0 && a < HUGE_VAL && b < HUGE_VAL)) {
        g->a = g->u = g->inv_u = g->u2 = g->u3 = g->u4 = NAN;
        return 0;
    }
    g->a = a;
    g->u = b / a;
    g->inv_u = a / b;
    g->u2 = g->u * g->u;
    g->u3 = g->u2 * g->u;
    g->u4 = g->u3 * g->u;
    return 1;
}

int op_kneip2011_orthogonal(const double f[9], const double P[9], const op_kneip2011_geometry *g, double R[36],
                            double t[12])
{
    const double *f1 = f, *f2 = f + 3, *f3 = f + 6, *P1 = P, *P2 = P ? P + 3 : 0, *P3 = P ? P + 6 : 0;
    const double u = g->u, u2 = g->u2, u3 = g->u3, u4 = g->u4;
    double T[9], f3t[3], N[9], phi1, phi2, cos_beta, b, sign_st, roots[4];
    int i, k, n = 0;
    op_tau_2011(f1, f2, f3, T, f3t);
    sign_st = f3t[2] > 0.0 ? -1.0 : 1.0; /* ch. IV.A: theta < 0 instead of reordering */
    /* ch. IV.C step 1: nx = P2 - P1 (unit by the normalised convention), ny = (P3 - P2) / u (no
     * cross product), nz = nx x ny */
    if (P) {
        for (k = 0; k < 3; k++) {
            N[k] = P2[k] - P1[k];
            N[3 + k] = (P3[k] - P2[k]) * g->inv_u;
        }
        op_cross3(N, N + 3, N + 6);
    }
    phi1 = f3t[0] / f3t[2];
    phi2 = f3t[1] / f3t[2];
    cos_beta = f1[0] * f2[0] + f1[1] * f2[1] + f1[2] * f2[2];
    b = 1.0 / (1.0 - cos_beta * cos_beta) - 1.0;
    b = cos_beta < 0.0 ? -sqrt(b) : sqrt(b);
    {
        /* Table 4 row 3 (p1 = d12 = 1, p2 = u) */
        const double f1_2 = phi1 * phi1, f2_2 = phi2 * phi2, b_2 = b * b;
        const double a4 = -f2_2 * u4 - f1_2 * u4 - u4;
        const double a3 = 2.0 * u3 * b + 2.0 * f2_2 * u3 * b - 2.0 * phi1 * phi2 * u3;
        const double a2 = -f2_2 * u2 * b_2 + f1_2 * u4 + f2_2 * u4 + 2.0 * phi1 * phi2 * u2 * b - f1_2 * u2 - u2 * b_2;
        const double a1 = 2.0 * phi1 * phi2 * u3 - 2.0 * f2_2 * u3 * b;
        const double a0 = -2.0 * phi1 * phi2 * u2 * b + f1_2 * u2 + f2_2 * u2 * b_2;
        op_quartic_2011(a4, a3, a2, a1, a0, roots);
    }
    for (i = 0; i < 4; i++) {
        const double ct = roots[i];
        /* eq. 4's cot(alpha) with p1 - d12 = 0 */
        const double cot_alpha = (-phi1 / phi2 - ct * u + b) / (-phi1 * ct * u / phi2);
        double Q[9], Ce[3], QN[9], C[3];
        int r, c;
        op_eta_pose_2011(ct, cot_alpha, sign_st * sqrt(1.0 - ct * ct), b, 1.0, Q, Ce);
        if (!P) { /* canonical points: N = I, P1 = 0 */
            for (r = 0; r < 3; r++) C[r] = g->a * Ce[r];
            n += op_world_pose_2011(T, Q, C, R + 9 * n, t + 3 * n);
            continue;
        }
        /* as the unmodified solver; the centre back in the caller's units: three multiplications */
        for (r = 0; r < 3; r++) {
            for (c = 0; c < 3; c++) QN[3 * r + c] = Q[3 * r] * N[c] + Q[3 * r + 1] * N[3 + c] + Q[3 * r + 2] * N[6 + c];
            C[r] = g->a * (P1[r] + N[r] * Ce[0] + N[3 + r] * Ce[1] + N[6 + r] * Ce[2]);
        }
        n += op_world_pose_2011(T, QN, C, R + 9 * n, t + 3 * n);
    }
    return n;
}
