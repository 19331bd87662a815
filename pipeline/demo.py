"""``orthopose demo``: the solver core on synthetic views of a shipped target.

A fixed-seed set of random poses of the target in front of a preset camera;
each emitter's pixel is projected through the camera's lens model, perturbed
by Gaussian pixel noise and turned back into a bearing (the camera's exact
inverse), exactly the input a detector would hand to the pose stage.  Then
``estimate_pose`` (with and without Gauss-Newton) and OpenCV's AP3P and SQPNP
(from the same bearings, K = I) each solve every frame, and a table reports
poses found, median rotation and relative translation error, the median
time per call (a single frame per call from Python, as a tracker would call)
and, for ``estimate_pose``, the time per frame of one batched call.

Visibility: an emitter is seen when it projects inside the image, faces the
camera within its emission cone, and (box targets) at least one of the three
box faces that meet at its vertex faces the camera (a convex box hides only
vertices whose three faces all look away).
"""
from __future__ import annotations

import time

import numpy as np

from .errors import UserError
from .protocol import random_rotations


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="solve synthetic views of a shipped target, compare with OpenCV",
        description=(
            "Random poses of a shipped target seen by a preset camera with pixel noise; "
            "estimate_pose (tailored P3P + OLAE, optionally Gauss-Newton) against OpenCV AP3P and SQPNP. "
            "Prints poses found, median rotation error, median translation error / range and time per call."
        ),
    )
    p.add_argument("--target", default="3u,1u", help="comma-separated target presets or YAML files (default: 3u,1u)")
    p.add_argument("--camera", default="lowcost640", help="camera preset or file (default: lowcost640)")
    p.add_argument("--frames", type=int, default=300, help="random poses per target (default: 300)")
    p.add_argument("--noise", type=float, default=0.1, help="pixel noise standard deviation, px (default: 0.1)")
    p.add_argument("--range", dest="range_m", type=float, nargs=2, default=(1.0, 10.0), metavar=("MIN", "MAX"),
                   help="target range interval, metres (default: 1 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.set_defaults(func=run)


def synthetic_views(target, camera, frames, noise_px, range_m, rng):
    """Random views: returns (bearings (F,N,3) NaN where unseen, visible (F,N), R (F,3,3), t (F,3))."""
    P = target.positions
    n = len(P)
    R = random_rotations(frames, rng)
    rmin, rmax = range_m
    dist = rng.uniform(rmin, rmax, frames)
    # centre pixel uniform over the inner 80 % of the image
    uv = np.stack([rng.uniform(0.1, 0.9, frames) * (camera.width - 1),
                   rng.uniform(0.1, 0.9, frames) * (camera.height - 1)], -1)
    d = camera.bearings(uv)
    t = d * dist[:, None]
    X = np.einsum("fij,nj->fni", R, P) + t[:, None, :]
    pix = camera.project(X)
    pix = pix + rng.normal(scale=noise_px, size=pix.shape)
    inside = np.all(np.isfinite(pix), axis=-1) & (pix[..., 0] > -0.5) & (pix[..., 0] < camera.width - 0.5) \
        & (pix[..., 1] > -0.5) & (pix[..., 1] < camera.height - 0.5)
    # camera centre in the body frame: C = -R^T t
    C = -np.einsum("fji,fj->fi", R, t)
    vis = inside.copy()
    for i, e in enumerate(target.emitters):
        to_cam = C - e.position
        if e.normal is not None and e.half_angle_deg is not None:
            cosang = to_cam @ e.normal / np.linalg.norm(to_cam, axis=1)
            vis[:, i] &= cosang > np.cos(np.radians(e.half_angle_deg))
        if target.box is not None:
            half = np.asarray(target.box) / 2
            s = np.sign(e.position)
            faces = (s[None, :] != 0) & (s[None, :] * C > half[None, :])
            vis[:, i] &= np.any(faces, axis=1)
    b = np.full((frames, n, 3), np.nan)
    flat = pix[vis]
    if len(flat):
        b[vis] = camera.bearings(flat)
    return b, vis, R, t


def rotation_error_deg(Ra, Rb):
    c = (np.einsum("...ij,...ij->...", Ra, Rb) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def _time_per_call(fn, frames):
    times = []
    for f in range(frames):
        t0 = time.perf_counter()
        fn(f)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(args) -> int:
    from .baseline import opencv_pose
    from .camera import load_camera
    from .solve import estimate_pose
    from .target import load_target

    if args.frames < 1:
        raise UserError("--frames must be >= 1")
    if not (args.noise >= 0 and np.isfinite(args.noise)):
        raise UserError("--noise must be a finite number >= 0")
    if not (0 < args.range_m[0] <= args.range_m[1]):
        raise UserError("--range needs 0 < MIN <= MAX")
    camera = load_camera(args.camera)
    names = [s for s in args.target.split(",") if s.strip()]
    if not names:
        raise UserError("--target: give at least one target")
    targets = [load_target(name.strip()) for name in names]
    print(f"camera {args.camera}, {args.frames} random poses per target, range {args.range_m[0]:g}-"
          f"{args.range_m[1]:g} m, pixel noise {args.noise:g} px, seed {args.seed}")
    header = (f"{'target':<8} {'method':<22} {'frames':>6} {'found':>6} {'rot med deg':>12} {'t err/range':>12} "
              f"{'us/call':>8} {'batch ns/frame':>15}")
    print(header)
    print("-" * len(header))
    for target in targets:
        rng = np.random.default_rng(args.seed)
        b, vis, Rt, tt = synthetic_views(target, camera, args.frames, args.noise, args.range_m, rng)
        rng_m = np.linalg.norm(tt, axis=1)
        methods = [
            ("estimate_pose", lambda bb, vv: estimate_pose(bb, target, vv)),
            ("estimate_pose +GN", lambda bb, vv: estimate_pose(bb, target, vv, gauss_newton=True)),
            ("opencv AP3P", lambda bb, vv: opencv_pose(bb, target, "ap3p", vv)),
            ("opencv SQPNP", lambda bb, vv: opencv_pose(bb, target, "sqpnp", vv)),
        ]
        nvis = vis.sum(axis=1)
        estimate_pose(b[:1], target, vis[:1])  # builds the per-target C struct once, outside the timing
        for label, fn in methods:
            t0 = time.perf_counter()
            res = fn(b, vis)
            batch_ns = 1e9 * (time.perf_counter() - t0) / args.frames
            ok = np.asarray(res.ok)
            rot = rotation_error_deg(res.R, Rt)[ok]
            terr = (np.linalg.norm(res.t - tt, axis=1) / rng_m)[ok]
            us = 1e6 * _time_per_call(lambda f: fn(b[f], vis[f]), min(args.frames, 200))
            med_r = f"{np.median(rot):.4f}" if ok.any() else "-"
            med_t = f"{np.median(terr):.2e}" if ok.any() else "-"
            bcol = f"{batch_ns:.0f}" if label.startswith("estimate_pose") else "-"
            print(f"{target.name:<8} {label:<22} {args.frames:>6} {int(ok.sum()):>6} {med_r:>12} {med_t:>12} "
                  f"{us:>8.1f} {bcol:>15}")
        print(f"{'':<8} (frames with >= 4 emitters seen: {int((nvis >= 4).sum())}; emitters seen per frame: "
              f"median {int(np.median(nvis))})")
    print("us/call: one frame as a user calls each method from Python. For OpenCV that is "
          "pipeline.baseline.opencv_pose (bearings to image points, the choice of 4 points, residuals), mostly "
          "Python around cv2.solvePnP; cv2.solvePnP alone is timed by `orthopose bench --only pose`.")
    return 0
