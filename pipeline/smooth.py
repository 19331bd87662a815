"""Fixed-interval smoothing of a tracked sequence: every pose from all the frames around it.

Far out, a face of four coplanar emitters a few pixels wide fixes its tilt only weakly: the
bearing cost is nearly flat over tens of degrees and has two minima (the planar flip), and
the best fit of one frame's centroids may sit 10-25 degrees from the truth (issue #7).  The
close frames of the same sequence fix the attitude to a tenth of a degree, and a cooperating
cubesat turns smoothly.  The smoother finds the maximum a posteriori trajectory under

* the detections: the bearing residual of :func:`bearing_cost` of every
  labelled emitter, with a noise level estimated from the per-frame fits' residuals;
* a constant-velocity motion model in the camera frame: the rotation rate
  ``log(R_k R_{k-1}^T) / dt`` and the velocity ``(t_k - t_{k-1}) / dt`` each do a random walk
  whose change over one second has standard deviation ``rate_walk_deg`` (deg/s) and
  ``velocity_walk`` (m/s).

It is found by Levenberg-Marquardt over all poses of a segment (frames without a long gap) at
once, from the tracker's per-frame poses: 6 unknowns a frame, a block-banded normal matrix solved
by block Cholesky in O(frames).  Far out the detection cost is so flat that the motion term
carries each frame out of the wrong planar basin by itself (on the sample, 15 of 40 frames start
in it; a discrete choice between the two basins first, tried, changed nothing).

A frame whose detections disagree with the smoothed pose by more than ``outlier_chi2`` (the
increase of its detection chi-square over its own best fit) is taken out and keeps its own
pose: a manoeuvre the motion model does not know, or a wrong labelling, cannot drag its
neighbours.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SmoothConfig", "Observation", "smooth_poses", "bearing_cost", "bearing_residuals"]


@dataclass
class SmoothConfig:
    rate_walk_deg: float = 0.5  # std of the rotation rate's change over one second, deg/s
    velocity_walk: float = 0.05  # std of the velocity's change over one second, m/s
    max_gap_s: float = 2.0  # a gap between posed frames longer than this starts a new segment
    min_frames: int = 4  # shorter segments are left as they are
    pixel_sigma: float | None = None  # detection noise, px (None: estimated from the residuals)
    min_pixel_sigma: float = 0.01  # floor of the estimate, px
    outlier_chi2: float = 30.0  # a frame this much worse than its own fit leaves the smoother
    iterations: int = 30


@dataclass
class Observation:
    """One posed frame: time (s), labelled target points ``P`` (n, 3), their unit bearings ``b``
    (n, 3), and the tracker's pose of it (``R``, ``t``)."""
    time: float
    P: np.ndarray
    b: np.ndarray
    R: np.ndarray
    t: np.ndarray


# ------------------------------------------------------------------ SO(3) helpers (vectorised)

def _hat(v):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _cross(a, b):
    """Row-wise cross product of (n, 3) arrays (np.cross costs ~10x more on a handful of rows)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def _exp(w):
    """Rotation vectors (..., 3) -> matrices."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _hat(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24, (1 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def _log(R):
    """Matrices (..., 3, 3) -> rotation vectors (angles below pi)."""
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.sin(th)
    small = s < 1e-6
    f = np.where(small, 0.5 + th ** 2 / 12, th / (2 * np.where(small, 1.0, s)))
    w = v * f[..., None]
    near_pi = small & (th > 1.0)
    if np.any(near_pi):  # 180 degrees: the axis from the symmetric part
        for i in zip(*np.nonzero(near_pi)):
            B = (R[i] + np.eye(3)) / 2
            ax = B[np.argmax(np.diag(B))]
            w[i] = ax / np.linalg.norm(ax) * th[i]
    return w


