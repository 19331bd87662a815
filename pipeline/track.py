"""``orthopose track``: frames -> detect -> label -> solve, with prediction between frames.

Per frame (:class:`Tracker`):

1. **Predict** the pose with constant velocity from the last two poses (rotation
   and translation rates in the camera frame); no prediction after
   ``max_coast`` frames without a pose.
2. **Detect** in windows around the emitters' predicted pixels
   (:func:`pipeline.detect.detect` with ``windows``), and **label** by nearest
   predicted emitter (:func:`pipeline.label.associate`).
3. **Solve** with :func:`pipeline.solve.estimate_pose` (``--gauss-newton`` adds
   the optimal finish) and **check**: every labelled emitter must reproject
   within ``reject_px``; the worst one is dropped once if not.  When the
   labelled emitters are coplanar (one face far away), the planar-flip twin of
   the pose (:func:`planar_twin`, the weak-perspective second solution that
   IPPE also returns) is refined too and the lower bearing cost wins; the
   predicted pose's basin likewise (``_prefer_prior_basin``).  So the pose is
   the best local fit of the detections on every frame: far out, where LM
   started at the truth does better, the truth's basin is not the better fit
   of those centroids (tests/test_track.py checks this frame by frame).
4. **On loss** (fewer than 4 labels, no pose, failed check): full-frame
   detection, identity codes, geometric search (:func:`pipeline.label.search`),
   solve, check.  A frame that still has no trusted pose gets a status in
   ``frames.csv`` (``no_blobs``, ``no_labels``, ``rejected``, ``unreadable``,
   ``size_mismatch``) and no line in ``poses.tum``; nothing is filled in.

OpenCV's ``SOLVEPNP_AP3P`` runs on the very same labelled, undistorted points
(normalised coordinates, identity camera matrix).  It takes exactly 4 points,
so with more labels it is run on every 4-subset and the solution with the
lowest reprojection error over all labelled points is kept (the best a user
of AP3P could do with those points).
"""
from __future__ import annotations

import argparse
import array
import itertools
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .detect import Blobs, DetectConfig, detect, windows_around
from .label import (LabelConfig, Labelling, associate, code_compatibility, expected_visible, label_by_codes,
                    search)
from .smooth import bearing_cost as _bearing_cost, bearing_residuals
from .target import Target

__all__ = ["TrackConfig", "Tracker", "FrameResult", "run_track", "add_parser"]


