/* Pose stage: triple choice, tailored P3P, disambiguation, OLAE, object-space Newton step, optional
 * Gauss-Newton; see pose.h. */
/* no a * b + c -> fma: the lanes (p3p_lanes.c, pose_lanes.c) are asserted bit for bit equal to this
 * file, so both must round every product.  ISO C's default under GCC's -std=c99; Clang contracts within
 * an expression unless told, wherever FMA exists (any aarch64, x86-64 with -march=x86-64-v3 or native) */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif
#include "pose.h"

#include <math.h>

#include "olae.h"
#include "sym3.h"

#define POSE_MIN_NORM 1e-12
/* Gauss-Newton: a step is kept unless it raises the cost by more than rounding (this relative slack);
 * converged when the squared step (rotation rad^2 + translation^2 / (1 + |t|^2)) is below the tolerance */
#define POSE_GN_COST_SLACK 1e-9
#define POSE_GN_STEP2_TOL 1e-24
#define POSE_NEWTON_SINGULAR_TOL OP_POSE_NEWTON_SINGULAR_TOL

int op_pose_target_init(op_pose_target *tg, const double *P, int n, const int *ijk, const double *a,
                        const double *b, const double *R_bc, const double *t_bc, int ntr)
{
    int i, k, m = 0;
    tg->n = 0;
    tg->ntriples = 0;
    if (n < 4 || n > OP_POSE_MAX_POINTS || ntr < 0) return 0;
    for (i = 0; i < 3 * n; ++i) {
        if (!isfinite(P[i])) return 0;
        tg->P[i] = P[i];
    }
    for (i = 0; i < ntr && m < OP_POSE_MAX_TRIPLES; ++i) {
        op_pose_triple *T = &tg->tr[m];
        if (ijk[3 * i] < 0 || ijk[3 * i] >= n || ijk[3 * i + 1] < 0 || ijk[3 * i + 1] >= n ||
            ijk[3 * i + 2] < 0 || ijk[3 * i + 2] >= n)
            return 0;
        T->i = ijk[3 * i];
        T->j = ijk[3 * i + 1];
        T->k = ijk[3 * i + 2];
        T->a = a[i];
        T->b = b[i];
        T->square = (fabs(a[i] - b[i]) <= 1e-12 * fabs(a[i]));
        T->mask = (1u << T->i) | (1u << T->j) | (1u << T->k);
        tg->tmask[m] = T->mask;
        for (k = 0; k < 9; ++k) T->R_bc[k] = R_bc[9 * i + k];
        for (k = 0; k < 3; ++k) T->t_bc[k] = t_bc[3 * i + k];
        if (!op_orthogonal_geometry_init(&T->geo, a[i], b[i])) return 0;
        for (k = 0; k < n; ++k) {
            const double d0 = P[3 * k] - T->t_bc[0], d1 = P[3 * k + 1] - T->t_bc[1], d2 = P[3 * k + 2] - T->t_bc[2];
            T->Pc[3 * k] = T->R_bc[0] * d0 + T->R_bc[3] * d1 + T->R_bc[6] * d2;
            T->Pc[3 * k + 1] = T->R_bc[1] * d0 + T->R_bc[4] * d1 + T->R_bc[7] * d2;
            T->Pc[3 * k + 2] = T->R_bc[2] * d0 + T->R_bc[5] * d1 + T->R_bc[8] * d2;
        }
        tg->tijk[3 * m] = (unsigned char)T->i;
        tg->tijk[3 * m + 1] = (unsigned char)T->j;
        tg->tijk[3 * m + 2] = (unsigned char)T->k;
        ++m;
    }
    if (m == 0) return 0;
    /* per right-angle vertex lists (counting sort on j, target order kept within a vertex) */
    for (k = 0; k <= n; ++k) tg->vstart[k] = 0;
    for (i = 0; i < m; ++i) ++tg->vstart[tg->tr[i].j + 1];
    for (k = 0; k < n; ++k) tg->vstart[k + 1] = (unsigned char)(tg->vstart[k + 1] + tg->vstart[k]);
    {
        unsigned char fill[OP_POSE_MAX_POINTS];
        for (k = 0; k < n; ++k) fill[k] = tg->vstart[k];
        for (i = 0; i < m; ++i) tg->vtri[fill[tg->tr[i].j]++] = (unsigned char)i;
        for (i = 0; i < m; ++i) tg->vmask[i] = tg->tmask[tg->vtri[i]];
    }
    tg->n = n;
    tg->ntriples = m;
    return 1;
}

static void fail_out(int n, double R[9], double t[3], int triple[3], double *res, double *resv)
{
    int i;
    op_olae_nan(R, t);
    triple[0] = triple[1] = triple[2] = -1;
    *res = NAN;
    for (i = 0; i < n; ++i) resv[i] = NAN;
}

/* X = R p + t */
static inline void xform(const double *restrict R, const double *restrict t, const double *restrict p, double *restrict X)
{
    X[0] = R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + t[0];
    X[1] = R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + t[1];
    X[2] = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + t[2];
}

/* squared chord |b - X/|X||^2 (4 for unusable X) */
static inline double chord2(const double b[3], const double X[3])
{
    double nx = sqrt(X[0] * X[0] + X[1] * X[1] + X[2] * X[2]), d;
    if (!(nx > 0.0) || !isfinite(nx)) return 4.0;
    d = (b[0] * X[0] + b[1] * X[1] + b[2] * X[2]) / nx;
    return 2.0 - 2.0 * d;
}

/* atan2(s, z) for s >= 0; a short odd series when s < 0.1 z (error < 1e-16 relative), libm otherwise */
static double angle_of(double s, double z)
{
    if (z > 0.0 && s < 0.1 * z) {
        const double x = s / z, x2 = x * x;
        if (x2 < 1e-6) return x * (1.0 + x2 * (-1.0 / 3 + x2 * (1.0 / 5 - x2 / 7))); /* next term < 1e-19 x */
        return x * (1.0 + x2 * (-1.0 / 3 + x2 * (1.0 / 5 + x2 * (-1.0 / 7 + x2 * (1.0 / 9 + x2 * (-1.0 / 11 + x2 * (1.0 / 13 - x2 / 15)))))));
    }
    return atan2(s, z);
}

/* |(bj - bi) x (bk - bi)|^2: (twice) the bearing triangle's area, squared */
static inline double tri_score(const double *bi, const double *bj, const double *bk)
{
    const double u0 = bj[0] - bi[0], u1 = bj[1] - bi[1], u2 = bj[2] - bi[2];
    const double v0 = bk[0] - bi[0], v1 = bk[1] - bi[1], v2 = bk[2] - bi[2];
    const double c0 = u1 * v2 - u2 * v1, c1 = u2 * v0 - u0 * v2, c2 = u0 * v1 - u1 * v0;
    return c0 * c0 + c1 * c1 + c2 * c2;
}

/* Of ns P3P candidates keep the one that best explains the seen emitters oth[0 .. no) (the others).
 * Candidates are in the frame of the points Pf (the triple's canonical frame, or the body frame when
 * R_bc is NULL); the winner is mapped to the body frame: R = Rc R_bc^T, t = tc - R t_bc.  A candidate's
 * sum is abandoned once it reaches the best so far.  Returns 1 and the body pose, 0 if no candidate scored. */
