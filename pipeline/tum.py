"""TUM trajectory files and the quaternion conversions they need.

One pose a line: ``timestamp tx ty tz qx qy qz qw`` (scalar-last), the pose
being T_cam_target (``X_cam = R @ X_body + t``) in truth and estimate alike,
so ``evo_ape tum groundtruth.tum poses.tum`` compares them directly.
Lines starting with ``#`` are comments.
"""
from __future__ import annotations

import os

import numpy as np

from .errors import UserError


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` as (qx, qy, qz, qw), qw >= 0."""
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    for n, M in enumerate(m):
        tr = M[0, 0] + M[1, 1] + M[2, 2]
        # pick the largest of (w, x, y, z) to divide by: stable for every rotation
        cands = [tr, M[0, 0], M[1, 1], M[2, 2]]
        k = int(np.argmax(cands))
        if k == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr, 0.0))
            q[n] = [(M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s, 0.25 * s]
        elif k == 1:
            s = 2.0 * np.sqrt(max(1.0 + M[0, 0] - M[1, 1] - M[2, 2], 0.0))
            q[n] = [0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s, (M[2, 1] - M[1, 2]) / s]
        elif k == 2:
            s = 2.0 * np.sqrt(max(1.0 + M[1, 1] - M[0, 0] - M[2, 2], 0.0))
            q[n] = [(M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s, (M[0, 2] - M[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + M[2, 2] - M[0, 0] - M[1, 1], 0.0))
            q[n] = [(M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s, (M[1, 0] - M[0, 1]) / s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` as (qx, qy, qz, qw) -> rotation matrices ``(..., 3, 3)`` (normalised first)."""
    q = np.asarray(q, dtype=float)
    # scale by the largest component first: the norm of (1e200, ...) would overflow to inf
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.max(np.abs(q), axis=-1, keepdims=True)
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


def format_tum_line(timestamp: float, R: np.ndarray, t: np.ndarray) -> str:
    q = quat_from_matrix(R)
    vals = [timestamp, *np.asarray(t, dtype=float), *q]
    return " ".join(f"{v:.9f}" if n == 0 else f"{v:.12g}" for n, v in enumerate(vals))


def write_tum(path: str | os.PathLike, timestamps, R, t) -> None:
    """Write a whole trajectory; the file appears complete or not at all."""
    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        for ts, Ri, ti in zip(timestamps, R, t):
            fh.write(format_tum_line(float(ts), Ri, ti) + "\n")
    os.replace(tmp, path)


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM file -> ``(timestamps (n,), R (n,3,3), t (n,3))``.

    Raises :class:`UserError` naming the first bad line.
    """
    path = os.fspath(path)
    rows = []
    try:
        with open(path, encoding="utf-8-sig") as fh:  # -sig: tolerate a byte-order mark
            for lineno, line in enumerate(fh, 1):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                parts = s.replace(",", " ").split()
                if len(parts) != 8:
                    raise UserError(f"{path}:{lineno}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', "
                                    f"got {len(parts)}")
                try:
                    vals = [float(p) for p in parts]
                except ValueError:
                    raise UserError(f"{path}:{lineno}: not a number in {s[:80]!r}") from None
                if not np.all(np.isfinite(vals)) or max(abs(v) for v in vals[4:]) < 1e-9:
                    raise UserError(f"{path}:{lineno}: values must be finite and the quaternion non-zero")
                rows.append(vals)
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file") from None
    a = np.array(rows, dtype=float).reshape(-1, 8)
    return a[:, 0], matrix_from_quat(a[:, 4:8]), a[:, 1:4]
