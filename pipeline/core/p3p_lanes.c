/*
 * The P3P solvers of p3p.c for OP_LANES problems at once: the tailored ones (op_p3p_kneip_orthogonal,
 * op_p3p_kneip_square: op_p3p_canonical_lanes) and the general ones (op_p3p_kneip,
 * op_p3p_kneip_normalized: op_p3p_general_lanes); see p3p_lanes.h for the API and lanes.h for why.  Build alone with
 *     cc -std=c99 -Wall -Wextra -Wpedantic -Werror -O2 -c p3p_lanes.c
 *
 * This is a schedule, not a method: every value is computed by the same operations, in the same
 * order, as in p3p.c (ISO C99: no FMA contraction, no reassociation), so each lane's accepted
 * candidates are bit for bit those of the one-problem solver.  The steps below carry p3p.c's step
 * numbers and function names so the two files can be read side by side.  What changes:
 *  - every quantity is an array over the lanes and every step a loop over the lanes whose body is
 *    straight-line code, so the compiler vectorises it (two lanes per SSE2 instruction, four per
 *    AVX2 one in the x86-64-v3 clone);
 *  - p3p.c's branches become selects: both sides are computed for every lane (a side the scalar
 *    code would not have taken may produce inf or NaN; it is discarded, never used);
 *  - p3p.c's early returns and compaction of candidates become validity masks: the quartic's
 *    roots live in four fixed slots holding p3p.c's list of real roots in its order (b1 -+ sq1 if
 *    the first quadratic has real roots, then b2 -+ sq2 if the second has): slots 0, 1 its first
 *    two entries, slots 2, 3 the last two of a four-root list.  A slot stays valid through the
 *    depths, the polish and the pose test exactly when the scalar code keeps that candidate; the
 *    scalar compaction never reorders (it only drops), so the valid slots, in slot order, are the
 *    scalar results in its order;
 *  - work the scalar code skips for every lane of the group is skipped too, by a branch on the
 *    whole group, outside the lane loops: slots 2, 3 when no lane has four real roots (the usual
 *    case), the Gauss-Newton step when every valid candidate already converged;
 *  - two pieces stay scalar: the bit estimate of the cube root (a 64-bit integer division by 3:
 *    no packed form in SSE2/AVX2) and the trigonometric resolvent (acos/cos, three real roots of the
 *    resolvent: a minority of problems), run only for the lanes that need it;
 *  - bearings not unit to OP_UNIT_EXACT (p3p.c renormalises them, out of line) are not solved:
 *    scalar[l] = 1 tells the caller to run the one-problem solver on that lane.
 * The steps the solvers share in p3p.c (step 1, the quartic's roots, the polish) are shared here too
 * (op_lanes_tau, op_lanes_quartic, op_lanes_polish); the coefficients, depths and pose are each
 * solver's own, as in p3p.c.  op_p3p_general_lanes also runs op_general_geometry_init per lane
 * (p3p.c keeps it static: the same operations are written out here).
 */
#include "p3p_lanes.h"
#include "p3p_consts.h"

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* GCC counts every floating-point operation as a possible trap (-ftrapping-math, the default) and
 * then will not compute both sides of a select unconditionally: no if-conversion, no vectorisation.
 * Nothing here reads the floating-point exception flags, and the flag changes no value (rounding,
 * contraction and association rules are untouched), so it is lifted for this file only. */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math", "fp-contract=off")
#endif
/* no a * b + c -> fma in the AVX2 clone (ISO C's default under GCC's -std=c99; Clang contracts within
 * an expression unless told): p3p.c's baseline code rounds the product */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif

#if OP_QUARTIC_NEWTON != 0 || OP_CUBIC_NEWTON != 1
#error "p3p_lanes.c implements OP_QUARTIC_NEWTON == 0 and OP_CUBIC_NEWTON == 1 only (p3p.c's counts)"
#endif

#define L OP_LANES

/* ------------------------------------------------------------------------------------------------ */
/* steps shared by the canonical and the general lanes (p3p.c shares op_tau_frame,                  */
/* op_quartic_real_roots and op_polish_depths between its solvers the same way); always inlined,    */
/* so each is built inside the cloned caller, for its target                                        */

/* step 1, op_tau_frame + op_tau_unit: the unit test (lanes of usable geometry failing it go to the
 * scalar solver: sc), the det test, the tau frame; live = geometry usable, bearings unit, det ok */
