"""Synthetic calibration views of a planar board, rendered exactly by inverse mapping.

No rasteriser is needed for a plane: every output pixel is supersampled on an
n x n grid of points at ``u + (k + 0.5)/n - 0.5`` (a box filter centred on the
pixel centre, OpenCV's convention), each point is undistorted to a ray with the
camera model (``Camera.undistort_normalized``, the exact inverse of
``Camera.project``), the ray meets the board plane, and the printed board is
sampled there (analytically for a chessboard, by nearest texel of OpenCV's
own ChArUco image otherwise, square edges on texel edges).  The mean over the
samples is the pixel's reflectance; then contrast, optional Gaussian blur
(symmetric, so it moves no corner), Gaussian noise and 8-bit quantisation.

Each view is a pure function of (seed, view index).

Output folder::

    views/000000.png ...     the images
    camera.yaml              the true camera (OpenCV FileStorage), camera_ros.yaml beside it
    board_poses.tum          T_cam_board per view (timestamp = view index), TUM format
    board_poses.csv          view,file,rx,ry,rz,tx,ty,tz (Rodrigues vector, metres)
    corners.csv              view,id,X,Y,u,v,in_image: true (distorted) pixel of every inner corner
    board.txt                the --board spec (and --legacy)
"""
from __future__ import annotations

import os

import numpy as np

from pipeline.camera import Camera
from pipeline.errors import UserError


def _rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(axis_angle))
    if th < 1e-15:
        return np.eye(3)
    k = np.asarray(axis_angle, float) / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


class RayMap:
    """Normalised ray of every supersample point of the image, computed once per camera.

    The exact inverse (``Camera.undistort_normalized``) is evaluated at every
    pixel centre of a one-pixel-padded grid; the sub-pixel sample rays come from
    the second-order Taylor expansion of that smooth map (central differences),
    which is exact to ~1e-6 px for the lens models here and 16x cheaper than
    undistorting every sample.
    """

    def __init__(self, camera: Camera, supersample: int = 4):
        n = int(supersample)
        if n < 1 or n > 8:
            raise UserError(f"--supersample must be 1..8, got {supersample}")
        self.n = n
        w, h = camera.width, camera.height
        uu, vv = np.meshgrid(np.arange(-1, w + 1, dtype=float), np.arange(-1, h + 1, dtype=float))
        m = camera.undistort_normalized(np.stack([uu, vv], axis=-1))  # (h+2, w+2, 2)
        c = m[1:-1, 1:-1]
        du = (m[1:-1, 2:] - m[1:-1, :-2]) / 2
        dv = (m[2:, 1:-1] - m[:-2, 1:-1]) / 2
        duu = m[1:-1, 2:] - 2 * c + m[1:-1, :-2]
        dvv = m[2:, 1:-1] - 2 * c + m[:-2, 1:-1]
        duv = (m[2:, 2:] - m[2:, :-2] - m[:-2, 2:] + m[:-2, :-2]) / 4
        self.xy = np.empty((h, n, w, n, 2), np.float32)
        for i in range(n):
            for j in range(n):
                # "n-rooks" pattern: the n*n samples take n*n distinct columns and rows, at
                # (m + 0.5)/n^2 - 0.5, so an edge along a pixel axis is resolved to 1/n^2 px (a
                # plain n x n grid leaves axis-aligned edges quantised to 1/n px and biased)
                a = (i * n + j + 0.5) / (n * n) - 0.5
                b = (j * n + i + 0.5) / (n * n) - 0.5
                self.xy[:, i, :, j] = c + a * du + b * dv + 0.5 * a * a * duu + 0.5 * b * b * dvv + a * b * duv


