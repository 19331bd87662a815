"""OLAE: Optimal Linear Attitude Estimator for point-cloud correspondence (thesis ch. V.B-V.E).

Given body points ``p_i`` and measured camera-frame points ``p'_i`` it finds
``(R, t)`` with ``p'_i ~= R p_i + t`` (``X_cam = R @ X_body + t``):

1. centre both sets on their (weighted) centroids: ``q_i``, ``q'_i``;
2. with the Cayley form ``R = (I + G)^-1 (I - G)``, ``G = [g]x``, every pair gives
   ``q'_i - q_i = [q'_i + q_i]x g`` (difference = skew(sum) times the Classical
   Rodrigues Parameters ``g``);
3. least squares through the 3x3 normal matrix ``H^T H = sum w (|s|^2 I - s s^T)``
   and ``H^T y = sum w d x s`` (``s = q' + q``, ``d = q' - q``), inverted in closed
   form (adjugate / determinant);
4. ``R`` from ``g`` (Cayley), ``t = p' - R p``.

The 180 degree singularity of ``g`` (the thesis ignores it) is handled by also
solving relative to the body frame turned 180 degrees about x, y or z whenever
the direct solve gives ``|g|^2 > 3`` (rotation over 120 degrees) or a singular
normal matrix, and keeping the frame with the smallest ``|g|``; one of the four
is always within 120 degrees.  ``prior=R0`` solves relative to a known rough
rotation instead (the pose stage passes the P3P rotation).

Failure (non-finite input, negative weights, fewer than 3 weighted points,
coincident or collinear points): ``R`` and ``t`` are NaN and ``ok`` (from
:func:`olae_ok`) is False; never finite garbage.

``backend="c"`` (default) runs the C core (``pipeline/core/olae.c``, which uses
an equivalent moment form); ``backend="numpy"`` is this readable reference.
"""
from __future__ import annotations

import numpy as np

from . import _core

_F64 = np.dtype(np.float64)

#: the tailored C form stores at most this many target points (OP_OLAE_MAX_POINTS)
MAX_TAILORED_POINTS = 16

_COLLINEAR_TOL = 1e-10
_SINGULAR_TOL = 1e-15
_GG_SWITCH = 3.0
_FRAMES = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])


def _check_backend(backend: str) -> None:
    if backend not in ("c", "numpy"):
        raise ValueError(f"backend must be 'c' or 'numpy', got {backend!r}")


def _as_points(x, name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a numeric array of shape (..., N, 3)") from None
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., N, 3), got {a.shape}")
    if a.shape[-2] < 3:
        raise ValueError(f"{name}: OLAE needs at least 3 points, got {a.shape[-2]}")
    return a


def _broadcast(body, cam, weights):
    body = _as_points(body, "body_points")
    cam = _as_points(cam, "cam_points")
    if body.shape[-2] != cam.shape[-2]:
        raise ValueError(f"body_points has {body.shape[-2]} points, cam_points {cam.shape[-2]}")
    n = body.shape[-2]
    batch = np.broadcast_shapes(body.shape[:-2], cam.shape[:-2])
    if weights is None:
        w = np.ones(batch + (n,))
    else:
        try:
            w = np.asarray(weights, dtype=float)
        except (TypeError, ValueError):
            raise TypeError("weights must be a numeric array of shape (..., N)") from None
        if w.ndim < 1 or w.shape[-1] != n:
            raise ValueError(f"weights must have shape (..., {n}), got {w.shape}")
        batch = np.broadcast_shapes(batch, w.shape[:-1])
        w = np.broadcast_to(w, batch + (n,))
    return (np.broadcast_to(body, batch + (n, 3)), np.broadcast_to(cam, batch + (n, 3)), w, batch)


# ------------------------------------------------------------------ NumPy reference

def _spans_plane(S: np.ndarray) -> np.ndarray:
    tr = np.trace(S, axis1=-2, axis2=-1)
    i2 = (S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
          + S[..., 0, 0] * S[..., 2, 2] - S[..., 0, 2] * S[..., 2, 0]
          + S[..., 1, 1] * S[..., 2, 2] - S[..., 1, 2] * S[..., 2, 1])
    with np.errstate(invalid="ignore", over="ignore"):
        return (tr > 0) & (i2 > _COLLINEAR_TOL * tr * tr) & np.isfinite(tr) & np.isfinite(i2)


