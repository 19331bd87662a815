"""calib: board specs, printable board, YAML written by other tools, bad input to `calibrate`."""
from __future__ import annotations

import os
import shutil

import cv2
import numpy as np
import pytest

from calib.boards import parse_board, printable_image
from calib.calibrate import calibrate_views
from pipeline.camera import load_camera
from pipeline.cli import main
from pipeline.errors import UserError

DATA = os.path.join(os.path.dirname(__file__), "data", "calib")
CHESS = "chessboard:9x6:0.03"


# ---------------------------------------------------------------- specs

def test_parse_board_specs():
    b = parse_board("chessboard:9x6:0.025")
    assert (b.kind, b.inner_size, b.squares, b.square) == ("chessboard", (9, 6), (10, 7), 0.025)
    assert b.object_points().shape == (54, 3)
    c = parse_board("charuco:11x8:0.030:0.022:DICT_5X5_100")
    assert (c.kind, c.squares, c.inner_size) == ("charuco", (11, 8), (10, 7))
    # our corner numbering and positions are OpenCV's
    assert np.allclose(c.object_points(), c.cv_board().getChessboardCorners())
    assert parse_board("charuco:5x4:0.04:0.03:DICT_4X4_50", legacy=True).cv_board().getLegacyPattern()


@pytest.mark.parametrize("spec", ["", "chess:9x6:0.02", "chessboard:9x6", "chessboard:9y6:0.02",
                                  "chessboard:9x6:25", "chessboard:9x6:-0.02", "chessboard:1x6:0.02",
                                  "chessboard:9x6:abc", "charuco:5x4:0.03:0.04:DICT_4X4_50",
                                  "charuco:5x4:0.03:0.02:DICT_NOPE", "charuco:5x4:0.03:0.02",
                                  "charuco:30x30:0.03:0.02:DICT_4X4_50"])
def test_malformed_board_spec(spec):
    with pytest.raises(UserError):
        parse_board(spec)


# ---------------------------------------------------------------- printable board

def test_board_command_writes_a_detectable_scaled_board(tmp_path, capsys):
    out = tmp_path / "board.png"
    assert main(["board", "chessboard:7x5:0.02", str(out), "--dpi", "150", "--paper", "A4"]) == 0
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    found, corners = cv2.findChessboardCorners(img, (7, 5))
    assert found
    # neighbouring corners are one square apart at the stated dpi (rounded to whole pixels)
    sq_px = round(0.02 * 1000 * 150 / 25.4)
    d = np.linalg.norm(np.diff(corners.reshape(5, 7, 2), axis=1), axis=-1)
    assert np.allclose(d, sq_px, atol=0.2)
    assert "mm" in capsys.readouterr().out
    from PIL import Image

    assert round(Image.open(out).info["dpi"][0]) == 150
    page, info = printable_image(parse_board("charuco:5x4:0.03:0.022:DICT_4X4_50"), 200, "A4")
    ids = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)).detectMarkers(page)[1]
    assert ids is not None and len(ids) == 10


def test_board_too_big_for_paper(tmp_path, capsys):
    assert main(["board", "chessboard:9x6:0.05", str(tmp_path / "b.png"), "--paper", "A4"]) == 2
    assert "larger --paper" in capsys.readouterr().err
    assert not (tmp_path / "b.png").exists()


# ---------------------------------------------------------------- YAML from other tools

def test_ros_and_opencv_yaml_fixtures_load():
    ros = load_camera(os.path.join(DATA, "ros_plumb_bob.yaml"))
    assert ros.model == "plumb_bob" and (ros.width, ros.height) == (640, 480)
    assert np.array_equal(ros.K, np.array([[430.21554, 0, 306.6913], [0, 430.53169, 227.22007], [0, 0, 1]]))
    assert np.array_equal(ros.dist, [-0.337317, 0.118010, -0.000367, 0.000110, 0.0])
    rat = load_camera(os.path.join(DATA, "ros_rational.yaml"))
    assert rat.model == "rational" and np.array_equal(rat.dist, [-0.5, 0.25, 0.001, -0.002, 0.03, -0.1, 0.2, 0.05])
    fe = load_camera(os.path.join(DATA, "ros_equidistant.yaml"))
    assert fe.model == "fisheye" and np.array_equal(fe.dist, [-0.0131, 0.0472, -0.0452, 0.0083])
    for name in ("opencv_sample.yml", "opencv_yaml12.yaml"):
        path = os.path.join(DATA, name)
        cam = load_camera(path)
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)  # OpenCV's own reader as the reference
        assert np.array_equal(cam.K, fs.getNode("camera_matrix").mat())
        d = fs.getNode("distortion_coefficients").mat().ravel()
        assert np.array_equal(cam.dist, d[:cam.dist.size]) and not np.any(d[cam.dist.size:])
        assert (cam.width, cam.height) == (int(fs.getNode("image_width").real()),
                                          int(fs.getNode("image_height").real()))
        fs.release()
    assert load_camera(os.path.join(DATA, "opencv_yaml12.yaml")).model == "rational"


