/*
 * Kneip P3P and its orthogonal-target variants (thesis ch. III.A.3 and IV).
 * See p3p.h for the API.  pipeline/p3p.py holds a NumPy reference of the very
 * same steps (checked against this file in tests/test_p3p.py).
 *
 * The steps, shared by every variant:
 *  1. tau frame of eq. (3): tx = f1, tz = f1 x f2 / |f1 x f2|, ty = tz x tx;
 *     f3 there is (x, y, z); b = cot(beta) = (f1 . f2) / |f1 x f2|.
 *  2. quartic in cos(theta), Table 4, *homogenised*: every coefficient times
 *     z^2 (phi1 = x/z, phi2 = y/z), so nothing is divided by z; and factored
 *     into sums of squares, so small coefficients are not cancellation noise.
 *  3. roots: Ferrari through the resolvent cubic (largest root, closed form
 *     with a bit-estimate cube root whose last Halley step is folded into
 *     Cardano's division, + one Newton step), quadratics; complex pairs
 *     skipped (OP_QUARTIC_NEWTON guarded Newton steps on the quartic, 0: the
 *     depth polish does it).
 *  4. per real root c = cos(theta) in [-1, 1]: cot(alpha) = num / den,
 *     sin(alpha) = |den| / h, cos(alpha) = sgn(den) num / h, h = |(num, den)|;
 *     depths l1 = |CP1| = d12 (b sin + cos)(alpha) (sine rule),
 *     l2 = |CP2| = d12 sin(alpha) / sin(beta), l3 = |CP3| in the target frame
 *     (needs sin(theta)^2 only: the sign of theta never matters).
 *  5. the distance equations |l_i f_i - l_j f_j|^2 = d_ij^2 in the
 *     cancellation-free form (l_i - l_j)^2 + l_i l_j |f_i - f_j|^2; where they
 *     miss by more than OP_GN_TOL, one Gauss-Newton step on the depths (a
 *     second changed no protocol figure); a candidate whose
 *     relative residual then exceeds 1e-8, or with a depth <= 0, is dropped.
 *  6. pose from the camera-frame points X_i = l_i f_i: the target-frame axes
 *     in the camera are ex = (X2 - X1) / d12, ey = (X3 - X1 - p1 ex) / p2,
 *     ez = ex x ey; R = [ex ey ez] N, t = X1 - R P1.
 *  7. final acceptance: |ex.ex - 1| + |ey.ey - 1| + |ex.ey| <= OP_ORTHO_TOL
 *     and t finite, or the candidate is dropped (before anything is written).
 *     That sum bounds |R R^T - I| (N is orthonormal to rounding), so no
 *     returned rotation is off by more than OP_ORTHO_TOL = 5e-10, whatever
 *     the conditioning; a genuine candidate is at ~1e-13 (1e5 protocol
 *     trials: worst 2e-13), so this drops only numerical garbage.
 *
 * Input checks (all scale-invariant, done once, before any solving):
 *  - bearings unit to OP_UNIT_TOL; those off by more than OP_UNIT_EXACT (a few
 *    ulps) are renormalised first (second-order series, no square root): the
 *    tau frame and the distance equations assume unit bearings, and in a
 *    narrow field a 1e-10 length error is a large angle error;
 *  - |det[f1 f2 f3]| > OP_DET_TOL;
 *  - sizes (edge lengths, the longest side of the point triangle) within
 *    [OP_SIZE_MIN, OP_SIZE_MAX] = [1e-64, 1e64]: the general quartic's
 *    coefficients carry the fourth power of the size, the residuals its square;
 *  - thinness 2 area / longest side^2 > OP_THIN_TOL = 1e-6 (collinear or
 *    coincident points relative to their size; u / (1 + u^2) for the
 *    canonical triangle: 1e-6 < u < 1e6): below it the pose axes amplify
 *    rounding by more than 1e6.
 */
/* no a * b + c -> fma: the lanes (p3p_lanes.c, pose_lanes.c) are asserted bit for bit equal to this
 * file, so both must round every product.  ISO C's default under GCC's -std=c99; Clang contracts within
 * an expression unless told, wherever FMA exists (any aarch64, x86-64 with -march=x86-64-v3 or native) */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif
#include "p3p.h"

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "p3p_consts.h"

/* camera-side quantities of one problem */
typedef struct {
    double x, y, z;        /* f3 in the tau frame */
    double b, inv_s;       /* cot(beta), 1 / sin(beta) */
    double g12, g23, g13;  /* |f_i - f_j|^2 */
} op_tau;

static double op_dot(const double *u, const double *v) { return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]; }

static void op_cross(const double *u, const double *v, double *w)
{
    w[0] = u[1] * v[2] - u[2] * v[1];
    w[1] = u[2] * v[0] - u[0] * v[2];
    w[2] = u[0] * v[1] - u[1] * v[0];
}

