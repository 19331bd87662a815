/*
 * The pose stage (pose.h) for a batch of frames, OP_LANES frames at a time (lanes.h): the same steps,
 * the same arithmetic in the same order, so every frame's result is bit for bit op_estimate_pose's.
 *
 * Why: one frame is a chain of a few hundred dependent operations (square roots and divisions among
 * them) that leaves most of the core idle; four frames side by side fill it.
 *
 * What runs in lanes: steps 3-5b and 7 on the best right-angle triple (pose.h), for runs of frames with
 * the same number of seen emitters and flags 0 or OP_POSE_NO_NEWTON.  Steps 1-2 (seen emitters, triple
 * order) run per frame (op_pose_prepare).  A frame off the common path goes to
 * op_estimate_pose_prepared, which decides it exactly as it always does: no right-angle triple seen,
 * the first triple giving no candidate (the next ones are tried there), bearings that need
 * renormalising in P3P, a singular or non-finite system anywhere, OLAE's |g|^2 > 3, an atan2
 * residual, other flags, a run shorter than OP_LANES.
 * No allocation, no global state; plain C99, plus the clone attribute of lanes.h and the pragmas below.
 */
/* GCC vectorises few of the lane loops at -O2 (412 packed against 635 scalar arithmetic instructions in
 * the AVX2 clone; 1,684 against 546 at -O3), and none whose selects have floating-point arms while it
 * must assume they can trap (-ftrapping-math).  Nothing here reads the exception flags, and neither
 * option changes a value (no reassociation); "fp-contract=off" keeps products rounded even in GNU C
 * mode, where GCC would otherwise contract them into FMAs (ISO -std=c99 already does not). */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("O3", "no-trapping-math", "fp-contract=off")
#endif
/* as in p3p_lanes.c: Clang would contract a * b + c into an FMA in the AVX2 clone, where pose.c's
 * baseline code rounds the product */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif

#include "pose_lanes.h"

#include <float.h>
#include <math.h>

#include "olae.h"
#include "p3p_lanes.h"
#include "sym3.h"

#define L OP_LANES
#define LANE for (l = 0; l < L; ++l)
#define NP OP_POSE_MAX_POINTS

/* A group of frames in lanes.  Point rows a < ns are the seen emitters of each lane in its target order
 * (lanes may see different emitters, but the same number). */
typedef struct {
    int ns;                        /* seen emitters per lane */
    int no;                        /* of them not in the P3P triple */
    double P[NP][3][L];            /* body positions (op_pose_frame.Ps) */
    double b[NP][3][L];            /* bearings (op_pose_frame.bs) */
    double skip[NP][L];            /* 1: in the P3P triple (step 5 skips it on the first pass) */
    double Po[NP][3][L];           /* the others in the triple's canonical frame (op_pose_triple.Pc) */
    double bo[NP][3][L];           /* and their bearings */
    double Rbc[9][L], tbc[3][L];   /* the triple's canonical -> body transform */
} lanes_group;

/* the refit frame of pose.c (refit_frame) in lanes */
typedef struct {
    double E[9][L];
    double x[NP][L], y[NP][L], z[NP][L], s2[NP][L];
    double adj[6][L], inv[L], ai[6][L];
} lanes_refit;

/* Step 4 (pick_candidate): of the accepted slots, the one with the smallest sum over the other emitters
 * of the squared chord |b - X/|X||^2, a sum abandoned once it reaches the best so far (kept here as a
 * select, so that rounding-level negative chords decide as they do there); mapped to the body frame. */
static OP_LANES_INLINE void lanes_pick(const lanes_group *G, double Rc[4][9][L], double tc[4][3][L],
                              double valid[4][L], double R0[9][L], double t0[3][L])
{
    double best[L], Rs[9][L], ts[3][L];
    long long take[L]; /* lane-wide, like the doubles it selects: one vector compare */
    int l, s, a, k;
    LANE best[l] = INFINITY;
    for (k = 0; k < 9; ++k) LANE Rs[k][l] = 0.0;
    for (k = 0; k < 3; ++k) LANE ts[k][l] = 0.0;
    for (s = 0; s < 4; ++s) {
        double sc[L], any = 0.0;
        LANE any += valid[s][l];
        if (any == 0.0) continue; /* no lane has this slot (slots 2, 3: four real roots are rare) */
        LANE sc[l] = 0.0;
        for (a = 0; a < G->no; ++a) {
            LANE {
                const double p0 = G->Po[a][0][l], p1 = G->Po[a][1][l], p2 = G->Po[a][2][l];
                const double X0 = Rc[s][0][l] * p0 + Rc[s][1][l] * p1 + Rc[s][2][l] * p2 + tc[s][0][l];
                const double X1 = Rc[s][3][l] * p0 + Rc[s][4][l] * p1 + Rc[s][5][l] * p2 + tc[s][1][l];
                const double X2 = Rc[s][6][l] * p0 + Rc[s][7][l] * p1 + Rc[s][8][l] * p2 + tc[s][2][l];
                const double nx = sqrt(X0 * X0 + X1 * X1 + X2 * X2);
                const double d = (G->bo[a][0][l] * X0 + G->bo[a][1][l] * X1 + G->bo[a][2][l] * X2) / nx;
                const double c = ((nx > 0.0) & (nx <= DBL_MAX)) ? 2.0 - 2.0 * d : 4.0;
                sc[l] = sc[l] < best[l] ? sc[l] + c : sc[l];
            }
        }
        LANE {
            take[l] = (valid[s][l] != 0.0) & (sc[l] < best[l]);
            best[l] = take[l] ? sc[l] : best[l];
        }
        for (k = 0; k < 9; ++k) LANE Rs[k][l] = take[l] ? Rc[s][k][l] : Rs[k][l];
        for (k = 0; k < 3; ++k) LANE ts[k][l] = take[l] ? tc[s][k][l] : ts[k][l];
    }
    /* R = Rs R_bc^T, t = ts - R t_bc */
    LANE {
        int r;
        for (r = 0; r < 3; ++r) {
            const double s0 = Rs[3 * r][l], s1 = Rs[3 * r + 1][l], s2 = Rs[3 * r + 2][l];
            const double x0 = s0 * G->Rbc[0][l] + s1 * G->Rbc[1][l] + s2 * G->Rbc[2][l];
            const double x1 = s0 * G->Rbc[3][l] + s1 * G->Rbc[4][l] + s2 * G->Rbc[5][l];
            const double x2 = s0 * G->Rbc[6][l] + s1 * G->Rbc[7][l] + s2 * G->Rbc[8][l];
            R0[3 * r][l] = x0;
            R0[3 * r + 1][l] = x1;
            R0[3 * r + 2][l] = x2;
            t0[r][l] = ts[r][l] - (x0 * G->tbc[0][l] + x1 * G->tbc[1][l] + x2 * G->tbc[2][l]);
        }
    }
}

