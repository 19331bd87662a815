"""Calibration from detected board views: OpenCV's solvers, per-view errors,
outlier-view rejection and the covariance of the intrinsics.

Models: ``plumb_bob`` (fx fy cx cy k1 k2 p1 p2 k3, ``cv2.calibrateCameraExtended``),
``rational`` (+ k4 k5 k6, ``CALIB_RATIONAL_MODEL``) and ``fisheye``
(fx fy cx cy k1..k4, ``cv2.fisheye.calibrate``, skew fixed at 0).

Per-view RMS: sqrt(mean over the view's corners of |reprojection residual|^2), px.

Outlier rule (documented, reported): after each calibration let m be the
median per-view RMS; while the worst view's RMS exceeds
``max(factor * m, m + margin)`` (defaults 3 and 0.2 px) and dropping it leaves
at least the model's minimum number of views, drop that one view and
calibrate again.  One view at a time, worst first, so a single bad view cannot
drag good ones out with it.  Then single corners with a residual above
``max(5 x median corner residual, 0.25 px)`` are dropped (a view left with
fewer than 6 corners is rejected) and the loop runs again, at most 3 times.

1-sigma of every intrinsic: the Gauss-Newton covariance at the optimum,
``sigma^2 (J^T J)^-1`` with ``sigma^2 = sum r^2 / (2N - P)`` over all
corners and all P parameters (intrinsics plus 6 per view), its intrinsic block
taken by the Schur complement of the per-view pose blocks (so it includes the
pose uncertainty).  J comes from ``cv2.projectPoints``' analytic Jacobian.
This is what OpenCV computes for ``stdDeviationsIntrinsics``; OpenCV's own
figures are reported beside (plumb_bob and rational).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import UserError

PARAM_NAMES = {
    "plumb_bob": ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"],
    "rational": ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"],
    "fisheye": ["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"],
}
# fewest usable views each model is calibrated from (a planar view gives 2
# constraints on the pinhole part; distortion needs spread on top)
MIN_VIEWS = {"plumb_bob": 3, "rational": 5, "fisheye": 3}


@dataclass
class CalibResult:
    camera: Camera
    model: str
    rms: float  # over all corners of the used views, px
    views: list  # indices (into the detections given) of the views used
    per_view_rms: np.ndarray  # (len(views),)
    rvecs: np.ndarray  # (len(views), 3)
    tvecs: np.ndarray  # (len(views), 3)
    residuals: list  # per used view (n, 2): detected - reprojected, px
    cov: np.ndarray  # intrinsic covariance, PARAM_NAMES[model] order
    std: dict  # name -> 1-sigma
    std_opencv: dict | None  # OpenCV's stdDeviationsIntrinsics (pinhole models)
    sigma_px: float  # residual standard deviation estimate used for cov
    rejected: list = field(default_factory=list)  # dicts: index, rms, threshold, median, reason
    rounds: list = field(default_factory=list)  # per calibration round: n_views, rms, median, worst
    points: list = field(default_factory=list)  # per used view: the image points kept (n, 2)
    dropped_corners: dict = field(default_factory=dict)  # detection index -> corners dropped as outliers


def theta_of(cam: Camera) -> np.ndarray:
    return np.concatenate([[cam.fx, cam.fy, cam.cx, cam.cy], cam.dist])


def camera_of(theta: np.ndarray, like: Camera) -> Camera:
    K = np.array([[theta[0], 0, theta[2]], [0, theta[1], theta[3]], [0, 0, 1.0]])
    return Camera(K, np.asarray(theta[4:], float), like.width, like.height, model=like.model)


def _crit(n=200):
    import cv2

    return (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, n, 1e-12)


def _solve(obj, img, size, model):
    """One OpenCV calibration.  Returns (K, dist, rvecs, tvecs, std_opencv or None)."""
    import cv2

    try:
        if model == "fisheye":
            o = [np.ascontiguousarray(p.reshape(-1, 1, 3), dtype=np.float64) for p in obj]
            q = [np.ascontiguousarray(p.reshape(-1, 1, 2), dtype=np.float64) for p in img]
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            _, K, D, rv, tv = cv2.fisheye.calibrate(o, q, size, np.eye(3), np.zeros(4), flags=flags,
                                                    criteria=_crit())
            return K, D.ravel()[:4], np.array(rv).reshape(-1, 3), np.array(tv).reshape(-1, 3), None
        o = [np.ascontiguousarray(p, dtype=np.float32) for p in obj]
        q = [np.ascontiguousarray(p, dtype=np.float32) for p in img]
        flags = cv2.CALIB_RATIONAL_MODEL if model == "rational" else 0
        n = 8 if model == "rational" else 5
        out = cv2.calibrateCameraExtended(o, q, size, None, None, flags=flags, criteria=_crit())
        _, K, D, rv, tv, sdi, _sde, _pve = out
        return K, D.ravel()[:n], np.array(rv).reshape(-1, 3), np.array(tv).reshape(-1, 3), sdi.ravel()[:4 + n]
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "failed"
        raise UserError(f"OpenCV calibration ({model}) failed: {msg}; the views may be too few, too similar "
                        f"or too badly detected") from None


def _project_jac(cam: Camera, obj, rvec, tvec):
    """Pixels (n,2), d/d intrinsics (2n, p), d/d pose (2n, 6) from OpenCV's analytic Jacobian."""
    import cv2

    if cam.model == "fisheye":
        pts, jac = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3).astype(np.float64), rvec.reshape(3, 1),
                                             tvec.reshape(3, 1), cam.K, cam.dist, alpha=0.0)
        # columns: f(2) c(2) k(4) rvec(3) tvec(3) alpha(1)
        return pts.reshape(-1, 2), jac[:, :8], jac[:, 8:14]
    pts, jac = cv2.projectPoints(obj.astype(np.float64), rvec.reshape(3, 1), tvec.reshape(3, 1), cam.K, cam.dist)
    # columns: rvec(3) tvec(3) f(2) c(2) dist(n)
    n = cam.dist.size
    return pts.reshape(-1, 2), jac[:, 6:10 + n], jac[:, :6]