static double op_dist2(const double *u, const double *v)
{
    const double d0 = u[0] - v[0], d1 = u[1] - v[1], d2 = u[2] - v[2];
    return d0 * d0 + d1 * d1 + d2 * d2;
}

/* Step 1 for unit bearings: 0 if they are identical, parallel or coplanar. */
static inline int op_tau_unit(const double f[9], op_tau *T)
{
    const double *f1 = f, *f2 = f + 3, *f3 = f + 6;
    double w[3], v[3], det, inv_s, ww;
    op_cross(f1, f2, w);
    det = op_dot(w, f3);
    if (!(fabs(det) > OP_DET_TOL)) return 0;
    /* tz = w / |w|, ty = tz x f1: y = ((w x f1) . f3) / |w|, z = det / |w|;
     * the dot products run while the square root and the division do;
     * 1 / |w| = |w| / |w|^2: the square root and the division side by side, not in a row */
    op_cross(w, f1, v);
    ww = op_dot(w, w);
    inv_s = sqrt(ww) * (1.0 / ww);
    T->x = op_dot(f1, f3);
    T->y = op_dot(v, f3) * inv_s;
    T->z = det * inv_s;
    T->b = op_dot(f1, f2) * inv_s;
    T->inv_s = inv_s;
    T->g12 = op_dist2(f1, f2);
    T->g23 = op_dist2(f2, f3);
    T->g13 = op_dist2(f1, f3);
    return 1;
}

#if defined(__GNUC__)
#define OP_COLD __attribute__((noinline, cold))
#else
#define OP_COLD
#endif

/* Bearings not unit to a few ulps: unit to OP_UNIT_TOL (NaN and inf fail)
 * and renormalised into fn, or unusable (NULL).  1 / sqrt(1 + n) =
 * 1 - n (1/2 - 3/8 n) + O(n^3), |n|^3 <= 1e-18.  Out of line: the common
 * path keeps its registers. */
static OP_COLD const double *op_tau_renormalised(const double f[9], double fn[9], op_tau *T)
{
    const double n1 = op_dot(f, f) - 1.0, n2 = op_dot(f + 3, f + 3) - 1.0, n3 = op_dot(f + 6, f + 6) - 1.0;
    const double s1 = 1.0 - n1 * (0.5 - 0.375 * n1), s2 = 1.0 - n2 * (0.5 - 0.375 * n2),
                 s3 = 1.0 - n3 * (0.5 - 0.375 * n3);
    int k;
    if (!(fabs(n1) <= OP_UNIT_TOL) || !(fabs(n2) <= OP_UNIT_TOL) || !(fabs(n3) <= OP_UNIT_TOL)) return 0;
    for (k = 0; k < 3; k++) {
        fn[k] = s1 * f[k];
        fn[3 + k] = s2 * f[3 + k];
        fn[6 + k] = s3 * f[6 + k];
    }
    return op_tau_unit(fn, T) ? fn : 0;
}

/* Step 1 with the bearing checks; returns the bearings to use (f, or fn when
 * they had to be renormalised), NULL if they are unusable. */
static inline const double *op_tau_frame(const double f[9], double fn[9], op_tau *T)
{
    if (!(fabs(op_dot(f, f) - 1.0) <= OP_UNIT_EXACT) || !(fabs(op_dot(f + 3, f + 3) - 1.0) <= OP_UNIT_EXACT) ||
        !(fabs(op_dot(f + 6, f + 6) - 1.0) <= OP_UNIT_EXACT))
        return op_tau_renormalised(f, fn, T);
    return op_tau_unit(f, T) ? f : 0;
}

/* Cardano's y - Pt / y with y = cbrt(x), x >= 0: the bit estimate y0, two Halley
 * steps and the division by y, all over one division.  With t = y0^3 / x (1 / x
 * runs beside the bit estimate), a = t + 2, b = 2t + 1: the first step is
 * y1 = y0 a / b, rho = y1^3 / x = t a^3 / b^3; the second is y = y1 N / M,
 * N = rho + 2 = N' / b^3, M = 2 rho + 1 = M' / b^3 (N' = t a^3 + 2 b^3,
 * M' = 2 t a^3 + b^3), so y - Pt / y = (y1^2 N^2 - Pt M^2) / (y1 N M) =
 * (y0^2 a^2 N'^2 - Pt b^2 M'^2) / (y0 a b N' M'); every factor but y0 and Pt
 * is near 3^k (t = 1 to the bit estimate's 3 %), so nothing overflows that the
 * two-division form would not.  0 for x = 0. */
