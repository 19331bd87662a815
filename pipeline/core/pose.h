/*
 * Pose stage: labelled bearings of a known target -> (R, t), X_cam = R X_body + t.
 *
 *  1. an emitter counts as seen when visible[i] is set (or visible is NULL) and
 *     its bearing row has no NaN; a seen row that is infinite or of norm
 *     < 1e-12 makes the whole frame fail (corrupt input is never dropped
 *     silently); seen bearings are normalised; fewer than 4 seen: fail;
 *  2. the right-angle triple (i, j, k) with all three seen and the largest
 *     |(b_j - b_i) x (b_k - b_i)| (twice the area of the bearing triangle on
 *     the unit sphere: wide, non-degenerate view of the corner) is tried
 *     first, then the next best, up to OP_POSE_TRIPLE_TRIES triples, until
 *     P3P gives a candidate (ties in target order; only the triples whose
 *     right-angle vertex is seen are looked at, through per-vertex lists made
 *     at init); if no right-angle triple is seen at all (4
 *     alternate vertices of a box), the general op_p3p_kneip runs on the seen
 *     triple of largest bearing-triangle area, in the body frame;
 *  3. tailored P3P (op_p3p_kneip_square when a == b, op_p3p_kneip_orthogonal
 *     otherwise, on the geometry precomputed per triple), candidates mapped to
 *     the body frame with the triple's canonical->body transform;
 *  4. the candidate with the smallest sum over the other seen emitters of
 *     |b_i - unit(R P_i + t)|^2 (squared chord of the angular error) is kept
 *     (a candidate's sum is abandoned once it reaches the best so far);
 *  5. OLAE inputs as thesis ch. V.A, for every seen emitter: p'_i = (X_i . b_i) b_i
 *     with X_i the P3P prediction; OLAE relative to the P3P rotation (no CRP
 *     singularity); unit weights.  One such pass (two with OP_POSE_TWO_PASSES, the
 *     second placing the points from the first pass's pose, its t refitted as
 *     below).  Once per frame: centroid and scatter B of the seen body points
 *     and the 3x3 normal matrix A = sum (I - b b^T) (bearings only);
 *  5b. one Gauss-Newton step on the object-space error
 *     sum |(I - b b^T)(R P_i + t)|^2 (Lu, Hager & Mjolsness 2000): linear in t and,
 *     to first order, in a rotation about the target centroid; t eliminated
 *     through A, a 3x3 solve for the rotation, R <- Cayley(w / 2) R.  The OLAE
 *     hand-off iteration of step 5 converges to the same minimum only linearly
 *     (noise study: 1 pass 0.021, 2: 0.016, 20: 0.0091 median SPEED score; one
 *     pass + this step 0.0091).  Without it (OP_POSE_NO_NEWTON) t is refitted
 *     for OLAE's R: argmin sum |(I - b b^T)(R P_i + t)|^2 (closed form); the
 *     refit is also the fallback when the step's system is singular;
 *  6. optional (OP_POSE_GAUSS_NEWTON): Gauss-Newton on the tangent-plane bearing
 *     error r_i = (b_i x X_i) / (b_i . X_i) over every seen emitter (2 rows per point in
 *     a tangent frame of b_i, where r_i lies; normal equations by an unrolled Cholesky) (ch. V.H's
 *     optimal estimate), at most OP_POSE_GN_MAX_ITER steps, a step kept unless it
 *     raises the cost beyond rounding, stopped when the step is negligible;
 *  7. residuals: angle between b_i and R P_i + t per seen emitter, and their RMS.
 *
 * Failure: R, t, residuals NaN, triple -1, return 0.  No allocation, no globals.
 */
#ifndef OP_POSE_H
#define OP_POSE_H

#include "p3p.h"

#define OP_POSE_MAX_POINTS 16
/* triples beyond this many are ignored (a box of 8 vertex emitters has 48) */
#define OP_POSE_MAX_TRIPLES 64
#define OP_POSE_TRIPLE_TRIES 3
#define OP_POSE_GN_MAX_ITER 10
/* object-space Newton step: skipped when its 3x3 rotation system has det <= this * trace^3; the
 * translation refit likewise (here, not in pose.c: the lanes of pose_lanes.c repeat the tests) */
