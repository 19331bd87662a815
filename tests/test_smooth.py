"""The fixed-interval smoother (pipeline.smooth) on synthetic sequences with exact ground truth.

Bearings are the true projections plus Gaussian pixel noise; the per-frame reference is the
tracker's own Gauss-Newton fit from the truth.  The block-banded solver is checked against a dense
solve, the analytic gradient against finite differences of the cost."""
import numpy as np
import pytest

from pipeline.smooth import (Observation, SmoothConfig, _assemble, _exp, _motion_weights, _solve_banded, _stack,
                             smooth_poses)
from pipeline.target import load_target
from pipeline.track import _gn_bearing, pose_errors

F = 500.0  # focal length, px


def sequence(seed=1, n=40, dt=0.2, sigma_px=0.05, rng_start=4.0, speed=0.0, rate_deg=20.0, points=None):
    """A 3U tumbling at ``rate_deg`` deg/s while approaching at ``speed`` m/s: observations from noisy
    bearings (per-frame fits as the tracker would give them) and the true poses."""
    rng = np.random.default_rng(seed)
    T = load_target("3u")
    P = T.positions if points is None else T.positions[points]
    axis = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    w = np.radians(rate_deg) * axis
    R0 = _exp(np.array([0.2, -0.1, 0.05]))
    t0 = np.array([0.05, -0.03, rng_start])
    v = np.array([0.0, 0.0, -speed])
    obs, truth = [], []
    for k in range(n):
        R, t = _exp(w * k * dt) @ R0, t0 + v * k * dt
        X = P @ R.T + t
        xy = X[:, :2] / X[:, 2:3] + rng.normal(0, sigma_px / F, (len(P), 2))
        b = np.c_[xy, np.ones(len(P))]
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        Rh, th, _ = _gn_bearing(P, b, R, t, iters=20)
        obs.append(Observation(k * dt, P, b, Rh, th))
        truth.append((R, t))
    return obs, truth


def median_errors(Rs, ts, truth):
    return np.median([pose_errors(R, t, *g) for R, t, g in zip(Rs, ts, truth)], axis=0)


def test_smoothing_beats_every_frame_on_its_own():
    obs, truth = sequence()
    own = median_errors([o.R for o in obs], [o.t for o in obs], truth)
    Rs, ts, done, info = smooth_poses(obs, F)
    sm = median_errors(Rs, ts, truth)
    assert done.all() and info["segments"] == 1 and info["outliers"] == 0
    assert abs(info["pixel_sigma"] - 0.05) < 0.01  # the noise level is recovered from the residuals
    assert sm[0] < 0.7 * own[0] and sm[1] < 0.8 * own[1], (own, sm)


def test_far_planar_face_is_pulled_into_the_true_basin_by_the_close_frames():
    """Four coplanar emitters on an approach from 15 m: far out each frame's fit may be tens of degrees
    off (two nearly equal minima); started from the flipped twin on every far frame, the smoother must
    still end within a few degrees of the truth there."""
    from pipeline.track import planar_twin

    T = load_target("3u")
    face = [i for i, e in enumerate(T.emitters) if e.position[2] > 0]
    n = 40
    obs, truth = sequence(seed=3, n=n, sigma_px=0.05, rng_start=15.0, speed=14.0 / (0.2 * (n - 1)), rate_deg=3.0,
                          points=face)
    P = T.positions[face]
    c = P.mean(axis=0)
    normal = np.array([0.0, 0.0, 1.0])
    flipped = 0
    for o in obs[:15]:  # start the far frames in the other basin
        R2, t2 = planar_twin(P, o.R, o.t, normal, c)
        R2, t2, _ = _gn_bearing(P, o.b, R2, t2)
        if pose_errors(R2, t2, o.R, o.t)[0] > 5:
            o.R, o.t = R2, t2
            flipped += 1
    assert flipped >= 5
    start = [pose_errors(o.R, o.t, *g)[0] for o, g in zip(obs[:15], truth[:15])]
    Rs, ts, done, _ = smooth_poses(obs, F)
    end = [pose_errors(R, t, *g)[0] for R, t, g in zip(Rs[:15], ts[:15], truth[:15])]
    assert done.all()
    assert np.max(start) > 10 and np.max(end) < 3, (np.round(start, 1), np.round(end, 1))


