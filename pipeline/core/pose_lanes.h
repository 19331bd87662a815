/*
 * The pose stage over a batch of frames (pose_lanes.c): OP_LANES frames at a time where it can, the
 * one-frame op_estimate_pose elsewhere, every frame's outputs bit for bit op_estimate_pose's.
 */
#ifndef OP_POSE_LANES_H
#define OP_POSE_LANES_H

#include "lanes.h"
#include "pose.h"

/* M frames: bearings f (M, n, 3), visible (M, n) or NULL; outputs as op_estimate_pose's, frame m at
 * R + 9 m, t + 3 m, triple + 3 m, n_candidates + m, residual_rad + m, residuals_rad + n m, and its
 * return value in ok[m].  Frames go into lanes in groups of consecutive frames with the same number
 * of seen emitters (an image sequence changes that number rarely). */
void op_estimate_pose_batch(const op_pose_target *tg, const double *f, const unsigned char *visible, long M,
                            int flags, double *R, double *t, int *triple, int *n_candidates,
                            double *residual_rad, double *residuals_rad, unsigned char *ok);

#endif
