"""The pose stage over a batch (pose_lanes.c: four frames side by side) gives every frame exactly what the
one-frame op_estimate_pose gives it: bit for bit, failures included.  A batch of one frame goes straight
to op_estimate_pose, so single calls are the reference."""
import os
import shutil
import subprocess

import numpy as np
import pytest

from pipeline import bench
from pipeline.camera import load_camera
from pipeline.protocol import random_rotations
from pipeline.solve import estimate_pose
from pipeline.target import load_target

CORE = os.path.join(os.path.dirname(__file__), "..", "pipeline", "core")
FIELDS = ("R", "t", "ok", "triple", "n_candidates", "residual_rad", "residuals_rad")
MODES = {"default": {}, "newton_step=False": {"newton_step": False}, "gauss_newton": {"gauss_newton": True}}


def one_at_a_time(b, target, vis, **kw):
    rows = [estimate_pose(b[i], target, visible=vis[i], **kw) for i in range(b.shape[0])]
    return {k: np.stack([np.asarray(getattr(r, k)) for r in rows]) for k in FIELDS}


def assert_same(batch, ref):
    for k in FIELDS:
        got = np.asarray(getattr(batch, k))
        assert got.shape == ref[k].shape, k
        assert np.array_equal(got, ref[k], equal_nan=True), f"{k} differs on frames " \
            f"{np.flatnonzero(~np.all(np.isclose(got, ref[k], rtol=0, atol=0, equal_nan=True).reshape(len(got), -1), 1))[:10]}"


def random_frames(target, count, rng, noise=2e-4, keep=0.8):
    R = random_rotations(count, rng)
    t = np.c_[rng.uniform(-0.3, 0.3, (count, 2)), rng.uniform(1, 8, count)]
    X = np.einsum("fij,nj->fni", R, target.positions) + t[:, None]
    b = X / np.linalg.norm(X, axis=-1, keepdims=True) + noise * rng.standard_normal(X.shape)
    return b, rng.random(b.shape[:2]) < keep


@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("view", ["end", "corner"])
def test_runs_of_equal_counts(view, mode):
    """3U seen end-on (4 emitters) or corner-on (7), 0.5 px noise: long runs of frames that go into lanes."""
    tg = load_target("3u")
    fr = bench._pose_frames(tg, load_camera("mv1280"), 400, view, np.random.default_rng(31))
    b, vis = fr["b"], fr["vis"]
    batch = estimate_pose(b, tg, visible=vis, **MODES[mode])
    assert batch.ok.mean() > 0.95
    assert_same(batch, one_at_a_time(b, tg, vis, **MODES[mode]))


@pytest.mark.parametrize("name", ["1u", "3u", "rect"])
def test_mixed_counts_and_full_view(name):
    """Random attitudes: visibility drawn per emitter (counts change from frame to frame), then the same
    frames with every emitter seen (one count throughout)."""
    tg = load_target(name)
    rng = np.random.default_rng(32)
    b, vis = random_frames(tg, 300, rng)
    for v in (vis, np.ones_like(vis)):
        for kw in (MODES["default"], MODES["newton_step=False"]):
            assert_same(estimate_pose(b, tg, visible=v, **kw), one_at_a_time(b, tg, v, **kw))


def test_bad_frames_inside_runs():
    """Corrupt frames among good ones (a NaN row, an infinite row, a zero row, a frame of garbage
    directions, too few emitters, bearings off unit length) fail or solve exactly as they do alone,
    and do not disturb the frames they are grouped with."""
    tg = load_target("3u")
    fr = bench._pose_frames(tg, load_camera("mv1280"), 64, "corner", np.random.default_rng(33))
    b, vis = fr["b"].copy(), fr["vis"].copy()
    seen = np.flatnonzero(vis[0])
    b[3, seen[0]] = np.nan              # one seen emitter lost: 6 seen, the run's count changes
    b[9, seen[1]] = [np.inf, 0.0, 1.0]  # corrupt: the frame fails
    b[14, seen[2]] = 0.0                # zero bearing: the frame fails
    b[21] = np.random.default_rng(34).normal(size=b[21].shape)  # no consistent pose
    vis[26, seen[:5]] = False           # 2 seen: too few
    b[30:34] *= 3.7                     # not unit: normalised first
    b[40:44] = np.random.default_rng(35).normal(size=b[40:44].shape)  # a whole group of garbage
    for kw in (MODES["default"], MODES["newton_step=False"]):
        batch = estimate_pose(b, tg, visible=vis, **kw)
        assert not batch.ok[[9, 14, 26]].any()
        assert batch.ok[[0, 1, 2, 4, 5, 30, 31, 32, 33]].all()
        assert_same(batch, one_at_a_time(b, tg, vis, **kw))


def test_garbage_directions_in_lanes():
    """Random directions with every emitter seen: lanes meet every failure on the way (no candidate on
    the first triple, singular systems, large OLAE angles) and hand those frames to op_estimate_pose."""
    tg = load_target("1u")
    rng = np.random.default_rng(36)
    b = rng.normal(size=(400, len(tg), 3))
    vis = np.ones(b.shape[:2], bool)
    for kw in (MODES["default"], MODES["newton_step=False"]):
        assert_same(estimate_pose(b, tg, visible=vis, **kw), one_at_a_time(b, tg, vis, **kw))


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_pose_lanes_c_builds_standalone(tmp_path):
    subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-I", CORE, "-c",
                    os.path.join(CORE, "pose_lanes.c"), "-o", str(tmp_path / "pose_lanes.o")], check=True)


def test_lanes_build_names_the_clone_this_cpu_runs():
    from pipeline import _core

    build = _core.lanes_build()
    assert build in ("x86-64-v3", "baseline")
    with open("/proc/cpuinfo") if os.path.exists("/proc/cpuinfo") else open(os.devnull) as fh:
        flags = next((ln.split(":", 1)[1].split() for ln in fh if ln.startswith("flags")), None)
    if flags is not None and not {"avx2", "fma", "bmi2"} <= set(flags):
        assert build == "baseline"  # no AVX2: the resolver cannot have picked the v3 clone