/* orthonormalize() of pose.c */
static OP_LANES_INLINE void lanes_orthonormalize(double R[9][L])
{
    int l;
    LANE {
        double n0, d, n1;
        n0 = 1.0 / sqrt(R[0][l] * R[0][l] + R[1][l] * R[1][l] + R[2][l] * R[2][l]);
        R[0][l] *= n0;
        R[1][l] *= n0;
        R[2][l] *= n0;
        d = R[3][l] * R[0][l] + R[4][l] * R[1][l] + R[5][l] * R[2][l];
        R[3][l] -= d * R[0][l];
        R[4][l] -= d * R[1][l];
        R[5][l] -= d * R[2][l];
        n1 = 1.0 / sqrt(R[3][l] * R[3][l] + R[4][l] * R[4][l] + R[5][l] * R[5][l]);
        R[3][l] *= n1;
        R[4][l] *= n1;
        R[5][l] *= n1;
        R[6][l] = R[1][l] * R[5][l] - R[2][l] * R[4][l];
        R[7][l] = R[2][l] * R[3][l] - R[0][l] * R[5][l];
        R[8][l] = R[0][l] * R[4][l] - R[1][l] * R[3][l];
    }
}

/* C = A B per lane (mat3_mul of pose.c) */
static OP_LANES_INLINE void lanes_mat3_mul(double A[9][L], double B[9][L], double C[9][L])
{
    int l, r;
    for (r = 0; r < 3; ++r)
        LANE {
            const double a0 = A[3 * r][l], a1 = A[3 * r + 1][l], a2 = A[3 * r + 2][l];
            C[3 * r][l] = a0 * B[0][l] + a1 * B[3][l] + a2 * B[6][l];
            C[3 * r + 1][l] = a0 * B[1][l] + a1 * B[4][l] + a2 * B[7][l];
            C[3 * r + 2][l] = a0 * B[2][l] + a1 * B[5][l] + a2 * B[8][l];
        }
}

/* spans_plane() of olae.c on a symmetric S (rows 0 1 2 / 3 4 5 / 6 7 8) */
static OP_LANES_INLINE int spans_plane_1(double S0, double S1, double S2, double S3, double S4, double S5, double S6,
                                double S7, double S8)
{
    const double tr = S0 + S4 + S8;
    const double i2 = S0 * S4 - S1 * S3 + S0 * S8 - S2 * S6 + S4 * S8 - S5 * S7;
    return (tr > 0.0) & (i2 > OP_OLAE_COLLINEAR_TOL * tr * tr) & (tr - tr == 0.0) & (i2 - i2 == 0.0);
}

