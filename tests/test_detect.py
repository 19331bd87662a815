"""Bright-spot detection on synthetic frames whose spot centres are known exactly.

Spots are pixel-integrated Gaussians (the renderer's PSF model), drawn here independently of
render/, with read noise and quantisation, in 8 and 16 bit, mono and RGB.
"""
import math

import numpy as np
import pytest

from pipeline.detect import DetectConfig, block_max, detect, frame_stats, windows_around

_erf = np.vectorize(math.erf)


def spot_image(shape, uv, amp, sigma=1.2, bg=6.0, noise=1.0, seed=0, dtype=np.uint8, colours=None):
    H, W = shape
    rng = np.random.default_rng(seed)
    ch = 3 if colours is not None else 1
    img = np.full((H, W, ch), bg, float)
    for n, ((u, v), a) in enumerate(zip(uv, amp)):
        xs = np.arange(max(int(u) - 8, 0), min(int(u) + 9, W))
        ys = np.arange(max(int(v) - 8, 0), min(int(v) + 9, H))
        gx = 0.5 * (_erf((xs + 0.5 - u) / (math.sqrt(2) * sigma)) - _erf((xs - 0.5 - u) / (math.sqrt(2) * sigma)))
        gy = 0.5 * (_erf((ys + 0.5 - v) / (math.sqrt(2) * sigma)) - _erf((ys - 0.5 - v) / (math.sqrt(2) * sigma)))
        patch = a * np.outer(gy, gx) * 2 * math.pi * sigma ** 2
        col = np.ones(ch) if colours is None else np.asarray(colours[n], float)
        img[np.ix_(ys, xs)] += patch[..., None] * col
    full = np.iinfo(dtype).max
    img += rng.normal(0, noise, img.shape)
    out = np.clip(np.rint(img), 0, full).astype(dtype)
    return out[..., 0] if colours is None else out


def match(found, truth):
    d = np.linalg.norm(found[:, None] - truth[None], axis=-1)
    return d.min(axis=0)


@pytest.mark.parametrize("dtype,scale", [(np.uint8, 1.0), (np.uint16, 257.0)])
def test_centroids_subpixel_8_and_16_bit(dtype, scale):
    rng = np.random.default_rng(1)
    errs = []
    for seed in range(4):
        uv = np.column_stack([rng.uniform(12, 628, 8), rng.uniform(12, 468, 8)])
        img = spot_image((480, 640), uv, rng.uniform(60, 180, 8) * scale, bg=6 * scale, noise=1.0 * scale,
                         seed=seed, dtype=dtype)
        b = detect(img)
        assert len(b) == 8
        errs.append(match(b.uv, uv))
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.05 and errs.max() < 0.2


def test_windows_give_the_same_blobs_as_full_frame():
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.uniform(20, 1000, 8), rng.uniform(20, 1000, 8)])
    img = spot_image((1024, 1024), uv, np.full(8, 120.0), seed=3)
    full = detect(img)
    win = detect(img, windows=windows_around(uv + 1.3, 8, img.shape))
    assert len(full) == len(win) == 8
    # tracking stops the spot fit a Gauss-Newton step earlier (window_fit_iterations): the same to well
    # under a thousandth of a pixel, 30x below the centroid noise
    assert np.max(match(win.uv, full.uv)) < 1e-3


def test_spot_cut_by_window_edge_is_remeasured():
    uv = np.array([[200.3, 150.6]])
    img = spot_image((300, 400), uv, [150.0], seed=4)
    ref = detect(img)
    # a window whose edge passes 2 px from the spot centre
    b = detect(img, windows=np.array([[202, 140, 220, 160]]))
    assert len(b) == 1 and np.linalg.norm(b.uv[0] - ref.uv[0]) < 1e-3


def test_close_pair_is_split_and_each_centroid_stays_accurate():
    uv = np.array([[100.2, 80.7], [105.4, 81.1]])  # 5.2 px apart: PSFs overlap
    img = spot_image((160, 200), uv, [140.0, 110.0], seed=5, noise=0.5)
    b = detect(img)
    assert len(b) == 2
    assert np.max(match(b.uv, uv)) < 0.1


