"""OpenCV pose solvers behind the interface of :func:`pipeline.solve.estimate_pose`, for comparison.

Every method sees the same input as ``estimate_pose``: bearings of the
target's emitters (NaN row or ``visible=False``: not seen), turned into
normalised image coordinates ``x = b_xy / b_z`` with ``K = I`` and no
distortion, so lens models play no part in a comparison.  Bearings with
``b_z <= 0`` cannot be expressed that way and count as not seen.

Methods (``cv2.solvePnP`` flags):

- ``"ap3p"``, ``"p3p"``: exactly 4 points (OpenCV's requirement).  With more
  seen emitters, the 4 whose image quadrilateral has the largest smallest
  corner triangle are used (a well-spread, non-degenerate 4-point set).
- ``"ippe_square"``: the 4 corners of a square face of the target, all seen,
  in the order OpenCV documents for ``SOLVEPNP_IPPE_SQUARE``:
  ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)`` in a face
  frame (see :func:`square_faces`); not ok if no square face is fully seen.
- ``"sqpnp"``, ``"iterative"``, ``"epnp"``: all seen emitters (``iterative``
  needs 4 coplanar or 6 general points; OpenCV errors become ``ok=False``).

Result: a :class:`pipeline.solve.PoseResult` (``triple`` -1, ``n_candidates``
1 where ok), with the same angular residuals as ``estimate_pose``.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .solve import PoseResult

METHODS = ("ap3p", "p3p", "ippe_square", "sqpnp", "iterative", "epnp")


@dataclass(frozen=True)
class SquareFace:
    """A square of 4 emitters: ``indices`` in OpenCV's IPPE_SQUARE order, side ``s``.

    ``X_body = R_body_face @ X_face + t_body_face`` where the face frame has
    the corners at ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)``.
    """

    indices: tuple[int, int, int, int]
    s: float
    R_body_face: np.ndarray
    t_body_face: np.ndarray

    @property
    def face_points(self) -> np.ndarray:
        h = self.s / 2
        return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)


def square_faces(target, tol: float = 1e-9) -> list[SquareFace]:
    """Every square of 4 emitters of ``target`` (from its square right-angle triples), deduplicated."""
    cache = target.__dict__.get("_orthopose_square_faces")
    if cache is not None:
        return cache
    P = target.positions
    out, seen = [], set()
    for tr in target.triples:
        if not tr.is_square:
            continue
        i, j, k = tr.indices
        q = P[i] + P[k] - P[j]
        d = np.linalg.norm(P - q, axis=1)
        ell = int(np.argmin(d))
        if d[ell] > tol * max(1.0, tr.a) or ell in (i, j, k):
            continue
        key = frozenset((i, j, k, ell))
        if key in seen:
            continue
        seen.add(key)
        ex = tr.R_body_canon[:, 0]
        ey = tr.R_body_canon[:, 1]
        R = np.column_stack([ex, ey, np.cross(ex, ey)])
        c = (P[i] + P[k]) / 2
        # face coordinates: i = (-h,-h), j = (h,-h), k = (h,h), l = (-h,h) -> OpenCV order l, k, j, i
        out.append(SquareFace((ell, k, j, i), float(tr.a), R, c))
    target.__dict__["_orthopose_square_faces"] = out
    return out


def _cross2(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


_TRIS4 = np.array(list(itertools.combinations(range(4), 3)))


def _pick4(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The 4 of the points ``x[idx]`` whose smallest corner triangle is largest."""
    if len(idx) <= 4:
        return idx
    combs = np.array(list(itertools.combinations(range(len(idx)), 4)))
    p = x[idx[combs]]  # (C, 4, 2)
    a, b, c = p[:, _TRIS4[:, 0]], p[:, _TRIS4[:, 1]], p[:, _TRIS4[:, 2]]
    sc = np.abs(_cross2(b - a, c - a)).min(axis=1)
    return idx[combs[int(np.argmax(sc))]]


def _rodrigues(rvec):
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))[0]