/* refit_setup() of pose.c; fails (fb set) where the normal matrix is singular */
static OP_LANES_INLINE void lanes_refit_setup(const lanes_group *G, lanes_refit *F, int fb[L])
{
    double m[3][L], e3[3][L], e1[3][L], A[6][L], nm[L], det[L], tr[L];
    int l, a, k;
    for (k = 0; k < 3; ++k) LANE m[k][l] = 0.0;
    for (k = 0; k < 6; ++k) LANE A[k][l] = 0.0;
    for (a = 0; a < G->ns; ++a)
        LANE {
            m[0][l] += G->b[a][0][l];
            m[1][l] += G->b[a][1][l];
            m[2][l] += G->b[a][2][l];
        }
    LANE {
        double v = sqrt(m[0][l] * m[0][l] + m[1][l] * m[1][l] + m[2][l] * m[2][l]);
        fb[l] |= !(v > 0.0);
        nm[l] = 1.0 / v;
    }
    for (k = 0; k < 3; ++k) LANE e3[k][l] = m[k][l] * nm[l];
    LANE {
        /* e1: the axis least aligned with e3, orthogonalised; e2 = e3 x e1 */
        const double a0 = fabs(e3[0][l]), a1 = fabs(e3[1][l]), a2 = fabs(e3[2][l]);
        const int k0 = (a0 <= a1) & (a0 <= a2), k1 = !k0 & (a1 <= a2), k2 = !k0 & !k1;
        const double ek = k0 ? e3[0][l] : (k1 ? e3[1][l] : e3[2][l]);
        double n1;
        e1[0][l] = (double)k0 - ek * e3[0][l];
        e1[1][l] = (double)k1 - ek * e3[1][l];
        e1[2][l] = (double)k2 - ek * e3[2][l];
        n1 = 1.0 / sqrt(e1[0][l] * e1[0][l] + e1[1][l] * e1[1][l] + e1[2][l] * e1[2][l]);
        F->E[0][l] = e1[0][l] * n1;
        F->E[1][l] = e1[1][l] * n1;
        F->E[2][l] = e1[2][l] * n1;
        F->E[6][l] = e3[0][l];
        F->E[7][l] = e3[1][l];
        F->E[8][l] = e3[2][l];
        F->E[3][l] = e3[1][l] * F->E[2][l] - e3[2][l] * F->E[1][l];
        F->E[4][l] = e3[2][l] * F->E[0][l] - e3[0][l] * F->E[2][l];
        F->E[5][l] = e3[0][l] * F->E[1][l] - e3[1][l] * F->E[0][l];
    }
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double b0 = G->b[a][0][l], b1 = G->b[a][1][l], b2 = G->b[a][2][l];
            const double x = F->E[0][l] * b0 + F->E[1][l] * b1 + F->E[2][l] * b2;
            const double y = F->E[3][l] * b0 + F->E[4][l] * b1 + F->E[5][l] * b2;
            const double z = F->E[6][l] * b0 + F->E[7][l] * b1 + F->E[8][l] * b2;
            const double s2 = x * x + y * y;
            F->x[a][l] = x;
            F->y[a][l] = y;
            F->z[a][l] = z;
            F->s2[a][l] = s2;
            A[0][l] += 1.0 - x * x;
            A[1][l] -= x * y;
            A[2][l] -= x * z;
            A[3][l] += 1.0 - y * y;
            A[4][l] -= y * z;
            A[5][l] += s2;
        }
    LANE {
        F->adj[0][l] = A[3][l] * A[5][l] - A[4][l] * A[4][l];
        F->adj[1][l] = A[2][l] * A[4][l] - A[1][l] * A[5][l];
        F->adj[2][l] = A[1][l] * A[4][l] - A[2][l] * A[3][l];
        F->adj[3][l] = A[0][l] * A[5][l] - A[2][l] * A[2][l];
        F->adj[4][l] = A[1][l] * A[2][l] - A[0][l] * A[4][l];
        F->adj[5][l] = A[0][l] * A[3][l] - A[1][l] * A[1][l];
        det[l] = A[0][l] * F->adj[0][l] + A[1][l] * F->adj[1][l] + A[2][l] * F->adj[2][l];
        tr[l] = A[0][l] + A[3][l] + A[5][l];
        fb[l] |= !(det[l] > OP_POSE_REFIT_SINGULAR_TOL * tr[l] * tr[l] * tr[l]);
        F->inv[l] = 1.0 / det[l];
    }
    for (k = 0; k < 6; ++k) LANE F->ai[k][l] = F->adj[k][l] * F->inv[l];
}

/* refit_apply() of pose.c: t for rotation R; fb where the result is not finite */
static OP_LANES_INLINE void lanes_refit_apply(const lanes_group *G, lanes_refit *F, double R[9][L],
                                     double t[3][L], int fb[L])
{
    double RE[9][L], y0[L], y1[L], y2[L];
    int l, a;
    lanes_mat3_mul(F->E, R, RE);
    LANE y0[l] = y1[l] = y2[l] = 0.0;
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double P0 = G->P[a][0][l], P1 = G->P[a][1][l], P2 = G->P[a][2][l];
            const double x = F->x[a][l], yy = F->y[a][l], z = F->z[a][l];
            const double Y1 = RE[0][l] * P0 + RE[1][l] * P1 + RE[2][l] * P2;
            const double Y2 = RE[3][l] * P0 + RE[4][l] * P1 + RE[5][l] * P2;
            const double Y3 = RE[6][l] * P0 + RE[7][l] * P1 + RE[8][l] * P2;
            const double xy = x * Y1 + yy * Y2, bY = xy + z * Y3;
            y0[l] -= Y1 - x * bY;
            y1[l] -= Y2 - yy * bY;
            y2[l] -= Y3 * F->s2[a][l] - z * xy;
        }
    LANE {
        const double tp0 = (F->adj[0][l] * y0[l] + F->adj[1][l] * y1[l] + F->adj[2][l] * y2[l]) * F->inv[l];
        const double tp1 = (F->adj[1][l] * y0[l] + F->adj[3][l] * y1[l] + F->adj[4][l] * y2[l]) * F->inv[l];
        const double tp2 = (F->adj[2][l] * y0[l] + F->adj[4][l] * y1[l] + F->adj[5][l] * y2[l]) * F->inv[l];
        int r;
        for (r = 0; r < 3; ++r) {
            const double tn = F->E[r][l] * tp0 + F->E[3 + r][l] * tp1 + F->E[6 + r][l] * tp2;
            fb[l] |= !(tn - tn == 0.0);
            t[r][l] = tn;
        }
    }
}

/* Step 5, first pass (the OLAE hand-off of pose.c, there commented in full): moments of the points placed
 * along their bearings at the P3P prediction, the triple's own points skipped; OLAE relative to R0 in the
 * body frame (crp_solve of olae.c); Rn = R0 R''.  fb where OLAE fails or would switch frames (|g|^2 > 3).
 * Also returns the centred body points q and centroid cb that step 5b needs. */
