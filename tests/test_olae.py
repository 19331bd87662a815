"""OLAE (pipeline.olae, pipeline/core/olae.c): exactness, C == NumPy, tailored == general, bad input."""
import os
import shutil
import subprocess

import numpy as np
import pytest

from pipeline.olae import MAX_TAILORED_POINTS, OlaeTarget, cayley, olae, olae_ok, olae_tailored, skew
from pipeline.protocol import random_rotations

CORE = os.path.join(os.path.dirname(__file__), "..", "pipeline", "core")


def axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis, axis=-1, keepdims=True)
    K = skew(axis)
    angle = np.asarray(angle, float)[..., None, None]
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def near_180(rng, n):
    ax = rng.normal(size=(n, 3))
    return axis_angle(ax, np.pi - 10.0 ** rng.uniform(-14, -1, n))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def make_problem(rng, R, npts=6, noise=0.0, scale=1.0):
    M = len(R)
    t = rng.uniform(-30, 30, (M, 3))
    P = rng.normal(size=(M, npts, 3)) * scale
    Q = np.einsum("mij,mnj->mni", R, P) + t[:, None] + rng.normal(size=(M, npts, 3)) * noise
    return P, Q, t


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_exact_pose_random_and_near_180(rng, backend):
    R = np.concatenate([random_rotations(500, rng), near_180(rng, 300),
                        axis_angle(np.eye(3), np.full(3, np.pi)),  # exactly 180 about x, y, z
                        axis_angle(rng.normal(size=(20, 3)), np.full(20, np.pi))])
    for npts in (3, 4, 8):
        P, Q, t = make_problem(rng, R, npts)
        Re, te = olae(P, Q, backend=backend)
        assert np.all(olae_ok(Re))
        assert np.max(np.abs(Re - R)) < 1e-9
        assert np.max(np.abs(te - t)) < 1e-9


def test_convention_x_cam_is_R_x_body_plus_t():
    # 90 degrees about z: body x -> camera y
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3.0]])
    t = np.array([0.5, -1, 4])
    for backend in ("c", "numpy"):
        R, tt = olae(P, P @ Rz.T + t, backend=backend)
        np.testing.assert_allclose(R, Rz, atol=1e-12)
        np.testing.assert_allclose(tt, t, atol=1e-12)


def test_cayley_matches_definition(rng):
    g = rng.normal(size=(50, 3))
    G = skew(g)
    ref = np.linalg.solve(np.eye(3) + G, np.eye(3) - G)
    np.testing.assert_allclose(cayley(g), ref, atol=1e-12)


def test_c_matches_numpy_noisy_weighted(rng):
    R = np.concatenate([random_rotations(400, rng), near_180(rng, 100)])
    P, Q, _ = make_problem(rng, R, 7, noise=0.05)
    w = rng.uniform(0.0, 2.0, (len(R), 7))
    w[:, 0] = 0.0  # a dropped point
    for weights in (None, w):
        a = olae(P, Q, weights)
        b = olae(P, Q, weights, backend="numpy")
        np.testing.assert_allclose(a[0], b[0], atol=1e-9)
        np.testing.assert_allclose(a[1], b[1], atol=1e-9)


def test_zero_weight_drops_point(rng):
    R = random_rotations(50, rng)
    P, Q, _ = make_problem(rng, R, 6, noise=0.05)
    Q[:, 0] += 100.0  # an outlier, weighted out
    w = np.ones(6)
    w[0] = 0
    for backend in ("c", "numpy"):
        a = olae(P, Q, w, backend=backend)
        b = olae(P[:, 1:], Q[:, 1:], backend=backend)
        np.testing.assert_allclose(a[0], b[0], atol=1e-12)
        np.testing.assert_allclose(a[1], b[1], atol=1e-10)


def test_prior_removes_singularity_and_matches(rng):
    R = near_180(rng, 200)
    P, Q, t = make_problem(rng, R, 5)
    for backend in ("c", "numpy"):
        Re, te = olae(P, Q, prior=R @ axis_angle([1, 2, 3], 0.01), backend=backend)
        assert np.max(np.abs(Re - R)) < 1e-9 and np.max(np.abs(te - t)) < 1e-9
    Pn, Qn, _ = make_problem(rng, random_rotations(200, rng), 5, noise=0.01)
    R0 = olae(Pn, Qn)[0]
    a = olae(Pn, Qn, prior=R0)
    b = olae(Pn, Qn, prior=R0, backend="numpy")
    np.testing.assert_allclose(a[0], b[0], atol=1e-9)


