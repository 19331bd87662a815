"""TUM files and quaternions."""
import cv2
import numpy as np
import pytest

from pipeline.errors import UserError
from pipeline.tum import matrix_from_quat, quat_from_matrix, read_tum, write_tum


def test_quaternions_invert_and_match_opencv_rodrigues():
    rng = np.random.default_rng(3)
    for _ in range(300):
        rv = rng.normal(size=3)
        rv *= rng.uniform(0, np.pi) / np.linalg.norm(rv)
        R = cv2.Rodrigues(rv)[0]
        q = quat_from_matrix(R)
        # independent: axis-angle -> quaternion
        ang = np.linalg.norm(rv)
        ref = np.r_[np.sin(ang / 2) * rv / ang, np.cos(ang / 2)]
        np.testing.assert_allclose(q, ref * np.sign(ref[3]), atol=1e-12)
        np.testing.assert_allclose(matrix_from_quat(q), R, atol=1e-12)


def test_half_turns_are_stable():
    for R in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        np.testing.assert_allclose(matrix_from_quat(quat_from_matrix(R)), R, atol=1e-15)


def test_file_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    R = np.stack([cv2.Rodrigues(rng.normal(size=3))[0] for _ in range(5)])
    t = rng.normal(size=(5, 3))
    ts = np.arange(5) / 30.0
    write_tum(tmp_path / "a.tum", ts, R, t)
    ts2, R2, t2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(ts2, ts, atol=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-11)
    np.testing.assert_allclose(t2, t, atol=1e-11)


@pytest.mark.parametrize("text, msg", [
    ("0 1 2 3 0 0 0\n", "expected 8 numbers"),
    ("0 1 2 3 0 0 0 x\n", "not a number"),
    ("0 1 2 3 0 0 0 0\n", "non-zero"),
    ("0 1 2 nan 0 0 0 1\n", "finite"),
])
def test_bad_tum_lines_name_the_line(tmp_path, text, msg):
    p = tmp_path / "b.tum"
    p.write_text("# header\n" + text)
    with pytest.raises(UserError, match=f"b.tum:2: .*{msg}"):
        read_tum(p)
