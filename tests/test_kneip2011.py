"""The thesis's own solvers, written as it describes them (pipeline/core/thesis/kneip2011.c), which
`orthopose bench` times beside ours.  They must be right before their times mean anything: checked
against the protocol's ground truth, and against each other where they must agree."""
import os
import shutil
import subprocess

import numpy as np
import pytest

from pipeline import _core
from pipeline.bench import THESIS_SOLVER_VARIANT as VARIANTS
from pipeline.bench import THESIS_SOLVERS
from pipeline.protocol import thesis_trials, worst_corner_error

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _solve(variant, tr, u, a=1.0):
    pts = np.ascontiguousarray(tr["points"][:, :3])
    return _core.p3p_2011(np.ascontiguousarray(tr["bearings"]), pts, a, a * u, variant)


@pytest.mark.parametrize("u", [1.0, 3.0])
@pytest.mark.parametrize("name", list(VARIANTS))
def test_recovers_the_protocol_pose(name, u):
    """Thesis protocol (ch. III.B), 1e4 trials: the as-written solvers find the true pose as the
    thesis's MATLAB Kneip did (its Table 2: median 4.5e-12 / 3.4e-12), with the rare misses of an
    unpolished quartic (about 2 in 1,000 on 1e5 trials; OpenGV's Kneip: 1.4 in 1,000)."""
    tr = thesis_trials(10_000, u, seed=11)
    R, t, n = _solve(VARIANTS[name], tr, u)
    assert np.all(n <= 4) and np.all(n >= 0)
    err = worst_corner_error(R, t, n, tr["R"], tr["t"], tr["points"])
    assert np.median(err) < 1e-10
    assert np.mean(err > 1e-6) < 5e-3
    # unused slots are NaN, used ones finite
    used = np.arange(4)[None, :] < n[:, None]
    assert np.all(np.isfinite(R[used])) and np.all(np.isnan(R[~used]))


def test_tailored_per_call_frame_equals_canonical_frame():
    """On the canonical points, the thesis's per-call N is the identity: both forms of the tailored
    solver give the same candidates to rounding."""
    tr = thesis_trials(2_000, 3.0, seed=12)
    R1, t1, n1 = _solve(1, tr, 3.0)
    R2, t2, n2 = _solve(2, tr, 3.0)
    assert np.array_equal(n1, n2)
    ok = np.isfinite(R1)
    np.testing.assert_allclose(R1[ok], R2[ok], atol=1e-9)
    np.testing.assert_allclose(t1[np.isfinite(t1)], t2[np.isfinite(t2)], atol=1e-7)


def test_scale_and_moved_points():
    """The tailored solver takes points in units of a and returns t in the caller's units; the
    unmodified one takes any rigid placement of the points."""
    u, a = 3.0, 0.1
    tr = thesis_trials(500, u, seed=13)
    f = np.ascontiguousarray(tr["bearings"])
    # same bearings, target a times smaller and a times closer: t scales by a
    R, t, n = _core.p3p_2011(f, np.ascontiguousarray(tr["points"][:, :3]), a, a * u, 1)
    err = worst_corner_error(R, t, n, tr["R"], a * tr["t"], a * tr["points"])
    assert np.median(err) < 1e-11
    # general solver, points moved by a rigid transform (world frame != target frame)
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    off = np.array([0.3, -2.0, 5.0])
    Pw = tr["points"] @ q.T + off
    R, t, n = _core.p3p_2011(f, np.ascontiguousarray(Pw[:, :3]), 1.0, u, 0)
    R_true = tr["R"] @ q.T
    t_true = tr["t"] - np.einsum("nij,j->ni", R_true, off)
    err = worst_corner_error(R, t, n, R_true, t_true, Pw)
    assert np.median(err) < 1e-10


def test_bad_input_gives_no_finite_garbage():
    tr = thesis_trials(8, 3.0, seed=14)
    f = np.ascontiguousarray(tr["bearings"]).copy()
    P = np.ascontiguousarray(tr["points"][:, :3]).copy()
    f[0, 0] = np.nan
    P[1] = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]  # collinear points: no eta frame
    R, t, n = _core.p3p_2011(f, P, 1.0, 3.0, 0)
    assert n[0] == 0 and n[1] == 0
    assert np.all(np.isnan(R[:2]))
    R, t, n = _core.p3p_2011(f, P, 1.0, 3.0, 2)
    assert n[0] == 0
    with pytest.raises(ValueError):
        _core.p3p_2011(f, P, -1.0, 3.0, 1)
    with pytest.raises(ValueError):
        _core.p3p_2011(f, P, 1.0, 3.0, 3)
    with pytest.raises(ValueError):
        _core.p3p_2011(f[:0], P[:0], 1.0, 3.0, 0)


def test_bench_times_them_beside_ours():
    tr = thesis_trials(64, 3.0, seed=15)
    f = np.ascontiguousarray(tr["bearings"])
    P = np.ascontiguousarray(tr["points"][:, :3])
    codes = np.array([0, 2, *THESIS_SOLVERS.values()], dtype=np.intc)
    ns, chk = _core.bench_p3p(f, P, 1.0, 3.0, 1, 2, codes)
    assert ns.shape == (2, 2, 5) and np.all(ns > 0) and np.isfinite(chk)
    with pytest.raises(ValueError):
        _core.bench_p3p(f, P, 1.0, 3.0, 1, 2, np.array([7], dtype=np.intc))


def test_builds_standalone_c99(tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    src = os.path.join(ROOT, "pipeline", "core", "thesis", "kneip2011.c")
    res = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-c", src,
                          "-o", str(tmp_path / "k.o")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "malloc" not in open(src).read() and "Python.h" not in open(src).read()


@pytest.mark.parametrize("u", [1.0, 3.0])
def test_plain_python_transcription_equals_the_c(u):
    """pipeline/kneip2011.py, which the bench times in the interpreter, is the C code step for step:
    the same candidates in the same order (spurious ones included, whose values are ill-conditioned:
    hence 1e-6, not rounding)."""
    from pipeline import kneip2011

    tr = thesis_trials(300, u, seed=16)
    f = np.ascontiguousarray(tr["bearings"])
    P = np.ascontiguousarray(tr["points"][:, :3])
    geom = kneip2011.orthogonal_geometry(1.0, u)
    for variant, solve in ((0, lambda a, b: kneip2011.kneip_2011(a, b)),
                           (1, lambda a, b: kneip2011.orthogonal_2011(a, b, geom))):
        R, t, n = _core.p3p_2011(f, P, 1.0, u, variant)
        for i in range(len(f)):
            cands = solve(f[i].tolist(), P[i].tolist())
            assert len(cands) == n[i]
            for j, (Rp, tp) in enumerate(cands):
                np.testing.assert_allclose(np.array(Rp), R[i, j], atol=1e-6)
                np.testing.assert_allclose(np.array(tp), t[i, j], atol=1e-6 * (1 + np.abs(t[i, j]).max()))


def test_plain_python_degenerate_problem_gives_no_candidates():
    from pipeline import kneip2011

    f = [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.1, 0.995]]  # f1 == f2: cot(beta) divides by zero
    P = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 3.0, 0.0]]
    assert kneip2011.kneip_2011(f, P) == []
    assert kneip2011.orthogonal_2011(f, P, kneip2011.orthogonal_geometry(1.0, 3.0)) == []