def view_pose(board, camera: Camera, rng: np.random.Generator, cell: tuple[float, float],
              size_range=(0.4, 0.7), tilt_range_deg=(20.0, 50.0), max_tries: int = 400):
    """A realistic board pose whose whole paper is in the image.

    The board centre aims at a random point of the image cell ``cell``
    (fractions of width/height), tilted by 20-50 degrees about a random axis in
    the image plane and rolled by up to +-40 degrees, at the distance that
    makes its diagonal ``size_range`` of the image diagonal.  A board aimed
    off-centre is then slid (at constant depth) as far towards the image
    border of its cell as it fits, so that views cover the edges and corners
    of the image where the distortion is strongest.
    """
    W, H = board.extent
    centre = np.array([W / 2, H / 2, 0.0])
    paper = board.paper_corners()
    # points along the paper's edges (distortion bends them)
    edge = np.concatenate([paper[i] + np.linspace(0, 1, 16)[:, None] * (paper[(i + 1) % 4] - paper[i])
                           for i in range(4)])
    diag_m = float(np.hypot(paper[2, 0] - paper[0, 0], paper[2, 1] - paper[0, 1]))
    img_diag = float(np.hypot(camera.width, camera.height))

    def fits(R, t):
        Xc = edge @ R.T + t
        if np.any(Xc[:, 2] < 0.05):
            return False
        uv = camera.project(Xc)
        if not np.all(np.isfinite(uv)):
            return False
        if (uv[:, 0].min() < 3 or uv[:, 1].min() < 3 or uv[:, 0].max() > camera.width - 4
                or uv[:, 1].max() > camera.height - 4):
            return False
        # the projection must stay where the distortion model is one-to-one: round trip
        back = camera.project(camera.bearings(uv))
        if np.max(np.abs(back - uv)) > 1e-6:
            return False
        # facing the camera, not grazing
        view_dir = R @ centre + t
        return np.dot(R[:, 2], view_dir) / np.linalg.norm(view_dir) >= np.cos(np.deg2rad(70))

    cw, ch = cell
    push = np.array([(cw[0] + cw[1]) / 2 - 0.5, (ch[0] + ch[1]) / 2 - 0.5])
    shrink = 1.0
    for attempt in range(max_tries):
        if attempt and attempt % 60 == 0:
            shrink *= 0.85
        fu = rng.uniform(*cw)
        fv = rng.uniform(*ch)
        target = np.array([fu * (camera.width - 1), fv * (camera.height - 1)])
        tilt = np.deg2rad(rng.uniform(*tilt_range_deg))
        phi = rng.uniform(0, 2 * np.pi)
        roll = np.deg2rad(rng.uniform(-40, 40))
        R = _rodrigues(tilt * np.array([np.cos(phi), np.sin(phi), 0.0])) @ _rodrigues([0, 0, roll])
        frac = rng.uniform(*size_range) * shrink
        dist = camera.fx * diag_m / (frac * img_diag)
        b = camera.bearings(target)
        t = dist * b / b[2] - R @ centre
        if not fits(R, t):
            continue
        if np.hypot(*push) > 1e-9:
            # slide towards the cell's border by up to the whole image, bisecting on "still fits"
            step = np.array([push[0], push[1], 0.0]) / np.hypot(*push) * t[2]
            lo, hi = 0.0, 1.0
            reach = rng.uniform(0.2, 0.7)  # part of the way: not always flush with the border
            for _ in range(14):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if fits(R, t + mid * step) else (lo, mid)
            t = t + reach * lo * step
        return R, t
    raise UserError(f"could not place the board ({board.describe()}) wholly inside the "
                    f"{camera.width}x{camera.height} image; use a smaller board or another camera")


