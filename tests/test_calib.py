"""Closed-loop calibration: render-board views of a known, distorted camera are calibrated back.

Thresholds (issue #5): fx, fy within 0.2 %, cx, cy within 1 px, and the recovered
model reprojects the true corners (pose refitted with the recovered model) within
0.05 px RMS; for a chessboard and for a ChArUco board.
"""
from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from calib.boards import detect, parse_board, read_gray
from calib.calibrate import calibrate_views, uncertainty_map
from pipeline.camera import load_camera
from pipeline.cli import main
from render.board import read_board_poses

CHESS = "chessboard:9x6:0.03"
CHARUCO = "charuco:8x6:0.04:0.03:DICT_4X4_50"
TRUE = "lowcost640"  # 640x480, strong barrel distortion, off-centre principal point


def _render(out, board, views, seed, *extra):
    rc = main(["render-board", str(out), "--board", board, "--camera", TRUE, "--views", str(views),
               "--seed", str(seed), "--blur", "0.7", "--quiet", *extra])
    assert rc == 0


def _true_corner_rms(board_spec, cam, render_dir):
    """RMS (px) of the recovered model against the true corners, pose refitted per view."""
    board = parse_board(board_spec)
    truth = load_camera(os.path.join(render_dir, "camera.yaml"))
    Rs, ts = read_board_poses(os.path.join(render_dir, "board_poses.csv"))
    obj = board.object_points()
    errs = []
    for R, t in zip(Rs, ts):
        uv = truth.project(obj @ R.T + t)
        ok, rv, tv = cv2.solvePnP(obj, uv, cam.K, cam.dist)
        rv, tv = cv2.solvePnPRefineLM(obj, uv, cam.K, cam.dist, rv, tv)
        errs.append(cam.project(obj @ cv2.Rodrigues(rv)[0].T + tv.ravel()) - uv)
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


@pytest.fixture(scope="module")
def chess_run(tmp_path_factory):
    """20 good chessboard views + 2 occluded + 1 heavily blurred, calibrated by the CLI."""
    base = tmp_path_factory.mktemp("chess")
    good, bad = base / "good", base / "bad"
    _render(good, CHESS, 20, 1)
    _render(bad, CHESS, 2, 101, "--occlude", "1.0")
    blur = base / "blur"
    _render(blur, CHESS, 1, 202, "--blur", "4.0")
    views = base / "views"
    shutil.copytree(good / "views", views)
    for f in sorted(os.listdir(bad / "views")):
        shutil.copy(bad / "views" / f, views / f"occluded_{f}")
    shutil.copy(blur / "views" / "000000.png", views / "blurred_000000.png")
    out = base / "cal" / "camera.yaml"
    out.parent.mkdir()
    rc = main(["calibrate", str(views), "--board", CHESS, "--out", str(out), "--report", str(base / "report"),
               "--quiet"])
    assert rc == 0
    return base, good, out


@pytest.fixture(scope="module")
def charuco_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("charuco")
    good = base / "good"
    _render(good, CHARUCO, 20, 11)
    _render(base / "occ", CHARUCO, 3, 303, "--occlude", "1.0")
    views = base / "views"
    shutil.copytree(good / "views", views)
    for f in sorted(os.listdir(base / "occ" / "views")):
        shutil.copy(base / "occ" / "views" / f, views / f"occluded_{f}")
    out = base / "camera.yaml"
    rc = main(["calibrate", str(views), "--board", CHARUCO, "--out", str(out), "--report", str(base / "report"),
               "--quiet"])
    assert rc == 0
    return base, good, out


def _check_closed_loop(spec, render_dir, out):
    truth = load_camera(os.path.join(render_dir, "camera.yaml"))
    cam = load_camera(out)
    assert abs(cam.fx / truth.fx - 1) < 0.002
    assert abs(cam.fy / truth.fy - 1) < 0.002
    assert abs(cam.cx - truth.cx) < 1.0
    assert abs(cam.cy - truth.cy) < 1.0
    assert _true_corner_rms(spec, cam, render_dir) < 0.05


