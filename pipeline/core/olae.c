/* OLAE point-cloud attitude + translation; see olae.h for the method. */
/* no a * b + c -> fma: the lanes (p3p_lanes.c, pose_lanes.c) are asserted bit for bit equal to this
 * file, so both must round every product.  ISO C's default under GCC's -std=c99; Clang contracts within
 * an expression unless told, wherever FMA exists (any aarch64, x86-64 with -march=x86-64-v3 or native) */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif
#include "olae.h"
#include "sym3.h"

#include <math.h>

#define OLAE_COLLINEAR_TOL OP_OLAE_COLLINEAR_TOL
#define OLAE_SINGULAR_TOL OP_OLAE_SINGULAR_TOL
#define OLAE_GG_SWITCH OP_OLAE_GG_SWITCH

void op_olae_nan(double R[9], double t[3])
{
    int i;
    double nan = NAN;
    for (i = 0; i < 9; ++i) R[i] = nan;
    for (i = 0; i < 3; ++i) t[i] = nan;
}

/* 1 if the symmetric scatter matrix S spans at least a plane (not collinear, not coincident) */
static int spans_plane(const double S[9])
{
    double tr = S[0] + S[4] + S[8];
    double i2 = S[0] * S[4] - S[1] * S[3] + S[0] * S[8] - S[2] * S[6] + S[4] * S[8] - S[5] * S[7];
    return (tr > 0.0) && (i2 > OLAE_COLLINEAR_TOL * tr * tr) && isfinite(tr) && isfinite(i2);
}

/* CRP least squares from S = sum s s^T and rhs = H^T y: g = (tr(S) I - S)^-1 rhs by the adjugate,
 * R = Cayley(g).  Returns |g|^2 (inf if the normal matrix is singular or anything non-finite). */
static double crp_solve(const double S[9], const double rhs[3], double Rout[9])
{
    double g[3], trS, m00, m01, m02, m11, m12, m22, det, gg;
    trS = S[0] + S[4] + S[8];
    /* H^T H = sum |s|^2 I - s s^T (symmetric: the upper triangle m..) */
    m00 = trS - S[0];
    m11 = trS - S[4];
    m22 = trS - S[8];
    m01 = -S[1];
    m02 = -S[2];
    m12 = -S[5];
    /* closed-form inverse of the symmetric 3x3 normal matrix */
    det = sym3_solve(m00, m01, m02, m11, m12, m22, rhs, OLAE_SINGULAR_TOL, g);
    if (det == 0.0 || !isfinite(det)) return INFINITY;
    gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
    if (!isfinite(gg)) return INFINITY;
    cayley_crp(g[0], g[1], g[2], gg, Rout);
    return gg;
}

/* Solve in the body frame itself: S = A + B + C + C^T, H^T y = 2 sum q' x q. */
static double solve_body_frame(const double A[9], const double B[9], const double C[9], double Rout[9])
{
    double S[9], rhs[3];
    S[0] = A[0] + B[0] + 2.0 * C[0];
    S[4] = A[4] + B[4] + 2.0 * C[4];
    S[8] = A[8] + B[8] + 2.0 * C[8];
    S[1] = S[3] = A[1] + B[1] + C[1] + C[3];
    S[2] = S[6] = A[2] + B[2] + C[2] + C[6];
    S[5] = S[7] = A[5] + B[5] + C[5] + C[7];
    rhs[0] = 2.0 * (C[5] - C[7]);
    rhs[1] = 2.0 * (C[6] - C[2]);
    rhs[2] = 2.0 * (C[1] - C[3]);
    return crp_solve(S, rhs, Rout);
}

/* Solve in the frame with signs f (body turned by F = diag(f)); R_out = R_F F.
 * Returns |g|^2 (inf if the normal matrix is singular or anything non-finite). */
static double solve_frame(const double A[9], const double B[9], const double C[9],
                          const double f[3], double Rout[9])
{
    double CF[9], S[9], rhs[3], gg;
    int r, c;
    for (r = 0; r < 3; ++r)
        for (c = 0; c < 3; ++c) CF[3 * r + c] = C[3 * r + c] * f[c];
    for (r = 0; r < 3; ++r)
        for (c = 0; c < 3; ++c)
            S[3 * r + c] = A[3 * r + c] + B[3 * r + c] * f[r] * f[c] + CF[3 * r + c] + CF[3 * c + r];
    /* H^T y = sum (q' - Fq) x (q' + Fq) = 2 sum q' x (F q) */
    rhs[0] = 2.0 * (CF[5] - CF[7]);
    rhs[1] = 2.0 * (CF[6] - CF[2]);
    rhs[2] = 2.0 * (CF[1] - CF[3]);
    gg = crp_solve(S, rhs, Rout);
    for (r = 0; r < 3; ++r)
        for (c = 0; c < 3; ++c) Rout[3 * r + c] *= f[c];
    return gg;
}

