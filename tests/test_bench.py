"""`orthopose bench`: the quick run and its files, the study's building blocks, bad input.

No test asserts a time: timing lives in the report, not in CI.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from pipeline import bench
from pipeline.camera import load_camera
from pipeline.cli import main
from pipeline.protocol import random_rotations
from pipeline.target import load_target
from pipeline.tum import quat_from_matrix

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "report"
    code = main(["bench", "--quick", "--no-progress", "--out", str(out)])
    assert code == 0
    return out


def test_quick_run_writes_files_that_parse(quick_report):
    names = sorted(os.listdir(quick_report))
    for want in ("report.md", "report.json", "noise_vs_sigma.png", "noise_vs_range.png", "accuracy_hist.png",
                 "time.png"):
        assert want in names
    for png in (n for n in names if n.endswith(".png")):
        with open(quick_report / png, "rb") as fh:
            assert fh.read(8) == PNG_MAGIC
    rep = json.loads((quick_report / "report.json").read_text())
    assert rep["parts"] == list(bench.PARTS)
    assert len(rep["headline"]) >= 6 and any("estimate_pose" in h for h in rep["headline"])
    assert rep["config"]["seed"] == 0 and rep["config"]["quick"] is True
    m = rep["machine"]
    assert m["cores"] >= 1 and m["cpu"] and m["versions"]["numpy"] and m["versions"]["cv2"]
    md = (quick_report / "report.md").read_text()
    for heading in ("P3P accuracy", "Solver time", "Noise study", "Pose stage"):
        assert heading in md
    # nothing left over from the staging folder
    assert not [n for n in os.listdir(quick_report.parent) if n.startswith(".orthopose-bench-")]


def test_quick_accuracy_rows_meet_solver_core_thresholds(quick_report):
    """Issue #2's protocol thresholds: no miss, median <= 1e-12, 99.9 % <= 1e-9, max <= 1e-6."""
    rep = json.loads((quick_report / "report.json").read_text())
    rows = rep["accuracy"]["rows"]
    seen = set()
    for r in rows:
        if r["solver"].endswith("(as written)"):  # the thesis's solvers, unpolished: not held to #2's bars
            assert r["median"] <= 1e-10 and r["misses"] <= 0.005 * r["trials"], r
            seen.add((r["u"], r["solver"]))
            continue
        if not r["solver"].startswith("kneip"):
            continue
        seen.add((r["u"], r["solver"]))
        assert r["misses"] == 0, r
        assert r["median"] <= 1e-12, r
        assert r["p999"] <= 1e-9, r
        assert r["max"] <= 1e-6, r
    assert seen == {(1, "kneip"), (1, "kneip_normalized"), (1, "kneip_orthogonal"), (1, "kneip_square"),
                    (3, "kneip"), (3, "kneip_normalized"), (3, "kneip_orthogonal")} | {
                        (u, s + " (as written)") for u in (1, 3) for s in ("kneip_2011", "orthogonal_2011")}
    # OpenCV rows: the trials whose points are in front, every one of them
    for u in (1, 3):
        cv = [r for r in rows if r["u"] == u and r["solver"] == "cv2.solveP3P AP3P"]
        assert len(cv) == 1 and cv[0]["subset"] == "front"
        frac = rep["accuracy"]["front_fraction"][str(u)]
        assert cv[0]["trials"] == round(frac * rep["accuracy"]["trials"])
        assert cv[0]["median"] < 1e-8  # AP3P is exact on noiseless data too


