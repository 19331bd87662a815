"""Camera model: projection against OpenCV, exact inverse, YAML formats."""
import cv2
import numpy as np
import pytest

from pipeline.camera import Camera, load_camera, preset_camera
from pipeline.errors import UserError


def _points(rng, n=400, spread=0.7):
    return np.c_[rng.uniform(-spread, spread, (n, 2)), np.ones(n)] * rng.uniform(0.5, 30, (n, 1))


@pytest.mark.parametrize("name", ["mv1280", "lowcost640", "pinhole640"])
def test_project_matches_opencv_and_bearings_invert_it(name):
    rng = np.random.default_rng(1)
    cam = preset_camera(name)
    X = _points(rng)
    uv = cam.project(X)
    ref = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(uv, ref, atol=1e-9)
    b = cam.bearings(uv)
    np.testing.assert_allclose(b, X / np.linalg.norm(X, axis=1, keepdims=True), atol=1e-12)


def test_rational_and_fisheye_models_match_opencv():
    rng = np.random.default_rng(2)
    K = np.array([[600.0, 0, 330], [0, 610, 250], [0, 0, 1]])
    X = _points(rng, spread=0.5)
    rat = Camera(K, [-0.3, 0.1, 0.001, -0.001, 0.01, 0.05, 0.01, 0.002], 640, 480, model="rational")
    ref = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, rat.dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(rat.project(X), ref, atol=1e-9)
    np.testing.assert_allclose(rat.bearings(rat.project(X)), X / np.linalg.norm(X, axis=1, keepdims=True),
                               atol=1e-11)
    fe = Camera(K, [0.05, -0.01, 0.002, -0.0005], 640, 480, model="fisheye")
    ref = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, fe.dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(fe.project(X), ref, atol=1e-9)
    np.testing.assert_allclose(fe.bearings(fe.project(X)), X / np.linalg.norm(X, axis=1, keepdims=True),
                               atol=1e-11)


def test_points_behind_the_camera_project_to_nan():
    cam = preset_camera("lowcost640")
    uv = cam.project(np.array([[0.1, 0.1, -1.0], [0, 0, 0], [0.1, 0, 1]]))
    assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()


def test_opencv_and_ros_files_round_trip_exactly(tmp_path):
    cam = preset_camera("lowcost640")
    cam.save(tmp_path / "c.yaml", extra={"avg_reprojection_error": 0.12})
    back = load_camera(str(tmp_path / "c.yaml"))
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    assert back.size == cam.size and back.extra["avg_reprojection_error"] == 0.12
    cam.save_ros(tmp_path / "r.yaml")
    ros = load_camera(str(tmp_path / "r.yaml"))
    np.testing.assert_array_equal(ros.K, cam.K)
    np.testing.assert_array_equal(ros.dist, cam.dist)


def test_reads_a_hand_written_ros_camera_info(tmp_path):
    # layout of camera_calibration_parsers' YAML output
    (tmp_path / "ros.yaml").write_text("""image_width: 752
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [423.3, 0.0, 372.1, 0.0, 424.0, 240.8, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.07, 0.0001, 0.0002, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [423.3, 0, 372.1, 0, 0, 424.0, 240.8, 0, 0, 0, 1, 0]
""")
    cam = load_camera(str(tmp_path / "ros.yaml"))
    assert cam.size == (752, 480) and cam.fx == 423.3 and cam.dist[0] == -0.28


def test_reads_a_hand_written_opencv_filestorage(tmp_path):
    # the form cv::FileStorage wrote in OpenCV 3/4 (YAML 1.0 directive)
    (tmp_path / "cv.yml").write_text("""%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.2e+02, 0., 3.2e+02, 0., 5.2e+02, 2.4e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.2, 0.05, 0., 0., 0. ]
""")
    cam = load_camera(str(tmp_path / "cv.yml"))
    assert cam.fx == 520 and cam.cy == 240 and cam.model == "plumb_bob"


