"""Kneip P3P solvers (Kneip, Scaramuzza, Siegwart, CVPR 2011), general and tailored.

Four variants, one API, two backends (``backend="c"``, the default, runs the C99
core ``pipeline/core/p3p.c`` with the batch loop in C: a batch of 4 or more runs
four problems side by side in ``p3p_lanes.c``, bit for bit the same results;
``backend="numpy"`` is the readable vectorised reference below, the same
algorithm step for step):

``kneip(bearings, points)``
    The general solver of the thesis ch. III.A.3 / Table 4 row 1: points given
    per call, world -> target frame ``N`` and camera -> ``tau`` frame ``T`` as
    in eqs. (3), quartic in ``cos(theta)``.
``kneip_normalized(bearings, points)``
    ch. IV.B: the same in units of ``|P2 - P1|`` (Table 4 row 2); depths are
    scaled back with three multiplications.
``kneip_orthogonal(bearings, a, b)``
    ch. IV.C / Table 4 row 3: canonical points ``P1=(0,0,0)``, ``P2=(a,0,0)``,
    ``P3=(a,b,0)`` (right angle at P2), ``p1 = 1``, ``p2 = u = b/a``; no point
    reordering (ch. IV.A); the geometry terms are precomputed once.
``kneip_square(bearings, a)``
    ch. IV.D / Table 4 row 4: the same with ``a == b``.

Shapes: ``bearings (..., 3, 3)`` unit vectors in the camera frame
(``bearings[..., i, :]`` looks at point ``i``), ``points (..., 3, 3)``, ``a``,
``b`` scalars or arrays; all broadcast by NumPy's rules.  Returns ``R (...,4,3,3)``,
``t (...,4,3)`` (``X_cam = R @ X_world + t``; for the tailored solvers the world
is the canonical frame above) and ``n (...)`` the number of solutions; slots
``>= n`` are NaN.

What differs from the original paper's code (all documented in the README):

* the quartic is *homogenised*: every coefficient of Table 4 is multiplied by
  ``z^2`` (``z`` the third component of ``f3`` in the ``tau`` frame), so
  ``phi1^2 -> x^2``, ``phi1 phi2 -> x y``, ``phi2^2 -> y^2``, ``1 -> z^2``: no
  division by ``z`` (which vanishes when the camera nears the target plane)
  and none by ``phi2`` in ``cot(alpha)``;
* the coefficients are *factored* into sums of squares (algebraically equal
  to Table 4, see :func:`_coeffs_general`), so the small ones do not come out
  of cancellation; for the orthogonal target ``a0 = (x - y b)^2``;
* no reordering of P1/P2 in any variant: the candidates are recovered as the
  three depths ``lambda_i`` (``|CP1|`` by the sine rule, ``|CP2|``, ``|CP3|``
  in the target frame), which do not depend on the sign of ``sin(theta)``;
  the pose then comes from the three camera-frame points ``lambda_i f_i``,
  so ``theta < 0`` needs no special case (ch. IV.A);
* ``sin(alpha)``, ``cos(alpha)`` come from the numerator and denominator of
  ``cot(alpha)`` with one square root (no ``sqrt(1 - c^2)``);
* the quartic is solved by Ferrari through the resolvent cubic, whose largest
  root (closed form; the C core takes its cube root by a bit estimate and
  two Halley steps, the second folded into Cardano's division, mirrored
  here) gets one Newton step; complex root pairs
  are skipped; then the three depths of every candidate whose distance
  equations miss by more than ``GN_TOL = 1e-13`` (relative) get one
  Gauss-Newton step (a second changed no protocol figure), as Lambda Twist does,
  with the distance residual written ``(l_i - l_j)^2 + l_i l_j |f_i - f_j|^2 -
  d_ij^2`` (no cancellation of range-sized squares, insensitive to the
  last-bit norm of the bearings); a candidate whose depths then miss the
  three distance equations by more than ``1e-8`` relative, or with a depth
  ``<= 0``, is dropped (a genuine root polishes to ~1e-15; what fails is, for
  inconsistent input, a root whose third point lies behind its bearing);
* a final acceptance check on every pose before it is returned:
  ``|ex.ex - 1| + |ey.ey - 1| + |ex.ey| <= ORTHO_TOL = 5e-10`` (``ex``, ``ey``
  the target axes in the camera; the sum bounds ``|R R^T - I|``) and ``t``
  finite.  A genuine candidate is at ~1e-13; what fails is numerical garbage
  from an ill-conditioned problem (narrow field, near-degenerate triangle).

Bad input gives ``n = 0`` (every test scale-invariant): non-finite values,
bearings that are not unit (``| |f|^2 - 1 | > 1e-6``; within that they are
renormalised, by a second-order series, unless already unit to ``1e-15``:
the tau frame assumes unit bearings and in a narrow field a 1e-10 length
error is a large angle error), bearings whose determinant ``|det[f1 f2 f3]|
<= 1e-12`` (identical, parallel or coplanar bearings: collinear image points),
sizes (``a``, ``b``, the longest side of the point triangle) outside
``[1e-64, 1e64]`` (the general quartic carries the fourth power of the size),
thin triangles ``2 area / longest side^2 <= 1e-6`` (coincident or collinear
points relative to their size; ``b / a`` outside about ``(1e-6, 1e6)`` for the
tailored solvers), ``a <= 0``, ``b <= 0``.  Wrong shapes or dtypes raise
``ValueError`` / ``TypeError``.
"""
from __future__ import annotations