def test_quick_time_and_noise_sections_are_complete(quick_report):
    rep = json.loads((quick_report / "report.json").read_text())
    t = rep["time"]
    for u, variants in (("3", 3), ("1", 4)):
        for mode in ("one_problem", "100_problems", "batch"):
            res = t["p3p"][u][mode]
            got = [k for k in res if k in bench.P3P_CODES]
            assert len(got) == variants
            for v in got:
                assert res[v]["ns"] > 0 and len(res[v]["ns_rounds"]) == rep["config"]["rounds"]
        # the thesis's experiment: its solvers as written and ours, every mode, one interleaved run
        th = t["p3p"][u]["thesis_solvers"]
        for mode in ("one_problem", "100_problems", "batch"):
            names = {k for k in th[mode] if isinstance(th[mode][k], dict)}
            assert names == {"kneip", "kneip_orthogonal" if u == "3" else "kneip_square", *bench.THESIS_SOLVERS}
            assert all(th[mode][k]["cpu_ns"] > 0 for k in names)
    assert "The thesis's experiment with its own solvers as written" in (quick_report / "report.md").read_text()
    assert set(t["olae"]) == {"rect u=3", "rect u=1", "3U box, 8 points"}
    assert "orthogonal_over_kneip" in t["headline"] and "olae_tailored_over_general" in t["headline"]
    nz = rep["noise"]
    assert set(nz["summary"]) == set(bench.NOISE_METHODS)
    for m, s in nz["summary"].items():
        assert s["estimates"] + s["not_applicable"] == len(nz["targets"]) * len(nz["sigmas_px"]) * \
            len(nz["ranges_m"]) * nz["attitudes"]
        if m != "cv2 IPPE_SQUARE (square face)":  # needs a fully visible square face
            assert s["estimates"] > 0
        assert 0 <= s["failures"] <= s["estimates"]
    # our pipeline and SQPNP run on every case with >= 4 visible emitters
    assert nz["summary"]["P3P + OLAE"]["estimates"] == nz["summary"]["cv2 SQPNP (all visible)"]["estimates"]
    assert nz["summary"]["P3P + OLAE"]["failures"] == 0
    # ch. V.H: Gauss-Newton on the bearing error is no worse than P3P + OLAE, and no worse than P3P alone
    assert nz["common_cases"] > 0
    med = {m: s["median_speed_common"] for m, s in nz["summary"].items()}
    assert med["P3P + OLAE + GN"] <= 1.05 * med["P3P + OLAE"] <= 1.05 * 1.05 * med["P3P + 4th point"]
    pose = rep["pose"]["rows"]
    assert [r["visible"] for r in pose] == [4, 7]
    for r in pose:
        assert r["frames"] == rep["config"]["pose_frames"]
        assert r["estimate_pose median rot deg"] < 30


def test_speed_terms_match_the_esa_quaternion_definition():
    rng = np.random.default_rng(3)
    R_true = random_rotations(50, rng)
    R_est = random_rotations(50, rng)
    # include tiny errors, where acos loses precision but our formula does not
    R_est[:10] = R_true[:10]
    t_true = rng.uniform(-5, 5, (50, 3)) + [0, 0, 20]
    t_est = t_true + rng.normal(0, 0.1, (50, 3))
    e = bench.speed_terms(R_est, t_est, R_true, t_true)
    q1 = np.array([quat_from_matrix(R) for R in R_est])
    q2 = np.array([quat_from_matrix(R) for R in R_true])
    ref = 2 * np.arccos(np.clip(np.abs(np.sum(q1 * q2, axis=1)), 0, 1))
    assert np.allclose(e["rot_rad"], ref, atol=1e-7)
    assert np.allclose(e["rot_deg"], np.degrees(e["rot_rad"]))
    assert np.allclose(e["pos"], np.linalg.norm(t_est - t_true, axis=1) / np.linalg.norm(t_true, axis=1))
    assert np.allclose(e["speed"], e["rot_rad"] + e["pos"])
    assert np.all(e["rot_rad"][:10] == 0) and np.all(e["speed_plus"] <= e["speed"])


def _segment_hits_box(cam, vertex, half, steps=400):
    """Independent visibility: does the open segment camera->vertex pass through the box interior?"""
    s = np.linspace(0.0, 1.0, steps)[1:-1, None]
    pts = cam[None] + s * (vertex - cam)[None]
    return bool(np.any(np.all(np.abs(pts) < half * (1 - 1e-6), axis=1)))


@pytest.mark.parametrize("name", ["1u", "3u"])
def test_visible_mask_agrees_with_ray_casting(name):
    target = load_target(name)
    rng = np.random.default_rng(7)
    R = random_rotations(60, rng)
    t = np.column_stack([rng.uniform(-0.2, 0.2, 60), rng.uniform(-0.2, 0.2, 60), rng.uniform(0.4, 3, 60)])
    vis = bench.visible_mask(target, R, t)
    half = target.box / 2
    for m in range(60):
        cam = -R[m].T @ t[m]
        for i, P in enumerate(target.positions):
            assert vis[m, i] == (not _segment_hits_box(cam, P, half)), (m, i)
    assert vis.sum(axis=1).min() >= 4  # a box always shows at least one whole face


