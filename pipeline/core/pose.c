/* Pose stage: triple choice, tailored P3P, disambiguation, OLAE, optional Gauss-Newton; see pose.h. */
#include "pose.h"

#include <math.h>

#include "olae.h"

#define POSE_MIN_NORM 1e-12
/* Gauss-Newton: a step is kept unless it raises the cost by more than rounding (this relative slack);
 * converged when the squared step (rotation rad^2 + translation^2 / (1 + |t|^2)) is below the tolerance */
#define POSE_GN_COST_SLACK 1e-9
#define POSE_GN_STEP2_TOL 1e-24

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
        ++m;
    }
    if (m == 0) return 0;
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
static void xform(const double R[9], const double t[3], const double p[3], double X[3])
{
    X[0] = R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + t[0];
    X[1] = R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + t[1];
    X[2] = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + t[2];
}

/* squared chord |b - X/|X||^2 (4 for unusable X) */
static double chord2(const double b[3], const double X[3])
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
        return x * (1.0 + x2 * (-1.0 / 3 + x2 * (1.0 / 5 + x2 * (-1.0 / 7 + x2 * (1.0 / 9 + x2 * (-1.0 / 11 + x2 * (1.0 / 13 - x2 / 15)))))));
    }
    return atan2(s, z);
}

/* |(bj - bi) x (bk - bi)|^2: (twice) the bearing triangle's area, squared */
static double tri_score(const double *bi, const double *bj, const double *bk)
{
    double u[3], v[3], c0, c1, c2;
    int k;
    for (k = 0; k < 3; ++k) {
        u[k] = bj[k] - bi[k];
        v[k] = bk[k] - bi[k];
    }
    c0 = u[1] * v[2] - u[2] * v[1];
    c1 = u[2] * v[0] - u[0] * v[2];
    c2 = u[0] * v[1] - u[1] * v[0];
    return c0 * c0 + c1 * c1 + c2 * c2;
}

/* Of ns P3P candidates keep the one that best explains the seen emitters other than (ti, tj, tk).
 * Candidates are in the frame of the points Pf (the triple's canonical frame, or the body frame when
 * R_bc is NULL); the winner is mapped to the body frame: R = Rc R_bc^T, t = tc - R t_bc.
 * Returns 1 and the body pose if any candidate is finite. */