def _solve_one(cv2, P, b, seen, method, faces):
    x = np.zeros((len(P), 2))
    ok_z = b[:, 2] > 0
    seen = seen & ok_z
    x[seen] = b[seen, :2] / b[seen, 2:3]
    idx = np.flatnonzero(seen)
    K = np.eye(3)
    if method in ("ap3p", "p3p"):
        if len(idx) < 4:
            return None
        use = _pick4(x, idx)
        flag = cv2.SOLVEPNP_AP3P if method == "ap3p" else cv2.SOLVEPNP_P3P
        obj, img, Rb, tb = P[use], x[use], np.eye(3), np.zeros(3)
    elif method == "ippe_square":
        cand = [f for f in faces if all(seen[list(f.indices)])]
        if not cand:
            return None

        def area(f):
            p = x[list(f.indices)]
            return abs(_cross2(p[2] - p[0], p[3] - p[1]))

        f = max(cand, key=area)
        flag = cv2.SOLVEPNP_IPPE_SQUARE
        obj, img, Rb, tb = f.face_points, x[list(f.indices)], f.R_body_face, f.t_body_face
    else:
        if len(idx) < 4:
            return None
        flag = {"sqpnp": cv2.SOLVEPNP_SQPNP, "iterative": cv2.SOLVEPNP_ITERATIVE, "epnp": cv2.SOLVEPNP_EPNP}[method]
        obj, img, Rb, tb = P[idx], x[idx], np.eye(3), np.zeros(3)
    try:
        ret, rvec, tvec = cv2.solvePnP(np.ascontiguousarray(obj, dtype=np.float64).reshape(-1, 1, 3),
                                       np.ascontiguousarray(img, dtype=np.float64).reshape(-1, 1, 2), K, None,
                                       flags=flag)
    except cv2.error:
        return None
    if not ret:
        return None
    Rf = _rodrigues(rvec)
    tf = np.asarray(tvec, dtype=float).ravel()
    # solver frame -> body: X_obj = Rb^T (X_body - tb)
    R = Rf @ Rb.T
    t = tf - R @ tb
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None
    return R, t


def opencv_pose(bearings, target, method: str = "ap3p", visible=None) -> PoseResult:
    """Pose of ``target`` by an OpenCV solver from the same inputs as ``estimate_pose``.

    bearings (..., N, 3), visible (..., N) bool or None; ``method`` one of
    :data:`METHODS`.  Returns a :class:`~pipeline.solve.PoseResult`.
    """
    import cv2

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    P = target.positions
    n = len(P)
    f = np.asarray(bearings, dtype=float)
    if f.ndim < 2 or f.shape[-2:] != (n, 3):
        raise ValueError(f"bearings must have shape (..., {n}, 3) for target {target.name!r}, got {f.shape}")
    batch = f.shape[:-2]
    vis = np.ones(batch + (n,), dtype=bool) if visible is None else np.broadcast_to(np.asarray(visible, bool), batch + (n,))
    F = f.reshape(-1, n, 3)
    V = vis.reshape(-1, n)
    M = F.shape[0]
    faces = square_faces(target) if method == "ippe_square" else []
    R = np.full((M, 3, 3), np.nan)
    t = np.full((M, 3), np.nan)
    ok = np.zeros(M, bool)
    res = np.full(M, np.nan)
    resv = np.full((M, n), np.nan)
    for m in range(M):
        b = F[m]
        with np.errstate(invalid="ignore", divide="ignore"):
            nn = np.linalg.norm(b, axis=1)
            seen = V[m] & np.all(np.isfinite(b), axis=1) & (nn > 1e-12)
            b = np.where(seen[:, None], b / np.where(nn > 0, nn, 1)[:, None], 0.0)
        out = _solve_one(cv2, P, b, seen, method, faces)
        if out is None:
            continue
        R[m], t[m] = out
        ok[m] = True
        X = P[seen] @ R[m].T + t[m]
        e = np.arctan2(np.linalg.norm(np.cross(b[seen], X), axis=-1), np.sum(b[seen] * X, axis=-1))
        resv[m, seen] = e
        res[m] = np.sqrt(np.mean(e * e))
    return PoseResult(R.reshape(batch + (3, 3)), t.reshape(batch + (3,)), ok.reshape(batch),
                      np.full(batch + (3,), -1, np.intc), ok.astype(np.intc).reshape(batch), res.reshape(batch),
                      resv.reshape(batch + (n,)))