import numpy as np

MAX_SOLUTIONS = 4

#: bearings must satisfy | |f|^2 - 1 | <= UNIT_TOL
UNIT_TOL = 1e-6
#: bearings with | |f|^2 - 1 | <= UNIT_EXACT are used as given, the others renormalised
UNIT_EXACT = 1e-15
#: |det[f1 f2 f3]| <= DET_TOL: coplanar / parallel bearings, no solution
DET_TOL = 1e-12
#: triangles with 2 area / longest side^2 <= THIN_TOL are collinear / have coincident points
THIN_TOL = 1e-6
#: edge lengths and the longest side of the point triangle must lie in [SIZE_MIN, SIZE_MAX]
SIZE_MIN, SIZE_MAX = 1e-64, 1e64
#: a candidate whose relative distance residual exceeds this after polishing is dropped
ACCEPT_TOL = 1e-8
#: final check: |ex.ex - 1| + |ey.ey - 1| + |ex.ey| <= ORTHO_TOL (bounds |R R^T - I|), t finite
ORTHO_TOL = 5e-10
#: roots with |cos(theta)| > 1 + COS_TOL are dropped, the others clamped
COS_TOL = 1e-6

#: polishing: guarded Newton steps on the quartic, Newton steps on the resolvent cubic,
#: and the Gauss-Newton test below (the C core uses the same values)
QUARTIC_NEWTON = 0
CBRT_HALLEY = 2  # the second folded into Cardano's division (_cardano_root)
CUBIC_NEWTON = 1
#: a candidate whose distance equations hold to GN_TOL (relative) skips the Gauss-Newton step
GN_TOL = 1e-13

VARIANTS = ("kneip", "kneip_normalized", "kneip_orthogonal", "kneip_square")

# ----------------------------------------------------------------------------
# input handling
# ----------------------------------------------------------------------------


def _check_backend(backend):
    if backend not in ("c", "numpy"):
        raise ValueError(f"backend must be 'c' or 'numpy', got {backend!r}")


def _as_real(x, name):
    arr = np.asarray(x)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


def _as_triplets(x, name):
    arr = _as_real(x, name)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3) (three 3-vectors), got {arr.shape}")
    return arr


def _batch_shape(*shapes):
    try:
        return np.broadcast_shapes(*shapes)
    except ValueError:
        raise ValueError("batch shapes do not broadcast: " + ", ".join(str(s) for s in shapes)) from None


def _flat(arr, batch, tail):
    """``arr`` broadcast to ``batch + tail`` and flattened to ``(M, prod(tail))``, M in {1, N}."""
    if int(np.prod(arr.shape[: arr.ndim - len(tail)], dtype=np.int64)) == 1:
        return np.ascontiguousarray(arr.reshape((1, -1)))
    full = np.broadcast_to(arr, batch + tail)
    return np.ascontiguousarray(full.reshape((-1, int(np.prod(tail, dtype=np.int64)))))


def _run(variant, bearings, geom, geom_tail, backend):
    """Common driver: ``geom`` is the points ``(...,3,3)`` or the edge lengths ``(..., k)``."""
    _check_backend(backend)
    batch = _batch_shape(bearings.shape[:-2], geom.shape[: geom.ndim - len(geom_tail)])
    N = int(np.prod(batch, dtype=np.int64))
    f = _flat(bearings, batch, (3, 3))
    g = _flat(geom, batch, geom_tail)
    if N == 0:
        R = np.empty((0, 4, 3, 3))
        t = np.empty((0, 4, 3))
        n = np.empty((0,), dtype=np.intp)
    elif backend == "c":
        from . import _core

        R, t, n = _core.p3p_batch(variant, f, g)
    else:
        f = np.broadcast_to(f, (N, 9)).reshape(N, 3, 3)
        g = np.broadcast_to(g, (N, g.shape[1]))
        R, t, n = _NUMPY[variant](f, g)
    return R.reshape(batch + (4, 3, 3)), t.reshape(batch + (4, 3)), n.reshape(batch)