static OP_LANES_INLINE void op_lanes_tau(const double f[restrict 9][L], const double geom_ok[L],
                                         double live[restrict L], double sc[restrict L], double x[restrict L],
                                         double y[restrict L], double z[restrict L], double b[restrict L],
                                         double inv_s[restrict L], double g12[restrict L], double g23[restrict L],
                                         double g13[restrict L])
{
    int l;
    for (l = 0; l < L; ++l) {
        const double f10 = f[0][l], f11 = f[1][l], f12 = f[2][l];
        const double f20 = f[3][l], f21 = f[4][l], f22 = f[5][l];
        const double f30 = f[6][l], f31 = f[7][l], f32 = f[8][l];
        const double n1 = f10 * f10 + f11 * f11 + f12 * f12, n2 = f20 * f20 + f21 * f21 + f22 * f22,
                     n3 = f30 * f30 + f31 * f31 + f32 * f32;
        const int unit = (fabs(n1 - 1.0) <= OP_UNIT_EXACT) & (fabs(n2 - 1.0) <= OP_UNIT_EXACT) &
                         (fabs(n3 - 1.0) <= OP_UNIT_EXACT);
        /* w = f1 x f2, det = w . f3, v = w x f1 */
        const double w0 = f11 * f22 - f12 * f21, w1 = f12 * f20 - f10 * f22, w2 = f10 * f21 - f11 * f20;
        const double det = w0 * f30 + w1 * f31 + w2 * f32;
        const double v0 = w1 * f12 - w2 * f11, v1 = w2 * f10 - w0 * f12, v2 = w0 * f11 - w1 * f10;
        const double ww = w0 * w0 + w1 * w1 + w2 * w2;
        const double is = sqrt(ww) * (1.0 / ww);
        const double d0 = f10 - f20, d1 = f11 - f21, d2 = f12 - f22;
        const double e0 = f20 - f30, e1 = f21 - f31, e2 = f22 - f32;
        const double h0 = f10 - f30, h1 = f11 - f31, h2 = f12 - f32;
        x[l] = f10 * f30 + f11 * f31 + f12 * f32;
        y[l] = (v0 * f30 + v1 * f31 + v2 * f32) * is;
        z[l] = det * is;
        b[l] = (f10 * f20 + f11 * f21 + f12 * f22) * is;
        inv_s[l] = is;
        g12[l] = d0 * d0 + d1 * d1 + d2 * d2;
        g23[l] = e0 * e0 + e1 * e1 + e2 * e2;
        g13[l] = h0 * h0 + h1 * h1 + h2 * h2;
        live[l] = ((geom_ok[l] != 0.0) & unit & (fabs(det) > OP_DET_TOL)) ? 1.0 : 0.0;
        sc[l] = ((geom_ok[l] != 0.0) & !unit) ? 1.0 : 0.0;
    }
}

/* step 3, op_quartic_real_roots on the monic quartics x^4 + cA x^3 + cB x^2 + cC x + cD of the live
 * lanes: root[s][l], rvalid[s][l] (see the file comment for the slot layout) */
