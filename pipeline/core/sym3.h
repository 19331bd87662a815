/* Symmetric 3x3 solve by the adjugate, shared by OLAE's CRP step and the pose stage's Newton step.
 * Header-only (static inline) so both hot paths keep it inlined; no state, no allocation. */
#ifndef ORTHOPOSE_SYM3_H
#define ORTHOPOSE_SYM3_H

/* Solve M x = r for M = [[m00 m01 m02] [m01 m11 m12] [m02 m12 m22]].  Returns det(M), or 0 without
 * touching x when M is not safely positive definite: det <= tol * trace^3 (scale-free; NaN fails too). */
static inline double sym3_solve(double m00, double m01, double m02, double m11, double m12, double m22,
                                const double r[3], double tol, double x[3])
{
    const double a00 = m11 * m22 - m12 * m12, a01 = m02 * m12 - m01 * m22, a02 = m01 * m12 - m02 * m11;
    const double a11 = m00 * m22 - m02 * m02, a12 = m01 * m02 - m00 * m12, a22 = m00 * m11 - m01 * m01;
    const double det = m00 * a00 + m01 * a01 + m02 * a02, tr = m00 + m11 + m22;
    double inv;
    if (!(det > tol * tr * tr * tr)) return 0.0;
    inv = 1.0 / det;
    x[0] = (a00 * r[0] + a01 * r[1] + a02 * r[2]) * inv;
    x[1] = (a01 * r[0] + a11 * r[1] + a12 * r[2]) * inv;
    x[2] = (a02 * r[0] + a12 * r[1] + a22 * r[2]) * inv;
    return det;
}

#endif
