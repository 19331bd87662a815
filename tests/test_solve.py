"""The pose stage pipeline.solve.estimate_pose: exactness, C == NumPy, noise vs OpenCV AP3P, bad input."""
import os
import shutil
import subprocess

import numpy as np
import pytest

from pipeline.camera import load_camera
from pipeline.demo import rotation_error_deg, synthetic_views
from pipeline.solve import PoseResult, estimate_pose
from pipeline.target import Emitter, Target, box_target, load_target
from pipeline.protocol import random_rotations

CORE = os.path.join(os.path.dirname(__file__), "..", "pipeline", "core")


def noiseless(target, M, rng, rmin=0.5, rmax=30.0):
    """Random attitude, range in [rmin, rmax], direction within ~60 deg of the optical axis; 4..8 seen."""
    P = target.positions
    n = len(P)
    R = random_rotations(M, rng)
    d = rng.normal(size=(M, 3))
    d[:, 2] = np.abs(d[:, 2]) + 1.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = d * rng.uniform(rmin, rmax, M)[:, None]
    X = np.einsum("mij,nj->mni", R, P) + t[:, None]
    f = X / np.linalg.norm(X, axis=-1, keepdims=True)
    vis = np.ones((M, n), bool)
    for m in range(M):
        vis[m, rng.permutation(n)[rng.integers(4, n + 1):]] = False
    return f, vis, R, t


@pytest.fixture(params=["1u", "3u"])
def target(request):
    return load_target(request.param)


@pytest.mark.parametrize("gn", [False, True])
@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_noiseless_recovery(target, backend, gn):
    rng = np.random.default_rng(7)
    f, vis, R, t = noiseless(target, 400 if backend == "c" else 120, rng)
    r = estimate_pose(f, target, vis, gauss_newton=gn, backend=backend)
    assert isinstance(r, PoseResult)
    assert r.ok.all()
    assert np.max(np.abs(r.R - R)) < 1e-9
    assert np.max(np.abs(r.t - t)) < 1e-9
    assert np.nanmax(r.residual_rad) < 1e-9
    assert np.all(np.isnan(r.residuals_rad) == ~vis)
    assert np.all(r.n_candidates >= 1) and np.all(r.n_candidates <= 4)
    # the triple used is three seen emitters
    assert np.all(np.take_along_axis(vis, r.triple.astype(int), axis=1))


def test_missing_as_nan_rows_equals_visible_mask(target):
    rng = np.random.default_rng(8)
    f, vis, R, t = noiseless(target, 200, rng)
    fn = np.where(vis[..., None], f, np.nan)
    a = estimate_pose(f, target, vis)
    b = estimate_pose(fn, target)
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.triple, b.triple)


def test_no_right_angle_triple_seen_uses_general_p3p():
    T = load_target("1u")
    P = T.positions
    # alternate vertices of the box: a tetrahedron, no right angle among them
    tet = [i for i in range(8) if int(np.prod(np.sign(P[i]))) > 0]
    assert len(tet) == 4
    rng = np.random.default_rng(9)
    f, _, R, t = noiseless(T, 50, rng, 0.5, 5)
    vis = np.zeros((50, 8), bool)
    vis[:, tet] = True
    for backend in ("c", "numpy"):
        r = estimate_pose(f, T, vis, backend=backend)
        assert r.ok.all()
        assert np.max(np.abs(r.R - R)) < 1e-9 and np.max(np.abs(r.t - t)) < 1e-9
        assert set(np.unique(r.triple)) <= set(tet)


@pytest.mark.parametrize("gn", [False, True])
def test_c_matches_numpy_under_noise(target, gn):
    rng = np.random.default_rng(10)
    f, vis, _, _ = noiseless(target, 150, rng)
    f = f + rng.normal(size=f.shape) * 2e-4
    a = estimate_pose(f, target, vis, gauss_newton=gn)
    b = estimate_pose(f, target, vis, gauss_newton=gn, backend="numpy")
    np.testing.assert_array_equal(a.ok, b.ok)
    np.testing.assert_array_equal(a.triple, b.triple)
    np.testing.assert_array_equal(a.n_candidates, b.n_candidates)
    np.testing.assert_allclose(a.R, b.R, atol=1e-9)
    np.testing.assert_allclose(a.t, b.t, atol=1e-9)
    np.testing.assert_allclose(a.residual_rad, b.residual_rad, atol=1e-9)
    np.testing.assert_allclose(a.residuals_rad, b.residuals_rad, atol=1e-9)