def _single_general(bearings, points, backend):
    """True for one float64 C-contiguous (3, 3) problem with (3, 3) points on the C backend (as
    :func:`_single_problem`: the broadcasting machinery costs several times the solve)."""
    return (backend == "c" and type(bearings) is np.ndarray and type(points) is np.ndarray
            and bearings.shape == (3, 3) and points.shape == (3, 3)
            and bearings.dtype == np.float64 and points.dtype == np.float64
            and bearings.flags.c_contiguous and points.flags.c_contiguous)


def _solve_single_general(variant, bearings, points):
    from . import _core

    R, t, n = _core.p3p_batch(variant, bearings.reshape(1, 9), points.reshape(1, 9))
    return R[0], t[0], n.reshape(())


def kneip(bearings, points, backend="c"):
    """General Kneip P3P.  ``bearings (...,3,3)`` unit, ``points (...,3,3)`` world points.

    Returns ``R (...,4,3,3)``, ``t (...,4,3)``, ``n (...)``; ``X_cam = R @ X + t``.
    """
    if _single_general(bearings, points, backend):
        return _solve_single_general("kneip", bearings, points)
    f = _as_triplets(bearings, "bearings")
    P = _as_triplets(points, "points")
    return _run("kneip", f, P, (3, 3), backend)


def kneip_normalized(bearings, points, backend="c"):
    """Distance-normalised Kneip P3P (thesis ch. IV.B); arguments as :func:`kneip`."""
    if _single_general(bearings, points, backend):
        return _solve_single_general("kneip_normalized", bearings, points)
    f = _as_triplets(bearings, "bearings")
    P = _as_triplets(points, "points")
    return _run("kneip_normalized", f, P, (3, 3), backend)


def _edges(name, *values):
    arrs = [_as_real(v, name) for v in values]
    shape = _batch_shape(*(a.shape for a in arrs))
    return np.stack([np.broadcast_to(a, shape) for a in arrs], axis=-1)


def _single_problem(bearings, backend, *edges):
    """True for one float64 C-contiguous (3, 3) problem with scalar edges on the C backend.

    That case skips the broadcasting machinery, which costs ~20x the solve itself.
    """
    return (backend == "c" and type(bearings) is np.ndarray and bearings.shape == (3, 3)
            and bearings.dtype == np.float64 and bearings.flags.c_contiguous
            and all(type(e) is float for e in edges))


def _solve_single(variant, bearings, edges):
    from . import _core

    R, t, n = _core.p3p_batch(variant, bearings.reshape(1, 9), np.array([edges]))
    return R[0], t[0], n.reshape(())


def kneip_orthogonal(bearings, a, b, backend="c"):
    """Kneip P3P tailored to ``P1=(0,0,0), P2=(a,0,0), P3=(a,b,0)`` (thesis ch. IV.C).

    ``a``, ``b`` (metres, > 0) scalars or arrays broadcasting with the batch.
    The pose maps that canonical frame into the camera.
    """
    if _single_problem(bearings, backend, a, b):
        return _solve_single("kneip_orthogonal", bearings, (a, b))
    f = _as_triplets(bearings, "bearings")
    ab = _edges("a, b", a, b)
    return _run("kneip_orthogonal", f, ab, (2,), backend)


def kneip_square(bearings, a, backend="c"):
    """Kneip P3P tailored to the square ``P1=(0,0,0), P2=(a,0,0), P3=(a,a,0)`` (ch. IV.D)."""
    if _single_problem(bearings, backend, a):
        return _solve_single("kneip_square", bearings, (a,))
    f = _as_triplets(bearings, "bearings")
    aa = _edges("a", a)
    return _run("kneip_square", f, aa, (1,), backend)


# ----------------------------------------------------------------------------
# NumPy reference: the same algorithm as p3p.c, vectorised over the batch
# ----------------------------------------------------------------------------


def _dot(u, v):
    return np.einsum("...i,...i->...", u, v)