static double op_cardano_root(double x, double Pt)
{
    uint64_t i;
    double y0, t, a, b, ta3, b3, Np, Mp;
    if (!(x > 0.0)) return x > 0.0 || x == 0.0 ? 0.0 : x; /* 0 -> 0, NaN stays NaN */
    memcpy(&i, &x, sizeof i);
    i = i / 3u + UINT64_C(0x2A9F7893782DA1CE);
    memcpy(&y0, &i, sizeof y0);
    t = y0 * y0 * y0 * (1.0 / x);
    a = t + 2.0;
    b = 2.0 * t + 1.0;
    ta3 = t * (a * a * a);
    b3 = b * b * b;
    Np = ta3 + 2.0 * b3;
    Mp = 2.0 * ta3 + b3;
    return (y0 * y0 * (a * a) * (Np * Np) - Pt * (b * b) * (Mp * Mp)) / (y0 * a * b * Np * Mp);
}

static double op_quartic_eval(double A, double B, double C, double D, double x)
{
    return (((x + A) * x + B) * x + C) * x + D;
}

/* Roots of the monic quartic x^4 + A x^3 + B x^2 + C x + D: the real ones
 * (complex pairs are skipped), in the order of the NumPy reference, polished by
 * OP_QUARTIC_NEWTON guarded Newton steps.  Returns how many were written to x[].
 * Ferrari: the depressed quartic y^4 + p y^2 + q y + r (x = y - A/4) is
 * (y^2 + p/2 + m)^2 - (s y - q/(2s))^2 with s^2 = 2m, m the largest root of
 * the resolvent m^3 + p m^2 + (p^2/4 - r) m - q^2/8; that cubic is depressed
 * (m = z - p/3: z^3 + P z + Q) straight from p, q, r, solved by Cardano
 * (trigonometric form for three real roots), then OP_CUBIC_NEWTON Newton steps. */
static int op_quartic_real_roots(double A, double B, double C, double D, double x[4])
{
    const double third = 1.0 / 3.0;
    const double A2 = A * A;
    const double p = B - 0.375 * A2;
    const double q = (0.125 * A2 - 0.5 * B) * A + C;
    const double r = ((-0.01171875 * A2 + 0.0625 * B) * A - 0.25 * C) * A + D;
    const double p2 = p * p, q2 = q * q;
    const double Pt = -(p2 * (1.0 / 36.0) + r * third); /* P / 3 */
    const double Q = p * (r * third - p2 * (1.0 / 108.0)) - 0.125 * q2;
    const double disc = 0.25 * Q * Q + Pt * Pt * Pt;
    const double c1 = 0.25 * p2 - r, c0 = -0.125 * q2; /* the resolvent's coefficients */
    double m, s, h, hm, y[4];
    int n = 0, k, i;
    if (disc > 0.0) { /* one real root: stable Cardano, A - P / (3A) */
        m = -copysign(op_cardano_root(0.5 * fabs(Q) + sqrt(disc), Pt), Q);
    } else { /* three real roots: the largest, trigonometric form */
        const double rr = sqrt(Pt < 0.0 ? -Pt : 0.0);
        double ca = (rr > 0.0) ? -0.5 * Q / (rr * rr * rr) : 1.0;
        if (ca > 1.0) ca = 1.0;
        if (ca < -1.0) ca = -1.0;
        m = 2.0 * rr * cos(acos(ca) * third);
    }
    m -= p * third;
    for (k = 0; k < OP_CUBIC_NEWTON; k++) {
        const double fm = ((m + p) * m + c1) * m + c0;
        const double dm = (3.0 * m + 2.0 * p) * m + c1;
        if (dm != 0.0) m -= fm / dm;
    }
    if (!(m > 0.0)) m = 0.0; /* also maps NaN to 0: the roots then fail later checks */
    s = sqrt(2.0 * m);
    if (s > 0.0) {
        h = q * s * (0.25 / m); /* q / (2 s): the division runs beside the square root */
    } else {
        const double e = (m + 0.5 * p) * (m + 0.5 * p) - r;
        h = sqrt(e > 0.0 ? e : 0.0);
    }
    /* y^2 -+ s y + p/2 + m +- h: discriminants s^2/4 - p/2 - m -+ h = -(m + p)/2 -+ h
     * (s^2 = 2m), roots +-s/2 -+ sqrt(disc), then shifted by -A/4 */
    hm = -0.5 * (m + p);
    {
        /* nearly always one pair is real, the one whose discriminant is hm + |h|: which
         * one that is follows the sign of h, a coin toss for a branch, so it is picked by
         * copysign (the same values as the pair's own expressions, bit for bit) */
        const double ah = fabs(h), lo = hm - ah, hi = hm + ah;
        if (lo >= 0.0) { /* both real: pair 1 (hm - h), then pair 2 */
            const double sq1 = sqrt(hm - h), sq2 = sqrt(hm + h);
            const double b1 = 0.5 * s - 0.25 * A, b2 = -0.5 * s - 0.25 * A;
            y[0] = b1 - sq1;
            y[1] = b1 + sq1;
            y[2] = b2 - sq2;
            y[3] = b2 + sq2;
            n = 4;
        } else if (hi >= 0.0) {
            const double sq = sqrt(hi), bb = -copysign(0.5 * s, h) - 0.25 * A;
            y[0] = bb - sq;
            y[1] = bb + sq;
            n = 2;
        }
    }
    for (i = 0; i < n; i++) {
        double xi = y[i];
        for (k = 0; k < OP_QUARTIC_NEWTON; k++) {
            const double fx = op_quartic_eval(A, B, C, D, xi);
            const double dfx = ((4.0 * xi + 3.0 * A) * xi + 2.0 * B) * xi + C;
            if (dfx != 0.0) {
                const double xn = xi - fx / dfx;
                if (fabs(op_quartic_eval(A, B, C, D, xn)) < fabs(fx)) xi = xn;
            }
        }
        x[i] = xi;
    }
    return n;
}