static int pick_candidate(const double *Pf, const int *oth, int no, const double *bn, const double *Rc,
                          const double *tc, int ns, const double *R_bc, const double *t_bc, double R0[9],
                          double t0[3])
{
    double best = INFINITY;
    int s, a, k, r, bs = -1;
    for (s = 0; s < ns; ++s) {
        const double *Rs = Rc + 9 * s, *ts = tc + 3 * s;
        double X[3], sc = 0.0;
        /* no finiteness test: every P3P pose passes op_p3p's final check (R orthonormal to 5e-10, t finite) */
        for (a = 0; a < no && sc < best; ++a) {
            const int i = oth[a];
            xform(Rs, ts, Pf + 3 * i, X);
            sc += chord2(bn + 3 * i, X);
        }
        if (sc < best) {
            best = sc;
            bs = s;
        }
    }
    if (bs < 0) return 0;
    if (R_bc) {
        const double *Rs = Rc + 9 * bs, *ts = tc + 3 * bs;
        for (r = 0; r < 3; ++r) {
            const double s0 = Rs[3 * r], s1 = Rs[3 * r + 1], s2 = Rs[3 * r + 2];
            const double x0 = s0 * R_bc[0] + s1 * R_bc[1] + s2 * R_bc[2];
            const double x1 = s0 * R_bc[3] + s1 * R_bc[4] + s2 * R_bc[5];
            const double x2 = s0 * R_bc[6] + s1 * R_bc[7] + s2 * R_bc[8];
            R0[3 * r] = x0;
            R0[3 * r + 1] = x1;
            R0[3 * r + 2] = x2;
            t0[r] = ts[r] - (x0 * t_bc[0] + x1 * t_bc[1] + x2 * t_bc[2]);
        }
    } else {
        for (k = 0; k < 9; ++k) R0[k] = Rc[9 * bs + k];
        for (k = 0; k < 3; ++k) t0[k] = tc[3 * bs + k];
    }
    return 1;
}

/* Gram-Schmidt on the rows of R (row 2 = row 0 x row 1): a proper rotation even if a P3P candidate
 * came out slightly non-orthonormal (near-degenerate input); a no-op at rounding level otherwise. */
static void orthonormalize(double R[9])
{
    double n0, d, n1;
    n0 = 1.0 / sqrt(R[0] * R[0] + R[1] * R[1] + R[2] * R[2]);
    R[0] *= n0;
    R[1] *= n0;
    R[2] *= n0;
    d = R[3] * R[0] + R[4] * R[1] + R[5] * R[2];
    R[3] -= d * R[0];
    R[4] -= d * R[1];
    R[5] -= d * R[2];
    n1 = 1.0 / sqrt(R[3] * R[3] + R[4] * R[4] + R[5] * R[5]);
    R[3] *= n1;
    R[4] *= n1;
    R[5] *= n1;
    R[6] = R[1] * R[5] - R[2] * R[4];
    R[7] = R[2] * R[3] - R[0] * R[5];
    R[8] = R[0] * R[4] - R[1] * R[3];
}

/* C = A B (3x3, row-major) */
static inline void mat3_mul(const double *restrict A, const double *restrict B, double *restrict C)
{
    int r;
    for (r = 0; r < 3; ++r) {
        const double a0 = A[3 * r], a1 = A[3 * r + 1], a2 = A[3 * r + 2];
        C[3 * r] = a0 * B[0] + a1 * B[3] + a2 * B[6];
        C[3 * r + 1] = a0 * B[1] + a1 * B[4] + a2 * B[7];
        C[3 * r + 2] = a0 * B[2] + a1 * B[5] + a2 * B[8];
    }
}

/* Translation refit for a fixed R: t minimising sum |(I - b b^T)(R P_i + t)|^2 over the seen emitters (the
 * object-space error of Lu, Hager & Mjolsness 2000; closed form, a 3x3 solve).  OLAE ties t to the centroid
 * of the P3P-placed points (thesis ch. V.H, Fig. 21); this gives the bearings' own best t for OLAE's R.
 * Solved in a frame E = [e1 e2 e3] with e3 along the mean bearing, where each bearing is (x, y, z) with
 * x, y small and 1 - z^2 = x^2 + y^2 is formed without cancellation: the depth direction of a small, far
 * target is then as accurate as the bearings allow.  Everything but the right-hand side depends on the
 * bearings alone, so it is set up once per frame (refit_setup) and each pass only forms y (refit_apply). */
typedef struct {
    int ok;                                  /* 0: singular normal matrix, t is left unchanged */
    double E[9];                             /* rows e1, e2, e3 */
    double x[OP_POSE_MAX_POINTS], y[OP_POSE_MAX_POINTS], z[OP_POSE_MAX_POINTS], s2[OP_POSE_MAX_POINTS];
    double adj[6], inv;                      /* adjugate (00 01 02 11 12 22) and 1 / det of the normal matrix */
    double ai[6];                            /* adj * inv: the inverse (upper triangle, same order) */
} refit_frame;

static void refit_setup(const double *bs, int ns, refit_frame *F)
{
    double m[3] = {0, 0, 0}, e1[3], e3[3], nm, A[6] = {0, 0, 0, 0, 0, 0}, det, tr, *E = F->E;
    int i, k;
    F->ok = 0;
    for (i = 0; i < ns; ++i) {
        m[0] += bs[3 * i];
        m[1] += bs[3 * i + 1];
        m[2] += bs[3 * i + 2];
    }
    nm = sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
    if (!(nm > 0.0)) return;
    nm = 1.0 / nm;
    for (k = 0; k < 3; ++k) e3[k] = m[k] * nm;
    /* e1: the axis least aligned with e3, orthogonalised; e2 = e3 x e1 */
    k = (fabs(e3[0]) <= fabs(e3[1]) && fabs(e3[0]) <= fabs(e3[2])) ? 0 : (fabs(e3[1]) <= fabs(e3[2]) ? 1 : 2);
    e1[0] = (k == 0) - e3[k] * e3[0];
    e1[1] = (k == 1) - e3[k] * e3[1];
    e1[2] = (k == 2) - e3[k] * e3[2];
    nm = 1.0 / sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]);
    for (k = 0; k < 3; ++k) {
        E[k] = e1[k] * nm;
        E[6 + k] = e3[k];
    }
    E[3] = e3[1] * E[2] - e3[2] * E[1];
    E[4] = e3[2] * E[0] - e3[0] * E[2];
    E[5] = e3[0] * E[1] - e3[1] * E[0];
    for (i = 0; i < ns; ++i) {
        const double *b = bs + 3 * i;
        const double x = E[0] * b[0] + E[1] * b[1] + E[2] * b[2];
        const double y = E[3] * b[0] + E[4] * b[1] + E[5] * b[2];
        const double z = E[6] * b[0] + E[7] * b[1] + E[8] * b[2];
        const double s2 = x * x + y * y; /* = 1 - z^2 */
        F->x[i] = x;
        F->y[i] = y;
        F->z[i] = z;
        F->s2[i] = s2;
        /* A += I - b b^T (upper triangle 00 01 02 11 12 22), in frame E */
        A[0] += 1.0 - x * x;
        A[1] -= x * y;
        A[2] -= x * z;
        A[3] += 1.0 - y * y;
        A[4] -= y * z;
        A[5] += s2;
    }
    F->adj[0] = A[3] * A[5] - A[4] * A[4];
    F->adj[1] = A[2] * A[4] - A[1] * A[5];
    F->adj[2] = A[1] * A[4] - A[2] * A[3];
    F->adj[3] = A[0] * A[5] - A[2] * A[2];
    F->adj[4] = A[1] * A[2] - A[0] * A[4];
    F->adj[5] = A[0] * A[3] - A[1] * A[1];
    det = A[0] * F->adj[0] + A[1] * F->adj[1] + A[2] * F->adj[2];
    tr = A[0] + A[3] + A[5];
    if (!(det > OP_POSE_REFIT_SINGULAR_TOL * tr * tr * tr)) return;
    F->inv = 1.0 / det;
    for (k = 0; k < 6; ++k) F->ai[k] = F->adj[k] * F->inv;
    F->ok = 1;
}