@pytest.mark.parametrize("noise_px", [0.1, 1.0])
def test_no_worse_than_opencv_ap3p_under_pixel_noise(target, noise_px):
    from pipeline.baseline import opencv_pose

    cam = load_camera("lowcost640")
    rng = np.random.default_rng(11)
    b, vis, Rt, tt = synthetic_views(target, cam, 1500, noise_px, (1.0, 10.0), rng)
    ours = estimate_pose(b, target, vis)
    gn = estimate_pose(b, target, vis, gauss_newton=True)
    ap3p = opencv_pose(b, target, "ap3p", vis)
    both = ours.ok & ap3p.ok & gn.ok
    assert both.sum() >= 300
    assert np.array_equal(ours.ok, vis.sum(1) >= 4)  # every frame with 4 seen emitters is solved
    rng_m = np.linalg.norm(tt, axis=1)

    def med(r):
        return (np.median(rotation_error_deg(r.R, Rt)[both]),
                np.median((np.linalg.norm(r.t - tt, axis=1) / rng_m)[both]))

    (ro, to), (rg, tg), (ra, ta) = med(ours), med(gn), med(ap3p)
    assert ro <= ra and to <= ta, (ro, ra, to, ta)
    assert rg <= ra and tg <= ta, (rg, ra, tg, ta)


def test_gauss_newton_lowers_bearing_residual(target):
    rng = np.random.default_rng(12)
    f, vis, _, _ = noiseless(target, 300, rng, 1, 10)
    f = f + rng.normal(size=f.shape) * 3e-4
    a = estimate_pose(f, target, vis)
    g = estimate_pose(f, target, vis, gauss_newton=True)
    assert np.all(g.residual_rad <= a.residual_rad * (1 + 1e-9))
    assert np.mean(g.residual_rad) < np.mean(a.residual_rad)


def test_shapes_single_frame_and_batch(target):
    rng = np.random.default_rng(13)
    f, vis, R, t = noiseless(target, 6, rng)
    r1 = estimate_pose(f[0], target)
    assert r1.R.shape == (3, 3) and r1.t.shape == (3,) and r1.ok.shape == () and r1.triple.shape == (3,)
    assert r1.residuals_rad.shape == (8,) and r1.ok.dtype == bool
    f23 = f.reshape(2, 3, 8, 3)
    r = estimate_pose(f23, target, vis.reshape(2, 3, 8))
    assert r.R.shape == (2, 3, 3, 3) and r.residuals_rad.shape == (2, 3, 8) and r.n_candidates.shape == (2, 3)
    np.testing.assert_allclose(r.R.reshape(6, 3, 3), R, atol=1e-9)
    # a visibility row broadcast over the batch, non-contiguous and float32 bearings, lists
    v = np.ones(8, bool)
    v[[1, 6]] = False
    rb = estimate_pose(np.asfortranarray(f.astype(np.float32)), target, v)
    assert rb.ok.all() and np.max(np.abs(rb.R - R)) < 1e-5
    rl = estimate_pose(f[0].tolist(), target)
    np.testing.assert_allclose(rl.R, R[0], atol=1e-9)
    re = estimate_pose(np.zeros((0, 8, 3)), target)
    assert re.R.shape == (0, 3, 3) and re.ok.shape == (0,)


def test_non_unit_bearings_are_normalised(target):
    rng = np.random.default_rng(14)
    f, vis, R, t = noiseless(target, 50, rng)
    s = rng.uniform(0.01, 100, f.shape[:-1])[..., None]
    a = estimate_pose(f * s, target, vis)
    assert a.ok.all() and np.max(np.abs(a.R - R)) < 1e-9


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_bad_frames_fail_cleanly(target, backend):
    rng = np.random.default_rng(15)
    f, _, _, _ = noiseless(target, 1, rng)
    f = f[0]
    frames, vis = [], []
    frames.append(np.full((8, 3), np.nan))  # nothing seen
    vis.append(np.ones(8, bool))
    frames.append(f.copy())  # 3 seen
    vis.append(np.array([1, 1, 1, 0, 0, 0, 0, 0], bool))
    g = f.copy()
    g[2] = 0.0  # zero bearing on a seen emitter
    frames.append(g)
    vis.append(np.ones(8, bool))
    g = f.copy()
    g[3, 0] = np.inf  # infinite bearing
    frames.append(g)
    vis.append(np.ones(8, bool))
    g = f.copy()
    g[:4] = np.nan  # 4 NaN rows -> 4 seen: fine
    frames.append(g)
    vis.append(np.ones(8, bool))
    g = f.copy()
    g[5:] = g[0]  # identical bearings for different emitters: garbage but finite
    frames.append(g)
    vis.append(np.ones(8, bool))
    r = estimate_pose(np.array(frames), target, np.array(vis), backend=backend)
    assert list(r.ok[:4]) == [False] * 4
    for k in range(4):
        assert np.all(np.isnan(r.R[k])) and np.all(np.isnan(r.t[k])) and np.isnan(r.residual_rad[k])
        assert np.all(np.isnan(r.residuals_rad[k])) and np.all(r.triple[k] == -1)
    assert r.ok[4]
    # whatever comes out of contradictory bearings is either a failure or a finite pose with a large residual
    assert (not r.ok[5] and np.all(np.isnan(r.R[5]))) or (np.all(np.isfinite(r.R[5])) and r.residual_rad[5] > 1e-3)