def render_view(board, camera: Camera, R: np.ndarray, t: np.ndarray, raymap: RayMap, rng: np.random.Generator,
                texture=None, noise: float = 1.0, blur: float = 0.0, occlude: bool = False) -> np.ndarray:
    """One 8-bit grey image of the board at pose (R, t)."""
    import cv2

    h, w = camera.height, camera.width
    # plane through t with normal R[:,2]; ray (x, y, 1) * lam
    nrm = R[:, 2]
    d0 = float(nrm @ t)
    black = rng.uniform(15, 45)
    white = rng.uniform(175, 235)
    background = rng.uniform(50, 110)
    out = np.empty((h, w), np.float64)
    Rt = R.T
    for r0 in range(0, h, 64):
        r1 = min(h, r0 + 64)
        xy = raymap.xy[r0:r1].astype(np.float64)
        denom = nrm[0] * xy[..., 0] + nrm[1] * xy[..., 1] + nrm[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = d0 / denom
        Xc0 = lam * xy[..., 0] - t[0]
        Xc1 = lam * xy[..., 1] - t[1]
        Xc2 = lam - t[2]
        Xb = Rt[0, 0] * Xc0 + Rt[0, 1] * Xc1 + Rt[0, 2] * Xc2
        Yb = Rt[1, 0] * Xc0 + Rt[1, 1] * Xc1 + Rt[1, 2] * Xc2
        refl = board.sample(Xb, Yb, texture)
        val = np.where(np.isfinite(refl) & (lam > 0), black + (white - black) * np.nan_to_num(refl), background)
        out[r0:r1] = val.mean(axis=(1, 3))
    if occlude:
        # a grey blob (a hand, a clamp) over part of the board
        Wb, Hb = board.extent
        c = np.array([rng.uniform(0.15, 0.85) * Wb, rng.uniform(0.15, 0.85) * Hb, 0.0])
        ax = np.array([rng.uniform(0.15, 0.3) * Wb, rng.uniform(0.2, 0.35) * Hb])
        ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        ring = np.stack([c[0] + ax[0] * np.cos(ang), c[1] + ax[1] * np.sin(ang), np.zeros_like(ang)], -1)
        uv = camera.project(ring @ R.T + t)
        mask = np.zeros((h, w), np.uint8)
        cv2.fillPoly(mask, [np.round(uv * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
        a = mask.astype(np.float64) / 255.0
        out = out * (1 - a) + a * rng.uniform(80, 140)
    if blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur, borderType=cv2.BORDER_REPLICATE)
    if noise > 0:
        out = out + rng.normal(0.0, noise, out.shape)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _atomic_write_text(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def render_board_views(out_dir: str, board, camera: Camera, views: int = 20, seed: int = 0,
                       supersample: int = 4, noise: float = 1.0, blur: float = 0.0, occlude: float = 0.0,
                       progress: bool = True) -> dict:
    """Write ``views`` synthetic views of ``board`` seen by ``camera`` into ``out_dir`` (layout above).

    ``occlude`` is the probability that a view gets an occluding blob over
    part of the board; ``blur`` a Gaussian sigma (px) applied to every view.
    """
    import cv2
    from pipeline.tum import write_tum

    if int(views) < 1:
        raise UserError(f"--views must be at least 1, got {views}")
    if noise < 0 or blur < 0 or not (0 <= occlude <= 1):
        raise UserError("--noise and --blur must be >= 0 and --occlude in [0, 1]")
    views = int(views)
    try:
        os.makedirs(os.path.join(out_dir, "views"), exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create output folder {out_dir}: {exc.strerror}") from None
    if not os.access(out_dir, os.W_OK):
        raise UserError(f"output folder {out_dir} is not writable")
    texture = board.texture(64) if board.kind == "charuco" else None
    raymap = RayMap(camera, supersample)
    # board centre cells: a 3x3 grid of the image, visited in a seeded random order, so
    # corners and edges of the image are covered (distortion needs them)
    cells = [((i / 3, (i + 1) / 3), (j / 3, (j + 1) / 3)) for i in range(3) for j in range(3)]
    order = np.random.default_rng([seed, 999_999]).permutation(len(cells))
    obj = board.object_points()
    Rs, ts, files, rows = [], [], [], []
    it = range(views)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="render-board", unit="view")
    for i in it:
        rng = np.random.default_rng([seed, i])
        cell = cells[order[i % len(cells)]]
        if i >= len(cells) * 2:  # beyond two rounds: anywhere
            cell = ((0.1, 0.9), (0.1, 0.9))
        R, t = view_pose(board, camera, rng, cell)
        occ = bool(occlude > 0 and rng.uniform() < occlude)
        img = render_view(board, camera, R, t, raymap, rng, texture, noise, blur, occ)
        name = f"{i:06d}.png"
        path = os.path.join(out_dir, "views", name)
        tmp = path + f".tmp{os.getpid()}.png"
        if not cv2.imwrite(tmp, img):
            raise UserError(f"could not write {path}")
        os.replace(tmp, path)
        uv = camera.project(obj @ R.T + t)
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5) & (uv[:, 1] >= -0.5) & \
                 (uv[:, 1] <= camera.height - 0.5)
        for k in range(len(obj)):
            rows.append(f"{i},{k},{float(obj[k, 0])!r},{float(obj[k, 1])!r},{float(uv[k, 0])!r},{float(uv[k, 1])!r},"
                        f"{int(inside[k])}")
        Rs.append(R)
        ts.append(t)
        files.append(name)
    Rs, ts = np.array(Rs), np.array(ts)
    camera.save(os.path.join(out_dir, "camera.yaml"))
    camera.save_ros(os.path.join(out_dir, "camera_ros.yaml"))
    write_tum(os.path.join(out_dir, "board_poses.tum"), np.arange(views, dtype=float), Rs, ts)
    lines = ["view,file,rx,ry,rz,tx,ty,tz"]
    for i in range(views):
        rv = cv2.Rodrigues(Rs[i])[0].ravel()
        lines.append(f"{i},views/{files[i]}," + ",".join(repr(float(v)) for v in (*rv, *ts[i])))
    _atomic_write_text(os.path.join(out_dir, "board_poses.csv"), "\n".join(lines) + "\n")
    _atomic_write_text(os.path.join(out_dir, "corners.csv"), "view,id,X,Y,u,v,in_image\n" + "\n".join(rows) + "\n")
    _atomic_write_text(os.path.join(out_dir, "board.txt"),
                       board.spec + ("\nlegacy\n" if board.legacy else "\n"))
    return {"views": views, "files": [os.path.join("views", f) for f in files], "R": Rs, "t": ts}


def read_board_poses(path: str) -> tuple[np.ndarray, np.ndarray]:
    """``board_poses.csv`` -> (R (n,3,3), t (n,3))."""
    import cv2

    Rs, ts = [], []
    with open(path) as fh:
        next(fh)
        for line in fh:
            f = line.strip().split(",")
            if len(f) < 8:
                continue
            v = np.array([float(x) for x in f[2:8]])
            Rs.append(cv2.Rodrigues(v[:3])[0])
            ts.append(v[3:])
    return np.array(Rs), np.array(ts)