static int pick_candidate(const double *Pf, int n, const double *bn, const unsigned char *seen, int ti, int tj,
                          int tk, const double *Rc, const double *tc, int ns, const double *R_bc,
                          const double *t_bc, double R0[9], double t0[3])
{
    double best = INFINITY;
    int s, i, k, r, c, bs = -1;
    for (s = 0; s < ns; ++s) {
        const double *Rs = Rc + 9 * s, *ts = tc + 3 * s;
        double X[3], sc = 0.0, chk = 0.0;
        for (k = 0; k < 9; ++k) chk += Rs[k];
        chk += ts[0] + ts[1] + ts[2];
        if (!isfinite(chk)) continue; /* a finite sum means every entry is finite */
        for (i = 0; i < n; ++i) {
            if (!seen[i] || i == ti || i == tj || i == tk) continue;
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
        for (r = 0; r < 3; ++r)
            for (c = 0; c < 3; ++c)
                R0[3 * r + c] = Rs[3 * r] * R_bc[3 * c] + Rs[3 * r + 1] * R_bc[3 * c + 1] + Rs[3 * r + 2] * R_bc[3 * c + 2];
        for (r = 0; r < 3; ++r)
            t0[r] = ts[r] - (R0[3 * r] * t_bc[0] + R0[3 * r + 1] * t_bc[1] + R0[3 * r + 2] * t_bc[2]);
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

/* Translation refit for a fixed R: t minimising sum |(I - b b^T)(R P_i + t)|^2 over the seen emitters (the
 * object-space error of Lu, Hager & Mjolsness 2000; closed form, a 3x3 solve).  OLAE ties t to the centroid
 * of the P3P-placed points (thesis ch. V.H, Fig. 21); this gives the bearings' own best t for OLAE's R.
 * Solved in a frame E = [e1 e2 e3] with e3 along the mean bearing, where each bearing is (x, y, z) with
 * x, y small and 1 - z^2 = x^2 + y^2 is formed without cancellation: the depth direction of a small, far
 * target is then as accurate as the bearings allow.  Leaves t unchanged if the system is singular. */
static void refit_translation(const op_pose_target *tg, const double *bn, const unsigned char *seen,
                              const double R[9], double t[3])
{
    double m[3] = {0, 0, 0}, e1[3], e2[3], e3[3], nm, A[6] = {0, 0, 0, 0, 0, 0}, y[3] = {0, 0, 0};
    double a00, a01, a02, a11, a12, a22, det, tr, inv, tp[3], tn[3];
    int i, k;
    for (i = 0; i < tg->n; ++i)
        if (seen[i])
            for (k = 0; k < 3; ++k) m[k] += bn[3 * i + k];
    nm = sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
    if (!(nm > 0.0)) return;
    for (k = 0; k < 3; ++k) e3[k] = m[k] / nm;
    /* e1: the axis least aligned with e3, orthogonalised; e2 = e3 x e1 */
    k = (fabs(e3[0]) <= fabs(e3[1]) && fabs(e3[0]) <= fabs(e3[2])) ? 0 : (fabs(e3[1]) <= fabs(e3[2]) ? 1 : 2);
    e1[0] = (k == 0) - e3[k] * e3[0];
    e1[1] = (k == 1) - e3[k] * e3[1];
    e1[2] = (k == 2) - e3[k] * e3[2];
    nm = 1.0 / sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]);
    for (k = 0; k < 3; ++k) e1[k] *= nm;
    e2[0] = e3[1] * e1[2] - e3[2] * e1[1];
    e2[1] = e3[2] * e1[0] - e3[0] * e1[2];
    e2[2] = e3[0] * e1[1] - e3[1] * e1[0];
    for (i = 0; i < tg->n; ++i) {
        const double *b = bn + 3 * i, *P = tg->P + 3 * i;
        double Y[3], x, yy, z, Y1, Y2, Y3, bY, s2;
        if (!seen[i]) continue;
        Y[0] = R[0] * P[0] + R[1] * P[1] + R[2] * P[2];
        Y[1] = R[3] * P[0] + R[4] * P[1] + R[5] * P[2];
        Y[2] = R[6] * P[0] + R[7] * P[1] + R[8] * P[2];
        x = e1[0] * b[0] + e1[1] * b[1] + e1[2] * b[2];
        yy = e2[0] * b[0] + e2[1] * b[1] + e2[2] * b[2];
        z = e3[0] * b[0] + e3[1] * b[1] + e3[2] * b[2];
        Y1 = e1[0] * Y[0] + e1[1] * Y[1] + e1[2] * Y[2];
        Y2 = e2[0] * Y[0] + e2[1] * Y[1] + e2[2] * Y[2];
        Y3 = e3[0] * Y[0] + e3[1] * Y[1] + e3[2] * Y[2];
        s2 = x * x + yy * yy; /* = 1 - z^2 */
        bY = x * Y1 + yy * Y2 + z * Y3;
        /* A += I - b b^T (upper triangle 00 01 02 11 12 22), y -= (I - b b^T) Y, in frame E */
        A[0] += 1.0 - x * x;
        A[1] -= x * yy;
        A[2] -= x * z;
        A[3] += 1.0 - yy * yy;
        A[4] -= yy * z;
        A[5] += s2;
        y[0] -= Y1 - x * bY;
        y[1] -= Y2 - yy * bY;
        y[2] -= Y3 * s2 - z * (x * Y1 + yy * Y2);
    }
    a00 = A[3] * A[5] - A[4] * A[4];
    a01 = A[2] * A[4] - A[1] * A[5];
    a02 = A[1] * A[4] - A[2] * A[3];
    a11 = A[0] * A[5] - A[2] * A[2];
    a12 = A[1] * A[2] - A[0] * A[4];
    a22 = A[0] * A[3] - A[1] * A[1];
    det = A[0] * a00 + A[1] * a01 + A[2] * a02;
    tr = A[0] + A[3] + A[5];
    if (!(det > 1e-15 * tr * tr * tr)) return;
    inv = 1.0 / det;
    tp[0] = (a00 * y[0] + a01 * y[1] + a02 * y[2]) * inv;
    tp[1] = (a01 * y[0] + a11 * y[1] + a12 * y[2]) * inv;
    tp[2] = (a02 * y[0] + a12 * y[1] + a22 * y[2]) * inv;
    for (k = 0; k < 3; ++k) tn[k] = e1[k] * tp[0] + e2[k] * tp[1] + e3[k] * tp[2];
    if (isfinite(tn[0]) && isfinite(tn[1]) && isfinite(tn[2])) {
        t[0] = tn[0];
        t[1] = tn[1];
        t[2] = tn[2];
    }
}

/* Solve the 6x6 SPD system A x = y by Cholesky (A is overwritten).  Returns 0 if not SPD. */
static int chol6(double A[36], const double y[6], double x[6])
{
    int i, j, k;
    double s;
    for (j = 0; j < 6; ++j) {
        s = A[6 * j + j];
        for (k = 0; k < j; ++k) s -= A[6 * j + k] * A[6 * j + k];
        if (!(s > 0.0)) return 0;
        A[6 * j + j] = sqrt(s);
        for (i = j + 1; i < 6; ++i) {
            s = A[6 * i + j];
            for (k = 0; k < j; ++k) s -= A[6 * i + k] * A[6 * j + k];
            A[6 * i + j] = s / A[6 * j + j];
        }
    }
    for (i = 0; i < 6; ++i) {
        s = y[i];
        for (k = 0; k < i; ++k) s -= A[6 * i + k] * x[k];
        x[i] = s / A[6 * i + i];
    }
    for (i = 5; i >= 0; --i) {
        s = x[i];
        for (k = i + 1; k < 6; ++k) s -= A[6 * k + i] * x[k];
        x[i] = s / A[6 * i + i];
    }
    return 1;
}

/* tangent-plane cost sum |(b x X)/(b . X)|^2; inf if a point is not in front along its bearing */
static double gn_cost(const op_pose_target *tg, const double *bn, const unsigned char *seen,
                      const double R[9], const double t[3])
{
    double c = 0.0, X[3], z, cx, cy, cz;
    int i;
    for (i = 0; i < tg->n; ++i) {
        const double *b = bn + 3 * i;
        if (!seen[i]) continue;
        xform(R, t, tg->P + 3 * i, X);
        z = b[0] * X[0] + b[1] * X[1] + b[2] * X[2];
        if (!(z > 0.0)) return INFINITY;
        cx = b[1] * X[2] - b[2] * X[1];
        cy = b[2] * X[0] - b[0] * X[2];
        cz = b[0] * X[1] - b[1] * X[0];
        c += (cx * cx + cy * cy + cz * cz) / (z * z);
    }
    return c;
}

static void gauss_newton(const op_pose_target *tg, const double *bn, const unsigned char *seen,
                         double R[9], double t[3])
{
    int it, i, r, c, k;
    double cost = gn_cost(tg, bn, seen, R, t);
    for (it = 0; it < OP_POSE_GN_MAX_ITER && isfinite(cost); ++it) {
        double JtJ[36] = {0}, Jtr[6] = {0}, dx[6], Rn[9], tn[3], E[9];
        double Y[3], X[3], z, res[3], D[9], J[18], th2, th, s, cc, w[3], newcost, step2;
        for (i = 0; i < tg->n; ++i) {
            const double *b = bn + 3 * i;
            if (!seen[i]) continue;
            xform(R, t, tg->P + 3 * i, X);
            for (r = 0; r < 3; ++r) Y[r] = X[r] - t[r];
            z = b[0] * X[0] + b[1] * X[1] + b[2] * X[2];
            res[0] = (b[1] * X[2] - b[2] * X[1]) / z;
            res[1] = (b[2] * X[0] - b[0] * X[2]) / z;
            res[2] = (b[0] * X[1] - b[1] * X[0]) / z;
            /* D = d res / d X = ([b]x - res b^T) / z */
            D[0] = -res[0] * b[0] / z;
            D[1] = (-b[2] - res[0] * b[1]) / z;
            D[2] = (b[1] - res[0] * b[2]) / z;
            D[3] = (b[2] - res[1] * b[0]) / z;
            D[4] = -res[1] * b[1] / z;
            D[5] = (-b[0] - res[1] * b[2]) / z;
            D[6] = (-b[1] - res[2] * b[0]) / z;
            D[7] = (b[0] - res[2] * b[1]) / z;
            D[8] = -res[2] * b[2] / z;
            /* dX = w x Y + dt = -[Y]x w + dt:  J = [ -D [Y]x , D ] */
            for (r = 0; r < 3; ++r) {
                const double d0 = D[3 * r], d1 = D[3 * r + 1], d2 = D[3 * r + 2];
                /* row r of D times [Y]x, [Y]x = [[0,-Y2,Y1],[Y2,0,-Y0],[-Y1,Y0,0]] */
                J[6 * r + 0] = -(d1 * Y[2] - d2 * Y[1]);
                J[6 * r + 1] = -(-d0 * Y[2] + d2 * Y[0]);
                J[6 * r + 2] = -(d0 * Y[1] - d1 * Y[0]);
                J[6 * r + 3] = d0;
                J[6 * r + 4] = d1;
                J[6 * r + 5] = d2;
            }
            for (r = 0; r < 6; ++r) {
                for (c = 0; c <= r; ++c)
                    JtJ[6 * r + c] += J[r] * J[c] + J[6 + r] * J[6 + c] + J[12 + r] * J[12 + c];
                Jtr[r] += J[r] * res[0] + J[6 + r] * res[1] + J[12 + r] * res[2];
            }
        }
        for (r = 0; r < 6; ++r) {
            for (c = r + 1; c < 6; ++c) JtJ[6 * r + c] = JtJ[6 * c + r];
            Jtr[r] = -Jtr[r];
        }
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
        newcost = gn_cost(tg, bn, seen, Rn, tn);
        if (!(newcost <= cost * (1.0 + POSE_GN_COST_SLACK))) break; /* diverging: keep the last pose */
        for (k = 0; k < 9; ++k) R[k] = Rn[k];
        for (k = 0; k < 3; ++k) t[k] = tn[k];
        step2 = th2 + (dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5]) /
                          (1.0 + t[0] * t[0] + t[1] * t[1] + t[2] * t[2]);
        cost = newcost;
        if (step2 < POSE_GN_STEP2_TOL) break;
    }
}

