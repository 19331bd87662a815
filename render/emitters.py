"""Emitters: exact projection, visibility (field of view, occlusion by the body, emission cone), PSF splatting.

Emitters are not meshes.  Each is projected with :meth:`pipeline.camera.Camera.project`
(OpenCV's distortion model, so the ground truth equals ``cv2.projectPoints``),
then kept only if

* it is in front of the camera and its pixel lies in the image,
* the ray from the camera centre to it does not pass through the target's
  box first (exact ray/box slab test in the body frame; an emitter on the
  box surface is seen when the ray meets the box at the emitter),
* the camera lies inside its emission cone (``normal``, ``half_angle_deg``),
* its blink pattern (if any) is on in this frame.

A visible emitter is drawn as a pixel-integrated Gaussian PSF: the fraction of
a Gaussian of width ``sigma`` centred at the exact ``(u, v)`` falling on each
pixel square (differences of erf), so the intensity-weighted centroid of an
isolated spot is the true position.
"""
from __future__ import annotations

import math

import numpy as np

from pipeline.camera import Camera
from pipeline.target import Target

_SQRT2 = math.sqrt(2.0)
_erf = np.frompyfunc(math.erf, 1, 1)


def ray_box_hits_before(origin: np.ndarray, points: np.ndarray, extents, eps: float = 1e-7) -> np.ndarray:
    """Does the segment from ``origin`` (3,) to each of ``points`` (N, 3) enter the closed box before the point?

    Box centred on the origin with ``extents`` (3,), same frame as the inputs.
    Returns (N,) bool: True where the box is met at a ray parameter ``< 1 - eps``
    (the point is hidden).  A point on the box surface facing the origin is met
    first at parameter 1 and is not hidden.
    """
    h = np.asarray(extents, dtype=float) / 2.0
    d = np.asarray(points, dtype=float) - origin  # (N, 3), segment is origin + s d, s in [0, 1]
    o = np.broadcast_to(origin, d.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    # axis where the ray is parallel to the slab: inside the slab -> (-inf, inf), outside -> empty
    par = d == 0
    inside = np.abs(o) <= h
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), tmax)
    t_enter = np.max(tmin, axis=1)
    t_exit = np.min(tmax, axis=1)
    hit = (t_enter <= t_exit) & (t_exit >= 0)
    return hit & (np.maximum(t_enter, 0.0) < 1.0 - eps)


def blink_on(target: Target, frame: int) -> np.ndarray:
    """(N,) bool: each emitter's blink code at ``frame`` (always on without a code)."""
    return np.array([e.blink is None or e.blink[frame % len(e.blink)] == "1" for e in target.emitters])


def emitter_states(camera: Camera, target: Target, R: np.ndarray, t: np.ndarray, frame: int = 0) -> dict:
    """Pixels and visibility of every emitter for pose ``(R, t)`` (``X_cam = R X_body + t``).

    Returns a dict of (N,) arrays: ``uv`` (N, 2) distorted pixels (NaN behind the
    camera), ``in_front``, ``in_fov``, ``occluded``, ``in_cone``, ``on`` and
    ``visible`` (all of: in the image, not occluded, in cone, on).
    """
    P = target.positions
    Xc = P @ np.asarray(R, float).T + np.asarray(t, float)
    uv = camera.project(Xc)
    in_front = Xc[:, 2] > 0
    W, H = camera.width, camera.height
    with np.errstate(invalid="ignore"):
        in_fov = in_front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
    # camera centre in the body frame
    C = -np.asarray(R, float).T @ np.asarray(t, float)
    if target.box is not None:
        occluded = ray_box_hits_before(C, P, target.box)
    else:
        occluded = np.zeros(len(P), bool)
    in_cone = np.ones(len(P), bool)
    for n, e in enumerate(target.emitters):
        if e.normal is None or e.half_angle_deg is None:
            continue
        to_cam = C - P[n]
        dist = np.linalg.norm(to_cam)
        if dist == 0:
            in_cone[n] = False
            continue
        cosang = float(np.dot(to_cam, e.normal)) / (dist * float(np.linalg.norm(e.normal)))
        in_cone[n] = cosang >= math.cos(math.radians(e.half_angle_deg)) - 1e-12
    on = blink_on(target, frame)
    visible = in_fov & ~occluded & in_cone & on
    return dict(uv=uv, X_cam=Xc, in_front=in_front, in_fov=in_fov, occluded=occluded, in_cone=in_cone, on=on,
                visible=visible)


def pixel_integrated_gaussian_1d(centre: float, sigma: float, lo: int, hi: int) -> np.ndarray:
    """Fraction of N(centre, sigma^2) falling on pixels lo..hi-1 (pixel i covers [i-0.5, i+0.5])."""
    edges = (np.arange(lo, hi + 1, dtype=float) - 0.5 - centre) / (_SQRT2 * sigma)
    cdf = _erf(edges).astype(float)
    return 0.5 * np.diff(cdf)


def splat(image: np.ndarray, uv, flux, sigma: float, radius: float | None = None) -> None:
    """Add pixel-integrated Gaussian spots to ``image`` (H, W) or (H, W, C), in place.

    ``uv`` (N, 2) pixel centres of the spots, ``flux`` (N,) or (N, C): total
    signal of each spot (image units x pixels).  The PSF is truncated at
    ``radius`` (default ``4 sigma + 1``) pixels.
    """
    H, W = image.shape[:2]
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    flux = np.asarray(flux, dtype=float)
    if radius is None:
        radius = 4.0 * sigma + 1.0
    for n in range(len(uv)):
        u, v = uv[n]
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        x0, x1 = max(0, int(math.floor(u - radius))), min(W, int(math.ceil(u + radius)) + 1)
        y0, y1 = max(0, int(math.floor(v - radius))), min(H, int(math.ceil(v + radius)) + 1)
        if x0 >= x1 or y0 >= y1:
            continue
        gx = pixel_integrated_gaussian_1d(u, sigma, x0, x1)
        gy = pixel_integrated_gaussian_1d(v, sigma, y0, y1)
        patch = np.outer(gy, gx)
        f = flux[n]
        if image.ndim == 3:
            image[y0:y1, x0:x1, :] += (patch[:, :, None] * np.broadcast_to(f, (image.shape[2],))).astype(image.dtype)
        else:
            image[y0:y1, x0:x1] += (patch * float(np.mean(f))).astype(image.dtype)


def emitter_colours(target: Target) -> np.ndarray:
    """(N, 3) linear RGB of each emitter (white without a colour code)."""
    return np.array([e.colour if e.colour is not None else (1.0, 1.0, 1.0) for e in target.emitters], dtype=float)
