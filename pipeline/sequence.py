"""Frame sources (sequence folder, glob of images, video file) and the result writers of ``orthopose track``.

Sources
-------
* a **sequence folder** (DESIGN.md): ``frames/`` (PNG/TIFF, 8 or 16 bit, mono or RGB), ``camera.yaml``,
  ``target.yaml``, optional ``groundtruth.tum`` (one line a frame, in frame order) and ``emitters.csv``;
  a folder of images without ``frames/`` works too;
* a **glob** of images (``'shots/*.png'``): camera and target from ``--camera``/``--target`` or from the
  YAML files next to the images or one folder up;
* a **video** file (``.mp4 .avi .mkv .mov .webm``): frames in order, time from the container's frame rate.

Frames are decoded to ``(H, W)`` or ``(H, W, 3)`` RGB arrays keeping their bit depth.  An unreadable frame
(corrupt, truncated) comes back as ``image=None`` with the reason, so the tracker can skip it and say so.

Writers
-------
Every per-frame output is a line-oriented file flushed after each frame (``poses.tum``, ``ap3p.tum``,
``frames.csv``, ``detections.csv``), so an interrupted run leaves valid files for the frames it finished;
``report.json`` / ``report.md`` and the plots are written (temp name, then rename) at the end, also after
Ctrl-C.
"""
from __future__ import annotations

import csv
import glob as _glob
import json
import os
import warnings
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera, load_camera
from .errors import UserError
from .target import Target, load_target
from .tum import format_tum_line, read_tum

IMAGE_EXT = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm")
VIDEO_EXT = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".mpg", ".mpeg")


@dataclass
class Frame:
    index: int
    name: str
    image: np.ndarray | None
    error: str | None = None


@dataclass
class Sequence:
    """An opened source.  ``frames()`` yields :class:`Frame` in order."""

    source: str
    kind: str  # folder | glob | video
    paths: list[str]
    camera: Camera
    target: Target
    timestamps: np.ndarray  # (n,) seconds, one per frame
    fps: float
    root: str | None = None  # folder holding camera/target/groundtruth, if any
    gt_R: np.ndarray | None = None  # (n, 3, 3)
    gt_t: np.ndarray | None = None
    emitters_csv: str | None = None
    n_frames: int = 0
    _video: object = field(default=None, repr=False)

    def __len__(self) -> int:
        return self.n_frames

    def frames(self):
        if self.kind == "video":
            yield from self._video_frames()
            return
        for k, p in enumerate(self.paths):
            img, err = read_image(p)
            yield Frame(k, os.path.basename(p), img, err)

    def _video_frames(self):
        import cv2

        cap = cv2.VideoCapture(self.source)
        k = 0
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                if img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                yield Frame(k, f"{k:06d}", img)
                k += 1
        finally:
            cap.release()

    def timestamp(self, k: int) -> float:
        if k < len(self.timestamps):
            return float(self.timestamps[k])
        return k / self.fps


def read_image(path: str):
    """(image, None) or (None, reason).  Keeps 16 bit; colour as RGB; drops alpha."""
    import cv2

    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        return None, f"cannot read ({exc.strerror})"
    if not data:
        return None, "empty file"
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-16:]:
        return None, "truncated PNG (no IEND chunk)"
    # OpenCV logs its own complaints about a bad file; the caller reports the reason returned here
    log_level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:  # e.g. a header claiming more pixels than OpenCV will allocate
        return None, "not a decodable image (header beyond OpenCV's image size limit)"
    finally:
        cv2.utils.logging.setLogLevel(log_level)
    if img is None or img.size == 0:
        return None, "not a decodable image (corrupt or unsupported)"
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif img.shape[2] == 1:
            img = img[:, :, 0]
    return img, None


def _is_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


def _find_yaml(dirs, name):
    for d in dirs:
        p = os.path.join(d, name)
        if os.path.isfile(p):
            return p
    return None


