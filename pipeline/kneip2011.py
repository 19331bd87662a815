"""The thesis's two P3P solvers as written, in plain interpreted Python (scalar floats, ``math`` and
``cmath``): a transcription of ``pipeline/core/thesis/kneip2011.c``, step for step.

What it is for: the thesis timed these solvers in MATLAB, an interpreter, and found the tailored one
42 % faster; in C the same two solvers differ by 9 % (``orthopose bench``).  Timing this transcription
in CPython asks whether an interpreter's cost per operation explains the gap (``orthopose bench``
times it beside the C).  Not used by the pipeline; ``tests/test_kneip2011.py`` checks it against the
C code.

Both functions take one problem (``f``: three unit bearings, ``P``: three points, as nested
sequences) and return a list of ``(R, t)`` candidates, ``R`` a 3x3 nested list, with
``X_cam = R X + t``.
"""
from __future__ import annotations

import cmath
import math


def _cross(u, v):
    return [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]


def _norm(u):
    return math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


def _tau(f1, f2, f3):
    """Eq. (3): T (rows tx, ty, tz) and f3 in that frame."""
    tz = _cross(f1, f2)
    nz = _norm(tz)
    tz = [tz[0] / nz, tz[1] / nz, tz[2] / nz]
    T = [list(f1), _cross(tz, f1), tz]
    return T, [T[k][0] * f3[0] + T[k][1] * f3[1] + T[k][2] * f3[2] for k in range(3)]


def _quartic(A, B, C, D, E):
    """Ferrari in complex arithmetic: the real parts of the four roots."""
    alpha = -3.0 * B * B / (8.0 * A * A) + C / A
    beta = B ** 3 / (8.0 * A ** 3) - B * C / (2.0 * A * A) + D / A
    gamma = -3.0 * B ** 4 / (256.0 * A ** 4) + C * B * B / (16.0 * A ** 3) - B * D / (4.0 * A * A) + E / A
    P = complex(-alpha * alpha / 12.0 - gamma)
    Q = complex(-alpha ** 3 / 108.0 + alpha * gamma / 3.0 - beta * beta / 8.0)
    R = -Q / 2.0 + cmath.sqrt(Q * Q / 4.0 + P ** 3 / 27.0)
    U = _cbrt(R)
    y = -5.0 * alpha / 6.0 - _cbrt(Q) if U.real == 0.0 else -5.0 * alpha / 6.0 - P / (3.0 * U) + U
    w = cmath.sqrt(alpha + 2.0 * y)
    s1 = cmath.sqrt(-(3.0 * alpha + 2.0 * y + 2.0 * beta / w))
    s2 = cmath.sqrt(-(3.0 * alpha + 2.0 * y - 2.0 * beta / w))
    shift = -B / (4.0 * A)
    return [shift + 0.5 * (w + s1).real, shift + 0.5 * (w - s1).real,
            shift + 0.5 * (-w + s2).real, shift + 0.5 * (-w - s2).real]


def _cbrt(z: complex) -> complex:
    """Principal cube root, as pow(z, 1/3)."""
    return cmath.rect(abs(z) ** (1.0 / 3.0), cmath.phase(z) / 3.0)


def _eta_pose(ct, cot_alpha, st, b, d12):
    """Step 6's shared part: the eta -> tau rotation Q (rows) and the camera centre C_eta."""
    sa = math.sqrt(1.0 / (cot_alpha * cot_alpha + 1.0))
    ca = math.sqrt(1.0 - sa * sa)
    if cot_alpha < 0.0:
        ca = -ca
    k = d12 * (sa * b + ca)
    Q = [[-ca, -sa * ct, -sa * st], [sa, -ca * ct, -ca * st], [0.0, -st, ct]]
    return Q, [k * ca, k * sa * ct, k * sa * st]