def _valid_bearings(f):
    """Finite, unit to UNIT_TOL, |det| > DET_TOL: ``(ok, f)``, ``f`` renormalised where needed.

    A problem whose three bearings are unit to UNIT_EXACT uses them as given;
    otherwise all three are scaled by ``1 / sqrt(1 + n) = 1 - n (1/2 - 3/8 n)``
    (``n = |f|^2 - 1``, error ``O(n^3) <= 1e-18``), as the C core does.
    """
    n = _dot(f, f) - 1.0
    ok = np.all(np.isfinite(f), axis=(-2, -1))
    ok &= np.all(np.abs(n) <= UNIT_TOL, axis=-1)
    exact = np.all(np.abs(n) <= UNIT_EXACT, axis=-1)
    f = np.where((ok & ~exact)[:, None, None], f * (1.0 - n * (0.5 - 0.375 * n))[..., None], f)
    fz = np.where(ok[:, None, None], f, 0.0)
    det = _dot(np.cross(fz[:, 0], fz[:, 1]), fz[:, 2])  # w . f3, as the C core
    return ok & (np.abs(det) > DET_TOL), f


def _accept_pose(ex, ey, t, canonical=False):
    """Final check: ``|ex.ex - 1| + |ey.ey - 1| + |ex.ey| <= ORTHO_TOL`` and ``t`` finite (NaN fails).

    ``t * 0`` is NaN for inf and NaN; the canonical solvers test ``(t0 + t1 + t2) * 0``
    (one multiplication; their ``|t|`` stays below 1e77, see p3p.c), as the C core.
    """
    s = np.abs(_dot(ex, ex) - 1.0) + np.abs(_dot(ey, ey) - 1.0) + np.abs(_dot(ex, ey))
    tf = np.sum(t, axis=-1) * 0.0 if canonical else np.sum(t * 0.0, axis=-1)
    return s + tf <= ORTHO_TOL


def _tau_frame(f):
    """The camera -> tau frame of eq. (3): ``f3`` there is ``(x, y, z)``; ``b = cot(beta)``."""
    f1, f2, f3 = f[:, 0], f[:, 1], f[:, 2]
    c12 = _dot(f1, f2)
    w = np.cross(f1, f2)
    ww = _dot(w, w)
    inv_s = np.sqrt(ww) * (1.0 / ww)  # 1 / sin(beta) = |w| / |w|^2 (as the C core: sqrt and division side by side)
    # tz = w / |w|, ty = tz x f1: the scaling by 1 / |w| comes last, as in the C core
    return {
        "x": _dot(f1, f3), "y": _dot(np.cross(w, f1), f3) * inv_s, "z": _dot(w, f3) * inv_s,
        "b": c12 * inv_s, "inv_s": inv_s,
        "g12": _dot(f1 - f2, f1 - f2), "g23": _dot(f2 - f3, f2 - f3), "g13": _dot(f1 - f3, f1 - f3),
    }