def test_broadcast_and_noncontiguous(rng):
    R = random_rotations(10, rng)
    P = rng.normal(size=(5, 3))
    Q = np.einsum("mij,nj->mni", R, P) + 1.0
    Qnc = np.asfortranarray(Q)[:, ::1]
    Re, te = olae(P, Qnc)  # one body set broadcast over the batch
    assert Re.shape == (10, 3, 3) and te.shape == (10, 3)
    np.testing.assert_allclose(Re, R, atol=1e-12)
    Re2, _ = olae(P, Q.reshape(2, 5, 5, 3))
    assert Re2.shape == (2, 5, 3, 3)
    Rs, ts = olae(P, Q[0])
    assert Rs.shape == (3, 3) and ts.shape == (3,)
    Re3, te3 = olae(np.zeros((0, 4, 3)), np.zeros((0, 4, 3)))
    assert Re3.shape == (0, 3, 3) and te3.shape == (0, 3)


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_tailored_equals_general(rng, backend):
    P = np.array([[-0.05, -0.15, 0], [0.05, -0.15, 0], [0.05, 0.15, 0], [-0.05, 0.15, 0]])  # thesis rectangle
    for body in (P, rng.normal(size=(9, 3))):
        T = OlaeTarget(body)
        R = np.concatenate([random_rotations(300, rng), near_180(rng, 50)])
        Q = np.einsum("mij,nj->mni", R, body) + rng.uniform(-20, 20, (len(R), 1, 3))
        Qn = Q + rng.normal(size=Q.shape) * 0.003
        a = olae_tailored(T, Qn, backend=backend)
        b = olae(body, Qn, backend=backend)
        np.testing.assert_allclose(a[0], b[0], atol=1e-11)
        np.testing.assert_allclose(a[1], b[1], atol=1e-10)
        e = olae_tailored(T, Q, backend=backend)
        assert np.max(np.abs(e[0] - R)) < 1e-9
    w = rng.uniform(0.5, 2, 9)
    T = OlaeTarget(body, w)
    np.testing.assert_allclose(olae_tailored(T, Qn)[0], olae(body, Qn, w)[0], atol=1e-11)
    np.testing.assert_allclose(olae_tailored(T, Qn)[0], olae_tailored(T, Qn, backend="numpy")[0], atol=1e-9)


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_degenerate_input_gives_nan(backend):
    good_body = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    cases = {
        "nan": (good_body, np.where(np.eye(4, 3) == 1, np.nan, good_body)),
        "inf": (good_body, good_body + np.array([np.inf, 0, 0])),
        "coincident": (np.ones((4, 3)), good_body),
        "collinear body": (np.outer(np.arange(4.0), [1, 2, 3]), good_body),
        "collinear cam": (good_body, np.outer(np.arange(4.0), [1, 2, 3])),
        "all cam equal": (good_body, np.zeros((4, 3))),
    }
    for name, (P, Q) in cases.items():
        R, t = olae(P, Q, backend=backend)
        assert np.all(np.isnan(R)) and np.all(np.isnan(t)), name
        assert not olae_ok(R), name
    for w in ([1, 1, -1, 1], [1, 1, 0, 0], [np.nan, 1, 1, 1], [0, 0, 0, 0]):
        R, t = olae(good_body, good_body + 1, w, backend=backend)
        assert np.all(np.isnan(R)) and np.all(np.isnan(t)), w


def test_bad_shapes_and_types():
    P = np.zeros((4, 3))
    with pytest.raises(ValueError):
        olae(P[:2], P[:2])  # fewer than 3 points
    with pytest.raises(ValueError):
        olae(P, np.zeros((5, 3)))
    with pytest.raises(ValueError):
        olae(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError):
        olae(P, P, weights=np.ones(3))
    with pytest.raises(TypeError):
        olae([["a", "b", "c"]] * 3, P[:3])
    with pytest.raises(ValueError):
        olae(P, P, backend="fortran")
    with pytest.raises(ValueError):
        olae(np.zeros((2, 4, 3)), np.zeros((3, 4, 3)))  # batch shapes do not broadcast


def test_tailored_target_validation():
    with pytest.raises(ValueError):
        OlaeTarget(np.outer(np.arange(4.0), [1, 0, 0]))  # collinear
    with pytest.raises(ValueError):
        OlaeTarget(np.random.default_rng(0).normal(size=(MAX_TAILORED_POINTS + 1, 3)))
    with pytest.raises(ValueError):
        OlaeTarget(np.zeros((2, 3)))
    with pytest.raises(ValueError):
        OlaeTarget(np.full((4, 3), np.nan))
    T = OlaeTarget(np.eye(3))
    with pytest.raises(ValueError):
        olae_tailored(T, np.zeros((4, 3)))
    with pytest.raises(TypeError):
        olae_tailored(np.eye(3), np.zeros((3, 3)))
    R, t = olae_tailored(T, np.full((3, 3), np.nan))
    assert np.all(np.isnan(R)) and np.all(np.isnan(t))


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_olae_c_builds_standalone(tmp_path):
    subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-c",
                    os.path.join(CORE, "olae.c"), "-o", str(tmp_path / "olae.o")], check=True)