def test_spot_on_bright_region_is_measured_against_it():
    """An emitter on a sunlit face: the face is background, not part of the spot."""
    uv = np.array([[60.4, 50.3]])
    img = spot_image((120, 160), uv, [160.0], seed=6).astype(float)
    img[30:90, 40:120] += 40.0  # a uniformly lit face under the spot
    img = np.clip(img, 0, 255).astype(np.uint8)
    b = detect(img)
    assert len(b) == 1
    assert np.linalg.norm(b.uv[0] - uv[0]) < 0.1


def test_gates_reject_large_regions_and_streaks():
    img = spot_image((200, 200), np.array([[150.3, 150.2]]), [150.0], seed=7).astype(float)
    img[20:80, 20:80] = 200  # large flat bright region (Earth limb, body)
    for k in range(30):  # a thin diagonal streak (glint smear)
        img[120 + k // 3, 20 + k] = 220
    img = np.clip(img, 0, 255).astype(np.uint8)
    b = detect(img)
    assert len(b) == 1 and np.linalg.norm(b.uv[0] - [150.3, 150.2]) < 0.1


def test_colour_per_blob():
    uv = np.array([[40.2, 40.6], [100.7, 60.1], [160.4, 100.3], [60.5, 120.8]])
    cols = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)]
    img = spot_image((160, 200), uv, np.full(4, 150.0), seed=8, colours=cols)
    b = detect(img)
    assert len(b) == 4 and b.colour is not None
    for u, c in zip(uv, cols):
        j = int(np.argmin(np.linalg.norm(b.uv - u, axis=1)))
        assert np.linalg.norm(b.uv[j] - u) < 0.1
        assert np.linalg.norm(b.colour[j] - np.array(c, float)) < 0.15


def test_max_blobs_keeps_the_brightest():
    rng = np.random.default_rng(9)
    uv = np.column_stack([rng.uniform(10, 310, 20), rng.uniform(10, 230, 20)])
    amp = np.linspace(40, 240, 20)
    img = spot_image((240, 320), uv, amp, seed=10)
    b = detect(img, config=DetectConfig(max_blobs=5))
    assert len(b) == 5
    assert np.all(np.diff(b.flux) <= 0)
    assert np.max(match(b.uv, uv[-5:])) < 0.2


def test_blank_and_bad_frames():
    assert len(detect(np.zeros((64, 64), np.uint8))) == 0
    assert len(detect(np.full((64, 64, 3), 255, np.uint8))) == 0  # saturated everywhere: no spot
    with pytest.raises(ValueError):
        detect(np.zeros((0, 10), np.uint8))
    with pytest.raises(ValueError):
        detect(np.zeros((4, 4, 5), np.uint8))


def test_block_max_is_exact_and_stats_are_robust():
    rng = np.random.default_rng(11)
    img = rng.integers(0, 255, (37, 53)).astype(np.uint8)
    bm = block_max(img, 8)
    ref = np.array([[img[y:y + 8, x:x + 8].max() for x in range(0, 53, 8)] for y in range(0, 37, 8)])
    assert np.array_equal(bm, ref)
    flat = np.clip(rng.normal(20, 3, (200, 200)), 0, 255).astype(np.uint8)
    st = frame_stats(flat)
    assert abs(st.background - 20) <= 1 and 2.0 < st.noise < 4.0