def _world_pose(T, M, C):
    """R = T^T M, t = -R C; None if either has a NaN."""
    R = [[T[0][i] * M[0][j] + T[1][i] * M[1][j] + T[2][i] * M[2][j] for j in range(3)] for i in range(3)]
    t = [-(R[i][0] * C[0] + R[i][1] * C[1] + R[i][2] * C[2]) for i in range(3)]
    if any(math.isnan(x) for row in R for x in row) or any(math.isnan(x) for x in t):
        return None
    return R, t


def _cot_beta(f1, f2):
    cos_beta = f1[0] * f2[0] + f1[1] * f2[1] + f1[2] * f2[2]
    b = 1.0 / (1.0 - cos_beta * cos_beta) - 1.0
    return -math.sqrt(b) if cos_beta < 0.0 else math.sqrt(b)


def _safe_sqrt(x):
    return math.sqrt(x) if x >= 0.0 else math.nan


def _no_candidates_on_zero_division(solver):
    """C gives inf there and the candidates come out NaN and are dropped; Python raises."""
    def run(*args):
        try:
            return solver(*args)
        except ZeroDivisionError:
            return []
    run.__name__, run.__doc__ = solver.__name__, solver.__doc__
    return run


@_no_candidates_on_zero_division
def kneip_2011(f, P):
    """Kneip 2011 unmodified (ch. III.A.3, Table 4 row 1), with its P1/P2 reordering."""
    f1, f2, f3 = f
    P1, P2, P3 = P
    if _norm(_cross([P2[k] - P1[k] for k in range(3)], [P3[k] - P1[k] for k in range(3)])) == 0.0:
        return []
    T, f3t = _tau(f1, f2, f3)
    if f3t[2] > 0.0:
        f1, f2, P1, P2 = f2, f1, P2, P1
        T, f3t = _tau(f1, f2, f3)
    v12 = [P2[k] - P1[k] for k in range(3)]
    v13 = [P3[k] - P1[k] for k in range(3)]
    d12 = _norm(v12)
    nx = [v12[0] / d12, v12[1] / d12, v12[2] / d12]
    nz = _cross(nx, v13)
    nn = _norm(nz)
    nz = [nz[0] / nn, nz[1] / nn, nz[2] / nn]
    N = [nx, _cross(nz, nx), nz]
    p1 = N[0][0] * v13[0] + N[0][1] * v13[1] + N[0][2] * v13[2]
    p2 = N[1][0] * v13[0] + N[1][1] * v13[1] + N[1][2] * v13[2]
    phi1, phi2 = f3t[0] / f3t[2], f3t[1] / f3t[2]
    b = _cot_beta(f1, f2)
    f1_2, f2_2, p1_2, p2_2, d12_2, b_2 = phi1 * phi1, phi2 * phi2, p1 * p1, p2 * p2, d12 * d12, b * b
    p1_3, p1_4, p2_3, p2_4 = p1_2 * p1, p1_2 * p1_2, p2_2 * p2, p2_2 * p2_2
    a4 = -f2_2 * p2_4 - f1_2 * p2_4 - p2_4
    a3 = 2.0 * p2_3 * d12 * b + 2.0 * f2_2 * p2_3 * d12 * b - 2.0 * phi1 * phi2 * p2_3 * d12
    a2 = (-f2_2 * p1_2 * p2_2 - f2_2 * p2_2 * d12_2 * b_2 - f2_2 * p2_2 * d12_2 + f2_2 * p2_4 + f1_2 * p2_4
          + 2.0 * p1 * p2_2 * d12 + 2.0 * phi1 * phi2 * p1 * p2_2 * d12 * b - f1_2 * p1_2 * p2_2
          + 2.0 * f2_2 * p1 * p2_2 * d12 - p2_2 * d12_2 * b_2 - 2.0 * p1_2 * p2_2)
    a1 = (2.0 * p1_2 * p2 * d12 * b + 2.0 * phi1 * phi2 * p2_3 * d12 - 2.0 * f2_2 * p2_3 * d12 * b
          - 2.0 * p1 * p2 * d12_2 * b)
    a0 = (-2.0 * phi1 * phi2 * p1 * p2_2 * d12 * b + f2_2 * p2_2 * d12_2 + 2.0 * p1_3 * d12 - p1_2 * d12_2
          + f2_2 * p1_2 * p2_2 - p1_4 - 2.0 * f2_2 * p1 * p2_2 * d12 + f1_2 * p1_2 * p2_2
          + f2_2 * p2_2 * d12_2 * b_2)
    out = []
    for ct in _quartic(a4, a3, a2, a1, a0):
        cot_alpha = (-phi1 * p1 / phi2 - ct * p2 + d12 * b) / (-phi1 * ct * p2 / phi2 + p1 - d12)
        Q, Ce = _eta_pose(ct, cot_alpha, _safe_sqrt(1.0 - ct * ct), b, d12)
        QN = [[Q[r][0] * N[0][c] + Q[r][1] * N[1][c] + Q[r][2] * N[2][c] for c in range(3)] for r in range(3)]
        C = [P1[r] + N[0][r] * Ce[0] + N[1][r] * Ce[1] + N[2][r] * Ce[2] for r in range(3)]
        pose = _world_pose(T, QN, C)
        if pose is not None:
            out.append(pose)
    return out


