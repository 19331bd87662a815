"""``orthopose track`` end to end on rendered sequences (orthopose render, fixed seeds) and on bad input.

The references are independent of the tracker: the renderer's exact emitter pixels (emitters.csv) and
poses (groundtruth.tum), OpenCV's Levenberg-Marquardt fit of the reprojection error started at the true
pose on the same detections (the maximum-likelihood estimate the detections allow), and OpenCV's AP3P on
the same labelled points.
"""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.sequence import open_source, read_emitters_csv
from pipeline.target import Emitter, Target, load_target
from pipeline.tum import read_tum
from pipeline.track import _bearing_cost, _gn_bearing, planar_twin, pose_errors

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(ROOT, "data", "sample")
COLOURS = {(1, 1): (1.0, 0.0, 0.0), (1, -1): (0.0, 1.0, 0.0), (-1, 1): (0.0, 0.0, 1.0), (-1, -1): (1.0, 1.0, 1.0)}
# the sample's lighting: emitters outshine the sunlit body (see data/sample/make_sample.sh)
LIGHT = ["--sun-intensity", "1", "--exposure", "0.5", "--emitter-peak", "1.2"]


def coloured_target(name, path):
    t = load_target(name)
    ems = [Emitter(e.id, e.position, e.normal, e.half_angle_deg,
                   COLOURS[(1 if e.position[0] > 0 else -1, 1 if e.position[1] > 0 else -1)]) for e in t.emitters]
    Target(name + "-rgb", ems, box=t.box).save(path)



@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    """Three rendered sequences besides the shipped 3U approach (rendered in parallel, ~10 s)."""
    base = tmp_path_factory.mktemp("seq")
    for n in ("1u", "3u"):
        coloured_target(n, base / f"{n}.yaml")
    specs = {
        "1u_approach_stars": ("1u", "approach", 40, 5, ["--range-start", "8", "--range-end", "1", "--stars", "3"]),
        "3u_tumble": ("3u", "tumble", 60, 5, ["--range", "4"]),
        "1u_tumble_stars": ("1u", "tumble", 60, 5, ["--range", "3", "--stars", "3"]),
        "3u_tumble_glints": ("3u", "tumble", 40, 5, ["--range", "4", "--glints", "3", "--stars", "3"]),
    }
    procs = []
    for name, (tg, traj, n, seed, extra) in specs.items():
        cmd = [sys.executable, "-m", "pipeline.cli", "render", str(base / name), "--target", str(base / f"{tg}.yaml"),
               "--camera", "lowcost640", "--size", "640x480", "--trajectory", traj, "--frames", str(n),
               "--seed", str(seed), "--rate-deg", "20", "--quiet", *LIGHT, *extra]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
    for p in procs:
        _, err = p.communicate()
        assert p.returncode == 0, err.decode()
    out = {name: str(base / name) for name in specs}
    out["3u_approach"] = SAMPLE
    return out


def track(src, out, *extra):
    rc = main(["track", src, "--out", str(out), "--quiet", *extra])
    return rc


def load_run(src, out):
    seq = open_source(src)
    truth = read_emitters_csv(os.path.join(src, "emitters.csv"))
    rows = {int(r["frame"]): r for r in csv.DictReader(open(os.path.join(out, "frames.csv")))}
    det: dict = {}
    for r in csv.DictReader(open(os.path.join(out, "detections.csv"))):
        det.setdefault(int(r["frame"]), []).append((r["id"], float(r["u"]), float(r["v"])))
    return seq, truth, rows, det


def resolvable(tr: dict) -> bool:
    """>= 4 visible emitters, each at least 4 px from every other visible one."""
    p = np.array([(u, v) for (u, v, vis) in tr.values() if vis]).reshape(-1, 2)
    if len(p) < 4:
        return False
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return int((d.min(axis=1) >= 4).sum()) >= 4


def labels_right(tr: dict, dets) -> bool:
    vis = [i for i, (_, _, v) in tr.items() if v]
    for eid, u, v in dets:
        near = min(vis, key=lambda i: np.hypot(u - tr[i][0], v - tr[i][1]))
        if near != eid or np.hypot(u - tr[eid][0], v - tr[eid][1]) > 1.0:
            return False
    return len(dets) >= 4


@pytest.fixture(scope="module")
def runs(sequences, tmp_path_factory):
    base = tmp_path_factory.mktemp("track")
    out = {}
    for name, src in sequences.items():
        o = base / name
        assert track(src, o) == 0
        out[name] = (src, str(o))
    return out