/* Step 4: depths of the candidate with cos(theta) = ct for target-frame
 * geometry P2 = (d12, 0, 0), P3 = (p1, p2, 0).  0 if unusable.  `canonical`
 * (the tailored solvers: d12 = p1 = 1, p2 = u in (1e-6, 1e6)) takes the form
 * whose square roots and division run side by side; it squares h^2 ~ size^2,
 * which would overflow for the general solver's sizes up to 1e64. */
static inline int op_depths(const op_tau *T, double root, double p1, double p2, double d12, int canonical,
                            double l[3])
{
    double ct, num, den, h2, ih2, h, sa, ca;
    if (!(fabs(root) <= 1.0 + OP_COS_TOL)) return 0;
    ct = root > 1.0 ? 1.0 : (root < -1.0 ? -1.0 : root);
    num = T->x * p1 + (ct * p2 - d12 * T->b) * T->y; /* cot(alpha) = num / den */
    den = T->x * ct * p2 + (d12 - p1) * T->y;
    h2 = num * num + den * den;
    if (!(h2 > 0.0)) return 0;
    /* sin(alpha) = sa / h, cos(alpha) = ca / h, h = |(num, den)|; q0 = k / h^2 = l1 / h with
     * k = d12 (sa b + ca); P3 - C in the target frame is (e1, e2, +-e3) = (p1 - q0 ca,
     * p2 - q0 sa ct, q0 sa sin(theta)) (needs sin(theta)^2 only) */
    ih2 = 1.0 / h2;
    h = sqrt(h2);
    sa = fabs(den);
    ca = den < 0.0 ? -num : num;
    l[1] = d12 * sa * T->inv_s * ih2 * h;
    if (canonical) {
        /* h^2 l3 = |(p1 h^2 - k ca, p2 h^2 - k sa ct, k sa sin)|: no division before the square root */
        const double k = d12 * (sa * T->b + ca), E1 = p1 * h2 - k * ca, Ls = k * sa, E2 = p2 * h2 - Ls * ct;
        l[0] = k * ih2 * h;
        l[2] = sqrt(E1 * E1 + E2 * E2 + Ls * Ls * (1.0 - ct * ct)) * ih2;
    } else {
        const double q0 = d12 * (sa * T->b + ca) * ih2, e1 = p1 - q0 * ca, ls = q0 * sa, e2 = p2 - ls * ct;
        l[0] = q0 * h;
        l[2] = sqrt(e1 * e1 + e2 * e2 + ls * ls * (1.0 - ct * ct));
    }
    return 1;
}

/* Step 5 for the k candidates (a separate loop after the depths: fusing the
 * two measured 7% slower): the three distance equations (D = squared
 * distances 12, 23, 13) as half residuals; where one misses by more than
 * OP_GN_TOL (relative), one Gauss-Newton step on the depths; then the
 * acceptance test.  Accepted depth triples are compacted to the front of l,
 * in order.  Returns how many. */