static OP_LANES_INLINE void lanes_olae_pass(const lanes_group *G, double R0[9][L], double t0[3][L],
                                   double q[NP][3][L], double cb[3][L], double Rn[9][L], int fb[L])
{
    double B[6][L], tau[3][L], D[9][L], se[3][L], ee[6][L], Rp[9][L];
    const double inv = 1.0 / G->ns;
    int l, a, k;
    for (k = 0; k < 3; ++k) LANE cb[k][l] = 0.0;
    for (k = 0; k < 6; ++k) LANE B[k][l] = 0.0;
    for (k = 0; k < 9; ++k) LANE D[k][l] = 0.0;
    for (k = 0; k < 3; ++k) LANE se[k][l] = 0.0;
    for (k = 0; k < 6; ++k) LANE ee[k][l] = 0.0;
    for (a = 0; a < G->ns; ++a)
        for (k = 0; k < 3; ++k) LANE cb[k][l] += G->P[a][k][l];
    for (k = 0; k < 3; ++k) LANE cb[k][l] *= inv;
    /* B = sum q q^T (00 01 02 11 12 22) */
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double q0 = G->P[a][0][l] - cb[0][l], q1 = G->P[a][1][l] - cb[1][l], q2 = G->P[a][2][l] - cb[2][l];
            q[a][0][l] = q0;
            q[a][1][l] = q1;
            q[a][2][l] = q2;
            B[0][l] += q0 * q0;
            B[1][l] += q0 * q1;
            B[2][l] += q0 * q2;
            B[3][l] += q1 * q1;
            B[4][l] += q1 * q2;
            B[5][l] += q2 * q2;
        }
    LANE fb[l] |= !spans_plane_1(B[0][l], B[1][l], B[2][l], B[1][l], B[3][l], B[4][l], B[2][l], B[4][l], B[5][l]);
    for (k = 0; k < 3; ++k) LANE tau[k][l] = R0[k][l] * t0[0][l] + R0[3 + k][l] * t0[1][l] + R0[6 + k][l] * t0[2][l];
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double b0 = G->b[a][0][l], b1 = G->b[a][1][l], b2 = G->b[a][2][l];
            const double c0 = R0[0][l] * b0 + R0[3][l] * b1 + R0[6][l] * b2;
            const double c1 = R0[1][l] * b0 + R0[4][l] * b1 + R0[7][l] * b2;
            const double c2 = R0[2][l] * b0 + R0[5][l] * b1 + R0[8][l] * b2;
            const double X0 = G->P[a][0][l] + tau[0][l], X1 = G->P[a][1][l] + tau[1][l], X2 = G->P[a][2][l] + tau[2][l];
            const double dd = c0 * X0 + c1 * X1 + c2 * X2;
            const double e0 = X0 - dd * c0, e1 = X1 - dd * c1, e2 = X2 - dd * c2;
            const double qa0 = q[a][0][l], qa1 = q[a][1][l], qa2 = q[a][2][l];
            /* the triple's points weighted 0: adding the exact zeros leaves every sum as skipping them does */
            const double w = 1.0 - G->skip[a][l], u0 = w * e0, u1 = w * e1, u2 = w * e2;
            D[0][l] += u0 * qa0;
            D[1][l] += u0 * qa1;
            D[2][l] += u0 * qa2;
            D[3][l] += u1 * qa0;
            D[4][l] += u1 * qa1;
            D[5][l] += u1 * qa2;
            D[6][l] += u2 * qa0;
            D[7][l] += u2 * qa1;
            D[8][l] += u2 * qa2;
            se[0][l] += u0;
            se[1][l] += u1;
            se[2][l] += u2;
            ee[0][l] += u0 * u0;
            ee[1][l] += u0 * u1;
            ee[2][l] += u0 * u2;
            ee[3][l] += u1 * u1;
            ee[4][l] += u1 * u2;
            ee[5][l] += u2 * u2;
        }
    LANE {
        /* C = B - D, A = B - D - D^T + ee - se se^T / n (pose.c), then olae.c's body-frame solve:
         * S = A + B + C + C^T, rhs = 2 (C5 - C7, C6 - C2, C1 - C3) */
        const double C0 = B[0][l] - D[0][l], C1 = B[1][l] - D[1][l], C2 = B[2][l] - D[2][l];
        const double C3 = B[1][l] - D[3][l], C4 = B[3][l] - D[4][l], C5 = B[4][l] - D[5][l];
        const double C6 = B[2][l] - D[6][l], C7 = B[4][l] - D[7][l], C8 = B[5][l] - D[8][l];
        const double A0 = B[0][l] - 2.0 * D[0][l] + (ee[0][l] - se[0][l] * se[0][l] * inv);
        const double A4 = B[3][l] - 2.0 * D[4][l] + (ee[3][l] - se[1][l] * se[1][l] * inv);
        const double A8 = B[5][l] - 2.0 * D[8][l] + (ee[5][l] - se[2][l] * se[2][l] * inv);
        const double A1 = B[1][l] - (D[1][l] + D[3][l]) + (ee[1][l] - se[0][l] * se[1][l] * inv);
        const double A2 = B[2][l] - (D[2][l] + D[6][l]) + (ee[2][l] - se[0][l] * se[2][l] * inv);
        const double A5 = B[4][l] - (D[5][l] + D[7][l]) + (ee[4][l] - se[1][l] * se[2][l] * inv);
        const double S0 = A0 + B[0][l] + 2.0 * C0, S4 = A4 + B[3][l] + 2.0 * C4, S8 = A8 + B[5][l] + 2.0 * C8;
        const double S1 = A1 + B[1][l] + C1 + C3, S2 = A2 + B[2][l] + C2 + C6, S5 = A5 + B[4][l] + C5 + C7;
        const double r0 = 2.0 * (C5 - C7), r1 = 2.0 * (C6 - C2), r2 = 2.0 * (C1 - C3);
        /* crp_solve: H^T H = tr(S) I - S, solved by its adjugate, then the Cayley rotation */
        const double trS = S0 + S4 + S8;
        double g[3], tr;
        const double det = sym3_adjugate_solve(trS - S0, -S1, -S2, trS - S4, -S5, trS - S8, r0, r1, r2, &tr, g);
        const double gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
        fb[l] |= !spans_plane_1(A0, A1, A2, A1, A4, A5, A2, A5, A8);
        /* singular, non-finite (gg <= 3 fails for NaN) or beyond the body frame's range: olae.c would
         * try the turned frames */
        fb[l] |= !(det > OP_OLAE_SINGULAR_TOL * tr * tr * tr) | !(det - det == 0.0) | !(gg <= OP_OLAE_GG_SWITCH);
        double Rl[9];
        int k2;
        cayley_crp(g[0], g[1], g[2], gg, Rl);
        for (k2 = 0; k2 < 9; ++k2) Rp[k2][l] = Rl[k2];
    }
    lanes_mat3_mul(R0, Rp, Rn);
}