def open_source(source: str, camera: str | None = None, target: str | None = None,
                fps: float | None = None) -> Sequence:
    """Open a sequence folder, an image glob or a video; raises :class:`UserError` with what to do."""
    src = os.fspath(source)
    root = None
    emitters_csv = None
    if _is_glob(src):
        paths = sorted(p for p in _glob.glob(src) if p.lower().endswith(IMAGE_EXT) and os.path.isfile(p))
        if not paths:
            raise UserError(f"no image files match {src!r} (extensions: {', '.join(IMAGE_EXT)})")
        d = os.path.dirname(os.path.abspath(paths[0]))
        look = [d, os.path.dirname(d)]
        kind = "glob"
        root = d if _find_yaml(look[:1], "camera.yaml") else (os.path.dirname(d)
                                                               if _find_yaml(look[1:], "camera.yaml") else None)
    elif os.path.isdir(src):
        fdir = os.path.join(src, "frames")
        img_dir = fdir if os.path.isdir(fdir) else src
        paths = sorted(os.path.join(img_dir, f) for f in os.listdir(img_dir)
                       if f.lower().endswith(IMAGE_EXT) and not f.startswith(".")
                       and os.path.isfile(os.path.join(img_dir, f)))
        if not paths:
            where = f"{fdir}/" if os.path.isdir(fdir) else f"{src}/ (and there is no frames/ folder)"
            raise UserError(f"no frames in {where}: expected PNG or TIFF images")
        look = [src]
        kind = "folder"
        root = src
    elif os.path.isfile(src) and src.lower().endswith(VIDEO_EXT):
        paths = [src]
        kind = "video"
        root = os.path.dirname(os.path.abspath(src))
        look = [root]
    elif os.path.isfile(src) and src.lower().endswith(IMAGE_EXT):
        paths = [src]
        kind = "glob"
        d = os.path.dirname(os.path.abspath(src))
        look = [d, os.path.dirname(d)]
        root = None
    else:
        raise UserError(f"{src!r} is not a sequence folder, an image glob or a video file")

    cam_spec = camera or _find_yaml(look, "camera.yaml")
    if cam_spec is None:
        raise UserError(f"no camera for {src}: give --camera PRESET|FILE.yaml or put camera.yaml beside the frames")
    tgt_spec = target or _find_yaml(look, "target.yaml")
    if tgt_spec is None:
        raise UserError(f"no target for {src}: give --target 1u|3u|FILE.yaml or put target.yaml beside the frames")
    cam = load_camera(cam_spec)
    tgt = load_target(tgt_spec)
    if len(tgt) < 4:
        raise UserError(f"target {tgt.name!r} has {len(tgt)} emitters; a pose needs at least 4 "
                        "(3 for P3P plus one to choose among its solutions)")
    if not tgt.triples:
        raise UserError(f"target {tgt.name!r} has no right-angle triple of emitters: the tailored P3P needs one")
    if len(tgt) > 16:
        raise UserError(f"target {tgt.name!r} has {len(tgt)} emitters; the pose stage takes at most 16")

    n = len(paths)
    video_fps = None
    if kind == "video":
        import cv2

        cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            raise UserError(f"cannot open video {src} (codec not supported by this OpenCV build?)")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        video_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0) or None
        cap.release()
    gt_R = gt_t = None
    ts = None
    gt_dir = root if kind != "glob" else (root or None)
    if gt_dir and os.path.isfile(os.path.join(gt_dir, "groundtruth.tum")):
        ts_gt, gt_R, gt_t = read_tum(os.path.join(gt_dir, "groundtruth.tum"))
        if len(ts_gt) >= n and kind == "folder":
            ts = ts_gt
        elif kind == "folder":
            warnings.warn(f"groundtruth.tum has {len(ts_gt)} poses for {n} frames: not used for timing/errors")
            gt_R = gt_t = None
        else:
            # a glob may select a subset of frames: match by the frame number in the file name
            idx = [_frame_number(p) for p in paths]
            if all(i is not None and i < len(ts_gt) for i in idx):
                ts, gt_R, gt_t = ts_gt[idx], gt_R[idx], gt_t[idx]
            else:
                gt_R = gt_t = None
    if gt_dir and os.path.isfile(os.path.join(gt_dir, "emitters.csv")) and kind == "folder":
        emitters_csv = os.path.join(gt_dir, "emitters.csv")
    rate = fps or video_fps or 10.0
    if ts is None:
        ts = np.arange(n) / rate
    elif fps is not None:
        ts = np.arange(n) / fps
    return Sequence(src, kind, paths, cam, tgt, np.asarray(ts, float), rate, root, gt_R, gt_t,
                    emitters_csv, n)