def test_closed_loop_chessboard(chess_run):
    base, good, out = chess_run
    _check_closed_loop(CHESS, good, out)


def test_closed_loop_charuco(charuco_run):
    base, good, out = charuco_run
    _check_closed_loop(CHARUCO, good, out)


def test_occluded_and_blurred_views_are_handled(chess_run, charuco_run):
    rep = json.load(open(chess_run[0] / "report" / "report.json"))
    by = {os.path.basename(v["file"]): v for v in rep["views"]}
    for name in ("occluded_000000.png", "occluded_000001.png"):
        v = by[name]
        # a chessboard must be wholly visible: hidden corners -> skipped with a reason
        assert v["status"] == "skipped" and "not found" in v["reason"]
    v = by["blurred_000000.png"]
    assert v["status"] in ("used", "rejected", "skipped")
    if v["status"] == "skipped":
        assert "blurred" in v["reason"]
    elif v["status"] == "rejected":
        assert v["reason"]
    # ChArUco: an occluded view is used with its remaining corners, which are accurate
    board = parse_board(CHARUCO)
    rep = json.load(open(charuco_run[0] / "report" / "report.json"))
    by = {os.path.basename(v["file"]): v for v in rep["views"]}
    occ = [v for k, v in by.items() if k.startswith("occluded_")]
    partial = [v for v in occ if v["status"] == "used" and v["corners"] < board.n_corners]
    assert partial, occ
    for v in partial:
        assert v["rms_px"] < 0.2


def test_partial_charuco_corners_match_truth(charuco_run):
    base = charuco_run[0]
    board = parse_board(CHARUCO)
    import csv

    rows = list(csv.DictReader(open(base / "occ" / "corners.csv")))
    used = 0
    for i in range(3):
        d = detect(board, read_gray(str(base / "occ" / "views" / f"{i:06d}.png")))
        if not d.ok:
            assert d.reason
            continue
        tru = np.array([[float(r["u"]), float(r["v"])] for r in rows if int(r["view"]) == i])[d.ids]
        # most corners are accurate; the few the occluder's edge pulls are dropped by calibrate
        assert np.median(np.linalg.norm(d.image_points - tru, axis=1)) < 0.1
        used += d.n < board.n_corners
    assert used >= 1


def test_outputs_read_back_bit_for_bit(chess_run):
    base, good, out = chess_run
    rep = json.load(open(base / "report" / "report.json"))
    K = np.array(rep["camera_matrix"])
    dist = np.array(rep["distortion_coefficients"])
    for path in (out, out.parent / "camera_ros.yaml"):
        cam = load_camera(path)
        assert np.array_equal(cam.K, K), path
        assert np.array_equal(cam.dist, dist), path
        assert (cam.width, cam.height, cam.model) == (640, 480, "plumb_bob")
    # OpenCV's own reader agrees, and the figures the issue asks for are in the file
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert np.array_equal(fs.getNode("camera_matrix").mat(), K)
    assert fs.getNode("avg_reprojection_error").real() == rep["rms_px"]
    pv = fs.getNode("per_view_reprojection_errors").mat().ravel()
    assert len(pv) == rep["n_views_used"]
    assert fs.getNode("distortion_model").string() == "plumb_bob"
    fs.release()
    assert not [f for f in os.listdir(out.parent) if ".tmp" in f]


def test_report_contents(chess_run):
    base = chess_run[0]
    rep = json.load(open(base / "report" / "report.json"))
    for f in ("per_view_rms.png", "coverage.png", "residuals.png", "uncertainty.png", "report.md"):
        assert (base / "report" / f).stat().st_size > 1000
    assert 0.3 < rep["coverage"]["fraction_of_cells_reached"] <= 1.0
    assert set(rep["std_1sigma"]) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    unc = np.array(rep["projection_uncertainty_px"]["sigma"])
    assert np.all(np.isfinite(unc)) and unc.min() > 0
    # the 1-sigma figures match OpenCV's stdDeviationsIntrinsics (same model, computed independently)
    for k, v in rep["std_1sigma"].items():
        assert v == pytest.approx(rep["std_1sigma_opencv"][k], rel=1e-3)


