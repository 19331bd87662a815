/* Small 3x3 pieces shared by OLAE's CRP step, the pose stage's Newton step and their lanes
 * (pose_lanes.c): the symmetric adjugate solve and the two Cayley rotations.  Header-only (static
 * inline) so every hot path keeps them inlined, and branch-free so the lane loops stay vector code;
 * no state, no allocation. */
#ifndef ORTHOPOSE_SYM3_H
#define ORTHOPOSE_SYM3_H

/* x = M^-1 r for M = [[m00 m01 m02] [m01 m11 m12] [m02 m12 m22]] by the adjugate, always written;
 * returns det(M) and its trace in *tr.  Trust x only where det > tol * tr^3 (sym3_solve's test). */
static inline double sym3_adjugate_solve(double m00, double m01, double m02, double m11, double m12, double m22,
                                         double r0, double r1, double r2, double *tr, double x[3])
{
    const double a00 = m11 * m22 - m12 * m12, a01 = m02 * m12 - m01 * m22, a02 = m01 * m12 - m02 * m11;
    const double a11 = m00 * m22 - m02 * m02, a12 = m01 * m02 - m00 * m12, a22 = m00 * m11 - m01 * m01;
    const double det = m00 * a00 + m01 * a01 + m02 * a02;
    const double inv = 1.0 / det;
    *tr = m00 + m11 + m22;
    x[0] = (a00 * r0 + a01 * r1 + a02 * r2) * inv;
    x[1] = (a01 * r0 + a11 * r1 + a12 * r2) * inv;
    x[2] = (a02 * r0 + a12 * r1 + a22 * r2) * inv;
    return det;
}

/* Solve M x = r as above.  Returns det(M), or 0 without touching x when M is not safely positive
 * definite: det <= tol * trace^3 (scale-free; NaN fails too). */
static inline double sym3_solve(double m00, double m01, double m02, double m11, double m12, double m22,
                                const double r[3], double tol, double x[3])
{
    double y[3], tr;
    const double det = sym3_adjugate_solve(m00, m01, m02, m11, m12, m22, r[0], r[1], r[2], &tr, y);
    if (!(det > tol * tr * tr * tr)) return 0.0;
    x[0] = y[0];
    x[1] = y[1];
    x[2] = y[2];
    return det;
}

/* OLAE's rotation from Classical Rodrigues Parameters g (gg = g.g):
 * (I + G)^-1 (I - G) = ((1 - g.g) I + 2 g g^T - 2 [g]x) / (1 + g.g), row-major */
static inline void cayley_crp(double gx, double gy, double gz, double gg, double R[9])
{
    const double inv = 1.0 / (1.0 + gg);
    R[0] = (1.0 - gg + 2.0 * gx * gx) * inv;
    R[1] = (2.0 * gx * gy + 2.0 * gz) * inv;
    R[2] = (2.0 * gx * gz - 2.0 * gy) * inv;
    R[3] = (2.0 * gy * gx - 2.0 * gz) * inv;
    R[4] = (1.0 - gg + 2.0 * gy * gy) * inv;
    R[5] = (2.0 * gy * gz + 2.0 * gx) * inv;
    R[6] = (2.0 * gz * gx + 2.0 * gy) * inv;
    R[7] = (2.0 * gz * gy - 2.0 * gx) * inv;
    R[8] = (1.0 - gg + 2.0 * gz * gz) * inv;
}

/* The pose stage's Newton-step rotation for g = w / 2 (angle 2 atan(|w| / 2) = |w| - |w|^3 / 12 ...):
 * ((1 - g.g) I + 2 g g^T + 2 [g]x) / (1 + g.g), a rotation however large w is; returns g.g */
static inline double cayley_step(double gx, double gy, double gz, double Q[9])
{
    const double g2 = gx * gx + gy * gy + gz * gz, ic = 1.0 / (1.0 + g2);
    Q[0] = (1.0 - g2 + 2.0 * gx * gx) * ic;
    Q[1] = 2.0 * (gx * gy - gz) * ic;
    Q[2] = 2.0 * (gx * gz + gy) * ic;
    Q[3] = 2.0 * (gx * gy + gz) * ic;
    Q[4] = (1.0 - g2 + 2.0 * gy * gy) * ic;
    Q[5] = 2.0 * (gy * gz - gx) * ic;
    Q[6] = 2.0 * (gx * gz - gy) * ic;
    Q[7] = 2.0 * (gy * gz + gx) * ic;
    Q[8] = (1.0 - g2 + 2.0 * gz * gz) * ic;
    return g2;
}

#endif
