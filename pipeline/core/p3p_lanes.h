/*
 * The P3P of p3p.h for OP_LANES problems at once (see lanes.h): the tailored solvers
 * (op_p3p_kneip_orthogonal, op_p3p_kneip_square) and the general ones (op_p3p_kneip,
 * op_p3p_kneip_normalized).  Plain C99 plus the optional clone attribute; no allocation, no global state.
 */
#ifndef OP_P3P_LANES_H
#define OP_P3P_LANES_H

#include "lanes.h"
#include "p3p.h"

/* Lane l solves the canonical right-angle triple of geometry g[l] (square[l] != 0: the square solver,
 * op_p3p_kneip_square with a = g[l]->a; g[l] then comes from op_orthogonal_geometry_init(g, a, a)) on
 * the bearings f[k][l] (k = 3 * i + c: component c of bearing i, as f[9] of op_p3p_kneip_orthogonal).
 * Candidate slot s of lane l is R[s][k][l] (k = 3 * r + c, row-major), t[s][c][l], accepted where
 * valid[s][l] == 1.0 (else 0.0 and the slot's R, t are unspecified); n[l] = number of accepted slots.
 * The accepted slots, in slot order, are bit for bit the candidates the one-problem solver returns,
 * in its order.  scalar[l] = 1 marks a lane this routine did not solve (its bearings need the
 * renormalisation path, or any other case it leaves to the one-problem solver): the caller runs
 * op_p3p_kneip_orthogonal / _square there; its other outputs are then unspecified. */
void op_p3p_canonical_lanes(const double f[9][OP_LANES], const op_orthogonal_geometry *const g[OP_LANES],
                            const int square[OP_LANES], double R[4][9][OP_LANES], double t[4][3][OP_LANES],
                            double valid[4][OP_LANES], int n[OP_LANES], int scalar[OP_LANES]);

/* Lane l solves the general problem of op_p3p_kneip (normalized == 0) or op_p3p_kneip_normalized
 * (normalized != 0; one choice for the whole group) on the bearings f[k][l] and the world points
 * P[k][l] (k = 3 * i + c: component c of bearing / point i, as f[9], P[9] of op_p3p_kneip; the
 * point geometry is set up per lane, as op_p3p_kneip does per call).  Outputs as for
 * op_p3p_canonical_lanes: slot s of lane l is R[s][k][l], t[s][c][l], accepted where
 * valid[s][l] == 1.0; n[l] accepted slots, in slot order bit for bit the one-problem solver's
 * candidates in its order.  Points it refuses (non-finite, sizes out of range, coincident or
 * collinear) give n[l] = 0, as it returns 0; scalar[l] = 1 (usable points, bearings needing the
 * renormalisation path) asks the caller to run op_p3p_kneip / _normalized on that lane. */
void op_p3p_general_lanes(const double f[9][OP_LANES], const double P[9][OP_LANES], int normalized,
                          double R[4][9][OP_LANES], double t[4][3][OP_LANES], double valid[4][OP_LANES],
                          int n[OP_LANES], int scalar[OP_LANES]);

#endif