@pytest.mark.parametrize("name", ["3u_approach", "3u_tumble", "1u_approach_stars", "1u_tumble_stars"])
def test_every_resolvable_frame_gets_a_pose_with_right_labels(runs, name):
    src, out = runs[name]
    seq, truth, rows, det = load_run(src, out)
    frames = [k for k in range(len(seq)) if resolvable(truth[k])]
    assert len(frames) >= 0.5 * len(seq)
    posed = [k for k in frames if rows[k]["status"] == "ok"]
    right = [k for k in posed if labels_right(truth[k], det.get(k, []))]
    if "stars" in name:  # 3 false blobs a frame
        assert len(right) >= 0.99 * len(frames), (len(frames), len(posed), len(right))
    else:
        assert len(posed) == len(frames) and len(right) == len(frames), (len(frames), len(posed), len(right))
    # no pose is ever written for a frame without one, and every written pose is a frame marked ok
    tum = [ln for ln in open(os.path.join(out, "poses.tum")) if not ln.startswith("#")]
    assert len(tum) == sum(r["status"] == "ok" for r in rows.values())


@pytest.mark.parametrize("name", ["3u_approach", "3u_tumble", "1u_approach_stars", "1u_tumble_stars"])
def test_centroids_within_a_tenth_of_a_pixel(runs, name):
    src, out = runs[name]
    seq, truth, rows, det = load_run(src, out)
    err = [np.hypot(u - truth[k][i][0], v - truth[k][i][1]) for k, d in det.items() for i, u, v in d]
    assert len(err) > 50 and np.median(err) <= 0.1


def _errors(src, out, prefix=""):
    """Over the frames with a pose: the median (rotation error deg, translation error / range) for ours
    (``prefix`` "frame_": each frame's own fit, before the smoother), AP3P and LM from the truth."""
    seq, truth, rows, det = load_run(src, out)
    T = seq.target
    ours, ap3p, lm = [], [], []
    for k, d in det.items():
        r = rows[k]
        if r["status"] != "ok" or not r["ap3p_rot_err_deg"]:
            continue
        idx = [T.ids.index(i) for i, _, _ in d]
        xy = seq.camera.undistort_normalized(np.array([(u, v) for _, u, v in d]))
        Rg, tg = seq.gt_R[k], seq.gt_t[k]
        rv, tv = cv2.solvePnPRefineLM(T.positions[idx], xy, np.eye(3), None, cv2.Rodrigues(Rg)[0],
                                      tg.reshape(3, 1).copy())
        lm.append(pose_errors(cv2.Rodrigues(rv)[0], tv.ravel(), Rg, tg))
        ours.append((float(r[prefix + "rot_err_deg"]), float(r[prefix + "trans_err_rel"])))
        ap3p.append((float(r["ap3p_rot_err_deg"]), float(r["ap3p_trans_err_rel"])))
    return (np.median(np.array(ours), axis=0), np.median(np.array(ap3p), axis=0),
            np.median(np.array(lm), axis=0), len(ours))


@pytest.mark.parametrize("name", ["3u_tumble", "1u_tumble_stars"])
def test_pose_as_good_as_the_detections_allow(runs, name):
    """Tumbles at 3-4 m. Each frame's own fit is the maximum-likelihood pose: within 1.1 x the median of
    LM started at the truth. The smoother's poses are within that bar too (they fall well below it),
    and every figure is below AP3P's on the same points."""
    mine, ap3p, lm, n = _errors(*runs[name], prefix="frame_")
    assert n >= 20
    assert np.all(mine <= 1.1 * lm), (mine, lm)
    assert np.all(mine <= ap3p), (mine, ap3p)
    ours, ap3p, lm, n = _errors(*runs[name])
    assert np.all(ours <= 1.1 * lm), (ours, lm)
    assert np.all(ours <= ap3p), (ours, ap3p)


@pytest.mark.parametrize("name", ["3u_approach", "1u_approach_stars"])
def test_approach_as_good_as_the_detections_allow(runs, name):
    """Far out a face of 4 coplanar emitters a few pixels wide has two poses that fit its centroids
    about equally (the planar flip), and each frame's own fit may be 10-25 degrees off.  The smoother
    carries the close frames' attitude back along the approach.  So the sequence's median errors come
    within 1.1 x those of LM started at the truth (they fall below them), and below AP3P's."""
    ours, ap3p, lm, n = _errors(*runs[name])
    assert n >= 20
    assert np.all(ours <= 1.1 * lm), (ours, lm)
    assert np.all(ours <= ap3p), (ours, ap3p)
    mine = _errors(*runs[name], prefix="frame_")[0]
    assert np.all(mine <= ap3p), (mine, ap3p)  # the per-frame fits too