def _frame_number(path: str):
    stem = os.path.splitext(os.path.basename(path))[0]
    digits = "".join(c for c in stem if c.isdigit())
    return int(digits) if digits else None


def read_emitters_csv(path: str):
    """emitters.csv -> dict frame -> dict id -> (u, v, visible)."""
    out: dict = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            try:
                f = int(row["frame"])
                out.setdefault(f, {})[row["id"]] = (float(row["u"]), float(row["v"]),
                                                    str(row.get("visible", "1")).strip() in ("1", "True", "true"))
            except (KeyError, ValueError):
                raise UserError(f"{path}: expected columns frame,id,u,v,visible") from None
    return out


# ------------------------------------------------------------------ writers

FRAME_FIELDS = ["frame", "status", "time_us", "blobs", "labelled", "ids", "triple", "candidates",
                "residual_px", "method", "detect_us", "label_us", "solve_us", "hypotheses",
                "rot_err_deg", "trans_err_rel", "ap3p_status", "ap3p_us", "ap3p_rot_err_deg", "ap3p_trans_err_rel",
                "smoothed", "frame_residual_px", "frame_rot_err_deg", "frame_trans_err_rel", "name"]


#: frames.csv columns that hold text; every other column is a number (empty: NaN)
TEXT_FIELDS = {"status", "ids", "triple", "method", "ap3p_status", "name"}


def read_frames_csv(path: str) -> list[dict]:
    """Rows of a frames.csv as dicts: ``frame`` int, text columns str, the rest float (NaN if empty)."""
    rows = []
    with open(path, newline="") as fh:
        for rec in csv.DictReader(fh):
            row: dict = {}
            for k, v in rec.items():
                if k is None:
                    continue
                if k in TEXT_FIELDS:
                    row[k] = v or ""
                elif k == "frame":
                    row[k] = int(v)
                else:
                    row[k] = float(v) if v not in ("", None) else float("nan")
            rows.append(row)
    return rows


class Writers:
    """Line-oriented outputs, flushed after every frame."""

    def __init__(self, out_dir: str):
        os.makedirs(out_dir, exist_ok=True)
        self.out_dir = out_dir
        self._poses = open(os.path.join(out_dir, "poses.tum"), "w")
        self._ap3p = open(os.path.join(out_dir, "ap3p.tum"), "w")
        self._frames_fh = open(os.path.join(out_dir, "frames.csv"), "w", newline="")
        self._frames = csv.DictWriter(self._frames_fh, FRAME_FIELDS, extrasaction="ignore")
        self._frames.writeheader()
        self._det_fh = open(os.path.join(out_dir, "detections.csv"), "w", newline="")
        self._det = csv.writer(self._det_fh)
        self._det.writerow(["frame", "id", "u", "v"])
        for fh in (self._poses, self._ap3p):
            fh.write("# timestamp tx ty tz qx qy qz qw  (T_cam_target)\n")
        self.flush()

    def frame(self, row: dict, pose=None, ap3p=None, timestamp=None, detections=()):
        if pose is not None:
            self._poses.write(format_tum_line(timestamp, *pose) + "\n")
        if ap3p is not None:
            self._ap3p.write(format_tum_line(timestamp, *ap3p) + "\n")
        for eid, u, v in detections:
            self._det.writerow([row["frame"], eid, f"{u:.4f}", f"{v:.4f}"])
        self._frames.writerow({k: _fmt(v) for k, v in row.items()})
        self.flush()

    def flush(self):
        for fh in (self._poses, self._ap3p, self._frames_fh, self._det_fh):
            fh.flush()

    def close(self):
        for fh in (self._poses, self._ap3p, self._frames_fh, self._det_fh):
            try:
                fh.close()
            except OSError:
                pass


