"""op_p3p_canonical_lanes and op_p3p_general_lanes (pipeline/core/p3p_lanes.c): four P3P problems
side by side, and the batch API (pipeline.p3p on >= 4 problems), which runs them.

The lane routines are a faster schedule of the one-problem solvers' arithmetic, so every check here
is exact (np.array_equal, not allclose) against op_p3p_kneip_orthogonal / op_p3p_kneip_square /
op_p3p_kneip / op_p3p_kneip_normalized called one problem at a time (a batch of one never enters the
lanes), on thesis-protocol problems and on general triangles in arbitrary position and scale.
"""
import os
import shutil
import subprocess

import numpy as np
import pytest

from pipeline import _core, p3p, protocol

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORE = os.path.join(ROOT, "pipeline", "core")
N = 20_000


def lanes(f, a, b, square):
    """The lane solver on a batch; R, t compacted so the valid slots come first, in slot order."""
    M = len(f)
    R, t, v, n, sc = _core.p3p_canonical_lanes(f, np.broadcast_to(a, M).astype(float),
                                               np.broadcast_to(b, M).astype(float),
                                               np.broadcast_to(square, M).astype(bool))
    assert R.shape == (M, 4, 3, 3) and t.shape == (M, 4, 3) and v.shape == (M, 4)
    assert np.array_equal(v.sum(axis=1), n)
    assert np.isfinite(R[v]).all() and np.isfinite(t[v]).all()
    assert np.isnan(R[~v]).all() and np.isnan(t[~v]).all()
    order = np.argsort(~v, axis=1, kind="stable")  # valid slots first, keeping their order
    Rc = np.take_along_axis(R, order[:, :, None, None], axis=1)
    tc = np.take_along_axis(t, order[:, :, None], axis=1)
    return Rc, tc, n, sc


def one_problem(f, a, b, square):
    """The one-problem solvers, problem by problem as the lane asks (square or orthogonal)."""
    M = len(f)
    a, b, square = (np.broadcast_to(x, M) for x in (a, b, square))
    R = np.full((M, 4, 3, 3), np.nan)
    t = np.full((M, 4, 3), np.nan)
    n = np.zeros(M, dtype=np.intp)
    o = ~square
    if o.any():
        R[o], t[o], n[o] = p3p.kneip_orthogonal(f[o], a[o], b[o])
    if square.any():
        R[square], t[square], n[square] = p3p.kneip_square(f[square], a[square])
    return R, t, n


def assert_same(got, ref, where=None):
    Rc, tc, n, sc = got
    R0, t0, n0 = ref
    keep = ~sc if where is None else (~sc & where)
    assert np.array_equal(n[keep], n0[keep])
    assert np.array_equal(Rc[keep], R0[keep], equal_nan=True)  # NaN only beyond n, on both sides
    assert np.array_equal(tc[keep], t0[keep], equal_nan=True)


def resolvent_has_three_real_roots(f, u):
    """Where p3p.c takes the trigonometric form of the resolvent (disc <= 0), recomputed in NumPy
    from p3p.c's formulas (the sign only; a borderline case either way does not matter here)."""
    f1, f2, f3 = f[:, 0], f[:, 1], f[:, 2]
    dot = lambda p, q: np.einsum("ni,ni->n", p, q)
    w = np.cross(f1, f2)
    inv_s = 1.0 / np.sqrt(dot(w, w))
    x, y, z, b = dot(f1, f3), dot(np.cross(w, f1), f3) * inv_s, dot(w, f3) * inv_s, dot(f1, f2) * inv_s
    wq = x - y * b
    A = -2.0 / u * (b * (y * y + z * z) - x * y)
    B = -1.0 / u**2 * (u * u * (x * x + y * y) - wq * wq - b * b * z * z)
    C = -2.0 / u * y * wq
    D = -1.0 / u**2 * wq * wq
    p = B - 0.375 * A * A
    q = (0.125 * A * A - 0.5 * B) * A + C
    r = ((-0.01171875 * A * A + 0.0625 * B) * A - 0.25 * C) * A + D
    Pt = -(p * p / 36.0 + r / 3.0)
    Q = p * (r / 3.0 - p * p / 108.0) - 0.125 * q * q
    return 0.25 * Q * Q + Pt**3 <= 0.0