@pytest.mark.parametrize("text, msg", [
    ("image_width: 640\n", "missing camera_matrix"),
    ("camera_matrix: [1, 0, 0]\nimage_width: 2\nimage_height: 2\n", "9 values"),
    ("camera_matrix: [1,0,0,0,1,0,0,0,1]\nimage_height: 2\n", "missing image_width"),
    ("camera_matrix: [-1,0,0,0,1,0,0,0,1]\nimage_width: 2\nimage_height: 2\n", "positive"),
    ("camera_matrix: [1,0,0,0,1,0,0,0,1]\nimage_width: 0\nimage_height: 2\n", "positive"),
    ("camera_matrix: [1,0,0,0,1,0,0,0,1]\nimage_width: 2\nimage_height: 2\ndistortion_model: weird\n",
     "unknown distortion_model"),
    ("camera_matrix: {rows: 3, cols: 3, data: [1,0,0]}\nimage_width: 2\nimage_height: 2\n", "rows\\*cols"),
    ("camera_matrix: [1,0,0,0,1,0,0,0,1\n", "not valid YAML"),
])
def test_bad_camera_files_are_clear_errors(tmp_path, text, msg):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(UserError, match=msg):
        load_camera(str(p))


def test_unknown_preset_and_missing_file():
    with pytest.raises(UserError, match="neither a preset"):
        load_camera("/nonexistent/camera.yaml")


@pytest.mark.parametrize("name", ["mv1280", "lowcost640"])
def test_c_undistortion_agrees_with_opencv_polished_over_the_whole_image(name):
    cam = preset_camera(name)
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, 33), np.linspace(0, cam.height - 1, 27))
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    xy = cam.undistort_normalized(uv)
    np.testing.assert_allclose(xy, cam._undistort_polished(uv), atol=1e-10)
    back = cam.project(np.c_[xy, np.ones(len(xy))])
    np.testing.assert_allclose(back, uv, atol=1e-9)


def test_camera_core_builds_standalone(tmp_path):
    import os
    import shutil
    import subprocess

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    src = os.path.join(os.path.dirname(__file__), "..", "pipeline", "core", "camera.c")
    r = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-c", src,
                        "-o", str(tmp_path / "camera.o")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_long_per_view_error_lists_round_trip(tmp_path):
    cam = preset_camera("mv1280")
    errs = np.linspace(0.1, 0.5, 150)  # more views than K and dist have numbers
    cam.save(tmp_path / "c.yaml", extra={"per_view_reprojection_errors": errs})
    back = load_camera(str(tmp_path / "c.yaml"))
    np.testing.assert_array_equal(np.ravel(back.extra["per_view_reprojection_errors"]), errs)


def test_reads_opencv_nd_matrix_entries(tmp_path):
    import cv2

    p = str(tmp_path / "nd.yaml")
    fs = cv2.FileStorage(p, cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.zeros((1, 5)))
    fs.write("per_view_reprojection_errors", np.array([0.1, 0.2, 0.3]))  # 1-D: opencv-nd-matrix
    fs.release()
    assert "opencv-nd-matrix" in open(p).read()
    cam = load_camera(p)
    np.testing.assert_array_equal(cam.extra["per_view_reprojection_errors"], [0.1, 0.2, 0.3])


def test_c_undistortion_on_hostile_input_returns_exact_inverses_or_nan():
    from pipeline import _core

    rng = np.random.default_rng(7)
    specials = np.array([0.0, -0.0, 1e-310, 1e-300, 1.0, -1.0, 1e3, 1e150, 1e308, np.inf, -np.inf, np.nan])
    xy = np.concatenate([rng.normal(scale=2.0, size=(4000, 2)),
                         rng.choice(specials, size=(2000, 2)),
                         rng.normal(size=(1000, 2)) * 10.0 ** rng.integers(-300, 300, size=(1000, 1))])
    for _ in range(40):
        k = rng.normal(scale=rng.choice([0.01, 0.3, 3.0, 1e3]), size=8)
        k[rng.random(8) < 0.2] = rng.choice(specials)
        out, ok = _core.undistort(k, xy)
        assert out.shape == xy.shape and ok.dtype == bool
        assert np.isnan(out[~ok]).all()
        good = out[ok]
        if good.size:
            cam = Camera(np.eye(3), np.zeros(8), 10, 10, model="rational")
            cam.dist = k  # the forward model of the same coefficients (validation bypassed on purpose)
            fwd = cam.distort_normalized(good)
            scale = np.maximum(1.0, np.abs(xy[ok]))
            assert np.all(np.abs(fwd - xy[ok]) <= 1e-9 * scale)
    with pytest.raises(ValueError, match="8 values"):
        _core.undistort(np.zeros(5), xy)