/* body frame first; the three 180-degree-turned frames only when |g|^2 > 3 or singular.  |g|^2 (inf: failed) */
static double solve_any_frame(const double A[9], const double B[9], const double C[9], double Rbest[9])
{
    static const double frames[4][3] = {{1, 1, 1}, {1, -1, -1}, {-1, 1, -1}, {-1, -1, 1}};
    double Rf[9], best, gg;
    int k, m;
    best = solve_body_frame(A, B, C, Rbest);
    if (!(best <= OLAE_GG_SWITCH)) {
        for (m = 1; m < 4; ++m) {
            gg = solve_frame(A, B, C, frames[m], Rf);
            if (gg < best) {
                best = gg;
                for (k = 0; k < 9; ++k) Rbest[k] = Rf[k];
            }
        }
    }
    return best;
}

int op_olae_spans_plane(const double S[9]) { return spans_plane(S); }

int op_olae_rotation_from_moments(const double A[9], const double B[9], const double C[9], double R[9])
{
    if (!spans_plane(A) || !isfinite(solve_any_frame(A, B, C, R))) return 0;
    return 1;
}

int op_olae_from_moments(const double A_in[9], const double B[9], const double C_in[9],
                         const double cbody[3], const double ccam[3], const double *R0,
                         double R[9], double t[3])
{
    double Ar[9], Cr[9], Rbest[9], best;
    const double *A = A_in, *C = C_in;
    int r, c, k;
    if (!spans_plane(B) || !spans_plane(A_in)) {
        op_olae_nan(R, t);
        return 0;
    }
    if (R0) {
        /* solve R0^T q' = R'' q:  A'' = R0^T A R0, C'' = R0^T C */
        double T[9];
        for (r = 0; r < 3; ++r)
            for (c = 0; c < 3; ++c) {
                T[3 * r + c] = R0[r] * A_in[c] + R0[3 + r] * A_in[3 + c] + R0[6 + r] * A_in[6 + c];
                Cr[3 * r + c] = R0[r] * C_in[c] + R0[3 + r] * C_in[3 + c] + R0[6 + r] * C_in[6 + c];
            }
        for (r = 0; r < 3; ++r)
            for (c = 0; c < 3; ++c)
                Ar[3 * r + c] = T[3 * r] * R0[c] + T[3 * r + 1] * R0[3 + c] + T[3 * r + 2] * R0[6 + c];
        A = Ar;
        C = Cr;
    }
    best = solve_any_frame(A, B, C, Rbest);
    if (!isfinite(best)) {
        op_olae_nan(R, t);
        return 0;
    }
    if (R0) {
        for (r = 0; r < 3; ++r)
            for (c = 0; c < 3; ++c)
                R[3 * r + c] = R0[3 * r] * Rbest[c] + R0[3 * r + 1] * Rbest[3 + c] + R0[3 * r + 2] * Rbest[6 + c];
    } else {
        for (k = 0; k < 9; ++k) R[k] = Rbest[k];
    }
    for (r = 0; r < 3; ++r)
        t[r] = ccam[r] - (R[3 * r] * cbody[0] + R[3 * r + 1] * cbody[1] + R[3 * r + 2] * cbody[2]);
    for (k = 0; k < 3; ++k)
        if (!isfinite(t[k])) {
            op_olae_nan(R, t);
            return 0;
        }
    return 1;
}

/* weighted centroid; returns the weight sum (<= 0 or NaN: unusable) and the count of w > 0 */
static double centroid(const double *p, const double *w, int n, double c[3], int *npos)
{
    double ws = 0.0, wi;
    int i, k;
    c[0] = c[1] = c[2] = 0.0;
    *npos = 0;
    for (i = 0; i < n; ++i) {
        wi = w ? w[i] : 1.0;
        if (!(wi >= 0.0) || !isfinite(wi)) return NAN;
        if (wi > 0.0) ++*npos;
        for (k = 0; k < 3; ++k) c[k] += wi * p[3 * i + k];
        ws += wi;
    }
    if (!(ws > 0.0)) return NAN;
    for (k = 0; k < 3; ++k) c[k] /= ws;
    return ws;
}