def cayley(g: np.ndarray) -> np.ndarray:
    """``(I + G)^-1 (I - G)`` for CRP vectors ``g (..., 3)`` -> rotations ``(..., 3, 3)``."""
    g = np.asarray(g, dtype=float)
    gg = np.sum(g * g, axis=-1)[..., None, None]
    G = skew(g)
    outer = g[..., :, None] * g[..., None, :]
    return ((1 - gg) * np.eye(3) + 2 * outer - 2 * G) / (1 + gg)


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]x`` with ``[v]x @ u == cross(v, u)``; ``v (..., 3)`` -> ``(..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _solve_frame_np(q, qc, w, f):
    """CRP solve in the body frame turned by F = diag(f); returns (|g|^2 or inf, R = R_F F)."""
    qf = q * f
    s = qc + qf  # sum vectors
    d = qc - qf  # difference vectors
    ss = np.sum(s * s, axis=-1)
    wn = w[..., None, None]
    M = np.sum(wn * (ss[..., None, None] * np.eye(3) - s[..., :, None] * s[..., None, :]), axis=-3)
    rhs = np.sum(w[..., None] * np.cross(d, s), axis=-2)
    # closed-form inverse of the symmetric normal matrix (adjugate / determinant)
    m = M
    a00 = m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] ** 2
    a01 = m[..., 0, 2] * m[..., 1, 2] - m[..., 0, 1] * m[..., 2, 2]
    a02 = m[..., 0, 1] * m[..., 1, 2] - m[..., 0, 2] * m[..., 1, 1]
    a11 = m[..., 0, 0] * m[..., 2, 2] - m[..., 0, 2] ** 2
    a12 = m[..., 0, 1] * m[..., 0, 2] - m[..., 0, 0] * m[..., 1, 2]
    a22 = m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] ** 2
    det = m[..., 0, 0] * a00 + m[..., 0, 1] * a01 + m[..., 0, 2] * a02
    trM = np.trace(M, axis1=-2, axis2=-1)
    adj = np.stack([np.stack([a00, a01, a02], -1), np.stack([a01, a11, a12], -1),
                    np.stack([a02, a12, a22], -1)], -2)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        good = (det > _SINGULAR_TOL * trM ** 3) & np.isfinite(det)
        g = np.einsum("...ij,...j->...i", adj, rhs) / np.where(good, det, np.nan)[..., None]
        gg = np.sum(g * g, axis=-1)
        good &= np.isfinite(gg)
        R = cayley(np.where(good[..., None], g, 0.0)) * f
    return np.where(good, gg, np.inf), R


def _olae_np(body, cam, w, prior=None):
    body, cam, w, batch = _broadcast(body, cam, w)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        wbad = ~np.all(np.isfinite(w) & (w >= 0), axis=-1) | (np.sum(w > 0, axis=-1) < 3)
        w = np.where(wbad[..., None], 1.0, w)
        ws = np.sum(w, axis=-1)
        cb = np.sum(w[..., None] * body, axis=-2) / ws[..., None]
        cc = np.sum(w[..., None] * cam, axis=-2) / ws[..., None]
        q = body - cb[..., None, :]
        qc = cam - cc[..., None, :]
        q = np.where(w[..., None] > 0, q, 0.0)
        qc = np.where(w[..., None] > 0, qc, 0.0)
        wo = w[..., None, None]
        B = np.sum(wo * q[..., :, None] * q[..., None, :], axis=-3)
        A = np.sum(wo * qc[..., :, None] * qc[..., None, :], axis=-3)
        ok = ~wbad & _spans_plane(B) & _spans_plane(A)
        if prior is not None:
            R0 = np.broadcast_to(np.asarray(prior, dtype=float), batch + (3, 3))
            qc = np.einsum("...ji,...nj->...ni", R0, qc)  # R0^T q'
        results = [_solve_frame_np(q, qc, w, f) for f in _FRAMES]
        gg = np.stack([r[0] for r in results], -1)
        Rs = np.stack([r[1] for r in results], -3)  # (..., 4, 3, 3)
        # body frame if |g|^2 <= 3, else the frame with the smallest |g|
        pick = np.where(gg[..., 0] <= _GG_SWITCH, 0, np.argmin(gg, axis=-1))
        best = np.take_along_axis(gg, pick[..., None], -1)[..., 0]
        R = np.take_along_axis(Rs, pick[..., None, None, None], -3)[..., 0, :, :]
        if prior is not None:
            R = R0 @ R
        t = cc - np.einsum("...ij,...j->...i", R, cb)
        ok &= np.isfinite(best) & np.all(np.isfinite(t), axis=-1)
    R = np.where(ok[..., None, None], R, np.nan)
    t = np.where(ok[..., None], t, np.nan)
    return R, t


# ------------------------------------------------------------------ public API

