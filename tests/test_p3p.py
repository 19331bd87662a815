"""Kneip P3P variants: thesis protocol accuracy, C vs NumPy, OpenCV AP3P, bad input, shapes."""
import os
import shutil
import subprocess

import numpy as np
import pytest

from pipeline import p3p, protocol

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BACKENDS = ("c", "numpy")


def solve(variant, bearings, u, backend="c", scale=1.0):
    """Run ``variant`` on the canonical ``scale x scale*u`` rectangle's first three corners."""
    pts = protocol.rectangle(u)[:3] * scale
    if variant in ("kneip", "kneip_normalized"):
        return getattr(p3p, variant)(bearings, pts, backend=backend)
    if variant == "kneip_orthogonal":
        return p3p.kneip_orthogonal(bearings, scale, scale * u, backend=backend)
    assert u == 1.0
    return p3p.kneip_square(bearings, scale, backend=backend)


CASES = [(v, u) for u in (1.0, 3.0) for v in p3p.VARIANTS if not (v == "kneip_square" and u != 1.0)]


@pytest.fixture(scope="module")
def trials():
    return {u: protocol.thesis_trials(10_000, u, seed=2026) for u in (1.0, 3.0)}


# ---------------------------------------------------------------------------
# accuracy: the thesis protocol (ch. III.B) at 1e4 trials


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("variant,u", CASES)
def test_protocol_accuracy(trials, variant, u, backend):
    tr = trials[u]
    R, t, n = solve(variant, tr["bearings"], u, backend)
    err = protocol.worst_corner_error(R, t, n, tr["R"], tr["t"], tr["points"])
    s = protocol.summarize(err)
    assert s["misses"] == 0, s
    assert s["median"] <= 1e-12, s
    assert s["p999"] <= 1e-9, s
    assert s["max"] <= 1e-6, s