static int general(const double *body, const double *cam, const double *w, int n,
                   const double *R0, double R[9], double t[3])
{
    double cb[3], cc[3], A[9] = {0}, B[9] = {0}, C[9] = {0}, q[3], qc[3], wi, wq;
    int i, r, c, np1, np2;
    if (n < 3 || !body || !cam) {
        op_olae_nan(R, t);
        return 0;
    }
    if (!(centroid(body, w, n, cb, &np1) > 0.0) || !(centroid(cam, w, n, cc, &np2) > 0.0) || np1 < 3) {
        op_olae_nan(R, t);
        return 0;
    }
    for (i = 0; i < n; ++i) {
        wi = w ? w[i] : 1.0;
        if (wi == 0.0) continue;
        for (r = 0; r < 3; ++r) {
            q[r] = body[3 * i + r] - cb[r];
            qc[r] = cam[3 * i + r] - cc[r];
        }
        for (r = 0; r < 3; ++r) {
            wq = wi * qc[r];
            for (c = 0; c < 3; ++c) {
                A[3 * r + c] += wq * qc[c];
                C[3 * r + c] += wq * q[c];
                B[3 * r + c] += wi * q[r] * q[c];
            }
        }
    }
    return op_olae_from_moments(A, B, C, cb, cc, R0, R, t);
}

int op_olae(const double *body, const double *cam, const double *w, int n, double R[9], double t[3])
{
    return general(body, cam, w, n, 0, R, t);
}

int op_olae_prior(const double *body, const double *cam, const double *w, int n,
                  const double R0[9], double R[9], double t[3])
{
    return general(body, cam, w, n, R0, R, t);
}

int op_olae_target_init(op_olae_target *tg, const double *body, const double *w, int n)
{
    int i, r, c, np;
    double ws;
    tg->ok = 0;
    tg->n = 0;
    if (n < 3 || n > OP_OLAE_MAX_POINTS || !body) return 0;
    ws = centroid(body, w, n, tg->centroid, &np);
    if (!(ws > 0.0) || np < 3) return 0;
    tg->n = n;
    tg->wsum = ws;
    for (r = 0; r < 9; ++r) tg->B[r] = 0.0;
    for (i = 0; i < n; ++i) {
        tg->w[i] = w ? w[i] : 1.0;
        for (r = 0; r < 3; ++r) tg->q[3 * i + r] = body[3 * i + r] - tg->centroid[r];
        for (r = 0; r < 3; ++r)
            for (c = 0; c < 3; ++c) tg->B[3 * r + c] += tg->w[i] * tg->q[3 * i + r] * tg->q[3 * i + c];
    }
    if (!spans_plane(tg->B)) return 0;
    tg->ok = 1;
    return 1;
}

int op_olae_tailored_prior(const op_olae_target *tg, const double *cam, const double *R0,
                           double R[9], double t[3])
{
    double cc[3] = {0, 0, 0}, A[9] = {0}, C[9] = {0}, qc[3], wi, wq, inv;
    const double *q;
    int i, r, c, n;
    if (!tg || !tg->ok || !cam) {
        op_olae_nan(R, t);
        return 0;
    }
    n = tg->n;
    for (i = 0; i < n; ++i)
        for (r = 0; r < 3; ++r) cc[r] += tg->w[i] * cam[3 * i + r];
    inv = 1.0 / tg->wsum;
    for (r = 0; r < 3; ++r) cc[r] *= inv;
    for (i = 0; i < n; ++i) {
        wi = tg->w[i];
        q = tg->q + 3 * i;
        for (r = 0; r < 3; ++r) qc[r] = cam[3 * i + r] - cc[r];
        for (r = 0; r < 3; ++r) {
            wq = wi * qc[r];
            for (c = 0; c < 3; ++c) {
                A[3 * r + c] += wq * qc[c];
                C[3 * r + c] += wq * q[c];
            }
        }
    }
    return op_olae_from_moments(A, tg->B, C, tg->centroid, cc, R0, R, t);
}

int op_olae_tailored(const op_olae_target *tg, const double *cam, double R[9], double t[3])
{
    return op_olae_tailored_prior(tg, cam, 0, R, t);
}