static OP_LANES_INLINE void op_lanes_quartic(const double cA[restrict L], const double cB[restrict L],
                                             const double cC[restrict L], const double cD[restrict L],
                                             const double live[restrict L], double root[restrict 4][L],
                                             double rvalid[restrict 4][L])
{
    const double third = 1.0 / 3.0;
    double p[L], q[L], r[L], Pt[L], Q[L], disc[L], xc[L], y0[L], rr[L], ca_t[L], m[L];
    uint64_t bits[L];
    int l;
    /* depressed quartic, depressed resolvent cubic */
    for (l = 0; l < L; ++l) {
        const double A = cA[l], B = cB[l], C = cC[l], D = cD[l];
        const double A2 = A * A;
        const double pl = B - 0.375 * A2;
        const double ql = (0.125 * A2 - 0.5 * B) * A + C;
        const double rl = ((-0.01171875 * A2 + 0.0625 * B) * A - 0.25 * C) * A + D;
        const double p2 = pl * pl, q2 = ql * ql;
        const double Ptl = -(p2 * (1.0 / 36.0) + rl * third);
        const double Ql = pl * (rl * third - p2 * (1.0 / 108.0)) - 0.125 * q2;
        const double dl = 0.25 * Ql * Ql + Ptl * Ptl * Ptl;
        /* trigonometric form's inputs (clamped cosine), used where dl <= 0 */
        const double rrl = sqrt(Ptl < 0.0 ? -Ptl : 0.0);
        double ca = (rrl > 0.0) ? -0.5 * Ql / (rrl * rrl * rrl) : 1.0;
        ca = ca > 1.0 ? 1.0 : ca;
        ca = ca < -1.0 ? -1.0 : ca;
        p[l] = pl;
        q[l] = ql;
        r[l] = rl;
        Pt[l] = Ptl;
        Q[l] = Ql;
        disc[l] = dl;
        rr[l] = rrl;
        ca_t[l] = ca;
        /* Cardano's argument, used where dl > 0 (NaN elsewhere is harmless: discarded) */
        xc[l] = 0.5 * fabs(Ql) + sqrt(dl);
    }
    /* op_cardano_root, bit estimate of cbrt(x): integer division, not vectorised */
    memcpy(bits, xc, sizeof bits);
    for (l = 0; l < L; ++l) bits[l] = bits[l] / 3u + UINT64_C(0x2A9F7893782DA1CE);
    memcpy(y0, bits, sizeof y0);
    /* op_cardano_root's two Halley steps and division, then m = -copysign(root, Q) */
    for (l = 0; l < L; ++l) {
        const double xl = xc[l], yl = y0[l];
        const double tt = yl * yl * yl * (1.0 / xl);
        const double aa = tt + 2.0;
        const double bb = 2.0 * tt + 1.0;
        const double ta3 = tt * (aa * aa * aa);
        const double b3 = bb * bb * bb;
        const double Np = ta3 + 2.0 * b3;
        const double Mp = 2.0 * ta3 + b3;
        const double cr = (yl * yl * (aa * aa) * (Np * Np) - Pt[l] * (bb * bb) * (Mp * Mp)) / (yl * aa * bb * Np * Mp);
        /* op_cardano_root's guard: 0 -> 0, NaN stays NaN */
        const double root3 = xl > 0.0 ? cr : (xl == 0.0 ? 0.0 : xl);
        m[l] = -copysign(root3, Q[l]);
    }
    /* three real roots of the resolvent: the largest, trigonometric form, only where needed */
    for (l = 0; l < L; ++l)
        if (live[l] != 0.0 && !(disc[l] > 0.0)) m[l] = 2.0 * rr[l] * cos(acos(ca_t[l]) * third);
    /* Newton on the resolvent, then Ferrari's two quadratics: 4 fixed root slots */
    for (l = 0; l < L; ++l) {
        const double A = cA[l], pl = p[l], ql = q[l], rl = r[l];
        const double c1 = 0.25 * (pl * pl) - rl, c0 = -0.125 * (ql * ql); /* the resolvent's coefficients */
        double ml = m[l] - pl * third;
        { /* the OP_CUBIC_NEWTON = 1 Newton step (a loop of one here would keep GCC from vectorising) */
            const double fm = ((ml + pl) * ml + c1) * ml + c0;
            const double dm = (3.0 * ml + 2.0 * pl) * ml + c1;
            ml = (dm != 0.0) ? ml - fm / dm : ml;
        }
        ml = (ml > 0.0) ? ml : 0.0; /* also maps NaN to 0 */
        {
            const double sl = sqrt(2.0 * ml);
            const double hs = ql * sl * (0.25 / ml);
            const double e = (ml + 0.5 * pl) * (ml + 0.5 * pl) - rl;
            const double he = sqrt(e > 0.0 ? e : 0.0);
            const double h = (sl > 0.0) ? hs : he;
            const double hm = -0.5 * (ml + pl);
            const double d1 = hm - h, d2 = hm + h;
            const double b1 = 0.5 * sl - 0.25 * A, b2 = -0.5 * sl - 0.25 * A;
            const double sq1 = sqrt(d1), sq2 = sqrt(d2); /* NaN where d < 0: slot invalid */
            /* the scalar list is (b1 - sq1, b1 + sq1) if d1 >= 0, then (b2 - sq2, b2 + sq2) if d2 >= 0:
             * slots 0, 1 hold its first two entries, slots 2, 3 the last two of a four-root list,
             * so slots 2, 3 are rarely used in any lane and steps 4-7 usually skip them */
            const int r1 = d1 >= 0.0, r2 = d2 >= 0.0;
            root[0][l] = r1 ? b1 - sq1 : b2 - sq2;
            root[1][l] = r1 ? b1 + sq1 : b2 + sq2;
            root[2][l] = b2 - sq2;
            root[3][l] = b2 + sq2;
            /* masks are 1.0 / 0.0 and combine by multiplication: a select whose chosen side is a
             * load (live[l] here) would be a conditional load, which SSE2 cannot vectorise */
            rvalid[0][l] = rvalid[1][l] = live[l] * ((r1 | r2) ? 1.0 : 0.0);
            rvalid[2][l] = rvalid[3][l] = live[l] * ((r1 & r2) ? 1.0 : 0.0);
        }
    }
}

/* how many slots steps 4-7 run on: 2 when slots 2, 3 are used by no lane (the common case: two real
 * roots or none; a branch on the whole group, not inside a lane loop), else 4.  Skipped slots are
 * invalid; their R, t are zeroed rather than left as whatever the caller's memory held (a caller that
 * selects by valid still reads them: no stale NaN or subnormal) */
static OP_LANES_INLINE int op_lanes_slots(const double rvalid[restrict 4][L], double R[restrict 4][9][L],
                                          double t[restrict 4][3][L], double valid[restrict 4][L])
{
    double any4 = 0.0;
    int l, s, nslots;
    for (l = 0; l < L; ++l) {
        any4 += rvalid[2][l];
        valid[2][l] = valid[3][l] = 0.0;
    }
    nslots = any4 > 0.0 ? 4 : 2;
    for (s = nslots; s < 4; ++s) {
        int k;
        for (k = 0; k < 9; ++k)
            for (l = 0; l < L; ++l) R[s][k][l] = 0.0;
        for (k = 0; k < 3; ++k)
            for (l = 0; l < L; ++l) t[s][k][l] = 0.0;
    }
    return nslots;
}

/* step 5, op_polish_depths with the squared distances D0, D1, D2 (12, 23, 13) of each lane, in two
 * passes: the residuals and the converged test (a converged candidate is accepted on its depths
 * alone: OP_GN_TOL <= OP_ACCEPT_TOL); then, only if some valid slot of some lane did not converge
 * (rare at OP_GN_TOL = 1e-13), the Gauss-Newton step for every lane, kept where not converged, and
 * the acceptance test of the polished candidate.  cand[s][l] is updated; returns 1 if the step ran:
 * the depths to use are then k1, k2, k3 (polished where a step ran, else copied), else l1, l2, l3.
 * Polished depths go to separate arrays, as "l1 = converged ? l1 : N1" in place would become a
 * conditional store, which SSE2 cannot vectorise. */