/* t for rotation R: y = -sum (I - b b^T) R P_i in frame E, t = E^T A^-1 y.
 * Returns 1, or 0 with t unchanged if the normal matrix is singular or the result not finite. */
static int refit_apply(const refit_frame *restrict F, const double *restrict Ps, int ns, const double *restrict R,
                        double *restrict t)
{
    double RE[9], y0 = 0.0, y1 = 0.0, y2 = 0.0, tp[3], tn[3];
    const double *E = F->E, *a = F->adj;
    int i, r;
    if (!F->ok) return 0;
    /* rows of E R: Y1 = e1 . (R P) = (E R)_0 . P, ... */
    mat3_mul(E, R, RE);
    for (i = 0; i < ns; ++i) {
        const double *P = Ps + 3 * i;
        const double x = F->x[i], yy = F->y[i], z = F->z[i];
        const double Y1 = RE[0] * P[0] + RE[1] * P[1] + RE[2] * P[2];
        const double Y2 = RE[3] * P[0] + RE[4] * P[1] + RE[5] * P[2];
        const double Y3 = RE[6] * P[0] + RE[7] * P[1] + RE[8] * P[2];
        const double xy = x * Y1 + yy * Y2, bY = xy + z * Y3;
        y0 -= Y1 - x * bY;
        y1 -= Y2 - yy * bY;
        y2 -= Y3 * F->s2[i] - z * xy;
    }
    tp[0] = (a[0] * y0 + a[1] * y1 + a[2] * y2) * F->inv;
    tp[1] = (a[1] * y0 + a[3] * y1 + a[4] * y2) * F->inv;
    tp[2] = (a[2] * y0 + a[4] * y1 + a[5] * y2) * F->inv;
    for (r = 0; r < 3; ++r) tn[r] = E[r] * tp[0] + E[3 + r] * tp[1] + E[6 + r] * tp[2];
    if (!(isfinite(tn[0]) && isfinite(tn[1]) && isfinite(tn[2]))) return 0;
    t[0] = tn[0];
    t[1] = tn[1];
    t[2] = tn[2];
    return 1;
}

/* One Gauss-Newton step on the object-space error sum |(I - b_i b_i^T)(R P_i + t)|^2 (Lu, Hager & Mjolsness
 * 2000), whose fixed point the hand-off iteration of OLAE passes approaches only linearly.  The residual is
 * linear in t and, to first order, in a rotation w about the target centroid: with Y_i = R q_i (q centred body
 * points), T = R cb + t, X_i = Y_i + T, e_i = (I - b b^T) X_i and c_i = b_i x Y_i, the normal equations are
 *     [H_ww  H_wT] [w ]     [sum Y_i x e_i]      H_ww = sum |Y|^2 I - Y Y^T - c c^T,
 *     [H_wT' A   ] [dT] = - [sum e_i      ],     H_wT = sum [Y]x + c b^T,  A = sum I - b b^T,
 * solved by eliminating dT (A^-1 from the refit frame) and a 3x3 adjugate; R <- Cayley(w) R, T <- T + dT.
 * Everything is formed in the refit frame E (e3 along the mean bearing, 1 - z^2 as x^2 + y^2), where a
 * small far target's depth direction keeps its accuracy.  Returns 1, or 0 with R, t unchanged. */