int op_estimate_pose(const op_pose_target *tg, const double *f, const unsigned char *visible, int flags,
                     double R[9], double t[3], int triple[3], int *n_candidates, double *residual_rad,
                     double *residuals_rad)
{
    double bn[3 * OP_POSE_MAX_POINTS];
    unsigned char seen[OP_POSE_MAX_POINTS];
    int order[OP_POSE_TRIPLE_TRIES];
    double oscore[OP_POSE_TRIPLE_TRIES];
    int n, i, k, m, nseen = 0, ntry = 0, used = -1, ijk[3];
    unsigned smask = 0;
    double R0[9], t0[3];

    *n_candidates = 0;
    if (!tg || tg->n < 4) {
        fail_out(0, R, t, triple, residual_rad, residuals_rad);
        return 0;
    }
    n = tg->n;
    /* 1. seen emitters, normalised bearings */
    for (i = 0; i < n; ++i) {
        const double *fi = f + 3 * i;
        double nn;
        seen[i] = 0;
        if (visible && !visible[i]) continue;
        if (isnan(fi[0]) || isnan(fi[1]) || isnan(fi[2])) continue;
        nn = sqrt(fi[0] * fi[0] + fi[1] * fi[1] + fi[2] * fi[2]);
        if (!(nn >= POSE_MIN_NORM) || !isfinite(nn)) {
            fail_out(n, R, t, triple, residual_rad, residuals_rad);
            return 0;
        }
        nn = 1.0 / nn;
        for (k = 0; k < 3; ++k) bn[3 * i + k] = fi[k] * nn;
        seen[i] = 1;
        smask |= 1u << i;
        ++nseen;
    }
    if (nseen < 4) {
        fail_out(n, R, t, triple, residual_rad, residuals_rad);
        return 0;
    }
    /* 2. best-conditioned seen triples: largest bearing-triangle area, stable order on ties */
    for (m = 0; m < tg->ntriples; ++m) {
        const op_pose_triple *T;
        double sc;
        int pos;
        if ((tg->tmask[m] & smask) != tg->tmask[m]) continue;
        T = &tg->tr[m];
        sc = tri_score(bn + 3 * T->i, bn + 3 * T->j, bn + 3 * T->k);
        pos = ntry;
        while (pos > 0 && oscore[pos - 1] < sc) --pos;
        if (pos >= OP_POSE_TRIPLE_TRIES) continue;
        for (k = (ntry < OP_POSE_TRIPLE_TRIES ? ntry : OP_POSE_TRIPLE_TRIES - 1); k > pos; --k) {
            order[k] = order[k - 1];
            oscore[k] = oscore[k - 1];
        }
        order[pos] = m;
        oscore[pos] = sc;
        if (ntry < OP_POSE_TRIPLE_TRIES) ++ntry;
    }
    /* 3-4. tailored P3P on the triples in that order; candidate that best explains the others */
    for (m = 0; m < ntry && used < 0; ++m) {
        const op_pose_triple *T = &tg->tr[order[m]];
        double f9[9], Rc[36], tc[12];
        int ns;
        for (k = 0; k < 3; ++k) {
            f9[k] = bn[3 * T->i + k];
            f9[3 + k] = bn[3 * T->j + k];
            f9[6 + k] = bn[3 * T->k + k];
        }
        ns = T->square ? op_p3p_kneip_square(f9, T->a, Rc, tc) : op_p3p_kneip_orthogonal(f9, &T->geo, Rc, tc);
        if (pick_candidate(T->Pc, n, bn, seen, T->i, T->j, T->k, Rc, tc, ns, T->R_bc, T->t_bc, R0, t0)) {
            used = 1;
            ijk[0] = T->i;
            ijk[1] = T->j;
            ijk[2] = T->k;
            *n_candidates = ns;
        }
    }
    if (ntry == 0) {
        /* no right-angle triple seen: general Kneip on the seen triple of largest bearing-triangle area */
        double f9[9], P9[9], Rc[36], tc[12], bestsc = -1.0;
        int a, b, c, ns, g[3] = {-1, -1, -1};
        for (a = 0; a < n; ++a) {
            if (!seen[a]) continue;
            for (b = a + 1; b < n; ++b) {
                if (!seen[b]) continue;
                for (c = b + 1; c < n; ++c) {
                    double sc = seen[c] ? tri_score(bn + 3 * a, bn + 3 * b, bn + 3 * c) : -1.0;
                    if (sc > bestsc) {
                        bestsc = sc;
                        g[0] = a;
                        g[1] = b;
                        g[2] = c;
                    }
                }
            }
        }
        for (a = 0; a < 3; ++a)
            for (k = 0; k < 3; ++k) {
                f9[3 * a + k] = bn[3 * g[a] + k];
                P9[3 * a + k] = tg->P[3 * g[a] + k];
            }
        ns = op_p3p_kneip(f9, P9, Rc, tc);
        if (pick_candidate(tg->P, n, bn, seen, g[0], g[1], g[2], Rc, tc, ns, 0, 0, R0, t0)) {
            used = 1;
            for (k = 0; k < 3; ++k) ijk[k] = g[k];
            *n_candidates = ns;
        }
    }
    if (used < 0) {
        fail_out(n, R, t, triple, residual_rad, residuals_rad);
        return 0;
    }
    orthonormalize(R0);
    /* 5. OLAE over every seen emitter, each placed along its bearing at the depth nearest the prediction
     *    (ch. V.A), then the translation refitted for OLAE's rotation; OP_POSE_OLAE_PASSES passes, each
     *    placing the points from the previous pass's pose.  OLAE is solved relative to the last rotation
     *    R0 (no CRP singularity): the placed points are turned by R0^T, R = R0 R'', t = R0 t''. */
    {
        double cb[3] = {0, 0, 0}, B[9], inv = 1.0 / nseen;
        double b00 = 0, b01 = 0, b02 = 0, b11 = 0, b12 = 0, b22 = 0;
        int pass;
        for (i = 0; i < n; ++i)
            if (seen[i]) {
                cb[0] += tg->P[3 * i];
                cb[1] += tg->P[3 * i + 1];
                cb[2] += tg->P[3 * i + 2];
            }
        cb[0] *= inv;
        cb[1] *= inv;
        cb[2] *= inv;
        for (i = 0; i < n; ++i) {
            double q0, q1, q2;
            if (!seen[i]) continue;
            q0 = tg->P[3 * i] - cb[0];
            q1 = tg->P[3 * i + 1] - cb[1];
            q2 = tg->P[3 * i + 2] - cb[2];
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
        for (pass = 0; pass < OP_POSE_OLAE_PASSES; ++pass) {
            /* placed points in the R0 frame: u_i = R0^T (r_i b_i), r_i = (R0 P_i + t0) . b_i */
            double u[3 * OP_POSE_MAX_POINTS], cu[3] = {0, 0, 0}, A[9], C[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
            double a00 = 0, a01 = 0, a02 = 0, a11 = 0, a12 = 0, a22 = 0, Rp[9], tp[3];
            for (i = 0; i < n; ++i) {
                const double *b = bn + 3 * i;
                double X[3], rr, v0, v1, v2;
                if (!seen[i]) continue;
                xform(R0, t0, tg->P + 3 * i, X);
                rr = X[0] * b[0] + X[1] * b[1] + X[2] * b[2];
                v0 = rr * b[0];
                v1 = rr * b[1];
                v2 = rr * b[2];
                u[3 * i] = R0[0] * v0 + R0[3] * v1 + R0[6] * v2;
                u[3 * i + 1] = R0[1] * v0 + R0[4] * v1 + R0[7] * v2;
                u[3 * i + 2] = R0[2] * v0 + R0[5] * v1 + R0[8] * v2;
                cu[0] += u[3 * i];
                cu[1] += u[3 * i + 1];
                cu[2] += u[3 * i + 2];
            }
            cu[0] *= inv;
            cu[1] *= inv;
            cu[2] *= inv;
            for (i = 0; i < n; ++i) {
                double w0, w1, w2, q0, q1, q2;
                if (!seen[i]) continue;
                w0 = u[3 * i] - cu[0];
                w1 = u[3 * i + 1] - cu[1];
                w2 = u[3 * i + 2] - cu[2];
                q0 = tg->P[3 * i] - cb[0];
                q1 = tg->P[3 * i + 1] - cb[1];
                q2 = tg->P[3 * i + 2] - cb[2];
                a00 += w0 * w0;
                a01 += w0 * w1;
                a02 += w0 * w2;
                a11 += w1 * w1;
                a12 += w1 * w2;
                a22 += w2 * w2;
                C[0] += w0 * q0;
                C[1] += w0 * q1;
                C[2] += w0 * q2;
                C[3] += w1 * q0;
                C[4] += w1 * q1;
                C[5] += w1 * q2;
                C[6] += w2 * q0;
                C[7] += w2 * q1;
                C[8] += w2 * q2;
            }
            A[0] = a00;
            A[1] = A[3] = a01;
            A[2] = A[6] = a02;
            A[4] = a11;
            A[5] = A[7] = a12;
            A[8] = a22;
            if (!op_olae_from_moments(A, B, C, cb, cu, 0, Rp, tp)) {
                fail_out(n, R, t, triple, residual_rad, residuals_rad);
                return 0;
            }
            for (i = 0; i < 3; ++i)
                for (k = 0; k < 3; ++k)
                    R[3 * i + k] = R0[3 * i] * Rp[k] + R0[3 * i + 1] * Rp[3 + k] + R0[3 * i + 2] * Rp[6 + k];
            for (i = 0; i < 3; ++i) t[i] = R0[3 * i] * tp[0] + R0[3 * i + 1] * tp[1] + R0[3 * i + 2] * tp[2];
            refit_translation(tg, bn, seen, R, t);
            for (k = 0; k < 9; ++k) R0[k] = R[k];
            for (k = 0; k < 3; ++k) t0[k] = t[k];
        }
    }
    /* 6. optional Gauss-Newton on the bearing error */
    if (flags & OP_POSE_GAUSS_NEWTON) gauss_newton(tg, bn, seen, R, t);
    /* 7. angular residuals */
    {
        double X[3], cx, cy, cz, z, ss = 0.0, e;
        for (i = 0; i < n; ++i) {
            const double *b = bn + 3 * i;
            if (!seen[i]) {
                residuals_rad[i] = NAN;
                continue;
            }
            xform(R, t, tg->P + 3 * i, X);
            z = b[0] * X[0] + b[1] * X[1] + b[2] * X[2];
            cx = b[1] * X[2] - b[2] * X[1];
            cy = b[2] * X[0] - b[0] * X[2];
            cz = b[0] * X[1] - b[1] * X[0];
            e = angle_of(sqrt(cx * cx + cy * cy + cz * cz), z);
            residuals_rad[i] = e;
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