@pytest.mark.parametrize("variant,u", CASES)
def test_candidates_are_poses(trials, variant, u):
    """Every returned candidate is a rotation and reproduces the three bearings exactly."""
    tr = trials[u]
    f = tr["bearings"][:2000]
    R, t, n = solve(variant, f, u)
    assert n.dtype.kind == "i" and np.all((n >= 1) & (n <= 4))
    slot = np.arange(4)[None, :] < n[:, None]
    assert np.all(np.isfinite(R[slot])) and np.all(np.isnan(R[~slot])) and np.all(np.isnan(t[~slot]))
    Rv, tv = R[slot], t[slot]
    assert np.allclose(Rv @ np.swapaxes(Rv, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(Rv), 1.0, atol=1e-9)
    fv = np.repeat(f, n, axis=0)
    X = np.einsum("sij,kj->ski", Rv, protocol.rectangle(u)[:3]) + tv[:, None, :]
    Xn = X / np.linalg.norm(X, axis=-1, keepdims=True)
    assert np.max(np.linalg.norm(Xn - fv, axis=-1)) < 1e-9


@pytest.mark.parametrize("variant,u", CASES)
def test_c_matches_numpy(trials, variant, u):
    f = trials[u]["bearings"]
    Rc, tc, nc = solve(variant, f, u, "c")
    Rn, tn, nn = solve(variant, f, u, "numpy")
    np.testing.assert_array_equal(nc, nn)
    np.testing.assert_array_equal(np.isnan(Rc), np.isnan(Rn))
    ok = ~np.isnan(Rc)
    assert np.max(np.abs(Rc[ok] - Rn[ok])) <= 1e-9
    okt = ~np.isnan(tc)
    assert np.max(np.abs(tc[okt] - tn[okt]) / np.maximum(1.0, np.abs(tn[okt]))) <= 1e-9


def _best(R, t, n, R_true, t_true, pts):
    """The candidate nearest the truth (worst-corner distance), per trial."""
    true = np.einsum("nij,kj->nki", R_true, pts) + t_true[:, None]
    est = np.einsum("nsij,kj->nski", R, pts) + t[:, :, None]
    err = np.linalg.norm(est - true[:, None], axis=-1).max(-1)
    err = np.where(np.arange(R.shape[1])[None] < n[:, None], err, np.inf)
    i = np.argmin(err, axis=1)
    return R[np.arange(len(i)), i], t[np.arange(len(i)), i]


@pytest.mark.parametrize("variant,u", CASES)
def test_variants_agree_with_kneip(trials, variant, u):
    tr = trials[u]
    pts = protocol.rectangle(u)
    Rk, tk = _best(*solve("kneip", tr["bearings"], u), tr["R"], tr["t"], pts)
    Rv, tv = _best(*solve(variant, tr["bearings"], u), tr["R"], tr["t"], pts)
    d = np.linalg.norm(np.einsum("nij,kj->nki", Rv - Rk, pts) + (tv - tk)[:, None], axis=-1).max(-1)
    assert np.max(d) <= 1e-9


@pytest.mark.parametrize("variant,u", CASES)
def test_agrees_with_opencv_ap3p(trials, variant, u):
    """On points in front of the camera, our true candidate matches OpenCV's AP3P one
    (to AP3P's own accuracy: it is the less accurate of the two)."""
    cv2 = pytest.importorskip("cv2")
    tr = trials[u]
    pts = protocol.rectangle(u)
    front = np.nonzero(np.all(tr["bearings"][:, :, 2] > 0.05, axis=1))[0][:150]
    f = tr["bearings"][front]
    Rv, tv = _best(*solve(variant, f, u), tr["R"][front], tr["t"][front], pts)
    checked = 0
    for j, i in enumerate(front):
        img = (f[j, :, :2] / f[j, :, 2:3]).reshape(3, 1, 2)
        k, rvecs, tvecs = cv2.solveP3P(pts[:3].reshape(3, 1, 3), img, np.eye(3), None, flags=cv2.SOLVEPNP_AP3P)
        true = pts @ tr["R"][i].T + tr["t"][i]
        best, best_err = None, np.inf
        for rv, tvec in zip(rvecs, tvecs):
            Rc, _ = cv2.Rodrigues(rv)
            X = pts @ Rc.T + tvec.ravel()
            e = np.linalg.norm(X - true, axis=1).max()
            if e < best_err:
                best, best_err = X, e
        if best is None or best_err > 1e-3:  # AP3P lost this one; nothing to compare
            continue
        ours = pts @ Rv[j].T + tv[j]
        assert np.linalg.norm(ours - best, axis=1).max() <= best_err + 1e-9
        checked += 1
    assert checked >= 100


@pytest.mark.parametrize("variant", ["kneip", "kneip_normalized"])
def test_general_triangles(variant):
    """General (non-right, scaled, offset) triangles for the general solvers."""
    rng = np.random.default_rng(7)
    n = 3000
    P = rng.uniform(-2, 2, (n, 3, 3)) + rng.uniform(-10, 10, (n, 1, 3))
    R = protocol.random_rotations(n, rng)
    t = np.stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(5, 30, n)], 1)
    X = np.einsum("nij,nkj->nki", R, P) + t[:, None]
    f = X / np.linalg.norm(X, axis=-1, keepdims=True)
    for backend in BACKENDS:
        Rs, ts, k = getattr(p3p, variant)(f, P, backend=backend)
        err = protocol.worst_corner_error(Rs, ts, k, R, t, P)
        assert np.median(err) < 1e-11 and np.percentile(err, 99) < 1e-8, backend


def test_scaled_orthogonal_and_square():
    """Metric edge lengths (a = 0.1 m): orthogonal == kneip on explicit points; square == orthogonal(a, a)."""
    for u in (1.0, 3.0):
        tr = protocol.thesis_trials(2000, u, seed=11)
        f = tr["bearings"]
        pts = protocol.rectangle(u)
        Ro, to, no = p3p.kneip_orthogonal(f, 0.1, 0.1 * u)
        err = protocol.worst_corner_error(Ro, to * 10.0, no, tr["R"], tr["t"], pts)
        assert np.max(err) < 1e-8
        Rk, tk, nk = p3p.kneip(f, 0.1 * pts[:3])
        Rb, tb = _best(Ro, to, no, tr["R"], tr["t"] * 0.1, pts * 0.1)
        Rkb, tkb = _best(Rk, tk, nk, tr["R"], tr["t"] * 0.1, pts * 0.1)
        assert np.allclose(Rb, Rkb, atol=1e-9) and np.allclose(tb, tkb, atol=1e-9)
        if u == 1.0:
            for backend in BACKENDS:
                Rs, ts, ns = p3p.kneip_square(f, 0.1, backend=backend)
                Ro2, to2, no2 = p3p.kneip_orthogonal(f, 0.1, 0.1, backend=backend)
                np.testing.assert_array_equal(ns, no2)
                ok = ~np.isnan(Rs)
                assert np.allclose(Rs[ok], Ro2[ok], atol=1e-9)
                assert np.allclose(ts[~np.isnan(ts)], to2[~np.isnan(to2)], atol=1e-9)