def test_ippe_square_face_order_and_noiseless_recovery():
    import cv2

    target = load_target("3u")
    cam = load_camera("mv1280")
    faces = bench._box_faces(target)
    squares = [f for f in faces if f["square"]]
    assert len(squares) == 2  # the two 0.1 x 0.1 ends of a 3U
    P = target.positions
    for f in squares:
        s = f["side"]
        documented = np.array([[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]])
        assert np.allclose(documented @ f["R_bf"].T + f["c_f"], P[f["order"]])
        assert np.isclose(np.linalg.det(f["R_bf"]), 1.0)
    # look at the +z end: IPPE_SQUARE, mapped back to the body, gives the true pose
    f = [f for f in squares if f["sign"] > 0][0]
    R = np.diag([1.0, -1.0, -1.0])  # body +z towards the camera
    t = np.array([0.01, -0.02, 2.0])
    uv = cam.project(P @ R.T + t)
    ok, rv, tv = cv2.solvePnP(np.array([[-0.05, 0.05, 0], [0.05, 0.05, 0], [0.05, -0.05, 0], [-0.05, -0.05, 0]]),
                              np.ascontiguousarray(uv[f["order"]]), cam.K, cam.dist,
                              flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert ok
    Rf, tf = bench._cv_pose(rv, tv)
    Rb = Rf @ f["R_bf"].T
    assert np.allclose(Rb, R, atol=1e-6) and np.allclose(tf - Rb @ f["c_f"], t, atol=1e-6)


@pytest.mark.parametrize("name", ["1u", "3u"])
def test_p3p_only_recovers_noiseless_pose(name):
    target = load_target(name)
    rng = np.random.default_rng(11)
    R = random_rotations(20, rng)
    t = np.column_stack([rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.3, 0.3, 20), rng.uniform(1, 10, 20)])
    vis = bench.visible_mask(target, R, t)
    X = np.einsum("mij,nj->mni", R, target.positions) + t[:, None]
    b = X / np.linalg.norm(X, axis=-1, keepdims=True)
    for m in range(20):
        Re, te = bench.p3p_only(b[m], target, vis[m])
        assert np.allclose(Re, R[m], atol=1e-8) and np.allclose(te, t[m], atol=1e-8 * np.linalg.norm(t[m]))


# ------------------------------------------------------------------ bad input

def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "bench", "--no-progress", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args, words", [
    (["--only", "speed"], "unknown part"),
    (["--only", "accuracy,bogus"], "unknown part"),
    (["--only", ""], "unknown part"),
    (["--trials", "0"], "positive"),
    (["--trials", "-3"], "positive"),
])
def test_bad_options_exit_2_with_a_clear_message(args, words, tmp_path):
    out = tmp_path / "out"
    r = _run_cli(*args, "--quick", "--out", str(out))
    assert r.returncode == 2
    assert words in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and os.listdir(tmp_path) == []


def test_out_that_is_a_file_or_under_a_file_exits_2(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("keep me")
    for out in (f, f / "sub"):
        r = _run_cli("--quick", "--only", "pose", "--out", str(out))
        assert r.returncode == 2, r.stderr
        assert "not a directory" in r.stderr and "Traceback" not in r.stderr
    assert f.read_text() == "keep me" and sorted(os.listdir(tmp_path)) == ["file.txt"]


def test_failure_midway_leaves_nothing_half_written(tmp_path, monkeypatch):
    """A part that fails after others ran: no --out folder, no staging folder left."""
    def boom(cfg, prog):
        raise OSError("disk full (injected)")

    monkeypatch.setattr(bench, "run_pose", boom)
    out = tmp_path / "out"
    assert main(["bench", "--quick", "--no-progress", "--only", "noise,pose", "--out", str(out)]) == 2
    assert os.listdir(tmp_path) == []


def test_existing_out_folder_keeps_other_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["bench", "--quick", "--no-progress", "--only", "pose", "--out", str(out)]) == 0
    assert (out / "notes.txt").read_text() == "mine"
    rep = json.loads((out / "report.json").read_text())
    assert rep["parts"] == ["pose"] and "accuracy" not in rep
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_help_lists_bench():
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "bench", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "--only" in r.stdout and "--quick" in r.stdout