static inline int op_polish_depths(const op_tau *T, const double D[3], int k, double l[4][3])
{
    const double g12 = T->g12, g23 = T->g23, g13 = T->g13;
    const double t12 = 0.5 * OP_ACCEPT_TOL * D[0], t23 = 0.5 * OP_ACCEPT_TOL * D[1],
                 t13 = 0.5 * OP_ACCEPT_TOL * D[2];
    const double s12 = 0.5 * OP_GN_TOL * D[0], s23 = 0.5 * OP_GN_TOL * D[1], s13 = 0.5 * OP_GN_TOL * D[2];
    int i, n = 0;
    for (i = 0; i < k; i++) {
        double l1 = l[i][0], l2 = l[i][1], l3 = l[i][2];
        double h12 = 0.5 * ((l1 - l2) * (l1 - l2) + l1 * l2 * g12 - D[0]);
        double h23 = 0.5 * ((l2 - l3) * (l2 - l3) + l2 * l3 * g23 - D[1]);
        double h13 = 0.5 * ((l1 - l3) * (l1 - l3) + l1 * l3 * g13 - D[2]);
        if (fabs(h12) <= s12 && fabs(h23) <= s23 && fabs(h13) <= s13) {
            /* converged (OP_GN_TOL <= OP_ACCEPT_TOL: the residual part of the acceptance test holds) */
            if (l1 > 0.0 && l2 > 0.0 && l3 > 0.0) {
                l[n][0] = l1;
                l[n][1] = l2;
                l[n][2] = l3;
                n++;
            }
            continue;
        }
        {
            /* not converged: one Gauss-Newton step, half Jacobian
             * [[ja, jb, 0], [0, jc, jd], [je, 0, jf]] solved by its adjugate */
            const double c12 = 1.0 - 0.5 * g12, c23 = 1.0 - 0.5 * g23, c13 = 1.0 - 0.5 * g13;
            const double ja = l1 - c12 * l2, jb = l2 - c12 * l1;
            const double jc = l2 - c23 * l3, jd = l3 - c23 * l2;
            const double je = l1 - c13 * l3, jf = l3 - c13 * l1;
            const double det = ja * jc * jf + jb * jd * je;
            const double inv = (det != 0.0) ? 1.0 / det : 0.0;
            const double X = jf * h23 - jd * h13;
            l1 -= (jc * jf * h12 - jb * X) * inv;
            l2 -= (jd * je * h12 + ja * X) * inv;
            l3 -= (jc * (ja * h13 - je * h12) + jb * je * h23) * inv;
            h12 = 0.5 * ((l1 - l2) * (l1 - l2) + l1 * l2 * g12 - D[0]);
            h23 = 0.5 * ((l2 - l3) * (l2 - l3) + l2 * l3 * g23 - D[1]);
            h13 = 0.5 * ((l1 - l3) * (l1 - l3) + l1 * l3 * g13 - D[2]);
        }
        /* accept: relative residuals within OP_ACCEPT_TOL, depths > 0; NaN fails */
        if (fabs(h12) <= t12 && fabs(h23) <= t23 && fabs(h13) <= t13 && l1 > 0.0 && l2 > 0.0 && l3 > 0.0) {
            l[n][0] = l1;
            l[n][1] = l2;
            l[n][2] = l3;
            n++;
        }
    }
    return n;
}

/* Steps 3-5 from the monic quartic c: the accepted depth triples, in order. */
static inline int op_candidates(const op_tau *T, const double c[4], double p1, double p2, double d12,
                         const double D[3], double l[4][3])
{
    double roots[4];
    const int nr = op_quartic_real_roots(c[0], c[1], c[2], c[3], roots);
    int i, k = 0;
    for (i = 0; i < nr; i++)
        if (op_depths(T, roots[i], p1, p2, d12, 0, l[k])) k++;
    return op_polish_depths(T, D, k, l);
}

/* The same for the canonical right-angle triple (p1 = d12 = 1, p2 = u, squared
 * distances 1, u^2, 1 + u^2): the constants fold into the inlined steps
 * (den = u x cos(theta): no (d12 - p1) y term). */
static int op_candidates_canonical(const op_tau *T, const double c[4], double u, double u2,
                                   double l[4][3])
{
    const double D[3] = {1.0, u2, 1.0 + u2};
    double roots[4];
    const int nr = op_quartic_real_roots(c[0], c[1], c[2], c[3], roots);
    int i, k = 0;
    for (i = 0; i < nr; i++)
        if (op_depths(T, roots[i], 1.0, u, 1.0, 1, l[k])) k++;
    return op_polish_depths(T, D, k, l);
}

/* ------------------------------------------------------------------------ */
/* general geometry: kneip and kneip_normalized                              */

typedef struct {
    double N[9];          /* world -> target frame, rows nx, ny, nz */
    double p1, p2, d12;   /* target-frame geometry */
    double inv_d12, inv_p2;
    double D[3];          /* squared distances 12, 23, 13 */
} op_general_geometry;