def _fmt(v):
    if isinstance(v, float):
        return "" if not np.isfinite(v) else f"{v:.6g}"
    if v is None:
        return ""
    return v


def write_atomic(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def write_report(out_dir: str, report: dict) -> None:
    write_atomic(os.path.join(out_dir, "report.json"), json.dumps(report, indent=2, default=_json_default) + "\n")
    write_atomic(os.path.join(out_dir, "report.md"), report_markdown(report))


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _f(v, fmt):
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def report_markdown(r: dict) -> str:
    a = r.get("ap3p", {})
    lines = [f"# orthopose track: {r.get('source', '')}", "",
             f"- frames: {r['frames']} (read: {r.get('frames_read', r['frames'])})",
             f"- status: " + ", ".join(f"{k} {v}" for k, v in sorted(r.get("status", {}).items())),
             f"- target: {r.get('target')}, camera {r.get('camera')}", "",
             "| | orthopose | OpenCV AP3P |", "|---|---|---|",
             f"| poses | {r['poses']} | {a.get('poses', 0)} |",
             f"| median rotation error (deg) | {_f(r.get('median_rot_err_deg'), '.4f')} | "
             f"{_f(a.get('median_rot_err_deg'), '.4f')} |",
             f"| median translation error / range | {_f(r.get('median_trans_err_rel'), '.5f')} | "
             f"{_f(a.get('median_trans_err_rel'), '.5f')} |",
             f"| SPEED score (mean rot rad + trans rel) | {_f(r.get('speed_score'), '.5f')} | "
             f"{_f(a.get('speed_score'), '.5f')} |",
             f"| median time per frame (us) | {_f(r.get('median_time_us'), '.0f')} | "
             f"{_f(a.get('median_time_us'), '.0f')} (solve only) |", ""]
    pf, sm = r.get("per_frame"), r.get("smoother") or {}
    if pf:
        lines += [f"- smoother: {sm.get('frames_smoothed', 0)} of {r['poses']} poses refined from the frames around "
                  f"them (constant-velocity model, rate walk {sm.get('rate_walk_deg')} deg/s, velocity walk "
                  f"{sm.get('velocity_walk')} m/s, detection noise {_f(sm.get('pixel_sigma'), '.3f')} px); each "
                  f"frame on its own: median rotation error {_f(pf.get('median_rot_err_deg'), '.4f')} deg, "
                  f"translation / range {_f(pf.get('median_trans_err_rel'), '.5f')} (poses_per_frame.tum)", ""]
    if r.get("label_accuracy") is not None:
        la = r["label_accuracy"]
        lines += [f"- labels checked against emitters.csv: {la['frames_checked']} frames, "
                  f"{la['frames_all_right']} all right; median centroid error "
                  f"{_f(la.get('median_centroid_err_px'), '.4f')} px", ""]
    lines += [f"Throughput (detect + label + solve, decoding excluded): "
              f"{_f(r.get('frames_per_s'), '.0f')} frames/s (tracking {_f(r.get('frames_per_s_tracking'), '.0f')}, "
              f"search {_f(r.get('frames_per_s_search'), '.0f')}).", ""]
    if r.get("plots"):
        lines += [f"![{p}]({p})" for p in r["plots"]] + [""]
    return "\n".join(lines)


def make_plots(out_dir: str, rows: list[dict]) -> list[str]:
    """errors.png (rotation and translation error per frame, both methods) and detections.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def col(k):
        return np.array([r.get(k) if isinstance(r.get(k), (int, float)) else np.nan for r in rows], float)

    fr = col("frame")
    out = []
    if np.isfinite(col("rot_err_deg")).any() or np.isfinite(col("ap3p_rot_err_deg")).any():
        fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
        smoothed = np.nan_to_num(col("smoothed")).any()
        series = [("", "orthopose, smoothed" if smoothed else "orthopose", "C0"), ("ap3p_", "OpenCV AP3P", "C3")]
        if smoothed:
            series.insert(1, ("frame_", "orthopose, each frame alone", "C2"))
        for key, lab, c in series:
            ax[0].semilogy(fr, col(f"{key}rot_err_deg"), ".", ms=3, color=c, label=lab)
            ax[1].semilogy(fr, col(f"{key}trans_err_rel"), ".", ms=3, color=c, label=lab)
        ax[0].set_ylabel("rotation error (deg)")
        ax[1].set_ylabel("translation error / range")
        ax[1].set_xlabel("frame")
        ax[0].legend()
        for a in ax:
            a.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        _savefig(fig, os.path.join(out_dir, "errors.png"))
        plt.close(fig)
        out.append("errors.png")
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(fr, col("blobs"), "-", lw=1, label="blobs detected")
    ax.plot(fr, col("labelled"), "-", lw=1, label="emitters labelled")
    bad = np.array([r.get("status") != "ok" for r in rows])
    if bad.any():
        ax.plot(fr[bad], np.zeros(bad.sum()), "x", color="C3", label="no pose")
    ax.set_xlabel("frame")
    ax.set_ylabel("count")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    _savefig(fig, os.path.join(out_dir, "detections.png"))
    plt.close(fig)
    out.append("detections.png")
    return out


def _savefig(fig, path):
    tmp = f"{path}.tmp{os.getpid()}.png"
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, path)


def draw_overlay(image: np.ndarray, camera: Camera, target: Target, uv, labels, pose=None, ap3p=None) -> np.ndarray:
    """An 8-bit RGB copy of the frame with blobs (yellow), labels, and the box and axes from our pose (green)
    and AP3P's (magenta)."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (img.astype(np.float64) / max(float(img.max()), 1.0) * 255).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    img = np.ascontiguousarray(img.copy())
    s = 2 if img.shape[1] < 800 else 1  # upscale small frames so labels are readable
    if s > 1:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)

    def P(p):
        return (int(round((p[0] + 0.5) * s - 0.5)), int(round((p[1] + 0.5) * s - 0.5)))

    for q in np.asarray(uv).reshape(-1, 2):
        cv2.circle(img, P(q), 4 * s, (255, 220, 0), 1, cv2.LINE_AA)
    for eid, q in labels:
        cv2.putText(img, eid, (P(q)[0] + 5 * s, P(q)[1] - 4 * s), cv2.FONT_HERSHEY_SIMPLEX, 0.3 * s,
                    (255, 255, 255), 1, cv2.LINE_AA)
    box = target.box if target.box is not None else np.ptp(target.positions, axis=0)
    h = np.asarray(box, float) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    L = float(np.max(h)) * 1.2
    for pose_, colour in ((ap3p, (255, 0, 255)), (pose, (0, 255, 0))):
        if pose_ is None:
            continue
        R, t = pose_
        pc = camera.project(corners @ R.T + t)
        for a, b in edges:
            if np.all(np.isfinite(pc[[a, b]])):
                cv2.line(img, P(pc[a]), P(pc[b]), colour, 1, cv2.LINE_AA)
        ax = camera.project(np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, L]]) @ R.T + t)
        for k, c in zip(range(1, 4), ((255, 0, 0), (0, 255, 0), (0, 128, 255))):
            if np.all(np.isfinite(ax[[0, k]])):
                cv2.line(img, P(ax[0]), P(ax[k]), c if colour == (0, 255, 0) else colour, 1, cv2.LINE_AA)
    return img