def _jl_inv(w):
    """Inverse left Jacobian of SO(3): log(exp(d) exp(w)) = w + Jl^-1(w) d + O(d^2)."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _hat(w)
    small = th < 1e-5
    ths = np.where(small, 1.0, th)
    # the clamp only keeps the expression finite at pi; a frame-to-frame turn is far below that
    c = np.where(small, 1.0 / 12, (1 / ths ** 2) - (1 + np.cos(ths)) / (2 * ths * np.sin(np.minimum(ths, 3.1))))
    return np.eye(3) - 0.5 * K + c * (K @ K)


# ------------------------------------------------------------------ costs

def bearing_residuals(P, b, R, t):
    """Bearing residuals r = (b x X) / (b . X) and their Jacobian (m, 3, 6) for the left perturbation
    R <- exp(d) R, t <- t + e; R, t one pose or one per point."""
    Y = np.einsum("mij,mj->mi", R, P) if R.ndim == 3 else P @ R.T
    X = Y + t
    z = np.einsum("ij,ij->i", b, X)
    r = _cross(b, X) / z[:, None]
    D = (_hat(b) - r[:, :, None] * b[:, None, :]) / z[:, None, None]
    J = np.concatenate([-(D @ _hat(Y)), D], axis=2)
    return r, J, z


def bearing_cost(P, b, R, t) -> float:
    """Sum of squared r_i = (b_i x X_i) / (b_i . X_i), X_i = R P_i + t (the solver's Gauss-Newton cost);
    inf if a point is behind the camera."""
    X = P @ R.T + t
    z = (b * X).sum(axis=1)
    if np.any(z <= 0):
        return float("inf")
    r = _cross(b, X) / z[:, None]
    return float((r * r).sum())


def _frame_chi2(o: Observation, R, t, inv_var) -> float:
    return bearing_cost(o.P, o.b, R, t) * inv_var


def _motion_weights(times, cfg):
    """Per interior frame k: 1/sigma of the rate and velocity changes between (k-1,k) and (k,k+1)."""
    dt = np.diff(times)
    tau = np.maximum((dt[:-1] + dt[1:]) / 2, 1e-9)
    w_rot = 1.0 / (np.radians(cfg.rate_walk_deg) * np.sqrt(tau))
    w_tr = 1.0 / (cfg.velocity_walk * np.sqrt(tau))
    return dt, w_rot, w_tr


# ------------------------------------------------------------------ all poses at once

def _stack(obs):
    """All frames' points in one array, with the frame index of each (the data term, vectorised)."""
    P = np.concatenate([o.P for o in obs])
    b = np.concatenate([o.b for o in obs])
    fi = np.concatenate([np.full(len(o.P), k) for k, o in enumerate(obs)])
    return P, b, fi


def _assemble(stacked, Rs, ts, dt, w_rot, w_tr, inv_var, active):
    """Gradient and block-banded normal matrix (diagonal, first and second sub-diagonal blocks) of the
    whole segment's cost, and the cost itself."""
    n = len(Rs)
    P, b, fi = stacked
    Hd = np.zeros((n, 6, 6))
    H1 = np.zeros((n, 6, 6))  # block (k, k-1)
    H2 = np.zeros((n, 6, 6))  # block (k, k-2)
    g = np.zeros((n, 6))
    use = active[fi]
    r, J, z = bearing_residuals(P[use], b[use], Rs[fi[use]], ts[fi[use]])
    if np.any(z <= 0):
        return Hd, H1, H2, g, float("inf")
    np.add.at(Hd, fi[use], inv_var * (np.swapaxes(J, 1, 2) @ J))
    np.add.at(g, fi[use], inv_var * np.einsum("mji,mj->mi", J, r))
    cost = inv_var * float((r * r).sum())
    if n >= 3:
        phi = _log(Rs[1:] @ np.swapaxes(Rs[:-1], 1, 2))  # (n-1, 3): rotation from k-1 to k
        Jl = _jl_inv(phi)
        om = phi / dt[:, None]
        e_r = (om[1:] - om[:-1]) * w_rot[:, None]  # interior frames 1..n-2
        v = np.diff(ts, axis=0) / dt[:, None]
        e_t = (v[1:] - v[:-1]) * w_tr[:, None]
        cost += float((e_r * e_r).sum() + (e_t * e_t).sum())
        # d phi_k / d(theta_k) = Jl^-1(phi_k), d phi_k / d(theta_{k-1}) = -Jl^-1(phi_k)^T
        Jp_next = Jl
        Jp_prev = -np.swapaxes(Jl, 1, 2)
        a1, a2 = (w_rot / dt[:-1])[:, None, None], (w_rot / dt[1:])[:, None, None]
        # e_r(k) = w (phi_{k+1}/dt2 - phi_k/dt1); phi_k couples (k-1, k), phi_{k+1} couples (k, k+1)
        A = np.zeros((n - 2, 6, 6))  # d e / d x_{k-1}
        B = np.zeros((n - 2, 6, 6))  # d e / d x_k
        C = np.zeros((n - 2, 6, 6))  # d e / d x_{k+1}
        A[:, :3, :3] = -a1 * Jp_prev[:-1]
        B[:, :3, :3] = a2 * Jp_prev[1:] - a1 * Jp_next[:-1]
        C[:, :3, :3] = a2 * Jp_next[1:]
        b1, b2 = (w_tr / dt[:-1])[:, None, None], (w_tr / dt[1:])[:, None, None]
        I3 = np.eye(3)
        A[:, 3:, 3:] = b1 * I3
        B[:, 3:, 3:] = -(b1 + b2) * I3
        C[:, 3:, 3:] = b2 * I3
        e = np.concatenate([e_r, e_t], axis=1)
        At, Bt, Ct = (np.swapaxes(M, 1, 2) for M in (A, B, C))
        Hd[:-2] += At @ A
        Hd[1:-1] += Bt @ B
        Hd[2:] += Ct @ C
        H1[1:-1] += Bt @ A
        H1[2:] += Ct @ B
        H2[2:] += Ct @ A
        g[:-2] += np.einsum("kji,kj->ki", A, e)
        g[1:-1] += np.einsum("kji,kj->ki", B, e)
        g[2:] += np.einsum("kji,kj->ki", C, e)
    return Hd, H1, H2, g, cost


def _solve_banded(Hd, H1, H2, g):
    """Solve H x = g for the symmetric block pentadiagonal H (blocks Hd, H1 = (k,k-1), H2 = (k,k-2))
    by block Cholesky; raises LinAlgError if H is not positive definite."""
    n = len(Hd)
    Ld = np.zeros_like(Hd)
    L1 = np.zeros_like(H1)
    L2 = np.zeros_like(H2)
    for k in range(n):
        if k >= 2:
            L2[k] = np.linalg.solve(Ld[k - 2], H2[k].T).T
        if k >= 1:
            S = H1[k].copy()
            if k >= 2:
                S -= L2[k] @ L1[k - 1].T
            L1[k] = np.linalg.solve(Ld[k - 1], S.T).T
        S = Hd[k].copy()
        if k >= 1:
            S -= L1[k] @ L1[k].T
        if k >= 2:
            S -= L2[k] @ L2[k].T
        Ld[k] = np.linalg.cholesky(S)
    y = np.zeros_like(g)
    for k in range(n):
        s = g[k].copy()
        if k >= 1:
            s -= L1[k] @ y[k - 1]
        if k >= 2:
            s -= L2[k] @ y[k - 2]
        y[k] = np.linalg.solve(Ld[k], s)
    x = np.zeros_like(g)
    for k in range(n - 1, -1, -1):
        s = y[k].copy()
        if k + 1 < n:
            s -= L1[k + 1].T @ x[k + 1]
        if k + 2 < n:
            s -= L2[k + 2].T @ x[k + 2]
        x[k] = np.linalg.solve(Ld[k].T, s)
    return x


def _refine(obs, Rs, ts, times, inv_var, active, cfg):
    """Levenberg-Marquardt on the segment's detection + motion cost."""
    dt, w_rot, w_tr = _motion_weights(times, cfg)
    Rs, ts = Rs.copy(), ts.copy()
    obs = _stack(obs)
    Hd, H1, H2, g, cost = _assemble(obs, Rs, ts, dt, w_rot, w_tr, inv_var, active)
    lam = 1e-4
    for _ in range(cfg.iterations):
        D = np.einsum("kii->ki", Hd)
        step = None
        for _try in range(8):
            Hl = Hd + lam * (D + 1e-12)[:, :, None] * np.eye(6)
            try:
                x = -_solve_banded(Hl, H1, H2, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            Rn = _exp(x[:, :3]) @ Rs
            tn = ts + x[:, 3:]
            out = _assemble(obs, Rn, tn, dt, w_rot, w_tr, inv_var, active)
            if np.isfinite(out[4]) and out[4] <= cost:
                step = (x, Rn, tn, out)
                break
            lam *= 10
        if step is None:
            break
        x, Rs, ts, (Hd, H1, H2, g, new_cost) = step
        lam = max(lam / 10, 1e-9)
        done = cost - new_cost <= 1e-9 * max(cost, 1.0) or float(np.abs(x).max()) < 1e-12
        cost = new_cost
        if done:
            break
    return Rs, ts


# ------------------------------------------------------------------ the public entry

def smooth_poses(obs: list[Observation], focal_px: float, cfg: SmoothConfig | None = None):
    """Smoothed poses for a time-ordered list of observations (``focal_px`` converts pixel noise to
    bearing noise).

    Returns ``(R (n,3,3), t (n,3), smoothed (n,) bool, info dict)``; frames not smoothed (short
    segments, outliers) keep their own pose."""
    cfg = cfg or SmoothConfig()
    n = len(obs)
    R_out = np.array([o.R for o in obs], float).reshape(n, 3, 3)
    t_out = np.array([o.t for o in obs], float).reshape(n, 3)
    done = np.zeros(n, bool)
    info = dict(pixel_sigma=None, segments=0, outliers=0)
    if n < cfg.min_frames:
        return R_out, t_out, done, info
    times = np.array([o.time for o in obs], float)
    # the detection noise: the per-frame fits' residuals, pooled (2 constraints a point, 6 unknowns a frame)
    dof = sum(max(2 * len(o.P) - 6, 0) for o in obs)
    ss = sum(_frame_chi2(o, o.R, o.t, 1.0) for o in obs)
    sig_b = None
    if cfg.pixel_sigma is not None:
        sig_b = float(cfg.pixel_sigma) / focal_px
    elif dof > 0 and np.isfinite(ss):
        sig_b = max(float(np.sqrt(ss / dof)), cfg.min_pixel_sigma / focal_px)
    info["pixel_sigma"] = None if sig_b is None else sig_b * focal_px
    cuts = np.flatnonzero(np.diff(times) > cfg.max_gap_s) + 1
    for seg in np.split(np.arange(n), cuts):
        if len(seg) < cfg.min_frames or np.any(np.diff(times[seg]) <= 0):
            continue
        o_seg = [obs[i] for i in seg]
        info["segments"] += 1
        res = _smooth_segment(o_seg, times[seg], sig_b, cfg)
        if res is None:
            continue
        Rs, ts, act = res
        info["outliers"] += int((~act).sum())
        R_out[seg[act]], t_out[seg[act]] = Rs[act], ts[act]
        done[seg[act]] = True
    return R_out, t_out, done, info


def _smooth_segment(obs, times, sig_b, cfg):
    if sig_b is None:
        return None
    inv_var = 1.0 / sig_b ** 2
    Rs = np.array([o.R for o in obs], float)
    ts = np.array([o.t for o in obs], float)
    own = np.array([_frame_chi2(o, o.R, o.t, inv_var) for o in obs])
    active = np.ones(len(obs), bool)
    for _ in range(4):
        Rn, tn = _refine(obs, Rs, ts, times, inv_var, active, cfg)
        worse = np.array([_frame_chi2(o, Rn[k], tn[k], inv_var) for k, o in enumerate(obs)]) - own
        bad = active & ~(worse <= cfg.outlier_chi2)
        if not bad.any():
            return Rn, tn, active
        active &= ~bad
        if active.sum() < cfg.min_frames:
            return None
    return None  # the motion model keeps disagreeing with the detections: leave the segment alone