static int newton_step(const refit_frame *restrict F, const double *restrict q, int ns, const double *restrict cb,
                       double *restrict R, double *restrict t)
{
    double RE[9], Yb[3 * OP_POSE_MAX_POINTS], Cb[3 * OP_POSE_MAX_POINTS], Tc[3], T0, T1, T2;
    double gw0 = 0, gw1 = 0, gw2 = 0, gT0 = 0, gT1 = 0, gT2 = 0;
    double scc00 = 0, scc01 = 0, scc02 = 0, scc11 = 0, scc12 = 0, scc22 = 0;
    double k00 = 0, k01 = 0, k02 = 0, k10 = 0, k11 = 0, k12 = 0, k20 = 0, k21 = 0, k22 = 0;
    double Z[9], S00, S01, S02, S11, S12, S22, zg0, zg1, zg2, rw[3], w[3];
    double w0, w1, w2, d0, d1, d2, wc[3], dc[3], Rn[9], g2, Q[9], ty;
    double y00 = 0, y01 = 0, y02 = 0, y11 = 0, y12 = 0, y22 = 0;
    const double *E = F->E, *a = F->ai;
    int i, r;
    if (!F->ok) return 0;
    mat3_mul(E, R, RE);
    /* the centroid in the camera frame, then in E */
    for (r = 0; r < 3; ++r) Tc[r] = R[3 * r] * cb[0] + R[3 * r + 1] * cb[1] + R[3 * r + 2] * cb[2] + t[r];
    T0 = E[0] * Tc[0] + E[1] * Tc[1] + E[2] * Tc[2];
    T1 = E[3] * Tc[0] + E[4] * Tc[1] + E[5] * Tc[2];
    T2 = E[6] * Tc[0] + E[7] * Tc[1] + E[8] * Tc[2];
    /* four short loops rather than one with 27 accumulators (x86-64 has 16 registers) */
    for (i = 0; i < ns; ++i) {
        const double *qi = q + 3 * i;
        const double x = F->x[i], y = F->y[i], z = F->z[i];
        const double Y0 = RE[0] * qi[0] + RE[1] * qi[1] + RE[2] * qi[2];
        const double Y1 = RE[3] * qi[0] + RE[4] * qi[1] + RE[5] * qi[2];
        const double Y2 = RE[6] * qi[0] + RE[7] * qi[1] + RE[8] * qi[2];
        const double X0 = Y0 + T0, X1 = Y1 + T1, X2 = Y2 + T2;
        const double xy = x * X0 + y * X1, dd = xy + z * X2;
        const double e0 = X0 - x * dd, e1 = X1 - y * dd, e2 = X2 * F->s2[i] - z * xy;
        Yb[3 * i] = Y0;
        Yb[3 * i + 1] = Y1;
        Yb[3 * i + 2] = Y2;
        gT0 += e0;
        gT1 += e1;
        gT2 += e2;
        gw0 += Y1 * e2 - Y2 * e1;
        gw1 += Y2 * e0 - Y0 * e2;
        gw2 += Y0 * e1 - Y1 * e0;
    }
    for (i = 0; i < ns; ++i) {
        const double x = F->x[i], y = F->y[i], z = F->z[i], Y0 = Yb[3 * i], Y1 = Yb[3 * i + 1], Y2 = Yb[3 * i + 2];
        const double c0 = y * Y2 - z * Y1, c1 = z * Y0 - x * Y2, c2 = x * Y1 - y * Y0;
        Cb[3 * i] = c0;
        Cb[3 * i + 1] = c1;
        Cb[3 * i + 2] = c2;
        scc00 += c0 * c0;
        scc01 += c0 * c1;
        scc02 += c0 * c2;
        scc11 += c1 * c1;
        scc12 += c1 * c2;
        scc22 += c2 * c2;
    }
    /* K = H_wT = sum [Y]x + c b^T = sum c b^T (the Y_i = R q_i are centred) */
    for (i = 0; i < ns; ++i) {
        const double x = F->x[i], y = F->y[i], z = F->z[i], c0 = Cb[3 * i], c1 = Cb[3 * i + 1], c2 = Cb[3 * i + 2];
        k00 += c0 * x;
        k01 += c0 * y;
        k02 += c0 * z;
        k10 += c1 * x;
        k11 += c1 * y;
        k12 += c1 * z;
        k20 += c2 * x;
        k21 += c2 * y;
        k22 += c2 * z;
    }
    for (i = 0; i < ns; ++i) {
        const double Y0 = Yb[3 * i], Y1 = Yb[3 * i + 1], Y2 = Yb[3 * i + 2];
        y00 += Y0 * Y0;
        y01 += Y0 * Y1;
        y02 += Y0 * Y2;
        y11 += Y1 * Y1;
        y12 += Y1 * Y2;
        y22 += Y2 * Y2;
    }
    /* Z = A^-1 K^T (A^-1 = adj / det, symmetric); column r of K^T is row r of K */
#define POSE_ZCOL(r, q0, q1, q2)                                  \
    Z[r] = a[0] * (q0) + a[1] * (q1) + a[2] * (q2);                 \
    Z[3 + r] = a[1] * (q0) + a[3] * (q1) + a[4] * (q2);             \
    Z[6 + r] = a[2] * (q0) + a[4] * (q1) + a[5] * (q2)
    POSE_ZCOL(0, k00, k01, k02);
    POSE_ZCOL(1, k10, k11, k12);
    POSE_ZCOL(2, k20, k21, k22);
#undef POSE_ZCOL
    zg0 = a[0] * gT0 + a[1] * gT1 + a[2] * gT2;
    zg1 = a[1] * gT0 + a[3] * gT1 + a[4] * gT2;
    zg2 = a[2] * gT0 + a[4] * gT1 + a[5] * gT2;
    {
        ty = y00 + y11 + y22;
        /* Schur complement S = H_ww - K A^-1 K^T, H_ww = sum |Y|^2 I - Y Y^T - c c^T */
        S00 = ty - y00 - scc00 - (k00 * Z[0] + k01 * Z[3] + k02 * Z[6]);
        S01 = -y01 - scc01 - (k00 * Z[1] + k01 * Z[4] + k02 * Z[7]);
        S02 = -y02 - scc02 - (k00 * Z[2] + k01 * Z[5] + k02 * Z[8]);
        S11 = ty - y11 - scc11 - (k10 * Z[1] + k11 * Z[4] + k12 * Z[7]);
        S12 = -y12 - scc12 - (k10 * Z[2] + k11 * Z[5] + k12 * Z[8]);
        S22 = ty - y22 - scc22 - (k20 * Z[2] + k21 * Z[5] + k22 * Z[8]);
    }
    rw[0] = -gw0 + (k00 * zg0 + k01 * zg1 + k02 * zg2);
    rw[1] = -gw1 + (k10 * zg0 + k11 * zg1 + k12 * zg2);
    rw[2] = -gw2 + (k20 * zg0 + k21 * zg1 + k22 * zg2);
    if (sym3_solve(S00, S01, S02, S11, S12, S22, rw, POSE_NEWTON_SINGULAR_TOL, w) == 0.0) return 0;
    w0 = w[0];
    w1 = w[1];
    w2 = w[2];
    d0 = -(zg0 + Z[0] * w0 + Z[1] * w1 + Z[2] * w2);
    d1 = -(zg1 + Z[3] * w0 + Z[4] * w1 + Z[5] * w2);
    d2 = -(zg2 + Z[6] * w0 + Z[7] * w1 + Z[8] * w2);
    /* back to the camera frame: w_c = E^T w, dT_c = E^T dT */
    for (r = 0; r < 3; ++r) {
        wc[r] = E[r] * w0 + E[3 + r] * w1 + E[6 + r] * w2;
        dc[r] = E[r] * d0 + E[3 + r] * d1 + E[6 + r] * d2;
    }
    g2 = cayley_step(0.5 * wc[0], 0.5 * wc[1], 0.5 * wc[2], Q);
    mat3_mul(Q, R, Rn);
    {
        double tn[3];
        for (r = 0; r < 3; ++r)
            tn[r] = Tc[r] + dc[r] - (Rn[3 * r] * cb[0] + Rn[3 * r + 1] * cb[1] + Rn[3 * r + 2] * cb[2]);
        if (!(isfinite(tn[0]) && isfinite(tn[1]) && isfinite(tn[2]) && isfinite(g2))) return 0;
        for (r = 0; r < 9; ++r) R[r] = Rn[r];
        for (r = 0; r < 3; ++r) t[r] = tn[r];
    }
    return 1;
}

/* Solve the 6x6 SPD system A x = y by Cholesky, unrolled (A is read only below the diagonal).
 * Returns 0 if not SPD. */