/* Step 5b, newton_step() of pose.c (commented in full there): one Gauss-Newton step on the object-space
 * error from (R, t), in the refit frame.  fb where its rotation system is singular or the result is not
 * finite (pose.c then falls back to the translation refit). */
static OP_LANES_INLINE void lanes_newton_step(const lanes_group *G, lanes_refit *F, double q[NP][3][L],
                                     double cb[3][L], double R[9][L], double t[3][L], int fb[L])
{
    double RE[9][L], Tc[3][L], T[3][L], Y[NP][3][L], Cc[NP][3][L];
    double gw[3][L], gT[3][L], scc[6][L], K[9][L], yy[6][L];
    int l, a, k, r;
    lanes_mat3_mul(F->E, R, RE);
    for (r = 0; r < 3; ++r)
        LANE Tc[r][l] = R[3 * r][l] * cb[0][l] + R[3 * r + 1][l] * cb[1][l] + R[3 * r + 2][l] * cb[2][l] + t[r][l];
    for (r = 0; r < 3; ++r)
        LANE T[r][l] = F->E[3 * r][l] * Tc[0][l] + F->E[3 * r + 1][l] * Tc[1][l] + F->E[3 * r + 2][l] * Tc[2][l];
    for (k = 0; k < 3; ++k) LANE gw[k][l] = gT[k][l] = 0.0;
    for (k = 0; k < 6; ++k) LANE scc[k][l] = yy[k][l] = 0.0;
    for (k = 0; k < 9; ++k) LANE K[k][l] = 0.0;
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double q0 = q[a][0][l], q1 = q[a][1][l], q2 = q[a][2][l];
            const double x = F->x[a][l], y = F->y[a][l], z = F->z[a][l];
            const double Y0 = RE[0][l] * q0 + RE[1][l] * q1 + RE[2][l] * q2;
            const double Y1 = RE[3][l] * q0 + RE[4][l] * q1 + RE[5][l] * q2;
            const double Y2 = RE[6][l] * q0 + RE[7][l] * q1 + RE[8][l] * q2;
            const double X0 = Y0 + T[0][l], X1 = Y1 + T[1][l], X2 = Y2 + T[2][l];
            const double xy = x * X0 + y * X1, dd = xy + z * X2;
            const double e0 = X0 - x * dd, e1 = X1 - y * dd, e2 = X2 * F->s2[a][l] - z * xy;
            Y[a][0][l] = Y0;
            Y[a][1][l] = Y1;
            Y[a][2][l] = Y2;
            gT[0][l] += e0;
            gT[1][l] += e1;
            gT[2][l] += e2;
            gw[0][l] += Y1 * e2 - Y2 * e1;
            gw[1][l] += Y2 * e0 - Y0 * e2;
            gw[2][l] += Y0 * e1 - Y1 * e0;
        }
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double x = F->x[a][l], y = F->y[a][l], z = F->z[a][l];
            const double Y0 = Y[a][0][l], Y1 = Y[a][1][l], Y2 = Y[a][2][l];
            const double c0 = y * Y2 - z * Y1, c1 = z * Y0 - x * Y2, c2 = x * Y1 - y * Y0;
            Cc[a][0][l] = c0;
            Cc[a][1][l] = c1;
            Cc[a][2][l] = c2;
            scc[0][l] += c0 * c0;
            scc[1][l] += c0 * c1;
            scc[2][l] += c0 * c2;
            scc[3][l] += c1 * c1;
            scc[4][l] += c1 * c2;
            scc[5][l] += c2 * c2;
        }
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double x = F->x[a][l], y = F->y[a][l], z = F->z[a][l];
            const double c0 = Cc[a][0][l], c1 = Cc[a][1][l], c2 = Cc[a][2][l];
            K[0][l] += c0 * x;
            K[1][l] += c0 * y;
            K[2][l] += c0 * z;
            K[3][l] += c1 * x;
            K[4][l] += c1 * y;
            K[5][l] += c1 * z;
            K[6][l] += c2 * x;
            K[7][l] += c2 * y;
            K[8][l] += c2 * z;
        }
    for (a = 0; a < G->ns; ++a)
        LANE {
            const double Y0 = Y[a][0][l], Y1 = Y[a][1][l], Y2 = Y[a][2][l];
            yy[0][l] += Y0 * Y0;
            yy[1][l] += Y0 * Y1;
            yy[2][l] += Y0 * Y2;
            yy[3][l] += Y1 * Y1;
            yy[4][l] += Y1 * Y2;
            yy[5][l] += Y2 * Y2;
        }
    LANE {
        const double a0 = F->ai[0][l], a1 = F->ai[1][l], a2 = F->ai[2][l], a3 = F->ai[3][l], a4 = F->ai[4][l],
                     a5 = F->ai[5][l];
        const double k00 = K[0][l], k01 = K[1][l], k02 = K[2][l], k10 = K[3][l], k11 = K[4][l], k12 = K[5][l],
                     k20 = K[6][l], k21 = K[7][l], k22 = K[8][l];
        /* Z = A^-1 K^T */
        const double Z0 = a0 * k00 + a1 * k01 + a2 * k02, Z3 = a1 * k00 + a3 * k01 + a4 * k02,
                     Z6 = a2 * k00 + a4 * k01 + a5 * k02;
        const double Z1 = a0 * k10 + a1 * k11 + a2 * k12, Z4 = a1 * k10 + a3 * k11 + a4 * k12,
                     Z7 = a2 * k10 + a4 * k11 + a5 * k12;
        const double Z2 = a0 * k20 + a1 * k21 + a2 * k22, Z5 = a1 * k20 + a3 * k21 + a4 * k22,
                     Z8 = a2 * k20 + a4 * k21 + a5 * k22;
        const double zg0 = a0 * gT[0][l] + a1 * gT[1][l] + a2 * gT[2][l];
        const double zg1 = a1 * gT[0][l] + a3 * gT[1][l] + a4 * gT[2][l];
        const double zg2 = a2 * gT[0][l] + a4 * gT[1][l] + a5 * gT[2][l];
        const double ty = yy[0][l] + yy[3][l] + yy[5][l];
        const double S00 = ty - yy[0][l] - scc[0][l] - (k00 * Z0 + k01 * Z3 + k02 * Z6);
        const double S01 = -yy[1][l] - scc[1][l] - (k00 * Z1 + k01 * Z4 + k02 * Z7);
        const double S02 = -yy[2][l] - scc[2][l] - (k00 * Z2 + k01 * Z5 + k02 * Z8);
        const double S11 = ty - yy[3][l] - scc[3][l] - (k10 * Z1 + k11 * Z4 + k12 * Z7);
        const double S12 = -yy[4][l] - scc[4][l] - (k10 * Z2 + k11 * Z5 + k12 * Z8);
        const double S22 = ty - yy[5][l] - scc[5][l] - (k20 * Z2 + k21 * Z5 + k22 * Z8);
        const double rw0 = -gw[0][l] + (k00 * zg0 + k01 * zg1 + k02 * zg2);
        const double rw1 = -gw[1][l] + (k10 * zg0 + k11 * zg1 + k12 * zg2);
        const double rw2 = -gw[2][l] + (k20 * zg0 + k21 * zg1 + k22 * zg2);
        double w[3], tr;
        const double det = sym3_adjugate_solve(S00, S01, S02, S11, S12, S22, rw0, rw1, rw2, &tr, w);
        const double w0 = w[0], w1 = w[1], w2 = w[2];
        const double d0 = -(zg0 + Z0 * w0 + Z1 * w1 + Z2 * w2);
        const double d1 = -(zg1 + Z3 * w0 + Z4 * w1 + Z5 * w2);
        const double d2 = -(zg2 + Z6 * w0 + Z7 * w1 + Z8 * w2);
        double wc[3], dc[3], g2, Q[9], Rn[9];
        fb[l] |= !(det > OP_POSE_NEWTON_SINGULAR_TOL * tr * tr * tr);
        for (r = 0; r < 3; ++r) {
            wc[r] = F->E[r][l] * w0 + F->E[3 + r][l] * w1 + F->E[6 + r][l] * w2;
            dc[r] = F->E[r][l] * d0 + F->E[3 + r][l] * d1 + F->E[6 + r][l] * d2;
        }
        g2 = cayley_step(0.5 * wc[0], 0.5 * wc[1], 0.5 * wc[2], Q);
        for (r = 0; r < 3; ++r) {
            const double q0 = Q[3 * r], q1 = Q[3 * r + 1], q2 = Q[3 * r + 2];
            Rn[3 * r] = q0 * R[0][l] + q1 * R[3][l] + q2 * R[6][l];
            Rn[3 * r + 1] = q0 * R[1][l] + q1 * R[4][l] + q2 * R[7][l];
            Rn[3 * r + 2] = q0 * R[2][l] + q1 * R[5][l] + q2 * R[8][l];
        }
        fb[l] |= !(g2 - g2 == 0.0);
        for (r = 0; r < 3; ++r) {
            const double tn = Tc[r][l] + dc[r] - (Rn[3 * r] * cb[0][l] + Rn[3 * r + 1] * cb[1][l] + Rn[3 * r + 2] * cb[2][l]);
            fb[l] |= !(tn - tn == 0.0);
            t[r][l] = tn;
        }
        for (k = 0; k < 9; ++k) R[k][l] = Rn[k];
    }
}