def _cardano_root(x, Pt):
    """Cardano's ``y - Pt / y`` with ``y = cbrt(x)``, ``x >= 0``, as the C core computes it.

    Exponent / 3 bit estimate ``y0`` of the cube root, two Halley steps and the
    division by ``y`` over one division: with ``t = y0^3 / x``, ``a = t + 2``,
    ``b = 2 t + 1`` the first step is ``y1 = y0 a / b``, the second
    ``y = y1 N / M`` (``N = rho + 2``, ``M = 2 rho + 1``, ``rho = y1^3 / x``), and
    ``y - Pt / y = (y0^2 a^2 N'^2 - Pt b^2 M'^2) / (y0 a b N' M')`` with
    ``N' = t a^3 + 2 b^3``, ``M' = 2 t a^3 + b^3``.  0 for ``x = 0``.
    """
    x = np.asarray(x, dtype=np.float64)
    pos = x > 0.0
    xs = np.where(pos, x, 1.0)
    y0 = (xs.view(np.uint64) // np.uint64(3) + np.uint64(0x2A9F7893782DA1CE)).view(np.float64)
    t = y0 * y0 * y0 * (1.0 / xs)
    a = t + 2.0
    b = 2.0 * t + 1.0
    ta3 = t * (a * a * a)
    b3 = b * b * b
    Np = ta3 + 2.0 * b3
    Mp = 2.0 * ta3 + b3
    v = (y0 * y0 * (a * a) * (Np * Np) - Pt * (b * b) * (Mp * Mp)) / (y0 * a * b * Np * Mp)
    return np.where(pos, v, np.where(x == 0.0, 0.0, x))


def _quartic_roots(a4, a3, a2, a1, a0):
    """Real parts of the 4 roots of the quartic (Ferrari via the resolvent cubic), polished.

    Returns ``roots (N,4)`` and ``real (N,4)`` (False for a complex pair).  The
    depressed quartic ``y^4 + p y^2 + q y + r`` (``x = y - A/4``) is
    ``(y^2 + p/2 + m)^2 - (s y - q/(2s))^2`` with ``s^2 = 2m``, ``m`` the largest
    root of the resolvent ``m^3 + p m^2 + (p^2/4 - r) m - q^2/8``; that cubic is
    depressed (``m = z - p/3``: ``z^3 + P z + Q``) straight from ``p, q, r`` and
    solved by Cardano (trigonometric form for three real roots), then
    CUBIC_NEWTON Newton steps.
    """
    inv = 1.0 / a4
    A, B, C, D = a3 * inv, a2 * inv, a1 * inv, a0 * inv
    A2 = A * A
    p = B - 0.375 * A2
    q = (0.125 * A2 - 0.5 * B) * A + C
    r = ((-0.01171875 * A2 + 0.0625 * B) * A - 0.25 * C) * A + D
    third = 1.0 / 3.0
    p2, q2 = p * p, q * q
    Pt = -(p2 * (1.0 / 36.0) + r * third)  # P / 3
    Q = p * (r * third - p2 * (1.0 / 108.0)) - 0.125 * q2
    disc = 0.25 * Q * Q + Pt * Pt * Pt
    c1, c0 = 0.25 * p2 - r, -0.125 * q2  # the resolvent's coefficients
    # one real root (disc > 0): stable Cardano, A - P / (3A) with A = -sgn(Q) cbrt(...)
    z1 = -np.copysign(_cardano_root(0.5 * np.abs(Q) + np.sqrt(np.maximum(disc, 0.0)), Pt), Q)
    # three real roots (disc <= 0): trigonometric form, largest one
    rr = np.sqrt(np.maximum(-Pt, 0.0))
    cosarg = np.where(rr > 0.0, -0.5 * Q / np.where(rr > 0.0, rr * rr * rr, 1.0), 1.0)
    z3 = 2.0 * rr * np.cos(np.arccos(np.clip(cosarg, -1.0, 1.0)) * third)
    m = np.where(disc > 0.0, z1, z3) - p * third
    for _ in range(CUBIC_NEWTON):
        fm = ((m + p) * m + c1) * m + c0
        dm = (3.0 * m + 2.0 * p) * m + c1
        m = m - np.where(dm != 0.0, fm / np.where(dm != 0.0, dm, 1.0), 0.0)
    m = np.maximum(m, 0.0)
    s = np.sqrt(2.0 * m)
    use_div = s > 0.0
    # q / (2 s) written q s / (4 m): the C core's division runs beside the square root
    h = np.where(use_div, q * s * (0.25 / np.where(use_div, m, 1.0)),
                 np.sqrt(np.maximum((m + 0.5 * p) ** 2 - r, 0.0)))
    # y^2 -+ s y + p/2 + m +- h: discriminants s^2/4 - p/2 - m -+ h = -(m + p)/2 -+ h (s^2 = 2m),
    # roots +-s/2 -+ sqrt(disc), shifted by -A/4
    hm = -0.5 * (m + p)
    d1, d2 = hm - h, hm + h
    b1, b2 = 0.5 * s - 0.25 * A, -0.5 * s - 0.25 * A
    sq1, sq2 = np.sqrt(np.maximum(d1, 0.0)), np.sqrt(np.maximum(d2, 0.0))
    roots = np.stack([b1 - sq1, b1 + sq1, b2 - sq2, b2 + sq2], axis=1)
    real12, real34 = d1 >= 0.0, d2 >= 0.0
    real = np.stack([real12, real12, real34, real34], axis=1)
    # guarded Newton on the monic quartic
    Ac, Bc, Cc, Dc = (c[:, None] for c in (A, B, C, D))
    for _ in range(QUARTIC_NEWTON):
        x = roots
        fx = (((x + Ac) * x + Bc) * x + Cc) * x + Dc
        dfx = ((4.0 * x + 3.0 * Ac) * x + 2.0 * Bc) * x + Cc
        xn = x - np.where(dfx != 0.0, fx / np.where(dfx != 0.0, dfx, 1.0), 0.0)
        fn = (((xn + Ac) * xn + Bc) * xn + Cc) * xn + Dc
        roots = np.where(np.abs(fn) < np.abs(fx), xn, x)
    return roots, real


def _coeffs_general(fr, p1, p2, d12):
    """Table 4 row 1 (row 2 when d12 = 1), homogenised (times z^2) and factored.

    Algebraically identical to the table's expanded sums; grouped into sums of
    squares so that the small coefficients do not come out of cancellation
    (with ``e = p1 - d12``, ``w = x p1 - y b d12``)::

        a4 = -p2^4 (x^2 + y^2 + z^2)
        a3 = 2 p2^3 d12 (b (y^2 + z^2) - x y)
        a2 = p2^4 (x^2 + y^2) - p2^2 (w^2 + y^2 e^2 + z^2 (2 p1 e + d12^2 b^2))
        a1 = 2 p2 d12 (b z^2 p1 e + p2^2 y (x - y b))
        a0 = p2^2 (w^2 + y^2 e^2) - z^2 p1^2 e^2
    """
    x, y, z, b = fr["x"], fr["y"], fr["z"], fr["b"]
    x2, y2, z2 = x * x, y * y, z * z
    p2_2 = p2 * p2
    e = p1 - d12
    w = x * p1 - y * b * d12
    sq = w * w + y2 * e * e
    a4 = -p2_2 * p2_2 * (x2 + y2 + z2)
    a3 = 2.0 * p2_2 * p2 * d12 * (b * (y2 + z2) - x * y)
    a2 = p2_2 * (p2_2 * (x2 + y2) - sq - z2 * (2.0 * p1 * e + d12 * d12 * b * b))
    a1 = 2.0 * p2 * d12 * (b * z2 * p1 * e + p2_2 * y * (x - y * b))
    a0 = p2_2 * sq - z2 * p1 * p1 * e * e
    return a4, a3, a2, a1, a0


def _coeffs_orthogonal(fr, u):
    """Table 4 row 3 (p1 = d12 = 1, p2 = u), homogenised, factored, divided by u^2::

        a4 = -u^2, a3 = 2u (b (y^2 + z^2) - x y), a2 = u^2 (x^2 + y^2) - (x - y b)^2 - b^2 z^2,
        a1 = 2u y (x - y b), a0 = (x - y b)^2
    """
    x, y, z, b = fr["x"], fr["y"], fr["z"], fr["b"]
    w = x - y * b
    w2 = w * w
    a4 = -u * u + 0.0 * x
    a3 = 2.0 * u * (b * (y * y + z * z) - x * y)
    a2 = u * u * (x * x + y * y) - w2 - b * b * z * z
    a1 = 2.0 * u * y * w
    a0 = w2
    return a4, a3, a2, a1, a0


def _depths(fr, roots, real, p1, p2, d12, canonical=False):
    """Depths ``lambda (N,4,3)`` of the candidates from cos(theta), and which are usable.

    ``canonical`` (the tailored solvers, d12 = p1 = 1, p2 = u): the third depth scaled by h^2,
    as the C core's op_depths (it would overflow at the general solver's sizes)."""
    x, y, b, inv_s = (fr[k][:, None] for k in ("x", "y", "b", "inv_s"))
    p1, p2, d12 = p1[:, None], p2[:, None], d12[:, None]
    ok = real & (np.abs(roots) <= 1.0 + COS_TOL)
    ct = np.clip(roots, -1.0, 1.0)
    num = x * p1 + (ct * p2 - d12 * b) * y  # cot(alpha) = num / den
    den = x * ct * p2 + (d12 - p1) * y
    h2 = num * num + den * den
    ok &= h2 > 0.0
    h2 = np.where(ok, h2, 1.0)
    # sin(alpha) = sa / h, cos(alpha) = ca / h, h = |(num, den)|; q0 = k / h^2 = |C P1| / h (sine rule);
    # P3 - C in the target frame is (p1 - q0 ca, p2 - q0 sa ct, +-q0 sa sin(theta)): scaled by h^2 it
    # needs no division, so in C both square roots run beside the division
    ih2 = 1.0 / h2
    h = np.sqrt(h2)
    sa = np.abs(den)
    ca = np.where(den < 0.0, -num, num)
    k = d12 * (sa * b + ca)
    l2 = d12 * sa * inv_s * ih2 * h  # |C P2|
    if canonical:
        e1 = p1 * h2 - k * ca
        ls = k * sa
        e2 = p2 * h2 - ls * ct
        l1 = k * ih2 * h
        l3 = np.sqrt(e1 * e1 + e2 * e2 + ls * ls * (1.0 - ct * ct)) * ih2
    else:
        q0 = k * ih2
        e1 = p1 - q0 * ca
        ls = q0 * sa
        e2 = p2 - ls * ct
        l1 = q0 * h
        l3 = np.sqrt(e1 * e1 + e2 * e2 + ls * ls * (1.0 - ct * ct))
    return np.stack([l1, l2, l3], axis=-1), ok


def _polish_depths(lam, ok, fr, d2, gn_tol=None):
    """Gauss-Newton on ``|l_i f_i - l_j f_j|^2 = d_ij^2``; drop non-roots and non-positive depths.

    One step, only for the candidates whose distance equations miss by more
    than ``gn_tol`` (relative; default GN_TOL; 0 polishes every candidate).

    ``d2 (N,3)`` squared distances (12, 23, 13).  The residual is evaluated as
    ``(l_i - l_j)^2 + l_i l_j |f_i - f_j|^2 - d_ij^2``: no cancellation between
    ``l^2`` terms of the size of the squared range (which would cost
    ``range^2 * eps``) and insensitive to the last-bit norm of the bearings.
    """
    g12, g23, g13 = (fr[k][:, None] for k in ("g12", "g23", "g13"))
    c12, c23, c13 = 1.0 - 0.5 * g12, 1.0 - 0.5 * g23, 1.0 - 0.5 * g13
    D12, D23, D13 = d2[:, 0:1], d2[:, 1:2], d2[:, 2:3]
    if gn_tol is None:
        gn_tol = GN_TOL

    def half_residuals(lam):
        l1, l2, l3 = lam[..., 0], lam[..., 1], lam[..., 2]
        return (0.5 * ((l1 - l2) ** 2 + l1 * l2 * g12 - D12),
                0.5 * ((l2 - l3) ** 2 + l2 * l3 * g23 - D23),
                0.5 * ((l1 - l3) ** 2 + l1 * l3 * g13 - D13))

    h12, h23, h13 = half_residuals(lam)
    half_gn = 0.5 * gn_tol
    converged = (np.abs(h12) <= half_gn * D12) & (np.abs(h23) <= half_gn * D23) & (np.abs(h13) <= half_gn * D13)
    # the others: one step, half Jacobian J = [[ja, jb, 0], [0, jc, jd], [je, 0, jf]]
    # solved by its adjugate (as the C core: no 3x3 inverse formed)
    l1, l2, l3 = lam[..., 0], lam[..., 1], lam[..., 2]
    ja, jb = l1 - c12 * l2, l2 - c12 * l1
    jc, jd = l2 - c23 * l3, l3 - c23 * l2
    je, jf = l1 - c13 * l3, l3 - c13 * l1
    det = ja * jc * jf + jb * jd * je
    inv = np.where(det != 0.0, 1.0 / np.where(det != 0.0, det, 1.0), 0.0)
    X = jf * h23 - jd * h13
    stepped = lam - np.stack([(jc * jf * h12 - jb * X) * inv,
                              (jd * je * h12 + ja * X) * inv,
                              (jc * (ja * h13 - je * h12) + jb * je * h23) * inv], axis=-1)
    lam = np.where(converged[..., None], lam, stepped)
    # accept: the three distance equations hold to ACCEPT_TOL (relative), depths > 0
    h12, h23, h13 = half_residuals(lam)
    half_tol = 0.5 * ACCEPT_TOL
    ok = ok & (np.abs(h12) <= half_tol * D12) & (np.abs(h23) <= half_tol * D23) & (np.abs(h13) <= half_tol * D13)
    ok &= np.all(lam > 0, axis=-1)
    return lam, ok


def _pack(R, t, ok):
    """Compact the usable candidates to the front, NaN the rest."""
    order = np.argsort(~ok, axis=1, kind="stable")
    okc = np.take_along_axis(ok, order, axis=1)
    R = np.take_along_axis(R, order[:, :, None, None], axis=1)
    t = np.take_along_axis(t, order[:, :, None], axis=1)
    R = np.where(okc[:, :, None, None], R, np.nan)
    t = np.where(okc[:, :, None], t, np.nan)
    return R, t, okc.sum(axis=1).astype(np.intp)


def _camera_frame(f, lam):
    """Camera-frame points ``X (N,4,3,3)`` = lambda_i f_i."""
    return lam[..., :, None] * f[:, None, :, :]


def _general_numpy(f, g, normalized):
    N = f.shape[0]
    P = g.reshape(N, 3, 3)
    P1, P2, P3 = P[:, 0], P[:, 1], P[:, 2]
    okf, f = _valid_bearings(f)
    ok = okf & np.all(np.isfinite(P), axis=(1, 2))
    v12, v13, v23 = P2 - P1, P3 - P1, P3 - P2
    D12, d13sq, D23 = _dot(v12, v12), _dot(v13, v13), _dot(v23, v23)
    Dmax = np.maximum(np.maximum(D12, d13sq), D23)
    # longest side within [SIZE_MIN, SIZE_MAX], P1 != P2
    ok &= (Dmax >= SIZE_MIN * SIZE_MIN) & (Dmax <= SIZE_MAX * SIZE_MAX) & (D12 > 0)
    d12 = np.sqrt(D12)
    d12s = np.where(ok, d12, 1.0)
    nx = v12 / d12s[:, None]
    w = np.cross(nx, v13)
    p2 = np.sqrt(_dot(w, w))  # = ny . (P3 - P1)
    ok &= d12 * p2 > THIN_TOL * Dmax  # thinness: 2 area / longest side^2
    p2s = np.where(ok, p2, 1.0)
    nz = w / p2s[:, None]
    nz = nz - _dot(nz, nx)[:, None] * nx  # nz . nx is rounding times |P3 - P1| / p2: project it out
    ny = np.cross(nz, nx)
    p1 = _dot(nx, v13)
    Nmat = np.stack([nx, ny, nz], axis=1)  # world -> target frame (rows)
    fs = np.where(ok[:, None, None], f, np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]))
    fr = _tau_frame(fs)
    d2 = np.stack([D12, D23, d13sq], axis=1)
    if normalized:  # ch. IV.B: solve in units of d12 (Table 4 row 2)
        inv_d = 1.0 / d12s
        p1n, p2n, one = p1 * inv_d, p2s * inv_d, np.ones(N)
        coeffs = _coeffs_general(fr, p1n, p2n, one)
        roots, real = _quartic_roots(*coeffs)
        lam, okc = _depths(fr, roots, real, p1n, p2n, one)
        lam, okc = _polish_depths(lam, okc & ok[:, None], fr, d2 * (inv_d * inv_d)[:, None])
        X = _camera_frame(fs, lam)  # units of d12
        ex = X[:, :, 1] - X[:, :, 0]
        ey = (X[:, :, 2] - X[:, :, 0] - p1n[:, None, None] * ex) / p2n[:, None, None]
        X1 = X[:, :, 0] * d12s[:, None, None]  # the three multiplications
    else:
        coeffs = _coeffs_general(fr, p1, p2s, d12s)
        roots, real = _quartic_roots(*coeffs)
        lam, okc = _depths(fr, roots, real, p1, p2s, d12s)
        lam, okc = _polish_depths(lam, okc & ok[:, None], fr, d2)
        X = _camera_frame(fs, lam)
        ex = (X[:, :, 1] - X[:, :, 0]) / d12s[:, None, None]
        ey = (X[:, :, 2] - X[:, :, 0] - p1[:, None, None] * ex) / p2s[:, None, None]
        X1 = X[:, :, 0]
    ez = np.cross(ex, ey)
    Rc = np.stack([ex, ey, ez], axis=-1)  # target frame -> camera (columns)
    R = Rc @ Nmat[:, None]
    t = X1 - np.einsum("nsij,nj->nsi", R, P1)
    return _pack(R, t, okc & _accept_pose(ex, ey, t))