# ---------------------------------------------------------------------------
# bad input: n = 0 and all-NaN output, or a clear exception


def _one(u=1.0, seed=3):
    tr = protocol.thesis_trials(1, u, seed=seed)
    return tr["bearings"][0].copy()


def _call(variant, f, backend, pts=None, a=1.0, b=1.0):
    if variant in ("kneip", "kneip_normalized"):
        return getattr(p3p, variant)(f, protocol.rectangle(1.0)[:3] if pts is None else pts, backend=backend)
    if variant == "kneip_orthogonal":
        return p3p.kneip_orthogonal(f, a, b, backend=backend)
    return p3p.kneip_square(f, a, backend=backend)


def _assert_none(R, t, n):
    assert np.all(n == 0)
    assert np.all(np.isnan(R)) and np.all(np.isnan(t))


def _bad_bearings():
    f = _one()
    out = {}
    g = f.copy(); g[1, 0] = np.nan; out["nan"] = g
    g = f.copy(); g[2, 2] = np.inf; out["inf"] = g
    g = f.copy(); g[0] = 0.0; out["zero"] = g
    g = f.copy(); g[1] *= 2.0; out["non_unit"] = g
    g = f.copy(); g[1] *= 1.0 + 1e-5; out["slightly_non_unit"] = g
    g = f.copy(); g[1] = g[0]; out["identical"] = g
    g = f.copy(); g[2] = -g[0]; out["opposite"] = g
    g = f.copy(); g[2] = g[0] + g[1]; g[2] /= np.linalg.norm(g[2]); out["coplanar"] = g
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("variant", p3p.VARIANTS)
@pytest.mark.parametrize("case", list(_bad_bearings()))
def test_bad_bearings_give_no_solution(variant, backend, case):
    _assert_none(*_call(variant, _bad_bearings()[case], backend))


def _bad_points():
    P = protocol.rectangle(1.0)[:3].copy()
    out = {}
    g = P.copy(); g[1, 1] = np.nan; out["nan"] = g
    g = P.copy(); g[2, 0] = -np.inf; out["inf"] = g
    g = P.copy(); g[1] = g[0]; out["coincident_12"] = g
    g = P.copy(); g[2] = g[0]; out["coincident_13"] = g
    g = P.copy(); g[2] = [2.0, 0.0, 0.0]; out["collinear"] = g
    g = np.zeros((3, 3)); out["all_zero"] = g
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("variant", ["kneip", "kneip_normalized"])
@pytest.mark.parametrize("case", list(_bad_points()))
def test_bad_points_give_no_solution(variant, backend, case):
    _assert_none(*_call(variant, _one(), backend, pts=_bad_points()[case]))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("a,b", [(0.0, 1.0), (-1.0, 1.0), (1.0, 0.0), (1.0, -2.0), (np.nan, 1.0),
                                 (1.0, np.inf), (np.inf, 1.0), (1e-300, 1e300)])
def test_bad_edges_give_no_solution(backend, a, b):
    _assert_none(*p3p.kneip_orthogonal(_one(), a, b, backend=backend))
    if not (a > 0 and np.isfinite(a)):
        _assert_none(*p3p.kneip_square(_one(), a, backend=backend))


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_entries_do_not_spoil_the_batch(backend):
    f = protocol.thesis_trials(4, 1.0, seed=5)["bearings"]
    f[1, 0, 0] = np.nan
    R, t, n = p3p.kneip_orthogonal(f, 1.0, 1.0, backend=backend)
    assert n[1] == 0 and np.all(n[[0, 2, 3]] >= 1)