/* atan2(s, z) for s >= 0 as angle_of() of pose.c: its short odd series where s < 0.1 z; elsewhere NaN,
 * which the caller replaces by atan2 */
static OP_LANES_INLINE double lanes_angle_series(double s, double z)
{
    const double x = s / z, x2 = x * x;
    const double shrt = x * (1.0 + x2 * (-1.0 / 3 + x2 * (1.0 / 5 - x2 / 7)));
    const double lng = x * (1.0 + x2 * (-1.0 / 3 + x2 * (1.0 / 5 + x2 * (-1.0 / 7 + x2 * (1.0 / 9 + x2 * (-1.0 / 11 + x2 * (1.0 / 13 - x2 / 15)))))));
    return ((z > 0.0) & (s < 0.1 * z)) ? (x2 < 1e-6 ? shrt : lng) : NAN;
}

/* Steps 3-7 for the OP_LANES prepared frames PF (same nseen, >= 1 right-angle triple each).  A lane
 * that leaves the common path gets fb[l] = 1 and nothing written; the others get every output. */
static OP_LANES_CLONES void lanes_solve(const op_pose_target *tg, const op_pose_frame *const PF[L], int flags,
                        double *const R[L], double *const t[L], int *const triple[L], int n_candidates[L],
                        double residual_rad[L], double *const residuals_rad[L], int fb[L])
{
    lanes_group G;
    lanes_refit F;
    const op_pose_triple *T[L];
    const op_orthogonal_geometry *geo[L];
    double f9[9][L], Rc[4][9][L], tc[4][3][L], valid[4][L], R0[9][L], t0[3][L], Rn[9][L];
    double q[NP][3][L], cb[3][L], e[NP][L], rs[NP][L], rz[NP][L], ss[L];
    int sq[L], ncand[L], scal[L];
    int l, a, k;
    G.ns = PF[0]->nseen;
    G.no = G.ns - 3;
    /* gather: each lane's best triple, its bearings, the other emitters, the seen points */
    LANE {
        const op_pose_frame *P = PF[l];
        const op_pose_triple *Tl = &tg->tr[P->order[0]];
        int no = 0;
        T[l] = Tl;
        geo[l] = &Tl->geo;
        sq[l] = Tl->square;
        fb[l] = 0;
        for (k = 0; k < 3; ++k) {
            f9[k][l] = P->bn[3 * Tl->i + k];
            f9[3 + k][l] = P->bn[3 * Tl->j + k];
            f9[6 + k][l] = P->bn[3 * Tl->k + k];
            G.Rbc[k][l] = Tl->R_bc[k];
            G.Rbc[3 + k][l] = Tl->R_bc[3 + k];
            G.Rbc[6 + k][l] = Tl->R_bc[6 + k];
            G.tbc[k][l] = Tl->t_bc[k];
        }
        for (a = 0; a < G.ns; ++a) {
            const int i = P->idx[a];
            const int in = (int)((Tl->mask >> i) & 1u);
            for (k = 0; k < 3; ++k) {
                G.P[a][k][l] = P->Ps[3 * a + k];
                G.b[a][k][l] = P->bs[3 * a + k];
            }
            G.skip[a][l] = in ? 1.0 : 0.0;
            if (!in) {
                for (k = 0; k < 3; ++k) {
                    G.Po[no][k][l] = Tl->Pc[3 * i + k];
                    G.bo[no][k][l] = P->bn[3 * i + k];
                }
                ++no;
            }
        }
    }
    /* 3. tailored P3P; a lane without a candidate tries its next triple in op_estimate_pose */
    op_p3p_canonical_lanes((const double(*)[L])f9, geo, sq, Rc, tc, valid, ncand, scal);
    LANE fb[l] |= scal[l] || ncand[l] == 0;
    /* 4. the candidate that best explains the other emitters, in the body frame */
    lanes_pick(&G, Rc, tc, valid, R0, t0);
    lanes_orthonormalize(R0);
    /* 5, 5b */
    lanes_refit_setup(&G, &F, fb);
    lanes_olae_pass(&G, R0, t0, q, cb, Rn, fb);
    if (flags & OP_POSE_NO_NEWTON) {
        lanes_refit_apply(&G, &F, Rn, t0, fb);
    } else {
        lanes_newton_step(&G, &F, q, cb, Rn, t0, fb);
    }
    /* 7. angular residuals; atan2, out of the vector loop, where the series does not apply */
    for (a = 0; a < G.ns; ++a)
        LANE {
            const double P0 = G.P[a][0][l], P1 = G.P[a][1][l], P2 = G.P[a][2][l];
            const double b0 = G.b[a][0][l], b1 = G.b[a][1][l], b2 = G.b[a][2][l];
            const double X0 = Rn[0][l] * P0 + Rn[1][l] * P1 + Rn[2][l] * P2 + t0[0][l];
            const double X1 = Rn[3][l] * P0 + Rn[4][l] * P1 + Rn[5][l] * P2 + t0[1][l];
            const double X2 = Rn[6][l] * P0 + Rn[7][l] * P1 + Rn[8][l] * P2 + t0[2][l];
            const double z = b0 * X0 + b1 * X1 + b2 * X2;
            const double cx = b1 * X2 - b2 * X1, cy = b2 * X0 - b0 * X2, cz = b0 * X1 - b1 * X0;
            const double s = sqrt(cx * cx + cy * cy + cz * cz);
            rs[a][l] = s;
            rz[a][l] = z;
            e[a][l] = lanes_angle_series(s, z);
        }
    for (a = 0; a < G.ns; ++a)
        LANE if (e[a][l] != e[a][l]) e[a][l] = atan2(rs[a][l], rz[a][l]);
    LANE ss[l] = 0.0;
    for (a = 0; a < G.ns; ++a) LANE ss[l] += e[a][l] * e[a][l];
    LANE {
        const double rr = sqrt(ss[l] / G.ns);
        fb[l] |= !(rr - rr == 0.0);
        residual_rad[l] = rr;
    }
    /* outputs of the lanes that stayed on the common path */
    LANE {
        if (fb[l]) continue;
        for (k = 0; k < 9; ++k) R[l][k] = Rn[k][l];
        for (k = 0; k < 3; ++k) t[l][k] = t0[k][l];
        triple[l][0] = T[l]->i;
        triple[l][1] = T[l]->j;
        triple[l][2] = T[l]->k;
        n_candidates[l] = ncand[l];
        for (k = 0; k < tg->n; ++k) residuals_rad[l][k] = NAN;
        for (a = 0; a < G.ns; ++a) residuals_rad[l][PF[l]->idx[a]] = e[a][l];
    }
}