@pytest.mark.parametrize("u, square", [(1.0, False), (3.0, False), (1.0, True)])
def test_lanes_equal_the_one_problem_solver(u, square):
    f = protocol.thesis_trials(N, u, seed=2026)["bearings"]
    got = lanes(f, 1.0, u, square)
    ref = one_problem(f, 1.0, u, square)
    assert not got[3].any()  # protocol bearings are unit: no lane left to the scalar solver
    assert_same(got, ref)
    # the trigonometric resolvent branch (scalar fix-up loop in the lanes) occurs and agrees
    trig = resolvent_has_three_real_roots(f, u)
    assert trig.sum() >= 10
    assert_same(got, ref, where=trig)
    assert (ref[2][trig] > 0).all()


def test_mixed_square_and_orthogonal_lanes_and_sizes():
    """Every lane of a group its own problem: square or not, u = 1 or 3, its own size; the batch
    size is not a multiple of 4 (the binding pads the last group)."""
    rng = np.random.default_rng(7)
    M = 8003
    u = np.where(rng.random(M) < 0.5, 1.0, 3.0)
    f = np.where((u == 1.0)[:, None, None], protocol.thesis_trials(M, 1.0, seed=31)["bearings"],
                 protocol.thesis_trials(M, 3.0, seed=32)["bearings"])
    square = (u == 1.0) & (rng.random(M) < 0.5)
    scale = 10.0 ** rng.uniform(-3, 3, M)
    a, b = scale, scale * u
    got = lanes(f, a, b, square)
    assert not got[3].any()
    groups = square[: M - M % 4].reshape(-1, 4)
    assert (groups.any(axis=1) & ~groups.all(axis=1)).sum() > 100  # mixed groups do occur
    assert_same(got, one_problem(f, a, b, square))


def _corrupt(kind, f):
    f = f.copy()
    if kind == "nan":
        f[1, 0] = np.nan
    elif kind == "inf":
        f[2, 1] = np.inf
    elif kind == "zero":
        f[0] = 0.0
    elif kind == "non_unit":  # beyond OP_UNIT_TOL: the scalar solver refuses it
        f[0] *= 1.01
    elif kind == "slightly_non_unit":  # within OP_UNIT_TOL: the scalar solver renormalises
        f[2] *= 1.0 + 1e-9
    elif kind == "coplanar":
        g = f[0] + f[1]
        f[2] = g / np.linalg.norm(g)
    elif kind == "identical":
        f[1] = f[0]
    return f


@pytest.mark.parametrize("kind", ["nan", "inf", "zero", "non_unit", "slightly_non_unit", "coplanar",
                                  "identical", "bad_edge", "nan_edge"])