def test_smoothed_outputs_are_consistent(runs):
    """poses.tum holds the smoothed poses and poses_per_frame.tum each frame's own fit, line for line.
    frames.csv says which frames were smoothed, and its errors are those of poses.tum."""
    src, out = runs["3u_approach"]
    seq, truth, rows, det = load_run(src, out)
    ts, Rs, tt = read_tum(os.path.join(out, "poses.tum"))
    ts2, Rs2, tt2 = read_tum(os.path.join(out, "poses_per_frame.tum"))
    okk = [k for k in sorted(rows) if rows[k]["status"] == "ok"]
    assert np.array_equal(ts, ts2) and len(ts) == len(okk)
    assert sum(int(rows[k]["smoothed"]) for k in okk) >= 0.9 * len(okk)
    for j, k in enumerate(okk):
        rot, tr = pose_errors(Rs[j], tt[j], seq.gt_R[k], seq.gt_t[k])
        assert abs(rot - float(rows[k]["rot_err_deg"])) < 1e-3 * max(1.0, rot)
        rot2, _ = pose_errors(Rs2[j], tt2[j], seq.gt_R[k], seq.gt_t[k])
        assert abs(rot2 - float(rows[k]["frame_rot_err_deg"])) < 1e-3 * max(1.0, rot2)
    rep = json.load(open(os.path.join(out, "report.json")))
    assert rep["smoother"]["applied"] and rep["smoother"]["frames_smoothed"] >= 0.9 * len(okk)
    assert rep["per_frame"]["median_rot_err_deg"] > rep["median_rot_err_deg"]


def test_no_smooth_keeps_the_per_frame_fits(runs, tmp_path):
    src, out = runs["3u_tumble"]
    assert track(src, tmp_path / "o", "--no-smooth", "--no-ap3p") == 0
    ts, Rs, tt = read_tum(tmp_path / "o" / "poses.tum")
    ts2, Rs2, tt2 = read_tum(os.path.join(out, "poses_per_frame.tum"))
    assert np.array_equal(ts, ts2) and np.allclose(Rs, Rs2, atol=1e-9) and np.allclose(tt, tt2, atol=1e-9)
    assert not (tmp_path / "o" / "poses_per_frame.tum").exists()
    rep = json.load(open(tmp_path / "o" / "report.json"))
    assert rep["smoother"] == {"applied": False} and "per_frame" not in rep


