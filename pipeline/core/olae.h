/*
 * OLAE: Optimal Linear Attitude Estimator for point-cloud correspondence
 * (thesis ch. V.B-V.E; Mortari, Markley & Junkins).
 *
 * Finds (R, t) with cam_i ~= R body_i + t (X_cam = R X_body + t) for N >= 3
 * weighted point pairs.  With centred points q_i (body) and q'_i (camera) and
 * the Cayley form R = (I + G)^-1 (I - G), G = [g]x, every pair gives
 *     q'_i - q_i = [q'_i + q_i]x g + e_i,
 * solved in least squares through the 3x3 normal matrix H^T H (built
 * directly, never as H) inverted in closed form (adjugate / determinant).
 *
 * The C implementation builds H^T H and H^T y from the three 3x3 moments
 *     A = sum w q' q'^T,  B = sum w q q^T,  C = sum w q' q^T
 * (sum of s s^T with s = q' + q is A + B + C + C^T, and H^T y = 2 sum q' x q),
 * which is algebraically the thesis's sum/difference form (the NumPy
 * reference in pipeline/olae.py keeps that form) and lets the tailored
 * variant precompute the whole body side (centroid and B) once per target.
 *
 * 180 degree singularity.  The Classical Rodrigues Parameters g = tan(theta/2) n
 * blow up at theta = 180 degrees, where H^T H turns singular.  We solve first
 * in the body frame; if |g|^2 > 3 (theta > 120 degrees) or the normal matrix
 * is singular, we also solve relative to the body frame turned by 180 degrees
 * about x, y and z (R = R_F F, F = diag of +-1) and keep the frame with the
 * smallest |g|.  One of the four always has theta <= 120 degrees (the largest
 * quaternion component is >= 1/2), so the solve is never near the singularity.
 * op_olae_prior() instead solves relative to a prior rotation R0 (the pose
 * stage passes the P3P rotation), which removes the singularity altogether.
 *
 * Failure: non-finite input, negative weights, fewer than 3 points of
 * positive weight, coincident or collinear body or camera points: the
 * functions return 0 and fill R and t with NaN.  Success returns 1.
 * No allocation, no global state; plain C99.
 */
#ifndef OP_OLAE_H
#define OP_OLAE_H

/* relative rank tests: collinear/coincident point sets and singular normal matrices (here, not in olae.c:
 * the pose stage's lanes repeat OLAE's tests) */
#define OP_OLAE_COLLINEAR_TOL 1e-10
#define OP_OLAE_SINGULAR_TOL 1e-15
/* |g|^2 above which the body frame is not trusted (theta > 120 degrees) */
#define OP_OLAE_GG_SWITCH 3.0

/* the tailored form stores the target's centred points: at most this many */
#define OP_OLAE_MAX_POINTS 16

/* Precomputed body side of a known target (ch. V.E). */
typedef struct {
    int n;                              /* number of points */
    int ok;                             /* 1 if init succeeded */
    double wsum;                        /* sum of weights */
    double w[OP_OLAE_MAX_POINTS];       /* weights (1 when none given) */
    double centroid[3];                 /* weighted body centroid */
    double q[3 * OP_OLAE_MAX_POINTS];   /* centred body points */
    double B[9];                        /* sum w q q^T */
} op_olae_target;

/* General OLAE: body[3*i+c], cam[3*i+c], w[i] (NULL: all 1), n >= 3 (no upper bound).
 * R row-major 3x3.  Returns 1, or 0 with R, t NaN. */
int op_olae(const double *body, const double *cam, const double *w, int n,
            double R[9], double t[3]);

/* Same, solved relative to a prior rotation R0 (cam ~= R0 body up to a small
 * rotation): R = R0 R'', where R'' is the OLAE solution for R0^T q' = R'' q. */
int op_olae_prior(const double *body, const double *cam, const double *w, int n,
                  const double R0[9], double R[9], double t[3]);

/* Tailored OLAE: precompute the body side once (returns 1, or 0 if the body
 * points are unusable or n > OP_OLAE_MAX_POINTS). */
int op_olae_target_init(op_olae_target *tg, const double *body, const double *w, int n);

/* cam[3*i+c] for the target's n points, in target order. */
int op_olae_tailored(const op_olae_target *tg, const double *cam, double R[9], double t[3]);

/* Same with a prior rotation (NULL: none). */
int op_olae_tailored_prior(const op_olae_target *tg, const double *cam, const double *R0,
                           double R[9], double t[3]);

/* Low level, used by the pose stage: solve from centroids and moments.
 * A = sum w q' q'^T, B = sum w q q^T, C = sum w q' q^T (row-major), R0 may be NULL. */
int op_olae_from_moments(const double A[9], const double B[9], const double C[9],
                         const double cbody[3], const double ccam[3], const double *R0,
                         double R[9], double t[3]);

/* Lower still, for callers that checked B once themselves (the pose stage, per frame): the rotation
 * alone from A, B, C (B must span a plane; A is checked).  Returns 1, or 0 (R then undefined). */
int op_olae_rotation_from_moments(const double A[9], const double B[9], const double C[9], double R[9]);

/* 1 if the symmetric scatter matrix S = sum w q q^T spans at least a plane (the test on B and A above). */
int op_olae_spans_plane(const double S[9]);

/* Fill R and t with NaN (the failure value). */
void op_olae_nan(double R[9], double t[3]);

#endif