def test_calibrate_views_models_and_uncertainty(chess_run):
    base, good, out = chess_run
    board = parse_board(CHESS)
    files = sorted(os.listdir(good / "views"))[:12]
    dets = [detect(board, read_gray(str(good / "views" / f)), f) for f in files]
    truth = load_camera(good / "camera.yaml")
    for model in ("rational", "fisheye"):
        r = calibrate_views(dets, model)
        assert r.camera.model == model
        assert r.rms < 0.15
        assert abs(r.camera.fx / truth.fx - 1) < 0.01
        assert all(np.isfinite(v) and v > 0 for v in r.std.values())
    r = calibrate_views(dets, "plumb_bob")
    us, vs, sig = uncertainty_map(r.camera, r.cov)
    # with fewer views the projection is more uncertain than with all of them
    rep = json.load(open(base / "report" / "report.json"))
    assert np.median(sig) > rep["projection_uncertainty_px"]["median"]


def test_rendered_corners_are_unbiased(chess_run):
    """Pixel-centre conventions: detected corners of the rendered views have no mean offset from truth."""
    import csv

    good = chess_run[1]
    board = parse_board(CHESS)
    rows = list(csv.DictReader(open(good / "corners.csv")))
    errs = []
    for i in range(10):
        d = detect(board, read_gray(str(good / "views" / f"{i:06d}.png")))
        if not d.ok:
            continue
        tru = np.array([[float(r["u"]), float(r["v"])] for r in rows if int(r["view"]) == i])
        e = d.image_points - tru
        if np.abs(d.image_points[::-1] - tru).mean() < np.abs(e).mean():  # 180-degree corner order
            e = d.image_points[::-1] - tru
        errs.append(e)
    e = np.concatenate(errs)
    assert len(errs) >= 8
    assert np.all(np.abs(e.mean(axis=0)) < 0.01)
    assert np.sqrt(np.mean(np.sum(e * e, axis=1))) < 0.1
    # and corners.csv is the camera model's projection of the true board pose
    truth = load_camera(good / "camera.yaml")
    Rs, ts = read_board_poses(str(good / "board_poses.csv"))
    uv = truth.project(board.object_points() @ Rs[3].T + ts[3])
    tru = np.array([[float(r["u"]), float(r["v"])] for r in rows if int(r["view"]) == 3])
    assert np.allclose(uv, tru, atol=1e-9)


def test_render_board_same_seed_same_bytes(tmp_path):
    for d in ("a", "b"):
        assert main(["render-board", str(tmp_path / d), "--board", CHARUCO, "--views", "2", "--seed", "7",
                     "--supersample", "2", "--quiet"]) == 0
    for f in ("views/000000.png", "views/000001.png", "corners.csv", "board_poses.tum", "camera.yaml"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_render_board_bad_input(tmp_path, capsys):
    assert main(["render-board", str(tmp_path / "x"), "--views", "0", "--quiet"]) == 2
    assert main(["render-board", str(tmp_path / "x"), "--camera", "nosuchcam", "--quiet"]) == 2
    assert main(["render-board", str(tmp_path / "x"), "--occlude", "2", "--quiet"]) == 2
    assert main(["render-board", str(tmp_path / "x"), "--supersample", "0", "--quiet"]) == 2
    (tmp_path / "file").write_text("")
    assert main(["render-board", str(tmp_path / "file" / "x"), "--views", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "cannot create output folder" in err


def test_sb_detector(chess_run):
    good = chess_run[1]
    import csv

    board = parse_board(CHESS)
    rows = list(csv.DictReader(open(good / "corners.csv")))
    d = detect(board, read_gray(str(good / "views" / "000000.png")), sb=True)
    assert d.ok
    tru = np.array([[float(r["u"]), float(r["v"])] for r in rows if int(r["view"]) == 0])
    e = min(np.abs(d.image_points - tru).max(), np.abs(d.image_points[::-1] - tru).max())
    assert e < 0.5
