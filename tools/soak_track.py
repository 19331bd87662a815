#!/usr/bin/env python3
"""Soak run: ``orthopose track`` over a long sequence with resident memory sampled along the way.

    python3 tools/soak_track.py --frames 20000 [--source SEQ] [--size 160x120] [--work DIR]

Without --source, renders a short small sequence (``orthopose render``, 3U target,
lowcost640 camera scaled to --size, 120 frames approaching from 6 to 2 m) once; the long sequence is that one re-read in a loop
(``frames/NNNNNN.png`` symlinks cycling over the rendered frames, its camera and
target, no ground truth, since the loop jumps back every cycle).  Then runs
``orthopose track`` on it as a child process and samples its VmRSS every
--interval seconds.

Prints frames processed, RSS after warm-up (at frame --warmup * frames, from the
progress of the flushed frames.csv), RSS at the end of the frame loop (before the
final report and plots, which peak higher), and the least-squares slope of RSS
over the loop (MB per 1000 frames); writes the samples to WORK/rss.csv.  Exit status 1 if
the RSS grew by more than --max-growth-mb after warm-up or track failed.
"""
from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile
import time


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def make_loop(src: str, dst: str, frames: int) -> None:
    """dst/frames/NNNNNN.png symlinks cycling over src/frames, plus src's camera and target."""
    os.makedirs(os.path.join(dst, "frames"), exist_ok=True)
    names = sorted(f for f in os.listdir(os.path.join(src, "frames")) if f.lower().endswith((".png", ".tif", ".tiff")))
    if not names:
        raise SystemExit(f"{src}/frames has no PNG/TIFF frames")
    for fn in ("camera.yaml", "target.yaml"):
        shutil.copy(os.path.join(src, fn), os.path.join(dst, fn))
    ext = os.path.splitext(names[0])[1]
    for i in range(frames):
        link = os.path.join(dst, "frames", f"{i:06d}{ext}")
        if not os.path.lexists(link):
            os.symlink(os.path.abspath(os.path.join(src, "frames", names[i % len(names)])), link)


def run_soak(source: str | None, frames: int, size: str, work: str, interval: float, warmup: float,
             quiet: bool = False) -> dict:
    os.makedirs(work, exist_ok=True)
    if source is None:
        source = os.path.join(work, "rendered")
        if not os.path.isdir(os.path.join(source, "frames")):
            subprocess.run([sys.executable, "-m", "pipeline.cli", "render", source, "--target", "3u", "--camera",
                            "lowcost640", "--size", size, "--frames", "120", "--trajectory", "approach",
                            "--range-start", "6", "--range-end", "2", "--seed", "3", "--quiet"], check=True)
    loop = os.path.join(work, f"loop{frames}")
    make_loop(source, loop, frames)
    out = os.path.join(work, "track")
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.time()
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "track", loop, "--out", out, "--quiet", "--no-ap3p"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples = []  # (seconds, rss MB, frames written to frames.csv so far)
    fcsv = os.path.join(out, "frames.csv")
    seen_lines, pos = 0, 0
    while proc.poll() is None:
        r = rss_mb(proc.pid)
        try:  # frames.csv is flushed after every frame: count the new lines
            with open(fcsv, "rb") as fh:
                fh.seek(pos)
                chunk = fh.read()
                pos += len(chunk)
                seen_lines += chunk.count(b"\n")
        except OSError:
            pass
        if r is not None:
            samples.append((time.time() - t0, r, max(0, seen_lines - 1)))
        time.sleep(interval)
    stdout, stderr = proc.communicate()
    elapsed = time.time() - t0
    done = posed = 0
    if os.path.exists(fcsv):
        with open(fcsv) as fh:
            rows = list(csv.DictReader(fh))
        done = len(rows)
        posed = sum(1 for r in rows if not str(r.get("status", "")).startswith("no_"))
    with open(os.path.join(work, "rss.csv"), "w") as fh:
        fh.write("seconds,rss_mb,frames_done\n")
        for s, r, f in samples:
            fh.write(f"{s:.2f},{r:.2f},{f}\n")
    res = {"frames_requested": frames, "frames_processed": done, "frames_with_pose": posed,
           "returncode": proc.returncode, "seconds": elapsed, "samples": len(samples), "stderr_tail": stderr[-2000:]}
    # the frame loop only: from the warm-up frame to the last sample before the final report/plots
    first = max(1, int(warmup * frames))
    loop_s = [x for x in samples if first <= x[2] < frames]
    if samples:
        res["rss_peak_mb"] = max(x[1] for x in samples)  # includes the report and plots at the end
    if len(loop_s) >= 2:
        res.update(warmup_frame=loop_s[0][2], rss_after_warmup_mb=loop_s[0][1], last_frame=loop_s[-1][2],
                   rss_end_of_loop_mb=loop_s[-1][1], growth_after_warmup_mb=max(x[1] for x in loop_s) - loop_s[0][1])
        n = len(loop_s)
        mf = sum(x[2] for x in loop_s) / n
        mr = sum(x[1] for x in loop_s) / n
        sff = sum((x[2] - mf) ** 2 for x in loop_s)
        if sff > 0:
            res["slope_mb_per_1000_frames"] = 1000 * sum((x[2] - mf) * (x[1] - mr) for x in loop_s) / sff
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--source", help="sequence folder to loop over (default: render a small one)")
    ap.add_argument("--size", default="320x240", help="frame size of the rendered source (default 320x240)")
    ap.add_argument("--work", help="working folder (default: a temporary one, removed afterwards)")
    ap.add_argument("--interval", type=float, default=1.0, help="RSS sampling interval, seconds")
    ap.add_argument("--warmup", type=float, default=0.1, help="fraction of the run counted as warm-up")
    ap.add_argument("--max-growth-mb", type=float, default=8.0)
    args = ap.parse_args(argv)
    work = args.work or tempfile.mkdtemp(prefix="orthopose-soak-")
    try:
        res = run_soak(args.source, args.frames, args.size, work, args.interval, args.warmup)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    for k, v in res.items():
        if k != "stderr_tail":
            print(f"{k}: {v:.2f}" if isinstance(v, float) else f"{k}: {v}")
    bad = res["returncode"] != 0 or res.get("growth_after_warmup_mb", float("inf")) > args.max_growth_mb
    if res["returncode"] != 0:
        print(res["stderr_tail"], file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