def orthogonal_geometry(a, b):
    """The tailored solver's terms computed once per target: a, u = b / a, 1 / u, u^2, u^3, u^4."""
    u = b / a
    return a, u, a / b, u * u, u * u * u, u * u * u * u


@_no_candidates_on_zero_division
def orthogonal_2011(f, P, geometry):
    """The thesis's tailored solver (ch. IV.A-C, Table 4 row 3) for ``geometry =
    orthogonal_geometry(a, b)``: P in units of a (|P2 - P1| = 1), t in the caller's units."""
    a, u, inv_u, u2, u3, u4 = geometry
    f1, f2, f3 = f
    P1, P2, P3 = P
    T, f3t = _tau(f1, f2, f3)
    sign_st = -1.0 if f3t[2] > 0.0 else 1.0
    nx = [P2[k] - P1[k] for k in range(3)]
    ny = [(P3[k] - P2[k]) * inv_u for k in range(3)]
    N = [nx, ny, _cross(nx, ny)]
    phi1, phi2 = f3t[0] / f3t[2], f3t[1] / f3t[2]
    cb = _cot_beta(f1, f2)
    f1_2, f2_2, b_2 = phi1 * phi1, phi2 * phi2, cb * cb
    a4 = -f2_2 * u4 - f1_2 * u4 - u4
    a3 = 2.0 * u3 * cb + 2.0 * f2_2 * u3 * cb - 2.0 * phi1 * phi2 * u3
    a2 = -f2_2 * u2 * b_2 + f1_2 * u4 + f2_2 * u4 + 2.0 * phi1 * phi2 * u2 * cb - f1_2 * u2 - u2 * b_2
    a1 = 2.0 * phi1 * phi2 * u3 - 2.0 * f2_2 * u3 * cb
    a0 = -2.0 * phi1 * phi2 * u2 * cb + f1_2 * u2 + f2_2 * u2 * b_2
    out = []
    for ct in _quartic(a4, a3, a2, a1, a0):
        cot_alpha = (-phi1 / phi2 - ct * u + cb) / (-phi1 * ct * u / phi2)
        Q, Ce = _eta_pose(ct, cot_alpha, sign_st * _safe_sqrt(1.0 - ct * ct), cb, 1.0)
        QN = [[Q[r][0] * N[0][c] + Q[r][1] * N[1][c] + Q[r][2] * N[2][c] for c in range(3)] for r in range(3)]
        C = [a * (P1[r] + N[0][r] * Ce[0] + N[1][r] * Ce[1] + N[2][r] * Ce[2]) for r in range(3)]
        pose = _world_pose(T, QN, C)
        if pose is not None:
            out.append(pose)
    return out