static int op_general_geometry_init(const double P[9], op_general_geometry *G)
{
    const double *P1 = P, *P2 = P + 3, *P3 = P + 6;
    double v12[3], v13[3], w[3], D12, D13, D23, Dmax, d12, p2, inv, c;
    int k;
    for (k = 0; k < 9; k++)
        if (!isfinite(P[k])) return 0;
    for (k = 0; k < 3; k++) {
        v12[k] = P2[k] - P1[k];
        v13[k] = P3[k] - P1[k];
    }
    D12 = op_dot(v12, v12);
    D13 = op_dot(v13, v13);
    D23 = op_dist2(P3, P2);
    Dmax = D12 > D13 ? D12 : D13;
    Dmax = D23 > Dmax ? D23 : Dmax;
    /* longest side within [OP_SIZE_MIN, OP_SIZE_MAX] (inf fails), P1 != P2 */
    if (!(Dmax >= OP_SIZE_MIN * OP_SIZE_MIN && Dmax <= OP_SIZE_MAX * OP_SIZE_MAX) || !(D12 > 0.0)) return 0;
    d12 = sqrt(D12);
    inv = 1.0 / d12;
    G->N[0] = v12[0] * inv;
    G->N[1] = v12[1] * inv;
    G->N[2] = v12[2] * inv;
    op_cross(G->N, v13, w);
    p2 = sqrt(op_dot(w, w));
    /* thinness: 2 area / longest side^2 = d12 p2 / Dmax (collinear or coincident points) */
    if (!(d12 * p2 > OP_THIN_TOL * Dmax)) return 0;
    G->inv_p2 = 1.0 / p2;
    G->N[6] = w[0] * G->inv_p2;
    G->N[7] = w[1] * G->inv_p2;
    G->N[8] = w[2] * G->inv_p2;
    /* nz . nx is rounding times |P3 - P1| / p2 (up to 1e6 ulps): project it out */
    c = op_dot(G->N + 6, G->N);
    G->N[6] -= c * G->N[0];
    G->N[7] -= c * G->N[1];
    G->N[8] -= c * G->N[2];
    op_cross(G->N + 6, G->N, G->N + 3);
    G->p1 = op_dot(G->N, v13);
    G->p2 = p2;
    G->d12 = d12;
    G->inv_d12 = inv;
    G->D[0] = D12;
    G->D[1] = D23;
    G->D[2] = D13;
    return 1;
}

/* Table 4 row 1 (d12 general) or row 2 (d12 = 1), homogenised, monic.
 * Factored into sums of squares (algebraically identical to the table, but the
 * small coefficients no longer come out of cancellation); e = p1 - d12,
 * w = x p1 - y b d12:
 *   a4 = -p2^4 (x^2 + y^2 + z^2),  a3 = 2 p2^3 d12 (b (y^2 + z^2) - x y),
 *   a2 = p2^4 (x^2 + y^2) - p2^2 (w^2 + y^2 e^2 + z^2 (2 p1 e + d12^2 b^2)),
 *   a1 = 2 p2 d12 (b z^2 p1 e + p2^2 y (x - y b)),
 *   a0 = p2^2 (w^2 + y^2 e^2) - z^2 p1^2 e^2. */
static void op_coeffs_general(const op_tau *T, double p1, double p2, double d12, double c[4])
{
    const double x = T->x, y = T->y, z = T->z, b = T->b;
    const double x2 = x * x, y2 = y * y, z2 = z * z, p2_2 = p2 * p2;
    const double e = p1 - d12, w = x * p1 - y * b * d12;
    const double sq = w * w + y2 * e * e;
    const double a4 = -p2_2 * p2_2 * (x2 + y2 + z2);
    const double a3 = 2.0 * p2_2 * p2 * d12 * (b * (y2 + z2) - x * y);
    const double a2 = p2_2 * (p2_2 * (x2 + y2) - sq - z2 * (2.0 * p1 * e + d12 * d12 * b * b));
    const double a1 = 2.0 * p2 * d12 * (b * z2 * p1 * e + p2_2 * y * (x - y * b));
    const double a0 = p2_2 * sq - z2 * p1 * p1 * e * e;
    const double inv = 1.0 / a4;
    c[0] = a3 * inv;
    c[1] = a2 * inv;
    c[2] = a1 * inv;
    c[3] = a0 * inv;
}

/* Steps 6-7 for the general geometry; X scaled by `scale` (1, or d12 when the
 * depths are in units of d12).  Writes R, t and returns 1 if accepted, else 0
 * (nothing written).  Scalars, as op_pose_canonical. */