def test_banded_solver_matches_a_dense_solve():
    rng = np.random.default_rng(4)
    n = 9
    Jb = rng.standard_normal((6 * n + 20, 6 * n))
    for i in range(Jb.shape[0]):  # band: each row touches at most three consecutive frames
        k = rng.integers(0, n - 2)
        Jb[i, :6 * k] = 0
        Jb[i, 6 * (k + 3):] = 0
    H = Jb.T @ Jb + np.eye(6 * n)
    g = rng.standard_normal((n, 6))
    Hd = np.array([H[6 * k:6 * k + 6, 6 * k:6 * k + 6] for k in range(n)])
    H1 = np.array([H[6 * k:6 * k + 6, 6 * k - 6:6 * k] if k >= 1 else np.zeros((6, 6)) for k in range(n)])
    H2 = np.array([H[6 * k:6 * k + 6, 6 * k - 12:6 * k - 6] if k >= 2 else np.zeros((6, 6)) for k in range(n)])
    x = _solve_banded(Hd, H1, H2, g)
    assert np.allclose(x.ravel(), np.linalg.solve(H, g.ravel()), rtol=1e-9, atol=1e-10)


def test_gradient_is_the_derivative_of_the_cost():
    obs, _ = sequence(n=6)
    times = np.array([o.time for o in obs])
    cfg = SmoothConfig()
    dt, wr, wt = _motion_weights(times, cfg)
    Rs = np.array([o.R for o in obs])
    ts = np.array([o.t for o in obs])
    inv_var = (F / 0.05) ** 2
    act = np.ones(len(obs), bool)
    st = _stack(obs)
    _, _, _, g, c0 = _assemble(st, Rs, ts, dt, wr, wt, inv_var, act)
    h = 1e-7
    for k in (0, 2, 5):
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            R2, t2 = Rs.copy(), ts.copy()
            R2[k] = _exp(d[:3]) @ Rs[k]
            t2[k] = ts[k] + d[3:]
            cp = _assemble(st, R2, t2, dt, wr, wt, inv_var, act)[4]
            R2[k] = _exp(-d[:3]) @ Rs[k]
            t2[k] = ts[k] - d[3:]
            cm = _assemble(st, R2, t2, dt, wr, wt, inv_var, act)[4]
            num = (cp - cm) / (2 * h)  # cost = r'r, gradient of r'r = 2 J'r
            assert abs(num - 2 * g[k, j]) <= 1e-4 * max(1.0, abs(num)), (k, j, num, 2 * g[k, j])


def test_a_frame_that_contradicts_the_motion_keeps_its_own_pose():
    """A frame whose detections say something else (a manoeuvre, a wrong labelling) is taken out and its
    neighbours are not dragged."""
    obs, truth = sequence(seed=5)
    k = 20
    jump = _exp(np.radians([0.0, 0.0, 25.0]))  # the target really turned by 25 deg in this one frame
    R, t = truth[k]
    Rj = jump @ R
    P = obs[k].P
    X = P @ Rj.T + t
    b = X / np.linalg.norm(X, axis=1, keepdims=True)
    obs[k] = Observation(obs[k].time, P, b, Rj, t)
    Rs, ts, done, info = smooth_poses(obs, F)
    assert not done[k] and info["outliers"] >= 1
    assert np.array_equal(Rs[k], Rj) and np.array_equal(ts[k], t)  # its own pose, untouched
    own = median_errors([o.R for i, o in enumerate(obs) if i != k], [o.t for i, o in enumerate(obs) if i != k],
                        [g for i, g in enumerate(truth) if i != k])
    sm = median_errors(np.delete(Rs, k, 0), np.delete(ts, k, 0), [g for i, g in enumerate(truth) if i != k])
    assert sm[0] < own[0]


def test_gaps_split_segments_and_short_ones_are_left_alone():
    obs, truth = sequence(n=30)
    for i, o in enumerate(obs):
        o.time += 10.0 * (i >= 27)  # the last 3 frames after a 10 s gap: too few to smooth
    Rs, ts, done, info = smooth_poses(obs, F)
    assert info["segments"] == 1
    assert done[:27].all() and not done[27:].any()
    for i in range(27, 30):
        assert np.array_equal(Rs[i], obs[i].R) and np.array_equal(ts[i], obs[i].t)


def test_fewer_frames_than_needed_change_nothing():
    obs, _ = sequence(n=3)
    Rs, ts, done, _ = smooth_poses(obs, F)
    assert not done.any()
    assert all(np.array_equal(R, o.R) for R, o in zip(Rs, obs))


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_bad_smoother_options_are_refused_before_tracking(tmp_path, capsys, value):
    from pipeline.cli import main

    rc = main(["track", "data/sample", "--out", str(tmp_path / "o"), "--quiet", "--smooth-rate", value])
    assert rc == 2
    assert "--smooth-rate must be a positive number" in capsys.readouterr().err
    assert not (tmp_path / "o" / "frames.csv").exists()