def evaluate(cam: Camera, obj, img, rvecs, tvecs):
    """Residuals per view, per-view RMS, overall RMS and the intrinsic covariance."""
    p = 4 + cam.dist.size
    U = np.zeros((p, p))
    res, rms = [], []
    ssum, nobs = 0.0, 0
    blocks = []
    for o, q, rv, tv in zip(obj, img, rvecs, tvecs):
        proj, A, B = _project_jac(cam, o, rv, tv)
        r = q - proj
        res.append(r)
        rms.append(float(np.sqrt(np.mean(np.sum(r * r, axis=1)))))
        ssum += float(np.sum(r * r))
        nobs += r.size
        U += A.T @ A
        blocks.append((A.T @ B, B.T @ B))
    S = U.copy()
    for W, V in blocks:
        S -= W @ np.linalg.solve(V, W.T)
    dof = nobs - p - 6 * len(obj)
    sigma2 = ssum / dof if dof > 0 else float("nan")
    try:
        cov = sigma2 * np.linalg.inv(S)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.nan)
    total_rms = float(np.sqrt(ssum / max(1, nobs // 2)))
    return res, np.array(rms), total_rms, cov, float(np.sqrt(sigma2)) if dof > 0 else float("nan")


def calibrate_views(detections: list, model: str = "plumb_bob", reject: bool = True,
                    factor: float = 3.0, margin: float = 0.2, min_views: int | None = None,
                    corner_factor: float = 5.0, corner_margin: float = 0.25) -> CalibResult:
    """Calibrate from the usable :class:`calib.boards.Detection` objects given.

    With ``reject``: outlier views are dropped by the rule in the module
    docstring; once no view is left to drop, single corners whose residual
    exceeds ``max(corner_factor x median corner residual, corner_margin)``
    (a corner half hidden by an occluder, a mis-refined corner in a tiny
    square) are dropped, a view left with fewer than 6 corners is rejected,
    and the calibration is run again (at most 3 such passes).
    """
    from .boards import MIN_CORNERS

    if model not in PARAM_NAMES:
        raise UserError(f"unknown model {model!r}; known: {', '.join(PARAM_NAMES)}")
    need = MIN_VIEWS[model] if min_views is None else max(int(min_views), 1)
    ok = [i for i, d in enumerate(detections) if d.ok]
    if len(ok) < need:
        raise UserError(f"only {len(ok)} usable view(s), the {model} model needs at least {need}; "
                        f"take more pictures of the board from varied angles and positions")
    sizes = {detections[i].image_size for i in ok}
    if len(sizes) != 1:
        raise UserError(f"views of different image sizes: {sorted(sizes)}")
    width, height = sizes.pop()
    used = list(ok)
    keep = {i: np.ones(detections[i].n, bool) for i in ok}
    rejected, rounds = [], []
    corner_passes = 0
    while True:
        obj = [detections[i].object_points[keep[i]] for i in used]
        img = [detections[i].image_points[keep[i]] for i in used]
        K, D, rv, tv, sdi = _solve(obj, img, (width, height), model)
        cam = Camera(K, D, width, height, model=model)
        res, per_view, rms, cov, sig = evaluate(cam, obj, img, rv, tv)
        med = float(np.median(per_view))
        thr = max(factor * med, med + margin)
        w = int(np.argmax(per_view))
        rounds.append({"n_views": len(used), "n_corners": int(sum(len(o) for o in obj)), "rms": rms,
                       "median_view_rms": med, "threshold": thr,
                       "worst_view": detections[used[w]].path, "worst_view_rms": float(per_view[w])})
        if reject and per_view[w] > thr and len(used) - 1 >= need:
            rejected.append({"index": used[w], "path": detections[used[w]].path, "rms": float(per_view[w]),
                             "threshold": thr, "median": med,
                             "reason": f"outlier: view RMS {per_view[w]:.3f} px > max({factor:g} x median "
                                       f"{med:.3f}, median + {margin:g}) = {thr:.3f} px"})
            del used[w]
            continue
        if reject and corner_passes < 3:
            norms = [np.linalg.norm(r, axis=1) for r in res]
            cthr = max(corner_factor * float(np.median(np.concatenate(norms))), corner_margin)
            changed = False
            for k in range(len(used) - 1, -1, -1):
                i = used[k]
                bad = norms[k] > cthr
                if not np.any(bad):
                    continue
                changed = True
                idx = np.nonzero(keep[i])[0]
                keep[i][idx[bad]] = False
                if keep[i].sum() < MIN_CORNERS and len(used) - 1 >= need:
                    rejected.append({"index": i, "path": detections[i].path, "rms": float(per_view[k]),
                                     "threshold": cthr, "median": med,
                                     "reason": f"fewer than {MIN_CORNERS} corners left after dropping corners "
                                               f"with residual > {cthr:.3f} px"})
                    del used[k]
            corner_passes += 1
            if changed:
                rounds[-1]["corner_threshold"] = cthr
                continue
        break
    names = PARAM_NAMES[model]
    std = {n: float(np.sqrt(cov[k, k])) if np.isfinite(cov[k, k]) and cov[k, k] >= 0 else float("nan")
           for k, n in enumerate(names)}
    std_cv = None if sdi is None else {n: float(v) for n, v in zip(names, sdi)}
    if not np.all(np.isfinite(theta_of(cam))):
        raise UserError("calibration diverged (non-finite parameters); check the views and the --board spec")
    out = CalibResult(cam, model, rms, used, per_view, rv, tv, res, cov, std, std_cv, sig, rejected, rounds)
    out.points = img
    out.dropped_corners = {i: int((~keep[i]).sum()) for i in used if (~keep[i]).any()}
    return out


# ---------------------------------------------------------------- uncertainty

def projection_jacobian(cam: Camera, xy: np.ndarray) -> np.ndarray:
    """d pixel / d intrinsics ``(n, 2, p)`` for fixed normalised rays ``xy (n, 2)``, by central differences."""
    th = theta_of(cam)
    X = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    J = np.empty((len(xy), 2, th.size))
    for k in range(th.size):
        h = 1e-6 * max(1.0, abs(th[k])) if k < 4 else 1e-7
        tp, tm = th.copy(), th.copy()
        tp[k] += h
        tm[k] -= h
        J[:, :, k] = (camera_of(tp, cam).project(X) - camera_of(tm, cam).project(X)) / (2 * h)
    return J


def uncertainty_map(cam: Camera, cov: np.ndarray, grid: tuple[int, int] = (48, 36)):
    """1-sigma projection uncertainty (px, worst direction) over a grid of the image.

    For each grid pixel: its ray under the calibrated model, held fixed in the
    camera frame; the pixel covariance ``J C J^T`` with J = d pixel / d
    intrinsics (numerical) and C the intrinsic covariance; the map shows the
    square root of the larger eigenvalue.  (mrcal also re-aligns the camera
    frame with the perturbed poses; this map leaves that out and so reads high
    where the principal point and focal length dominate.)
    Returns ``(us (gw,), vs (gh,), sigma (gh, gw))``.
    """
    gw, gh = grid
    us = np.linspace(0, cam.width - 1, gw)
    vs = np.linspace(0, cam.height - 1, gh)
    uu, vv = np.meshgrid(us, vs)
    uv = np.stack([uu.ravel(), vv.ravel()], -1)
    xy = cam.undistort_normalized(uv)
    J = projection_jacobian(cam, xy)
    C = np.einsum("nik,kl,njl->nij", J, cov, J)
    tr = C[:, 0, 0] + C[:, 1, 1]
    det = C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] ** 2
    lam = tr / 2 + np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    return us, vs, np.sqrt(np.maximum(lam, 0)).reshape(gh, gw)
