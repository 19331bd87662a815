/*
 * Tolerances and polishing counts of the tailored P3P (see p3p.c's header comment for what each
 * test means), shared by p3p.c and p3p_lanes.c so the one-problem and the lane solvers cannot drift
 * apart.  Internal to pipeline/core: not part of the p3p.h API.
 */
#ifndef OP_P3P_CONSTS_H
#define OP_P3P_CONSTS_H

#define OP_UNIT_TOL 1e-6
#define OP_UNIT_EXACT 1e-15 /* |f.f - 1| of a normalised double vector: <= 5.6e-16 */
#define OP_DET_TOL 1e-12
#define OP_THIN_TOL 1e-6
#define OP_SIZE_MIN 1e-64
#define OP_SIZE_MAX 1e64
#define OP_ACCEPT_TOL 1e-8
#define OP_ORTHO_TOL 5e-10
#define OP_COS_TOL 1e-6
/* polishing (the NumPy reference uses the same counts) */
#define OP_QUARTIC_NEWTON 0
#define OP_CUBIC_NEWTON 1
/* a candidate whose three distance equations already hold to OP_GN_TOL
 * (relative) skips the Gauss-Newton step: at 1e-13 nearly every one does, the
 * branch is predictable and the protocol stays far inside the thresholds
 * (1e5 trials: median 5.6e-14, 99.9th pct 2.5e-12); 0 polishes every
 * candidate (median 2.3e-14, 99.9th 3.3e-13) for ~10% more time; 1e-14
 * polishes about half of them and mispredicts as often: no faster than 0 */
#ifndef OP_GN_TOL
#define OP_GN_TOL 1e-13
#endif
/* OP_GN_TOL must not exceed OP_ACCEPT_TOL: op_polish_depths accepts a candidate that passed the
 * OP_GN_TOL test on its depths alone */

#endif
