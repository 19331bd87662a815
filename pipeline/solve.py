"""The pose stage: labelled bearings of a known target -> pose ``(R, t)``.

``X_cam = R @ X_body + t``.  Per frame (thesis ch. IV-V, issue #2 item 6):

1. **Seen emitters.**  Emitter ``i`` counts as seen when ``visible[i]`` is True
   (or ``visible`` is None) and its bearing row has no NaN (a NaN row is the
   documented "not seen" marker).  A seen row that is infinite or of norm
   below 1e-12 makes the whole frame fail (corrupt data is never dropped
   silently).  Bearings need not be unit: they are normalised.  Fewer than 4
   seen emitters: the frame fails.
2. **Triple choice.**  Among the target's right-angle triples ``(i, j, k)``
   (``target.triples``, right angle at ``j``) with all three emitters seen, the
   one with the largest ``|(b_j - b_i) x (b_k - b_i)|`` goes first: twice the
   area of the bearing triangle on the unit sphere, large when the corner is
   seen wide open and far from degenerate (collinear bearings give 0).  If its
   P3P gives no candidate the next best is tried (at most 3 triples).  If no
   right-angle triple is seen at all (4 alternate vertices of a box), the
   general Kneip P3P runs on the seen triple of largest bearing-triangle area.
3. **Tailored P3P** (``kneip_square`` when ``a == b``, ``kneip_orthogonal``
   otherwise), each candidate mapped to the body frame through the triple's
   precomputed canonical->body transform.
4. **Disambiguation.**  The candidate with the smallest sum, over the other
   seen emitters, of the squared chord ``|b_i - unit(R P_i + t)|^2`` (the
   angular error; ``2 - 2 cos``) is kept (and re-orthonormalised: P3P on
   near-degenerate input can return a rotation off by ~1e-5).
5. **OLAE** (ch. V.A generalised to every seen emitter): each seen emitter is
   placed along its measured bearing at the depth nearest the P3P prediction,
   ``p'_i = (X_i . b_i) b_i``, and OLAE fits ``(R, t)`` to all of them, solved
   relative to the P3P rotation (so the CRP 180-degree singularity never arises).
   One pass by default (``olae_passes=2``: a second pass places the points
   from the first pass's pose, whose ``t`` is then refitted as below).
5b. **Object-space Newton step** (``newton_step=True``, the default): one
   Gauss-Newton step on the object-space error
   ``sum |(I - b_i b_i^T)(R P_i + t)|^2`` (Lu, Hager & Mjolsness 2000).  Its
   residual is linear in ``t`` and, to first order, in a small rotation ``w``
   about the target centroid, so the step is one linear least-squares solve:
   ``t`` eliminated through ``A = sum (I - b b^T)``, a 3x3 system for ``w``,
   ``R <- Cayley(w / 2) R``; formed in a frame whose third axis is the mean
   bearing (``1 - z^2`` as ``x^2 + y^2``: a small far target keeps its depth
   accuracy).  Repeating OLAE hand-off passes (place, OLAE, refit ``t``)
   converges to the same minimum only linearly: over the noise study of
   ``orthopose bench`` (7200 cases, median SPEED score) one pass 0.021, two
   0.016, twenty 0.0091, one pass + this step 0.0091 (Gauss-Newton 0.0087), at
   the cost of about one extra pass.  With ``newton_step=False`` the
   translation is refitted for OLAE's rotation instead: the ``t`` minimising
   the same error for fixed ``R`` (closed form, 3x3); OLAE ties ``t`` to the
   centroid of the P3P-placed points (ch. V.H, Fig. 21), the refit gives the
   bearings' own best ``t``.  The refit is also the fallback if the step's
   system is singular.
6. **Gauss-Newton** (``gauss_newton=True``): the ch. V.H optimal estimate,
   least squares on the tangent-plane bearing error ``(b_i x X_i) / (b_i . X_i)``
   (tangent of the angular error) over every seen emitter, at most 10 steps,
   each kept only if it lowers the cost.
7. **Diagnostics**: the angle between each seen bearing and ``R P_i + t`` and
   their RMS.

Failure (too few seen, no candidate, corrupt input): ``ok`` False, pose and
residuals NaN, ``triple`` -1.

``backend="c"`` runs ``op_estimate_pose`` (``pipeline/core/pose.c``) looping
over the batch in C; ``backend="numpy"`` is the readable per-frame reference
below, which agrees with it to 1e-9.  A float64 bearings array and a bool
``visible`` array of the batch shape, both C-contiguous, reach the C loop
without a copy (anything else is converted first).  The per-target C struct (positions,
triples, P3P geometry) is built once per :class:`~pipeline.target.Target`
and cached on it, so treat a target as immutable once it has been used here.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from . import _core
from .olae import olae

_F64 = np.dtype(np.float64)
_BOOL = np.dtype(bool)

#: constants of the C pose stage (OP_POSE_MAX_POINTS, _MAX_TRIPLES, _TRIPLE_TRIES, _GN_MAX_ITER)
MAX_POINTS = 16
MAX_TRIPLES = 64
TRIPLE_TRIES = 3
GN_MAX_ITER = 10
#: default OLAE hand-off passes (step 5)
OLAE_PASSES = 1
#: flags of op_estimate_pose (pose.h): OP_POSE_GAUSS_NEWTON, OP_POSE_TWO_PASSES, OP_POSE_NO_NEWTON
_FLAG_GN, _FLAG_TWO_PASSES, _FLAG_NO_NEWTON = 1, 2, 4
_NEWTON_SINGULAR_TOL = 1e-18  # POSE_NEWTON_SINGULAR_TOL: the step's 3x3 system det <= this * trace^3 is singular
_MIN_NORM = 1e-12
_GN_COST_SLACK = 1e-9  # a step is kept unless it raises the cost by more than rounding
_GN_STEP2_TOL = 1e-24  # converged: squared step (rad^2 + m^2 / (1 + |t|^2))


@dataclass(slots=True)
class PoseResult:
    """Result of :func:`estimate_pose`, batch-first (``...`` = the bearings' batch shape).

    R (..., 3, 3), t (..., 3): ``X_cam = R @ X_body + t``, NaN where not ok;
    ok (...) bool; triple (..., 3) int emitter indices used by P3P (-1 if none);
    n_candidates (...) int P3P candidates of that triple; residual_rad (...) RMS
    angular residual over seen emitters; residuals_rad (..., N) per emitter, NaN
    where not seen.
    """

    R: np.ndarray
    t: np.ndarray
    ok: np.ndarray
    triple: np.ndarray
    n_candidates: np.ndarray
    residual_rad: np.ndarray
    residuals_rad: np.ndarray


def _target_blob(target) -> bytes:
    d = target.__dict__
    blob = d.get("_orthopose_pose_blob")
    if blob is None:
        P = np.ascontiguousarray(target.positions, dtype=float)
        _check_target(target, P)
        tr = target.triples[:MAX_TRIPLES]
        ijk = np.array([t.indices for t in tr], dtype=np.intc).reshape(-1, 3)
        a = np.array([t.a for t in tr], dtype=float)
        b = np.array([t.b for t in tr], dtype=float)
        Rbc = np.array([t.R_body_canon for t in tr], dtype=float).reshape(-1, 3, 3)
        tbc = np.array([t.t_body_canon for t in tr], dtype=float).reshape(-1, 3)
        blob = _core.pose_target_init(P, ijk, a, b, np.ascontiguousarray(Rbc), np.ascontiguousarray(tbc))
        d["_orthopose_pose_blob"] = blob
    return blob


def _check_target(target, P) -> None:
    n = P.shape[0]
    if not 4 <= n <= MAX_POINTS:
        raise ValueError(f"target {target.name!r}: the pose stage takes 4..{MAX_POINTS} emitters, it has {n}")
    if not target.triples:
        raise ValueError(f"target {target.name!r} has no right-angle triple of emitters; the tailored P3P needs one")


def estimate_pose(bearings, target, visible=None, *, gauss_newton: bool = False, olae_passes: int = OLAE_PASSES,
                  newton_step: bool = True, backend: str = "c") -> PoseResult:
    """Pose of ``target`` from labelled bearings.

    Parameters
    ----------
    bearings : array_like (..., N, 3)
        Camera-frame bearing of each of the target's N emitters, in target
        order; a row with NaN means "not seen".  Need not be unit length.
    target : pipeline.target.Target
        4..16 emitters with at least one right-angle triple.
    visible : array_like of bool (..., N), optional
        False marks an emitter as not seen (broadcast against the batch).
    gauss_newton : bool
        Finish with Gauss-Newton on the bearing error (slower, optimal).
    olae_passes : 1 or 2
        OLAE hand-off passes (step 5).  1 (default); 2 places the points a
        second time from the refined pose (a little more accurate, about 20 %
        slower).
    newton_step : bool
        Finish step 5 with one Gauss-Newton step on the object-space error
        (default; about half the median error of OLAE alone under noise).
        False: OLAE's rotation with the refitted translation, about 20 %
        faster (``olae_passes=2, newton_step=False`` is the pipeline of
        orthopose <= 0.1.0).
    backend : "c" or "numpy"

    Returns
    -------
    PoseResult
    """
    flags = _FLAG_GN if gauss_newton else 0
    if isinstance(olae_passes, bool) or olae_passes not in (1, 2):
        raise ValueError(f"olae_passes must be 1 or 2, got {olae_passes!r}")
    if olae_passes == 2:
        flags |= _FLAG_TWO_PASSES
    if newton_step is not True:
        if newton_step is not False:
            raise ValueError(f"newton_step must be True or False, got {newton_step!r}")
        flags |= _FLAG_NO_NEWTON
    if backend == "c":
        blob = target.__dict__.get("_orthopose_pose_blob")
        if blob is None:
            blob = _target_blob(target)
        f = bearings
        if type(f) is not np.ndarray or f.dtype is not _F64:
            f = _as_bearings(f)
        vis = visible
        # fast path: a bool array of exactly the batch shape goes to the binding as it is (used in place
        # when C-contiguous); anything else is checked, broadcast and cast here
        if vis is not None and not (type(vis) is np.ndarray and vis.dtype is _BOOL and vis.shape == f.shape[:-1]):
            if f.ndim < 2:
                raise ValueError(f"bearings must have shape (..., {len(target.emitters)}, 3), got {f.shape}")
            vis = _as_visible(vis, f.shape[:-1])
        try:
            return PoseResult(*_core.estimate_pose(blob, f, vis, flags))
        except ValueError:  # the binding checks shapes; say it in the caller's terms
            raise ValueError(f"bearings must have shape (..., {len(target.emitters)}, 3) for target "
                             f"{target.name!r}, got {f.shape}") from None
    if backend == "numpy":
        return _estimate_pose_np(bearings, target, visible, gauss_newton, olae_passes, newton_step)
    raise ValueError(f"backend must be 'c' or 'numpy', got {backend!r}")


def _as_bearings(x) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise TypeError(f"bearings must be a numeric array of shape (..., N, 3), got dtype {a.dtype}")
    if np.iscomplexobj(a):
        raise TypeError("bearings must be real")
    return np.ascontiguousarray(a, dtype=np.float64)


def _as_visible(visible, shape) -> np.ndarray:
    v = np.asarray(visible)
    if v.dtype.kind not in "biu":
        raise TypeError(f"visible must be a bool array broadcastable to {shape}, got dtype {v.dtype}")
    if v.shape != shape:
        try:
            v = np.broadcast_to(v, shape)
        except ValueError:
            raise ValueError(f"visible has shape {v.shape}, not broadcastable to {shape}") from None
    if v.dtype.kind != "b":
        v = v != 0
    return np.ascontiguousarray(v)


# ------------------------------------------------------------------ NumPy reference

def _estimate_pose_np(bearings, target, visible, gauss_newton, passes=OLAE_PASSES, newton=True) -> PoseResult:
    P = np.asarray(target.positions, dtype=float)
    _check_target(target, P)
    n = P.shape[0]
    f = _as_bearings(bearings)
    if f.ndim < 2 or f.shape[-1] != 3 or f.shape[-2] != n:
        raise ValueError(f"bearings must have shape (..., {n}, 3) for target {target.name!r}, got {f.shape}")
    batch = f.shape[:-2]
    vis = np.ones(batch + (n,), dtype=bool) if visible is None else _as_visible(visible, batch + (n,)).astype(bool)
    triples = target.triples[:MAX_TRIPLES]
    F = f.reshape(-1, n, 3)
    V = vis.reshape(-1, n)
    M = F.shape[0]
    R = np.full((M, 3, 3), np.nan)
    t = np.full((M, 3), np.nan)
    ok = np.zeros(M, dtype=bool)
    tri = np.full((M, 3), -1, dtype=np.intc)
    ncand = np.zeros(M, dtype=np.intc)
    res = np.full(M, np.nan)
    resv = np.full((M, n), np.nan)
    for m in range(M):
        out = _pose_one_np(P, triples, F[m], V[m], gauss_newton, passes, newton)
        if out is not None:
            R[m], t[m], tri[m], ncand[m], res[m], resv[m] = out
            ok[m] = True
        elif out is None:
            ncand[m] = _pose_one_np.last_ncand
    return PoseResult(R.reshape(batch + (3, 3)), t.reshape(batch + (3,)), ok.reshape(batch), tri.reshape(batch + (3,)),
                      ncand.reshape(batch), res.reshape(batch), resv.reshape(batch + (n,)))


def _pose_one_np(P, triples, f, vis, gauss_newton, passes=OLAE_PASSES, newton=True):
    from . import p3p

    _pose_one_np.last_ncand = 0
    n = len(P)
    seen = np.zeros(n, dtype=bool)
    b = np.zeros((n, 3))
    for i in range(n):
        if not vis[i] or np.any(np.isnan(f[i])):
            continue
        nn = np.linalg.norm(f[i])
        if not (nn >= _MIN_NORM) or not np.isfinite(nn):
            return None
        b[i] = f[i] / nn
        seen[i] = True
    if seen.sum() < 4:
        return None
    # triple choice: largest bearing-triangle area first (stable on ties)
    scored = []
    for m, tr in enumerate(triples):
        i, j, k = tr.indices
        if seen[i] and seen[j] and seen[k]:
            c = np.cross(b[j] - b[i], b[k] - b[i])
            scored.append((-float(c @ c), m))
    scored.sort(key=lambda x: x[0])  # stable: equal scores keep target order
    best = None
    for _, m in scored[:TRIPLE_TRIES]:
        tr = triples[m]
        f9 = b[list(tr.indices)]
        if abs(tr.a - tr.b) <= 1e-12 * abs(tr.a):
            Rc, tc, ns = p3p.kneip_square(f9, tr.a, backend="numpy")
        else:
            Rc, tc, ns = p3p.kneip_orthogonal(f9, tr.a, tr.b, backend="numpy")
        ns = int(ns)
        if ns <= 0:
            continue
        others = [i for i in range(n) if seen[i] and i not in tr.indices]
        best_sc = np.inf
        for s in range(ns):
            Rb = Rc[s] @ tr.R_body_canon.T
            tb = tc[s] - Rb @ tr.t_body_canon
            if not (np.all(np.isfinite(Rb)) and np.all(np.isfinite(tb))):
                continue
            X = P[others] @ Rb.T + tb
            sc = float(np.sum(_chord2(b[others], X)))
            if sc < best_sc:
                best_sc, best = sc, (Rb, tb)
        if best is not None:
            used, ncand = tr.indices, ns
            break
    if best is None and not scored:
        # no right-angle triple seen (e.g. 4 alternate vertices of a box): general Kneip P3P
        # on the seen triple with the largest bearing-triangle area, in the body frame
        gbest = None
        idx = np.flatnonzero(seen)
        for i, j, k in itertools.combinations(idx, 3):
            c = np.cross(b[j] - b[i], b[k] - b[i])
            sc = float(c @ c)
            if gbest is None or sc > gbest[0]:
                gbest = (sc, (int(i), int(j), int(k)))
        ids = gbest[1]
        Rc, tc, ns = p3p.kneip(b[list(ids)], P[list(ids)], backend="numpy")
        ns = int(ns)
        others = [i for i in range(n) if seen[i] and i not in ids]
        best_sc = np.inf
        for s in range(ns):
            if not (np.all(np.isfinite(Rc[s])) and np.all(np.isfinite(tc[s]))):
                continue
            X = P[others] @ Rc[s].T + tc[s]
            sc = float(np.sum(_chord2(b[others], X)))
            if sc < best_sc:
                best_sc, best = sc, (Rc[s], tc[s])
        if best is not None:
            used, ncand = ids, ns
    if best is None:
        return None
    _pose_one_np.last_ncand = ncand
    R0, t0 = best
    R0 = _orthonormalize(R0)
    # OLAE inputs: each seen emitter along its bearing at the depth nearest the P3P prediction
    idx = np.flatnonzero(seen)
    R, t = R0, t0
    for p in range(passes):
        X = P[idx] @ R.T + t
        r = np.sum(X * b[idx], axis=-1)
        pc = r[:, None] * b[idx]
        R, t = olae(P[idx], pc, prior=R, backend="numpy")
        if not np.all(np.isfinite(R)):
            return None
        if not (newton and p == passes - 1):  # before the Newton step a refit is redundant
            t = _refit_translation_np(P[idx], b[idx], R, t)
    if newton:
        step = _newton_step_np(P[idx], b[idx], R, t)
        if step is None:
            t = _refit_translation_np(P[idx], b[idx], R, t)
        else:
            R, t = step
    if gauss_newton:
        R, t = _gauss_newton_np(P[idx], b[idx], R, t)
    X = P[idx] @ R.T + t
    e = np.arctan2(np.linalg.norm(np.cross(b[idx], X), axis=-1), np.sum(b[idx] * X, axis=-1))
    resv = np.full(n, np.nan)
    resv[idx] = e
    rms = float(np.sqrt(np.mean(e * e)))
    if not np.isfinite(rms):
        return None
    return R, t, np.array(used), ncand, rms, resv


_pose_one_np.last_ncand = 0


def _bearing_frame_np(b):
    """Frame E (rows e1, e2, e3; e3 along the mean bearing), the bearings in it (x, y, z), s2 = x^2 + y^2
    (= 1 - z^2 without cancellation) and A = sum (I - b b^T) in E; None if A is singular."""
    m = b.sum(axis=0)
    if not np.linalg.norm(m) > 0:
        return None
    e3 = m / np.linalg.norm(m)
    a = np.abs(e3)
    k = 0 if (a[0] <= a[1] and a[0] <= a[2]) else (1 if a[1] <= a[2] else 2)
    e1 = np.eye(3)[k] - e3[k] * e3
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e3, e1)
    E = np.stack([e1, e2, e3])  # rows
    bp = b @ E.T
    x, y, z = bp.T
    s2 = x * x + y * y
    A = np.array([[np.sum(1 - x * x), -np.sum(x * y), -np.sum(x * z)],
                  [-np.sum(x * y), np.sum(1 - y * y), -np.sum(y * z)],
                  [-np.sum(x * z), -np.sum(y * z), np.sum(s2)]])
    if not np.linalg.det(A) > 1e-15 * np.trace(A) ** 3:
        return None
    return E, bp, s2, A


def _refit_translation_np(P, b, R, t):
    """t minimising sum |(I - b b^T)(R P_i + t)|^2 (object-space error) for fixed R; t kept if singular.

    Solved in a frame whose third axis is the mean bearing, where ``1 - z^2`` is
    formed as ``x^2 + y^2`` (no cancellation for a small, far target).
    """
    fr = _bearing_frame_np(b)
    if fr is None:
        return t
    E, bp, s2, A = fr
    x, y, z = bp.T
    Yp = (P @ R.T) @ E.T
    bY = np.sum(bp * Yp, axis=1)
    rhs = -np.array([np.sum(Yp[:, 0] - x * bY), np.sum(Yp[:, 1] - y * bY),
                     np.sum(Yp[:, 2] * s2 - z * (x * Yp[:, 0] + y * Yp[:, 1]))])
    tn = E.T @ np.linalg.solve(A, rhs)
    return tn if np.all(np.isfinite(tn)) else t


def _cayley_half(w):
    """Rotation by about |w| about w: Cayley of g = w / 2, ((1 - g.g) I + 2 g g^T + 2 [g]x) / (1 + g.g)."""
    g = 0.5 * w
    gg = float(g @ g)
    G = np.array([[0, -g[2], g[1]], [g[2], 0, -g[0]], [-g[1], g[0], 0]])
    return ((1 - gg) * np.eye(3) + 2 * np.outer(g, g) + 2 * G) / (1 + gg)


def _newton_step_np(P, b, R, t):
    """One Gauss-Newton step on sum |(I - b b^T)(R P_i + t)|^2; (R, t), or None if singular (C: newton_step).

    X_i = Y_i + T with Y_i = R q_i (q centred), T = R cb + t; linearised in a rotation w about the centroid
    and in dT: r_i = (I - b b^T)(X_i - [Y_i]x w + dT).  Normal equations with H_ww = sum |Y|^2 I - Y Y^T - c c^T
    (c = b x Y), H_wT = sum c b^T, H_TT = A, gradient (sum Y x e, sum e), e = (I - b b^T) X; dT eliminated.
    """
    fr = _bearing_frame_np(b)
    if fr is None:
        return None
    E, bp, s2, A = fr
    x, y, z = bp.T
    cb = P.mean(axis=0)
    q = P - cb
    Tc = R @ cb + t
    T = E @ Tc
    Y = q @ (E @ R).T
    X = Y + T
    xy = x * X[:, 0] + y * X[:, 1]
    dd = xy + z * X[:, 2]
    e = np.stack([X[:, 0] - x * dd, X[:, 1] - y * dd, X[:, 2] * s2 - z * xy], axis=1)
    c = np.cross(bp, Y)
    gT = e.sum(axis=0)
    gw = np.cross(Y, e).sum(axis=0)
    K = c.T @ bp
    syy = Y.T @ Y
    Hww = np.trace(syy) * np.eye(3) - syy - c.T @ c
    Ainv = np.linalg.inv(A)
    Z = Ainv @ K.T
    zg = Ainv @ gT
    S = Hww - K @ Z
    rhs = -gw + K @ zg
    if not np.linalg.det(S) > _NEWTON_SINGULAR_TOL * np.trace(S) ** 3:
        return None
    w = np.linalg.solve(S, rhs)
    d = -(zg + Z @ w)
    Rn = _cayley_half(E.T @ w) @ R
    tn = Tc + E.T @ d - Rn @ cb
    if not (np.all(np.isfinite(Rn)) and np.all(np.isfinite(tn))):
        return None
    return Rn, tn


def _orthonormalize(R):
    """Gram-Schmidt on the rows (row 2 = row 0 x row 1), as the C core does with the P3P candidate."""
    r0 = R[0] / np.sqrt(R[0] @ R[0])
    r1 = R[1] - (R[1] @ r0) * r0
    r1 = r1 / np.sqrt(r1 @ r1)
    return np.stack([r0, r1, np.cross(r0, r1)])


def _chord2(b, X):
    nx = np.linalg.norm(X, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sum(b * X, axis=-1) / nx
    return np.where((nx > 0) & np.isfinite(nx), 2.0 - 2.0 * d, 4.0)


def _gn_cost(P, b, R, t):
    X = P @ R.T + t
    z = np.sum(b * X, axis=-1)
    if not np.all(z > 0):
        return np.inf
    c = np.cross(b, X)
    return float(np.sum(np.sum(c * c, axis=-1) / (z * z)))


def _expm_so3(w):
    th2 = float(w @ w)
    th = np.sqrt(th2)
    if th < 1e-8:
        s, c = 1 - th2 / 6, 0.5 - th2 / 24
    else:
        s, c = np.sin(th) / th, (1 - np.cos(th)) / th2
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return np.eye(3) + s * W + c * (W @ W)


def _gauss_newton_np(P, b, R, t):
    """Gauss-Newton on r_i = (b_i x X_i) / (b_i . X_i), X_i = R P_i + t; R <- exp([w]x) R, t <- t + dt.

    r_i lies in the plane normal to b_i; the C core writes it in a tangent frame (u_i, v_i) of that plane,
    two rows per point instead of three: the same cost, normal equations and steps up to rounding.
    """
    cost = _gn_cost(P, b, R, t)
    for _ in range(GN_MAX_ITER):
        if not np.isfinite(cost):
            break
        JtJ = np.zeros((6, 6))
        Jtr = np.zeros(6)
        for Pi, bi in zip(P, b):
            Y = R @ Pi
            X = Y + t
            z = bi @ X
            res = np.cross(bi, X) / z
            Bx = np.array([[0, -bi[2], bi[1]], [bi[2], 0, -bi[0]], [-bi[1], bi[0], 0]])
            D = (Bx - np.outer(res, bi)) / z
            Yx = np.array([[0, -Y[2], Y[1]], [Y[2], 0, -Y[0]], [-Y[1], Y[0], 0]])
            J = np.hstack([-D @ Yx, D])
            JtJ += J.T @ J
            Jtr += J.T @ res
        try:
            L = np.linalg.cholesky(JtJ)
        except np.linalg.LinAlgError:
            break
        dx = np.linalg.solve(L.T, np.linalg.solve(L, -Jtr))
        Rn = _expm_so3(dx[:3]) @ R
        tn = t + dx[3:]
        newcost = _gn_cost(P, b, Rn, tn)
        if not newcost <= cost * (1 + _GN_COST_SLACK):
            break
        R, t, cost = Rn, tn, newcost
        if float(dx[:3] @ dx[:3]) + float(dx[3:] @ dx[3:]) / (1 + float(t @ t)) < _GN_STEP2_TOL:
            break
    return R, t