/* one prepared frame the one-frame way */
static void one_frame(const op_pose_target *tg, const op_pose_frame *pf, long m, int flags, double *R, double *t,
                      int *triple, int *n_candidates, double *residual_rad, double *residuals_rad, unsigned char *ok)
{
    ok[m] = (unsigned char)op_estimate_pose_prepared(tg, pf, flags, R + 9 * m, t + 3 * m, triple + 3 * m,
                                                     n_candidates + m, residual_rad + m, residuals_rad + tg->n * m);
}

/* A full group of OP_LANES frames (indices fm, prepared in PF) through the lanes; the lanes that left the
 * common path are redone one frame at a time. */
static void flush_group(const op_pose_target *tg, const long fm[L], const op_pose_frame *const PF[L], int flags,
                        double *R, double *t, int *triple, int *n_candidates, double *residual_rad,
                        double *residuals_rad, unsigned char *ok)
{
    double *Rl[L], *tl[L], *resv[L], res[L];
    int *tri[L], nc[L], fb[L], l;
    const int n = tg->n;
    LANE {
        Rl[l] = R + 9 * fm[l];
        tl[l] = t + 3 * fm[l];
        tri[l] = triple + 3 * fm[l];
        resv[l] = residuals_rad + n * fm[l];
    }
    lanes_solve(tg, PF, flags, Rl, tl, tri, nc, res, resv, fb);
    LANE {
        if (fb[l]) {
            one_frame(tg, PF[l], fm[l], flags, R, t, triple, n_candidates, residual_rad, residuals_rad, ok);
        } else {
            n_candidates[fm[l]] = nc[l];
            residual_rad[fm[l]] = res[l];
            ok[fm[l]] = 1;
        }
    }
}

