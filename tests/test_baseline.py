"""OpenCV baselines (pipeline.baseline) and the `orthopose demo` command."""
import numpy as np
import pytest

from pipeline.baseline import METHODS, opencv_pose, square_faces
from pipeline.cli import main
from pipeline.solve import PoseResult
from pipeline.target import load_target
from pipeline.protocol import random_rotations


def views(target, M, seed):
    rng = np.random.default_rng(seed)
    P = target.positions
    R = random_rotations(M, rng)
    d = rng.normal(size=(M, 3))
    d[:, 2] = np.abs(d[:, 2]) + 2
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = d * rng.uniform(0.5, 5, M)[:, None]
    X = np.einsum("mij,nj->mni", R, P) + t[:, None]
    return X / np.linalg.norm(X, axis=-1, keepdims=True), R, t


@pytest.mark.parametrize("name", ["1u", "3u"])
@pytest.mark.parametrize("method", METHODS)
def test_noiseless_recovery(name, method):
    T = load_target(name)
    f, R, t = views(T, 40, 1)
    r = opencv_pose(f, T, method)
    assert isinstance(r, PoseResult)
    tol = 1e-5 if method in ("sqpnp", "ippe_square", "iterative") else 1e-8
    ok = r.ok
    assert ok.mean() >= 0.9, method  # SQPNP may refuse a few far, thin configurations
    assert np.max(np.abs(r.R[ok] - R[ok])) < tol
    assert np.max(np.abs(r.t[ok] - t[ok])) < tol * 10
    assert np.all(np.isnan(r.R[~ok]))


def test_square_faces_in_opencv_order():
    for name in ("1u", "3u"):
        T = load_target(name)
        faces = square_faces(T)
        assert len(faces) == 2  # the two 0.1 x 0.1 end faces
        for f in faces:
            body = f.face_points @ f.R_body_face.T + f.t_body_face
            np.testing.assert_allclose(body, T.positions[list(f.indices)], atol=1e-12)
            np.testing.assert_allclose(f.R_body_face @ f.R_body_face.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(f.R_body_face) > 0
    assert square_faces(load_target("rect")) == []


def test_ippe_square_needs_a_seen_square_face():
    T = load_target("3u")
    f, R, t = views(T, 5, 2)
    vis = np.ones(8, bool)
    faces = square_faces(T)
    for face in faces:
        vis[face.indices[0]] = False  # break both square faces
    r = opencv_pose(f, T, "ippe_square", vis)
    assert not r.ok.any() and np.all(np.isnan(r.R))


def test_bad_input():
    T = load_target("1u")
    f, _, _ = views(T, 3, 3)
    vis = np.zeros((3, 8), bool)
    vis[:, :3] = True
    for m in ("ap3p", "sqpnp", "iterative"):
        assert not opencv_pose(f, T, m, vis).ok.any()  # fewer than 4 seen
    assert not opencv_pose(np.full((8, 3), np.nan), T).ok
    with pytest.raises(ValueError):
        opencv_pose(f, T, "dlt")
    with pytest.raises(ValueError):
        opencv_pose(np.zeros((7, 3)), T)
    behind = f.copy()
    behind[..., 2] *= -1  # everything behind the camera: no normalised coordinates
    assert not opencv_pose(behind, T).ok.any()


def test_demo_runs(capsys):
    assert main(["demo", "--frames", "30", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    for word in ("estimate_pose", "+GN", "AP3P", "SQPNP", "3u", "1u"):
        assert word in out


def test_demo_bad_arguments(capsys):
    assert main(["demo", "--frames", "0"]) == 2
    assert main(["demo", "--target", "nope"]) == 2
    assert main(["demo", "--noise", "-1"]) == 2
    assert "error" in capsys.readouterr().err