def _orthogonal_numpy(f, a, b):
    N = f.shape[0]
    okf, f = _valid_bearings(f)
    # a, b within [SIZE_MIN, SIZE_MAX] (NaN, inf, <= 0 fail), thinness u / (1 + u^2) > THIN_TOL
    ok = okf & (a >= SIZE_MIN) & (a <= SIZE_MAX) & (b >= SIZE_MIN) & (b <= SIZE_MAX)
    u = np.where(ok, b, 1.0) / np.where(ok, a, 1.0)
    ok &= u > THIN_TOL * (1.0 + u * u)
    a = np.where(ok, a, 1.0)
    u = np.where(ok, u, 1.0)
    fs = np.where(ok[:, None, None], f, np.eye(3))
    fr = _tau_frame(fs)
    coeffs = _coeffs_orthogonal(fr, u)
    roots, real = _quartic_roots(*coeffs)
    one = np.ones(N)
    lam, okc = _depths(fr, roots, real, one, u, one, canonical=True)
    d2 = np.stack([one, u * u, 1.0 + u * u], axis=1)
    lam, okc = _polish_depths(lam, okc & ok[:, None], fr, d2)
    X = _camera_frame(fs, lam)  # units of a
    ex = X[:, :, 1] - X[:, :, 0]
    ey = (X[:, :, 2] - X[:, :, 1]) / u[:, None, None]
    ez = np.cross(ex, ey)
    R = np.stack([ex, ey, ez], axis=-1)
    t = X[:, :, 0] * a[:, None, None]
    return _pack(R, t, okc & _accept_pose(ex, ey, t, canonical=True))


_NUMPY = {
    "kneip": lambda f, g: _general_numpy(f, g, normalized=False),
    "kneip_normalized": lambda f, g: _general_numpy(f, g, normalized=True),
    "kneip_orthogonal": lambda f, g: _orthogonal_numpy(f, g[:, 0], g[:, 1]),
    "kneip_square": lambda f, g: _orthogonal_numpy(f, g[:, 0], g[:, 0]),
}


def _np_errstate(func):
    def wrapped(f, g):
        with np.errstate(all="ignore"):
            return func(f, g)

    return wrapped


_NUMPY = {k: _np_errstate(v) for k, v in _NUMPY.items()}