@dataclass
class TrackConfig:
    detect: DetectConfig = field(default_factory=DetectConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    gauss_newton: bool = True
    window_px: float = 8.0  # half-size of the search window around a predicted emitter
    track_gate_px: float = 3.0  # association gate around a predicted emitter
    reject_px: float = 1.0  # a trusted pose reprojects every labelled emitter within this
    max_coast: int = 2  # frames without a pose the prediction is trusted for
    clock: str = "wall"  # stage times: "wall" (perf_counter) or "cpu" (process_time, immune to other load)
    basin_ratio: float = 1.0  # take the predicted pose's basin when its fit costs <= this x the other's
    basin_min_deg: float = 3.0  # ... checked only when the pose is this far from the prediction
    planar_twin: bool = True  # coplanar labels: also refine from the planar-flip twin, keep the better fit
    track_centroid_iterations: int = 1  # windowed centroid passes while tracking (the spot fit follows)
    twin_ratio: float = 10.0  # ... when the twin's starting cost is within this factor of the pose's


@dataclass
class FrameResult:
    status: str
    blobs: Blobs
    blob_of: np.ndarray
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    method: str = ""
    triple: tuple = ()
    candidates: int = 0
    residual_px: float = float("nan")
    hypotheses: int = 0
    detect_us: float = 0.0
    label_us: float = 0.0
    solve_us: float = 0.0

    @property
    def ok(self) -> bool:
        return self.R is not None

    @property
    def time_us(self) -> float:
        return self.detect_us + self.label_us + self.solve_us


def _log_so3(R):
    import cv2

    return cv2.Rodrigues(np.ascontiguousarray(R))[0].ravel()


def _exp_so3(w):
    import cv2

    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


def _gn_bearing(P, b, R, t, iters: int = 6):
    """Gauss-Newton on the bearing cost of :func:`_bearing_cost`, all points at once (the solver's
    per-point NumPy reference does the same in a loop); steps that raise the cost are refused."""
    cost = _bearing_cost(P, b, R, t)
    for _ in range(iters):
        if not np.isfinite(cost):
            break
        res, J, _ = bearing_residuals(P, b, R, t)
        Jf = J.reshape(-1, 6)
        try:
            dx = np.linalg.solve(Jf.T @ Jf, -(Jf.T @ res.ravel()))
        except np.linalg.LinAlgError:
            break
        Rn = _exp_so3(dx[:3]) @ R
        tn = t + dx[3:]
        cn = _bearing_cost(P, b, Rn, tn)
        if not cn <= cost * (1 + 1e-9):
            break
        small = cn >= cost * (1 - 1e-8)  # converged: the step no longer lowers the cost
        R, t, cost = Rn, tn, cn
        if small or float(dx @ dx) < 1e-20:
            break
    return R, t, cost


def planar_twin(P, R, t, normal, p0):
    """The other pose of a plane seen small (the planar flip): the body mirrored in its own plane (which
    leaves its coplanar emitters in place) and the result mirrored in depth about the emitters' centroid
    along the line of sight.  Under weak perspective both project the emitters identically; it is the
    start the Gauss-Newton finish needs to reach the second basin (what IPPE's second solution gives)."""
    c = (P @ R.T + t).mean(axis=0)
    d = c / np.linalg.norm(c)
    S = np.eye(3) - 2 * np.outer(d, d)
    F = np.eye(3) - 2 * np.outer(normal, normal)
    R2 = S @ R @ F
    t2 = S @ R @ (2 * float(p0 @ normal) * normal) + S @ (t - c) + c
    return R2, t2


class Tracker:
    """Stateful per-frame pipeline for one camera and target."""

    def __init__(self, camera: Camera, target: Target, config: TrackConfig | None = None):
        self.camera = camera
        self.target = target
        self.cfg = config or TrackConfig()
        self.history: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.ambiguous = False
        self._has_codes = any(e.colour is not None or e.blink is not None for e in target.emitters)
        self._clock = time.process_time if self.cfg.clock == "cpu" else time.perf_counter
        self._P = target.positions
        self._planes: dict = {}
        from dataclasses import replace

        self._track_detect = replace(self.cfg.detect, centroid_iterations=min(
            self.cfg.detect.centroid_iterations, max(1, self.cfg.track_centroid_iterations)))

    # ------------------------------------------------------------ prediction
    def predict(self, k: int):
        if not self.history:
            return None
        k1, R1, t1 = self.history[-1]
        if k - k1 > self.cfg.max_coast + 1:
            return None
        if len(self.history) >= 2:
            k0, R0, t0 = self.history[-2]
            dk = k1 - k0
            if 0 < dk <= self.cfg.max_coast + 1:
                w = _log_so3(R1 @ R0.T) / dk
                v = (t1 - t0) / dk
                return _exp_so3(w * (k - k1)) @ R1, t1 + v * (k - k1)
        return R1, t1

    def reset(self):
        self.history.clear()
        self.ambiguous = False

    # ------------------------------------------------------------ one frame
    def process(self, image: np.ndarray, k: int) -> FrameResult:
        cfg = self.cfg
        pred = self.predict(k)
        res = None
        t_det = t_lab = t_sol = 0.0
        if pred is not None:
            t0 = self._clock()
            Rp, tp = pred
            Xc = self._P @ Rp.T + tp
            uvp = self.camera.project(Xc)
            vis = expected_visible(self.target, Rp, tp, None, k, cfg.label.cone_margin_deg)
            inimg = vis & (uvp[:, 0] >= -0.5) & (uvp[:, 0] <= self.camera.width - 0.5) & \
                (uvp[:, 1] >= -0.5) & (uvp[:, 1] <= self.camera.height - 0.5)
            wins = windows_around(uvp[inimg], cfg.window_px, image.shape)
            blobs = detect(image, windows=wins, config=self._track_detect) if len(wins) else Blobs.empty()
            t1 = self._clock()
            comp = code_compatibility(self.target, blobs.colour, len(blobs), k, cfg.label.colour_tol)
            if cfg.label.cone_margin_deg != 10.0:  # associate's own cone margin differs: recompute there
                vis = None
            blob_of = associate(self.target, self.camera, blobs.uv, Rp, tp, cfg.track_gate_px, comp, k,
                                pred_uv=uvp, visible=vis)
            t2 = self._clock()
            t_det, t_lab = t1 - t0, t2 - t1
            if (blob_of >= 0).sum() >= cfg.label.min_inliers:
                bear = self.camera.bearings(blobs.uv)
                res = self._solve(blobs, bear, blob_of, "track", comp, pred)
                res.detect_us, res.label_us = t_det * 1e6, t_lab * 1e6
                res.solve_us = (self._clock() - t2) * 1e6
                if not res.ok:
                    res = None
        if res is None:
            t0 = self._clock()
            blobs = detect(image, config=cfg.detect)
            t1 = self._clock()
            res = self._search(blobs, k, pred)
            res.detect_us = (t_det + t1 - t0) * 1e6
            res.label_us += t_lab * 1e6
            res.solve_us += t_sol * 1e6
        if res.ok:
            self.history.append((k, res.R, res.t))
            del self.history[:-2]
            if self.ambiguous and res.status == "ok":
                res.status = "ambiguous"
        return res

    def _search(self, blobs: Blobs, k: int, prior) -> FrameResult:
        cfg = self.cfg
        N = len(self.target)
        t0 = self._clock()
        if len(blobs) < cfg.label.min_inliers:
            return FrameResult("no_blobs", blobs, np.full(N, -1), label_us=(self._clock() - t0) * 1e6)
        bear = self.camera.bearings(blobs.uv)
        comp = code_compatibility(self.target, blobs.colour, len(blobs), k, cfg.label.colour_tol)
        method = "search"
        lab = None
        by_codes = label_by_codes(comp)
        if by_codes is not None and (by_codes >= 0).sum() >= cfg.label.min_inliers:
            lab = Labelling(by_codes, method="codes")
            method = "codes"
        else:
            lab = search(self.target, self.camera, blobs.uv, bear, cfg.label, comp, k, prior)
        t1 = self._clock()
        if (lab.blob_of >= 0).sum() < cfg.label.min_inliers:
            return FrameResult("no_labels", blobs, lab.blob_of, hypotheses=lab.hypotheses,
                               label_us=(t1 - t0) * 1e6)
        res = self._solve(blobs, bear, lab.blob_of, method, comp, prior)
        res.hypotheses = lab.hypotheses
        res.label_us = (t1 - t0) * 1e6
        res.solve_us = (self._clock() - t1) * 1e6
        if res.ok:
            if method == "search":
                self.ambiguous = bool(lab.ambiguous)
            else:
                self.ambiguous = False
        return res

    def _prefer_prior_basin(self, b, m, R, t, prior):
        """Few, nearly coplanar emitters seen small have two poses that fit about equally (the planar
        flip), and the P3P candidate chosen by one extra emitter may sit in either.  When the pose is
        more than ``basin_min_deg`` from the prediction, refine from the prediction too and keep the
        better fit (``basin_ratio`` 1: the lower reprojection cost of the two local minima).  The
        vectorised Gauss-Newton, not the solver's per-point reference: this runs on many far frames."""
        from .solve import GN_MAX_ITER

        Rp = np.asarray(prior[0], float)
        ang = np.degrees(np.arccos(np.clip((np.trace(Rp.T @ R) - 1) / 2, -1, 1)))
        if ang < self.cfg.basin_min_deg:  # already in the predicted basin
            return R, t
        P = self._P[m]
        c1 = _bearing_cost(P, b, R, t)
        R2, t2, c2 = _gn_bearing(P, b, Rp, np.asarray(prior[1], float), iters=GN_MAX_ITER)
        if np.isfinite(c2) and c2 <= self.cfg.basin_ratio * c1:
            return R2, t2
        return R, t

    def _plane_of(self, m):
        """(normal, point) of the labelled emitters if they are coplanar (cached per label set), else None."""
        key = m.tobytes()
        if key not in self._planes:
            P = self._P[m]
            c = P.mean(axis=0)
            _, sv, vt = np.linalg.svd(P - c)
            scale = max(float(sv[0]), 1e-12)
            self._planes[key] = (vt[-1], c) if len(P) >= 4 and sv[-1] <= 1e-6 * scale else None
        return self._planes[key]

    def _best_of_twin(self, b, m, R, t):
        """Far out, coplanar emitters have two poses that fit about equally and P3P + Gauss-Newton may
        finish in the worse one: refine from the planar twin too and keep the lower bearing cost.  The
        twin is refined only when its starting cost is within ``twin_ratio`` of the pose's (near, the
        twin fits far worse and is dismissed by one projection)."""
        pl = self._plane_of(m)
        if pl is None:
            return R, t
        P = self._P[m]
        c1 = _bearing_cost(P, b, R, t)
        R2, t2 = planar_twin(P, R, t, *pl)
        c2 = _bearing_cost(P, b, R2, t2)
        if not c2 <= self.cfg.twin_ratio * c1 + 1e-18:
            return R, t
        R2, t2, c2 = _gn_bearing(P, b, R2, t2)
        if c2 < c1 * (1 - 1e-6):
            return R2, t2
        return R, t

    def _solve(self, blobs: Blobs, bear: np.ndarray, blob_of: np.ndarray, method: str, comp,
               prior=None) -> FrameResult:
        """estimate_pose on the labelled bearings, reprojection check, one outlier drop, and a final
        re-association of all blobs at the solved pose (picks up emitters the first labels missed)."""
        from .solve import estimate_pose

        cfg = self.cfg
        N = len(self.target)
        blob_of = blob_of.copy()
        for attempt in range(3):
            n_lab = int((blob_of >= 0).sum())
            if n_lab < cfg.label.min_inliers:
                return FrameResult("no_labels", blobs, blob_of, method=method)
            b = np.full((N, 3), np.nan)
            m = blob_of >= 0
            b[m] = bear[blob_of[m]]
            pr = estimate_pose(b, self.target, gauss_newton=cfg.gauss_newton)
            if not bool(pr.ok):
                return FrameResult("rejected", blobs, blob_of, method=method)
            R, t = np.asarray(pr.R), np.asarray(pr.t)
            if prior is not None and cfg.gauss_newton and cfg.basin_ratio > 0:
                R, t = self._prefer_prior_basin(b[m], m, R, t, prior)
            if cfg.gauss_newton and cfg.planar_twin:
                R, t = self._best_of_twin(b[m], m, R, t)
            uvp = self.camera.project(self._P @ R.T + t)
            err = np.full(N, np.nan)
            err[m] = np.linalg.norm(uvp[m] - blobs.uv[blob_of[m]], axis=1)
            worst = int(np.nanargmax(err))
            if err[worst] > cfg.reject_px:
                blob_of[worst] = -1
                continue
            # more emitters explained at the solved pose? (only if some blob is still unlabelled)
            if n_lab >= len(blobs) or attempt >= 2:
                return FrameResult("ok", blobs, blob_of, R, t, method, tuple(int(v) for v in np.ravel(pr.triple)),
                                   int(pr.n_candidates), float(np.sqrt(np.nanmean(err[m] ** 2))))
            more = associate(self.target, self.camera, blobs.uv, R, t, min(cfg.track_gate_px, cfg.reject_px),
                             comp)
            if attempt < 2 and (more >= 0).sum() > n_lab and np.all((more[m] == blob_of[m])):
                blob_of = more
                continue
            return FrameResult("ok", blobs, blob_of, R, t, method, tuple(int(v) for v in np.ravel(pr.triple)),
                               int(pr.n_candidates), float(np.sqrt(np.nanmean(err[m] ** 2))))
        return FrameResult("rejected", blobs, blob_of, method=method)


# ------------------------------------------------------------------ AP3P baseline

def ap3p_pose(target: Target, xy: np.ndarray, ids: np.ndarray):
    """OpenCV SOLVEPNP_AP3P on normalised (undistorted) points of emitters ``ids``: (R, t) or None."""
    import cv2

    P = target.positions[ids]
    n = len(ids)
    if n < 4:
        return None
    best = None
    subsets = [tuple(range(4))] if n == 4 else itertools.combinations(range(n), 4)
    K = np.eye(3)
    for s in subsets:
        s = list(s)
        try:
            ok, rv, tv = cv2.solvePnP(P[s], xy[s], K, None, flags=cv2.SOLVEPNP_AP3P)
        except cv2.error:
            continue
        if not ok:
            continue
        R = cv2.Rodrigues(rv)[0]
        t = tv.ravel()
        Xc = P @ R.T + t
        if np.any(Xc[:, 2] <= 0):
            continue
        e = float(np.sum((Xc[:, :2] / Xc[:, 2:3] - xy) ** 2))
        if best is None or e < best[0]:
            best = (e, R, t)
    return None if best is None else (best[1], best[2])


def pose_errors(R, t, Rg, tg):
    c = (np.trace(Rg.T @ R) - 1) / 2
    rot = float(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return rot, float(np.linalg.norm(t - tg) / max(np.linalg.norm(tg), 1e-12))


# ------------------------------------------------------------------ the command

def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="image sequence -> poses (detect, label, solve), compared with OpenCV AP3P",
        description="Find the target's pose in every frame of SOURCE: bright-spot detection, labelling "
                    "(prediction, identity codes, geometric search with the tailored P3P), pose "
                    "(P3P + OLAE), with OpenCV's AP3P on the same points for comparison. Writes "
                    "poses.tum, ap3p.tum, frames.csv, detections.csv, report.json/md and plots to --out. "
                    "Exit status: 0 poses found, 1 no pose in any frame, 2 bad input, 130 interrupted.")
    p.add_argument("source", metavar="SOURCE",
                   help="sequence folder (frames/, camera.yaml, target.yaml), a quoted glob of images, or a video")
    p.add_argument("--out", metavar="DIR", help="output folder (default: SOURCE/track/)")
    p.add_argument("--camera", metavar="PRESET|FILE", help="camera preset or YAML (overrides the folder's)")
    p.add_argument("--target", metavar="PRESET|FILE", help="target preset or YAML (overrides the folder's)")
    p.add_argument("--fps", type=float, help="frame rate for timestamps when there is no groundtruth.tum "
                                             "(default: the video's, else 10)")
    p.add_argument("--no-gauss-newton", dest="gauss_newton", action="store_false",
                   help="stop at P3P + OLAE: skip the Gauss-Newton finish on the bearing error (the finish is "
                        "the maximum-likelihood pose, worth it when emitters are few)")
    p.add_argument("--gauss-newton", dest="gauss_newton", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--overlay", action="store_true", help="write annotated frames to OUT/overlay/")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    p.add_argument("--window", type=float, default=8.0, metavar="PX", help="tracking window half-size [8]")
    p.add_argument("--gate", type=float, default=3.0, metavar="PX",
                   help="labelling gate: a hypothesis explains a blob within this distance [3]")
    p.add_argument("--max-search-blobs", type=int, default=10, metavar="N",
                   help="geometric search uses the N brightest blobs (bounds the search: N(N-1)(N-2) triples) [10]")
    p.add_argument("--threshold-sigma", type=float, default=6.0, metavar="K",
                   help="detection threshold: background + K x noise [6]")
    p.add_argument("--no-tracking", action="store_true",
                   help="search the full frame every frame (no prediction): the lost-track path, for testing")
    p.add_argument("--no-ap3p", action="store_true", help="skip the OpenCV AP3P comparison")
    p.add_argument("--no-smooth", dest="smooth", action="store_false",
                   help="keep each frame's own fit: skip the smoother that, once all frames are tracked, refines "
                        "every pose from the frames around it under a constant-velocity motion model "
                        "(poses.tum then holds the per-frame fits, which the smoother otherwise leaves in "
                        "poses_per_frame.tum)")
    p.add_argument("--smooth-rate", type=float, default=0.5, metavar="DEG_S",
                   help="smoother: how much the target's rotation rate may change, std over one second, deg/s "
                        "(larger trusts each frame more) [0.5]")
    p.add_argument("--smooth-velocity", type=float, default=0.05, metavar="M_S",
                   help="smoother: how much its velocity may change, std over one second, m/s [0.05]")
    p.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                   help="stage times in frames.csv and the frames/s figures: wall clock, or this process's "
                        "CPU time (fair on a loaded machine) [wall]")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="benchmark: run every frame N times from the same tracker state and keep the fastest "
                        "stage times (the poses are those of the last run; other load on the machine then "
                        "distorts the frames/s figures far less) [1]")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=run_track)