@pytest.mark.parametrize("colour", [False, True])
def test_tracking_mosaic_equals_per_window_detection(colour):
    """Tracking windows detected in one mosaic pass give the per-window detector's blobs (pixels padded
    around every window are real pixels, so only the pedestal estimate may differ)."""
    rng = np.random.default_rng(7)
    uv = np.column_stack([rng.uniform(30, 600, 6), rng.uniform(30, 450, 6)])
    uv[1] = uv[0] + (5.0, 1.5)  # two windows that overlap (merged into one box)
    cols = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1), (1, 0, 0), (0, 1, 0)] if colour else None
    img = spot_image((480, 640), uv, rng.uniform(80, 160, 6), seed=8, colours=cols)
    wins = windows_around(uv + 0.7, 8, img.shape)
    one = detect(img, windows=wins)
    each = detect(img, windows=wins, config=DetectConfig(mosaic_pad=0))
    assert len(one) == len(each) == 6
    o = np.argsort(one.uv[:, 0])
    e = np.argsort(each.uv[:, 0])
    assert np.abs(one.uv[o] - each.uv[e]).max() < 1e-3
    assert match(one.uv, uv).max() < 0.2
    if colour:
        assert np.abs(one.colour[o] - each.colour[e]).max() < 0.05


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_histogram_frame_statistics_equal_numpy_medians(dtype):
    """frame_stats takes integer medians from a histogram: same background and noise as np.median."""
    rng = np.random.default_rng(3)
    for hi, n in ((3, 5), (30, 1001), (200, 4000), (40, 20000)):
        g = rng.integers(0, hi, (1, n)).astype(dtype)
        s = frame_stats(g, step=1)
        sub = g.ravel().astype(np.float64)
        bg = np.median(sub)
        mad = np.median(np.abs(sub - bg))
        lim = max(5 * 1.4826 * mad, 2.0)
        near = sub[np.abs(sub - bg) <= lim]
        noise = np.std(near) if near.size > 10 else 1.4826 * mad
        assert s.background == bg
        assert s.noise == pytest.approx(noise, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("sep,seed", [(2.3, 21), (2.6, 24), (3.0, 22), (3.5, 25)])
def test_glint_merged_into_an_emitter_is_split_off(sep, seed):
    """A white glint 2-3.5 px from a blue emitter is one peak (no dip between them): the detector fits two
    spots and gives the emitter its own position and its own (blue) colour.  (Closer than ~2 px, 1.5 PSF
    sigmas, the pair is one spot to within the noise: it stays one blob between the two.)"""
    rng = np.random.default_rng(seed)
    emitter = np.array([80.3 + rng.uniform(-0.5, 0.5), 60.6 + rng.uniform(-0.5, 0.5)])
    ang = rng.uniform(0, 2 * np.pi)
    glint = emitter + sep * np.array([np.cos(ang), np.sin(ang)])
    img = spot_image((120, 160), np.array([emitter, glint]), [130.0, 100.0], seed=seed, noise=0.7,
                     colours=[(0, 0, 1), (1, 1, 1)])
    b = detect(img)
    assert len(b) == 2
    j = int(np.argmin(np.linalg.norm(b.uv - emitter, axis=1)))
    assert np.linalg.norm(b.uv[j] - emitter) < 0.2
    assert b.colour[j][2] == 1.0 and max(b.colour[j][:2]) < 0.35  # blue, not the pair's mixture
    assert np.linalg.norm(b.uv[1 - j] - glint) < 0.3


def test_an_emitter_on_a_lit_corner_is_not_split():
    """Next to the corner of a sunlit face the one-spot fit is poor too (a step is no Gaussian), but no
    second spot is made up there; and the centroid is not dragged onto the face: with the face's corner
    0.5-2 px off the emitter (a box vertex next to, not under, the emitter) the median error stays
    below 0.1 px (the plane-only fit: ~0.15-0.25 px), in the full-frame search and when tracking."""
    errs = []
    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        uv = np.array([[60.0, 50.0]]) + rng.uniform(-0.5, 0.5, 2)
        img = spot_image((120, 160), uv, [150.0], seed=23 + seed).astype(float)
        off = seed % 3
        img[50 + off:90, 60 + off:120] += 50.0  # a lit face whose corner is 0.5-2.5 px from the emitter
        img = np.clip(img, 0, 255).astype(np.uint8)
        for windows in (None, windows_around(uv + 0.8, 8, img.shape)):
            b = detect(img, windows=windows)
            assert len(b) == 1
            errs.append(float(np.linalg.norm(b.uv[0] - uv[0])))
    assert np.median(errs) < 0.1 and max(errs) < 0.3, errs


def _lit_quad(sep, wedge, seed, noise=0.5, n=25):
    """4 emitters (PSF sigma 1.2 px, peak 150) at the corners of a lit square of side ``sep`` px and
    brightness ``wedge`` DN (the faces of a box meeting at each emitter, pixel-centre sampled): the
    radial (outward) errors of the detected centroids."""
    rng = np.random.default_rng(seed)
    H, W = 120, 160
    yy, xx = np.mgrid[0:H, 0:W]
    rad = []
    for _ in range(n):
        c = np.array([80.0, 60.0]) + rng.uniform(-0.5, 0.5, 2)
        ang = rng.uniform(0, np.pi / 2)
        pts = c + sep / np.sqrt(2) * np.array([[np.cos(ang + k * np.pi / 2), np.sin(ang + k * np.pi / 2)]
                                               for k in range(4)])
        img = np.zeros((H, W))
        # inside the convex quadrilateral: on the inner side of every edge
        inside = np.ones((H, W), bool)
        for k in range(4):
            p, q = pts[k], pts[(k + 1) % 4]
            inside &= (q[0] - p[0]) * (yy - p[1]) - (q[1] - p[1]) * (xx - p[0]) > 0
        img += wedge * inside
        for p in pts:
            img += 150 * np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * 1.2 ** 2))
        img += rng.normal(0, noise, img.shape)
        img = np.clip(np.round(img), 0, 255).astype(np.uint8)
        b = detect(img)
        for p in pts:
            j = int(np.argmin(np.linalg.norm(b.uv - p, axis=1)))
            e = b.uv[j] - p
            assert np.linalg.norm(e) < 1.0
            rad.append(float(e @ (p - c)) / np.linalg.norm(p - c))
    return np.array(rad)