@pytest.mark.parametrize("variant", p3p.VARIANTS)
def test_wrong_shapes_raise_value_error(variant):
    f = _one()
    with pytest.raises(ValueError, match="bearings"):
        _call(variant, f[:2], "c")
    with pytest.raises(ValueError, match="bearings"):
        _call(variant, f.ravel(), "c")
    with pytest.raises(ValueError, match="bearings"):
        _call(variant, np.ones((3, 4)), "c")
    if variant in ("kneip", "kneip_normalized"):
        with pytest.raises(ValueError, match="points"):
            _call(variant, f, "c", pts=np.ones((4, 3)))
        with pytest.raises(ValueError, match="broadcast"):
            _call(variant, np.stack([f] * 2), "c", pts=np.ones((3, 3, 3)))
    elif variant == "kneip_orthogonal":
        with pytest.raises(ValueError, match="broadcast"):
            p3p.kneip_orthogonal(np.stack([f] * 2), [1.0, 2.0, 3.0], 1.0)
        with pytest.raises(ValueError, match="broadcast"):
            p3p.kneip_orthogonal(f, [1.0, 2.0], [1.0, 2.0, 3.0])


@pytest.mark.parametrize("variant", p3p.VARIANTS)
def test_wrong_dtypes_raise_type_error(variant):
    f = _one()
    with pytest.raises(TypeError, match="bearings"):
        _call(variant, f.astype(complex), "c")
    with pytest.raises(TypeError, match="bearings"):
        _call(variant, np.full((3, 3), "x"), "c")
    with pytest.raises(TypeError, match="bearings"):
        _call(variant, [[None] * 3] * 3, "c")
    if variant in ("kneip", "kneip_normalized"):
        with pytest.raises(TypeError, match="points"):
            _call(variant, f, "c", pts=np.ones((3, 3), dtype=complex))
    else:
        with pytest.raises(TypeError):
            _call(variant, f, "c", a="one")


def test_bad_backend():
    with pytest.raises(ValueError, match="backend"):
        p3p.kneip(_one(), protocol.rectangle(1.0)[:3], backend="fortran")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("variant", p3p.VARIANTS)
def test_empty_batch(variant, backend):
    R, t, n = _call(variant, np.empty((0, 3, 3)), backend)
    assert R.shape == (0, 4, 3, 3) and t.shape == (0, 4, 3) and n.shape == (0,)
    R, t, n = _call(variant, np.empty((2, 0, 3, 3)), backend)
    assert R.shape == (2, 0, 4, 3, 3) and n.shape == (2, 0)


# ---------------------------------------------------------------------------
# shapes: broadcasting, non-contiguous input, integer input


def _reference_loop(func, f, *geom):
    """Solve one problem at a time (no broadcasting) for comparison."""
    out = [func(f[i], *(g[i] for g in geom)) for i in range(len(f))]
    return (np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), np.stack([o[2] for o in out]))


@pytest.mark.parametrize("backend", BACKENDS)
def test_broadcasting(backend):
    tr = protocol.thesis_trials(35, 3.0, seed=9)
    f = tr["bearings"].reshape(5, 7, 3, 3)
    pts = protocol.rectangle(3.0)[:3]
    # one set of points for the whole batch
    R, t, n = p3p.kneip(f, pts, backend=backend)
    assert R.shape == (5, 7, 4, 3, 3) and t.shape == (5, 7, 4, 3) and n.shape == (5, 7)
    Rl, tl, nl = _reference_loop(lambda fi, Pi: p3p.kneip(fi, Pi, backend=backend),
                                 tr["bearings"], np.broadcast_to(pts, (35, 3, 3)))
    np.testing.assert_array_equal(n.ravel(), nl)
    np.testing.assert_allclose(R.reshape(35, 4, 3, 3), Rl, atol=1e-12, equal_nan=True)
    # points per row, bearings broadcast over the other axis
    P7 = np.broadcast_to(pts, (7, 3, 3)) * np.linspace(1.0, 2.0, 7)[:, None, None]
    R2, t2, n2 = p3p.kneip_normalized(f[:1], P7, backend=backend)
    assert n2.shape == (1, 7)
    for j in range(7):
        Rj, tj, nj = p3p.kneip_normalized(f[0, j], P7[j], backend=backend)
        assert nj == n2[0, j]
        np.testing.assert_allclose(R2[0, j], Rj, atol=1e-12, equal_nan=True)
        np.testing.assert_allclose(t2[0, j], tj, atol=1e-12, equal_nan=True)
    # edge lengths as arrays broadcasting against the batch
    a = np.linspace(0.5, 1.5, 7)
    R3, t3, n3 = p3p.kneip_orthogonal(f, a, 3.0 * a, backend=backend)
    assert n3.shape == (5, 7)
    for i, j in [(0, 0), (2, 3), (4, 6)]:
        Rij, tij, nij = p3p.kneip_orthogonal(f[i, j], a[j], 3.0 * a[j], backend=backend)
        assert nij == n3[i, j]
        np.testing.assert_allclose(t3[i, j], tij, atol=1e-12, equal_nan=True)
    R4, t4, n4 = p3p.kneip_square(f, a[None, :], backend=backend)
    assert n4.shape == (5, 7)
    # a single problem gives scalar-batch outputs
    R5, t5, n5 = p3p.kneip_orthogonal(f[0, 0], 1.0, 3.0, backend=backend)
    assert R5.shape == (4, 3, 3) and t5.shape == (4, 3) and n5.shape == ()


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_contiguous_input(backend):
    tr = protocol.thesis_trials(40, 1.0, seed=4)
    f = tr["bearings"]
    ref = p3p.kneip_orthogonal(f[::2], 1.0, 1.0, backend=backend)
    big = np.zeros((40, 3, 6))
    big[:, :, ::2] = f
    views = [
        f[::2],  # strided batch
        np.asfortranarray(f)[::2],  # Fortran order
        big[::2, :, ::2],  # strided last axis
        np.swapaxes(np.swapaxes(f, 1, 2).copy(), 1, 2)[::2],  # transposed storage
    ]
    for v in views:
        assert not v.flags.c_contiguous
        R, t, n = p3p.kneip_orthogonal(v, 1.0, 1.0, backend=backend)
        np.testing.assert_array_equal(n, ref[2])
        np.testing.assert_allclose(R, ref[0], atol=0, equal_nan=True)
    pts = np.asfortranarray(np.broadcast_to(protocol.rectangle(1.0)[:3], (20, 3, 3)))
    R, t, n = p3p.kneip(f[::2], pts, backend=backend)
    err = protocol.worst_corner_error(R, t, n, tr["R"][::2], tr["t"][::2], protocol.rectangle(1.0))
    assert np.max(err) < 1e-9


