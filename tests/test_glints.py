"""Labelling with false blobs, end to end: ``orthopose render`` (the real renderer, fixed seeds) puts 3 sun
glints a frame on the body's silhouette (0.3-1x an emitter's brightness, white), often right on top of an
emitter, and ``orthopose track`` must still name the emitters right on >= 99 % of the frames with >= 4
visible emitters at least 4 px apart (issue #7).  The truth is the renderer's emitters.csv; a label is
right when the nearest visible true emitter is the one named (the identity; a glint merged into a spot may
pull its centroid, which is held elsewhere).  Without identity codes the 1U box is symmetric: a frame may
then be 'ambiguous', but never a plain 'ok' with wrong labels.
"""
import os
import subprocess
import sys

import numpy as np
import pytest

from test_track import LIGHT, ROOT, coloured_target, load_run, resolvable, track

SPECS = {
    # name: (target, seed, extra render options); 1U approach 8 -> 1 m, where glints land on emitters most
    "glints_s2": ("rgb", 2, ["--glints", "3"]),
    "glints_stars_s3": ("rgb", 3, ["--glints", "3", "--stars", "3"]),
    "mono_glints_s2": ("1u", 2, ["--glints", "3"]),
}


@pytest.fixture(scope="module")
def glint_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("glints")
    coloured_target("1u", base / "1u.yaml")
    procs = []
    for name, (tg, seed, extra) in SPECS.items():
        target = str(base / "1u.yaml") if tg == "rgb" else tg
        cmd = [sys.executable, "-m", "pipeline.cli", "render", str(base / name), "--target", target,
               "--camera", "lowcost640", "--size", "640x480", "--trajectory", "approach", "--frames", "40",
               "--range-start", "8", "--range-end", "1", "--seed", str(seed), "--rate-deg", "20", "--quiet",
               *LIGHT, *extra]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
    for p in procs:
        _, err = p.communicate()
        assert p.returncode == 0, err.decode()
    out = {}
    for name in SPECS:
        o = base / ("track_" + name)
        assert track(str(base / name), o, "--no-ap3p") == 0
        out[name] = (str(base / name), str(o))
    return out


def identity_right(tr: dict, dets) -> bool:
    vis = [i for i, (_, _, v) in tr.items() if v]
    return len(dets) >= 4 and all(
        min(vis, key=lambda i: np.hypot(u - tr[i][0], v - tr[i][1])) == eid for eid, u, v in dets)


@pytest.mark.parametrize("name", ["glints_s2", "glints_stars_s3"])
def test_coloured_1u_approach_with_glints_labels_right(glint_runs, name):
    src, out = glint_runs[name]
    seq, truth, rows, det = load_run(src, out)
    frames = [k for k in range(len(seq)) if resolvable(truth[k])]
    assert len(frames) >= 30
    right = [k for k in frames if rows[k]["status"] == "ok" and identity_right(truth[k], det.get(k, []))]
    wrong = [k for k in frames if rows[k]["status"] == "ok" and k not in right]
    assert not wrong, wrong
    assert len(right) >= 0.99 * len(frames), (len(frames), len(right),
                                             [(k, rows[k]["status"]) for k in frames if k not in right])


def test_mono_1u_with_glints_never_claims_wrong_labels(glint_runs):
    """No codes: the frames get poses marked 'ambiguous' (right up to the box's symmetry), never 'ok' with
    labels that are wrong."""
    src, out = glint_runs["mono_glints_s2"]
    seq, truth, rows, det = load_run(src, out)
    frames = [k for k in range(len(seq)) if resolvable(truth[k])]
    posed = [k for k in frames if rows[k]["status"] in ("ok", "ambiguous")]
    assert len(posed) >= 0.8 * len(frames), (len(frames), len(posed))
    assert all(rows[k]["status"] == "ambiguous" or identity_right(truth[k], det.get(k, [])) for k in posed)