def test_bad_arguments(target):
    f = np.zeros((8, 3))
    with pytest.raises(ValueError):
        estimate_pose(np.zeros((7, 3)), target)
    with pytest.raises(ValueError):
        estimate_pose(np.zeros((8, 2)), target)
    with pytest.raises(ValueError):
        estimate_pose(np.zeros(3), target)
    with pytest.raises(TypeError):
        estimate_pose(np.full((8, 3), "x"), target)
    with pytest.raises(ValueError):
        estimate_pose(f, target, visible=np.ones(5, bool))
    with pytest.raises(TypeError):
        estimate_pose(f, target, visible=np.full(8, "yes"))
    with pytest.raises(ValueError):
        estimate_pose(f, target, backend="gpu")
    for backend in ("c", "numpy"):
        with pytest.raises(ValueError):
            estimate_pose(np.zeros((20, 3)), box_target("big", [1, 1, 1]).__class__(
                "many", [Emitter(f"E{i}", np.array([i, i % 3, i % 5], float)) for i in range(20)]),
                backend=backend)


def test_target_without_right_angle_rejected():
    T = Target("tet", [Emitter(f"E{i}", np.array(p, float)) for i, p in
                       enumerate([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])])
    assert not T.triples
    for backend in ("c", "numpy"):
        with pytest.raises(ValueError):
            estimate_pose(np.zeros((4, 3)), T, backend=backend)


def test_rect_target_four_coplanar():
    T = load_target("rect")
    rng = np.random.default_rng(16)
    f, _, R, t = noiseless(T, 200, rng)
    r = estimate_pose(f, T)
    assert r.ok.all() and np.max(np.abs(r.R - R)) < 1e-9 and np.max(np.abs(r.t - t)) < 1e-9


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_pose_c_builds_standalone(tmp_path):
    subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-I", CORE, "-c",
                    os.path.join(CORE, "pose.c"), "-o", str(tmp_path / "pose.o")], check=True)


@pytest.mark.parametrize("name", ["1u", "3u", "rect"])
def test_garbage_bearings_give_rotations_or_nan(name):
    """Random directions (no consistent pose): every result is a proper rotation with a finite residual or NaN."""
    T = load_target(name)
    n = len(T)
    rng = np.random.default_rng(17)
    f = rng.normal(size=(3000, n, 3))
    vis = rng.random((3000, n)) < 0.8
    for gn in (False, True):
        r = estimate_pose(f, T, vis, gauss_newton=gn)
        finite = np.all(np.isfinite(r.R), axis=(-2, -1)) & np.all(np.isfinite(r.t), axis=-1)
        np.testing.assert_array_equal(r.ok, finite)
        assert np.all(np.isnan(r.R[~r.ok]))
        Rk = r.R[r.ok]
        assert np.abs(np.einsum("...ij,...kj->...ik", Rk, Rk) - np.eye(3)).max() < 1e-9
        assert np.all(np.linalg.det(Rk) > 0)
        assert np.all(np.isfinite(r.residual_rad[r.ok]))
    r = estimate_pose(f[:100] * 1e300, T, vis[:100])  # the norm overflows: treated as corrupt, never garbage
    assert not r.ok.any() and np.all(np.isnan(r.R))


REFINE = [{}, {"olae_passes": 2}, {"newton_step": False}, {"olae_passes": 2, "newton_step": False}]


@pytest.mark.parametrize("kw", REFINE)
def test_refinement_options_exact_and_match_numpy(target, kw):
    rng = np.random.default_rng(18)
    f, vis, R, t = noiseless(target, 200, rng)
    r = estimate_pose(f, target, vis, **kw)
    assert r.ok.all() and np.max(np.abs(r.R - R)) < 1e-9 and np.max(np.abs(r.t - t)) < 1e-9
    fn = f[:100] + rng.normal(size=f[:100].shape) * 2e-4
    a = estimate_pose(fn, target, vis[:100], **kw)
    b = estimate_pose(fn, target, vis[:100], backend="numpy", **kw)
    np.testing.assert_array_equal(a.ok, b.ok)
    np.testing.assert_array_equal(a.triple, b.triple)
    np.testing.assert_allclose(a.R, b.R, atol=1e-9)
    np.testing.assert_allclose(a.t, b.t, atol=1e-9)
    np.testing.assert_allclose(a.residuals_rad, b.residuals_rad, atol=1e-9)