#define OP_POSE_NEWTON_SINGULAR_TOL 1e-18
#define OP_POSE_REFIT_SINGULAR_TOL 1e-15
/* flags of op_estimate_pose */
#define OP_POSE_GAUSS_NEWTON 1
/* a second OLAE hand-off pass, placing the points from the first pass's pose (step 5) */
#define OP_POSE_TWO_PASSES 2
/* no object-space Newton step (step 5b): OLAE's rotation with the refitted t (faster, less accurate under noise) */
#define OP_POSE_NO_NEWTON 4

typedef struct {
    int i, j, k;            /* emitter indices; right angle at j */
    int square;             /* a == b: the square solver */
    unsigned mask;          /* (1 << i) | (1 << j) | (1 << k) */
    double a, b;            /* |P_j - P_i|, |P_k - P_j| */
    double R_bc[9];         /* canonical -> body: X_body = R_bc X_canon + t_bc */
    double t_bc[3];
    op_orthogonal_geometry geo;
    double Pc[3 * OP_POSE_MAX_POINTS]; /* every emitter in this triple's canonical frame */
} op_pose_triple;

typedef struct {
    int n;                              /* emitters */
    int ntriples;
    double P[3 * OP_POSE_MAX_POINTS];   /* body positions */
    unsigned tmask[OP_POSE_MAX_TRIPLES];  /* tr[m].mask, packed: the per-frame scan stays in cache */
    unsigned char tijk[3 * OP_POSE_MAX_TRIPLES]; /* tr[m].i, .j, .k, packed likewise */
    /* the triples with the right angle at emitter j, in target order: vtri[vstart[j] .. vstart[j + 1]) */
    unsigned char vstart[OP_POSE_MAX_POINTS + 1];
    unsigned char vtri[OP_POSE_MAX_TRIPLES];
    unsigned vmask[OP_POSE_MAX_TRIPLES];  /* tmask[vtri[q]]: the per-vertex scan reads one array */
    op_pose_triple tr[OP_POSE_MAX_TRIPLES];
} op_pose_target;

/* Steps 1-2 of one frame, shared by op_estimate_pose and the lanes (pose_lanes.c). */
typedef struct {
    int ok;                           /* op_pose_prepare's result */
    int nseen;                        /* seen emitters */
    int idx[OP_POSE_MAX_POINTS];      /* their indices, in target order */
    unsigned smask;                   /* sum of 1 << idx */
    int ntry;                         /* right-angle triples to try (0..OP_POSE_TRIPLE_TRIES) */
    int order[OP_POSE_TRIPLE_TRIES];  /* their indices in tr[], best first */
    double bn[3 * OP_POSE_MAX_POINTS]; /* normalised bearings, by emitter (rows of unseen ones unset) */
    double bs[3 * OP_POSE_MAX_POINTS]; /* the same, packed over the seen emitters */
    double Ps[3 * OP_POSE_MAX_POINTS]; /* body positions, packed likewise */
} op_pose_frame;

/* Returns (and stores in P->ok) 1, or 0 if the frame fails at step 1 (a seen bearing infinite or ~0, or
 * fewer than 4 seen).  tg must be a usable target (op_pose_target_init returned 1). */
int op_pose_prepare(const op_pose_target *tg, const double *f, const unsigned char *visible, op_pose_frame *P);

/* Steps 3-7 of op_estimate_pose for a frame prepared by op_pose_prepare (a failed one fails here). */
int op_estimate_pose_prepared(const op_pose_target *tg, const op_pose_frame *pf, int flags, double R[9], double t[3],
                              int triple[3], int *n_candidates, double *residual_rad, double *residuals_rad);

/* P (3n), n in 4..OP_POSE_MAX_POINTS; ijk (3 ntr) ints, a, b (ntr), R_bc (9 ntr), t_bc (3 ntr).
 * Triples beyond OP_POSE_MAX_TRIPLES are dropped.  Returns 1, or 0 if unusable. */
int op_pose_target_init(op_pose_target *tg, const double *P, int n, const int *ijk, const double *a,
                        const double *b, const double *R_bc, const double *t_bc, int ntr);

/* bearings f (3n), visible (n, nonzero = seen) or NULL; outputs R (9), t (3), triple (3),
 * n_candidates, residual_rad (RMS), residuals_rad (n, NaN where not seen).  Returns ok. */
int op_estimate_pose(const op_pose_target *tg, const double *f, const unsigned char *visible, int flags,
                     double R[9], double t[3], int triple[3], int *n_candidates, double *residual_rad,
                     double *residuals_rad);

#endif