# ---------------------------------------------------------------- bad input

@pytest.fixture(scope="module")
def few_views(tmp_path_factory):
    d = tmp_path_factory.mktemp("few")
    assert main(["render-board", str(d), "--board", CHESS, "--views", "3", "--seed", "5", "--quiet"]) == 0
    return d


def _calib_fails(tmp_path, capsys, args, expect):
    out = tmp_path / "out" / "camera.yaml"
    out.parent.mkdir(exist_ok=True)
    rc = main(["calibrate", *args, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert expect in err, err
    assert "Traceback" not in err
    assert os.listdir(out.parent) == []  # no camera.yaml, no temp file, no ROS file
    return err


def test_no_images(tmp_path, capsys):
    _calib_fails(tmp_path, capsys, ["--board", CHESS], "no images")
    (tmp_path / "empty").mkdir()
    _calib_fails(tmp_path, capsys, [str(tmp_path / "empty"), "--board", CHESS], "holds no images")
    _calib_fails(tmp_path, capsys, [str(tmp_path / "nope.png"), "--board", CHESS], "does not exist")


def test_no_board_anywhere(tmp_path, capsys):
    rng = np.random.default_rng(0)
    files = []
    for i in range(3):
        p = tmp_path / f"noise{i}.png"
        cv2.imwrite(str(p), rng.integers(0, 255, (480, 640), dtype=np.uint8))
        files.append(str(p))
    _calib_fails(tmp_path, capsys, [*files, "--board", CHESS], "board not found in any")


def test_too_few_usable_views(tmp_path, capsys, few_views):
    files = sorted(str(few_views / "views" / f) for f in os.listdir(few_views / "views"))[:2]
    _calib_fails(tmp_path, capsys, [*files, "--board", CHESS], "needs at least 3")
    _calib_fails(tmp_path, capsys, [*files, "--board", CHESS, "--model", "rational"], "needs at least 5")


def test_mixed_image_sizes(tmp_path, capsys, few_views):
    src = few_views / "views" / "000000.png"
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(src)), (320, 240)))
    _calib_fails(tmp_path, capsys, [str(src), str(small), "--board", CHESS], "different sizes")


def test_malformed_board_on_the_command_line(tmp_path, capsys, few_views):
    _calib_fails(tmp_path, capsys, [str(few_views / "views"), "--board", "chessboard:9x6"], "--board")


def test_unreadable_image(tmp_path, capsys, few_views):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"this is not a png")
    views = tmp_path / "v"
    shutil.copytree(few_views / "views", views)
    shutil.copy(bad, views / "zz_broken.png")
    _calib_fails(tmp_path, capsys, [str(views), "--board", CHESS], "cannot read image")
    # asked to, it skips it (and lists it) instead
    out = tmp_path / "ok" / "camera.yaml"
    out.parent.mkdir()
    assert main(["calibrate", str(views), "--board", CHESS, "--out", str(out), "--skip-unreadable",
                 "--quiet"]) == 0
    assert "zz_broken.png: unreadable image" in capsys.readouterr().err
    assert load_camera(out).width == 640


def test_existing_camera_yaml_survives_a_failed_run(tmp_path, capsys):
    out = tmp_path / "camera.yaml"
    out.write_text("keep me")
    assert main(["calibrate", str(tmp_path / "missing.png"), "--board", CHESS, "--out", str(out), "--quiet"]) == 2
    assert out.read_text() == "keep me"


def test_outlier_view_is_rejected_with_its_reason(few_views, tmp_path):
    from calib.boards import detect, read_gray

    board = parse_board(CHESS)
    assert main(["render-board", str(tmp_path / "more"), "--board", CHESS, "--views", "8", "--seed", "9",
                 "--quiet"]) == 0
    files = [str(tmp_path / "more" / "views" / f) for f in sorted(os.listdir(tmp_path / "more" / "views"))]
    dets = [detect(board, read_gray(f), f) for f in files]
    dets = [d for d in dets if d.ok]
    assert len(dets) >= 6
    rng = np.random.default_rng(1)
    dets[2].image_points = dets[2].image_points + rng.normal(0, 2.0, dets[2].image_points.shape)
    r = calibrate_views(dets)
    assert [x["path"] for x in r.rejected] == [dets[2].path]
    assert "outlier" in r.rejected[0]["reason"]
    assert r.rms < 0.15