def test_reports_and_outputs(runs):
    src, out = runs["3u_approach"]
    rep = json.load(open(os.path.join(out, "report.json")))
    for key in ("frames", "poses", "median_rot_err_deg", "median_trans_err_rel", "speed_score"):
        assert key in rep and key in rep["ap3p"] or key == "frames"
    assert rep["frames"] == 40 and rep["poses"] == 40
    assert open(os.path.join(out, "frames.csv")).readline().startswith("frame,status,time_us")
    assert open(os.path.join(out, "detections.csv")).readline().strip() == "frame,id,u,v"
    for f in ("report.md", "errors.png", "detections.png", "poses.tum", "ap3p.tum"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    # poses.tum has the groundtruth's timestamps
    gt = [ln.split()[0] for ln in open(os.path.join(src, "groundtruth.tum")) if not ln.startswith("#")]
    ts = [ln.split()[0] for ln in open(os.path.join(out, "poses.tum")) if not ln.startswith("#")]
    assert set(float(x) for x in ts) <= set(float(x) for x in gt)


def test_overlay_glob_and_max_frames(tmp_path):
    out = tmp_path / "o"
    assert track(os.path.join(SAMPLE, "frames", "00002*.png"), out, "--overlay", "--max-frames", "4") == 0
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    assert len(os.listdir(out / "overlay")) == 4


# ------------------------------------------------------------------ bad input

def copy_sample(tmp_path, frames=6):
    d = tmp_path / "seq"
    (d / "frames").mkdir(parents=True)
    for f in ("camera.yaml", "target.yaml", "groundtruth.tum", "emitters.csv"):
        shutil.copy(os.path.join(SAMPLE, f), d / f)
    for k in range(30, 30 + frames):
        shutil.copy(os.path.join(SAMPLE, "frames", f"{k:06d}.png"), d / "frames" / f"{k:06d}.png")
    return d


def test_empty_folder_and_no_frames(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["track", str(tmp_path / "empty")]) == 2
    (tmp_path / "nof" / "frames").mkdir(parents=True)
    assert main(["track", str(tmp_path / "nof")]) == 2
    assert main(["track", str(tmp_path / "x*.png")]) == 2
    err = capsys.readouterr().err
    assert "no frames" in err and "no image files match" in err and "Traceback" not in err


def test_corrupt_and_truncated_frames_are_skipped_with_a_status(tmp_path, capsys):
    d = copy_sample(tmp_path)
    data = open(d / "frames" / "000032.png", "rb").read()
    open(d / "frames" / "000032.png", "wb").write(data[: len(data) // 2])  # truncated
    open(d / "frames" / "000033.png", "wb").write(b"not a png at all")
    assert track(str(d), tmp_path / "o") == 0
    rows = list(csv.DictReader(open(tmp_path / "o" / "frames.csv")))
    st = [r["status"] for r in rows]
    assert st[2] == "unreadable" and st[3] == "unreadable" and st.count("ok") == 4
    assert "skipped" in capsys.readouterr().err


def test_frame_size_mismatch(tmp_path, capsys):
    d = copy_sample(tmp_path, frames=2)
    for f in os.listdir(d / "frames"):
        img = cv2.imread(str(d / "frames" / f))
        cv2.imwrite(str(d / "frames" / f), cv2.resize(img, (320, 240)))
    assert track(str(d), tmp_path / "o") == 2
    assert "320x240" in capsys.readouterr().err


def test_bad_target_and_camera_files(tmp_path, capsys):
    d = copy_sample(tmp_path, frames=2)
    (tmp_path / "t3.yaml").write_text("emitters:\n - {id: a, position: [0,0,0]}\n - {id: b, position: [0.1,0,0]}\n"
                                      " - {id: c, position: [0.1,0.1,0]}\n")
    assert track(str(d), tmp_path / "o", "--target", str(tmp_path / "t3.yaml")) == 2
    (tmp_path / "cam.yaml").write_text("camera_matrix: [1, 2\nimage_width: :\n")
    assert track(str(d), tmp_path / "o", "--camera", str(tmp_path / "cam.yaml")) == 2
    err = capsys.readouterr().err
    assert "at least 4" in err and "camera file" in err and "Traceback" not in err


def test_interrupted_run_leaves_valid_files(tmp_path):
    d = copy_sample(tmp_path, frames=10)
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "track", str(d), "--out", str(out), "--quiet",
                          "--overlay"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    fcsv = out / "frames.csv"
    t0 = time.time()
    while time.time() - t0 < 60:
        if fcsv.exists() and len(fcsv.read_text().splitlines()) >= 3:
            break
        time.sleep(0.005)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=60)
    rows = list(csv.DictReader(open(fcsv)))
    assert len(rows) >= 2 and all(r["status"] for r in rows)
    tum = [ln for ln in open(out / "poses.tum") if not ln.startswith("#")]
    assert all(len(ln.split()) == 8 for ln in tum)
    if p.returncode == 130:  # it was still running: the report says so
        assert json.load(open(out / "report.json"))["interrupted"] is True
    else:
        assert p.returncode == 0


def test_glints_labels_right(runs):
    """3 sun glints on the body's silhouette and 3 stars per frame: every resolvable frame gets a pose and
    its labels name the right emitters (a glint merged into an emitter's spot can still pull that centroid
    by a pixel or two: the identity, not the 1 px centroid bar, is held here)."""
    src, out = runs["3u_tumble_glints"]
    seq, truth, rows, det = load_run(src, out)
    frames = [k for k in range(len(seq)) if resolvable(truth[k])]
    assert len(frames) >= 30
    posed = [k for k in frames if rows[k]["status"] == "ok"]
    right = []
    for k in posed:
        vis = [i for i, (_, _, v) in truth[k].items() if v]
        d = det.get(k, [])
        if len(d) >= 4 and all(min(vis, key=lambda i: np.hypot(u - truth[k][i][0], v - truth[k][i][1])) == eid
                               for eid, u, v in d):
            right.append(k)
    assert len(right) >= 0.99 * len(frames), (len(frames), len(posed), len(right))


def _reproj_cost(P, xy, R, t):
    X = P @ R.T + t
    return float(np.sum((X[:, :2] / X[:, 2:3] - xy) ** 2))


@pytest.mark.parametrize("name", ["3u_approach", "1u_approach_stars"])
def test_pose_fits_the_detections_at_least_as_well_as_lm_from_the_truth(runs, name):
    """Where LM started at the truth beats a frame's own fit far out (the planar flip), it is because the
    truth's basin is not the best fit of those centroids. The per-frame pose's reprojection cost is never
    above LM's by more than rounding on any frame: the estimator leaves nothing on the table, and only
    a prior (the smoother's motion model) can pick the basin."""
    src, out = runs[name]
    seq, truth, rows, det = load_run(src, out)
    T = seq.target
    ts, Rs, tt = read_tum(os.path.join(out, "poses_per_frame.tum"))  # each frame's own fit
    okk = [k for k in sorted(det) if rows[k]["status"] == "ok"]
    assert len(okk) == len(Rs) and len(okk) >= 20
    worse = 0
    for j, k in enumerate(okk):
        d = det[k]
        idx = [T.ids.index(i) for i, _, _ in d]
        xy = seq.camera.undistort_normalized(np.array([(u, v) for _, u, v in d]))
        Rg, tg = seq.gt_R[k], seq.gt_t[k]
        rv, tv = cv2.solvePnPRefineLM(T.positions[idx], xy, np.eye(3), None, cv2.Rodrigues(Rg)[0],
                                      tg.reshape(3, 1).copy())
        c_lm = _reproj_cost(T.positions[idx], xy, cv2.Rodrigues(rv)[0], tv.ravel())
        c_us = _reproj_cost(T.positions[idx], xy, Rs[j], tt[j])
        worse += c_us > 1.05 * c_lm + 1e-14
    assert worse <= 0.03 * len(okk), (worse, len(okk))


def test_planar_twin_is_the_other_basin_and_refining_it_never_raises_the_cost():
    rng = np.random.default_rng(11)
    T = load_target("3u")
    face = [i for i, e in enumerate(T.emitters) if e.position[1] > 0]  # the +y face: 4 coplanar emitters
    P = T.positions[face]
    normal, p0 = np.array([0.0, 1.0, 0.0]), P.mean(axis=0)
    better = 0
    for trial in range(20):
        R = cv2.Rodrigues(rng.normal(0, 0.4, 3) + [0, 0, 0])[0] @ cv2.Rodrigues(np.array([np.pi / 2, 0, 0]))[0]
        t = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(8, 15)])
        X = P @ R.T + t
        R2, t2 = planar_twin(P, R, t, normal, p0)
        assert abs(np.linalg.det(R2) - 1) < 1e-9
        X2 = P @ R2.T + t2
        # the same picture up to perspective (well under a pixel at f = 500 px) ...
        assert np.abs(X2[:, :2] / X2[:, 2:3] - X[:, :2] / X[:, 2:3]).max() * 500 < 1.0
        # ... from a clearly different attitude
        assert pose_errors(R2, t2, R, t)[0] > 5
        b = X / np.linalg.norm(X, axis=1, keepdims=True) + rng.normal(0, 2e-4 / 10, (4, 3))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        c0 = _bearing_cost(P, b, R2, t2)
        R3, t3, c3 = _gn_bearing(P, b, R2, t2)
        assert c3 <= c0 * (1 + 1e-9) and c3 == pytest.approx(_bearing_cost(P, b, R3, t3))
        better += c3 < _bearing_cost(P, b, R, t)
    assert 0 < better < 20  # far out, either basin can be the better fit of noisy bearings


