"""Renderer geometry against OpenCV: silhouette corners, emitter pixels, PSF centroids, occlusion."""
import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
import render.gl  # noqa: E402  (selects EGL before pyrender is imported)

from pipeline.camera import Camera, load_camera  # noqa: E402
from pipeline.target import load_target, target_from_dict  # noqa: E402
from render.dataset import FrameRenderer, SceneConfig  # noqa: E402
from render.emitters import emitter_states, ray_box_hits_before, splat  # noqa: E402
from render.sensor import Sensor  # noqa: E402
from render.trajectory import random_rotation  # noqa: E402

NOISELESS = Sensor(exposure=1.0, read_noise_dn=0.0, full_well=0.0, bit_depth=16)


def small(name, scale):
    c = load_camera(name)
    K = c.K.copy()
    K[:2] *= scale
    K[0, 2] = (c.cx + 0.5) * scale - 0.5
    K[1, 2] = (c.cy + 0.5) * scale - 0.5
    return Camera(K, c.dist, round(c.width * scale), round(c.height * scale), model=c.model)


def box_corners(box):
    h = np.asarray(box) / 2
    return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h


def cv_project(cam, X_body, R, t):
    rvec, _ = cv2.Rodrigues(R)
    uv, _ = cv2.projectPoints(X_body.reshape(-1, 1, 3), rvec, t.reshape(3, 1), cam.K, cam.dist)
    return uv.reshape(-1, 2)


def fit_line(p):
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c)
    n = vt[1]  # normal
    return n, float(n @ c)


@pytest.mark.parametrize("cam_name,scale", [("pinhole640", 0.5), ("lowcost640", 0.5), ("mv1280", 0.25)])
def test_silhouette_corners_match_projected_box_corners(cam_name, scale):
    """Silhouette (iso-0.5 of the anti-aliased coverage) corners vs cv2.projectPoints of the box corners."""
    from skimage.measure import find_contours

    cam = small(cam_name, scale)
    tg = load_target("3u")
    rng = np.random.default_rng(3)
    R = random_rotation(rng)
    depth = 0.9 * cam.fx / 320 * 1.4
    t = np.array([0.01, -0.02, depth])
    cfg = SceneConfig(cam, tg, R[None], t[None], sensor=NOISELESS)
    fr = FrameRenderer(cfg)
    try:
        _, cover = fr.body.render(R, t)
    finally:
        fr.close()
    corners_uv = cv_project(cam, box_corners(tg.box), R, t)
    # the silhouette is the convex hull of the corners, in the undistorted (normalised) plane
    xy = cam.undistort_normalized(corners_uv)
    hull = cv2.convexHull(xy.astype(np.float32).reshape(-1, 1, 2), returnPoints=False).ravel()
    hull_xy = xy[hull]
    contours = find_contours(cover, 0.5)
    pts_uv = np.concatenate(contours)[:, ::-1]  # (row, col) -> (u, v), pixel-centre origin
    pts_xy = cam.undistort_normalized(pts_uv)
    f = cam.fx
    lines = []
    for i in range(len(hull_xy)):
        a, b = hull_xy[i], hull_xy[(i + 1) % len(hull_xy)]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]])
        s = (pts_xy - a) @ d
        L = np.linalg.norm(b - a)
        near = (np.abs((pts_xy - a) @ n) * f < 1.5) & (s * f > 3) & ((L - s) * f > 3)
        assert near.sum() >= 5, "silhouette edge not found"
        lines.append(fit_line(pts_xy[near]))
    est = []
    for i in range(len(lines)):
        (n1, c1), (n2, c2) = lines[i - 1], lines[i]
        est.append(np.linalg.solve(np.array([n1, n2]), np.array([c1, c2])))
    est_uv = cam.project(np.column_stack([np.array(est), np.ones(len(est))]))
    err = np.linalg.norm(est_uv - corners_uv[hull], axis=1)
    # a hull vertex where the outline turns by only a few degrees is not a measurable corner
    turn = []
    for i in range(len(hull_xy)):
        d1 = hull_xy[i] - hull_xy[i - 1]
        d2 = hull_xy[(i + 1) % len(hull_xy)] - hull_xy[i]
        turn.append(np.degrees(np.arccos(np.clip(d1 @ d2 / np.linalg.norm(d1) / np.linalg.norm(d2), -1, 1))))
    sharp = np.array(turn) > 20
    print(np.round(turn, 1), np.round(err, 3))
    assert sharp.sum() >= 4
    assert err[sharp].max() < 0.5, (err, turn)


def _one_frame_cfg(cam, tg, R, t, **kw):
    return SceneConfig(cam, tg, np.asarray(R)[None], np.asarray(t)[None], sensor=NOISELESS, **kw)