static int chol6(const double A[36], const double y[6], double x[6])
{
    double l00, l10, l11, l20, l21, l22, l30, l31, l32, l33, l40, l41, l42, l43, l44, l50, l51, l52, l53, l54, l55, d, z0, z1, z2, z3, z4, z5;
    d = A[0];
    if (!(d > 0.0)) return 0;
    l00 = sqrt(d);
    d = 1.0 / l00;
    l10 = (A[6]) * d;
    l20 = (A[12]) * d;
    l30 = (A[18]) * d;
    l40 = (A[24]) * d;
    l50 = (A[30]) * d;
    d = A[7] - l10 * l10;
    if (!(d > 0.0)) return 0;
    l11 = sqrt(d);
    d = 1.0 / l11;
    l21 = (A[13] - l20 * l10) * d;
    l31 = (A[19] - l30 * l10) * d;
    l41 = (A[25] - l40 * l10) * d;
    l51 = (A[31] - l50 * l10) * d;
    d = A[14] - l20 * l20 - l21 * l21;
    if (!(d > 0.0)) return 0;
    l22 = sqrt(d);
    d = 1.0 / l22;
    l32 = (A[20] - l30 * l20 - l31 * l21) * d;
    l42 = (A[26] - l40 * l20 - l41 * l21) * d;
    l52 = (A[32] - l50 * l20 - l51 * l21) * d;
    d = A[21] - l30 * l30 - l31 * l31 - l32 * l32;
    if (!(d > 0.0)) return 0;
    l33 = sqrt(d);
    d = 1.0 / l33;
    l43 = (A[27] - l40 * l30 - l41 * l31 - l42 * l32) * d;
    l53 = (A[33] - l50 * l30 - l51 * l31 - l52 * l32) * d;
    d = A[28] - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43;
    if (!(d > 0.0)) return 0;
    l44 = sqrt(d);
    d = 1.0 / l44;
    l54 = (A[34] - l50 * l40 - l51 * l41 - l52 * l42 - l53 * l43) * d;
    d = A[35] - l50 * l50 - l51 * l51 - l52 * l52 - l53 * l53 - l54 * l54;
    if (!(d > 0.0)) return 0;
    l55 = sqrt(d);
    z0 = (y[0]) / l00;
    z1 = (y[1] - l10 * z0) / l11;
    z2 = (y[2] - l20 * z0 - l21 * z1) / l22;
    z3 = (y[3] - l30 * z0 - l31 * z1 - l32 * z2) / l33;
    z4 = (y[4] - l40 * z0 - l41 * z1 - l42 * z2 - l43 * z3) / l44;
    z5 = (y[5] - l50 * z0 - l51 * z1 - l52 * z2 - l53 * z3 - l54 * z4) / l55;
    x[5] = (z5) / l55;
    x[4] = (z4 - l54 * x[5]) / l44;
    x[3] = (z3 - l43 * x[4] - l53 * x[5]) / l33;
    x[2] = (z2 - l32 * x[3] - l42 * x[4] - l52 * x[5]) / l22;
    x[1] = (z1 - l21 * x[2] - l31 * x[3] - l41 * x[4] - l51 * x[5]) / l11;
    x[0] = (z0 - l10 * x[1] - l20 * x[2] - l30 * x[3] - l40 * x[4] - l50 * x[5]) / l00;
    return 1;
}

/* tangent-plane cost sum |(b x X)/(b . X)|^2; inf if a point is not in front along its bearing */
static double gn_cost(const double *Ps, const double *bs, int ns, const double R[9], const double t[3])
{
    double c = 0.0, X[3], z, cx, cy, cz;
    int i;
    for (i = 0; i < ns; ++i) {
        const double *b = bs + 3 * i;
        xform(R, t, Ps + 3 * i, X);
        z = b[0] * X[0] + b[1] * X[1] + b[2] * X[2];
        if (!(z > 0.0)) return INFINITY;
        cx = b[1] * X[2] - b[2] * X[1];
        cy = b[2] * X[0] - b[0] * X[2];
        cz = b[0] * X[1] - b[1] * X[0];
        c += (cx * cx + cy * cy + cz * cz) / (z * z);
    }
    return c;
}

/* Tangent frame of each bearing (u, v, b orthonormal).  The residual r = (b x X) / (b . X) lies in the
 * plane of u and v, where its components are (v . X, -u . X) / (b . X): the same cost and the same
 * Gauss-Newton step with 2 rows per point instead of 3. */
static void tangent_frames(const double *bs, int ns, double *uv)
{
    int i, k;
    for (i = 0; i < ns; ++i) {
        const double *b = bs + 3 * i;
        double *u = uv + 6 * i, *v = uv + 6 * i + 3, nu;
        k = (fabs(b[0]) <= fabs(b[1]) && fabs(b[0]) <= fabs(b[2])) ? 0 : (fabs(b[1]) <= fabs(b[2]) ? 1 : 2);
        u[0] = (k == 0) - b[k] * b[0];
        u[1] = (k == 1) - b[k] * b[1];
        u[2] = (k == 2) - b[k] * b[2];
        nu = 1.0 / sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
        u[0] *= nu;
        u[1] *= nu;
        u[2] *= nu;
        v[0] = b[1] * u[2] - b[2] * u[1];
        v[1] = b[2] * u[0] - b[0] * u[2];
        v[2] = b[0] * u[1] - b[1] * u[0];
    }
}