static int op_pose_general(const double f[9], const double l[3], const op_general_geometry *G,
                           const double P1[3], double p1, double inv_d, double inv_p2, double scale,
                           double R[9], double t[3])
{
    const double *N = G->N;
    const double l1 = l[0], l2 = l[1], l3 = l[2];
    const double X0 = l1 * f[0], X1 = l1 * f[1], X2 = l1 * f[2];
    const double ex0 = (l2 * f[3] - X0) * inv_d, ex1 = (l2 * f[4] - X1) * inv_d, ex2 = (l2 * f[5] - X2) * inv_d;
    const double ey0 = (l3 * f[6] - X0 - p1 * ex0) * inv_p2, ey1 = (l3 * f[7] - X1 - p1 * ex1) * inv_p2,
                 ey2 = (l3 * f[8] - X2 - p1 * ex2) * inv_p2;
    const double ez0 = ex1 * ey2 - ex2 * ey1, ez1 = ex2 * ey0 - ex0 * ey2, ez2 = ex0 * ey1 - ex1 * ey0;
    double Rl[9], t0, t1, t2;
    int c;
    for (c = 0; c < 3; c++) {
        Rl[c] = ex0 * N[c] + ey0 * N[3 + c] + ez0 * N[6 + c];
        Rl[3 + c] = ex1 * N[c] + ey1 * N[3 + c] + ez1 * N[6 + c];
        Rl[6 + c] = ex2 * N[c] + ey2 * N[3 + c] + ez2 * N[6 + c];
    }
    t0 = scale * X0 - (Rl[0] * P1[0] + Rl[1] * P1[1] + Rl[2] * P1[2]);
    t1 = scale * X1 - (Rl[3] * P1[0] + Rl[4] * P1[1] + Rl[5] * P1[2]);
    t2 = scale * X2 - (Rl[6] * P1[0] + Rl[7] * P1[1] + Rl[8] * P1[2]);
    {
        /* step 7: |ex.ex - 1| + |ey.ey - 1| + |ex.ey| and t finite (t * 0 is NaN for inf, NaN) */
        const double xx = ex0 * ex0 + ex1 * ex1 + ex2 * ex2, yy = ey0 * ey0 + ey1 * ey1 + ey2 * ey2,
                     xy = ex0 * ey0 + ex1 * ey1 + ex2 * ey2;
        if (!(fabs(xx - 1.0) + fabs(yy - 1.0) + fabs(xy) + (t0 * 0.0 + t1 * 0.0 + t2 * 0.0) <= OP_ORTHO_TOL))
            return 0;
    }
    memcpy(R, Rl, sizeof Rl);
    t[0] = t0;
    t[1] = t1;
    t[2] = t2;
    return 1;
}

static int op_p3p_general(const double f[9], const double P[9], int normalized, double R[36], double t[12])
{
    op_general_geometry G;
    op_tau T;
    double c[4], l[4][3], p1, p2, d12, D[3], fn[9];
    int i, k, n = 0;
    if (!op_general_geometry_init(P, &G) || !(f = op_tau_frame(f, fn, &T))) return 0;
    if (normalized) { /* ch. IV.B: units of d12 */
        const double i2 = G.inv_d12 * G.inv_d12;
        p1 = G.p1 * G.inv_d12;
        p2 = G.p2 * G.inv_d12;
        d12 = 1.0;
        D[0] = 1.0;
        D[1] = G.D[1] * i2;
        D[2] = G.D[2] * i2;
    } else {
        p1 = G.p1;
        p2 = G.p2;
        d12 = G.d12;
        D[0] = G.D[0];
        D[1] = G.D[1];
        D[2] = G.D[2];
    }
    op_coeffs_general(&T, p1, p2, d12, c);
    k = op_candidates(&T, c, p1, p2, d12, D, l);
    for (i = 0; i < k; i++) {
        if (normalized)
            n += op_pose_general(f, l[i], &G, P, p1, 1.0, 1.0 / p2, G.d12, R + 9 * n, t + 3 * n);
        else
            n += op_pose_general(f, l[i], &G, P, p1, G.inv_d12, G.inv_p2, 1.0, R + 9 * n, t + 3 * n);
    }
    return n;
}

int op_p3p_kneip(const double f[9], const double P[9], double R[36], double t[12])
{
    return op_p3p_general(f, P, 0, R, t);
}

int op_p3p_kneip_normalized(const double f[9], const double P[9], double R[36], double t[12])
{
    return op_p3p_general(f, P, 1, R, t);
}

/* ------------------------------------------------------------------------ */
/* tailored: orthogonal and square                                           */

int op_orthogonal_geometry_init(op_orthogonal_geometry *g, double a, double b)
{
    /* a, b within [OP_SIZE_MIN, OP_SIZE_MAX] (NaN, inf, <= 0 fail), then
     * thinness ab / (a^2 + b^2) = u / (1 + u^2) > OP_THIN_TOL */
    const int sizes = a >= OP_SIZE_MIN && a <= OP_SIZE_MAX && b >= OP_SIZE_MIN && b <= OP_SIZE_MAX;
    const double u = sizes ? b / a : NAN;
    const double u2 = u * u;
    if (!(u > OP_THIN_TOL * (1.0 + u2))) {
        g->a = g->b = g->u = g->inv_u = g->m2_inv_u = g->minv_u2 = g->d23sq = g->d13sq = NAN;
        return 0;
    }
    g->a = a;
    g->b = b;
    g->u = u;
    g->inv_u = a / b;
    g->m2_inv_u = -2.0 * g->inv_u;
    g->minv_u2 = -1.0 / u2;
    g->d23sq = u2;
    g->d13sq = 1.0 + u2;
    return 1;
}

