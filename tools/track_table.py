#!/usr/bin/env python3
"""The README's tracking table: the shipped sample and the three sequences tests/test_track.py renders
(same options, same seeds), tracked with the defaults, against AP3P and LM started at the truth.

    python3 tools/track_table.py [--work DIR]

Prints a markdown table: poses on resolvable frames, labels right, median rotation error (deg) and
translation error / range for the smoothed poses, each frame's own fit, OpenCV AP3P on the same
labelled points and Levenberg-Marquardt from the truth on the same detections.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

from test_track import LIGHT, SAMPLE, _errors, coloured_target, labels_right, load_run, resolvable, track  # noqa: E402

SEQUENCES = {  # name: (target, trajectory, frames, seed, extra render options), as in tests/test_track.py
    "3U tumble": ("3u", "tumble", 60, 5, ["--range", "4"]),
    "1U approach 8 -> 1 m, 3 stars": ("1u", "approach", 40, 5, ["--range-start", "8", "--range-end", "1",
                                                                "--stars", "3"]),
    "1U tumble, 3 stars": ("1u", "tumble", 60, 5, ["--range", "3", "--stars", "3"]),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", help="folder for the rendered sequences and track outputs (default: a temp dir)")
    a = ap.parse_args()
    work = a.work or tempfile.mkdtemp(prefix="track_table_")
    os.makedirs(work, exist_ok=True)
    for n in ("1u", "3u"):
        coloured_target(n, os.path.join(work, f"{n}.yaml"))
    srcs = {"sample: 3U approach 15 -> 1 m": SAMPLE}
    procs = []
    for name, (tg, traj, n, seed, extra) in SEQUENCES.items():
        d = os.path.join(work, f"{tg}_{traj}_seed{seed}")
        srcs[name] = d
        if os.path.exists(os.path.join(d, "groundtruth.tum")):
            continue
        cmd = [sys.executable, "-m", "pipeline.cli", "render", d, "--target", os.path.join(work, f"{tg}.yaml"),
               "--camera", "lowcost640", "--size", "640x480", "--trajectory", traj, "--frames", str(n),
               "--seed", str(seed), "--rate-deg", "20", "--quiet", *LIGHT, *extra]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL))
    if any(p.wait() for p in procs):
        print("rendering failed", file=sys.stderr)
        return 1
    print("| sequence | poses | labels right | rotation, deg: ours / each frame / AP3P / LM "
          "| translation / range: ours / each frame / AP3P / LM |")
    print("|---|---|---|---|---|")
    for name, src in srcs.items():
        out = os.path.join(work, "out_" + os.path.basename(src.rstrip("/")))
        with open(os.devnull, "w") as null:
            old, sys.stdout = sys.stdout, null
            try:
                track(src, out)
            finally:
                sys.stdout = old
        seq, truth, rows, det = load_run(src, out)
        frames = [k for k in range(len(seq)) if resolvable(truth[k])]
        posed = [k for k in frames if rows[k]["status"] == "ok"]
        right = [k for k in posed if labels_right(truth[k], det.get(k, []))]
        ours, ap3p, lm, _ = _errors(src, out)
        mine = _errors(src, out, prefix="frame_")[0]
        rot = " / ".join(f"{v:.3g}" for v in (ours[0], mine[0], ap3p[0], lm[0]))
        tr = " / ".join(f"{v:.2g}" for v in (ours[1], mine[1], ap3p[1], lm[1]))
        print(f"| {name} | {len(posed)}/{len(frames)} | {len(right)}/{len(frames)} | {rot} | {tr} |")
    print(f"(outputs in {work})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
