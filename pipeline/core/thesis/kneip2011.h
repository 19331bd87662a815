/*
 * The thesis's P3P timing experiment (ch. IV.F), written as the thesis describes its solvers: Kneip
 * et al. 2011 unmodified (ch. III.A.3, Table 4 row 1) and the tailored orthogonal solver the thesis
 * made from it (ch. IV.A-C, Table 4 row 3).  A reference for `orthopose bench`, not used by the pose
 * pipeline and not part of the flight core: pipeline/core/p3p.c is the solver, the same method with
 * the numerical care the accuracy protocol needs.  Plain C99, no allocation, no global state.
 *
 * Both return up to 4 candidates (R row-major 3x3 and t, X_cam = R X_body + t): the four roots of
 * the quartic, as the 2011 method keeps them, minus those that came out NaN (a complex root's real
 * part gives a finite but wrong candidate: the fourth point, not the solver, rejects it).
 */
#ifndef OP_KNEIP2011_H
#define OP_KNEIP2011_H

/* geometry-only terms of the tailored solver: edges a (P1P2), b (P2P3); u = b / a and its powers */
typedef struct {
    double a, u, inv_u, u2, u3, u4;
} op_kneip2011_geometry;

/* 1 if a, b are positive and finite, else 0 (and g is filled with NaN) */
int op_kneip2011_geometry_init(op_kneip2011_geometry *g, double a, double b);

/* unmodified 2011 solver: unit bearings f (3 rows), world points P (3 rows) */
int op_kneip2011(const double f[9], const double P[9], double R[36], double t[12]);

/* the thesis's tailored solver: world points P1, P2, P3 with the right angle at P2, in units of a
 * (|P2 - P1| = 1, |P3 - P2| = u, the normalised convention of ch. IV.B); t comes back in the
 * caller's units (times a).  P NULL: the canonical points (0,0,0), (1,0,0), (1,u,0), so N = I */
int op_kneip2011_orthogonal(const double f[9], const double P[9], const op_kneip2011_geometry *g, double R[36],
                            double t[12]);

#endif