def test_integer_and_float32_input():
    """Integer points and float32 bearings are accepted (converted to float64)."""
    tr = protocol.thesis_trials(50, 3.0, seed=8)
    f32 = tr["bearings"].astype(np.float32)
    R, t, n = p3p.kneip(f32, np.array([[0, 0, 0], [1, 0, 0], [1, 3, 0]]))
    err = protocol.worst_corner_error(R, t, n, tr["R"], tr["t"], protocol.rectangle(3.0))
    assert np.all(n >= 1) and np.median(err) < 1e-3  # float32 bearings: float32 accuracy
    R2, t2, n2 = p3p.kneip_orthogonal(tr["bearings"], 1, 3)
    assert np.all(n2 >= 1)


# ---------------------------------------------------------------------------
# the C core builds alone, as on a flight computer


def test_core_builds_standalone_c99(tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    src = os.path.join(ROOT, "pipeline", "core", "p3p.c")
    out = tmp_path / "p3p.o"
    res = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-c", src,
                          "-o", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    hdr = open(os.path.join(ROOT, "pipeline", "core", "p3p.h")).read()
    assert "Python.h" not in open(src).read() and "Python.h" not in hdr
    assert "malloc" not in open(src).read()


@pytest.mark.parametrize("backend", BACKENDS)
def test_random_input_never_gives_garbage(backend):
    """Random bearings and geometry (mostly no exact solution): whatever is returned is a
    proper rotation that maps the three points onto their rays at the right distances."""
    rng = np.random.default_rng(12)
    N = 20000
    f = rng.normal(size=(N, 3, 3))
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    a = np.exp(rng.uniform(-3, 3, N))
    b = np.exp(rng.uniform(-3, 3, N))
    P = rng.normal(size=(N, 3, 3)) * np.exp(rng.uniform(-3, 3, (N, 1, 1)))
    canon = np.zeros((N, 3, 3))
    canon[:, 1, 0] = canon[:, 2, 0] = a
    canon[:, 2, 1] = b
    square = canon.copy()
    square[:, 2, 1] = a
    for (R, t, n), pts in [(p3p.kneip(f, P, backend=backend), P),
                           (p3p.kneip_normalized(f, P, backend=backend), P),
                           (p3p.kneip_orthogonal(f, a, b, backend=backend), canon),
                           (p3p.kneip_square(f, a, backend=backend), square)]:
        slot = np.arange(4)[None] < n[:, None]
        assert slot.sum() > N // 4
        Rv, tv = R[slot], t[slot]
        pv = np.repeat(pts, n, axis=0)
        fv = np.repeat(f, n, axis=0)
        assert np.abs(Rv @ np.swapaxes(Rv, -1, -2) - np.eye(3)).max() < 1e-6
        assert np.abs(np.linalg.det(Rv) - 1.0).max() < 1e-6
        X = np.einsum("sij,skj->ski", Rv, pv) + tv[:, None]
        depth = np.einsum("ski,ski->sk", X, fv)
        assert np.all(depth > 0)
        scale = np.linalg.norm(pv - pv[:, :1], axis=-1).max(-1)
        assert np.max(np.linalg.norm(X - depth[..., None] * fv, axis=-1).max(-1) / scale) < 1e-6


# ---------------------------------------------------------------------------
# hardening findings (issue #6): no garbage ever leaves the solver


CORPUS_CORE = os.path.join(ROOT, "tests", "corpus", "core")
P3P_CORPUS = sorted(f for f in os.listdir(CORPUS_CORE) if f.startswith("p3p-")) if os.path.isdir(CORPUS_CORE) else []


def _decode_fuzz_input(path):
    """The P3P part of a tests/fuzz/core_fuzz.c input: doubles from byte 8 (native order, missing bytes 0),
    D[0..8] bearings, D[9..17] points, D[18] a, D[19] b."""
    data = open(path, "rb").read()
    buf = (data + bytes(8 + 8 * 20))[: 8 + 8 * 20]
    D = np.frombuffer(buf[8:], dtype=np.float64)
    return D[:9].reshape(3, 3).copy(), D[9:18].reshape(3, 3).copy(), float(D[18]), float(D[19])


def _all_variants(f, P, a, b, backend):
    with np.errstate(all="ignore"):
        return {"kneip": p3p.kneip(f, P, backend=backend),
                "kneip_normalized": p3p.kneip_normalized(f, P, backend=backend),
                "kneip_orthogonal": p3p.kneip_orthogonal(f, a, b, backend=backend),
                "kneip_square": p3p.kneip_square(f, a, backend=backend)}


def _assert_invariants(R, t, n, what):
    """The fuzz harness's contract: counts 0..4, every returned R orthonormal to 1e-9 with det +1, R and t
    finite; unused slots NaN."""
    n = np.asarray(n)
    R = R.reshape((-1, 4, 3, 3))
    t = t.reshape((-1, 4, 3))
    n = n.reshape(-1)
    assert np.all((n >= 0) & (n <= 4)), what
    slot = np.arange(4)[None] < n[:, None]
    Rv, tv = R[slot], t[slot]
    assert np.all(np.isfinite(Rv)) and np.all(np.isfinite(tv)), what
    assert np.all(np.isnan(R[~slot])) and np.all(np.isnan(t[~slot])), what
    if len(Rv):
        e = np.abs(Rv @ np.swapaxes(Rv, -1, -2) - np.eye(3)).max()
        assert e <= 1e-9, (what, e)
        assert np.abs(np.linalg.det(Rv) - 1.0).max() <= 1e-8, what


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", P3P_CORPUS)
def test_hardening_corpus_replay(name, backend):
    """tests/corpus/core/p3p-*.bin (found by the C fuzzer: rotations up to 1e9 off orthonormal, an infinite t)
    now give proper poses or none, in both backends."""
    f, P, a, b = _decode_fuzz_input(os.path.join(CORPUS_CORE, name))
    out = _all_variants(f, P, a, b, backend)
    for variant, (R, t, n) in out.items():
        _assert_invariants(R, t, n, f"{name} {variant} {backend}")
    if "near-collinear" in name:  # thinness 3.6e-10 <= THIN_TOL: degenerate, refused up front
        assert out["kneip"][2] == 0 and out["kneip_normalized"][2] == 0
    if "a-1e308" in name:  # a > SIZE_MAX: refused up front (t would overflow)
        assert out["kneip_square"][2] == 0 and out["kneip_orthogonal"][2] == 0
    if "nonunit" in name:  # |f3|^2 - 1 = -2e-10, renormalised: every variant solves it, poses on the rays
        fu = f / np.linalg.norm(f, axis=1, keepdims=True)
        canon = {"kneip_orthogonal": np.array([[0, 0, 0], [a, 0, 0], [a, b, 0]]),
                 "kneip_square": np.array([[0, 0, 0], [a, 0, 0], [a, a, 0]])}
        for variant, (R, t, n) in out.items():
            assert n >= 1, variant
            pts = canon.get(variant, P)
            for i in range(n):
                X = pts @ R[i].T + t[i]
                assert np.abs(X / np.linalg.norm(X, axis=1, keepdims=True) - fu).max() < 1e-12, variant


def _hard_problems(N, seed):
    """Problems in the spirit of tests/fuzz/core_fuzz_main.c's valid ones: random triangles or canonical
    right-angle triples over 5 decades of scale, near-collinear points (offsets 1e-14..1e-2 of the size),
    very near / very far (narrow fields), bearings off unit length within the 1e-6 tolerance."""
    rng = np.random.default_rng(seed)
    scale = 10.0 ** rng.uniform(-3, 2, N)
    a = scale * 10.0 ** rng.uniform(-1, 1, N)
    b = np.where(rng.random(N) < 0.75, scale * 10.0 ** rng.uniform(-1, 1, N), a)
    canon = np.zeros((N, 3, 3))
    canon[:, 1, 0] = canon[:, 2, 0] = a
    canon[:, 2, 1] = b
    P = np.where((rng.random(N) < 0.5)[:, None, None], canon, scale[:, None, None] * rng.uniform(-1, 1, (N, 3, 3)))
    thin = rng.random(N) < 0.25
    off = scale * 10.0 ** rng.uniform(-14, -2, N)
    P[thin, 2] = 0.5 * (P[thin, 0] + P[thin, 1]) + off[thin, None] * rng.normal(size=(thin.sum(), 3))
    R = protocol.random_rotations(N, rng)
    t = scale[:, None] * np.stack([rng.uniform(-2, 2, N), rng.uniform(-2, 2, N), rng.uniform(2, 100, N)], 1)
    far = rng.random(N) < 0.25
    t[far, 2] = scale[far] * 10.0 ** rng.uniform(-3, 6, far.sum())
    X = np.einsum("nij,nkj->nki", R, P) + t[:, None]
    f = X / np.linalg.norm(X, axis=-1, keepdims=True)
    nonunit = rng.random(N) < 0.25
    f[nonunit] *= 1.0 + rng.uniform(-4e-7, 4e-7, (nonunit.sum(), 3, 1))
    return f, P, a, b


@pytest.mark.parametrize("backend", BACKENDS)
def test_hard_problems_never_give_garbage(backend):
    """Narrow fields, near-degenerate triangles, non-unit bearings: whatever is returned meets the fuzz
    harness's contract exactly (1e-9), and most problems still get a pose."""
    f, P, a, b = _hard_problems(20000, seed=31)
    out = _all_variants(f, P, a, b, backend)
    for variant, (R, t, n) in out.items():
        _assert_invariants(R, t, n, f"{variant} {backend}")
    assert np.mean(out["kneip"][2] > 0) > 0.5


@pytest.mark.parametrize("backend", BACKENDS)
def test_in_tolerance_bearings_are_renormalised(backend):
    """Bearings off unit length by up to 4e-7 give the same poses as the unit ones (to 1e-12)."""
    tr = protocol.thesis_trials(3000, 3.0, seed=21)
    f = tr["bearings"]
    g = f * (1.0 + np.random.default_rng(22).uniform(-4e-7, 4e-7, (len(f), 3, 1)))
    for variant in ("kneip", "kneip_orthogonal"):
        R0, t0, n0 = solve(variant, f, 3.0, backend)
        R1, t1, n1 = solve(variant, g, 3.0, backend)
        np.testing.assert_array_equal(n0, n1)
        ok = ~np.isnan(R0)
        assert np.max(np.abs(R0[ok] - R1[ok])) < 1e-12
        okt = ~np.isnan(t0)
        assert np.max(np.abs(t0[okt] - t1[okt]) / np.maximum(1.0, np.abs(t0[okt]))) < 1e-12


@pytest.mark.parametrize("backend", BACKENDS)
def test_degeneracy_tests_are_scale_invariant(backend):
    """Thin triangles (2 area / longest side^2 <= 1e-6) are refused at every scale, sizes outside
    [1e-64, 1e64] are refused, and within them a scaled problem gives the scaled answer."""
    tr = protocol.thesis_trials(200, 1.0, seed=23)
    f = tr["bearings"]
    R1, t1, n1 = p3p.kneip(f, protocol.rectangle(1.0)[:3], backend=backend)
    assert np.all(n1 >= 1)
    for s in (1e-60, 1e-20, 1e20, 1e60):
        Rs, ts, ns = p3p.kneip(f, s * protocol.rectangle(1.0)[:3], backend=backend)
        np.testing.assert_array_equal(ns, n1)
        ok = ~np.isnan(R1)
        assert np.max(np.abs(Rs[ok] - R1[ok])) < 1e-12
        assert np.nanmax(np.abs(ts / s - t1)) < 1e-9
        Ro, to, no = p3p.kneip_orthogonal(f, s, s, backend=backend)
        np.testing.assert_array_equal(no, n1)
        assert np.nanmax(np.abs(to / s - t1)) < 1e-9
    for s in (1e-66, 1e66):
        _assert_none(*p3p.kneip(f, s * protocol.rectangle(1.0)[:3], backend=backend))
        _assert_none(*p3p.kneip_normalized(f, s * protocol.rectangle(1.0)[:3], backend=backend))
        _assert_none(*p3p.kneip_orthogonal(f, s, s, backend=backend))
        _assert_none(*p3p.kneip_square(f, s, backend=backend))
    f0 = f[0]
    for s in (1e-30, 1.0, 1e30):
        thin = s * np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 5e-7, 0]])  # 2 area / side^2 = 5e-7
        coincident = s * np.array([[0.0, 0, 0], [1e-7, 0, 0], [0.5, 0.5, 0]])  # P1, P2 1e-7 apart
        fat = s * np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 5e-6, 0]])
        _assert_none(*p3p.kneip(f0, thin, backend=backend))
        _assert_none(*p3p.kneip(f0, coincident, backend=backend))
        _assert_invariants(*p3p.kneip(f0, fat, backend=backend), "fat")
        for u in (1e-7, 1e7):
            _assert_none(*p3p.kneip_orthogonal(f0, s, s * u, backend=backend))
    # just inside: u = 1e-5 (a 1 x 1e-5 right triangle seen from close by) is solved
    u = 1e-5
    rng = np.random.default_rng(24)
    Rt = protocol.random_rotations(50, rng)
    tt = np.stack([rng.uniform(-0.5, 0.5, 50), rng.uniform(-0.5, 0.5, 50), rng.uniform(1.0, 3.0, 50)], 1)
    X = np.einsum("nij,kj->nki", Rt, protocol.rectangle(u)[:3]) + tt[:, None]
    Ru, tu, nu = p3p.kneip_orthogonal(X / np.linalg.norm(X, axis=-1, keepdims=True), 1.0, u, backend=backend)
    _assert_invariants(Ru, tu, nu, "u=1e-5")
    assert np.mean(nu >= 1) > 0.9