def run_track(args) -> int:
    from .errors import UserError
    from .sequence import Writers, open_source, read_emitters_csv, read_frames_csv, write_report

    import cv2

    cv2.setNumThreads(1)  # one core, as on a flight computer: OpenCV's threads only add overhead on small windows
    seq = open_source(args.source, camera=args.camera, target=args.target, fps=args.fps)
    cam, tgt = seq.camera, seq.target
    out = args.out or os.path.join(seq.root if (seq.root and seq.kind == "folder") else
                                   os.path.dirname(os.path.abspath(seq.paths[0])), "track")
    cfg = TrackConfig(detect=DetectConfig(k_sigma=args.threshold_sigma),
                      label=LabelConfig(gate_px=args.gate, max_search_blobs=args.max_search_blobs),
                      gauss_newton=args.gauss_newton, window_px=args.window, clock=args.clock)
    if args.smooth:
        _smooth_config(args)  # bad values fail now, not after the whole sequence
    tracker = Tracker(cam, tgt, cfg)
    truth = read_emitters_csv(seq.emitters_csv) if seq.emitters_csv else None
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create output folder {out}: {exc.strerror}") from None
    if args.overlay:
        os.makedirs(os.path.join(out, "overlay"), exist_ok=True)
    writers = Writers(out)
    # per-frame rows live in frames.csv, not in memory: the report re-reads them, so a long run's
    # memory stays flat (the soak of issue #6 saw 0.7 MB per 1000 frames from a list of row dicts)
    n_posed = 0
    stats = dict(lab_checked=0, lab_right=0, cerr=array.array("d"))
    n_total = len(seq) if not args.max_frames else min(len(seq), args.max_frames)
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    bar = tqdm(total=n_total, unit="frame", desc="track", disable=args.quiet or tqdm is None,
               file=sys.stderr, dynamic_ncols=True) if tqdm else None
    interrupted = False
    checked_size = False
    try:
        for fr in seq.frames():
            if args.max_frames and fr.index >= args.max_frames:
                break
            k = fr.index
            ts = seq.timestamp(k)
            row = dict(frame=k, name=fr.name, time_us=float("nan"), blobs=0, labelled=0)
            if fr.image is None:
                print(f"orthopose track: warning: frame {k} ({fr.name}) skipped: {fr.error}", file=sys.stderr)
                row["status"] = "unreadable"
                tracker.reset()
                _finish_row(writers, row, bar)
                continue
            h, w = fr.image.shape[:2]
            if (w, h) != (cam.width, cam.height):
                if not checked_size:
                    raise UserError(f"frame {fr.name} is {w}x{h} but the camera is {cam.width}x{cam.height}: "
                                    "wrong --camera, or frames resized after calibration")
                print(f"orthopose track: warning: frame {k} ({fr.name}) is {w}x{h}, not {cam.width}x{cam.height}: "
                      "skipped", file=sys.stderr)
                row["status"] = "size_mismatch"
                tracker.reset()
                _finish_row(writers, row, bar)
                continue
            checked_size = True
            if args.no_tracking:
                tracker.reset()
            r = _process_repeated(tracker, fr.image, k, max(1, int(args.repeat or 1)))
            m = r.blob_of >= 0
            ids = [tgt.ids[e] for e in np.flatnonzero(m)]
            row.update(status=r.status, time_us=r.time_us, blobs=len(r.blobs), labelled=int(m.sum()),
                       ids=";".join(ids), triple=";".join(tgt.ids[i] for i in r.triple if i >= 0) if r.triple else "",
                       candidates=r.candidates, residual_px=r.residual_px, method=r.method,
                       detect_us=r.detect_us, label_us=r.label_us, solve_us=r.solve_us, hypotheses=r.hypotheses)
            dets = [(tgt.ids[e], *r.blobs.uv[r.blob_of[e]]) for e in np.flatnonzero(m)] if r.ok else []
            pose = (r.R, r.t) if r.ok else None
            ap = None
            if r.ok and not args.no_ap3p:
                t0 = tracker._clock()
                e_idx = np.flatnonzero(m)
                xy = cam.undistort_normalized(r.blobs.uv[r.blob_of[e_idx]])
                ap = ap3p_pose(tgt, xy, e_idx)
                row["ap3p_us"] = (tracker._clock() - t0) * 1e6
                row["ap3p_status"] = "ok" if ap is not None else "failed"
            if seq.gt_R is not None and k < len(seq.gt_R):
                Rg, tg = seq.gt_R[k], seq.gt_t[k]
                if pose is not None:
                    row["rot_err_deg"], row["trans_err_rel"] = pose_errors(r.R, r.t, Rg, tg)
                if ap is not None:
                    row["ap3p_rot_err_deg"], row["ap3p_trans_err_rel"] = pose_errors(*ap, Rg, tg)
            if truth is not None and r.ok and k in truth:
                tr = truth[k]
                right = True
                for eid, u, v in dets:
                    if eid in tr:
                        stats["cerr"].append(float(np.hypot(u - tr[eid][0], v - tr[eid][1])))
                    # right label: the nearest true visible emitter is this one
                    vis_ids = [i for i, (_, _, vv) in tr.items() if vv]
                    if vis_ids:
                        dd = [np.hypot(u - tr[i][0], v - tr[i][1]) for i in vis_ids]
                        right &= vis_ids[int(np.argmin(dd))] == eid
                stats["lab_checked"] += 1
                stats["lab_right"] += bool(right)
            writers.frame(row, pose, ap, ts, dets)
            n_posed += row["status"] in ("ok", "ambiguous")
            if args.overlay:
                _overlay(out, k, fr.image, cam, tgt, r, dets, pose, ap)
            if bar:
                bar.update(1)
                bar.set_postfix_str(f"poses {n_posed}", refresh=False)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar:
            bar.close()
        writers.close()
        smoothing = None
        if args.smooth and not interrupted:
            try:
                smoothing = smooth_outputs(out, seq, _smooth_config(args))
            except KeyboardInterrupt:  # the per-frame files are intact: every rewrite is atomic
                interrupted = True
        report = _report(seq, args, read_frames_csv(os.path.join(out, "frames.csv")), stats, out, interrupted)
        report["smoother"] = smoothing or dict(applied=False)
        write_report(out, report)
    _summary(report, out)
    if interrupted:
        return 130
    return 0 if report["poses"] > 0 else 1


