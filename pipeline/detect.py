"""Bright-spot detection with sub-pixel centroids.

Frames are 8- or 16-bit (any integer or float dtype works), mono ``(H, W)`` or
colour ``(H, W, 3)`` (channel order as stored, RGB for frames read by
:mod:`pipeline.sequence`).  Detection runs on the per-pixel channel maximum,
so a pure-blue emitter is as visible as a white one.

How it works (full-frame search on 1024x1024 in a few milliseconds of Python):

1. *Threshold from the frame's own statistics*: background = median and noise = the clipped standard
   deviation of a sparse subsample (every 4th row and column); the threshold is
   ``background + max(k_sigma * noise, min_contrast * full_scale)``.
2. *Coarse pre-scan*: an exact block maximum over ``cell x cell`` blocks (strided ``np.maximum``, no
   full-frame labelling).  A block whose maximum is above threshold holds part of a spot; touching hot
   blocks are grouped (connected components on the tiny block map) into candidate windows.
   Max-pooling cannot miss a pixel above threshold, so this is exact, not a heuristic.
3. *Exact work in small windows*: a pixelwise background (:func:`background`: the maximum of grey
   openings with line segments in 8 directions, which removes spots but keeps the sunlit body with its
   edges and corners), spots = 3x3 maxima of the residual above threshold, connected components for the
   size gate, a Gaussian-windowed centroid as the start, second moments for the shape gate, colour.
4. *Final positions*: a least-squares fit of a Gaussian spot plus a background plane to the raw pixels
   within ``fit_radius`` (all lone spots of a frame in one batched Gauss-Newton; spots closer than
   ``group_distance`` fitted jointly).  The plane absorbs the sunlit body next to an emitter at a box
   corner far better than any background subtracted beforehand.  Saturated spots keep the windowed
   centroid.  Spots near a window edge are re-measured in a window centred on them.
5. *Merged spots* (:func:`_split_merged`): a sun glint within a few pixels of an emitter merges with it
   into one peak, pulling the centroid and mixing the colour.  A spot the fit explains badly (residual
   RMS > ``split_rms`` of its amplitude, a fit widened beyond 1.3 PSF sigmas, a clipped top, a chain of
   spots no group fit could take) whose residual is a peak of the frame (not a sunlit body's corner or
   edge, which are steps) is refitted with its neighbours plus one more Gaussian (Levenberg-Marquardt);
   the extra spot stays only if it explains the pixels far better.  Each spot of a split gets its own
   colour.  Closer than ~2 px (1.5 PSF sigmas) a pair is one spot to within the noise and stays one.
6. *Lit box corners* (:func:`_sector_refit`): an emitter at a box vertex sits at the apex of the sunlit
   faces, a step through the spot that the plane cannot represent, so the plane fit pulls the centroid
   into the body (~0.01 px per DN of a 90 degree face).  Fitted spots whose surround (3.5-6 px) shows
   structure above the noise, with no other spot within 5.5 px, are refitted over a 6 px disk with the
   Gaussian, the plane and 3 angular harmonics about the faces' common vertex (fitted too: a corner a
   pixel or two off the emitter).  Spots on a dark surround keep the plane fit.

When tracking, :func:`detect` takes ``windows`` (boxes around predicted positions, see
:func:`windows_around`), skips steps 1-2 and takes the threshold from the windows' border pixels.  The
windows, each grown by ``mosaic_pad`` real pixels, are stacked into one small mosaic and step 3 runs
once on it (one set of morphology and labelling calls per frame instead of one per window; a spot counts
for the window whose core holds its peak).  RGB frames: the channel maximum is only ever computed where
it is read (windows, the statistics' subsample, the pre-scan's block maxima), never over the frame.
Integer frames take their medians from a histogram.

Known limit: an emitter must outshine the sunlit body around it.  With the renderer's default sun
(``--sun-intensity 8``) the lit face reaches ~110 DN where the emitters peak at ~110-160 DN: the
emitters on the face's corners are not separable from the face by brightness or shape (a red or blue
emitter is no brighter than the face in the channel maximum) and 2-3 of 4 are found, so no pose.
(Detecting on chroma would recover coloured emitters on a grey body, not white ones.)

Pixels follow OpenCV: the centre of the top-left pixel is (0, 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["DetectConfig", "Blobs", "FrameStats", "frame_stats", "detect", "windows_around", "block_max"]


@dataclass
class DetectConfig:
    """Knobs of the detector (defaults suit the renderer and typical star-tracker-like optics).

    k_sigma: threshold above background in units of the noise.
    min_contrast: floor of the threshold above background, fraction of full scale.
    min_area, max_area: gates on the number of pixels above threshold.
    max_elongation: gate on sqrt(largest / smallest eigenvalue) of the spot's second moments
        (streaks and merged pairs of spots are rejected).
    pad: pixels the component is grown by for the centroid.
    background_kernel: side of the grey opening that estimates the pixelwise background (wider than a spot).
    body_contrast: a spot on a bright region (sunlit body) must exceed its local background by this fraction.
    cell: block size of the coarse pre-scan.
    max_blobs: keep at most this many blobs, the brightest (by flux) first.
    fit_iterations: Gauss-Newton steps of the batched spot fit (full-frame search).
    window_fit_iterations, window_background_orientations: the same and the background's line directions
        when tracking (``windows`` given): spots start next to their predictions, a few pixels from
        anything else, and the fit on the raw pixels sets the positions either way.
    split_rms: a fitted spot whose residual RMS exceeds this fraction of its amplitude (and 3 x the noise) is
        suspected of hiding a second spot (a glint on top of an emitter) and refitted with one more Gaussian.
    split_radius: pixels around a suspect spot that the split fit uses.
    split_max_extra: at most this many spots are split off one suspect.
    sector_radius: disk (px) of the lit-corner refit (0: off); sector_harmonics: angular harmonics of
        its background; sector_contrast: the surround's 10-90 % spread, in noise units, that calls for
        it; sector_iterations: its Gauss-Newton steps (one more while a vertex moves more than
        sector_vertex_tol px); window_sector_iterations: the same when tracking (1: one step from the
        converged plane fit, the vertex at the spot); sector_min_separation: spots closer to another
        keep the plane fit;
        sector_free_vertex: fit the faces' vertex (else it is the spot's centre).
    """

    k_sigma: float = 6.0
    min_contrast: float = 0.02
    min_area: int = 2
    max_area: int = 2500
    max_elongation: float = 3.0
    pad: int = 2
    cell: int = 8
    max_blobs: int = 64
    background_kernel: int = 9
    background_orientations: int = 8
    body_contrast: float = 0.3
    min_separation: float = 2.5
    centroid_sigma: float = 1.5
    centroid_iterations: int = 3
    psf_sigma: float = 1.2
    group_distance: float = 7.0
    fit_radius: float = 3.0
    mosaic_pad: int = 8
    fit_iterations: int = 3
    window_fit_iterations: int = 2
    window_background_orientations: int = 4
    split_rms: float = 0.06
    split_radius: float = 4.0
    split_max_extra: int = 2
    sector_radius: float = 6.0
    sector_harmonics: int = 3
    sector_contrast: float = 6.0
    sector_iterations: int = 2
    sector_min_separation: float = 5.5
    sector_free_vertex: bool = True
    sector_vertex_tol: float = 0.25
    window_sector_iterations: int = 1


@dataclass
class Blobs:
    """Detected spots, brightest first.  ``n`` rows each.

    uv: (n, 2) distorted pixel centroids.  flux: (n,) background-subtracted sum.
    peak: (n,) peak value above background.  area: (n,) pixels above threshold.
    elongation: (n,) >= 1.  saturated: (n,) bool.  colour: (n, 3) channel fluxes scaled to
    max 1 (RGB frames), else None.
    """

    uv: np.ndarray
    flux: np.ndarray
    peak: np.ndarray
    area: np.ndarray
    elongation: np.ndarray
    saturated: np.ndarray
    colour: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    @classmethod
    def empty(cls, colour: bool = False) -> "Blobs":
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z.copy(), np.zeros(0, int), z.copy(), np.zeros(0, bool),
                   np.zeros((0, 3)) if colour else None)

    def take(self, idx) -> "Blobs":
        idx = np.asarray(idx, dtype=int)
        return Blobs(self.uv[idx], self.flux[idx], self.peak[idx], self.area[idx], self.elongation[idx],
                     self.saturated[idx], None if self.colour is None else self.colour[idx], dict(self.info))


@dataclass
class FrameStats:
    background: float
    noise: float
    threshold: float
    full_scale: float


def _full_scale(img: np.ndarray) -> float:
    if img.dtype == np.uint8:
        return 255.0
    if img.dtype == np.uint16:
        return 65535.0
    if np.issubdtype(img.dtype, np.integer):
        return float(np.iinfo(img.dtype).max)
    return 1.0


def _gray(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        g = np.maximum(img[:, :, 0], img[:, :, 1])
        np.maximum(g, img[:, :, 2], out=g)
        return g
    raise ValueError(f"frame must be (H, W) or (H, W, 3), got shape {img.shape}")


class _WindowGray:
    """Channel maximum of an RGB frame computed only for the windows asked for (tracking reads a few
    hundred pixels; converting the whole frame would cost more than the rest of the frame's work)."""

    def __init__(self, rgb: np.ndarray):
        self.rgb = rgb
        self.shape = rgb.shape[:2]
        self.dtype = rgb.dtype

    def __getitem__(self, key):
        w = self.rgb[key]
        g = np.maximum(w[..., 0], w[..., 1])
        return np.maximum(g, w[..., 2], out=g)


def _pixels(gray, Y, X) -> np.ndarray:
    """``gray[Y, X]`` as float64 for in-frame integer coordinates (broadcast arrays): one flat ``take``
    where the frame is contiguous (cheaper than 2-D fancy indexing), the channel maximum of only the
    pixels read for an RGB :class:`_WindowGray`."""
    src = gray.rgb if isinstance(gray, _WindowGray) else gray
    if isinstance(src, np.ndarray) and src.flags.c_contiguous:
        flat = Y * src.shape[1] + X
        if src.ndim == 2:
            return src.ravel().take(flat).astype(np.float64)
        w = src.reshape(-1, src.shape[2]).take(flat, axis=0)
        g = np.maximum(w[..., 0], w[..., 1])
        return np.maximum(g, w[..., 2], out=g).astype(np.float64)
    return np.asarray(gray[Y, X], dtype=np.float64)


def frame_stats(gray: np.ndarray, config: DetectConfig | None = None, step: int = 4) -> FrameStats:
    """Background, noise and threshold of a frame from a sparse subsample (robust: median, MAD)."""
    cfg = config or DetectConfig()
    fs = _full_scale(gray)
    sub = gray[::step, ::step].ravel()
    if sub.size == 0:
        sub = gray.ravel()
    if sub.dtype in (np.uint8, np.uint16):
        # exact medians from a histogram (a partition of the samples costs ~10x more)
        hist = np.bincount(sub, minlength=1)
        cum = np.cumsum(hist)
        n = int(cum[-1])
        lo = int(np.searchsorted(cum, (n - 1) // 2, side="right"))
        hi = int(np.searchsorted(cum, n // 2, side="right"))
        bg = 0.5 * (lo + hi)
        vals = np.arange(hist.size, dtype=np.float64)
        dev = np.abs(vals - bg)
        o = np.argsort(dev, kind="stable")
        cd = np.cumsum(hist[o])
        mad = 0.5 * (float(dev[o][int(np.searchsorted(cd, (n - 1) // 2, side="right"))]) +
                     float(dev[o][int(np.searchsorted(cd, n // 2, side="right"))]))
    else:
        bg = float(np.median(sub))
        mad = float(np.median(np.abs(sub.astype(np.float32) - bg)))
    # MAD of quantised data is coarse (an integer): refine with the standard deviation of the
    # samples near the background (clipped, so spots and bright regions do not count)
    lim = max(5.0 * 1.4826 * mad, 2.0 if np.issubdtype(gray.dtype, np.integer) else 0.0)
    near = sub[np.abs(sub.astype(np.float32) - bg) <= lim]
    noise = float(np.std(near.astype(np.float32))) if near.size > 10 else 1.4826 * mad
    thr = bg + max(cfg.k_sigma * noise, cfg.min_contrast * fs)
    return FrameStats(bg, noise, thr, fs)


def block_max(gray: np.ndarray, cell: int) -> np.ndarray:
    """Exact ``cell x cell`` block maximum, shape ``(ceil(H/cell), ceil(W/cell))``."""
    a = gray[0::cell].copy()
    for i in range(1, cell):
        v = gray[i::cell]
        np.maximum(a[: v.shape[0]], v, out=a[: v.shape[0]])
    b = a[:, 0::cell].copy()
    for i in range(1, cell):
        v = a[:, i::cell]
        np.maximum(b[:, : v.shape[1]], v, out=b[:, : v.shape[1]])
    return b


def windows_around(uv: np.ndarray, radius: float, shape) -> np.ndarray:
    """Boxes ``(n, 4)`` = ``x0, y0, x1, y1`` (exclusive end) of half-size ``radius`` around points, clipped."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    H, W = shape[:2]
    r = int(np.ceil(radius))
    c = np.rint(uv).astype(int)
    box = np.stack([c[:, 0] - r, c[:, 1] - r, c[:, 0] + r + 1, c[:, 1] + r + 1], axis=1)
    box[:, [0, 2]] = box[:, [0, 2]].clip(0, W)
    box[:, [1, 3]] = box[:, [1, 3]].clip(0, H)
    return box[(box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])]


def _merge_boxes(boxes: np.ndarray) -> list[list[int]]:
    """Union overlapping boxes until none overlap (few boxes: simple loop)."""
    out = [list(map(int, b)) for b in boxes]
    merged = True
    while merged and len(out) > 1:
        merged = False
        res: list[list[int]] = []
        for b in out:
            for m in res:
                if b[0] < m[2] and m[0] < b[2] and b[1] < m[3] and m[1] < b[3]:
                    m[0], m[1], m[2], m[3] = min(m[0], b[0]), min(m[1], b[1]), max(m[2], b[2]), max(m[3], b[3])
                    merged = True
                    break
            else:
                res.append(b)
        out = res
    return out


def detect(image: np.ndarray, windows=None, config: DetectConfig | None = None,
           stats: FrameStats | None = None) -> Blobs:
    """Bright spots in a frame.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array, uint8 / uint16 / float.
    windows : optional (m, 4) boxes ``x0, y0, x1, y1`` (exclusive); search only there.
        ``None``: full-frame search (coarse pre-scan, then exact windows).
    config : :class:`DetectConfig`.
    stats : threshold and background; computed from the frame (or, with windows, from the
        window pixels) when not given.

    Returns
    -------
    :class:`Blobs`, brightest first, at most ``config.max_blobs``.
    """
    cfg = config or DetectConfig()
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"frame must be a non-empty (H, W) or (H, W, 3) array, got shape {img.shape}")
    rgb = img if (img.ndim == 3 and img.shape[2] >= 3) else None
    # RGB: the channel maximum only where it is read (windows, the statistics' subsample, the
    # pre-scan's block maxima), never over the whole frame
    gray = _WindowGray(img) if rgb is not None else _gray(img)
    H, W = gray.shape
    if windows is None:
        if rgb is not None:
            st = stats or frame_stats(_gray(img[::4, ::4]), cfg, step=1)
            coarse = _gray(block_max(img[:, :, :3], cfg.cell))
        else:
            st = stats or frame_stats(gray, cfg)
            coarse = block_max(gray, cfg.cell)
        hot = (coarse > st.threshold).astype(np.uint8)
        boxes = _coarse_boxes(hot, cfg.cell, W, H)
    else:
        boxes = np.asarray(windows, dtype=int).reshape(-1, 4)
        if stats is None:
            st = _window_stats(gray, boxes, cfg)
        else:
            st = stats
        boxes = np.array(_merge_boxes(boxes), dtype=int).reshape(-1, 4)
    rows = []
    orient = cfg.background_orientations if windows is None else cfg.window_background_orientations
    if windows is not None and cfg.mosaic_pad > 0 and len(boxes) > 1:
        boxes_left = _detect_mosaic(gray, rgb, boxes, st, cfg, W, H, rows, orient)
    else:
        boxes_left = boxes
    for b in boxes_left:
        rows.extend(list(r) for r in _detect_window(gray, rgb, b, st, cfg, W, H, orientations=orient))
    if cfg.fit_radius > 0:
        _batch_fit(gray, rows, cfg, W, H, iters=cfg.fit_iterations if windows is None else cfg.window_fit_iterations,
                   margin=max(cfg.k_sigma * st.noise, cfg.min_contrast * st.full_scale))
        if cfg.split_max_extra > 0 and cfg.split_rms > 0:
            _split_merged(gray, rgb, rows, st, cfg, W, H)
        if cfg.sector_radius > 0:
            _sector_refit(gray, rows, st, cfg, W, H,
                          cfg.sector_iterations if windows is None else cfg.window_sector_iterations)
    blobs = _to_blobs(rows, rgb is not None)
    if len(blobs) > 1:
        blobs = _dedupe(blobs)
    if len(blobs) > cfg.max_blobs:
        blobs = blobs.take(np.arange(cfg.max_blobs))
    blobs.info.update(threshold=st.threshold, background=st.background, noise=st.noise,
                      windows=int(len(boxes)))
    return blobs


def _detect_mosaic(gray, rgb, boxes, st, cfg, W, H, rows, orientations=None) -> list:
    """Tracking windows in one pass: every window grown by ``mosaic_pad`` real pixels (more than the
    background opening and the re-centring reach), stacked into one tall mosaic, detected once (one set
    of morphology and labelling calls instead of one per window); a spot counts only if its peak lies
    in its own window's core.  Windows whose grown box leaves the frame are returned for the
    per-window path.  The result equals the per-window detection up to the pedestal estimate."""
    P = int(cfg.mosaic_pad)
    g = np.stack([boxes[:, 0] - P, boxes[:, 1] - P, boxes[:, 2] + P, boxes[:, 3] + P], axis=1)
    inside = (g[:, 0] >= 0) & (g[:, 1] >= 0) & (g[:, 2] <= W) & (g[:, 3] <= H)
    if inside.sum() < 2:
        return list(boxes)
    gi = g[inside]
    hs = gi[:, 3] - gi[:, 1]
    ws = gi[:, 2] - gi[:, 0]
    Wm = int(ws.max())
    offs = np.concatenate([[0], np.cumsum(hs)])
    src = rgb if rgb is not None else gray
    mos = np.empty((int(offs[-1]), Wm) + src.shape[2:], dtype=src.dtype)
    if Wm > ws.min():
        mos[...] = np.asarray(st.background, dtype=np.float64).astype(src.dtype)
    for (x0, y0, x1, y1), o, hh in zip(gi.tolist(), offs[:-1].tolist(), hs.tolist()):
        mos[o:o + hh, : x1 - x0] = src[y0:y1, x0:x1]
    if rgb is not None:
        mrgb = mos
        mgray = _gray(mos)
    else:
        mrgb, mgray = None, mos
    Hm = mos.shape[0]
    found = _detect_window(mgray, mrgb, (0, 0, Wm, Hm), st, cfg, Wm, Hm, depth=1, orientations=orientations)
    for r in found:
        mx, my = r[0], r[1]
        t = int(np.searchsorted(offs, my, side="right") - 1)
        t = min(max(t, 0), len(gi) - 1)
        x0, y0, x1, y1 = gi[t]
        u, v = x0 + mx, y0 + (my - offs[t])
        iu, iv = int(round(u)), int(round(v))
        if x0 + P <= iu < x1 - P and y0 + P <= iv < y1 - P:
            rr = list(r)
            rr[0], rr[1] = float(u), float(v)
            rows.append(rr)
    return list(boxes[~inside])


def _coarse_boxes(hot: np.ndarray, cell: int, W: int, H: int) -> np.ndarray:
    import cv2

    if not hot.any():
        return np.zeros((0, 4), int)
    n, _, st, _ = cv2.connectedComponentsWithStats(hot, connectivity=8)
    x, y, w, h = st[1:, 0], st[1:, 1], st[1:, 2], st[1:, 3]
    # grow by one cell each side: the spot's faint wings and the background ring
    boxes = np.stack([(x - 1) * cell, (y - 1) * cell, (x + w + 1) * cell, (y + h + 1) * cell], axis=1)
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, W)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, H)
    return np.array(_merge_boxes(boxes), dtype=int).reshape(-1, 4)


def _hist_median(hist) -> float:
    cum = np.cumsum(hist)
    n = int(cum[-1])
    return 0.5 * (int(np.searchsorted(cum, (n - 1) // 2, side="right")) + int(np.searchsorted(cum, n // 2, side="right")))


def _window_stats(gray, boxes, cfg) -> FrameStats:
    fs = _full_scale(gray)
    if len(boxes) == 0:
        return FrameStats(0.0, 0.0, cfg.min_contrast * fs, fs)
    ring = []
    # (RGB: the border pixels gathered first, their channel maximum taken once)
    src = gray.rgb[..., :3] if isinstance(gray, _WindowGray) else gray
    for x0, y0, x1, y1 in boxes.tolist():
        w = src[y0:y1, x0:x1]
        ring.append(w[0]), ring.append(w[-1]), ring.append(w[:, 0]), ring.append(w[:, -1])
    r = np.concatenate(ring)
    if src is not gray:
        r = r.max(axis=1)
    if r.dtype in (np.uint8, np.uint16):  # exact medians from a histogram
        hist = np.bincount(r.ravel())
        bg = _hist_median(hist)
        dev = np.abs(np.arange(hist.size) - bg)
        o = np.argsort(dev, kind="stable")
        cd = np.cumsum(hist[o])
        n = int(cd[-1])
        mad = 0.5 * (float(dev[o][int(np.searchsorted(cd, (n - 1) // 2, side="right"))]) +
                     float(dev[o][int(np.searchsorted(cd, n // 2, side="right"))]))
        noise = 1.4826 * mad
    else:
        r = r.astype(np.float32)
        bg = float(np.median(r))
        noise = 1.4826 * float(np.median(np.abs(r - bg)))
    return FrameStats(bg, noise, bg + max(cfg.k_sigma * noise, cfg.min_contrast * fs), fs)


_LINE_KERNELS: dict = {}


def _line_kernels(length: int, n: int):
    key = (length, n)
    if key not in _LINE_KERNELS:
        import cv2

        ks = []
        c = length // 2
        for q in range(n):
            a = np.pi * q / n
            k = np.zeros((length, length), np.uint8)
            dx, dy = np.cos(a) * c, np.sin(a) * c
            cv2.line(k, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1, 1)
            ks.append(k)
        _LINE_KERNELS[key] = ks
    return _LINE_KERNELS[key]


def background(img: np.ndarray, length: int = 9, orientations: int = 8) -> np.ndarray:
    """Pixelwise background under compact spots: the maximum over ``orientations`` directions of the grey
    opening with a line segment of ``length`` pixels.

    A spot (narrower than the segment in every direction) is removed by every line opening; the
    sunlit body, its straight edges and its corners all contain a segment in some direction and are kept,
    so an emitter sitting on a body corner is measured against the body, not against the sky.
    (A square opening would trim the corner off and leave it in the spot.)
    """
    import cv2

    f = np.ascontiguousarray(img, dtype=np.float32)
    if orientations <= 0:
        return cv2.morphologyEx(f, cv2.MORPH_OPEN, np.ones((length, length), np.uint8),
                                borderType=cv2.BORDER_REPLICATE)
    out = None
    for k in _line_kernels(length, orientations):
        o = cv2.morphologyEx(f, cv2.MORPH_OPEN, k, borderType=cv2.BORDER_REPLICATE)
        out = o if out is None else np.maximum(out, o, out=out)
    return out


def _detect_window(gray, rgb, box, st: FrameStats, cfg: DetectConfig, W: int, H: int, depth: int = 0,
                   orientations: int | None = None):
    import cv2

    x0, y0, x1, y1 = (int(v) for v in box)
    win = gray[y0:y1, x0:x1]
    if win.size == 0 or not (win > st.threshold).any():
        return []
    wf = win.astype(np.float32)
    h, w = win.shape
    # pixelwise background: grey opening with a kernel wider than a spot (removes spots, keeps the
    # sunlit body and the sky), so spots on the body are measured against the body, not the sky
    kk = cfg.background_kernel
    kernel = np.ones((kk, kk), np.uint8)
    bgimg = background(wf, kk, cfg.background_orientations if orientations is None else orientations)
    resid = wf - bgimg
    thr = max(cfg.k_sigma * st.noise, cfg.min_contrast * st.full_scale)
    binary = (resid > thr) & (resid > cfg.body_contrast * bgimg)
    if not binary.any():
        return []
    # the opening of noise sits below the mean: remove that pedestal
    quiet = ~cv2.dilate(binary.view(np.uint8), kernel).astype(bool)
    if quiet.sum() >= 8:
        resid -= float(resid[quiet].mean())
    n, lab, cst, _ = cv2.connectedComponentsWithStats(binary.view(np.uint8), connectivity=8)
    # spot peaks: 3x3 local maxima of the residual inside the components, brightest first,
    # none closer than min_separation to a brighter one
    mx3 = cv2.dilate(resid, np.ones((3, 3), np.uint8))
    py_, px_ = np.nonzero(binary & (resid >= mx3))
    if py_.size == 0:
        return []
    order = np.argsort(-resid[py_, px_])
    py_, px_ = py_[order].tolist(), px_[order].tolist()
    keep = []
    sep2 = cfg.min_separation ** 2
    for yy, xx in zip(py_, px_):
        if all((yy - y2) ** 2 + (xx - x2) ** 2 >= sep2 for y2, x2 in keep):
            keep.append((int(yy), int(xx)))
    out = []
    sw = cfg.centroid_sigma
    R = int(np.ceil(3 * sw))
    inv2 = 1.0 / (2 * sw * sw)
    by_index: dict = {}
    todo = []  # (index in keep, y, x, area) of the spots measured here, all at once below
    for i, (yy, xx) in enumerate(keep):
        k = lab[yy, xx]
        area = int(cst[k, 4])
        # a spot too close to an interior window edge: measure it again in a window centred on it
        near = ((xx < R + 1 and x0 > 0) or (yy < R + 1 and y0 > 0) or
                (xx >= w - R - 1 and x1 < W) or (yy >= h - R - 1 and y1 < H))
        if near and depth == 0:
            g = R + kk + 2
            nb = (max(x0 + xx - g, 0), max(y0 + yy - g, 0), min(x0 + xx + g + 1, W), min(y0 + yy + g + 1, H))
            sub = _detect_window(gray, rgb, nb, st, cfg, W, H, depth=1, orientations=orientations)
            if sub:
                d = [np.hypot(r[0] - (x0 + xx), r[1] - (y0 + yy)) for r in sub]
                j = int(np.argmin(d))
                if d[j] <= cfg.min_separation + 1.0:
                    by_index[i] = list(sub[j])
            continue
        if area < cfg.min_area or area > cfg.max_area:
            continue
        todo.append((i, yy, xx, area))
    if todo:
        for i, row in zip((t[0] for t in todo), _measure_spots(resid, wf, rgb, bgimg, todo, x0, y0, x1, y1, R,
                                                               inv2, st, cfg)):
            if row is not None:
                by_index[i] = row
    out = [by_index[i] for i in sorted(by_index)]
    out = [list(r) for r in out]
    if cfg.fit_radius > 0 and out:
        _refine(wf, out, x0, y0, cfg)  # skips rows a re-centred window has refined already
    return [tuple(r) for r in out]


def _measure_spots(resid, wf, rgb, bgimg, todo, x0, y0, x1, y1, R, inv2, st, cfg):
    """Windowed centroid, flux, shape and colour of many spots of one window at once (rows as
    :func:`_detect_window` makes them, None for a spot the shape gate rejects).

    The Gaussian-windowed centroid (iterated ``centroid_iterations`` times, over-relaxed, each spot frozen
    once it has converged) is unbiased for a symmetric spot and blind to whatever lies a few pixels away
    (body edges and corners, a neighbouring spot); every spot's ``(2R+1)^2`` window is cut from the
    residual padded with zeros, which weighs exactly like the window clipped to the frame."""
    h, w = resid.shape
    n = len(todo)
    Y0 = np.array([t[1] for t in todo])
    X0 = np.array([t[2] for t in todo])
    area = np.array([t[3] for t in todo])
    off = np.arange(-R, R + 1)
    yy_ = Y0[:, None] + off
    xx_ = X0[:, None] + off
    iy = np.minimum(np.maximum(yy_, 0), h - 1)[:, :, None]
    ix = np.minimum(np.maximum(xx_, 0), w - 1)[:, None, :]
    inside = ((yy_ >= 0) & (yy_ < h))[:, :, None] & ((xx_ >= 0) & (xx_ < w))[:, None, :]
    wgt = np.maximum(resid[iy, ix], 0.0).astype(np.float64)  # (n, 2R+1, 2R+1): [spot, y, x]
    wgt *= inside  # pixels off the window weigh nothing (as if the window were clipped)
    flux = wgt.sum(axis=(1, 2))
    xs = (X0[:, None] + off).astype(np.float64)
    ys = (Y0[:, None] + off).astype(np.float64)
    lox, hix = np.maximum(X0 - R, 0).astype(float), (np.minimum(X0 + R + 1, w) - 1).astype(float)
    loy, hiy = np.maximum(Y0 - R, 0).astype(float), (np.minimum(Y0 + R + 1, h) - 1).astype(float)
    mx, my = X0.astype(np.float64), Y0.astype(np.float64)
    f = 1.0 + 0.8 * cfg.psf_sigma ** 2 / cfg.centroid_sigma ** 2
    active = flux > 0
    ww = np.zeros_like(wgt)
    ssum = np.ones(n)
    for _ in range(max(int(cfg.centroid_iterations), 1)):
        if not active.any():
            break
        gx = np.exp(-((xs - mx[:, None]) ** 2) * inv2)
        gy = np.exp(-((ys - my[:, None]) ** 2) * inv2)
        wi = wgt * gy[:, :, None] * gx[:, None, :]
        si = wi.sum(axis=(1, 2))
        ok = active & (si > 0)
        ww[ok] = wi[ok]
        ssum[ok] = si[ok]
        sd = np.where(ok, si, 1.0)
        nmx = (wi.sum(axis=1) * xs).sum(axis=1) / sd
        nmy = (wi.sum(axis=2) * ys).sum(axis=1) / sd
        # the windowed centroid of a Gaussian spot of width psf_sigma moves only a fraction
        # sw^2 / (sw^2 + psf^2) of the way per step: over-relax so it converges in a few
        nmx, nmy = mx + f * (nmx - mx), my + f * (nmy - my)
        done = (np.abs(nmx - mx) < 1e-4) & (np.abs(nmy - my) < 1e-4)
        mx = np.where(ok, np.minimum(np.maximum(nmx, lox), hix), mx)
        my = np.where(ok, np.minimum(np.maximum(nmy, loy), hiy), my)
        active = ok & ~done
    px, py = ww.sum(axis=1), ww.sum(axis=2)  # (n, 2R+1) per x, per y
    dx, dy = xs - mx[:, None], ys - my[:, None]
    sxx = (px * dx * dx).sum(axis=1) / ssum
    syy = (py * dy * dy).sum(axis=1) / ssum
    sxy = ((ww * dx[:, None, :]).sum(axis=2) * dy).sum(axis=1) / ssum
    tr, det = sxx + syy, sxx * syy - sxy * sxy
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
    l1, l2 = tr / 2 + disc, np.maximum(tr / 2 - disc, 1e-12)
    elong = np.sqrt(l1 / l2)
    keep = (flux > 0) & ~((area >= 6) & (elong > cfg.max_elongation))
    cols = None
    if rgb is not None and keep.any():
        # colour: the spot's pixels (core weights) less the background the detector subtracted, taken
        # as grey (black sky, grey body); identity codes only need a coarse colour
        cp = rgb[y0 + iy, x0 + ix, :3].astype(np.float32) - bgimg[iy, ix][..., None]
        wn = ww / np.maximum(ww.max(axis=(1, 2)), 1e-12)[:, None, None]
        c = np.maximum((cp * wn[..., None]).sum(axis=(1, 2)), 0.0).astype(np.float64)
        cm = c.max(axis=1, keepdims=True)
        cols = np.where(cm > 0, c / np.where(cm > 0, cm, 1.0), 1.0)
    out = []
    # (Python scalars: the same values, without a NumPy scalar per field)
    fs = st.full_scale
    for q, (kq, mxq, myq, fq, pq, aq, eq, wq) in enumerate(zip(
            keep.tolist(), mx.tolist(), my.tolist(), flux.tolist(), resid[Y0, X0].tolist(), area.tolist(),
            elong.tolist(), wf[Y0, X0].tolist())):
        if not kq:
            out.append(None)
            continue
        out.append([x0 + mxq, y0 + myq, fq, pq, aq, eq, wq >= fs, None if cols is None else cols[q], "pending"])
    return out


def _refine(wf, rows, x0, y0, cfg):
    """Final positions: a joint Gaussian + plane fit on the raw pixels, per group of spots closer than
    ``group_distance`` (a lone spot is a group of one).  Saturated spots keep the windowed centroid
    (a clipped top is not a Gaussian)."""
    pts = [(r[0] - x0, r[1] - y0) for r in rows]
    uv = np.array(pts)
    n = len(rows)
    if 1 < n <= 8:  # a few spots (tracking): the neighbour lists in plain Python, the same distances
        gd = cfg.group_distance
        nbrs = [[j for j, (xj, yj) in enumerate(pts)
                 if j != i and math.sqrt((xi - xj) * (xi - xj) + (yi - yj) * (yi - yj)) < gd]
                for i, (xi, yi) in enumerate(pts)]
    elif n > 1:
        dd = np.linalg.norm(uv[:, None] - uv[None], axis=-1)
        np.fill_diagonal(dd, np.inf)
        nbrs = [np.flatnonzero(c).tolist() for c in dd < cfg.group_distance]
    else:
        nbrs = [[]]
    seen: set = set()
    for i in range(n):
        if i in seen:
            continue
        grp, todo = [], [i]
        while todo:
            q = todo.pop()
            if q in seen:
                continue
            seen.add(q)
            grp.append(q)
            todo.extend(nbrs[q])
        if any(rows[q][8] != "pending" for q in grp):
            continue
        if any(rows[q][6] for q in grp) or len(grp) > 4:
            for q in grp:  # a long chain of spots: fitted (and split) later, see _split_merged
                rows[q][8] = "kept" if any(rows[q][6] for q in grp) else "unfit"
                if rows[q][8] == "unfit":
                    _set_rms(rows[q], 1.0)
            continue
        if len(grp) == 1:
            rows[i][8] = "single"  # fitted with every other lone spot of the frame in one batch
            continue
        for q in grp:
            rows[q][8] = "fit"
        rms: list = []
        pos = _fit_gaussians(wf, uv[grp], [rows[q][3] for q in grp], cfg.psf_sigma, cfg.fit_radius, rms_out=rms)
        if pos is not None:
            for q, p in zip(grp, pos):
                rows[q][0], rows[q][1] = x0 + p[0], y0 + p[1]
                _set_rms(rows[q], rms[0] / max(float(rows[q][3]), 1e-6))
        else:  # the fit wandered off: the group is not the spots found (one hidden under another?)
            for q in grp:
                rows[q][8] = "unfit"
                _set_rms(rows[q], 1.0)


_DIAG7 = np.arange(7)


_STENCILS: dict = {}


def _stencil(radius: float):
    """Integer offsets (ox, oy) of the pixels within ``radius`` of a pixel centre (cached)."""
    key = float(radius)
    if key not in _STENCILS:
        R = int(np.floor(radius))
        oy, ox = np.mgrid[-R:R + 1, -R:R + 1]
        disk = (ox * ox + oy * oy) <= radius ** 2 + 0.5
        _STENCILS[key] = (R, ox[disk].astype(float), oy[disk].astype(float), ox[disk], oy[disk])
    return _STENCILS[key]


def _batch_fit(gray, rows, cfg, W, H, iters: int = 3, margin: float = 0.0):
    """Gaussian + background-plane fit of every lone spot at once (batched Gauss-Newton over a disk of
    radius ``fit_radius`` around each spot): the same model as :func:`_fit_gaussians`, a fraction of its
    per-spot cost."""
    idx = [n for n, r in enumerate(rows) if r[8] == "single"]
    if not idx:
        return
    R, ox, oy, oxi, oyi = _stencil(cfg.fit_radius)
    cx = np.array([int(round(rows[n][0])) for n in idx])
    cy = np.array([int(round(rows[n][1])) for n in idx])
    inside = (cx - R >= 0) & (cy - R >= 0) & (cx + R < W) & (cy + R < H)
    idx = [n for n, ok in zip(idx, inside) if ok]
    if not idx:
        return
    cx, cy = cx[inside], cy[inside]
    z = _pixels(gray, cy[:, None] + oyi[None], cx[:, None] + oxi[None])  # (k, P)
    k = len(idx)
    u = np.array([rows[n][0] for n in idx]) - cx  # offsets from the stencil centre
    v = np.array([rows[n][1] for n in idx]) - cy
    A = np.maximum(np.array([rows[n][3] for n in idx], float), 1e-6)
    s = np.full(k, float(cfg.psf_sigma))
    b0 = np.zeros(k)
    bx = np.zeros(k)
    by = np.zeros(k)
    J = np.empty((k, ox.size, 7))
    J[:, :, 4] = 1.0
    J[:, :, 5] = ox
    J[:, :, 6] = oy
    for _ in range(iters):
        dx = ox[None] - u[:, None]
        dy = oy[None] - v[:, None]
        r2 = dx * dx + dy * dy
        s2 = (s * s)[:, None]
        g = np.exp(-r2 / (2 * s2))
        Ag = g * A[:, None]
        res = z - (Ag + b0[:, None] + bx[:, None] * ox + by[:, None] * oy)
        J[:, :, 0] = g
        J[:, :, 1] = Ag * dx / s2
        J[:, :, 2] = Ag * dy / s2
        J[:, :, 3] = Ag * r2 / (s2 * s[:, None])
        Jt = J.transpose(0, 2, 1)
        JtJ = Jt @ J
        JtJ.reshape(k, 49)[:, ::8] *= 1.0 + 1e-9  # the diagonals (a view)
        Jtr = Jt @ res[..., None]
        try:
            step = np.linalg.solve(JtJ, Jtr)[..., 0]
        except np.linalg.LinAlgError:
            return
        step[~np.isfinite(step)] = 0.0
        A = np.maximum(A + step[:, 0], 1e-6)
        du = np.minimum(np.maximum(step[:, 1], -1.0), 1.0)
        dv = np.minimum(np.maximum(step[:, 2], -1.0), 1.0)
        u += du
        v += dv
        s = np.minimum(np.maximum(s + step[:, 3], 0.4), 4.0)
        b0 += step[:, 4]
        bx += step[:, 5]
        by += step[:, 6]
        if max(float(np.abs(du).max()), float(np.abs(dv).max())) < 2e-3:
            break
    rel = np.sqrt(np.add.reduce(res * res, axis=1) / res.shape[1]) / A  # residual RMS of the last iterate, fraction of the amplitude (np.mean's sum / count)
    imax = np.argmax(res, axis=1)  # where a second spot would be (fields 11-15 of the row, see _split_merged)
    peak2 = np.zeros(k, bool)
    # a poor fit, or one widened beyond the PSF (two spots fitted as one), may hide a second spot
    wide = s > 1.3 * cfg.psf_sigma
    bad = np.flatnonzero((rel > cfg.split_rms) | wide) if cfg.split_max_extra > 0 and cfg.split_rms > 0 else []
    if len(bad):
        # (a widened fit is no model to judge a second peak by: the split pass fits and judges it)
        peak2[bad] = wide[bad] | _peaked_batch(gray, W, H, (cx + ox[imax])[bad], (cy + oy[imax])[bad], (cx + u)[bad],
                                   (cy + v)[bad], A[bad], s[bad], margin=margin)
    # (the write-back in Python scalars: the same arithmetic, without a NumPy scalar per operation)
    wrel = 2 * cfg.split_rms
    for n, cq, dq, uq, vq, rq, aq, sq, wq, pxq, pyq, pq in zip(
            idx, cx.tolist(), cy.tolist(), u.tolist(), v.tolist(), rel.tolist(), A.tolist(), s.tolist(),
            wide.tolist(), ox[imax].tolist(), oy[imax].tolist(), peak2.tolist()):
        row = rows[n]
        nu, nv = cq + uq, dq + vq
        if math.isfinite(nu) and math.isfinite(nv) and abs(nu - row[0]) <= 1.5 and abs(nv - row[1]) <= 1.5:
            row[0], row[1] = nu, nv
        row[8] = "fit"
        # a widened fit counts as a poor one (field 9 is what the split pass looks at)
        _set_rms(row, max(rq, wrel if wq else 0.0), rq * aq)
        row.extend([aq, sq, cq + pxq, dq + pyq, pq])


_RINGS: dict = {}


def _ring_mask(ox, oy, r0: float = 3.5):
    """Stencil pixels at least ``r0`` from its centre (cached by stencil size)."""
    key = (ox.size, r0)
    if key not in _RINGS:
        _RINGS[key] = ox * ox + oy * oy >= r0 * r0
    return _RINGS[key]


def _ring_index(ox, oy, r0: float = 3.5):
    """Indices of the stencil pixels at least ``r0`` from its centre (cached by stencil size)."""
    key = ("i", ox.size, r0)
    if key not in _RINGS:
        _RINGS[key] = np.flatnonzero(_ring_mask(ox, oy, r0))
    return _RINGS[key]


_SECTOR_J: dict = {}


def _sector_step(z, wgt, u, v, A, s, ox, oy, K: int):
    """One Gauss-Newton step of :func:`_sector_refit`'s model from the plane fit (harmonic coefficients
    zero, the sectors' vertex at the spot, so the vertex parameters drop out): the same step as the first
    iteration of its loop, with the Jacobian laid out parameter-major (k, npar, P) and the 0/1 weights
    applied once.  Returns the position steps (du, dv), clipped to 0.5 px, or None."""
    k, P = z.shape
    npar = 7 + 2 * K
    key = (P, K)
    if key not in _SECTOR_J:
        _SECTOR_J[key] = (np.eye(npar) * 1e-6, np.stack([np.ones(P), ox, oy]))
    eps, const = _SECTOR_J[key]
    J = np.empty((k, npar, P))
    J[:, 4:7] = const
    dx = ox - u[:, None]
    dy = oy - v[:, None]
    r2 = dx * dx + dy * dy
    inv = 1.0 / np.sqrt(np.maximum(r2, 0.0625))
    inv[r2 <= 0.0625] = 0.0  # the vertex pixel has no angle
    # cos, sin of h theta as the powers of exp(i theta) (the angle-addition recurrence, in complex)
    E = np.empty((k, K, P), complex)
    np.multiply(dx, inv, out=E.real[:, 0])
    np.multiply(dy, inv, out=E.imag[:, 0])
    for h in range(1, K):
        np.multiply(E[:, h - 1], E[:, 0], out=E[:, h])
    J[:, 7:7 + K] = E.real
    J[:, 7 + K:] = E.imag
    s2 = (s * s)[:, None]
    g = np.exp(r2 * (-0.5 / s2), out=J[:, 0])
    Ag = g * A[:, None]
    q = Ag / s2
    np.multiply(q, dx, out=J[:, 1])
    np.multiply(q, dy, out=J[:, 2])
    np.multiply(q * r2, 1.0 / s[:, None], out=J[:, 3])
    J *= wgt[:, None, :]
    JtJ = J @ J.transpose(0, 2, 1)  # (the weights are 0 or 1)
    JtJ += eps
    try:
        step = np.linalg.solve(JtJ, J @ (z - Ag)[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return None
    return np.minimum(np.maximum(step[:, 1], -0.5), 0.5), np.minimum(np.maximum(step[:, 2], -0.5), 0.5)


def _sector_refit(gray, rows, st: FrameStats, cfg: DetectConfig, W: int, H: int, iterations: int | None = None) -> None:
    """Final positions of spots on the corner of a sunlit body.  An emitter at a box vertex sits at the
    apex of the lit faces: the background around it is a set of sectors with their vertex at the spot
    (constant along rays from it), a step through the spot that the fit's plane cannot represent, so
    the fitted centroid is pulled into the lit sector (about 0.01 px per DN of the sector's brightness
    for a 90 degree sector).  Spots whose surround (an annulus out to ``sector_radius``, the other
    spots' fitted Gaussians subtracted) spans more than ``sector_contrast`` x the noise between its
    10th and 90th percentiles are refitted over the whole disk of ``sector_radius`` with the Gaussian,
    the plane and ``sector_harmonics`` angular harmonics about the spot centre (cos k theta, sin k theta:
    any sector profile constant along rays; the first harmonic is what biased the position, higher ones
    are orthogonal to it).  The outer pixels pin the harmonics, so the position costs ~1.5x the
    plane-only fit's noise, paid only by spots on a lit surround.  A dark surround keeps the plane fit."""
    cand = [n for n, r in enumerate(rows) if r[8] == "fit" and not r[6]]
    if not cand:
        return
    R, ox, oy, oxi, oyi = _stencil(cfg.sector_radius)
    # (a handful of spots: the pairwise tests in plain Python, cheaper than a dozen tiny array calls)
    pts = [(float(r[0]), float(r[1])) for r in rows]
    if not all(math.isfinite(x) and math.isfinite(y) for x, y in pts):
        return  # (a NaN position makes every distance test fail)
    sep2 = cfg.sector_min_separation ** 2
    keep, d2s = [], []
    for n in cand:
        x, y = pts[n]
        d2n = [(x - px) ** 2 + (y - py) ** 2 if m != n else math.inf for m, (px, py) in enumerate(pts)]
        # spots closer together than sector_min_separation: the lit faces between them end within the
        # disk, so the surround is no set of sectors from either spot (a far target's box is a blob):
        # plane fit kept
        if min(d2n) >= sep2 and R <= round(x) < W - R and R <= round(y) < H - R:
            keep.append(n)
            d2s.append(d2n)
    if not keep:
        return
    cand = keep
    k = len(cand)
    pc = np.array([pts[n] for n in cand])
    c = np.rint(pc)
    cx, cy = c[:, 0].astype(int), c[:, 1].astype(int)
    z = _pixels(gray, cy[:, None] + oyi, cx[:, None] + oxi)  # (k, P)
    u, v = pc[:, 0] - cx, pc[:, 1] - cy
    amp = [float(r[11]) if len(r) > 12 else max(float(r[3]), 1e-6) for r in rows]
    sig = np.array([float(r[12]) if len(r) > 12 else float(cfg.psf_sigma) for r in rows])
    A = np.array([amp[n] for n in cand])
    s = np.minimum(np.maximum(sig[cand], 0.6), 2.5)
    # every other spot's light is subtracted; pixels within 2 px of another spot's centre are left out
    wgt = z < st.full_scale - 0.5
    reach2 = (R + 4.0 * float(sig.max())) ** 2
    near = [m for m in range(len(rows)) if any(d[m] <= reach2 for d in d2s)]
    if near:
        Xa, Ya = cx[:, None] + oxi, cy[:, None] + oyi
        allp = np.array([pts[m] for m in near])
        e2 = (Xa[:, :, None] - allp[:, 0]) ** 2 + (Ya[:, :, None] - allp[:, 1]) ** 2  # (k, P, m)
        am = np.array([[0.0 if m == n else amp[m] for m in near] for n in cand])  # (k, m): not the spot itself
        z -= (np.exp(e2 * (-0.5 / (sig[near] * sig[near]))) * am[:, None, :]).sum(axis=2)
        wgt &= ~((e2 < 4.0) & (am[:, None, :] > 0)).any(axis=2)
    # the gate: a surround with a step (the lit sectors) or any other structure well above the noise
    dn = st.full_scale / 255.0  # floors in 8-bit DN
    ri = _ring_index(ox, oy)  # only the ring's pixels are sorted (the rest would sort as inf anyway)
    ring = wgt[:, ri]
    nr = ring.sum(axis=1)
    zs = np.sort(np.where(ring, z[:, ri], np.inf), axis=1)
    ik = np.arange(k)
    go = (nr >= 24) & (zs[ik, (0.9 * nr).astype(int)] - zs[ik, (0.1 * nr).astype(int)] >
                       max(cfg.sector_contrast * max(st.noise, dn / 2), 2 * dn))
    if not go.all():
        if not go.any():
            return
        go = np.flatnonzero(go)
    else:
        go = slice(None)
    n_it = max(int(cfg.sector_iterations if iterations is None else iterations), 1)
    K = int(cfg.sector_harmonics)
    if n_it == 1:  # tracking: one step from the plane fit, the vertex at the spot
        z, wgt, u, v, A, s, cx, cy = z[go], wgt[go], u[go], v[go], A[go], s[go], cx[go], cy[go]
        uv = _sector_step(z, wgt, u, v, A, s, ox, oy, K)
        if uv is None:
            return
        du, dv = uv
        good = (du * du + dv * dv <= 1.0) & np.isfinite(du) & np.isfinite(dv)
        cand = np.asarray(cand)[go]
        for q in np.flatnonzero(good).tolist():
            r = rows[cand[q]]
            r[0], r[1] = float(cx[q] + (u[q] + du[q])), float(cy[q] + (v[q] + dv[q]))
        return
    wgt = wgt.astype(np.float64)
    z, wgt, u, v, A, s, cx, cy = z[go], wgt[go], u[go], v[go], A[go], s[go], cx[go], cy[go]
    u0, v0 = u.copy(), v.copy()
    k = len(u)
    free = bool(cfg.sector_free_vertex)
    nb = 3 + 2 * K  # offset, plane, K cosines, K sines
    npar = 4 + nb + (2 if free else 0)
    hk = np.arange(1, K + 1, dtype=float)
    J = np.zeros((k, ox.size, npar))
    J[:, :, 4] = 1.0
    J[:, :, 5] = ox
    J[:, :, 6] = oy
    bg = np.zeros((k, nb))
    a, b = u, v  # the sectors' common vertex: starts at the spot
    dgi = np.arange(npar) * (npar + 1)
    for it in range(n_it + 1):
        last = it >= n_it - 1
        dx = ox - u[:, None]
        dy = oy - v[:, None]
        r2 = dx * dx + dy * dy
        if it and free:
            wx, wy = ox - a[:, None], oy - b[:, None]
            rw2 = wx * wx + wy * wy
        else:  # the vertex is the spot
            wx, wy, rw2 = dx, dy, r2
        inv = 1.0 / np.sqrt(np.maximum(rw2, 0.0625))
        inv[rw2 <= 0.0625] = 0.0  # the vertex pixel has no angle
        c1, s1 = wx * inv, wy * inv
        J[:, :, 7] = c1
        J[:, :, 7 + K] = s1
        for h in range(1, K):  # cos, sin of (h+1) theta by the angle-addition recurrence
            ck, sk = J[:, :, 6 + h], J[:, :, 6 + K + h]
            J[:, :, 7 + h] = ck * c1 - sk * s1
            J[:, :, 7 + K + h] = sk * c1 + ck * s1
        if free and it:
            # d/dtheta of the harmonic series at the current coefficients, times d theta / d(a, b)
            dH = (J[:, :, 7 + K:7 + 2 * K] @ (-hk * bg[:, 3:3 + K])[..., None]
                  + J[:, :, 7:7 + K] @ (hk * bg[:, 3 + K:])[..., None])[..., 0] / np.maximum(rw2, 1.0)
            J[:, :, 4 + nb] = dH * wy
            J[:, :, 5 + nb] = -dH * wx
        s2 = (s * s)[:, None]
        g = np.exp(r2 * (-0.5 / s2))
        Ag = g * A[:, None]
        q = Ag / s2
        J[:, :, 0] = g
        J[:, :, 1] = q * dx
        J[:, :, 2] = q * dy
        J[:, :, 3] = q * r2 / s[:, None]
        res = (z - Ag - (J[:, :, 4:4 + nb] @ bg[..., None])[..., 0]) * wgt
        Jt = (J * wgt[..., None]).transpose(0, 2, 1)
        JtJ = Jt @ J  # (the weights are 0 or 1)
        JtJ.reshape(k, npar * npar)[:, dgi] += 1e-6  # vertex columns are zero in the first step
        try:
            step = np.linalg.solve(JtJ, Jt @ res[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return
        u = u + np.minimum(np.maximum(step[:, 1], -0.5), 0.5)
        v = v + np.minimum(np.maximum(step[:, 2], -0.5), 0.5)
        # one more step when the vertex is still moving (a face's corner off the emitter)
        if last and (it == n_it or not free or not it
                     or float(np.abs(step[:, 4 + nb:6 + nb]).max()) < cfg.sector_vertex_tol):
            break
        A = np.maximum(A + step[:, 0], 1e-6)
        s = np.minimum(np.maximum(s + step[:, 3], 0.4), 4.0)
        bg += step[:, 4:4 + nb]
        if free and it:
            a = a + np.minimum(np.maximum(step[:, 4 + nb], -1.0), 1.0)
            b = b + np.minimum(np.maximum(step[:, 5 + nb], -1.0), 1.0)
            far = (a - u) ** 2 + (b - v) ** 2 > 9.0
            if far.any():
                a, b = np.where(far, u, a), np.where(far, v, b)
        else:
            a, b = u, v
    good = ((u - u0) ** 2 + (v - v0) ** 2 <= 1.0) & np.isfinite(u) & np.isfinite(v)
    cand = np.asarray(cand)[go]
    for q in np.flatnonzero(good).tolist():
        r = rows[cand[q]]
        r[0], r[1] = float(cx[q] + u[q]), float(cy[q] + v[q])


def _set_rms(row, rel: float, absolute: float | None = None):
    """Row fields 9, 10: the spot fit's residual RMS as a fraction of its amplitude, and in DN."""
    if absolute is None:
        absolute = rel * float(row[3])
    while len(row) < 11:
        row.append(float("nan"))
    row[9], row[10] = rel, absolute


def _fit_spots(z, X, Y, u, v, A, s, iters: int = 12, fixed=None):
    """k Gaussians (shared width) plus a background plane fitted to the fixed pixel set ``(X, Y, z)`` by
    Levenberg-Marquardt (a step that raises the cost is refused and the damping raised).  ``fixed`` (k,)
    bool: spots whose position is held (their centre lies outside the pixels: only their wings are seen).
    Returns (u, v, A, s, rms, residual) or None."""
    k = len(u)
    hold = np.zeros(k, bool) if fixed is None else np.asarray(fixed, bool)
    p = np.concatenate([np.asarray(u, float), np.asarray(v, float), np.maximum(np.asarray(A, float), 1e-6),
                        [float(s), 0.0, 0.0, 0.0]])
    npar = p.size
    if z.size < npar + 3:
        return None
    a_cap = 4.0 * max(float(np.max(p[2 * k:3 * k])), float(z.max()) - float(z.min()), 1.0)
    xc, yc = float(X.mean()), float(Y.mean())
    Xo, Yo = X - xc, Y - yc

    def model(p):
        u, v, A, s = p[:k], p[k:2 * k], p[2 * k:3 * k], p[3 * k]
        dx = X[:, None] - u[None]
        dy = Y[:, None] - v[None]
        r2 = dx * dx + dy * dy
        g = np.exp(-r2 / (2 * s * s))
        return z - (g @ A + p[3 * k + 1] + p[3 * k + 2] * Xo + p[3 * k + 3] * Yo), g, dx, dy, r2

    J = np.empty((z.size, npar))
    J[:, 3 * k + 1] = 1.0
    J[:, 3 * k + 2] = Xo
    J[:, 3 * k + 3] = Yo
    res, g, dx, dy, r2 = model(p)
    cost = float(res @ res)
    lam = 1e-3
    for _ in range(iters):
        u, v, A, s = p[:k], p[k:2 * k], p[2 * k:3 * k], p[3 * k]
        Ag = g * A[None]
        J[:, :k] = Ag * dx / (s * s)
        J[:, k:2 * k] = Ag * dy / (s * s)
        J[:, 2 * k:3 * k] = g
        J[:, 3 * k] = (Ag * r2).sum(axis=1) / s ** 3
        if hold.any():
            J[:, :k][:, hold] = 0.0
            J[:, k:2 * k][:, hold] = 0.0
        JtJ = J.T @ J
        Jtr = J.T @ res
        d = np.diag(JtJ).copy()
        for _try in range(6):
            M = JtJ + lam * np.diag(np.maximum(d, 1e-9))
            try:
                step = np.linalg.solve(M, Jtr)
            except np.linalg.LinAlgError:
                return None
            if not np.all(np.isfinite(step)):
                return None
            if hold.any():
                step[:k][hold] = 0.0
                step[k:2 * k][hold] = 0.0
            q = p + step
            q[:2 * k] = p[:2 * k] + np.clip(step[:2 * k], -1.0, 1.0)
            q[2 * k:3 * k] = np.minimum(np.maximum(q[2 * k:3 * k], 1e-6), a_cap)  # a spot seen by its wing only
            q[3 * k] = min(max(q[3 * k], 0.5), 3.0)
            r_new = model(q)
            c_new = float(r_new[0] @ r_new[0])
            if c_new <= cost:
                break
            lam *= 10.0
        else:
            break
        conv = cost - c_new <= 1e-6 * cost
        p, (res, g, dx, dy, r2), cost = q, r_new, c_new
        lam = max(lam / 3.0, 1e-7)
        if conv:
            break
    plane = p[3 * k + 1] + p[3 * k + 2] * Xo + p[3 * k + 3] * Yo
    return p[:k], p[k:2 * k], p[2 * k:3 * k], float(p[3 * k]), float(np.sqrt(cost / z.size)), res, plane


def _peaked(gray, W: int, H: int, x: float, y: float, u, v, A, s: float, core_r: float,
            climb: float = 0.0) -> bool:
    """Is the frame, less the Gaussian spots (u, v, A, s), a peak at (x, y): its values within ``core_r``
    (median) above every value 2 to 3.5 px away?  A spot is; a sunlit body's corner or edge (a step) is not.
    Read from the frame, not the fit's disk, so the step's far side is seen.  ``climb`` > 0: test at the
    highest pixel within that distance of (x, y) instead."""
    cx, cy = int(round(x)), int(round(y))
    x0, x1, y0, y1 = max(cx - 4, 0), min(cx + 5, W), max(cy - 4, 0), min(cy + 5, H)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return False
    Yg, Xg = np.mgrid[y0:y1, x0:x1]
    Xg, Yg = Xg.ravel().astype(float), Yg.ravel().astype(float)
    part = np.asarray(gray[y0:y1, x0:x1], dtype=np.float64).ravel()
    if len(u):
        g = np.exp(-((Xg[:, None] - np.asarray(u)[None]) ** 2 + (Yg[:, None] - np.asarray(v)[None]) ** 2) / (2 * s * s))
        part = part - g @ np.asarray(A, float)
    dn = np.hypot(Xg - x, Yg - y)
    if climb > 0:
        j = int(np.argmax(np.where(dn <= climb, part, -np.inf)))
        x, y = Xg[j], Yg[j]
        dn = np.hypot(Xg - x, Yg - y)
    core, ring = part[dn <= core_r], part[(dn >= 2.0) & (dn <= 3.5)]
    return bool(core.size) and (ring.size == 0 or float(np.median(core)) > float(ring.max()))


_WIN9 = np.mgrid[-4:5, -4:5].reshape(2, -1)  # (dy, dx) offsets of a 9 x 9 window
_D9 = np.hypot(_WIN9[0], _WIN9[1])
_CLIMB9 = np.flatnonzero(_D9 <= 1.5)  # the pixels a climb of 1.5 px may end on
_RING9 = np.array([(np.hypot(_WIN9[0] - _WIN9[0][j], _WIN9[1] - _WIN9[1][j]) >= 2.0) &
                   (np.hypot(_WIN9[0] - _WIN9[0][j], _WIN9[1] - _WIN9[1][j]) <= 3.5) for j in _CLIMB9])


def _peaked_batch(gray, W: int, H: int, x, y, u, v, A, s, margin: float = 0.0) -> np.ndarray:
    """:func:`_peaked` for many lone spots at once (one spot each subtracted, core = one pixel, after a
    climb of 1.5 px), by at least ``margin`` (the detection threshold: a second spot must be one).  Spots
    whose window leaves the frame get True (the per-spot path decides)."""
    xi, yi = np.rint(x).astype(int), np.rint(y).astype(int)
    ok = (xi >= 4) & (yi >= 4) & (xi < W - 4) & (yi < H - 4)
    out = np.ones(len(xi), bool)
    if not ok.any():
        return out
    xi, yi, u, v, A, s = xi[ok], yi[ok], u[ok], v[ok], A[ok], s[ok]
    dy, dx = _WIN9
    Yw = yi[:, None] + dy[None]
    Xw = xi[:, None] + dx[None]  # (m, 81)
    z = _pixels(gray, Yw, Xw)
    ex, ey = Xw - u[:, None], Yw - v[:, None]
    part = z - A[:, None] * np.exp((ex * ex + ey * ey) * (-0.5 / (s * s))[:, None])
    jc = np.argmax(part[:, _CLIMB9], axis=1)
    ring = np.where(_RING9[jc], part, -np.inf).max(axis=1)
    out[ok] = part[np.arange(len(jc)), _CLIMB9[jc]] > ring + margin  # a second spot above the threshold
    return out


def _take_fit(rows, mem, hold, fit, cols, max_move: float) -> None:
    """Members of a joint fit whose position was free and that were never fitted (a chain of spots, a
    failed group fit, a clipped top: clipped pixels are left out of the joint fit) take its result
    (moved at most ``max_move``)."""
    u, v, A, s, rms = fit[:5]
    flux = A * 2 * np.pi * s * s
    for j, q in enumerate(mem):
        r = rows[q]
        if hold[j] or r[8] not in ("unfit", "kept") or np.hypot(u[j] - r[0], v[j] - r[1]) > max_move:
            continue
        r[0], r[1], r[2], r[3] = float(u[j]), float(v[j]), float(flux[j]), float(A[j])
        if cols is not None:
            r[7] = cols[j]
        r[8] = "fit"
        _set_rms(r, rms / max(float(A[j]), 1e-6), rms)


def _split_merged(gray, rgb, rows, st: FrameStats, cfg: DetectConfig, W: int, H: int) -> None:
    """Spots hiding a second one: a sun glint that lands within a couple of pixels of an emitter merges
    with it into one peak (the pair, or a chain of three, is no 3x3 local maximum apart, and the background
    opening may even take a chain for a body edge), so the centroid is pulled towards the glint and the
    colour is a mixture.  Such a spot fits one Gaussian badly (residual RMS above ``split_rms`` of its
    amplitude, and above 3 x the noise, or a clipped top): the pixels within ``split_radius`` of it are
    refitted with every spot whose light reaches them plus one more Gaussian started at the largest residual,
    up to ``split_max_extra`` times; the extra spot is kept only if it explains the pixels far better (RMS
    down to 0.6 x or less), is above the detection threshold, inside the disk, and at least a pixel from
    every other spot.  The suspect and the spots split off it get their positions from the joint fit and,
    in RGB, their own colours (per-channel amplitudes at the fitted shapes), so an emitter under a white
    glint keeps its code.  Clipped pixels are left out of the fit."""
    thr = max(cfg.k_sigma * st.noise, cfg.min_contrast * st.full_scale)
    floor = 3 * max(st.noise, 0.5)
    # suspects: a poor fit, or a clipped top (a glint on an emitter often saturates the pair's peak; those
    # spots were not fitted at all)
    sus = [n for n, r in enumerate(rows) if r[6] or (len(r) > 10 and r[9] > cfg.split_rms and r[10] > floor)]
    if not sus:
        return
    Rs = float(cfg.split_radius)
    Ri = int(np.ceil(Rs))
    reach = Rs + 3.0 * float(cfg.psf_sigma)
    for n in sus:
        r = rows[n]
        if r[8] == "split":
            continue  # placed by an earlier split in this loop
        if len(r) > 15 and not r[15]:
            continue  # a lone spot whose misfit is no second spot (the body's corner or edge next to it)
        if not (math.isfinite(r[0]) and math.isfinite(r[1])):
            continue
        c = np.array(r[:2], float)
        allp = np.array([r[:2] for r in rows], float)
        dist = np.hypot(allp[:, 0] - c[0], allp[:, 1] - c[1])
        mem = [n] + [q for q in np.flatnonzero(dist <= reach).tolist() if q != n]
        cx, cy = int(round(c[0])), int(round(c[1]))
        x0, x1 = max(cx - Ri, 0), min(cx + Ri + 1, W)
        y0, y1 = max(cy - Ri, 0), min(cy + Ri + 1, H)
        if x1 - x0 < 3 or y1 - y0 < 3:
            continue
        Yg, Xg = np.mgrid[y0:y1, x0:x1]
        zg = np.asarray(gray[y0:y1, x0:x1], dtype=np.float64)
        sel = ((Xg - c[0]) ** 2 + (Yg - c[1]) ** 2 <= Rs * Rs + 0.5) & (zg < st.full_scale - 0.5)
        X, Y, z = Xg[sel].astype(float), Yg[sel].astype(float), zg[sel]
        P = allp[mem]
        # held: centres off the disk (only their wings are seen) and spots an earlier split has placed
        hold = (np.hypot(P[:, 0] - c[0], P[:, 1] - c[1]) > Rs) | np.array([rows[q][8] == "split" for q in mem])
        fit = _fit_spots(z, X, Y, P[:, 0], P[:, 1], [max(float(rows[q][3]), 1.0) for q in mem],
                         float(cfg.psf_sigma), fixed=hold)
        if fit is None:
            continue
        if not (fit[4] > cfg.split_rms * max(float(rows[n][3]), 1e-6) and fit[4] > floor):
            if rows[n][8] in ("unfit", "kept"):  # never fitted (a chain of spots, or its group fit failed): take this one
                _take_fit(rows, mem, hold, fit, None, Rs)
            continue
        accepted = None
        for _ in range(int(cfg.split_max_extra)):
            u, v, A, s, rms, res, plane = fit
            if accepted is not None and rms <= cfg.split_rms * float(A[~hold].max()):
                break  # the pixels are explained now: do not split the spots themselves
            i = int(np.argmax(res))
            if not res[i] > thr:
                break
            # what the spots leave (the plane kept) must peak there, or it is the body's corner or edge, a step
            if not _peaked(gray, W, H, X[i], Y[i], u, v, A, s, 0.5):
                break
            # restart the width at the PSF's: one Gaussian stretched over two spots is too wide
            hold = np.r_[hold, False]
            new = _fit_spots(z, X, Y, np.r_[u, X[i]], np.r_[v, Y[i]], np.r_[A, res[i]], float(cfg.psf_sigma),
                             fixed=hold)
            if new is None:
                break
            u2, v2, A2, s2, rms2, res2, plane2 = new
            # the new spot must be a peak of what the other spots leave (the plane kept): within a pixel of its
            # centre above everything 2 px or more away (a sunlit body's corner or edge next to an emitter
            # lowers the residual as much, but as a step, not a peak)
            if not _peaked(gray, W, H, u2[-1], v2[-1], u2[:-1], v2[:-1], A2[:-1], s2, 1.0):
                break
            others = np.vstack([allp, np.stack([u2[:-1], v2[:-1]], axis=1)])
            gap = np.hypot(others[:, 0] - u2[-1], others[:, 1] - v2[-1])
            gap[mem] = np.inf  # the members' own (old) positions: compared with their refitted ones above
            own = np.hypot(u2[:-1] - u2[-1], v2[:-1] - v2[-1])
            ok = (rms2 <= 0.6 * rms and A2[-1] >= thr and 0.6 <= s2 <= 2.5 and own.min() >= 1.0
                  and gap.min() >= 1.0 and np.hypot(u2[-1] - c[0], v2[-1] - c[1]) <= Rs
                  and np.hypot(u2[0] - c[0], v2[0] - c[1]) <= Rs)
            if not ok:
                break
            fit = new
            accepted = new
        if accepted is None:
            if rows[n][8] in ("unfit", "kept"):
                _take_fit(rows, mem, hold, fit, None, Rs)
            continue
        u, v, A, s, rms = accepted[:5]
        k = len(u)
        ex = list(range(len(mem), k))  # the spots split off
        cols = None
        if rgb is not None:
            # per-channel amplitudes at the fitted shapes (linear least squares with a plane per channel)
            g = np.exp(-((X[:, None] - u[None]) ** 2 + (Y[:, None] - v[None]) ** 2) / (2 * s * s))
            M = np.column_stack([g, np.ones_like(X), X - X.mean(), Y - Y.mean()])
            Zc = np.asarray(rgb[y0:y1, x0:x1, :3], dtype=np.float64)[sel]  # (P, 3)
            coef = np.maximum(np.linalg.lstsq(M, Zc, rcond=None)[0][:k], 0.0)  # (k, 3)
            mx = coef.max(axis=1, keepdims=True)
            cols = np.where(mx > 0, coef / np.where(mx > 0, mx, 1), 1.0)
        flux = A * 2 * np.pi * s * s
        for j, q in enumerate(mem):  # the members inside the disk (the suspect first) take the joint fit
            if hold[j] or rows[q][6]:
                continue
            r = rows[q]
            r[0], r[1], r[2], r[3] = float(u[j]), float(v[j]), float(flux[j]), float(A[j])
            if cols is not None:
                r[7] = cols[j]
            r[8] = "split"  # placed by this split: held by any later one
            _set_rms(r, rms / max(float(A[j]), 1e-6), rms)
        for j in ex:
            rows.append([float(u[j]), float(v[j]), float(flux[j]), float(A[j]), int(round(2 * np.pi * s * s)), 1.0,
                         False, None if cols is None else cols[j], "split", float("nan"), float("nan")])


def _fit_gaussians(img, uv0, amp0, sigma0, R, iters: int = 6, plane: bool = True, rms_out: list | None = None):
    """Joint least-squares fit of k Gaussian spots (shared width) plus a background plane to ``img``.

    uv0 (k, 2) start positions (x, y) in window pixels; pixels farther than R from every start
    position are left out.  The plane (offset and two slopes) absorbs a sunlit body behind or beside
    the spot far better than any background subtracted beforehand.  Returns (k, 2) or None if the
    fit fails or wanders more than 1.5 px.
    """
    h, w = img.shape
    k = len(uv0)
    x0 = int(max(np.floor(uv0[:, 0].min()) - R, 0))
    x1 = int(min(np.ceil(uv0[:, 0].max()) + R + 1, w))
    y0 = int(max(np.floor(uv0[:, 1].min()) - R, 0))
    y1 = int(min(np.ceil(uv0[:, 1].max()) + R + 1, h))
    Y, X = np.mgrid[y0:y1, x0:x1]
    X = X.ravel().astype(float)
    Y = Y.ravel().astype(float)
    z = img[y0:y1, x0:x1].ravel().astype(float)
    near = ((X[:, None] - uv0[None, :, 0]) ** 2 + (Y[:, None] - uv0[None, :, 1]) ** 2).min(axis=1) <= R * R + 0.5
    X, Y, z = X[near], Y[near], z[near]
    npar = 3 * k + (4 if plane else 2)
    if z.size < npar + 3:
        return None
    xc, yc = float(uv0[:, 0].mean()), float(uv0[:, 1].mean())
    u = uv0[:, 0].astype(float).copy()
    v = uv0[:, 1].astype(float).copy()
    A = np.maximum(np.asarray(amp0, float), 1e-6)
    s = float(sigma0)
    bg = np.zeros(3)
    J = np.empty((z.size, npar))
    J[:, 3 * k + 1] = 1.0
    if plane:
        J[:, 3 * k + 2] = X - xc
        J[:, 3 * k + 3] = Y - yc
    for _ in range(iters):
        dx = X[:, None] - u[None]
        dy = Y[:, None] - v[None]
        r2 = dx * dx + dy * dy
        g = np.exp(-r2 / (2 * s * s))  # (P, k)
        model = g @ A + bg[0] + (bg[1] * (X - xc) + bg[2] * (Y - yc) if plane else 0.0)
        res = z - model
        Ag = g * A[None]
        J[:, 0:k] = g
        J[:, k:2 * k] = Ag * dx / (s * s)
        J[:, 2 * k:3 * k] = Ag * dy / (s * s)
        J[:, 3 * k] = (Ag * r2).sum(axis=1) / (s ** 3)
        JtJ = J.T @ J
        JtJ.flat[:: npar + 1] *= 1.0 + 1e-9
        try:
            step = np.linalg.solve(JtJ, J.T @ res)
        except np.linalg.LinAlgError:
            return None
        A = np.maximum(A + step[0:k], 1e-6)
        du = np.minimum(np.maximum(step[k:2 * k], -1.0), 1.0)
        dv = np.minimum(np.maximum(step[2 * k:3 * k], -1.0), 1.0)
        u += du
        v += dv
        s = min(max(s + float(step[3 * k]), 0.4), 4.0)
        bg[0] += step[3 * k + 1]
        if plane:
            bg[1:] += step[3 * k + 2:3 * k + 4]
        if max(float(np.abs(du).max()), float(np.abs(dv).max())) < 2e-3:
            break
    out = np.stack([u, v], axis=1)
    if not np.all(np.isfinite(out)) or np.any(np.abs(out - uv0) > 1.5):
        return None
    if rms_out is not None:
        rms_out.append(float(np.sqrt(np.mean(res * res))))
    return out


def _to_blobs(rows, colour: bool) -> Blobs:
    if not rows:
        return Blobs.empty(colour)
    rows.sort(key=lambda r: -r[2])
    uv = np.array([[r[0], r[1]] for r in rows], dtype=float)
    return Blobs(uv, np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
                 np.array([r[4] for r in rows], dtype=int), np.array([r[5] for r in rows]),
                 np.array([r[6] for r in rows], dtype=bool),
                 np.array([r[7] for r in rows], dtype=float) if colour else None)


def _dedupe(blobs: Blobs, tol: float = 0.75) -> Blobs:
    """Drop repeats (a spot found from two overlapping windows); keeps the brighter."""
    uv = blobs.uv
    dx = uv[:, 0, None] - uv[None, :, 0]
    dy = uv[:, 1, None] - uv[None, :, 1]
    d = dx * dx + dy * dy
    close = d < tol * tol
    if int(close.sum()) == len(blobs):  # only the diagonal: no repeats (the usual case)
        return blobs
    d = np.sqrt(d)
    keep = np.ones(len(blobs), bool)
    for i in range(len(blobs)):
        if keep[i]:
            dup = (d[i] < tol) & keep
            dup[: i + 1] = False
            keep[dup] = False
    return blobs if keep.all() else blobs.take(np.flatnonzero(keep))