def test_single_problem_fast_path_equals_the_batch_path():
    # one (3, 3) float64 problem with float edges skips the broadcasting: same answers, same shapes
    d = protocol.thesis_trials(300, 3.0, 11)
    for f, P in zip(d["bearings"], d["points"]):
        f, P = np.ascontiguousarray(f), np.ascontiguousarray(P[:3])
        for single, batch in ((p3p.kneip_orthogonal(f, 1.0, 3.0), p3p.kneip_orthogonal(f[None], 1.0, 3.0)),
                              (p3p.kneip_square(f, 1.0), p3p.kneip_square(f[None], 1.0)),
                              (p3p.kneip(f, P), p3p.kneip(f[None], P[None])),
                              (p3p.kneip_normalized(f, P), p3p.kneip_normalized(f[None], P[None]))):
            assert single[0].shape == (4, 3, 3) and single[1].shape == (4, 3) and single[2].shape == ()
            np.testing.assert_array_equal(single[0], batch[0][0])
            np.testing.assert_array_equal(single[1], batch[1][0])
            assert single[2] == batch[2][0]
    bad = np.full((3, 3), np.nan)
    assert p3p.kneip_orthogonal(bad, 1.0, 3.0)[2] == 0 and p3p.kneip_orthogonal(np.eye(3), -1.0, 3.0)[2] == 0
    assert p3p.kneip(bad, np.eye(3))[2] == 0 and p3p.kneip(np.eye(3), np.zeros((3, 3)))[2] == 0