def _smooth_config(args):
    from .errors import UserError
    from .smooth import SmoothConfig

    for name, v in (("--smooth-rate", args.smooth_rate), ("--smooth-velocity", args.smooth_velocity)):
        if not (np.isfinite(v) and v > 0):
            raise UserError(f"{name} must be a positive number, got {v}")
    return SmoothConfig(rate_walk_deg=float(args.smooth_rate), velocity_walk=float(args.smooth_velocity))


def smooth_outputs(out: str, seq, cfg) -> dict:
    """The smoother's pass over a finished run, from its own files (nothing kept in memory while
    tracking): frames.csv, detections.csv and poses.tum are read back, every ``ok`` frame's pose is
    refined by :func:`pipeline.smooth.smooth_poses`, the per-frame fits are kept in
    ``poses_per_frame.tum`` and poses.tum and frames.csv are rewritten, each atomically, so an
    interruption leaves either the old files or the new ones.  Frames ``ambiguous`` (labels known
    only up to the target's symmetry) keep their own pose."""
    import csv
    import shutil

    from .sequence import FRAME_FIELDS, _fmt, read_frames_csv
    from .smooth import Observation, smooth_poses
    from .tum import format_tum_line, read_tum

    t_start = time.perf_counter()
    cam, tgt = seq.camera, seq.target
    rows = read_frames_csv(os.path.join(out, "frames.csv"))
    posed = [r for r in rows if r["status"] in ("ok", "ambiguous")]
    stamps, Rs, ts = read_tum(os.path.join(out, "poses.tum"))
    if len(posed) != len(Rs):  # not the files this run wrote: leave them alone
        return dict(applied=False, reason="poses.tum and frames.csv disagree")
    dets: dict = {}
    with open(os.path.join(out, "detections.csv"), newline="") as fh:
        for rec in csv.DictReader(fh):
            dets.setdefault(int(rec["frame"]), []).append((rec["id"], float(rec["u"]), float(rec["v"])))
    index = {e: i for i, e in enumerate(tgt.ids)}
    points = {k: (np.array([(u, v) for _, u, v in d]), tgt.positions[[index[e] for e, _, _ in d]])
              for k, d in dets.items()}  # frame -> (labelled pixels, their emitters' body positions)
    obs, which = [], []
    for j, r in enumerate(posed):
        uv, P = points.get(r["frame"], (np.empty((0, 2)), np.empty((0, 3))))
        if r["status"] != "ok" or len(uv) < 3:
            continue
        obs.append(Observation(float(stamps[j]), P, cam.bearings(uv), Rs[j], ts[j]))
        which.append(j)
    R_s, t_s, done, info = smooth_poses(obs, float(cam.K[0, 0]), cfg)
    n_done = int(done.sum())
    info = dict(applied=True, frames_smoothed=n_done, rate_walk_deg=cfg.rate_walk_deg,
                velocity_walk=cfg.velocity_walk, **info)
    if n_done == 0:
        info["time_s"] = time.perf_counter() - t_start
        return info
    R_new, t_new = Rs.copy(), ts.copy()
    smoothed = np.zeros(len(posed), bool)
    for j, R, t, ok in zip(which, R_s, t_s, done):
        if ok:
            R_new[j], t_new[j], smoothed[j] = R, t, True
    by_frame = {r["frame"]: j for j, r in enumerate(posed)}
    for r in rows:
        j = by_frame.get(r["frame"])
        if j is None:
            continue
        r["smoothed"] = int(smoothed[j])
        r["frame_residual_px"] = r.get("residual_px", float("nan"))
        r["frame_rot_err_deg"] = r.get("rot_err_deg", float("nan"))
        r["frame_trans_err_rel"] = r.get("trans_err_rel", float("nan"))
        if not smoothed[j]:
            continue
        uv, P = points[r["frame"]]
        err = np.linalg.norm(cam.project(P @ R_new[j].T + t_new[j]) - uv, axis=1)
        r["residual_px"] = float(np.sqrt(np.mean(err ** 2)))
        k = r["frame"]
        if seq.gt_R is not None and k < len(seq.gt_R):
            r["rot_err_deg"], r["trans_err_rel"] = pose_errors(R_new[j], t_new[j], seq.gt_R[k], seq.gt_t[k])
    # per-frame fits first (a copy), then the smoothed poses, then the rows that describe them
    p_tum, p_pf = os.path.join(out, "poses.tum"), os.path.join(out, "poses_per_frame.tum")
    shutil.copyfile(p_tum, p_pf + ".tmp")
    os.replace(p_pf + ".tmp", p_pf)
    with open(p_tum + ".tmp", "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw  (T_cam_target, smoothed; per-frame fits: "
                 "poses_per_frame.tum)\n")
        for s, R, t in zip(stamps, R_new, t_new):
            fh.write(format_tum_line(float(s), R, t) + "\n")
    os.replace(p_tum + ".tmp", p_tum)
    p_csv = os.path.join(out, "frames.csv")
    with open(p_csv + ".tmp", "w", newline="") as fh:
        w = csv.DictWriter(fh, FRAME_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v) for k, v in r.items()})
    os.replace(p_csv + ".tmp", p_csv)
    info["time_s"] = time.perf_counter() - t_start
    return info


