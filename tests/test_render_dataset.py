"""`orthopose render` as a user runs it: files, determinism, --jobs/--resume/--shard, bad input."""
import csv
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

SMALL = ["--camera", "lowcost640", "--size", "160x120", "--trajectory", "tumble", "--range", "1.5",
         "--stars", "20", "--glints", "2", "-q"]


def run(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "render", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=timeout)


def digests(folder):
    d = os.path.join(folder, "frames")
    return {f: hashlib.sha256(open(os.path.join(d, f), "rb").read()).hexdigest()
            for f in sorted(os.listdir(d)) if f.endswith(".png")}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "seq"
    r = run(out, "--frames", 8, "--seed", 5, *SMALL)
    assert r.returncode == 0, r.stderr
    return out


def test_sequence_folder_contents(reference):
    from pipeline.camera import load_camera
    from pipeline.target import load_target
    from pipeline.tum import read_tum

    files = sorted(os.listdir(reference))
    for f in ("camera.yaml", "target.yaml", "groundtruth.tum", "emitters.csv", "render.json", "frames"):
        assert f in files
    assert list(digests(reference)) == [f"{k:06d}.png" for k in range(8)]
    cam = load_camera(reference / "camera.yaml")
    assert cam.size == (160, 120)
    img = cv2.imread(str(reference / "frames" / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (120, 160) and img.dtype == np.uint8  # 3U presets carry no colour: mono
    ts, R, t = read_tum(reference / "groundtruth.tum")
    assert np.allclose(ts, np.arange(8) / 10.0)
    assert np.all(t[:, 2] > 0)
    rows = list(csv.DictReader(open(reference / "emitters.csv")))
    assert len(rows) == 8 * len(load_target(reference / "target.yaml"))
    assert set(rows[0]) == {"frame", "id", "u", "v", "visible"}


def test_same_seed_same_bytes_and_other_seed_differs(reference, tmp_path):
    r = run(tmp_path / "a", "--frames", 8, "--seed", 5, *SMALL)
    assert r.returncode == 0, r.stderr
    assert digests(tmp_path / "a") == digests(reference)
    r = run(tmp_path / "b", "--frames", 2, "--seed", 6, *SMALL)
    assert r.returncode == 0, r.stderr
    assert digests(tmp_path / "b")["000000.png"] != digests(reference)["000000.png"]


def test_jobs_two_gives_the_same_frames(reference, tmp_path):
    r = run(tmp_path / "j2", "--frames", 8, "--seed", 5, "--jobs", 2, *SMALL)
    assert r.returncode == 0, r.stderr
    assert digests(tmp_path / "j2") == digests(reference)


def test_two_shards_merge_to_one_run(reference, tmp_path):
    for k in (1, 2):
        r = run(tmp_path / f"s{k}", "--frames", 8, "--seed", 5, "--shard", f"{k}/2", *SMALL)
        assert r.returncode == 0, r.stderr
    a, b = digests(tmp_path / "s1"), digests(tmp_path / "s2")
    assert set(a).isdisjoint(b) and len(a) + len(b) == 8
    assert {**a, **b} == digests(reference)


def test_resume_after_damage_and_after_a_kill(reference, tmp_path):
    out = tmp_path / "res"
    shutil.copytree(reference, out)
    fr = out / "frames"
    os.remove(fr / "000002.png")
    with open(fr / "000005.png", "r+b") as fh:  # a frame cut short
        fh.truncate(100)
    keep = os.stat(fr / "000000.png").st_mtime_ns
    r = run(out, "--frames", 8, "--seed", 5, "--resume", *SMALL)
    assert r.returncode == 0, r.stderr
    assert "2 frames rendered, 6 already complete" in r.stdout
    assert os.stat(fr / "000000.png").st_mtime_ns == keep
    assert digests(out) == digests(reference)

    # a real kill in the middle of a run, then --resume: same frames as an uninterrupted run
    full, out2 = tmp_path / "full", tmp_path / "kill"
    r = run(full, "--frames", 30, "--seed", 5, *SMALL)
    assert r.returncode == 0, r.stderr
    args = [sys.executable, "-m", "pipeline.cli", "render", str(out2), "--frames", "30", "--seed", "5", *SMALL]
    p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while time.time() - t0 < 120 and p.poll() is None:
        if os.path.isdir(out2 / "frames") and len(os.listdir(out2 / "frames")) >= 3:
            break
        time.sleep(0.005)
    killed = p.poll() is None
    if killed:
        p.send_signal(signal.SIGKILL)
    p.wait()
    if killed:
        assert len(digests(out2)) < 30
    r = run(out2, "--frames", 30, "--seed", 5, "--resume", *SMALL)
    assert r.returncode == 0, r.stderr
    assert digests(out2) == digests(full)
    assert sorted(os.listdir(out2 / "frames")) == [f"{k:06d}.png" for k in range(30)]  # no temporaries left


def test_resume_refuses_different_options(reference, tmp_path):
    out = tmp_path / "diff"
    shutil.copytree(reference, out)
    before = digests(out)
    r = run(out, "--frames", 8, "--seed", 6, "--resume", *SMALL)
    assert r.returncode == 2 and "different options" in r.stderr and "seed" in r.stderr
    assert digests(out) == before


def test_rgb_output_with_colour_codes(tmp_path):
    tgt = tmp_path / "t.yaml"
    tgt.write_text("name: col\nbody: {box: [0.1, 0.1, 0.1]}\nemitters:\n"
                   "  - {id: r, position: [0.05, 0.05, 0.05], colour: [1, 0, 0]}\n"
                   "  - {id: g, position: [-0.05, 0.05, 0.05], colour: [0, 1, 0]}\n"
                   "  - {id: b, position: [0.05, -0.05, 0.05], colour: [0, 0, 1], blink: '10'}\n")
    r = run(tmp_path / "c", "--target", tgt, "--frames", 2, "--camera", "pinhole640", "--size", "160x120",
            "--trajectory", "tumble", "--range", "1", "--noise", 0, "--full-well", 0, "-q")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(tmp_path / "c" / "emitters.csv")))
    for k in (0, 1):
        bgr = cv2.imread(str(tmp_path / "c" / "frames" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert bgr.shape == (120, 160, 3)
        for row in rows:
            if int(row["frame"]) != k or row["id"] == "b" and k == 1:
                continue
            if not int(row["visible"]):
                continue
            u, v = int(round(float(row["u"]))), int(round(float(row["v"])))
            b, g, r_ = bgr[v, u].astype(int)
            want = {"r": r_, "g": g, "b": b}[row["id"]]
            assert want > 100 and want > 2 * min(b, g, r_) + 50, (row, bgr[v, u])
    blink = {int(r["frame"]): int(r["visible"]) for r in rows if r["id"] == "b"}
    assert blink[1] == 0  # blink code "10": off in odd frames


BAD = [
    (["--target", "nosuch.yaml"], "neither a preset"),
    (["--camera", "nosuchcam"], "neither a preset"),
    (["--frames", "0"], "--frames"),
    (["--trajectory", "approach", "--range-end", "0"], "through the target"),
    (["--trajectory", "approach", "--range-start", "-5", "--range-end", "-1"], "behind the camera"),
    (["--shard", "3/2"], "shard"),
    (["--size", "12"], "WxH"),
]


@pytest.mark.parametrize("extra,msg", BAD)
def test_bad_input_exits_nonzero_with_a_message(tmp_path, extra, msg):
    r = run(tmp_path / "bad", "--size", "160x120", "--frames", "2", *extra)
    assert r.returncode != 0
    assert msg in r.stderr
    assert "Traceback" not in r.stderr


def test_malformed_yaml_and_unwritable_folder_and_no_opengl(tmp_path, reference):
    bad = tmp_path / "bad.yaml"
    bad.write_text("emitters: [unclosed\n")
    r = run(tmp_path / "o", "--target", bad, "--frames", 1)
    assert r.returncode == 2 and "not valid YAML" in r.stderr
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = run(blocker / "sub", "--frames", 1, "--size", "160x120")
    assert r.returncode == 2 and "cannot write" in r.stderr and "Traceback" not in r.stderr
    # no usable OpenGL: clear message, frames already complete kept
    out = tmp_path / "gl"
    shutil.copytree(reference, out)
    before = digests(out)
    env = dict(os.environ, PYOPENGL_PLATFORM="nosuchplatform")
    r = run(out, "--frames", 8, "--seed", 5, "--resume", *SMALL, env=env)
    assert r.returncode == 2 and "OpenGL" in r.stderr and "install" in r.stderr and "Traceback" not in r.stderr
    assert digests(out) == before


def test_trajectory_from_a_tum_file(reference, tmp_path):
    """Re-rendering a sequence's own groundtruth.tum (12 significant digits) gives the same poses,
    emitter pixels to 1e-6 px and the same images (to a DN where a value sits on a rounding edge)."""
    r = run(tmp_path / "re", "--trajectory", reference / "groundtruth.tum", "--seed", 5, "--camera", "lowcost640",
            "--size", "160x120", "--stars", "20", "--glints", "2", "-q")
    assert r.returncode == 0, r.stderr
    assert open(tmp_path / "re" / "groundtruth.tum").read() == open(reference / "groundtruth.tum").read()
    a = list(csv.DictReader(open(tmp_path / "re" / "emitters.csv")))
    b = list(csv.DictReader(open(reference / "emitters.csv")))
    assert [(x["frame"], x["id"], x["visible"]) for x in a] == [(x["frame"], x["id"], x["visible"]) for x in b]
    assert max(abs(float(x[c]) - float(y[c])) for x, y in zip(a, b) for c in "uv") < 1e-6
    for f in digests(reference):
        i1 = cv2.imread(str(tmp_path / "re" / "frames" / f), cv2.IMREAD_UNCHANGED).astype(int)
        i2 = cv2.imread(str(reference / "frames" / f), cv2.IMREAD_UNCHANGED).astype(int)
        assert np.abs(i1 - i2).max() <= 1 and (i1 != i2).mean() < 0.01