static void gauss_newton(const double *Ps, const double *bs, int ns, double R[9], double t[3])
{
    int it, i, r, c, k;
    double uv[6 * OP_POSE_MAX_POINTS];
    double cost = gn_cost(Ps, bs, ns, R, t);
    tangent_frames(bs, ns, uv);
    for (it = 0; it < OP_POSE_GN_MAX_ITER && isfinite(cost); ++it) {
        double JtJ[36], Jtr[6] = {0, 0, 0, 0, 0, 0}, dx[6], Rn[9], tn[3], E[9];
        double th2, th, s, cc, w[3], newcost, step2;
        double h00 = 0, h01 = 0, h02 = 0, h03 = 0, h04 = 0, h05 = 0, h11 = 0, h12 = 0, h13 = 0, h14 = 0, h15 = 0;
        double h22 = 0, h23 = 0, h24 = 0, h25 = 0, h33 = 0, h34 = 0, h35 = 0, h44 = 0, h45 = 0, h55 = 0;
        for (i = 0; i < ns; ++i) {
            const double *b = bs + 3 * i, *u = uv + 6 * i, *v = uv + 6 * i + 3, *P = Ps + 3 * i;
            const double Y0 = R[0] * P[0] + R[1] * P[1] + R[2] * P[2];
            const double Y1 = R[3] * P[0] + R[4] * P[1] + R[5] * P[2];
            const double Y2 = R[6] * P[0] + R[7] * P[1] + R[8] * P[2];
            const double X0 = Y0 + t[0], X1 = Y1 + t[1], X2 = Y2 + t[2];
            const double iz = 1.0 / (b[0] * X0 + b[1] * X1 + b[2] * X2);
            const double e1 = (v[0] * X0 + v[1] * X1 + v[2] * X2) * iz;
            const double e2 = -(u[0] * X0 + u[1] * X1 + u[2] * X2) * iz;
            /* de/dX rows g = (v - e1 b) / z and (-u - e2 b) / z; dX = w x Y + dt: J row = [Y x g, g] */
            const double g0 = (v[0] - e1 * b[0]) * iz, g1 = (v[1] - e1 * b[1]) * iz, g2 = (v[2] - e1 * b[2]) * iz;
            const double k0 = (-u[0] - e2 * b[0]) * iz, k1 = (-u[1] - e2 * b[1]) * iz, k2 = (-u[2] - e2 * b[2]) * iz;
            const double a0 = Y1 * g2 - Y2 * g1, a1 = Y2 * g0 - Y0 * g2, a2 = Y0 * g1 - Y1 * g0;
            const double c0 = Y1 * k2 - Y2 * k1, c1 = Y2 * k0 - Y0 * k2, c2 = Y0 * k1 - Y1 * k0;
            h00 += a0 * a0 + c0 * c0;
            h01 += a0 * a1 + c0 * c1;
            h02 += a0 * a2 + c0 * c2;
            h03 += a0 * g0 + c0 * k0;
            h04 += a0 * g1 + c0 * k1;
            h05 += a0 * g2 + c0 * k2;
            h11 += a1 * a1 + c1 * c1;
            h12 += a1 * a2 + c1 * c2;
            h13 += a1 * g0 + c1 * k0;
            h14 += a1 * g1 + c1 * k1;
            h15 += a1 * g2 + c1 * k2;
            h22 += a2 * a2 + c2 * c2;
            h23 += a2 * g0 + c2 * k0;
            h24 += a2 * g1 + c2 * k1;
            h25 += a2 * g2 + c2 * k2;
            h33 += g0 * g0 + k0 * k0;
            h34 += g0 * g1 + k0 * k1;
            h35 += g0 * g2 + k0 * k2;
            h44 += g1 * g1 + k1 * k1;
            h45 += g1 * g2 + k1 * k2;
            h55 += g2 * g2 + k2 * k2;
            /* -J^T e */
            Jtr[0] -= a0 * e1 + c0 * e2;
            Jtr[1] -= a1 * e1 + c1 * e2;
            Jtr[2] -= a2 * e1 + c2 * e2;
            Jtr[3] -= g0 * e1 + k0 * e2;
            Jtr[4] -= g1 * e1 + k1 * e2;
            Jtr[5] -= g2 * e1 + k2 * e2;
        }
        JtJ[0] = h00;
        JtJ[6] = JtJ[1] = h01;
        JtJ[12] = JtJ[2] = h02;
        JtJ[18] = JtJ[3] = h03;
        JtJ[24] = JtJ[4] = h04;
        JtJ[30] = JtJ[5] = h05;
        JtJ[7] = h11;
        JtJ[13] = JtJ[8] = h12;
        JtJ[19] = JtJ[9] = h13;
        JtJ[25] = JtJ[10] = h14;
        JtJ[31] = JtJ[11] = h15;
        JtJ[14] = h22;
        JtJ[20] = JtJ[15] = h23;
        JtJ[26] = JtJ[16] = h24;
        JtJ[32] = JtJ[17] = h25;
        JtJ[21] = h33;
        JtJ[27] = JtJ[22] = h34;
        JtJ[33] = JtJ[23] = h35;
        JtJ[28] = h44;
        JtJ[34] = JtJ[29] = h45;
        JtJ[35] = h55;
        if (!chol6(JtJ, Jtr, dx)) break;
        /* R <- exp([w]x) R (Rodrigues), t <- t + dt */
        w[0] = dx[0];
        w[1] = dx[1];
        w[2] = dx[2];
        th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
        th = sqrt(th2);
        if (th < 1e-8) {
            s = 1.0 - th2 / 6.0;
            cc = 0.5 - th2 / 24.0;
        } else {
            s = sin(th) / th;
            cc = (1.0 - cos(th)) / th2;
        }
        E[0] = 1.0 - cc * (w[1] * w[1] + w[2] * w[2]);
        E[1] = -s * w[2] + cc * w[0] * w[1];
        E[2] = s * w[1] + cc * w[0] * w[2];
        E[3] = s * w[2] + cc * w[0] * w[1];
        E[4] = 1.0 - cc * (w[0] * w[0] + w[2] * w[2]);
        E[5] = -s * w[0] + cc * w[1] * w[2];
        E[6] = -s * w[1] + cc * w[0] * w[2];
        E[7] = s * w[0] + cc * w[1] * w[2];
        E[8] = 1.0 - cc * (w[0] * w[0] + w[1] * w[1]);
        for (r = 0; r < 3; ++r)
            for (c = 0; c < 3; ++c)
                Rn[3 * r + c] = E[3 * r] * R[c] + E[3 * r + 1] * R[3 + c] + E[3 * r + 2] * R[6 + c];
        for (r = 0; r < 3; ++r) tn[r] = t[r] + dx[3 + r];
        newcost = gn_cost(Ps, bs, ns, Rn, tn);
        if (!(newcost <= cost * (1.0 + POSE_GN_COST_SLACK))) break; /* diverging: keep the last pose */
        for (k = 0; k < 9; ++k) R[k] = Rn[k];
        for (k = 0; k < 3; ++k) t[k] = tn[k];
        step2 = th2 + (dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5]) /
                          (1.0 + t[0] * t[0] + t[1] * t[1] + t[2] * t[2]);
        cost = newcost;
        if (step2 < POSE_GN_STEP2_TOL) break;
    }
}

/* the top OP_POSE_TRIPLE_TRIES (= 3) triples by score, ties in target order: (s, m) goes before (S, M) */
#define POSE_BEFORE(s, m, S, M) ((s) > (S) || ((s) == (S) && (m) < (M)))

/* Steps 1-2 for one frame into P (see op_pose_frame).  Returns 1, or 0 if the frame fails (a seen bearing
 * infinite or of norm < POSE_MIN_NORM, or fewer than 4 seen). */
static inline int pose_prepare(const op_pose_target *tg, const double *f, const unsigned char *visible,
                               op_pose_frame *P)
{
    double *bn = P->bn, *bs = P->bs, *Ps = P->Ps;
    int *idx = P->idx, *o = P->order;
    const int n = tg->n;
    int i, a, nseen = 0;
    unsigned smask = 0;
    /* best three triples so far (score, index) */
    double s0 = -1.0, s1 = -1.0, s2 = -1.0;
    o[0] = o[1] = o[2] = OP_POSE_MAX_TRIPLES;
    /* 1. seen emitters, normalised bearings */
    for (i = 0; i < n; ++i) {
        const double *fi = f + 3 * i;
        double nn, b0, b1, b2;
        if (visible && !visible[i]) continue;
        /* a sum of squares is NaN exactly when a component is (no inf - inf can occur) */
        nn = fi[0] * fi[0] + fi[1] * fi[1] + fi[2] * fi[2];
        if (isnan(nn)) continue;
        nn = sqrt(nn);
        if (!(nn >= POSE_MIN_NORM) || !isfinite(nn)) return 0;
        nn = 1.0 / nn;
        b0 = fi[0] * nn;
        b1 = fi[1] * nn;
        b2 = fi[2] * nn;
        bn[3 * i] = bs[3 * nseen] = b0;
        bn[3 * i + 1] = bs[3 * nseen + 1] = b1;
        bn[3 * i + 2] = bs[3 * nseen + 2] = b2;
        Ps[3 * nseen] = tg->P[3 * i];
        Ps[3 * nseen + 1] = tg->P[3 * i + 1];
        Ps[3 * nseen + 2] = tg->P[3 * i + 2];
        idx[nseen++] = i;
        smask |= 1u << i;
    }
    P->nseen = nseen;
    P->smask = smask;
    if (nseen < 4) return 0;
    /* 2. best-conditioned seen triples: largest bearing-triangle area, ties in target order; only the
     *    triples whose right-angle vertex is seen are looked at */
    for (a = 0; a < nseen; ++a) {
        const int j = idx[a], qend = tg->vstart[j + 1];
        int q;
        for (q = tg->vstart[j]; q < qend; ++q) {
            const unsigned char *tj;
            double sc;
            int m;
            if (tg->vmask[q] & ~smask) continue;
            m = tg->vtri[q];
            tj = tg->tijk + 3 * m;
            sc = tri_score(bn + 3 * tj[0], bn + 3 * tj[1], bn + 3 * tj[2]);
            if (!POSE_BEFORE(sc, m, s2, o[2])) continue;
            if (POSE_BEFORE(sc, m, s1, o[1])) {
                s2 = s1;
                o[2] = o[1];
                if (POSE_BEFORE(sc, m, s0, o[0])) {
                    s1 = s0;
                    o[1] = o[0];
                    s0 = sc;
                    o[0] = m;
                } else {
                    s1 = sc;
                    o[1] = m;
                }
            } else {
                s2 = sc;
                o[2] = m;
            }
        }
    }
    P->ntry = (o[0] < OP_POSE_MAX_TRIPLES) + (o[1] < OP_POSE_MAX_TRIPLES) + (o[2] < OP_POSE_MAX_TRIPLES);
    return 1;
}