def test_refinement_options_differ_and_bad_values_rejected(target):
    rng = np.random.default_rng(20)
    f, vis, _, _ = noiseless(target, 60, rng)
    fn = f + rng.normal(size=f.shape) * 2e-4
    poses = [estimate_pose(fn, target, vis, **kw).R for kw in REFINE]
    for i in range(len(poses)):
        for j in range(i):
            assert np.max(np.abs(poses[i] - poses[j])) > 1e-9
    for bad in (0, 3, 1.5, True, "1"):
        with pytest.raises(ValueError):
            estimate_pose(f[:2], target, olae_passes=bad)
    for bad in (0, 1, None, "yes"):
        with pytest.raises(ValueError):
            estimate_pose(f[:2], target, newton_step=bad)


def _object_space_cost(P, b, vis, R, t):
    X = np.einsum("mij,nj->mni", R, P) + t[:, None, :]
    e = X - np.sum(X * b, axis=-1, keepdims=True) * b
    return np.sum(np.where(vis, np.sum(e * e, axis=-1), 0.0), axis=-1)


def test_newton_step_lowers_object_space_error_and_pose_error(target):
    """The step lowers sum |(I - b b^T)(R P + t)|^2 (computed here directly) below OLAE with the refitted t,
    and the poses are closer to the truth under pixel noise."""
    cam = load_camera("lowcost640")
    rng = np.random.default_rng(21)
    b, vis, Rt, tt = synthetic_views(target, cam, 600, 0.5, (2.0, 15.0), rng)
    new = estimate_pose(b, target, vis)
    old = estimate_pose(b, target, vis, newton_step=False)
    ok = new.ok & old.ok
    assert ok.sum() >= 200
    bn = np.where(np.isnan(b), 0.0, b)
    bn = bn / np.maximum(np.linalg.norm(bn, axis=-1, keepdims=True), 1e-300)
    P = target.positions
    cn = _object_space_cost(P, bn[ok], vis[ok], new.R[ok], new.t[ok])
    co = _object_space_cost(P, bn[ok], vis[ok], old.R[ok], old.t[ok])
    # one Gauss-Newton step, not a converged minimiser: it overshoots in a few per cent of these noisy views
    assert np.mean(cn <= co * (1 + 1e-9)) >= 0.9 and np.mean(cn) < np.mean(co)
    ern = rotation_error_deg(new.R[ok], Rt[ok])
    ero = rotation_error_deg(old.R[ok], Rt[ok])
    assert np.median(ern) < np.median(ero)
    rng_m = np.linalg.norm(tt[ok], axis=1)
    assert (np.median(np.linalg.norm(new.t[ok] - tt[ok], axis=1) / rng_m)
            < np.median(np.linalg.norm(old.t[ok] - tt[ok], axis=1) / rng_m))


def test_visibility_forms_agree(target):
    """bool C-contiguous (used in place), non-contiguous bool, uint8, int and broadcast masks: same result."""
    rng = np.random.default_rng(19)
    f, vis, _, _ = noiseless(target, 60, rng)
    f = f + rng.normal(size=f.shape) * 1e-4
    ref = estimate_pose(f, target, vis)
    wide = np.zeros((60, 2 * vis.shape[1]), bool)
    wide[:, ::2] = vis
    for v in (vis.copy(), wide[:, ::2], vis.astype(np.uint8), vis.astype(np.int64) * 7, vis.tolist()):
        r = estimate_pose(f, target, v)
        np.testing.assert_array_equal(r.R, ref.R)
        np.testing.assert_array_equal(r.residuals_rad, ref.residuals_rad)
    # one row for the whole batch, and a single frame with its own row
    r = estimate_pose(f, target, vis[0])
    np.testing.assert_array_equal(r.R, estimate_pose(f, target, np.broadcast_to(vis[0], vis.shape).copy()).R)
    r1 = estimate_pose(f[3], target, vis[3])
    np.testing.assert_array_equal(r1.R, ref.R[3])
    # bearings: a non-contiguous or byte-swapped float64 array gives the same as the contiguous one
    wf = np.zeros((60, 8, 6))
    wf[..., ::2] = f
    np.testing.assert_array_equal(estimate_pose(wf[..., ::2], target, vis).R, ref.R)
    np.testing.assert_array_equal(estimate_pose(f.astype(">f8"), target, vis).R, ref.R)
