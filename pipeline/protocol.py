"""The thesis's P3P accuracy protocol (ch. III.B), in the OpenCV camera frame.

A rectangle of sides 1 and ``u`` (corners ``P1=(0,0,0)``, ``P2=(1,0,0)``,
``P3=(1,u,0)``, ``P4=(0,u,0)`` in its canonical frame) is placed at a uniformly
random attitude, with ``P1`` uniform in the box forward ``z in [-5, 55]``,
lateral ``x, y in [-25, 25]`` (the thesis has x forward; here the camera looks
down +z).  Bearings to ``P1, P2, P3`` are unit vectors and may point behind
the camera (``z < 0``), as in the thesis.  The error of a trial is, over the
candidates a solver returns, the smallest of the largest corner-distance
errors over the four corners.

Used by ``tests/test_p3p.py`` and by the benchmark; keep the names.
"""
from __future__ import annotations

import numpy as np

from .tum import matrix_from_quat


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3, 3)`` rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    return matrix_from_quat(rng.standard_normal((n, 4)))


def rectangle(u: float) -> np.ndarray:
    """``(4, 3)`` corners of the canonical ``1 x u`` rectangle, right angle at ``P2``."""
    return np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, u, 0.0], [0.0, u, 0.0]])


def thesis_trials(n: int, u: float, seed: int = 0) -> dict:
    """``n`` random trials of the thesis protocol for aspect ratio ``u``.

    Returns a dict with ``bearings (n,3,3)`` (unit, to P1, P2, P3), ``points
    (n,4,3)`` (the four canonical corners, the same for every trial), ``R
    (n,3,3)`` and ``t (n,3)`` (true pose, ``X_cam = R @ X + t``; ``t`` is P1 in
    the camera frame) and ``u``.
    """
    rng = np.random.default_rng(seed)
    R = random_rotations(n, rng)
    t = np.empty((n, 3))
    t[:, 0] = rng.uniform(-25.0, 25.0, n)
    t[:, 1] = rng.uniform(-25.0, 25.0, n)
    t[:, 2] = rng.uniform(-5.0, 55.0, n)
    corners = rectangle(u)
    X = np.einsum("nij,kj->nki", R, corners[:3]) + t[:, None, :]
    bearings = X / np.linalg.norm(X, axis=-1, keepdims=True)
    points = np.broadcast_to(corners, (n, 4, 3)).copy()
    return {"bearings": bearings, "points": points, "R": R, "t": t, "u": float(u)}


def worst_corner_error(R, t, n, R_true, t_true, points) -> np.ndarray:
    """Per trial, the smallest over candidates of the largest corner-distance error.

    ``R (N,S,3,3)``, ``t (N,S,3)``, ``n (N,)`` candidate count (slots ``>= n``
    ignored), ``R_true (N,3,3)``, ``t_true (N,3)``, ``points (N,K,3)`` or
    ``(K,3)``.  Returns ``(N,)``; ``np.inf`` where ``n == 0``.
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    n = np.asarray(n)
    points = np.asarray(points, dtype=float)
    if points.ndim == 2:
        points = np.broadcast_to(points, (R.shape[0],) + points.shape)
    true = np.einsum("nij,nkj->nki", R_true, points) + t_true[:, None, :]
    est = np.einsum("nsij,nkj->nski", R, points) + t[:, :, None, :]
    err = np.linalg.norm(est - true[:, None], axis=-1).max(axis=-1)  # (N,S)
    slot = np.arange(R.shape[1])[None, :]
    err = np.where((slot < n[:, None]) & np.isfinite(err), err, np.inf)
    return err.min(axis=1)


def summarize(err: np.ndarray, miss_tol: float = 1e-6) -> dict:
    """Misses (no candidate within ``miss_tol``), median, 99.9th percentile and max."""
    err = np.asarray(err)
    return {
        "trials": int(err.size),
        "misses": int(np.count_nonzero(~(err <= miss_tol))),
        "median": float(np.median(err)),
        "p999": float(np.percentile(err, 99.9)),
        "max": float(np.max(err)),
    }


def run(trials: int = 100_000, seed: int = 0, backend: str = "c") -> list[dict]:
    """The protocol for every Kneip variant and u in {1, 3}: one summary dict per (variant, u)."""
    from tqdm import tqdm

    from . import p3p

    cases = [(v, u) for u in (1.0, 3.0) for v in p3p.VARIANTS if not (v == "kneip_square" and u != 1.0)]
    rows = []
    data = {u: thesis_trials(trials, u, seed) for u in (1.0, 3.0)}
    for variant, u in tqdm(cases, desc="P3P protocol", unit="case", leave=False):
        tr = data[u]
        if variant in ("kneip", "kneip_normalized"):
            R, t, n = getattr(p3p, variant)(tr["bearings"], rectangle(u)[:3], backend=backend)
        elif variant == "kneip_orthogonal":
            R, t, n = p3p.kneip_orthogonal(tr["bearings"], 1.0, u, backend=backend)
        else:
            R, t, n = p3p.kneip_square(tr["bearings"], 1.0, backend=backend)
        s = summarize(worst_corner_error(R, t, n, tr["R"], tr["t"], tr["points"]))
        rows.append({"variant": variant, "u": u, **s})
    return rows


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m pipeline.protocol",
        description="Thesis P3P accuracy protocol (ch. III.B) for every Kneip variant: misses "
        "(no candidate within 1e-6), median, 99.9th percentile and max worst-corner error.")
    ap.add_argument("--trials", type=int, default=100_000, help="trials per aspect ratio (default 1e5)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ap.add_argument("--backend", choices=("c", "numpy"), default="c", help="solver backend (default c)")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error("--trials must be >= 1")
    print(f"| variant | u | trials | misses | median | 99.9th pct | max |")
    print(f"|---|---|---|---|---|---|---|")
    for r in run(args.trials, args.seed, args.backend):
        print(f"| {r['variant']} | {r['u']:g} | {r['trials']} | {r['misses']} | {r['median']:.2e} | "
              f"{r['p999']:.2e} | {r['max']:.2e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
