"""Trajectories: the target's pose in the camera frame, ``T_cam_target`` for every frame.

Each returns ``(R (n,3,3), t (n,3))`` with ``X_cam = R @ X_body + t``; every pose
is a pure function of (seed, frame index, parameters).

* ``approach``: range falls linearly from ``range_start`` to ``range_end``
  along a line of sight slightly off the optical axis, the target turning slowly
  (``rate_deg``, default 3 deg/s);
* ``flyaround``: the camera circles the target once at ``range`` (seen as the
  target turning a full turn about an axis across the line of sight);
* ``tumble``: the target at ``range``, tumbling about a random axis at ``rate_deg`` (default 10) deg/s;
* ``random``: independent poses, range uniform in [range_end, range_start],
  the target's centre anywhere in the inner part of the image, random attitude.
"""
from __future__ import annotations

import math

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import UserError

TRAJECTORIES = ("approach", "flyaround", "tumble", "random")
#: rotation rate, deg/s, when none is given: an approach turns slowly, a tumble does not
DEFAULT_RATE_DEG = {"approach": 3.0, "tumble": 10.0}


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (..., 3) -> matrices (..., 3, 3)."""
    rv = np.asarray(rv, dtype=float)
    th = np.linalg.norm(rv, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(th > 1e-15, rv / th, 0.0)
    th = th[..., 0]
    K = np.zeros(rv.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = np.sin(th)[..., None, None], np.cos(th)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _n_visible(camera, target, R, t) -> int:
    from .emitters import emitter_states

    return int(emitter_states(camera, target, R, t)["visible"].sum())


def make_trajectory(kind: str, n: int, camera: Camera, seed: int = 0, fps: float = 10.0,
                    range_start: float = 15.0, range_end: float = 1.0, range_: float = 5.0,
                    rate_deg: float | None = None, target=None) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``n`` frames (see the module docstring).

    With ``target`` given, the starting attitude is the one (of 64 seeded
    candidates) that shows the most emitters over the sequence, and random
    poses are redrawn (up to 30 times) until at least 3 emitters are visible,
    so every trajectory starts out usable whatever the emitters' cones.
    """
    if kind not in TRAJECTORIES:
        raise UserError(f"unknown trajectory {kind!r}; known: {', '.join(TRAJECTORIES)}")
    if n < 1:
        raise UserError(f"--frames must be at least 1, got {n}")
    k = np.arange(n, dtype=float)
    s = k / max(n - 1, 1)  # 0..1 along the sequence
    time = k / fps
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A11]))
    R0 = random_rotation(rng)
    if rate_deg is None:
        rate_deg = DEFAULT_RATE_DEG.get(kind, 10.0)
    if kind == "approach":
        rng_ = range_start + (range_end - range_start) * s
        # line of sight a little off the optical axis, slowly drifting
        off = camera.bearings(np.array([[camera.cx + 0.08 * camera.width, camera.cy - 0.05 * camera.height],
                                        [camera.cx - 0.03 * camera.width, camera.cy + 0.04 * camera.height]]))
        los = off[0][None] * (1 - s[:, None]) + off[1][None] * s[:, None]
        los /= np.linalg.norm(los, axis=1, keepdims=True)
        t = los * rng_[:, None]
        axis = _unit(rng.standard_normal(3))
        G = rotvec_to_matrix(axis[None] * math.radians(rate_deg) * time[:, None])
    elif kind == "flyaround":
        t = np.tile([0.0, 0.0, range_], (n, 1))
        a = rng.uniform(0, 2 * math.pi)
        axis = np.array([math.cos(a), math.sin(a), 0.0])  # across the line of sight
        G = rotvec_to_matrix(axis[None] * 2 * math.pi * (k / n)[:, None])
    elif kind == "tumble":
        t = np.tile([0.0, 0.0, range_], (n, 1))
        axis = _unit(rng.standard_normal(3))
        G = rotvec_to_matrix(axis[None] * math.radians(rate_deg) * time[:, None])
    if kind != "random":
        if target is not None:
            # the starting attitude (of 64 seeded candidates) that shows the most emitters over the sequence
            cand = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A13]))
            probe = np.unique(np.linspace(0, n - 1, min(n, 9)).round().astype(int))
            best = -1
            for _ in range(64):
                Rc = random_rotation(cand)
                nv = sum(_n_visible(camera, target, G[i] @ Rc, t[i]) for i in probe)
                if nv > best:
                    best, R0 = nv, Rc
        return G @ R0, t
    else:  # random
        R = np.empty((n, 3, 3))
        t = np.empty((n, 3))
        lo, hi = sorted((range_end, range_start))
        radius = 0.0
        if target is not None:
            radius = float(np.max(np.linalg.norm(target.positions, axis=1)))
            if target.box is not None:
                radius = max(radius, float(np.linalg.norm(target.box)) / 2)
        for i in range(n):
            r = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A12, i]))
            z = r.uniform(lo, hi)
            # centre anywhere in the inner 60 % of the image, the whole target staying inside it
            rad_px = camera.fx * radius / max(z, 1e-6)
            du = max(0.0, min(0.3 * camera.width, camera.width / 2 - rad_px - 2))
            dv = max(0.0, min(0.3 * camera.height, camera.height / 2 - rad_px - 2))
            uv = np.array([camera.cx + r.uniform(-1, 1) * du, camera.cy + r.uniform(-1, 1) * dv])
            b = camera.bearings(uv[None])[0]
            t[i] = b / b[2] * z
            R[i] = random_rotation(r)
            if target is not None and t[i][2] > 0:
                for _ in range(30):
                    if _n_visible(camera, target, R[i], t[i]) >= min(3, len(target)):
                        break
                    R[i] = random_rotation(r)
    return R, t


def check_trajectory(R: np.ndarray, t: np.ndarray, camera: Camera, box, emitter_positions) -> np.ndarray:
    """Raise a UserError for impossible trajectories; return (n,) bool 'target in view'.

    Impossible: the camera inside the target's box (or within 1 cm of the
    emitters) in any frame, or the target behind the camera / outside the
    field of view in every frame.
    """
    pts = np.asarray(emitter_positions, float)
    if box is not None:
        h = np.asarray(box, float) / 2
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
        pts = np.vstack([pts, corners])
    C = -np.einsum("nji,nj->ni", R, t)  # camera centre in the body frame
    rad = np.max(np.linalg.norm(pts, axis=1))
    if box is not None:
        inside = np.all(np.abs(C) <= np.asarray(box, float) / 2 + 0.01, axis=1)
    else:
        inside = np.zeros(len(C), bool)
    near = np.min(np.linalg.norm(C[:, None, :] - pts[None], axis=2), axis=1) < 0.01
    bad = np.nonzero(inside | near)[0]
    if bad.size:
        raise UserError(f"trajectory passes through the target (camera inside or touching it) at frame {bad[0]}"
                        f" of {len(R)}: choose ranges larger than the target ({rad:.3f} m)")
    Xc = np.einsum("nij,pj->npi", R, pts) + t[:, None, :]
    uv = camera.project(Xc)
    W, H = camera.width, camera.height
    with np.errstate(invalid="ignore"):
        ok = (Xc[..., 2] > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)
    in_view = np.any(ok, axis=1)
    if not np.any(in_view):
        behind = np.all(Xc[..., 2] <= 0)
        raise UserError("the target is " + ("behind the camera" if behind else "outside the field of view")
                        + " in every frame: check --range-start/--range-end/--range and the trajectory")
    return in_view