def _process_repeated(tracker: Tracker, image, k: int, n: int) -> FrameResult:
    """tracker.process n times from the same state; the last result with the fastest stage times."""
    if n <= 1:
        return tracker.process(image, k)
    state = (list(tracker.history), tracker.ambiguous)
    best = None
    for i in range(n):
        tracker.history, tracker.ambiguous = list(state[0]), state[1]
        r = tracker.process(image, k)
        if best is None or r.time_us < best[0]:
            best = (r.time_us, r.detect_us, r.label_us, r.solve_us)
    r.detect_us, r.label_us, r.solve_us = best[1:]
    return r


def _finish_row(writers, row, bar):
    writers.frame(row)
    if bar:
        bar.update(1)


def _overlay(out, k, image, cam, tgt, r, dets, pose, ap):
    import cv2

    img = __import__("pipeline.sequence", fromlist=["draw_overlay"]).draw_overlay(
        image, cam, tgt, r.blobs.uv, [(d[0], d[1:]) for d in dets], pose, ap)
    path = os.path.join(out, "overlay", f"{k:06d}.png")
    cv2.imwrite(path + ".tmp.png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    os.replace(path + ".tmp.png", path)


def _med(rows, key):
    v = np.array([r[key] for r in rows if isinstance(r.get(key), float) and np.isfinite(r[key])])
    return (float(np.median(v)) if v.size else None), v


def _report(seq, args, rows, stats, out, interrupted) -> dict:
    status: dict = {}
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
    good = [r for r in rows if r["status"] in ("ok", "ambiguous")]
    rep = dict(source=os.path.abspath(args.source), out=os.path.abspath(out), target=seq.target.name,
               camera=f"{seq.camera.width}x{seq.camera.height} {seq.camera.model}",
               frames=len(rows), frames_read=sum(r["status"] not in ("unreadable",) for r in rows),
               poses=len(good), status=status, interrupted=interrupted,
               gauss_newton=bool(args.gauss_newton))
    med_rot, rot = _med(good, "rot_err_deg")
    med_tr, tr = _med(good, "trans_err_rel")
    if rot.size:
        rep.update(median_rot_err_deg=med_rot, median_trans_err_rel=med_tr,
                   speed_score=float(np.mean(np.radians(rot) + tr)) if rot.size == tr.size else None)
        f_rot_m, f_rot = _med(good, "frame_rot_err_deg")
        f_tr_m, f_tr = _med(good, "frame_trans_err_rel")
        if f_rot.size:  # the smoother ran: the per-frame fits' figures too
            rep["per_frame"] = dict(median_rot_err_deg=f_rot_m, median_trans_err_rel=f_tr_m,
                                    speed_score=float(np.mean(np.radians(f_rot) + f_tr))
                                    if f_rot.size == f_tr.size else None)
    times = np.array([r["time_us"] for r in rows if np.isfinite(r.get("time_us", np.nan))])
    if times.size:
        rep["median_time_us"] = float(np.median(times))
        rep["frames_per_s"] = float(1e6 / np.mean(times))
        tt = np.array([r["time_us"] for r in rows if r.get("method") == "track" and np.isfinite(r["time_us"])])
        ts_ = np.array([r["time_us"] for r in rows if r.get("method") in ("search", "codes")
                        and np.isfinite(r["time_us"])])
        rep["frames_per_s_tracking"] = float(1e6 / np.mean(tt)) if tt.size else None
        rep["frames_per_s_search"] = float(1e6 / np.mean(ts_)) if ts_.size else None
        rep["frames_tracked"] = int(tt.size)
    a_good = [r for r in rows if r.get("ap3p_status") == "ok"]
    ap = dict(poses=len(a_good))
    a_rot_m, a_rot = _med(a_good, "ap3p_rot_err_deg")
    a_tr_m, a_tr = _med(a_good, "ap3p_trans_err_rel")
    if a_rot.size:
        ap.update(median_rot_err_deg=a_rot_m, median_trans_err_rel=a_tr_m,
                  speed_score=float(np.mean(np.radians(a_rot) + a_tr)))
    a_t = np.array([r["ap3p_us"] for r in a_good if "ap3p_us" in r])
    if a_t.size:
        ap["median_time_us"] = float(np.median(a_t))
    rep["ap3p"] = ap
    if stats["lab_checked"]:
        rep["label_accuracy"] = dict(frames_checked=stats["lab_checked"], frames_all_right=stats["lab_right"],
                                     median_centroid_err_px=float(np.median(stats["cerr"])) if stats["cerr"] else None)
    from .sequence import make_plots

    try:
        rep["plots"] = make_plots(out, rows) if rows else []
    except Exception as exc:  # plots are a convenience: never lose the report over them
        print(f"orthopose track: warning: plots not written ({exc})", file=sys.stderr)
        rep["plots"] = []
    return rep


def _summary(r: dict, out: str) -> None:
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    a = r.get("ap3p", {})
    st = ", ".join(f"{k} {v}" for k, v in sorted(r["status"].items()))
    lines = [
        f"orthopose track: {r['frames']} frames, {r['poses']} poses ({st})"
        + ("  [interrupted]" if r.get("interrupted") else ""),
        f"  {'':28s}{'orthopose':>14s}{'OpenCV AP3P':>14s}",
        f"  {'poses':28s}{r['poses']:>14d}{a.get('poses', 0):>14d}",
        f"  {'median rotation error, deg':28s}{f(r.get('median_rot_err_deg'), '.4f'):>14s}"
        f"{f(a.get('median_rot_err_deg'), '.4f'):>14s}",
        f"  {'median transl. error / range':28s}{f(r.get('median_trans_err_rel'), '.5f'):>14s}"
        f"{f(a.get('median_trans_err_rel'), '.5f'):>14s}",
        f"  {'SPEED score':28s}{f(r.get('speed_score'), '.5f'):>14s}{f(a.get('speed_score'), '.5f'):>14s}",
    ]
    pf = r.get("per_frame")
    if pf:
        sm = r.get("smoother", {})
        lines.append(f"  smoother: {sm.get('frames_smoothed', 0)} of {r['poses']} poses refined from the frames "
                     f"around them; each frame on its own: rotation {f(pf.get('median_rot_err_deg'), '.4f')} deg, "
                     f"translation / range {f(pf.get('median_trans_err_rel'), '.5f')} (--no-smooth)")
    n_amb = r["status"].get("ambiguous", 0)
    if n_amb:
        lines.append(f"  note: {n_amb} frame(s) 'ambiguous': without identity codes this target is symmetric, so "
                     "its pose is known only up to that symmetry; give emitters colour or blink codes in the "
                     "target YAML (see data/sample/make_sample.sh)")
    if r.get("label_accuracy"):
        la = r["label_accuracy"]
        lines.append(f"  labels vs emitters.csv: {la['frames_all_right']}/{la['frames_checked']} frames all right, "
                     f"median centroid error {f(la.get('median_centroid_err_px'), '.3f')} px")
    if r.get("frames_per_s"):
        lines.append(f"  detect+label+solve: {r['frames_per_s']:.0f} frames/s "
                     f"(tracking {f(r.get('frames_per_s_tracking'), '.0f')}, "
                     f"search {f(r.get('frames_per_s_search'), '.0f')}; decoding excluded)")
    lines.append(f"  results in {out}/ (poses.tum, frames.csv, detections.csv, report.md)")
    print("\n".join(lines))