static OP_LANES_INLINE int op_lanes_polish(int nslots, const double l1[restrict 4][L], const double l2[restrict 4][L],
                                           const double l3[restrict 4][L], double cand[restrict 4][L],
                                           const double g12[restrict L], const double g23[restrict L],
                                           const double g13[restrict L], const double Dv0[restrict L],
                                           const double Dv1[restrict L], const double Dv2[restrict L],
                                           double k1[restrict 4][L], double k2[restrict 4][L],
                                           double k3[restrict 4][L])
{
    double H12[4][L], H23[4][L], H13[4][L], conv[4][L], polish[4][L], need;
    int l, s;
    for (s = 0; s < nslots; ++s) {
        for (l = 0; l < L; ++l) {
            const double D0 = Dv0[l], D1 = Dv1[l], D2 = Dv2[l];
            const double s12 = 0.5 * OP_GN_TOL * D0, s23 = 0.5 * OP_GN_TOL * D1, s13 = 0.5 * OP_GN_TOL * D2;
            const double L1 = l1[s][l], L2 = l2[s][l], L3 = l3[s][l];
            const double h12 = 0.5 * ((L1 - L2) * (L1 - L2) + L1 * L2 * g12[l] - D0);
            const double h23 = 0.5 * ((L2 - L3) * (L2 - L3) + L2 * L3 * g23[l] - D1);
            const double h13 = 0.5 * ((L1 - L3) * (L1 - L3) + L1 * L3 * g13[l] - D2);
            const int converged = (fabs(h12) <= s12) & (fabs(h23) <= s23) & (fabs(h13) <= s13);
            const double ok_conv = ((L1 > 0.0) & (L2 > 0.0) & (L3 > 0.0)) ? 1.0 : 0.0;
            H12[s][l] = h12;
            H23[s][l] = h23;
            H13[s][l] = h13;
            conv[s][l] = converged ? 1.0 : 0.0;
            polish[s][l] = converged ? 0.0 : cand[s][l];
            cand[s][l] *= converged ? ok_conv : 1.0;
        }
    }
    need = 0.0;
    for (s = 0; s < nslots; ++s)
        for (l = 0; l < L; ++l) need += polish[s][l];
    if (!(need > 0.0)) return 0;
    for (s = 0; s < nslots; ++s) {
        for (l = 0; l < L; ++l) {
            const double D0 = Dv0[l], D1 = Dv1[l], D2 = Dv2[l];
            const double G12 = g12[l], G23 = g23[l], G13 = g13[l];
            const double t12 = 0.5 * OP_ACCEPT_TOL * D0, t23 = 0.5 * OP_ACCEPT_TOL * D1,
                         t13 = 0.5 * OP_ACCEPT_TOL * D2;
            const double L1 = l1[s][l], L2 = l2[s][l], L3 = l3[s][l];
            const double h12 = H12[s][l], h23 = H23[s][l], h13 = H13[s][l];
            const int converged = conv[s][l] != 0.0;
            /* one Gauss-Newton step, half Jacobian [[ja, jb, 0], [0, jc, jd], [je, 0, jf]] by its adjugate */
            const double c12 = 1.0 - 0.5 * G12, c23 = 1.0 - 0.5 * G23, c13 = 1.0 - 0.5 * G13;
            const double ja = L1 - c12 * L2, jb = L2 - c12 * L1;
            const double jc = L2 - c23 * L3, jd = L3 - c23 * L2;
            const double je = L1 - c13 * L3, jf = L3 - c13 * L1;
            const double det = ja * jc * jf + jb * jd * je;
            const double inv = (det != 0.0) ? 1.0 / det : 0.0;
            const double X = jf * h23 - jd * h13;
            const double N1 = L1 - (jc * jf * h12 - jb * X) * inv;
            const double N2 = L2 - (jd * je * h12 + ja * X) * inv;
            const double N3 = L3 - (jc * (ja * h13 - je * h12) + jb * je * h23) * inv;
            const double k12 = 0.5 * ((N1 - N2) * (N1 - N2) + N1 * N2 * G12 - D0);
            const double k23 = 0.5 * ((N2 - N3) * (N2 - N3) + N2 * N3 * G23 - D1);
            const double k13 = 0.5 * ((N1 - N3) * (N1 - N3) + N1 * N3 * G13 - D2);
            /* accept: relative residuals within OP_ACCEPT_TOL, depths > 0; NaN fails */
            const double ok_step = ((fabs(k12) <= t12) & (fabs(k23) <= t23) & (fabs(k13) <= t13) &
                                    (N1 > 0.0) & (N2 > 0.0) & (N3 > 0.0)) ? 1.0 : 0.0;
            k1[s][l] = converged ? L1 : N1;
            k2[s][l] = converged ? L2 : N2;
            k3[s][l] = converged ? L3 : N3;
            cand[s][l] *= converged ? 1.0 : ok_step;
        }
    }
    return 1;
}

/* ------------------------------------------------------------------------------------------------ */
/* tailored: op_p3p_kneip_orthogonal and op_p3p_kneip_square                                        */

/* restrict in the definition only (C99 6.7.5.3: parameter qualifiers do not change the function's
 * type): the outputs never overlap the inputs or each other, and the compiler must know it to
 * vectorise without run-time overlap checks (which GCC's -O2 cost model does not allow). */
