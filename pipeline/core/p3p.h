/*
 * Kneip P3P (Kneip, Scaramuzza, Siegwart, CVPR 2011) and the variants of the
 * thesis ch. IV tailored to orthogonal targets.  Plain C99: no allocation, no
 * global state, no Python.  Build alone with
 *     cc -std=c99 -Wall -Wextra -Wpedantic -Werror -O2 -c p3p.c
 *
 * Conventions: f = three unit bearings in the camera frame, f[3*i+c] looks at
 * point i; P = three world points P[3*i+c].  Outputs: R[9*s+3*r+c] (row-major,
 * solution s), t[3*s+c]; X_cam = R X_world + t.  Returns the solution count
 * 0..4; slots >= the count are left untouched.  Degenerate or non-finite
 * input returns 0 (every test scale-invariant):
 *  - bearings not unit (| |f|^2 - 1 | > 1e-6); within that they are
 *    renormalised (those already unit to 1e-15 are used as given);
 *  - |det[f1 f2 f3]| <= 1e-12 (identical, parallel or coplanar bearings);
 *  - sizes out of [1e-64, 1e64] (a, b, or the longest side of the triangle
 *    P1 P2 P3: the general quartic carries the fourth power of the size);
 *  - thin triangles, 2 area / longest side^2 <= 1e-6 (coincident or
 *    collinear points relative to their size; for the canonical triangle
 *    b / a outside about (1e-6, 1e6)).
 * Every returned pose passes a final check: |R R^T - I| <= 5e-10 (det +1)
 * and t finite; a candidate that fails it (numerical garbage from an
 * ill-conditioned problem) is dropped before anything is written.
 *
 * Every candidate is checked against the three distance equations and, where
 * they miss by more than 1e-13 (relative; OP_GN_TOL in p3p.c, -DOP_GN_TOL=0
 * polishes every one), polished by one Gauss-Newton step on the three depths;
 * the pose is rebuilt from the three camera-frame points, so no reordering of
 * P1/P2 is needed (theta < 0 is fine, ch. IV.A).
 */
#ifndef OP_P3P_H
#define OP_P3P_H

#define OP_P3P_MAX_SOLUTIONS 4

/* General Kneip P3P: points given per call (thesis ch. III.A.3, Table 4 row 1). */
int op_p3p_kneip(const double f[9], const double P[9], double R[36], double t[12]);

/* Distance-normalised variant (ch. IV.B, Table 4 row 2): solved in units of
 * |P2 - P1|, t scaled back with three multiplications. */
int op_p3p_kneip_normalized(const double f[9], const double P[9], double R[36], double t[12]);

/* Geometry of the canonical right-angle triple P1=(0,0,0), P2=(a,0,0), P3=(a,b,0),
 * everything the tailored solver needs that does not depend on the bearings. */
typedef struct {
    double a, b;      /* edge lengths |P2-P1|, |P3-P2| */
    double u;         /* aspect ratio b / a (p2 of Table 4, p1 = 1) */
    double inv_u;     /* a / b */
    double m2_inv_u;  /* -2 / u   (monic quartic: a3 / a4 = -2/u * (...)) */
    double minv_u2;   /* -1 / u^2 */
    double d23sq;     /* u^2: squared edge P2P3 in units of a */
    double d13sq;     /* 1 + u^2: squared diagonal P1P3 in units of a */
} op_orthogonal_geometry;

/* Precompute once per target; returns 1 if a, b are in [1e-64, 1e64] and
 * b/a / (1 + (b/a)^2) > 1e-6, else 0 (and the solver then returns 0 for this
 * geometry). */
int op_orthogonal_geometry_init(op_orthogonal_geometry *g, double a, double b);

/* Tailored solver (ch. IV.C, Table 4 row 3), canonical points as above,
 * right angle at P2, no point reordering (ch. IV.A). */
int op_p3p_kneip_orthogonal(const double f[9], const op_orthogonal_geometry *g,
                            double R[36], double t[12]);

/* Square target a == b (ch. IV.D, Table 4 row 4). */
int op_p3p_kneip_square(const double f[9], double a, double R[36], double t[12]);

#endif /* OP_P3P_H */