/* Steps 6-7 for the canonical frame: ex = X2 - X1, ey = (X3 - X2) / u (units
 * of a).  Writes R, t and returns 1 if accepted, else 0 (nothing written).
 * Scalars, not 3-arrays: gcc -O2 keeps them in registers (arrays went
 * through the stack: +60 instructions per candidate). */
static inline int op_pose_canonical(const double f[9], const double l[3], double inv_u, double a, double R[9],
                                    double t[3])
{
    const double l1 = l[0], l2 = l[1], l3 = l[2];
    const double X0 = l1 * f[0], X1 = l1 * f[1], X2 = l1 * f[2];
    const double Y0 = l2 * f[3], Y1 = l2 * f[4], Y2 = l2 * f[5];
    const double ex0 = Y0 - X0, ex1 = Y1 - X1, ex2 = Y2 - X2;
    const double ey0 = (l3 * f[6] - Y0) * inv_u, ey1 = (l3 * f[7] - Y1) * inv_u, ey2 = (l3 * f[8] - Y2) * inv_u;
    const double t0 = a * X0, t1 = a * X1, t2 = a * X2;
    /* step 7, as in op_pose_general; (t0 + t1 + t2) * 0 cannot overflow here:
     * a <= 1e64 and an accepted depth is below about 1e12 a (the det test
     * keeps |f_i - f_j|^2 above 1e-24), so |t| < 1e77 */
    const double xx = ex0 * ex0 + ex1 * ex1 + ex2 * ex2, yy = ey0 * ey0 + ey1 * ey1 + ey2 * ey2,
                 xy = ex0 * ey0 + ex1 * ey1 + ex2 * ey2;
    if (!(fabs(xx - 1.0) + fabs(yy - 1.0) + fabs(xy) + (t0 + t1 + t2) * 0.0 <= OP_ORTHO_TOL)) return 0;
    R[0] = ex0;
    R[1] = ey0;
    R[2] = ex1 * ey2 - ex2 * ey1;
    R[3] = ex1;
    R[4] = ey1;
    R[5] = ex2 * ey0 - ex0 * ey2;
    R[6] = ex2;
    R[7] = ey2;
    R[8] = ex0 * ey1 - ex1 * ey0;
    t[0] = t0;
    t[1] = t1;
    t[2] = t2;
    return 1;
}

int op_p3p_kneip_orthogonal(const double f[9], const op_orthogonal_geometry *g, double R[36], double t[12])
{
    op_tau T;
    double c[4], l[4][3], fn[9];
    int i, k, n = 0;
    if (!(g->u > 0.0) || !(f = op_tau_frame(f, fn, &T))) return 0;
    {
        /* Table 4 row 3 (p1 = 1, p2 = u), homogenised, factored, divided by a4 = -u^2:
         * a3 = 2u (b (y^2 + z^2) - x y), a2 = u^2 (x^2 + y^2) - (x - y b)^2 - b^2 z^2,
         * a1 = 2u y (x - y b), a0 = (x - y b)^2 */
        const double x = T.x, y = T.y, z = T.z, b = T.b;
        const double y2 = y * y, w = x - y * b, w2 = w * w;
        c[0] = g->m2_inv_u * (b * (y2 + z * z) - x * y);
        c[1] = g->minv_u2 * (g->d23sq * (x * x + y2) - w2 - b * b * z * z);
        c[2] = g->m2_inv_u * y * w;
        c[3] = g->minv_u2 * w2;
    }
    k = op_candidates_canonical(&T, c, g->u, g->d23sq, l);
    for (i = 0; i < k; i++) n += op_pose_canonical(f, l[i], g->inv_u, g->a, R + 9 * n, t + 3 * n);
    return n;
}

int op_p3p_kneip_square(const double f[9], double a, double R[36], double t[12])
{
    op_tau T;
    double c[4], l[4][3], fn[9];
    int i, k, n = 0;
    if (!(a >= OP_SIZE_MIN && a <= OP_SIZE_MAX) || !(f = op_tau_frame(f, fn, &T))) return 0;
    {
        /* Table 4 row 4 (p1 = p2 = 1), homogenised, factored, divided by a4 = -1 */
        const double x = T.x, y = T.y, z = T.z, b = T.b;
        const double y2 = y * y, w = x - y * b, w2 = w * w;
        c[0] = -2.0 * (b * (y2 + z * z) - x * y);
        c[1] = w2 + b * b * z * z - (x * x + y2);
        c[2] = -2.0 * y * w;
        c[3] = -w2;
    }
    k = op_candidates_canonical(&T, c, 1.0, 1.0, l);
    for (i = 0; i < k; i++) n += op_pose_canonical(f, l[i], 1.0, a, R + 9 * n, t + 3 * n);
    return n;
}