/* Frames waiting for a full group: OP_POSE_BATCH_GROUPS groups open at once, one per seen count, so that a
 * batch whose count changes from frame to frame (views of three faces, two, one) still fills lanes.  The
 * prepared frames stay where op_pose_prepare wrote them: a group holds pointers, and the spare frame
 * each new frame is prepared into trades places with the slot it joins (no copies). */
typedef struct {
    int have;                       /* frames waiting, 0 .. OP_LANES - 1 */
    long fm[L];                     /* their indices */
    op_pose_frame *PF[L];           /* their steps 1-2 (slots beyond have: free storage of this group) */
} lanes_wait;

void op_estimate_pose_batch(const op_pose_target *tg, const double *f, const unsigned char *visible, long M,
                            int flags, double *R, double *t, int *triple, int *n_candidates,
                            double *residual_rad, double *residuals_rad, unsigned char *ok)
{
    op_pose_frame store[OP_POSE_BATCH_GROUPS * L + 1];
    lanes_wait W[OP_POSE_BATCH_GROUPS];
    op_pose_frame *spare = &store[OP_POSE_BATCH_GROUPS * L];
    long m;
    int g, l;
    const int lanes_ok = (flags & ~OP_POSE_NO_NEWTON) == 0;
    if (!tg || tg->n < 4) { /* no usable target: every frame fails as op_estimate_pose fails it */
        for (m = 0; m < M; ++m)
            ok[m] = (unsigned char)op_estimate_pose(tg, f, visible, flags, R + 9 * m, t + 3 * m, triple + 3 * m,
                                                    n_candidates + m, residual_rad + m, residuals_rad);
        return;
    }
    for (g = 0; g < OP_POSE_BATCH_GROUPS; ++g) {
        W[g].have = 0;
        LANE W[g].PF[l] = &store[g * L + l];
    }
    for (m = 0; m < M; ++m) {
        const int n = tg->n;
        lanes_wait *w = 0;
        op_pose_frame *joined;
        op_pose_prepare(tg, f + 3 * n * m, visible ? visible + n * m : 0, spare);
        if (!lanes_ok || !spare->ok || spare->ntry == 0) {
            /* off the common path from the start: failing frames, no right-angle triple, other flags */
            one_frame(tg, spare, m, flags, R, t, triple, n_candidates, residual_rad, residuals_rad, ok);
            continue;
        }
        /* the open group of this count, else an empty one, else the one with fewest frames waiting
         * (those go one at a time) */
        for (g = 0; g < OP_POSE_BATCH_GROUPS && !w; ++g)
            if (W[g].have > 0 && W[g].PF[0]->nseen == spare->nseen) w = &W[g];
        for (g = 0; g < OP_POSE_BATCH_GROUPS && !w; ++g)
            if (W[g].have == 0) w = &W[g];
        if (!w) {
            w = &W[0];
            for (g = 1; g < OP_POSE_BATCH_GROUPS; ++g)
                if (W[g].have < w->have) w = &W[g];
            for (l = 0; l < w->have; ++l)
                one_frame(tg, w->PF[l], w->fm[l], flags, R, t, triple, n_candidates, residual_rad, residuals_rad,
                          ok);
            w->have = 0;
        }
        joined = spare;
        spare = w->PF[w->have];
        w->PF[w->have] = joined;
        w->fm[w->have++] = m;
        if (w->have == L) {
            flush_group(tg, w->fm, (const op_pose_frame *const *)w->PF, flags, R, t, triple, n_candidates,
                        residual_rad, residuals_rad, ok);
            w->have = 0;
        }
    }
    for (g = 0; g < OP_POSE_BATCH_GROUPS; ++g)
        for (l = 0; l < W[g].have; ++l)
            one_frame(tg, W[g].PF[l], W[g].fm[l], flags, R, t, triple, n_candidates, residual_rad, residuals_rad,
                      ok);
}

const char *op_lanes_build(void)
{
#if OP_LANES_CLONED
    /* the test the clones' resolver makes */
    __builtin_cpu_init();
    if (__builtin_cpu_supports("x86-64-v3")) return "x86-64-v3";
#elif defined(__x86_64__) && defined(__AVX2__) && defined(__FMA__)
    return "x86-64-v3"; /* no clones, built for it (-march=x86-64-v3 or later) */
#endif
    return "baseline";
}