OP_LANES_CLONES
void op_p3p_canonical_lanes(const double f[restrict 9][OP_LANES], const op_orthogonal_geometry *const g[OP_LANES],
                            const int square[OP_LANES], double R[restrict 4][9][OP_LANES],
                            double t[restrict 4][3][OP_LANES], double valid[restrict 4][OP_LANES], int n[OP_LANES],
                            int scalar[OP_LANES])
{
    /* per-lane geometry (op_p3p_kneip_orthogonal: g->u, g->d23sq, ...; op_p3p_kneip_square: the
     * constants it passes, u = u^2 = inv_u = 1, and its own coefficients) */
    double sq[L], u[L], u2[L], inv_u[L], a[L], m2_inv_u[L], minv_u2[L], geom_ok[L], sc[L];
    double D0[L], D2[L]; /* op_candidates_canonical's D = (1, u^2, 1 + u^2) */
    /* step 1: op_tau */
    double live[L], x[L], y[L], z[L], b[L], inv_s[L], g12[L], g23[L], g13[L];
    /* step 2: the monic quartic */
    double cA[L], cB[L], cC[L], cD[L];
    /* step 3 */
    double root[4][L], rvalid[4][L];
    /* steps 4-5: depths, then the polish's acceptance */
    double l1[4][L], l2[4][L], l3[4][L], cand[4][L], k1[4][L], k2[4][L], k3[4][L];
    double(*K1)[L], (*K2)[L], (*K3)[L];
    int l, s, nslots, polished;

    /* geometry checks of op_p3p_kneip_orthogonal (g->u > 0) and op_p3p_kneip_square (a in
     * [OP_SIZE_MIN, OP_SIZE_MAX]); gathers through pointers: not vectorised, and tiny */
    for (l = 0; l < L; ++l) {
        const op_orthogonal_geometry *gl = g[l];
        const int sql = square[l] != 0;
        sq[l] = sql ? 1.0 : 0.0;
        a[l] = gl->a;
        geom_ok[l] = (sql ? (gl->a >= OP_SIZE_MIN) & (gl->a <= OP_SIZE_MAX) : gl->u > 0.0) ? 1.0 : 0.0;
        u[l] = sql ? 1.0 : gl->u;
        u2[l] = sql ? 1.0 : gl->d23sq;
        inv_u[l] = sql ? 1.0 : gl->inv_u;
        /* the square solver's c[0], c[2], c[3] are -2.0 * (...), -2.0 * y * w, -w2: the same
         * operations with these factors (-1.0 * w2 == -w2 exactly) */
        m2_inv_u[l] = sql ? -2.0 : gl->m2_inv_u;
        minv_u2[l] = sql ? -1.0 : gl->minv_u2;
        D0[l] = 1.0;
        D2[l] = 1.0 + u2[l];
    }

    /* step 1 */
    op_lanes_tau(f, geom_ok, live, sc, x, y, z, b, inv_s, g12, g23, g13);

    /* step 2: Table 4 row 3 (orthogonal) or row 4 (square), homogenised, factored, monic */
    for (l = 0; l < L; ++l) {
        const double xl = x[l], yl = y[l], zl = z[l], bl = b[l];
        const double y2 = yl * yl, w = xl - yl * bl, w2 = w * w;
        const double c1_orth = minv_u2[l] * (u2[l] * (xl * xl + y2) - w2 - bl * bl * zl * zl);
        const double c1_square = w2 + bl * bl * zl * zl - (xl * xl + y2);
        cA[l] = m2_inv_u[l] * (bl * (y2 + zl * zl) - xl * yl);
        cB[l] = sq[l] != 0.0 ? c1_square : c1_orth;
        cC[l] = m2_inv_u[l] * yl * w;
        cD[l] = minv_u2[l] * w2;
    }

    /* step 3 */
    op_lanes_quartic(cA, cB, cC, cD, live, root, rvalid);
    nslots = op_lanes_slots((const double(*)[L])rvalid, R, t, valid);

    /* step 4, op_depths with canonical = 1, p1 = d12 = 1, p2 = u (as op_candidates_canonical) */
    for (s = 0; s < nslots; ++s) {
        for (l = 0; l < L; ++l) {
            const double p1 = 1.0, d12 = 1.0, p2 = u[l];
            const double rt = root[s][l];
            const int in_range = fabs(rt) <= 1.0 + OP_COS_TOL;
            const double ct = rt > 1.0 ? 1.0 : (rt < -1.0 ? -1.0 : rt);
            const double num = x[l] * p1 + (ct * p2 - d12 * b[l]) * y[l]; /* cot(alpha) = num / den */
            const double den = x[l] * ct * p2 + (d12 - p1) * y[l];
            const double h2 = num * num + den * den;
            const double ih2 = 1.0 / h2;
            const double h = sqrt(h2);
            const double sa = fabs(den);
            const double ca = den < 0.0 ? -num : num;
            /* h^2 l3 = |(p1 h^2 - k ca, p2 h^2 - k sa ct, k sa sin)|: no division before the square root */
            const double k = d12 * (sa * b[l] + ca), E1 = p1 * h2 - k * ca, Ls = k * sa, E2 = p2 * h2 - Ls * ct;
            l2[s][l] = d12 * sa * inv_s[l] * ih2 * h;
            l1[s][l] = k * ih2 * h;
            l3[s][l] = sqrt(E1 * E1 + E2 * E2 + Ls * Ls * (1.0 - ct * ct)) * ih2;
            cand[s][l] = rvalid[s][l] * ((in_range & (h2 > 0.0)) ? 1.0 : 0.0);
        }
    }

    /* step 5 */
    polished = op_lanes_polish(nslots, (const double(*)[L])l1, (const double(*)[L])l2, (const double(*)[L])l3,
                               cand, g12, g23, g13, D0, u2, D2, k1, k2, k3);
    K1 = polished ? k1 : l1;
    K2 = polished ? k2 : l2;
    K3 = polished ? k3 : l3;

    /* steps 6-7, op_pose_canonical: ex = X2 - X1, ey = (X3 - X2) / u, t = a X1; the orthonormality
     * test decides the slot's validity */
    for (s = 0; s < nslots; ++s) {
        for (l = 0; l < L; ++l) {
            const double L1 = K1[s][l], L2 = K2[s][l], L3 = K3[s][l], iu = inv_u[l], al = a[l];
            const double X0 = L1 * f[0][l], X1 = L1 * f[1][l], X2 = L1 * f[2][l];
            const double Y0 = L2 * f[3][l], Y1 = L2 * f[4][l], Y2 = L2 * f[5][l];
            const double ex0 = Y0 - X0, ex1 = Y1 - X1, ex2 = Y2 - X2;
            const double ey0 = (L3 * f[6][l] - Y0) * iu, ey1 = (L3 * f[7][l] - Y1) * iu,
                         ey2 = (L3 * f[8][l] - Y2) * iu;
            const double t0 = al * X0, t1 = al * X1, t2 = al * X2;
            const double xx = ex0 * ex0 + ex1 * ex1 + ex2 * ex2, yy = ey0 * ey0 + ey1 * ey1 + ey2 * ey2,
                         xy = ex0 * ey0 + ex1 * ey1 + ex2 * ey2;
            const int ortho = fabs(xx - 1.0) + fabs(yy - 1.0) + fabs(xy) + (t0 + t1 + t2) * 0.0 <= OP_ORTHO_TOL;
            R[s][0][l] = ex0;
            R[s][1][l] = ey0;
            R[s][2][l] = ex1 * ey2 - ex2 * ey1;
            R[s][3][l] = ex1;
            R[s][4][l] = ey1;
            R[s][5][l] = ex2 * ey0 - ex0 * ey2;
            R[s][6][l] = ex2;
            R[s][7][l] = ey2;
            R[s][8][l] = ex0 * ey1 - ex1 * ey0;
            t[s][0][l] = t0;
            t[s][1][l] = t1;
            t[s][2][l] = t2;
            valid[s][l] = cand[s][l] * (ortho ? 1.0 : 0.0);
        }
    }
    for (l = 0; l < L; ++l) {
        n[l] = (int)(valid[0][l] + valid[1][l] + valid[2][l] + valid[3][l]);
        scalar[l] = (int)sc[l];
    }
}