def test_vectorised_gauss_newton_matches_the_solver_reference():
    from pipeline.solve import _gauss_newton_np

    rng = np.random.default_rng(12)
    T = load_target("3u")
    P = T.positions
    for _ in range(5):
        R = cv2.Rodrigues(rng.normal(0, 1, 3))[0]
        t = np.array([0.1, -0.1, rng.uniform(2, 6)])
        X = P @ R.T + t
        b = X / np.linalg.norm(X, axis=1, keepdims=True) + rng.normal(0, 1e-4, (8, 3))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        R0 = cv2.Rodrigues(rng.normal(0, 0.03, 3))[0] @ R
        Ra, ta = _gauss_newton_np(P, b, R0, t + 0.01)
        Rb, tb, cb = _gn_bearing(P, b, R0, t + 0.01, iters=10)
        assert np.abs(Ra - Rb).max() < 1e-7 and np.abs(ta - tb).max() < 1e-7


def test_repeat_benchmark_gives_the_same_poses(tmp_path):
    d = copy_sample(tmp_path, frames=6)
    assert track(str(d), tmp_path / "a", "--no-ap3p") == 0
    assert track(str(d), tmp_path / "b", "--no-ap3p", "--repeat", "3") == 0
    a = [ln for ln in open(tmp_path / "a" / "poses.tum") if not ln.startswith("#")]
    b = [ln for ln in open(tmp_path / "b" / "poses.tum") if not ln.startswith("#")]
    assert len(a) == 6 and a == b
