/*
 * The pose stage over a batch of frames (pose_lanes.c): OP_LANES frames at a time where it can, the
 * one-frame op_estimate_pose elsewhere, every frame's outputs bit for bit op_estimate_pose's.
 */
#ifndef OP_POSE_LANES_H
#define OP_POSE_LANES_H

#include "lanes.h"
#include "pose.h"

/* seen counts whose frames wait for a group at the same time (each group holds OP_LANES prepared frames,
 * about 1.3 kB each, on the stack) */
#define OP_POSE_BATCH_GROUPS 3

/* M frames: bearings f (M, n, 3), visible (M, n) or NULL; outputs as op_estimate_pose's, frame m at
 * R + 9 m, t + 3 m, triple + 3 m, n_candidates + m, residual_rad + m, residuals_rad + n m, and its
 * return value in ok[m].  Frames with the same number of seen emitters go into lanes OP_LANES at a
 * time, in the order they come; up to OP_POSE_BATCH_GROUPS counts wait at once (a box shows 1, 2 or
 * 3 faces: 4, 6 or 7 emitters).  Frames left waiting at the end are solved one at a time. */
void op_estimate_pose_batch(const op_pose_target *tg, const double *f, const unsigned char *visible, long M,
                            int flags, double *R, double *t, int *triple, int *n_candidates,
                            double *residual_rad, double *residuals_rad, unsigned char *ok);

/* Which build of the lanes this CPU runs: "x86-64-v3" (AVX2, four lanes per instruction), "baseline"
 * (SSE2 on x86-64, or whatever the compiler targets elsewhere: two lanes per instruction with SSE2). */
const char *op_lanes_build(void);

#endif