int op_pose_prepare(const op_pose_target *tg, const double *f, const unsigned char *visible, op_pose_frame *P)
{
    return P->ok = pose_prepare(tg, f, visible, P);
}

int op_estimate_pose(const op_pose_target *tg, const double *f, const unsigned char *visible, int flags,
                     double R[9], double t[3], int triple[3], int *n_candidates, double *residual_rad,
                     double *residuals_rad)
{
    op_pose_frame PF;
    if (!tg || tg->n < 4) {
        *n_candidates = 0;
        fail_out(0, R, t, triple, residual_rad, residuals_rad);
        return 0;
    }
    PF.ok = pose_prepare(tg, f, visible, &PF);
    return op_estimate_pose_prepared(tg, &PF, flags, R, t, triple, n_candidates, residual_rad, residuals_rad);
}

int op_estimate_pose_prepared(const op_pose_target *tg, const op_pose_frame *pf, int flags, double R[9], double t[3],
                              int triple[3], int *n_candidates, double *residual_rad, double *residuals_rad)
{
    const double *bn = pf->bn, *bs = pf->bs, *Ps = pf->Ps; /* bearings by emitter; bearings, points packed */
    const int *idx = pf->idx, *o = pf->order;              /* seen emitters; triples to try */
    const int n = tg->n;
    int i, k, a, nseen, ntry, used = -1, ijk[3] = {-1, -1, -1};
    unsigned exact = 0; /* the P3P triple's emitters (on their bearings at the P3P pose) */
    double R0[9], t0[3], Rn[9];

    *n_candidates = 0;
    if (!pf->ok) {
        fail_out(n, R, t, triple, residual_rad, residuals_rad);
        return 0;
    }
    nseen = pf->nseen;
    ntry = pf->ntry;
    /* 3-4. tailored P3P on the triples in that order; candidate that best explains the others */
    for (k = 0; k < ntry && used < 0; ++k) {
        const op_pose_triple *T = &tg->tr[o[k]];
        double f9[9], Rc[36], tc[12];
        int oth[OP_POSE_MAX_POINTS], no = 0, ns, c;
        for (c = 0; c < 3; ++c) {
            f9[c] = bn[3 * T->i + c];
            f9[3 + c] = bn[3 * T->j + c];
            f9[6 + c] = bn[3 * T->k + c];
        }
        for (a = 0; a < nseen; ++a)
            if (!((T->mask >> idx[a]) & 1u)) oth[no++] = idx[a];
        ns = T->square ? op_p3p_kneip_square(f9, T->a, Rc, tc) : op_p3p_kneip_orthogonal(f9, &T->geo, Rc, tc);
        if (pick_candidate(T->Pc, oth, no, bn, Rc, tc, ns, T->R_bc, T->t_bc, R0, t0)) {
            used = 1;
            ijk[0] = T->i;
            ijk[1] = T->j;
            ijk[2] = T->k;
            exact = T->mask;
            *n_candidates = ns;
        }
    }
    if (ntry == 0) {
        /* no right-angle triple seen: general Kneip on the seen triple of largest bearing-triangle area */
        double f9[9], P9[9], Rc[36], tc[12], bestsc = -1.0;
        int b, c, ns, g[3] = {0, 1, 2}, oth[OP_POSE_MAX_POINTS], no = 0;
        for (a = 0; a < nseen; ++a)
            for (b = a + 1; b < nseen; ++b)
                for (c = b + 1; c < nseen; ++c) {
                    double sc = tri_score(bs + 3 * a, bs + 3 * b, bs + 3 * c);
                    if (sc > bestsc) {
                        bestsc = sc;
                        g[0] = a;
                        g[1] = b;
                        g[2] = c;
                    }
                }
        for (a = 0; a < 3; ++a)
            for (k = 0; k < 3; ++k) {
                f9[3 * a + k] = bs[3 * g[a] + k];
                P9[3 * a + k] = Ps[3 * g[a] + k];
            }
        for (a = 0; a < nseen; ++a)
            if (a != g[0] && a != g[1] && a != g[2]) oth[no++] = idx[a];
        ns = op_p3p_kneip(f9, P9, Rc, tc);
        if (pick_candidate(tg->P, oth, no, bn, Rc, tc, ns, 0, 0, R0, t0)) {
            used = 1;
            for (k = 0; k < 3; ++k) ijk[k] = idx[g[k]];
            exact = (1u << ijk[0]) | (1u << ijk[1]) | (1u << ijk[2]);
            *n_candidates = ns;
        }
    }
    if (used < 0) {
        fail_out(n, R, t, triple, residual_rad, residuals_rad);
        return 0;
    }
    orthonormalize(R0);
    /* 5. OLAE over every seen emitter, each placed along its bearing at the depth nearest the prediction
     *    (ch. V.A); one pass, or two (OP_POSE_TWO_PASSES: the first's t refitted for its rotation, the
     *    second placing the points from that pose); then 5b, the object-space Newton step (or, with
     *    OP_POSE_NO_NEWTON, the translation refitted for OLAE's rotation).  OLAE is solved relative to the last rotation
     *    R0 (no CRP singularity): the placed points are turned by R0^T, R = R0 R'', t = R0 t''.
     *    The body side (centroid cb, centred points q, B = sum q q^T) and the refit's normal matrix
     *    depend only on which emitters are seen and on the bearings: set up once per frame. */
    {
        double cb[3] = {0, 0, 0}, B[9], q[3 * OP_POSE_MAX_POINTS], inv = 1.0 / nseen;
        double b00 = 0, b01 = 0, b02 = 0, b11 = 0, b12 = 0, b22 = 0;
        refit_frame F;
        const int npass = (flags & OP_POSE_TWO_PASSES) ? 2 : 1, newton = !(flags & OP_POSE_NO_NEWTON);
        int pass;
        for (a = 0; a < nseen; ++a) {
            cb[0] += Ps[3 * a];
            cb[1] += Ps[3 * a + 1];
            cb[2] += Ps[3 * a + 2];
        }
        cb[0] *= inv;
        cb[1] *= inv;
        cb[2] *= inv;
        for (a = 0; a < nseen; ++a) {
            const double q0 = Ps[3 * a] - cb[0], q1 = Ps[3 * a + 1] - cb[1], q2 = Ps[3 * a + 2] - cb[2];
            q[3 * a] = q0;
            q[3 * a + 1] = q1;
            q[3 * a + 2] = q2;
            b00 += q0 * q0;
            b01 += q0 * q1;
            b02 += q0 * q2;
            b11 += q1 * q1;
            b12 += q1 * q2;
            b22 += q2 * q2;
        }
        B[0] = b00;
        B[1] = B[3] = b01;
        B[2] = B[6] = b02;
        B[4] = b11;
        B[5] = B[7] = b12;
        B[8] = b22;
        if (!op_olae_spans_plane(B)) {
            fail_out(n, R, t, triple, residual_rad, residuals_rad);
            return 0;
        }
        refit_setup(bs, nseen, &F);
        for (pass = 0; pass < npass; ++pass) {
            /* placed points in the R0 frame: u_i = R0^T (r_i b_i) = r_i c_i with c_i = R0^T b_i and
             * r_i = (R0 P_i + t0) . b_i = c_i . X_i, X_i = P_i + tau, tau = R0^T t0 (the prediction in the R0
             * frame).  Written as u_i = X_i - e_i, e_i = X_i - (c_i . X_i) c_i the prediction's offset from the
             * bearing line, the moments are (q_i = P_i - cb centred, so sum u q^T = sum (q - e) q^T)
             *     C = sum u q^T = B - D,   A = sum (u - cu)(u - cu)^T = B - D - D^T + sum e e^T - n ebar ebar^T,
             * with D = sum e q^T and cu = cb + tau - ebar: algebraically the scatter of the placed points.
             * On the first pass, from P3P, the triple's own points lie on their bearings (e = 0 to the P3P's
             * rounding), so only the other points are visited. */
            double A[9], C[9], Rp[9], tp[3], tau[3], cu[3];
            double d00 = 0, d01 = 0, d02 = 0, d10 = 0, d11 = 0, d12 = 0, d20 = 0, d21 = 0, d22 = 0;
            double se0 = 0, se1 = 0, se2 = 0, ee00 = 0, ee01 = 0, ee02 = 0, ee11 = 0, ee12 = 0, ee22 = 0;
            const unsigned skip = pass == 0 ? exact : 0u;
            for (i = 0; i < 3; ++i) tau[i] = R0[i] * t0[0] + R0[3 + i] * t0[1] + R0[6 + i] * t0[2];
            for (a = 0; a < nseen; ++a) {
                const double *b = bs + 3 * a, *P = Ps + 3 * a, *qa = q + 3 * a;
                double c0, c1, c2, X0, X1, X2, dd, e0, e1, e2;
                if ((skip >> idx[a]) & 1u) continue;
                c0 = R0[0] * b[0] + R0[3] * b[1] + R0[6] * b[2];
                c1 = R0[1] * b[0] + R0[4] * b[1] + R0[7] * b[2];
                c2 = R0[2] * b[0] + R0[5] * b[1] + R0[8] * b[2];
                X0 = P[0] + tau[0];
                X1 = P[1] + tau[1];
                X2 = P[2] + tau[2];
                dd = c0 * X0 + c1 * X1 + c2 * X2;
                e0 = X0 - dd * c0;
                e1 = X1 - dd * c1;
                e2 = X2 - dd * c2;
                d00 += e0 * qa[0];
                d01 += e0 * qa[1];
                d02 += e0 * qa[2];
                d10 += e1 * qa[0];
                d11 += e1 * qa[1];
                d12 += e1 * qa[2];
                d20 += e2 * qa[0];
                d21 += e2 * qa[1];
                d22 += e2 * qa[2];
                se0 += e0;
                se1 += e1;
                se2 += e2;
                ee00 += e0 * e0;
                ee01 += e0 * e1;
                ee02 += e0 * e2;
                ee11 += e1 * e1;
                ee12 += e1 * e2;
                ee22 += e2 * e2;
            }
            /* ebar = se / n; sum e e^T - n ebar ebar^T = ee - se se^T / n */
            C[0] = B[0] - d00;
            C[1] = B[1] - d01;
            C[2] = B[2] - d02;
            C[3] = B[3] - d10;
            C[4] = B[4] - d11;
            C[5] = B[5] - d12;
            C[6] = B[6] - d20;
            C[7] = B[7] - d21;
            C[8] = B[8] - d22;
            A[0] = B[0] - 2.0 * d00 + (ee00 - se0 * se0 * inv);
            A[4] = B[4] - 2.0 * d11 + (ee11 - se1 * se1 * inv);
            A[8] = B[8] - 2.0 * d22 + (ee22 - se2 * se2 * inv);
            A[1] = A[3] = B[1] - (d01 + d10) + (ee01 - se0 * se1 * inv);
            A[2] = A[6] = B[2] - (d02 + d20) + (ee02 - se0 * se2 * inv);
            A[5] = A[7] = B[5] - (d12 + d21) + (ee12 - se1 * se2 * inv);
            cu[0] = cb[0] + tau[0] - se0 * inv;
            cu[1] = cb[1] + tau[1] - se1 * inv;
            cu[2] = cb[2] + tau[2] - se2 * inv;
            if (!op_olae_rotation_from_moments(A, B, C, Rp)) {
                fail_out(n, R, t, triple, residual_rad, residuals_rad);
                return 0;
            }
            mat3_mul(R0, Rp, Rn);
            /* before the Newton step neither the refit nor OLAE's own t is needed: the step solves for t
             * exactly (its result does not depend on the t it starts from; the P3P t stays as its start) */
            if (newton && pass == npass - 1) {
                for (k = 0; k < 9; ++k) R0[k] = Rn[k];
                break;
            }
            if (!refit_apply(&F, Ps, nseen, Rn, t0)) {
                /* singular refit: OLAE's own t = R0 t'', t'' = cu - R'' cb */
                for (i = 0; i < 3; ++i) tp[i] = cu[i] - (Rp[3 * i] * cb[0] + Rp[3 * i + 1] * cb[1] + Rp[3 * i + 2] * cb[2]);
                for (i = 0; i < 3; ++i) t0[i] = R0[3 * i] * tp[0] + R0[3 * i + 1] * tp[1] + R0[3 * i + 2] * tp[2];
            }
            if (!(isfinite(t0[0]) && isfinite(t0[1]) && isfinite(t0[2]))) {
                fail_out(n, R, t, triple, residual_rad, residuals_rad);
                return 0;
            }
            for (k = 0; k < 9; ++k) R0[k] = Rn[k];
        }
        /* 5b. one Gauss-Newton step on the object-space error (or, if its system is singular, the refit) */
        if (newton && !newton_step(&F, q, nseen, cb, R0, t0)) refit_apply(&F, Ps, nseen, R0, t0);
    }
    for (k = 0; k < 9; ++k) R[k] = R0[k];
    for (k = 0; k < 3; ++k) t[k] = t0[k];
    /* 6. optional Gauss-Newton on the bearing error */
    if (flags & OP_POSE_GAUSS_NEWTON) gauss_newton(Ps, bs, nseen, R, t);
    /* 7. angular residuals */
    {
        double X[3], cx, cy, cz, z, ss = 0.0, e;
        for (i = 0; i < n; ++i) residuals_rad[i] = NAN;
        for (a = 0; a < nseen; ++a) {
            const double *b = bs + 3 * a;
            xform(R, t, Ps + 3 * a, X);
            z = b[0] * X[0] + b[1] * X[1] + b[2] * X[2];
            cx = b[1] * X[2] - b[2] * X[1];
            cy = b[2] * X[0] - b[0] * X[2];
            cz = b[0] * X[1] - b[1] * X[0];
            e = angle_of(sqrt(cx * cx + cy * cy + cz * cz), z);
            residuals_rad[idx[a]] = e;
            ss += e * e;
        }
        *residual_rad = sqrt(ss / nseen);
        if (!isfinite(*residual_rad)) {
            fail_out(n, R, t, triple, residual_rad, residuals_rad);
            return 0;
        }
    }
    for (k = 0; k < 3; ++k) triple[k] = ijk[k];
    return 1;
}