/* ------------------------------------------------------------------------------------------------ */
/* general geometry: op_p3p_kneip and op_p3p_kneip_normalized                                       */

OP_LANES_CLONES
void op_p3p_general_lanes(const double f[restrict 9][OP_LANES], const double P[restrict 9][OP_LANES], int normalized,
                          double R[restrict 4][9][OP_LANES], double t[restrict 4][3][OP_LANES],
                          double valid[restrict 4][OP_LANES], int n[OP_LANES], int scalar[OP_LANES])
{
    /* op_general_geometry of each lane, and what op_p3p_general derives from it (normalized: units
     * of d12) for the quartic, the depths, the polish (D) and the pose (inv_d, inv_p2, scale) */
    double N[9][L], p1[L], p2[L], d12[L], D0[L], D1[L], D2[L], inv_d[L], inv_p2[L], scale[L], geom_ok[L], sc[L];
    double live[L], x[L], y[L], z[L], b[L], inv_s[L], g12[L], g23[L], g13[L];
    double cA[L], cB[L], cC[L], cD[L];
    double root[4][L], rvalid[4][L];
    double l1[4][L], l2[4][L], l3[4][L], cand[4][L], k1[4][L], k2[4][L], k3[4][L];
    double(*K1)[L], (*K2)[L], (*K3)[L];
    int l, s, nslots, polished;

    /* op_general_geometry_init: its checks become geom_ok (where it would return 0 the lane has
     * n = 0, as op_p3p_kneip returns 0 before looking at the bearings) */
    for (l = 0; l < L; ++l) {
        const double P10 = P[0][l], P11 = P[1][l], P12 = P[2][l];
        const double P20 = P[3][l], P21 = P[4][l], P22 = P[5][l];
        const double P30 = P[6][l], P31 = P[7][l], P32 = P[8][l];
        /* isfinite of the nine coordinates, as a comparison (NaN and inf fail) */
        const int finite = (fabs(P10) <= DBL_MAX) & (fabs(P11) <= DBL_MAX) & (fabs(P12) <= DBL_MAX) &
                           (fabs(P20) <= DBL_MAX) & (fabs(P21) <= DBL_MAX) & (fabs(P22) <= DBL_MAX) &
                           (fabs(P30) <= DBL_MAX) & (fabs(P31) <= DBL_MAX) & (fabs(P32) <= DBL_MAX);
        const double v120 = P20 - P10, v121 = P21 - P11, v122 = P22 - P12;
        const double v130 = P30 - P10, v131 = P31 - P11, v132 = P32 - P12;
        const double q0 = P30 - P20, q1 = P31 - P21, q2 = P32 - P22; /* op_dist2(P3, P2) */
        const double D12 = v120 * v120 + v121 * v121 + v122 * v122;
        const double D13 = v130 * v130 + v131 * v131 + v132 * v132;
        const double D23 = q0 * q0 + q1 * q1 + q2 * q2;
        const double Dm = D12 > D13 ? D12 : D13;
        const double Dmax = D23 > Dm ? D23 : Dm;
        const int sizes = (Dmax >= OP_SIZE_MIN * OP_SIZE_MIN) & (Dmax <= OP_SIZE_MAX * OP_SIZE_MAX) & (D12 > 0.0);
        const double dd = sqrt(D12);
        const double inv = 1.0 / dd;
        const double nx0 = v120 * inv, nx1 = v121 * inv, nx2 = v122 * inv;
        /* w = nx x v13 */
        const double w0 = nx1 * v132 - nx2 * v131, w1 = nx2 * v130 - nx0 * v132, w2 = nx0 * v131 - nx1 * v130;
        const double pp2 = sqrt(w0 * w0 + w1 * w1 + w2 * w2);
        const int thin_ok = dd * pp2 > OP_THIN_TOL * Dmax;
        const double ip2 = 1.0 / pp2;
        const double wz0 = w0 * ip2, wz1 = w1 * ip2, wz2 = w2 * ip2;
        /* nz . nx projected out */
        const double c = wz0 * nx0 + wz1 * nx1 + wz2 * nx2;
        const double nz0 = wz0 - c * nx0, nz1 = wz1 - c * nx1, nz2 = wz2 - c * nx2;
        const double gp1 = nx0 * v130 + nx1 * v131 + nx2 * v132;
        const double i2 = inv * inv;
        const double p2n = pp2 * inv;
        N[0][l] = nx0;
        N[1][l] = nx1;
        N[2][l] = nx2;
        N[3][l] = nz1 * nx2 - nz2 * nx1; /* ny = nz x nx */
        N[4][l] = nz2 * nx0 - nz0 * nx2;
        N[5][l] = nz0 * nx1 - nz1 * nx0;
        N[6][l] = nz0;
        N[7][l] = nz1;
        N[8][l] = nz2;
        geom_ok[l] = (finite & sizes & thin_ok) ? 1.0 : 0.0;
        /* op_p3p_general: normalized (ch. IV.B, units of d12) or not */
        p1[l] = normalized ? gp1 * inv : gp1;
        p2[l] = normalized ? p2n : pp2;
        d12[l] = normalized ? 1.0 : dd;
        D0[l] = normalized ? 1.0 : D12;
        D1[l] = normalized ? D23 * i2 : D23;
        D2[l] = normalized ? D13 * i2 : D13;
        inv_d[l] = normalized ? 1.0 : inv;
        inv_p2[l] = normalized ? 1.0 / p2n : ip2;
        scale[l] = normalized ? dd : 1.0;
    }

    /* step 1 */
    op_lanes_tau(f, geom_ok, live, sc, x, y, z, b, inv_s, g12, g23, g13);

    /* step 2, op_coeffs_general: Table 4 row 1 (row 2 where d12 = 1), homogenised, factored, monic */
    for (l = 0; l < L; ++l) {
        const double xl = x[l], yl = y[l], zl = z[l], bl = b[l], P1l = p1[l], P2l = p2[l], d = d12[l];
        const double x2 = xl * xl, y2 = yl * yl, z2 = zl * zl, p2_2 = P2l * P2l;
        const double e = P1l - d, w = xl * P1l - yl * bl * d;
        const double sqs = w * w + y2 * e * e;
        const double a4 = -p2_2 * p2_2 * (x2 + y2 + z2);
        const double a3 = 2.0 * p2_2 * P2l * d * (bl * (y2 + z2) - xl * yl);
        const double a2 = p2_2 * (p2_2 * (x2 + y2) - sqs - z2 * (2.0 * P1l * e + d * d * bl * bl));
        const double a1 = 2.0 * P2l * d * (bl * z2 * P1l * e + p2_2 * yl * (xl - yl * bl));
        const double a0 = p2_2 * sqs - z2 * P1l * P1l * e * e;
        const double inv = 1.0 / a4;
        cA[l] = a3 * inv;
        cB[l] = a2 * inv;
        cC[l] = a1 * inv;
        cD[l] = a0 * inv;
    }

    /* step 3 */
    op_lanes_quartic(cA, cB, cC, cD, live, root, rvalid);
    nslots = op_lanes_slots((const double(*)[L])rvalid, R, t, valid);

    /* step 4, op_depths with canonical = 0 (the form that cannot overflow for sizes up to 1e64) */
    for (s = 0; s < nslots; ++s) {
        for (l = 0; l < L; ++l) {
            const double pa = p1[l], pb = p2[l], d = d12[l];
            const double rt = root[s][l];
            const int in_range = fabs(rt) <= 1.0 + OP_COS_TOL;
            const double ct = rt > 1.0 ? 1.0 : (rt < -1.0 ? -1.0 : rt);
            const double num = x[l] * pa + (ct * pb - d * b[l]) * y[l]; /* cot(alpha) = num / den */
            const double den = x[l] * ct * pb + (d - pa) * y[l];
            const double h2 = num * num + den * den;
            const double ih2 = 1.0 / h2;
            const double h = sqrt(h2);
            const double sa = fabs(den);
            const double ca = den < 0.0 ? -num : num;
            const double q0 = d * (sa * b[l] + ca) * ih2, e1 = pa - q0 * ca, ls = q0 * sa, e2 = pb - ls * ct;
            l2[s][l] = d * sa * inv_s[l] * ih2 * h;
            l1[s][l] = q0 * h;
            l3[s][l] = sqrt(e1 * e1 + e2 * e2 + ls * ls * (1.0 - ct * ct));
            cand[s][l] = rvalid[s][l] * ((in_range & (h2 > 0.0)) ? 1.0 : 0.0);
        }
    }

    /* step 5 */
    polished = op_lanes_polish(nslots, (const double(*)[L])l1, (const double(*)[L])l2, (const double(*)[L])l3,
                               cand, g12, g23, g13, D0, D1, D2, k1, k2, k3);
    K1 = polished ? k1 : l1;
    K2 = polished ? k2 : l2;
    K3 = polished ? k3 : l3;

    /* steps 6-7, op_pose_general: ex = (X2 - X1) / d12, ey = (X3 - X1 - p1 ex) / p2, ez = ex x ey,
     * R = [ex ey ez] N, t = scale X1 - R P1; the orthonormality test (and t finite) decides */
    for (s = 0; s < nslots; ++s) {
        for (l = 0; l < L; ++l) {
            const double La = K1[s][l], Lb = K2[s][l], Lc = K3[s][l], id = inv_d[l], ip = inv_p2[l], pa = p1[l];
            const double X0 = La * f[0][l], X1 = La * f[1][l], X2 = La * f[2][l];
            const double ex0 = (Lb * f[3][l] - X0) * id, ex1 = (Lb * f[4][l] - X1) * id, ex2 = (Lb * f[5][l] - X2) * id;
            const double ey0 = (Lc * f[6][l] - X0 - pa * ex0) * ip, ey1 = (Lc * f[7][l] - X1 - pa * ex1) * ip,
                         ey2 = (Lc * f[8][l] - X2 - pa * ex2) * ip;
            const double ez0 = ex1 * ey2 - ex2 * ey1, ez1 = ex2 * ey0 - ex0 * ey2, ez2 = ex0 * ey1 - ex1 * ey0;
            const double N0 = N[0][l], N1 = N[1][l], N2 = N[2][l], N3 = N[3][l], N4 = N[4][l], N5 = N[5][l],
                         N6 = N[6][l], N7 = N[7][l], N8 = N[8][l];
            const double R0 = ex0 * N0 + ey0 * N3 + ez0 * N6, R1 = ex0 * N1 + ey0 * N4 + ez0 * N7,
                         R2 = ex0 * N2 + ey0 * N5 + ez0 * N8;
            const double R3 = ex1 * N0 + ey1 * N3 + ez1 * N6, R4 = ex1 * N1 + ey1 * N4 + ez1 * N7,
                         R5 = ex1 * N2 + ey1 * N5 + ez1 * N8;
            const double R6 = ex2 * N0 + ey2 * N3 + ez2 * N6, R7 = ex2 * N1 + ey2 * N4 + ez2 * N7,
                         R8 = ex2 * N2 + ey2 * N5 + ez2 * N8;
            const double Q0 = P[0][l], Q1 = P[1][l], Q2 = P[2][l], sl = scale[l];
            const double t0 = sl * X0 - (R0 * Q0 + R1 * Q1 + R2 * Q2);
            const double t1 = sl * X1 - (R3 * Q0 + R4 * Q1 + R5 * Q2);
            const double t2 = sl * X2 - (R6 * Q0 + R7 * Q1 + R8 * Q2);
            const double xx = ex0 * ex0 + ex1 * ex1 + ex2 * ex2, yy = ey0 * ey0 + ey1 * ey1 + ey2 * ey2,
                         xy = ex0 * ey0 + ex1 * ey1 + ex2 * ey2;
            const int ortho =
                fabs(xx - 1.0) + fabs(yy - 1.0) + fabs(xy) + (t0 * 0.0 + t1 * 0.0 + t2 * 0.0) <= OP_ORTHO_TOL;
            R[s][0][l] = R0;
            R[s][1][l] = R1;
            R[s][2][l] = R2;
            R[s][3][l] = R3;
            R[s][4][l] = R4;
            R[s][5][l] = R5;
            R[s][6][l] = R6;
            R[s][7][l] = R7;
            R[s][8][l] = R8;
            t[s][0][l] = t0;
            t[s][1][l] = t1;
            t[s][2][l] = t2;
            valid[s][l] = cand[s][l] * (ortho ? 1.0 : 0.0);
        }
    }
    for (l = 0; l < L; ++l) {
        n[l] = (int)(valid[0][l] + valid[1][l] + valid[2][l] + valid[3][l]);
        scalar[l] = (int)sc[l];
    }
}