@pytest.mark.parametrize("sep,wedge", [(12, 15.0), (8, 50.0), (25, 50.0)])
def test_emitters_on_a_lit_box_corner_are_not_pulled_inwards(sep, wedge):
    """A plane background cannot represent the lit faces meeting at an emitter (a sector with its vertex
    at the spot): it pulled centroids 0.064 px (15 DN faces) to 0.2 px (50 DN) into the body.  The
    sector model (angular harmonics about the vertex) leaves a mean radial bias of a few thousandths."""
    rad = _lit_quad(sep, wedge, seed=sep)
    assert abs(np.mean(rad)) < 0.01 + 0.0006 * wedge, np.mean(rad)  # plane fit: -0.064 (15), -0.20 (50)


def test_dark_surround_keeps_the_plane_fit():
    """Emitters with nothing lit around them are measured as before: no bias, no extra noise."""
    rad = _lit_quad(12, 0.0, seed=3)
    assert abs(np.mean(rad)) < 0.002 and np.std(rad) < 0.008


def test_tracking_sector_step_equals_dense_least_squares():
    """The tracking path's one lit-corner step (pipeline.detect._sector_step: vertex at the spot, harmonic
    coefficients zero) is the Gauss-Newton step of the Gaussian + plane + angular-harmonics model, here
    solved independently by dense least squares on the masked design matrix built from atan2."""
    from pipeline.detect import _sector_step, _stencil

    rng = np.random.default_rng(7)
    R, ox, oy, _, _ = _stencil(6.0)
    k, K = 5, 3
    u, v = rng.uniform(-0.5, 0.5, k), rng.uniform(-0.5, 0.5, k)
    A, s = rng.uniform(50, 200, k), rng.uniform(0.8, 1.6, k)
    th = np.arctan2(oy - v[:, None], ox - u[:, None])
    # a lit quadrant around a spot, a little off its fitted position, plus noise
    z = (A[:, None] * np.exp(-((ox - u[:, None] - 0.1) ** 2 + (oy - v[:, None]) ** 2) / (2 * s[:, None] ** 2))
         + 40.0 * ((th > 0) & (th < np.pi / 2)) + rng.normal(0, 1.0, (k, ox.size)))
    wgt = rng.random((k, ox.size)) > 0.05
    du, dv = _sector_step(z, wgt, u, v, A, s, ox, oy, K)
    for q in range(k):
        dx, dy = ox - u[q], oy - v[q]
        r2 = dx * dx + dy * dy
        g = np.exp(-r2 / (2 * s[q] ** 2))
        hk = np.arange(1, K + 1)[:, None]
        ang = np.where(r2 > 0.0625, 1.0, 0.0)
        cols = [g, A[q] * g * dx / s[q] ** 2, A[q] * g * dy / s[q] ** 2, A[q] * g * r2 / s[q] ** 3,
                np.ones_like(ox), ox, oy, *(np.cos(hk * th[q]) * ang), *(np.sin(hk * th[q]) * ang)]
        M = np.stack(cols, axis=1)[wgt[q]]
        step = np.linalg.lstsq(M, (z[q] - A[q] * g)[wgt[q]], rcond=None)[0]
        assert abs(du[q] - np.clip(step[1], -0.5, 0.5)) < 1e-6
        assert abs(dv[q] - np.clip(step[2], -0.5, 0.5)) < 1e-6