def test_emitter_pixels_match_cv2_project_points():
    import csv
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        r = subprocess.run([sys.executable, "-m", "pipeline.cli", "render", d, "--camera", "lowcost640",
                            "--size", "320x240", "--frames", "5", "--trajectory", "random", "--range-start", "3",
                            "--range-end", "1", "--seed", "4", "-q"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        from pipeline.tum import read_tum

        _, R, t = read_tum(f"{d}/groundtruth.tum")
        cam = load_camera(f"{d}/camera.yaml")
        tg = load_target(f"{d}/target.yaml")
        rows = list(csv.DictReader(open(f"{d}/emitters.csv")))
    assert len(rows) == 5 * len(tg)
    n_vis = 0
    for row in rows:
        k = int(row["frame"])
        uv_cv = cv_project(cam, tg.positions[tg.index(row["id"])][None], R[k], t[k])[0]
        uv = np.array([float(row["u"]), float(row["v"])])
        assert np.all(np.abs(uv - uv_cv) < 1e-6), (row, uv_cv)
        n_vis += int(row["visible"])
    assert 0 < n_vis < len(rows)


def centroid(img, u, v, r=6):
    u0, v0 = int(round(u)), int(round(v))
    patch = img[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(float)
    yy, xx = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    return (patch * xx).sum() / patch.sum(), (patch * yy).sum() / patch.sum(), patch.max()


def test_isolated_spot_centroid_is_exact():
    """No body (emitters only), noiseless 16-bit: intensity-weighted centroid within 0.02 px."""
    cam = small("lowcost640", 0.5)
    tg = target_from_dict({"name": "three", "emitters": [
        {"id": "a", "position": [0.0, 0.0, 0.0]}, {"id": "b", "position": [0.2137, 0.0, 0.0]},
        {"id": "c", "position": [0.2137, 0.1613, 0.0]}]})
    R, t = np.eye(3), np.array([-0.0731, -0.0459, 1.3])
    cfg = _one_frame_cfg(cam, tg, R, t)
    fr = FrameRenderer(cfg)
    try:
        img = fr.render(0)
    finally:
        fr.close()
    st = emitter_states(cam, tg, R, t)
    assert st["visible"].all()
    for u, v in st["uv"]:
        cu, cv_, peak = centroid(img, u, v)
        assert abs(cu - u) < 0.02 and abs(cv_ - v) < 0.02, (u, v, cu, cv_)
        assert 0.2 * 65535 < peak < 0.9 * 65535  # unsaturated, well exposed


def test_default_noise_spot_centroid_within_a_tenth_pixel():
    """Default sensor (8-bit, read + shot noise): centroids of isolated spots stay within 0.1 px."""
    cam = small("pinhole640", 0.5)
    tg = target_from_dict({"name": "three", "emitters": [
        {"id": "a", "position": [0.0, 0.0, 0.0]}, {"id": "b", "position": [0.2, 0.0, 0.0]},
        {"id": "c", "position": [0.2, 0.15, 0.0]}]})
    rng = np.random.default_rng(0)
    errs = []
    for k in range(3):
        t = np.array([-0.1, -0.07, 1.2]) + rng.uniform(-0.02, 0.02, 3)
        cfg = SceneConfig(cam, tg, np.eye(3)[None], t[None], sensor=Sensor(), seed=k)
        fr = FrameRenderer(cfg)
        try:
            img = fr.render(0)
        finally:
            fr.close()
        for u, v in emitter_states(cam, tg, np.eye(3), t)["uv"]:
            patch_img = img.astype(float)
            cu, cv_, peak = centroid(patch_img - np.median(patch_img), u, v, r=4)
            assert peak < 255
            errs.append(np.hypot(cu - u, cv_ - v))
    assert max(errs) < 0.1, errs


def test_emitter_behind_body_is_absent_and_not_visible():
    """Oblique view of a 3U: vertex emitters on the far side are hidden by the body, marked not visible,
    and leave no light in the image (image == body-only render there)."""
    cam = small("pinhole640", 0.5)
    tg = load_target("3u")
    t = np.array([0.0, 0.0, 1.2])
    rng = np.random.default_rng(11)
    for _ in range(200):  # a pose where a hidden emitter lies well inside the silhouette, far from the others
        R = random_rotation(rng)
        st = emitter_states(cam, tg, R, t)
        uv = st["uv"]
        hidden = [i for i in np.nonzero(st["occluded"])[0]
                  if np.min(np.linalg.norm(uv[st["visible"]] - uv[i], axis=1)) > 12]
        if hidden and st["visible"].sum() >= 3:
            break
    else:
        pytest.fail("no suitable pose")
    assert not st["visible"][st["occluded"]].any()
    cfg = _one_frame_cfg(cam, tg, R, t)
    fr = FrameRenderer(cfg)
    try:
        img = fr.render(0).astype(float)
        body_mono, cover = fr.body.render(R, t, mono=True)
    finally:
        fr.close()
    body = np.round(np.clip(body_mono, 0, 1) * 65535)
    for i in hidden:
        ui, vi = (int(round(c)) for c in uv[i])
        assert cover[vi, ui] > 0.99  # it does project onto the body
        win = np.s_[vi - 4:vi + 5, ui - 4:ui + 5]
        assert np.abs(img[win] - body[win]).max() <= 1, "hidden emitter left light in the image"
    for i in np.nonzero(st["visible"])[0]:
        ui, vi = (int(round(c)) for c in uv[i])
        if 0 <= ui < cam.width and 0 <= vi < cam.height:
            assert img[vi, ui] - body[vi, ui] > 0.1 * 65535, "visible emitter missing"


def test_ray_box_occlusion_against_brute_force():
    rng = np.random.default_rng(7)
    ext = np.array([0.1, 0.2, 0.3])
    h = ext / 2
    for _ in range(200):
        origin = rng.uniform(-1, 1, 3)
        origin *= 0.4 / np.max(np.abs(origin) / h) if np.all(np.abs(origin) <= h) else 1.0
        p = rng.uniform(-0.3, 0.3, (1, 3))
        s = np.linspace(0, 1, 4001)[:-40]  # stop short of the point itself
        seg = origin + s[:, None] * (p - origin)
        brute = np.any(np.all(np.abs(seg) <= h, axis=1))
        assert ray_box_hits_before(origin, p, ext)[0] == brute


def test_emission_cone_and_blink():
    cam = small("pinhole640", 0.5)
    tg = target_from_dict({"name": "cone", "emitters": [
        {"id": "front", "position": [0, 0, 0], "normal": [0, 0, -1], "half_angle_deg": 30},
        {"id": "side", "position": [0.1, 0, 0], "normal": [1, 0, 0], "half_angle_deg": 30},
        {"id": "blink", "position": [0.1, 0.1, 0], "blink": "10"}]})
    R, t = np.eye(3), np.array([-0.05, -0.05, 1.0])
    s0 = emitter_states(cam, tg, R, t, frame=0)
    s1 = emitter_states(cam, tg, R, t, frame=1)
    assert list(s0["visible"]) == [True, False, True]
    assert list(s1["visible"]) == [True, False, False]


def test_splat_flux_and_colour():
    img = np.zeros((40, 50, 3), np.float64)
    splat(img, [[20.3, 17.8]], [[1.0, 0.5, 0.0]], sigma=1.3)
    assert np.allclose(img.sum(axis=(0, 1)), [1.0, 0.5, 0.0], atol=1e-6)


def test_glints_are_exactly_n_extra_blobs():
    cam = small("pinhole640", 0.5)
    tg = target_from_dict({"name": "three", "emitters": [
        {"id": "a", "position": [0.0, 0.0, 0.0]}, {"id": "b", "position": [0.2, 0.0, 0.0]},
        {"id": "c", "position": [0.2, 0.15, 0.0]}]})
    t = np.array([-0.1, -0.07, 1.2])
    counts = []
    for glints in (0, 3):
        cfg = SceneConfig(cam, tg, np.eye(3)[None], t[None], sensor=NOISELESS, glints=glints, glint_where="image",
                          seed=2)
        fr = FrameRenderer(cfg)
        try:
            img = fr.render(0)
        finally:
            fr.close()
        n, _ = cv2.connectedComponents((img > 0.02 * 65535).astype(np.uint8))
        counts.append(n - 1)
    assert counts == [3, 6]


def test_distortion_map_matches_the_exact_inverse():
    """The remap grid (exact every 4 px, Catmull-Rom between) equals Camera.undistort_normalized to 1e-3 px."""
    from render.scene import _undistorted_grid

    cam = load_camera("lowcost640")
    grid = _undistorted_grid(cam)
    rng = np.random.default_rng(1)
    u, v = rng.integers(0, cam.width, 3000), rng.integers(0, cam.height, 3000)
    exact = cam.undistort_normalized(np.column_stack([u, v]).astype(float))
    assert np.max(np.abs(grid[v, u] - exact)) * cam.fx < 1e-3


def test_inverse_square_falloff():
    cam = small("pinhole640", 0.5)
    tg = target_from_dict({"name": "two-ranges", "emitters": [
        {"id": "near", "position": [-0.1, 0.0, 0.0]}, {"id": "far", "position": [0.2, 0.0, 1.0]},
        {"id": "x", "position": [0.0, 0.1, 0.0]}]})
    t = np.array([0.0, 0.0, 1.0])
    cfg = SceneConfig(cam, tg, np.eye(3)[None], t[None], sensor=NOISELESS, falloff_m=1.0, emitter_peak=0.4)
    fr = FrameRenderer(cfg)
    try:
        img = fr.render(0).astype(float)
    finally:
        fr.close()
    st = emitter_states(cam, tg, np.eye(3), t)
    sums = []
    for u, v in st["uv"][:2]:
        ui, vi = int(round(u)), int(round(v))
        sums.append(img[vi - 7:vi + 8, ui - 7:ui + 8].sum())
    ranges = np.linalg.norm(st["X_cam"][:2], axis=1)
    assert abs(sums[0] / sums[1] - (ranges[1] / ranges[0]) ** 2) < 0.01