def olae(body_points, cam_points, weights=None, *, prior=None, backend: str = "c"):
    """OLAE pose from point pairs.

    Parameters
    ----------
    body_points, cam_points : array_like (..., N, 3), metres, N >= 3
        Body-frame points and their measured camera-frame positions; leading
        dimensions broadcast.
    weights : array_like (..., N), optional
        Non-negative relative weights (0 drops a point); default all 1.
    prior : array_like (..., 3, 3), optional
        A rough rotation to solve relative to (removes the 180 degree singularity).
    backend : "c" or "numpy"

    Returns
    -------
    R : (..., 3, 3) and t : (..., 3) with ``cam ~= R @ body + t``; NaN where the
    input was degenerate or non-finite (see :func:`olae_ok`).
    """
    if backend == "c":
        b, c = body_points, cam_points
        if (weights is None and prior is None and type(b) is np.ndarray and type(c) is np.ndarray
                and b.dtype is _F64 and c.dtype is _F64 and b.shape == c.shape and b.ndim >= 2
                and b.shape[-1] == 3 and b.shape[-2] >= 3):
            # fast path: same shapes, float64, no weights: no broadcasting work
            n = b.shape[-2]
            R, t = _core.olae(b.reshape(-1, n, 3), c.reshape(-1, n, 3), None, None)
            return R.reshape(b.shape[:-2] + (3, 3)), t.reshape(b.shape[:-2] + (3,))
    _check_backend(backend)
    if backend == "numpy":
        return _olae_np(body_points, cam_points, weights, prior)

    body, cam, w, batch = _broadcast(body_points, cam_points, weights)
    n = body.shape[-2]
    body = np.ascontiguousarray(body.reshape(-1, n, 3))
    cam = np.ascontiguousarray(cam.reshape(-1, n, 3))
    w = np.ascontiguousarray(np.asarray(w, dtype=float).reshape(-1, n)) if weights is not None else None
    R0 = None
    if prior is not None:
        R0 = np.ascontiguousarray(np.broadcast_to(np.asarray(prior, dtype=float), batch + (3, 3)).reshape(-1, 3, 3))
    R, t = _core.olae(body, cam, w, R0)
    return R.reshape(batch + (3, 3)), t.reshape(batch + (3,))


def olae_ok(R) -> np.ndarray:
    """True where an OLAE/pose result is a valid (finite) pose."""
    return np.all(np.isfinite(R), axis=(-2, -1))


class OlaeTarget:
    """Precomputed body side of a known target for :func:`olae_tailored` (ch. V.E).

    The weighted centroid, the centred points and their scatter matrix are
    computed once here; each call only touches the camera-side points.  At most
    :data:`MAX_TAILORED_POINTS` points (the C struct has no allocation).
    """

    def __init__(self, body_points, weights=None):
        P = np.asarray(body_points, dtype=float)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"body_points must have shape (N, 3), got {P.shape}")
        n = P.shape[0]
        if not 3 <= n <= MAX_TAILORED_POINTS:
            raise ValueError(f"OlaeTarget takes 3..{MAX_TAILORED_POINTS} points, got {n}")
        w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (n,):
            raise ValueError(f"weights must have shape ({n},), got {w.shape}")
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(w)) and np.all(w >= 0) and np.sum(w > 0) >= 3):
            raise ValueError("OlaeTarget: points and weights must be finite, weights >= 0, at least 3 positive")
        self.points = P.copy()
        self.weights = w.copy()
        self.n = n
        self.centroid = (w @ P) / w.sum()
        self.q = P - self.centroid
        self.B = np.einsum("n,ni,nj->ij", w, self.q, self.q)
        if not _spans_plane(self.B):
            raise ValueError("OlaeTarget: body points are coincident or collinear")
        self._blob = _core.olae_target_init(np.ascontiguousarray(P), np.ascontiguousarray(w))


def olae_tailored(target: OlaeTarget, cam_points, *, prior=None, backend: str = "c"):
    """OLAE for a precomputed :class:`OlaeTarget`: ``cam_points (..., N, 3)`` in target order.

    Same result as ``olae(target.points, cam_points, target.weights)``.
    """
    _check_backend(backend)
    if not isinstance(target, OlaeTarget):
        raise TypeError("target must be an OlaeTarget")
    cam = _as_points(cam_points, "cam_points")
    if cam.shape[-2] != target.n:
        raise ValueError(f"cam_points has {cam.shape[-2]} points, the target {target.n}")
    if backend == "numpy":
        # the reference: same algebra as olae() with the body side taken from the target
        return _olae_np(target.points, cam, target.weights, prior)
    batch = cam.shape[:-2]
    c = np.ascontiguousarray(cam.reshape(-1, target.n, 3))
    R0 = None
    if prior is not None:
        R0 = np.ascontiguousarray(np.broadcast_to(np.asarray(prior, dtype=float), batch + (3, 3)).reshape(-1, 3, 3))
    R, t = _core.olae_tailored(target._blob, c, R0)
    return R.reshape(batch + (3, 3)), t.reshape(batch + (3,))