def test_bad_lane_does_not_affect_the_others(kind):
    M = 400
    f = protocol.thesis_trials(M, 3.0, seed=5)["bearings"]
    rng = np.random.default_rng(3)
    square = rng.random(M) < 0.3
    a = np.ones(M)
    b = np.where(square, 1.0, 3.0)
    clean = lanes(f, a, b, square)
    bad = np.zeros(M, dtype=bool)
    bad[np.arange(0, M, 4) + rng.integers(0, 4, M // 4)] = True  # one bad lane per group
    fb, ab = f.copy(), a.copy()
    for m in np.flatnonzero(bad):
        if kind == "bad_edge":
            ab[m] = -1.0
        elif kind == "nan_edge":
            ab[m] = np.nan
        else:
            fb[m] = _corrupt(kind, f[m])
    got = lanes(fb, ab, b, square)
    ref = one_problem(fb, ab, b, square)
    Rc, tc, n, sc = got
    # the bad lane: refused (n = 0) or handed to the scalar solver; never a wrong answer
    assert ((n[bad] == 0) | sc[bad]).all()
    assert_same(got, ref)  # where the lanes answer, it is the scalar answer (incl. n = 0)
    if kind == "slightly_non_unit":
        assert sc[bad].all() and (ref[2][bad] > 0).all()  # renormalisation: the scalar path's job
    # the good lanes of the same groups are untouched, bit for bit
    good = ~bad
    for x, y in zip(got[:3], clean[:3]):
        assert np.array_equal(x[good], y[good], equal_nan=True)
    assert not sc[good].any()


def test_binding_rejects_wrong_shapes():
    f = protocol.thesis_trials(3, 1.0, seed=1)["bearings"]
    with pytest.raises(ValueError):
        _core.p3p_canonical_lanes(f.reshape(3, 9), np.ones(3), np.ones(3), np.zeros(3, bool))
    with pytest.raises(ValueError):
        _core.p3p_canonical_lanes(f, np.ones(2), np.ones(3), np.zeros(3, bool))
    R, t, v, n, sc = _core.p3p_canonical_lanes(f[:0], np.ones(0), np.ones(0), np.zeros(0, bool))
    assert R.shape == (0, 4, 3, 3) and n.shape == (0,)


def test_lanes_core_builds_standalone_c99(tmp_path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    src = os.path.join(CORE, "p3p_lanes.c")
    res = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-c", src,
                          "-I", CORE, "-o", str(tmp_path / "p3p_lanes.o")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    for name in ("p3p_lanes.c", "p3p_lanes.h", "p3p_consts.h"):
        text = open(os.path.join(CORE, name)).read()
        assert "Python.h" not in text and "malloc" not in text


HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "p3p.h"
#include "p3p_lanes.h"
/* argv[1]: M problems of 12 doubles (9 bearings, a, b, square); prints compared, mismatches, scalar */
int main(int argc, char **argv)
{
    FILE *fi;
    long M, m0, compared = 0, bad = 0, nscalar = 0;
    static double buf[12 * 40000];
    if (argc < 3 || !(fi = fopen(argv[1], "rb"))) return 2;
    M = atol(argv[2]);
    if (M > 40000 || fread(buf, sizeof(double), (size_t)(12 * M), fi) != (size_t)(12 * M)) return 3;
    fclose(fi);
    for (m0 = 0; m0 + OP_LANES <= M; m0 += OP_LANES) {
        double f[9][OP_LANES], R[4][9][OP_LANES], t[4][3][OP_LANES], valid[4][OP_LANES];
        op_orthogonal_geometry geo[OP_LANES];
        const op_orthogonal_geometry *gp[OP_LANES];
        int sq[OP_LANES], n[OP_LANES], sc[OP_LANES], l, k, s;
        for (l = 0; l < OP_LANES; l++) {
            const double *p = buf + 12 * (m0 + l);
            for (k = 0; k < 9; k++) f[k][l] = p[k];
            sq[l] = p[11] != 0.0;
            op_orthogonal_geometry_init(&geo[l], p[9], sq[l] ? p[9] : p[10]);
            gp[l] = &geo[l];
        }
        op_p3p_canonical_lanes((const double(*)[OP_LANES])f, gp, sq, R, t, valid, n, sc);
        for (l = 0; l < OP_LANES; l++) {
            const double *p = buf + 12 * (m0 + l);
            double R1[36], t1[12];
            int n1, j = 0, ok;
            if (sc[l]) { nscalar++; continue; }
            n1 = sq[l] ? op_p3p_kneip_square(p, p[9], R1, t1) : op_p3p_kneip_orthogonal(p, &geo[l], R1, t1);
            ok = n1 == n[l];
            for (s = 0; s < 4 && ok; s++) {
                if (valid[s][l] != 1.0) continue;
                for (k = 0; k < 9; k++) ok &= R[s][k][l] == R1[9 * j + k];
                for (k = 0; k < 3; k++) ok &= t[s][k][l] == t1[3 * j + k];
                j++;
            }
            compared++;
            bad += !ok;
        }
    }
    printf("%ld %ld %ld\n", compared, bad, nscalar);
    return 0;
}
"""


def _compiler(name):
    """The C compiler to build a harness with: the system's cc, or Clang when it is installed.  Clang
    is worth its own run: it contracts a * b + c into an FMA unless the source says not to, which
    would break the bit-for-bit equality wherever FMA exists (x86-64-v3, any aarch64)."""
    cc = shutil.which("cc") or shutil.which("gcc") if name == "cc" else shutil.which(name)
    if cc is None:
        pytest.skip(f"no {name}")
    return cc


def _build_harness(tmp_path, source, flags, compiler):
    """A C harness program linked with p3p.c and p3p_lanes.c, as setup.py compiles them
    (-std=c99 -O2 -fno-math-errno) plus `flags`; skips where this CPU or compiler lacks x86-64-v3."""
    cc = _compiler(compiler)
    v3 = "-march=x86-64-v3" in flags
    if v3 and not _cpu_has("avx2", "fma", "bmi2"):
        pytest.skip("CPU without x86-64-v3")
    (tmp_path / "main.c").write_text(source)
    exe = tmp_path / "harness"
    res = subprocess.run([cc, "-std=c99", "-O2", "-fno-math-errno", "-Wall", "-Wextra", *flags, "-I", CORE,
                          str(tmp_path / "main.c"), os.path.join(CORE, "p3p.c"), os.path.join(CORE, "p3p_lanes.c"),
                          "-o", str(exe), "-lm"], capture_output=True, text=True)
    if res.returncode != 0 and v3:
        pytest.skip("compiler without -march=x86-64-v3: " + res.stderr[-200:])
    assert res.returncode == 0, res.stderr
    return exe


def _cpu_has(*flags):
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return all(f" {f}" in text for f in flags)


@pytest.mark.parametrize("flags", [
    ["-DOP_NO_CLONES"],  # the baseline (SSE2) code, whatever this CPU has
    ["-DOP_NO_CLONES", "-march=x86-64-v3"],  # the AVX2 code
    ["-DOP_GN_TOL=0"],  # every candidate takes the Gauss-Newton path, in both solvers
])
@pytest.mark.parametrize("compiler", ["cc", "clang"])
def test_each_code_path_equals_the_one_problem_solver_in_c(tmp_path, flags, compiler):
    """The lane routine and the one-problem solvers compiled together in a small C program, as
    setup.py compiles them (-std=c99 -O2 -fno-math-errno), once per code path."""
    M = 12_000
    rng = np.random.default_rng(41)
    u = np.where(rng.random(M) < 0.5, 1.0, 3.0)
    f = np.where((u == 1.0)[:, None, None], protocol.thesis_trials(M, 1.0, seed=42)["bearings"],
                 protocol.thesis_trials(M, 3.0, seed=43)["bearings"])
    square = (u == 1.0) & (rng.random(M) < 0.5)
    data = np.concatenate([f.reshape(M, 9), np.ones((M, 1)), u[:, None], square[:, None]], axis=1)
    data.astype(np.float64).tofile(tmp_path / "in.bin")
    exe = _build_harness(tmp_path, HARNESS, flags, compiler)
    out = subprocess.run([str(exe), str(tmp_path / "in.bin"), str(M)], capture_output=True, text=True, check=True)
    compared, bad, nscalar = map(int, out.stdout.split())
    assert (compared, bad, nscalar) == (M, 0, 0)


# --------------------------------------------------------------------------------------------------
# the general solvers: op_p3p_general_lanes, and the batch API of all four variants

GENERAL = ("kneip", "kneip_normalized")


def general_lanes(f, P, normalized):
    """op_p3p_general_lanes on a batch; R, t compacted so the valid slots come first, in slot order."""
    M = len(f)
    R, t, v, n, sc = _core.p3p_general_lanes(np.ascontiguousarray(f), np.ascontiguousarray(P), normalized)
    assert R.shape == (M, 4, 3, 3) and t.shape == (M, 4, 3) and v.shape == (M, 4)
    assert np.array_equal(v.sum(axis=1), n)
    assert np.isfinite(R[v]).all() and np.isfinite(t[v]).all()
    order = np.argsort(~v, axis=1, kind="stable")
    Rc = np.take_along_axis(R, order[:, :, None, None], axis=1)
    tc = np.take_along_axis(t, order[:, :, None], axis=1)
    return Rc, tc, n, sc


def one_by_one(variant, f, geom):
    """The one-problem solver of `variant`, one p3p_batch call per problem (N = 1: no lanes)."""
    M = len(f)
    f9 = np.ascontiguousarray(f, dtype=float).reshape(M, 9)
    g = np.ascontiguousarray(geom, dtype=float).reshape(M, -1)
    R = np.empty((M, 4, 3, 3))
    t = np.empty((M, 4, 3))
    n = np.empty(M, dtype=np.intp)
    for i in range(M):
        Ri, ti, ni = _core.p3p_batch(variant, f9[i:i + 1], g[i:i + 1])
        R[i], t[i], n[i] = Ri[0], ti[0], ni[0]
    return R, t, n


def general_triangles(M, seed):
    """General (non-right) triangles, offset up to 10 and scaled over 6 decades, as test_p3p builds
    them; bearings of a true pose in front of the camera."""
    rng = np.random.default_rng(seed)
    scale = 10.0 ** rng.uniform(-3, 3, M)
    P = (rng.uniform(-2, 2, (M, 3, 3)) + rng.uniform(-10, 10, (M, 1, 3))) * scale[:, None, None]
    R = protocol.random_rotations(M, rng)
    t = np.stack([rng.uniform(-3, 3, M), rng.uniform(-3, 3, M), rng.uniform(5, 30, M)], 1) * scale[:, None]
    X = np.einsum("nij,nkj->nki", R, P) + t[:, None]
    return X / np.linalg.norm(X, axis=-1, keepdims=True), P


def moved_protocol(M, u, seed):
    """Protocol problems with the rectangle's three points moved by a random similarity (rotation,
    offset, scale 1e-3..1e3): the same bearings, a world frame in arbitrary position and scale."""
    f = protocol.thesis_trials(M, u, seed=seed)["bearings"]
    rng = np.random.default_rng(seed + 1)
    Q = protocol.random_rotations(M, rng)
    s = 10.0 ** rng.uniform(-3, 3, M)
    c = rng.uniform(-100, 100, (M, 3))
    P0 = protocol.rectangle(u)[:3]
    P = s[:, None, None] * (np.einsum("nij,kj->nki", Q, P0) + c[:, None])
    return f, P


@pytest.mark.parametrize("u", [1.0, 3.0])
@pytest.mark.parametrize("normalized", [False, True])
def test_general_lanes_equal_the_one_problem_solver(u, normalized):
    """>= 2e4 protocol problems, half on the canonical rectangle, half with its points moved."""
    variant = GENERAL[normalized]
    M = 10_000
    tr = protocol.thesis_trials(M, u, seed=2027)
    f1, P1 = tr["bearings"], np.ascontiguousarray(tr["points"][:, :3])
    f2, P2 = moved_protocol(M, u, seed=2028)
    f, P = np.concatenate([f1, f2]), np.concatenate([P1, P2])
    got = general_lanes(f, P, normalized)
    ref = one_by_one(variant, f, P)
    assert not got[3].any()
    assert_same(got, ref)
    assert (ref[2] > 0).mean() > 0.99
    trig = np.concatenate([resolvent_has_three_real_roots(f1, u), resolvent_has_three_real_roots(f2, u)])
    assert trig.sum() >= 10  # the trigonometric resolvent (the scalar fix-up) occurs and agrees
    assert_same(got, ref, where=trig)


@pytest.mark.parametrize("normalized", [False, True])
def test_general_lanes_on_general_triangles(normalized):
    f, P = general_triangles(20_003, seed=11)
    got = general_lanes(f, P, normalized)
    ref = one_by_one(GENERAL[normalized], f, P)
    assert not got[3].any()
    assert_same(got, ref)
    assert (ref[2] > 0).mean() > 0.99


def _corrupt_points(kind, P):
    P = P.copy()
    if kind == "nan_point":
        P[1, 1] = np.nan
    elif kind == "inf_point":
        P[2, 0] = -np.inf
    elif kind == "coincident_12":
        P[1] = P[0]
    elif kind == "coincident_13":
        P[2] = P[0]
    elif kind == "collinear":
        P[2] = P[0] + 2.0 * (P[1] - P[0])
    elif kind == "nearly_collinear":  # thinness 1e-9 < OP_THIN_TOL
        d = P[1] - P[0]
        e = np.cross(d, [0.3, 0.5, 0.7])
        P[2] = P[0] + 2.0 * d + 1e-9 * np.linalg.norm(d) * e / np.linalg.norm(e)
    elif kind == "all_zero":
        P[:] = 0.0
    elif kind == "huge":  # longest side beyond OP_SIZE_MAX
        P *= 1e70
    elif kind == "tiny":  # below OP_SIZE_MIN
        P *= 1e-70
    return P


BAD_POINTS = ["nan_point", "inf_point", "coincident_12", "coincident_13", "collinear", "nearly_collinear",
              "all_zero", "huge", "tiny"]
BAD_BEARINGS = ["nan", "inf", "zero", "non_unit", "slightly_non_unit", "coplanar", "identical"]


@pytest.mark.parametrize("normalized", [False, True])
@pytest.mark.parametrize("kind", BAD_POINTS + BAD_BEARINGS)
def test_bad_general_lane_does_not_affect_the_others(kind, normalized):
    M = 400
    f, P = general_triangles(M, seed=13)
    rng = np.random.default_rng(17)
    clean = general_lanes(f, P, normalized)
    bad = np.zeros(M, dtype=bool)
    bad[np.arange(0, M, 4) + rng.integers(0, 4, M // 4)] = True  # one bad lane per group
    fb, Pb = f.copy(), P.copy()
    for m in np.flatnonzero(bad):
        if kind in BAD_POINTS:
            Pb[m] = _corrupt_points(kind, P[m])
        else:
            fb[m] = _corrupt(kind, f[m])
    got = general_lanes(fb, Pb, normalized)
    ref = one_by_one(GENERAL[normalized], fb, Pb)
    Rc, tc, n, sc = got
    assert ((n[bad] == 0) | sc[bad]).all()
    assert_same(got, ref)
    if kind == "slightly_non_unit":
        assert sc[bad].all() and (ref[2][bad] > 0).all()
    else:
        assert (ref[2][bad] == 0).all()  # refused by the one-problem solver too
    good = ~bad
    for x, y in zip(got[:3], clean[:3]):
        assert np.array_equal(x[good], y[good], equal_nan=True)
    assert not sc[good].any()


def _mixed_batch(M, seed, u=3.0):
    """Protocol bearings with a few bad problems sprinkled in: refused ones and ones the lanes hand
    back to the one-problem solver (bearings needing renormalisation)."""
    tr = protocol.thesis_trials(M, u, seed=seed)
    f = tr["bearings"].copy()
    rng = np.random.default_rng(seed)
    kinds = BAD_BEARINGS
    for m, kind in zip(rng.choice(M, 60, replace=False), np.resize(kinds, 60)):
        f[m] = _corrupt(kind, f[m])
    return f, np.ascontiguousarray(tr["points"][:, :3]), rng


@pytest.mark.parametrize("variant", ["kneip", "kneip_normalized", "kneip_orthogonal", "kneip_square"])
def test_batch_api_equals_one_problem_calls(variant):
    """pipeline.p3p on a batch (lanes for groups of 4, the rest one at a time) against one call per
    problem, bit for bit; M not a multiple of 4; per-problem and broadcast geometry."""
    M = 4003
    f, P, rng = _mixed_batch(M, seed=23, u=1.0 if variant == "kneip_square" else 3.0)
    fn = getattr(p3p, variant)
    if variant in GENERAL:
        Pm, _ = moved_protocol(M, 3.0, seed=24)
        Pm = np.where((np.arange(M) % 3 == 0)[:, None, None], P, Pm)  # some on the rectangle itself
        cases = [(f, Pm, Pm), (f, P[0], np.broadcast_to(P[0], (M, 3, 3)))]
    elif variant == "kneip_orthogonal":
        a = 10.0 ** rng.uniform(-2, 2, M)
        ab = np.stack([a, 3.0 * a], 1)
        cases = [(f, (a, 3.0 * a), ab), (f, (0.1, 0.3), np.broadcast_to([0.1, 0.3], (M, 2)))]
    else:
        a = 10.0 ** rng.uniform(-2, 2, M)
        cases = [(f, (a,), a[:, None]), (f, (0.2,), np.full((M, 1), 0.2))]
    for fb, args, geom in cases:
        args = args if isinstance(args, tuple) else (args,)
        R, t, n = fn(fb, *args)
        R0, t0, n0 = one_by_one(variant, fb, geom)
        assert np.array_equal(n, n0)
        assert np.array_equal(R, R0, equal_nan=True) and np.array_equal(t, t0, equal_nan=True)
        assert (n > 0).mean() > 0.95 and (n == 0).sum() >= 30  # the bad problems are in there
    # one bearing triple for a whole batch of geometries (Mf = 1)
    if variant in GENERAL:
        R, t, n = fn(f[0], Pm[:9])
        R0, t0, n0 = one_by_one(variant, np.broadcast_to(f[0], (9, 3, 3)), Pm[:9])
        assert np.array_equal(n, n0) and np.array_equal(R, R0, equal_nan=True)
        assert np.array_equal(t, t0, equal_nan=True)


def test_general_lanes_binding_rejects_wrong_shapes():
    f = protocol.thesis_trials(3, 1.0, seed=1)["bearings"]
    with pytest.raises(ValueError):
        _core.p3p_general_lanes(f.reshape(3, 9), f, False)
    with pytest.raises(ValueError):
        _core.p3p_general_lanes(f, f[:2], False)
    R, t, v, n, sc = _core.p3p_general_lanes(f[:0], f[:0], True)
    assert R.shape == (0, 4, 3, 3) and n.shape == (0,)


HARNESS_GENERAL = r"""
#include <stdio.h>
#include <stdlib.h>
#include "p3p.h"
#include "p3p_lanes.h"
/* argv[1]: M problems of 18 doubles (9 bearings, 9 points); argv[3]: normalized.
 * Prints compared, mismatches, scalar */
int main(int argc, char **argv)
{
    FILE *fi;
    long M, m0, compared = 0, bad = 0, nscalar = 0;
    static double buf[18 * 40000];
    int norm;
    if (argc < 4 || !(fi = fopen(argv[1], "rb"))) return 2;
    M = atol(argv[2]);
    norm = atoi(argv[3]);
    if (M > 40000 || fread(buf, sizeof(double), (size_t)(18 * M), fi) != (size_t)(18 * M)) return 3;
    fclose(fi);
    for (m0 = 0; m0 + OP_LANES <= M; m0 += OP_LANES) {
        double f[9][OP_LANES], P[9][OP_LANES], R[4][9][OP_LANES], t[4][3][OP_LANES], valid[4][OP_LANES];
        int n[OP_LANES], sc[OP_LANES], l, k, s;
        for (l = 0; l < OP_LANES; l++) {
            const double *p = buf + 18 * (m0 + l);
            for (k = 0; k < 9; k++) f[k][l] = p[k];
            for (k = 0; k < 9; k++) P[k][l] = p[9 + k];
        }
        op_p3p_general_lanes((const double(*)[OP_LANES])f, (const double(*)[OP_LANES])P, norm, R, t, valid, n, sc);
        for (l = 0; l < OP_LANES; l++) {
            const double *p = buf + 18 * (m0 + l);
            double R1[36], t1[12];
            int n1, j = 0, ok;
            if (sc[l]) { nscalar++; continue; }
            n1 = norm ? op_p3p_kneip_normalized(p, p + 9, R1, t1) : op_p3p_kneip(p, p + 9, R1, t1);
            ok = n1 == n[l];
            for (s = 0; s < 4 && ok; s++) {
                if (valid[s][l] != 1.0) continue;
                for (k = 0; k < 9; k++) ok &= R[s][k][l] == R1[9 * j + k];
                for (k = 0; k < 3; k++) ok &= t[s][k][l] == t1[3 * j + k];
                j++;
            }
            compared++;
            bad += !ok;
        }
    }
    printf("%ld %ld %ld\n", compared, bad, nscalar);
    return 0;
}
"""


@pytest.mark.parametrize("flags", [
    ["-DOP_NO_CLONES"],
    ["-DOP_NO_CLONES", "-march=x86-64-v3"],
    ["-DOP_GN_TOL=0"],
])
@pytest.mark.parametrize("compiler", ["cc", "clang"])
def test_each_code_path_of_the_general_lanes_equals_the_one_problem_solver_in_c(tmp_path, flags, compiler):
    M = 12_000
    f1, P1 = moved_protocol(M // 3, 3.0, seed=51)
    f2, P2 = moved_protocol(M // 3, 1.0, seed=52)
    f3, P3 = general_triangles(M // 3, seed=53)
    f, P = np.concatenate([f1, f2, f3]), np.concatenate([P1, P2, P3])
    perm = np.random.default_rng(54).permutation(M)  # every group a mix
    data = np.concatenate([f[perm].reshape(M, 9), P[perm].reshape(M, 9)], axis=1)
    data.astype(np.float64).tofile(tmp_path / "in.bin")
    exe = _build_harness(tmp_path, HARNESS_GENERAL, flags, compiler)
    for norm in ("0", "1"):
        out = subprocess.run([str(exe), str(tmp_path / "in.bin"), str(M), norm], capture_output=True, text=True,
                             check=True)
        assert tuple(map(int, out.stdout.split())) == (M, 0, 0), norm
