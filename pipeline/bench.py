"""``orthopose bench``: the thesis's tables re-measured in compiled code, beside OpenCV.

Four parts, all in one run (``--only`` picks some):

``accuracy``
    Tables 2 and 3 of the thesis (ch. III.B protocol, :mod:`pipeline.protocol`):
    worst-corner error of every Kneip variant for u = 1 and u = 3, and of
    ``cv2.solveP3P`` (AP3P, P3P) on the trials whose three points lie in front
    of the camera (OpenCV takes image points, so it cannot see the others).
``time``
    Tables 7 to 10: ns per solve of the four P3P variants and of general and
    tailored OLAE, timed inside C (``pipeline._core.bench_*``: a monotonic clock
    around the C loop), solvers alternated round by round as in ch. IV.F;
    one problem repeated, 100 distinct problems, and a batch of distinct
    problems; per-call cost from Python; OpenCV (and PoseLib if installed).
``noise``
    The open question of ch. V.H: with noisy pixels on a named camera, how good
    is P3P + fourth-point disambiguation, P3P + OLAE, and P3P + OLAE +
    Gauss-Newton, beside OpenCV's AP3P, IPPE_SQUARE, SQPNP and ITERATIVE; errors
    in the ESA pose-challenge terms (SPEED score).
``pose``
    The pose stage end to end: ``estimate_pose`` on 4 and on 7 visible
    emitters, ns per frame in batch and per call, beside ``cv2.solvePnP``.

Everything measured goes to ``report.json`` (with machine and library
versions and the seed); ``report.md`` and PNG plots beside it.
"""
from __future__ import annotations

import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import UserError

PARTS = ("accuracy", "time", "noise", "pose")

# --------------------------------------------------------------------------- the thesis's numbers

#: Tables 2 and 3 (MATLAB, 1e5 trials; worst corner-distance error, side 1)
THESIS_ACCURACY = {
    1: {"kneip": {"median": 4.49e-12, "mean": 4.95e-7, "max": 0.0110},
        "hafer": {"median": 9.15e-12, "mean": 0.0039, "max": 62.60},
        "linnainmaa (99,998 trials)": {"median": 4.04e-11, "mean": 0.0223, "max": 1.69e3}},
    3: {"kneip": {"median": 3.35e-12, "mean": 8.74e-5, "max": 2.6366},
        "hafer": {"median": 3.65e-12, "mean": 0.0193, "max": 1.40e3},
        "linnainmaa (99,999 trials)": {"median": 1.03e-11, "mean": 0.0182, "max": 1.07e3}},
}

#: Tables 7 to 10 (MATLAB cputime, ms per solve, and % reduction)
THESIS_TIME = {
    "table7": {3: {"kneip": 1.02, "kneip_normalized": 0.93, "kneip_orthogonal": 0.54,
                   "reduction_normalized_pct": 7.2, "reduction_tailored_pct": 42.0},
               1: {"kneip": 1.03, "kneip_normalized": 0.95, "kneip_square": 0.54,
                   "reduction_normalized_pct": 6.9, "reduction_tailored_pct": 42.4}},
    "table8": {3: {"kneip_normalized": 0.94, "kneip_orthogonal": 0.54, "reduction_tailored_pct": 42.4}},
    "table9": {3: {"olae": 0.126, "olae_tailored": 0.115, "reduction_pct": 9.1},
               1: {"olae": 0.125, "olae_tailored": 0.112, "reduction_pct": 10.9}},
    "table10": {3: {"olae": 0.125, "olae_tailored": 0.114, "reduction_pct": 8.8}},
}

#: targets from the solver-core issue (#2)
TARGETS = {"orthogonal_over_kneip_max": 0.5, "orthogonal_ns_max": 150.0,
           "olae_tailored_over_general_max": 0.9,
           "estimate_pose_4_batch_ns_max": 400.0, "estimate_pose_call_ns_max": 5000.0}

P3P_VARIANTS = ("kneip", "kneip_normalized", "kneip_orthogonal", "kneip_square")
P3P_CODES = {"kneip": 0, "kneip_normalized": 1, "kneip_orthogonal": 2, "kneip_square": 3}
#: the thesis's own two solvers, written as it describes them (pipeline/core/thesis/kneip2011.c):
#: Kneip 2011 unmodified, and the tailored orthogonal solver with its per-call N, or with N = I
THESIS_SOLVERS = {"kneip_2011": 4, "orthogonal_2011": 5, "orthogonal_2011, N = I": 6}
#: the same three as _core.p3p_2011's variant numbers (the bench codes less 4)
THESIS_SOLVER_VARIANT = {name: code - THESIS_SOLVERS["kneip_2011"] for name, code in THESIS_SOLVERS.items()}


# --------------------------------------------------------------------------- configuration

@dataclass
class Config:
    trials: int = 100_000
    seed: int = 0
    quick: bool = False
    camera: str = "mv1280"
    rounds: int = 10            # alternation rounds (ch. IV.F: ten)
    p3p_reps_one: int = 100_000  # one problem repeated (thesis: 1e4; ours is ~1000x faster)
    p3p_reps_many: int = 10_000  # each of 100 problems (thesis: 1e4)
    olae_reps_one: int = 100_000  # thesis: 1e5
    olae_reps_many: int = 10_000  # thesis: 1e5 (cut to keep the run short; the loop is in C)
    batch: int = 100_000         # distinct problems, each solved once
    py_calls: int = 20_000       # per-call timing from Python
    cv_calls: int = 2_000        # per-call timing of OpenCV
    cv_trials: int | None = None  # OpenCV accuracy trials (default: all)
    sigmas: tuple = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
    ranges: tuple = (0.3, 1.0, 3.0, 10.0, 30.0, 50.0)
    noise_targets: tuple = ("1u", "3u")
    attitudes: int = 100
    headline_range: float = 10.0
    headline_sigma: float = 0.5
    pose_frames: int = 10_000
    pose_calls: int = 2_000
    progress: bool = True
    extra: dict = field(default_factory=dict)

    @classmethod
    def make(cls, quick: bool, trials: int | None, seed: int, camera: str, progress: bool) -> "Config":
        if not quick:
            c = cls(seed=seed, camera=camera, progress=progress)
            if trials is not None:
                c.trials = trials
            return c
        return cls(trials=trials if trials is not None else 2_000, seed=seed, quick=True, camera=camera,
                   rounds=3, p3p_reps_one=2_000, p3p_reps_many=100, olae_reps_one=2_000, olae_reps_many=100,
                   batch=2_000, py_calls=300, cv_calls=100, sigmas=(0.1, 1.0), ranges=(1.0, 10.0),
                   attitudes=4, pose_frames=200, pose_calls=100, progress=progress,
                   headline_range=10.0, headline_sigma=1.0)


class Progress:
    """One tqdm bar over the whole run, advanced in weighted steps."""

    def __init__(self, total: float, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=float(total), desc="bench", file=sys.stderr,
                            bar_format="{l_bar}{bar}| [{elapsed}<{remaining}]", dynamic_ncols=True)

    def step(self, desc: str, weight: float = 1.0):
        if self.bar is not None:
            self.bar.set_description_str(f"bench: {desc}")
            self.bar.update(float(weight))

    def set(self, desc: str):
        if self.bar is not None:
            self.bar.set_description_str(f"bench: {desc}")

    def close(self):
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- small helpers

def _stats(err: np.ndarray, miss_tol: float = 1e-6) -> dict:
    """Misses, median, mean, 99.9th percentile and max of a worst-corner error array.

    A trial with no candidate at all (error ``inf``) counts as a miss and is
    kept in every statistic (so mean/max become inf), as a failure should.
    """
    err = np.asarray(err, dtype=float)
    if err.size == 0:
        return {"trials": 0, "misses": 0, "no_solution": 0, "median": math.nan, "mean": math.nan,
                "p999": math.nan, "max": math.nan}
    return {
        "trials": int(err.size),
        "misses": int(np.count_nonzero(~(err <= miss_tol))),
        "no_solution": int(np.count_nonzero(~np.isfinite(err))),
        "median": float(np.median(err)),
        "mean": float(np.mean(err)),
        "p999": float(np.percentile(err, 99.9)),
        "max": float(np.max(err)),
    }


def _rotation_angle(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Angle (rad) of R_est R_true^T, accurate for tiny angles: 2 asin(|dR|_F / (2 sqrt 2))."""
    d = np.linalg.norm(np.asarray(R_est) - np.asarray(R_true), axis=(-2, -1))
    return 2.0 * np.arcsin(np.clip(d / (2.0 * math.sqrt(2.0)), 0.0, 1.0))


def speed_terms(R_est, t_est, R_true, t_true) -> dict:
    """ESA pose-challenge terms per estimate.

    ``rot_rad = 2 acos(|<q_est, q_true>|)`` (the angle of ``R_est R_true^T``),
    ``pos = |t_true - t_est| / |t_true|`` and ``speed = rot_rad + pos`` (the
    SPEED score of the 2019 Kelvins challenge: rotation in radians).  The 2021
    SPEED+ score also zeroes rotation errors below 0.169 deg and position
    errors below 2.173e-3 (the ground truth's precision): ``speed_plus``.
    """
    rot = _rotation_angle(R_est, R_true)
    pos = np.linalg.norm(np.asarray(t_est) - t_true, axis=-1) / np.linalg.norm(t_true, axis=-1)
    rot_p = np.where(rot < math.radians(0.169), 0.0, rot)
    pos_p = np.where(pos < 2.173e-3, 0.0, pos)
    return {"rot_rad": rot, "rot_deg": np.degrees(rot), "pos": pos, "speed": rot + pos,
            "speed_plus": rot_p + pos_p}


def _fmt(v, spec=".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if not np.isfinite(v):
        return str(v)
    return format(float(v), spec)


def _table(headers, rows) -> str:
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    w = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    line = lambda r: "  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(r))
    out = [line(cells[0]), "  ".join("-" * x for x in w)]
    out += [line(r) for r in cells[1:]]
    return "\n".join(out)


def _md_table(headers, rows) -> str:
    out = ["| " + " | ".join(str(h) for h in headers) + " |",
           "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _pct_reduction(base: float, new: float) -> float:
    return 100.0 * (base - new) / base if base and np.isfinite(base) and np.isfinite(new) else math.nan


def _per_call_ns(fn, calls: int) -> float:
    """Median over 5 blocks of the mean wall time of ``fn()`` from Python, ns."""
    fn()  # warm up
    block = max(1, calls // 5)
    per = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for _ in range(block):
            fn()
        per.append((time.perf_counter_ns() - t0) / block)
    return float(np.median(per))


def machine_info() -> dict:
    info = {"platform": platform.platform(), "machine": platform.machine(), "python": sys.version.split()[0],
            "cores": os.cpu_count()}
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info["cpu"] = cpu
    try:
        info["loadavg_at_start"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        info["lscpu"] = [ln for ln in lscpu.splitlines()
                         if ln.split(":")[0].strip() in ("Architecture", "CPU(s)", "Vendor ID", "Model name",
                                                         "CPU family", "Model", "Thread(s) per core",
                                                         "Core(s) per socket", "Socket(s)", "CPU max MHz",
                                                         "BogoMIPS", "Hypervisor vendor", "L1d cache",
                                                         "L2 cache", "L3 cache")]
    except Exception:  # lscpu missing: /proc/cpuinfo above is enough
        pass
    versions = {"numpy": np.__version__}
    for mod, attr in (("cv2", "__version__"), ("matplotlib", "__version__"), ("tqdm", "__version__"),
                      ("poselib", "__version__")):
        try:
            m = __import__(mod)
            versions[mod] = str(getattr(m, attr, "installed"))
        except Exception:
            versions[mod] = None
    try:
        from . import __version__ as ov

        versions["orthopose"] = ov
    except ImportError:
        pass
    import sysconfig

    versions["cc"] = sysconfig.get_config_var("CC")
    try:
        cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
        versions["cc_version"] = subprocess.run([cc, "--version"], capture_output=True, text=True,
                                                timeout=5).stdout.splitlines()[0]
    except Exception:
        pass
    versions["core_cflags"] = "-std=c99 -O2 -fno-math-errno (setup.py)"
    try:
        from . import _core

        info["lanes_build"] = _core.lanes_build()  # which clone of the lanes this CPU runs
    except (ImportError, AttributeError):
        pass
    info["versions"] = versions
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        info["git_commit"] = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"],
                                            capture_output=True, text=True, timeout=5).stdout.strip() or None
    except Exception:
        info["git_commit"] = None
    return info


# --------------------------------------------------------------------------- part 1: accuracy

def _cv_p3p_candidates(bearings, points3, flag):
    """cv2.solveP3P per trial on normalised image points (K = I); returns (R, t, n) padded with NaN."""
    import cv2

    N = bearings.shape[0]
    R = np.full((N, 4, 3, 3), np.nan)
    t = np.full((N, 4, 3), np.nan)
    n = np.zeros(N, dtype=int)
    K = np.eye(3)
    img = np.ascontiguousarray(bearings[:, :, :2] / bearings[:, :, 2:3])
    obj = np.ascontiguousarray(points3, dtype=np.float64)
    for i in range(N):
        try:
            cnt, rvecs, tvecs = cv2.solveP3P(obj, img[i], K, None, flags=flag)
        except cv2.error:
            continue
        cnt = min(int(cnt), 4)
        for s in range(cnt):
            R[i, s] = cv2.Rodrigues(rvecs[s])[0]
            t[i, s] = np.asarray(tvecs[s]).ravel()
        n[i] = cnt
    return R, t, n


HIST_BINS = np.arange(-17.0, 3.01, 0.25)


def _poselib_candidates(bearings, points3):
    """poselib.p3p per trial (optional extra); (None, None, None) when poselib is not installed."""
    try:
        import poselib
    except ImportError:
        return None, None, None
    N = bearings.shape[0]
    R = np.full((N, 4, 3, 3), np.nan)
    t = np.full((N, 4, 3), np.nan)
    n = np.zeros(N, dtype=int)
    X = np.ascontiguousarray(points3, dtype=np.float64)
    for i in range(N):
        sols = poselib.p3p(np.ascontiguousarray(bearings[i]), X)[:4]
        for s_, pose in enumerate(sols):
            R[i, s_] = pose.R
            t[i, s_] = pose.t
        n[i] = len(sols)
    return R, t, n


def _hist(err: np.ndarray) -> list[int]:
    """Counts of log10(error) in HIST_BINS (errors below 1e-17 in the first bin, above 1e3 or none in the last)."""
    with np.errstate(divide="ignore"):
        e = np.log10(np.where(err > 0, err, 1e-17))
    e = np.clip(np.where(np.isfinite(e), e, HIST_BINS[-1]), HIST_BINS[0], HIST_BINS[-1] - 1e-9)
    return [int(c) for c in np.histogram(e, bins=HIST_BINS)[0]]


def run_accuracy(cfg: Config, prog: Progress) -> dict:
    import cv2

    from . import _core, p3p
    from .protocol import thesis_trials, worst_corner_error

    out = {"protocol": "thesis ch. III.B via pipeline.protocol.thesis_trials; error = worst corner distance "
                       "(side 1), best candidate; miss = no candidate within 1e-6",
           "trials": cfg.trials, "seed": cfg.seed, "rows": [],
           "hist_bins_log10": [float(x) for x in HIST_BINS], "hist": {}}

    for u in (1, 3):
        tr = thesis_trials(cfg.trials, u, seed=cfg.seed + u)
        f, pts, Rt, tt = tr["bearings"], tr["points"], tr["R"], tr["t"]
        front = np.all(f[:, :, 2] > 0, axis=1)
        out.setdefault("front_fraction", {})[str(u)] = float(front.mean())
        variants = [v for v in P3P_VARIANTS if v != "kneip_square" or u == 1]
        hist = out["hist"].setdefault(str(u), {})
        for v in variants:
            if v == "kneip":
                R, t, n = p3p.kneip(f, pts[:, :3])
            elif v == "kneip_normalized":
                R, t, n = p3p.kneip_normalized(f, pts[:, :3])
            elif v == "kneip_orthogonal":
                R, t, n = p3p.kneip_orthogonal(f, 1.0, float(u))
            else:
                R, t, n = p3p.kneip_square(f, 1.0)
            err = worst_corner_error(R, t, n, Rt, tt, pts)
            row = {"u": u, "solver": v, "subset": "all", **_stats(err)}
            out["rows"].append(row)
            hist[v] = _hist(err)
            if v in ("kneip", "kneip_orthogonal"):
                out["rows"].append({"u": u, "solver": v, "subset": "front", **_stats(err[front])})
            prog.step(f"accuracy u={u} {v}", 1)
        for name, variant in THESIS_SOLVER_VARIANT.items():
            if variant == 2:  # the same arithmetic as variant 1 on these canonical points
                continue
            R, t, n = _core.p3p_2011(f, np.ascontiguousarray(pts[:, :3]), 1.0, float(u), variant)
            err = worst_corner_error(R, t, n, Rt, tt, pts)
            out["rows"].append({"u": u, "solver": name + " (as written)", "subset": "all", **_stats(err)})
            hist[name + " (as written)"] = _hist(err)
            prog.step(f"accuracy u={u} {name}", 1)
        idx = np.flatnonzero(front)
        if cfg.cv_trials is not None:
            idx = idx[: cfg.cv_trials]
        for name, flag in (("cv2.solveP3P AP3P", cv2.SOLVEPNP_AP3P), ("cv2.solveP3P P3P", cv2.SOLVEPNP_P3P),
                           ("poselib.p3p", None)):
            if flag is None:
                R, t, n = _poselib_candidates(f[idx], pts[0, :3])
                if R is None:
                    continue
            else:
                R, t, n = _cv_p3p_candidates(f[idx], pts[0, :3], flag)
            err = worst_corner_error(R, t, n, Rt[idx], tt[idx], pts[idx])
            out["rows"].append({"u": u, "solver": name, "subset": "front", **_stats(err)})
            hist[name + " (in front)"] = _hist(err)
            prog.step(f"accuracy u={u} {name}", 3)
    out["thesis"] = {str(k): v for k, v in THESIS_ACCURACY.items()}
    return out


def accuracy_table(acc: dict, md: bool = False) -> str:
    headers = ["u", "solver", "trials", "misses", "median", "mean", "99.9%", "max",
               "thesis median", "thesis mean", "thesis max"]
    rows = []
    for r in acc["rows"]:
        th = (THESIS_ACCURACY[r["u"]]["kneip"] if r["solver"] in ("kneip", "kneip_2011 (as written)")
              and r["subset"] == "all" else None)
        name = r["solver"] + (" (in front)" if r["subset"] == "front" else "")
        rows.append([r["u"], name, r["trials"], r["misses"], _fmt(r["median"]), _fmt(r["mean"]),
                     _fmt(r["p999"]), _fmt(r["max"]),
                     _fmt(th["median"]) if th else "", _fmt(th["mean"]) if th else "",
                     _fmt(th["max"]) if th else ""])
    return (_md_table if md else _table)(headers, rows)


# --------------------------------------------------------------------------- part 2: time

def _p3p_problems(u: float, count: int, seed: int):
    """``count`` thesis-protocol problems with all points in front (a camera can only see those)."""
    from .protocol import thesis_trials

    tr = thesis_trials(max(4 * count, 64), u, seed=seed)
    front = np.all(tr["bearings"][:, :, 2] > 0, axis=1)
    idx = np.flatnonzero(front)
    while idx.size < count:  # pragma: no cover - front fraction is ~0.7
        tr = thesis_trials(8 * count, u, seed=seed + 1)
        idx = np.flatnonzero(np.all(tr["bearings"][:, :, 2] > 0, axis=1))
    idx = idx[:count]
    return (np.ascontiguousarray(tr["bearings"][idx]), np.ascontiguousarray(tr["points"][idx, :3]),
            tr["R"][idx], tr["t"][idx])


def _time_p3p_c(f, P, u, reps, rounds, variants):
    from . import _core

    codes = np.array([P3P_CODES[v] for v in variants], dtype=np.intc)
    ns, chk = _core.bench_p3p(f, P, 1.0, float(u), int(reps), int(rounds), codes)
    return {v: _clock_stats(ns[0, :, k], ns[1, :, k]) for k, v in enumerate(variants)}, float(chk)


def _time_thesis_solvers(f, P, u, cfg) -> dict:
    """The thesis's timing experiment (ch. IV.F) with its own solvers as written, beside ours, in one
    interleaved run per mode: one problem repeated (Table 7), 100 problems (Table 8), the batch."""
    from . import _core

    ours = "kneip_orthogonal" if u != 1 else "kneip_square"
    names = ["kneip", ours, *THESIS_SOLVERS]
    codes = np.array([P3P_CODES.get(n, THESIS_SOLVERS.get(n)) for n in names], dtype=np.intc)
    out = {}
    # a quarter of the other tables' repetitions: five solvers here, two of them twice as slow as ours
    for mode, lo, hi, reps in (("one_problem", 0, 1, cfg.p3p_reps_one // 4),
                               ("100_problems", 0, 100, cfg.p3p_reps_many // 4), ("batch", 0, cfg.batch, 1)):
        ns, _ = _core.bench_p3p(f[lo:hi], P[lo:hi], 1.0, float(u), int(max(reps, 1)), int(cfg.rounds), codes)
        out[mode] = {n: _clock_stats(ns[0, :, k], ns[1, :, k]) for k, n in enumerate(names)}
        out[mode]["reps"] = int(max(reps, 1))
        out[mode]["size"] = int(hi - lo)
    out["interpreted"] = _time_thesis_solvers_interpreted(f, P, u, cfg)
    return out


def _time_thesis_solvers_interpreted(f, P, u, cfg) -> dict:
    """The same two solvers transcribed to plain Python (pipeline/kneip2011.py), alternated round by
    round: what an interpreter's cost per operation does to their ratio (the thesis timed MATLAB)."""
    from . import kneip2011

    count = min(300 if not cfg.quick else 30, len(f))
    fl, Pl = f[:count].tolist(), P[:count].tolist()
    geom = kneip2011.orthogonal_geometry(1.0, float(u))
    runs = {"kneip_2011": lambda: [kneip2011.kneip_2011(a, b) for a, b in zip(fl, Pl)],
            "orthogonal_2011": lambda: [kneip2011.orthogonal_2011(a, b, geom) for a, b in zip(fl, Pl)]}
    best = {name: math.inf for name in runs}
    for _ in range(cfg.rounds):
        for name, run in runs.items():
            t0 = time.process_time_ns()
            run()
            best[name] = min(best[name], (time.process_time_ns() - t0) / count)
    return {"problems": count, "rounds": cfg.rounds, **{name: {"cpu_ns": ns} for name, ns in best.items()}}


def _clock_stats(wall, cpu) -> dict:
    """Per-solve times over the rounds: ``ns`` (wall, least disturbed round), ``cpu_ns`` (thread CPU time)."""
    return {"ns": float(wall.min()), "cpu_ns": float(cpu.min()), "ns_median": float(np.median(wall)),
            "cpu_ns_median": float(np.median(cpu)), "ns_mean": float(wall.mean()),
            "ns_rounds": [float(x) for x in wall], "cpu_ns_rounds": [float(x) for x in cpu]}


def _olae_problems(body: np.ndarray, count: int, seed: int, noise: float = 1e-4):
    from .protocol import random_rotations

    rng = np.random.default_rng(seed)
    R = random_rotations(count, rng)
    t = np.stack([rng.uniform(-1, 1, count), rng.uniform(-1, 1, count), rng.uniform(3, 30, count)], axis=1)
    cam = np.einsum("mij,nj->mni", R, body) + t[:, None, :]
    cam += noise * rng.standard_normal(cam.shape)
    return np.ascontiguousarray(cam)


def run_time(cfg: Config, prog: Progress) -> dict:
    import cv2

    from . import p3p

    out = {"method": ("ns per solve, clock_gettime(CLOCK_MONOTONIC) around the C loop "
                      "(pipeline._core.bench_p3p / bench_olae); solvers alternated A,B,C,D,A,B,... "
                      f"for {cfg.rounds} rounds. ns = the least disturbed (minimum) round, % reductions from "
                      "those; the median round beside it; cpu ns = the same loop on CLOCK_THREAD_CPUTIME_ID "
                      "(the thread's CPU time, like the thesis's MATLAB cputime; robust to a loaded machine); "
                      "per-round values in report.json. The thesis averaged its ten MATLAB rounds"),
           "rounds": cfg.rounds, "p3p": {}, "olae": {}, "python": {}, "opencv": {}, "poselib": None}
    for u in (3, 1):
        variants = [v for v in P3P_VARIANTS if v != "kneip_square" or u == 1]
        f, P, _, _ = _p3p_problems(u, max(cfg.batch, 100), seed=cfg.seed + 10 + u)
        res_u = {}
        res_u["one_problem"], _ = _time_p3p_c(f[:1], P[:1], u, cfg.p3p_reps_one, cfg.rounds, variants)
        res_u["one_problem"]["reps"] = cfg.p3p_reps_one
        prog.step(f"time P3P u={u}: one problem", 4)
        res_u["100_problems"], _ = _time_p3p_c(f[:100], P[:100], u, cfg.p3p_reps_many, cfg.rounds, variants)
        res_u["100_problems"]["reps"] = cfg.p3p_reps_many
        prog.step(f"time P3P u={u}: 100 problems", 8)
        res_u["batch"], _ = _time_p3p_c(f[:cfg.batch], P[:cfg.batch], u, 1, cfg.rounds, variants)
        res_u["batch"]["size"] = cfg.batch
        # every solver four problems at a time (op_p3p_general_lanes / op_p3p_canonical_lanes), and one at
        # a time, interleaved in one run (solver by solver, one then lanes, round by round)
        from . import _core
        lanes = {}
        codes = np.array([P3P_CODES[v] for v in variants], dtype=np.intc)
        ns, _ = _core.bench_p3p_batch_lanes(f[:cfg.batch], P[:cfg.batch], 1.0, float(u), 1, int(cfg.rounds), codes)
        for k, name in enumerate(variants):
            lanes[name] = _clock_stats(ns[0, :, k, 0], ns[1, :, k, 0])
            lanes[name + ", 4 lanes"] = _clock_stats(ns[0, :, k, 1], ns[1, :, k, 1])
        lanes["size"] = int(cfg.batch) // 4 * 4
        res_u["lanes"] = lanes
        prog.step(f"time P3P u={u}: batch", 2)
        res_u["thesis_solvers"] = _time_thesis_solvers(f, P, u, cfg)
        prog.step(f"time P3P u={u}: the thesis's solvers as written", 3)
        out["p3p"][str(u)] = res_u
    # per call from Python, and a batch call from Python
    f, P, _, _ = _p3p_problems(3, max(cfg.batch, 100), seed=cfg.seed + 13)
    f1, P1 = f[0], P[0]
    py = {}
    _python_p3p_rows(py, p3p, f, P, cfg)
    prog.step("time P3P from Python", 2)
    # OpenCV per call (image points, K = I): the comparison a user would make
    img = np.ascontiguousarray(f1[:, :2] / f1[:, 2:3])
    obj = np.ascontiguousarray(P1)
    K = np.eye(3)
    for name, flag in (("cv2.solveP3P AP3P", cv2.SOLVEPNP_AP3P), ("cv2.solveP3P P3P", cv2.SOLVEPNP_P3P)):
        out["opencv"][name + " per call"] = _per_call_ns(lambda: cv2.solveP3P(obj, img, K, None, flags=flag),
                                                         cfg.cv_calls)
    prog.step("time OpenCV", 1)
    try:
        import poselib  # optional extra: pip install orthopose[poselib]
    except ImportError:
        poselib = None
    if poselib is not None and hasattr(poselib, "p3p"):
        try:
            out["poselib"] = {"poselib.p3p per call": _per_call_ns(lambda: poselib.p3p(f1, P1), cfg.py_calls),
                              "version": getattr(poselib, "__version__", "installed")}
        except Exception as exc:  # an API we don't know: say so rather than fail the run
            out["poselib"] = {"error": f"{type(exc).__name__}: {exc}"}
    # OLAE: the thesis's 4-point rectangle (u = 3 and 1), and the 8 vertices of a 3U box
    from . import _core
    from .protocol import rectangle
    from .target import load_target

    problems = [("rect u=3", 3, rectangle(3.0)), ("rect u=1", 1, rectangle(1.0)),
                ("3U box, 8 points", None, load_target("3u").positions)]
    for label, u, body in problems:
        cam = _olae_problems(body, max(100, 1), seed=cfg.seed + 20)
        body_c = np.ascontiguousarray(body)
        res = {}
        for mode, cm, reps in (("one_problem", cam[:1], cfg.olae_reps_one),
                               ("100_problems", cam[:100], cfg.olae_reps_many)):
            ns, _ = _core.bench_olae(body_c, np.ascontiguousarray(cm), int(reps), int(cfg.rounds))
            res[mode] = {name: _clock_stats(ns[0, :, k], ns[1, :, k])
                         for k, name in enumerate(("olae", "olae_tailored"))}
            res[mode]["reps"] = reps
        out["olae"][label] = res
        prog.step(f"time OLAE {label}", 3)
    from . import olae as olae_mod

    body = rectangle(3.0)
    cam = _olae_problems(body, 1, seed=cfg.seed + 21)[0]
    tg = olae_mod.OlaeTarget(body)
    py["olae per call"] = _per_call_ns(lambda: olae_mod.olae(body, cam), cfg.py_calls)
    py["olae_tailored per call"] = _per_call_ns(lambda: olae_mod.olae_tailored(tg, cam), cfg.py_calls)
    out["python"] = py
    out["headline"] = _time_headline(out)
    ln = out["p3p"].get("3", {}).get("lanes") or {}
    if "kneip, 4 lanes" in ln and "kneip_orthogonal, 4 lanes" in ln:  # like for like: both in lanes
        out["headline"]["orthogonal_over_kneip_lanes_cpu"] = (ln["kneip_orthogonal, 4 lanes"]["cpu_ns"] /
                                                              ln["kneip, 4 lanes"]["cpu_ns"])
        out["headline"]["orthogonal_over_kneip_one_at_a_time_cpu"] = (ln["kneip_orthogonal"]["cpu_ns"] /
                                                                      ln["kneip"]["cpu_ns"])
    out["thesis"] = THESIS_TIME
    out["targets"] = TARGETS
    return out


def _python_p3p_rows(py, p3p, f, P, cfg):
    f1, P1 = f[0], P[0]
    py["kneip per call"] = _per_call_ns(lambda: p3p.kneip(f1, P1), cfg.py_calls)
    py["kneip_orthogonal per call"] = _per_call_ns(lambda: p3p.kneip_orthogonal(f1, 1.0, 3.0), cfg.py_calls)
    fb, Pb = f[:cfg.batch], P[:cfg.batch]
    for name, fn in (("kneip", lambda: p3p.kneip(fb, Pb)),
                     ("kneip_orthogonal", lambda: p3p.kneip_orthogonal(fb, 1.0, 3.0))):
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter_ns()
            fn()
            best = min(best, time.perf_counter_ns() - t0)
        py[f"{name} batch of {fb.shape[0]}, per problem"] = best / fb.shape[0]


def _time_headline(t: dict) -> dict:
    h = {}
    b3 = t["p3p"].get("3", {}).get("batch")
    if b3:
        k, o = b3["kneip"]["ns"], b3["kneip_orthogonal"]["ns"]
        h["kneip_cpu_ns"] = b3["kneip"]["cpu_ns"]
        h["kneip_orthogonal_cpu_ns"] = b3["kneip_orthogonal"]["cpu_ns"]
        h["orthogonal_over_kneip_cpu"] = b3["kneip_orthogonal"]["cpu_ns"] / b3["kneip"]["cpu_ns"]
        h["kneip_ns"] = k
        h["kneip_orthogonal_ns"] = o
        h["orthogonal_over_kneip"] = o / k
        h["orthogonal_over_kneip_ok"] = bool(o / k <= TARGETS["orthogonal_over_kneip_max"])
        h["orthogonal_ns_ok"] = bool(o <= TARGETS["orthogonal_ns_max"])
    ol = t["olae"].get("rect u=3", {}).get("100_problems")
    if ol:
        r = ol["olae_tailored"]["ns"] / ol["olae"]["ns"]
        h["olae_tailored_over_general_cpu"] = ol["olae_tailored"]["cpu_ns"] / ol["olae"]["cpu_ns"]
        h["olae_tailored_over_general"] = r
        h["olae_tailored_over_general_ok"] = bool(r <= TARGETS["olae_tailored_over_general_max"])
    return h


def _mode_label(mode: str, res: dict) -> str:
    """How a timing mode's problems are counted: one repeated, 100 repeated, or a batch of distinct ones."""
    return {"one_problem": f"1 x {res.get('reps', '?')}", "100_problems": f"100 x {res.get('reps', '?')}",
            "batch": f"{res.get('size', '?')} distinct"}[mode]


def time_tables(t: dict, md: bool = False) -> str:
    tab = _md_table if md else _table
    parts = []
    headers = ["u", "problems", "solver", "ns/solve", "median", "cpu ns", "% red.", "% red. cpu", "thesis % red.",
               "thesis ms"]
    rows = []
    for u in ("3", "1"):
        res_u = t["p3p"].get(u, {})
        th7 = THESIS_TIME["table7"][int(u)]
        for mode in ("one_problem", "100_problems", "batch"):
            res = res_u.get(mode)
            if not res:
                continue
            label = _mode_label(mode, res)
            for v in P3P_VARIANTS:
                if v not in res:
                    continue
                ns = res[v]["ns"]
                base = None if v == "kneip" else "kneip" if v == "kneip_normalized" else "kneip_normalized"
                redc = _pct_reduction(res[base]["cpu_ns"], res[v]["cpu_ns"]) if base else ""
                if v == "kneip":
                    red, thr = "", ""
                elif v == "kneip_normalized":
                    red = _pct_reduction(res["kneip"]["ns"], ns)
                    thr = th7["reduction_normalized_pct"] if mode == "one_problem" else ""
                else:
                    red = _pct_reduction(res["kneip_normalized"]["ns"], ns)
                    thr = ""
                    if mode == "one_problem" and ((u == "3" and v == "kneip_orthogonal") or
                                                  (u == "1" and v == "kneip_square")):
                        thr = th7["reduction_tailored_pct"]
                    if mode == "100_problems" and u == "3" and v == "kneip_orthogonal":
                        thr = THESIS_TIME["table8"][3]["reduction_tailored_pct"]
                thms = ""
                if mode == "one_problem" and v in th7:
                    thms = th7[v]
                elif mode == "100_problems" and u == "3" and v in THESIS_TIME["table8"][3]:
                    thms = THESIS_TIME["table8"][3][v]
                rows.append([u, label, v, _fmt(ns, ".1f"), _fmt(res[v]["ns_median"], ".1f"),
                             _fmt(res[v]["cpu_ns"], ".1f"), _fmt(red, ".1f") if red != "" else "",
                             _fmt(redc, ".1f") if redc != "" else "", _fmt(thr, ".1f") if thr != "" else "",
                             thms])
    if rows:
        parts.append("P3P, timed in C (% reduction: normalized vs kneip; tailored vs normalized)\n"
                     if not md else "**P3P, timed in C** (% reduction: normalized vs kneip; tailored vs normalized)\n")
        parts.append(tab(headers, rows))
    rows = []
    for u in ("3", "1"):
        ln = t["p3p"].get(u, {}).get("lanes") or {}
        for v in P3P_VARIANTS:
            if v in ln and v + ", 4 lanes" in ln:
                one, four = ln[v], ln[v + ", 4 lanes"]
                rows.append([u, v, _fmt(one["ns"], ".1f"), _fmt(four["ns"], ".1f"), _fmt(one["cpu_ns"], ".1f"),
                             _fmt(four["cpu_ns"], ".1f"), _fmt(four["cpu_ns"] / one["cpu_ns"], ".2f")])
    if rows:
        parts.append("\nP3P on a batch, one problem at a time vs four side by side in lanes "
                     "(op_p3p_general_lanes, op_p3p_canonical_lanes: the same candidates bit for bit), "
                     "interleaved in one run, ns per problem\n")
        parts.append(tab(["u", "solver", "one ns", "lanes ns", "one cpu ns", "lanes cpu ns", "lanes / one (cpu)"],
                         rows))
        ln = t["p3p"].get("3", {}).get("lanes") or {}
        if all(k in ln for k in ("kneip", "kneip, 4 lanes", "kneip_orthogonal", "kneip_orthogonal, 4 lanes")):
            r1 = ln["kneip_orthogonal"]["cpu_ns"] / ln["kneip"]["cpu_ns"]
            r4 = ln["kneip_orthogonal, 4 lanes"]["cpu_ns"] / ln["kneip, 4 lanes"]["cpu_ns"]
            parts.append(f"\nkneip_orthogonal / kneip, u=3, batch of {ln.get('size', '?')}, thread CPU time: "
                         f"{r1:.3f} one problem at a time, {r4:.3f} like for like in lanes "
                         f"(target <= {TARGETS['orthogonal_over_kneip_max']})")
    rows = []
    for u in ("3", "1"):
        th = t["p3p"].get(u, {}).get("thesis_solvers") or {}
        th7 = THESIS_TIME["table7"][int(u)]
        thesis_ratio = th7.get("kneip_orthogonal", th7.get("kneip_square")) / th7["kneip"]
        for mode in ("one_problem", "100_problems", "batch"):
            res = th.get(mode)
            if not res:
                continue
            label = _mode_label(mode, res)
            ours = "kneip_orthogonal" if "kneip_orthogonal" in res else "kneip_square"
            k11 = res["kneip_2011"]["cpu_ns"]
            rows.append([u, label, _fmt(k11, ".1f"), _fmt(res["orthogonal_2011"]["cpu_ns"], ".1f"),
                         _fmt(res["orthogonal_2011"]["cpu_ns"] / k11, ".3f"),
                         _fmt(res["orthogonal_2011, N = I"]["cpu_ns"] / k11, ".3f"),
                         _fmt(res["kneip"]["cpu_ns"], ".1f"), _fmt(res[ours]["cpu_ns"], ".1f"),
                         _fmt(res[ours]["cpu_ns"] / res["kneip"]["cpu_ns"], ".3f"),
                         _fmt(thesis_ratio, ".2f") if mode == "one_problem" else ""])
        py = th.get("interpreted")
        if py:
            k11 = py["kneip_2011"]["cpu_ns"]
            rows.append([u, f"{py['problems']} distinct, plain Python", _fmt(k11 / 1000, ".1f") + " us",
                         _fmt(py["orthogonal_2011"]["cpu_ns"] / 1000, ".1f") + " us",
                         _fmt(py["orthogonal_2011"]["cpu_ns"] / k11, ".3f"), "", "", "", "", ""])
    if rows:
        parts.append("\nThe thesis's experiment with its own solvers as written (pipeline/core/thesis/kneip2011.c: "
                     "Kneip 2011 with its P1/P2 reordering, phi divisions, Table 4's expanded coefficients, "
                     "complex Ferrari, four candidates; the tailored solver of ch. IV.A-C with its per-call N, or "
                     "N = I), beside ours (p3p.c; u=1: kneip_square), interleaved in one run, thread CPU ns per "
                     "solve; 'plain Python': the same two transcribed to CPython (pipeline/kneip2011.py), "
                     "process CPU time, best of the rounds\n")
        parts.append(tab(["u", "problems", "kneip_2011", "orthogonal_2011", "ratio", "ratio, N = I", "kneip",
                          "ours tailored", "ours ratio", "thesis ratio (MATLAB)"], rows))
    rows = []
    for label, res in t["olae"].items():
        for mode in ("one_problem", "100_problems"):
            r = res.get(mode)
            if not r:
                continue
            mlabel = f"{1 if mode == 'one_problem' else 100} x {r.get('reps', '?')}"
            g, tl = r["olae"]["ns"], r["olae_tailored"]["ns"]
            gc, tc = r["olae"]["cpu_ns"], r["olae_tailored"]["cpu_ns"]
            thesis = None
            if label.startswith("rect"):
                u = int(label[-1])
                tb = THESIS_TIME["table9" if mode == "one_problem" else "table10"].get(u)
                thesis = tb["reduction_pct"] if tb else None
            rows.append([label, mlabel, _fmt(g, ".1f"), _fmt(tl, ".1f"), _fmt(tl / g, ".3f"),
                         _fmt(_pct_reduction(g, tl), ".1f"), _fmt(gc, ".1f"), _fmt(tc, ".1f"),
                         _fmt(_pct_reduction(gc, tc), ".1f"), _fmt(thesis, ".1f") if thesis else ""])
    if rows:
        parts.append("\nOLAE, timed in C\n" if not md else "\n**OLAE, timed in C**\n")
        parts.append(tab(["problem", "problems", "general ns", "tailored ns", "tailored/general", "% red.",
                          "general cpu ns", "tailored cpu ns", "% red. cpu", "thesis % red."], rows))
    rows = [[k, _fmt(v, ".0f")] for k, v in t["python"].items()]
    rows += [[k, _fmt(v, ".0f")] for k, v in t["opencv"].items()]
    if t.get("poselib"):
        ver = t["poselib"].get("version")
        rows += [[f"{k} ({ver})" if ver else k, _fmt(v, ".0f") if not isinstance(v, str) else v]
                 for k, v in t["poselib"].items() if k != "version"]
    parts.append("\nFrom Python (wall clock per call / per problem of one batch call)\n" if not md else
                 "\n**From Python** (wall clock per call, or per problem of one batch call)\n")
    parts.append(tab(["call", "ns"], rows))
    h = t.get("headline", {})
    if h:
        lines = []
        if "orthogonal_over_kneip" in h:
            lines.append(f"kneip_orthogonal / kneip = {h['orthogonal_over_kneip']:.3f} "
                         f"(target <= {TARGETS['orthogonal_over_kneip_max']}: "
                         f"{'met' if h['orthogonal_over_kneip_ok'] else 'NOT met'}); "
                         f"kneip_orthogonal = {h['kneip_orthogonal_ns']:.1f} ns "
                         f"(target <= {TARGETS['orthogonal_ns_max']:.0f}: "
                         f"{'met' if h['orthogonal_ns_ok'] else 'NOT met'}) [batch, u=3; thread CPU time: "
                         f"{h['kneip_orthogonal_cpu_ns']:.1f} ns, ratio {h['orthogonal_over_kneip_cpu']:.3f}]")
        if "olae_tailored_over_general" in h:
            lines.append(f"OLAE tailored / general = {h['olae_tailored_over_general']:.3f} "
                         f"(target <= {TARGETS['olae_tailored_over_general_max']}: "
                         f"{'met' if h['olae_tailored_over_general_ok'] else 'NOT met'}) [100 problems, rect u=3; "
                         f"thread CPU time: {h['olae_tailored_over_general_cpu']:.3f}]")
        parts.append("\n" + ("\n\n" if md else "\n").join(lines))
    return "\n".join(parts)


# --------------------------------------------------------------------------- part 3: noise (ch. V.H)

NOISE_METHODS = ("P3P + 4th point", "P3P + OLAE, no Newton step (thesis)", "P3P + OLAE", "P3P + OLAE + GN", "cv2 AP3P (4 pts)",
                 "cv2 IPPE_SQUARE (square face)", "cv2 SQPNP (all visible)", "cv2 ITERATIVE (all visible)")


def visible_mask(target, R: np.ndarray, t: np.ndarray, cones: bool = False) -> np.ndarray:
    """``(M, N)`` visibility of a box target's vertex emitters from the camera.

    An emitter is seen when it lies on a face that faces the camera (the box
    is convex, so nothing else hides it) and is in front of the camera; with
    ``cones`` also only when the camera is inside its emission cone.  Image
    bounds are not applied (the noise study is about geometry; the lens model
    still applies).
    """
    P = target.positions
    half = np.asarray(target.box, dtype=float) / 2.0
    c = -np.einsum("mji,mj->mi", R, t)  # camera centre in the body frame
    s = np.sign(P)
    on_front_face = np.any((s[None] * c[:, None, :] > half[None, None, :]) & (s[None] != 0), axis=-1)
    vis = on_front_face
    d = c[:, None, :] - P[None]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    for n_, e in enumerate(target.emitters if cones else []):
        if e.normal is not None and e.half_angle_deg is not None:
            vis[:, n_] &= d[:, n_] @ e.normal > math.cos(math.radians(e.half_angle_deg))
    z = np.einsum("mij,nj->mni", R, P)[..., 2] + t[:, None, 2]
    return vis & (z > 0)


def _box_faces(target):
    """The 6 faces of a box target: (axis, sign, vertex indices in IPPE_SQUARE order or None, R_bf, c_f, side).

    IPPE_SQUARE's documented object points are, in the face frame,
    (-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0); the face
    frame has z along the outward normal.  ``R_bf``, ``c_f`` map the face frame
    into the body frame (``X_body = R_bf X_face + c_f``).
    """
    P = target.positions
    half = np.asarray(target.box, dtype=float) / 2.0
    faces = []
    for ax in range(3):
        for sg in (1.0, -1.0):
            z = np.zeros(3)
            z[ax] = sg
            ox = np.zeros(3)
            ox[(ax + 1) % 3] = 1.0
            y = np.cross(z, ox)
            R_bf = np.column_stack([ox, y, z])
            c_f = z * half[ax]
            members = [i for i in range(len(P)) if abs(P[i, ax] - sg * half[ax]) < 1e-9]
            a1, a2 = (ax + 1) % 3, (ax + 2) % 3
            square = math.isclose(half[a1], half[a2], rel_tol=1e-9)
            order = None
            if len(members) == 4:
                loc = (P[members] - c_f) @ R_bf  # face-frame coordinates
                order = []
                for want in ((-1, 1), (1, 1), (1, -1), (-1, -1)):
                    k = int(np.argmin([np.hypot(np.sign(q[0]) - want[0], np.sign(q[1]) - want[1]) for q in loc]))
                    order.append(members[k])
            faces.append({"axis": ax, "sign": sg, "members": members, "order": order, "square": square,
                          "R_bf": R_bf, "c_f": c_f, "side": 2 * half[a1]})
    return faces


def _best_face(faces, vis_row, c_body, square_only: bool):
    best, best_cos = None, -2.0
    for f in faces:
        if square_only and not f["square"]:
            continue
        if f["order"] is None or not all(vis_row[i] for i in f["members"]):
            continue
        n = f["R_bf"][:, 2]
        d = c_body - f["c_f"]
        cosang = float(n @ d / np.linalg.norm(d))
        if cosang > best_cos:
            best, best_cos = f, cosang
    return best


def _pose_out(res):
    """(R, t) from whatever estimate_pose returns (tuple, dict or object with R and t)."""
    if isinstance(res, tuple):
        return np.asarray(res[0]), np.asarray(res[1])
    if isinstance(res, dict):
        return np.asarray(res["R"]), np.asarray(res["t"])
    return np.asarray(res.R), np.asarray(res.t)


def _cv_pose(rvec, tvec):
    import cv2

    return cv2.Rodrigues(rvec)[0], np.asarray(tvec, dtype=float).ravel()


def p3p_only(bearings, target, visible):
    """P3P + fourth-point disambiguation alone, for one frame (NumPy glue over the tailored C P3P).

    Steps 2 to 4 of :func:`pipeline.solve.estimate_pose` without OLAE: the seen
    right-angle triple with the largest bearing triangle ``|(b_j-b_i) x (b_k-b_i)|``,
    ``kneip_orthogonal`` (``kneip_square`` when a == b) on it, and the candidate
    with the smallest sum of squared chords ``|b_m - unit(R P_m + t)|^2`` over
    the other seen emitters.
    """
    from . import p3p

    P = target.positions
    nan = (np.full((3, 3), np.nan), np.full(3, np.nan))
    seen = [tr for tr in target.triples if visible[tr.i] and visible[tr.j] and visible[tr.k]]
    if not seen:
        return nan
    area = [np.linalg.norm(np.cross(bearings[tr.j] - bearings[tr.i], bearings[tr.k] - bearings[tr.i]))
            for tr in seen]
    tr = seen[int(np.argmax(area))]
    f = bearings[[tr.i, tr.j, tr.k]]
    if tr.is_square:
        Rc, tc, n = p3p.kneip_square(f, tr.a)
    else:
        Rc, tc, n = p3p.kneip_orthogonal(f, tr.a, tr.b)
    n = int(n)
    if n == 0:
        return nan
    R = Rc[:n] @ tr.R_body_canon.T
    t = tc[:n] - np.einsum("sij,j->si", R, tr.t_body_canon)
    others = [m for m in range(len(P)) if visible[m] and m not in tr.indices]
    if not others:
        return R[0], t[0]
    X = np.einsum("sij,nj->sni", R, P[others]) + t[:, None, :]
    X /= np.linalg.norm(X, axis=-1, keepdims=True)
    cost = np.sum((X - bearings[others][None]) ** 2, axis=(1, 2))
    best = int(np.argmin(cost))
    return R[best], t[best]


def _noise_cases(cfg: Config, target, camera, rng):
    """All (range, sigma, attitude) cases for one target: truth, pixels, bearings, visibility."""
    from .protocol import random_rotations

    A = cfg.attitudes
    R_att = random_rotations(A, rng)
    # line of sight: within half the camera's half field of view, so far targets stay in the image
    hx = 0.5 * (camera.width / 2) / camera.fx
    hy = 0.5 * (camera.height / 2) / camera.fy
    los = np.stack([rng.uniform(-hx, hx, A), rng.uniform(-hy, hy, A), np.ones(A)], axis=1)
    los /= np.linalg.norm(los, axis=1, keepdims=True)
    cases = []
    P = target.positions
    for rng_m in cfg.ranges:
        t = rng_m * los
        vis = visible_mask(target, R_att, t)
        cone_counts = visible_mask(target, R_att, t, cones=True).sum(axis=1)
        X = np.einsum("aij,nj->ani", R_att, P) + t[:, None, :]
        uv_true = camera.project(X)
        for sigma in cfg.sigmas:
            uv = uv_true + sigma * rng.standard_normal(uv_true.shape)
            uv = np.where(vis[..., None], uv, np.nan)
            b = np.full(X.shape, np.nan)
            b[vis] = camera.bearings(uv[vis])
            for a in range(A):
                cases.append({"range": rng_m, "sigma": sigma, "att": a, "R": R_att[a], "t": t[a],
                              "vis": vis[a], "uv": uv[a], "b": b[a], "cone_count": int(cone_counts[a])})
    return cases


def run_noise(cfg: Config, prog: Progress) -> dict:
    import cv2

    from . import _core
    from .camera import load_camera
    from .solve import _target_blob, estimate_pose
    from .target import load_target

    camera = load_camera(cfg.camera)
    rng = np.random.default_rng(cfg.seed + 100)
    K, dist = camera.K, camera.dist
    out = {"camera": cfg.camera, "sigmas_px": list(cfg.sigmas), "ranges_m": list(cfg.ranges),
           "attitudes": cfg.attitudes, "targets": list(cfg.noise_targets), "methods": list(NOISE_METHODS),
           "metric": ("ESA Kelvins SPEED (2019): rot = 2 acos(|<q_est,q_true>|) in radians (reported in deg), "
                      "pos = |t_est - t_true| / |t_true|, score = rot_rad + pos; speed_plus (SPEED+ 2021) zeroes "
                      "rot < 0.169 deg and pos < 2.173e-3. Medians over attitudes; failures excluded and counted."),
           "visibility": ("geometric: vertex on a camera-facing box face, z > 0 (emission cones and image "
                          "bounds not applied; see cone_visibility for how often the presets' 85 deg cones "
                          "would leave fewer than 4)"),
           "cells": [], "summary": {}}
    per_method = {m: {"speed": [], "rot_deg": [], "pos": [], "ns": [], "fail": 0, "n": 0, "skipped": 0,
                      "errors": {}} for m in NOISE_METHODS}
    pair = {"olae": [], "gn": [], "sq": [], "gn_sq": []}
    case_scores: list = []  # per case: method -> SPEED score (successes only)
    n_vis = []
    n_cone = []
    c_loop: dict = {}
    for tname in cfg.noise_targets:
        target = load_target(tname)
        P = target.positions
        faces = _box_faces(target)
        cases = _noise_cases(cfg, target, camera, rng)
        ok4 = [c for c in cases if c["vis"].sum() >= 4]
        bb = np.ascontiguousarray([c["b"] for c in ok4])
        vv = np.ascontiguousarray([c["vis"] for c in ok4], dtype=np.uint8)
        for m, flag in (("P3P + OLAE, no Newton step (thesis)", 4), ("P3P + OLAE", 0), ("P3P + OLAE + GN", 1)):
            ns, _ = _core.bench_pose(_target_blob(target), bb, vv, flag, 1, 3)
            c_loop.setdefault(m, []).append((float(ns[0].min()), float(ns[1].min()), len(ok4)))
        cells: dict = {}
        for ci, cs in enumerate(cases):
            vis, uv, b = cs["vis"], cs["uv"], cs["b"]
            n_vis.append(int(vis.sum()))
            n_cone.append(cs["cone_count"])
            c_body = -cs["R"].T @ cs["t"]
            results = {}

            def timed(name, fn):
                t0 = time.perf_counter_ns()
                try:
                    r = fn()
                except (cv2.error, ValueError) as exc:  # OpenCV refuses some inputs with an assertion: count why
                    r = None
                    msg = (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:160]
                    errs = per_method[name]["errors"]
                    errs[msg] = errs.get(msg, 0) + 1
                dt = time.perf_counter_ns() - t0
                results[name] = (r, dt)

            if vis.sum() >= 4:
                timed("P3P + OLAE, no Newton step (thesis)", lambda: _pose_out(estimate_pose(b, target, visible=vis, newton_step=False)))
                timed("P3P + OLAE", lambda: _pose_out(estimate_pose(b, target, visible=vis)))
                timed("P3P + OLAE + GN", lambda: _pose_out(estimate_pose(b, target, visible=vis,
                                                                         gauss_newton=True)))
                timed("P3P + 4th point", lambda: p3p_only(b, target, vis))
                idx = np.flatnonzero(vis)
                obj = np.ascontiguousarray(P[idx])
                img = np.ascontiguousarray(uv[idx])
                face = _best_face(faces, vis, c_body, square_only=False)
                if face is not None:
                    o4 = np.ascontiguousarray(P[face["order"]])
                    i4 = np.ascontiguousarray(uv[face["order"]])
                    timed("cv2 AP3P (4 pts)", lambda: (lambda ok, r, t: _cv_pose(r, t) if ok else None)(
                        *cv2.solvePnP(o4, i4, K, dist, flags=cv2.SOLVEPNP_AP3P)))
                sq = _best_face(faces, vis, c_body, square_only=True)
                if sq is not None:
                    s = sq["side"]
                    osq = np.array([[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]])
                    isq = np.ascontiguousarray(uv[sq["order"]])

                    def ippe(osq=osq, isq=isq, sq=sq):
                        ok, r, t = cv2.solvePnP(osq, isq, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
                        if not ok:
                            return None
                        Rf, tf = _cv_pose(r, t)
                        R = Rf @ sq["R_bf"].T
                        return R, tf - R @ sq["c_f"]

                    timed("cv2 IPPE_SQUARE (square face)", ippe)
                timed("cv2 SQPNP (all visible)", lambda: (lambda ok, r, t: _cv_pose(r, t) if ok else None)(
                    *cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)))
                timed("cv2 ITERATIVE (all visible)", lambda: (lambda ok, r, t: _cv_pose(r, t) if ok else None)(
                    *cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)))
            key = (cs["range"], cs["sigma"])
            cell = cells.setdefault(key, {m: [] for m in NOISE_METHODS})
            sp_case = {}
            for m in NOISE_METHODS:
                pm = per_method[m]
                if m not in results:
                    pm["skipped"] += 1
                    continue
                r, dt = results[m]
                pm["n"] += 1
                pm["ns"].append(dt)
                if r is None or not (np.all(np.isfinite(r[0])) and np.all(np.isfinite(r[1]))):
                    pm["fail"] += 1
                    cell[m].append(None)
                    continue
                e = speed_terms(r[0], r[1], cs["R"], cs["t"])
                vals = {k: float(v) for k, v in e.items()}
                cell[m].append(vals)
                sp_case[m] = vals["speed"]
                for k in ("speed", "rot_deg", "pos"):
                    pm[k].append(vals[k])
            case_scores.append(sp_case)
            if "P3P + OLAE" in sp_case and "P3P + OLAE + GN" in sp_case:
                pair["olae"].append(sp_case["P3P + OLAE"])
                pair["gn"].append(sp_case["P3P + OLAE + GN"])
            if "cv2 SQPNP (all visible)" in sp_case and "P3P + OLAE + GN" in sp_case:
                pair["sq"].append(sp_case["cv2 SQPNP (all visible)"])
                pair["gn_sq"].append(sp_case["P3P + OLAE + GN"])
            if ci % 50 == 49:
                prog.step(f"noise {tname}", 50 / max(1, len(cases)) * 10)
        for (rm, sg), cell in sorted(cells.items()):
            row = {"target": tname, "range_m": rm, "sigma_px": sg, "methods": {}}
            for m, lst in cell.items():
                good = [v for v in lst if v is not None]
                if not lst:
                    row["methods"][m] = None
                    continue
                arr = {k: np.array([v[k] for v in good]) for k in ("rot_deg", "pos", "speed", "speed_plus")}
                row["methods"][m] = {
                    "n": len(lst), "fail": len(lst) - len(good),
                    **({f"median_{k}": float(np.median(a)) for k, a in arr.items()} if good else {}),
                    **({f"mean_{k}": float(np.mean(a)) for k, a in arr.items()} if good else {}),
                }
            out["cells"].append(row)
    for m, pm in per_method.items():
        out["summary"][m] = {
            "estimates": pm["n"], "failures": pm["fail"], "not_applicable": pm["skipped"],
            "median_rot_deg": float(np.median(pm["rot_deg"])) if pm["rot_deg"] else None,
            "median_pos": float(np.median(pm["pos"])) if pm["pos"] else None,
            "median_speed": float(np.median(pm["speed"])) if pm["speed"] else None,
            "mean_speed": float(np.mean(pm["speed"])) if pm["speed"] else None,
            "median_ns_per_estimate": float(np.median(pm["ns"])) if pm["ns"] else None,
            "opencv_errors": pm["errors"],
        }
        if m in c_loop:  # weighted over targets
            tot = max(1, sum(n for _, _, n in c_loop[m]))
            out["summary"][m]["c_loop_ns_per_estimate"] = sum(w * n for w, _, n in c_loop[m]) / tot
            out["summary"][m]["c_loop_cpu_ns_per_estimate"] = sum(c * n for _, c, n in c_loop[m]) / tot
    # the fair comparison: the cases that every all-points method solved (IPPE_SQUARE needs a square face)
    core = [m for m in NOISE_METHODS if m != "cv2 IPPE_SQUARE (square face)"]
    common = [c for c in case_scores if all(m in c for m in core)]
    out["common_cases"] = len(common)
    for m in NOISE_METHODS:
        vals = [c[m] for c in common if m in c]
        out["summary"][m]["common_cases"] = len(vals)
        out["summary"][m]["median_speed_common"] = float(np.median(vals)) if vals else None
        out["summary"][m]["mean_speed_common"] = float(np.mean(vals)) if vals else None
    if pair["olae"]:
        o, g = np.array(pair["olae"]), np.array(pair["gn"])
        out["gn_vs_olae"] = {"cases": int(o.size), "gn_better_fraction": float(np.mean(g < o)),
                             "median_speed_ratio_gn_over_olae": float(np.median(g / np.maximum(o, 1e-300))),
                             "mean_speed_olae": float(o.mean()), "mean_speed_gn": float(g.mean())}
    if pair["sq"]:
        q, g = np.array(pair["sq"]), np.array(pair["gn_sq"])
        out["gn_vs_sqpnp"] = {"cases": int(q.size), "median_speed_ratio_gn_over_sqpnp":
                              float(np.median(g / np.maximum(q, 1e-300))), "gn_better_fraction": float(np.mean(g < q))}
    out["visible_count_histogram"] = {str(k): int(v) for k, v in zip(*np.unique(n_vis, return_counts=True))}
    out["cone_visibility"] = {"fraction_below_4": float(np.mean(np.array(n_cone) < 4)),
                              "histogram": {str(k): int(v) for k, v in zip(*np.unique(n_cone, return_counts=True))}}
    return out


def _cell(noise, target, rm, sg, m):
    for row in noise["cells"]:
        if row["target"] == target and row["range_m"] == rm and row["sigma_px"] == sg:
            return row["methods"].get(m)
    return None


def noise_tables(nz: dict, cfg_head_range: float, cfg_head_sigma: float, md: bool = False) -> str:
    tab = _md_table if md else _table
    parts = []
    rows = []
    for m, s in nz["summary"].items():
        rows.append([m, s["estimates"], s["failures"], s["not_applicable"], _fmt(s["median_rot_deg"]),
                     _fmt(s["median_pos"]), _fmt(s["median_speed"]), _fmt(s["mean_speed"]),
                     _fmt(s.get("median_speed_common")), _fmt(s.get("mean_speed_common")),
                     _fmt(s["median_ns_per_estimate"] / 1000 if s["median_ns_per_estimate"] else None, ".1f"),
                     (f"{s['c_loop_ns_per_estimate'] / 1000:.2f} / {s['c_loop_cpu_ns_per_estimate'] / 1000:.2f}"
                      if s.get("c_loop_ns_per_estimate") else "")])
    parts.append(("**" if md else "") + f"Noise study on camera {nz['camera']}: all cells "
                 f"(sigma {nz['sigmas_px']} px, range {nz['ranges_m']} m, {', '.join(nz['targets'])}, "
                 f"{nz['attitudes']} attitudes)" + ("**" if md else "") + "\n")
    parts.append(tab(["method", "estimates", "fail", "n/a", "med rot deg", "med pos/range", "med SPEED",
                      "mean SPEED", f"med SPEED common ({nz.get('common_cases', 0)})", "mean SPEED common", "us/call (Python)", "us/estimate C loop (wall / cpu)"], rows))
    # headline: vs noise at a fixed range, vs range at a fixed sigma
    rng_h = cfg_head_range if cfg_head_range in nz["ranges_m"] else nz["ranges_m"][len(nz["ranges_m"]) // 2]
    sg_h = cfg_head_sigma if cfg_head_sigma in nz["sigmas_px"] else nz["sigmas_px"][len(nz["sigmas_px"]) // 2]
    for tname in nz["targets"]:
        for label, keys in ((f"{tname}, range {rng_h} m: median SPEED score vs sigma (px)",
                             [(rng_h, s) for s in nz["sigmas_px"]]),
                            (f"{tname}, sigma {sg_h} px: median SPEED score vs range (m)",
                             [(r, sg_h) for r in nz["ranges_m"]])):
            rows = []
            for m in nz["methods"]:
                vals = []
                for rm, sg in keys:
                    c = _cell(nz, tname, rm, sg, m)
                    vals.append(_fmt(c.get("median_speed")) if c and "median_speed" in c else "-")
                rows.append([m] + vals)
            heads = ["method"] + [str(k[1] if "sigma (px)" in label else k[0]) for k in keys]
            parts.append("\n" + ("**" + label + "**\n" if md else label + "\n"))
            parts.append(tab(heads, rows))
    notes = ["Columns 'common': over the cases that every method except IPPE_SQUARE solved (IPPE_SQUARE: those of "
             "them with a whole square face in view), the fair comparison; the other columns are over each "
             "method's own successes."]
    for m, s in nz["summary"].items():
        for msg, cnt in s.get("opencv_errors", {}).items():
            notes.append(f"{m}: {cnt} estimates refused: {msg}")
    notes.append("us/call (Python): median wall time of one call from Python, per case (cache-cold: the calls "
                 "alternate between methods). us/estimate (C loop): all the study's frames through "
                 "op_estimate_pose_batch (runs of equal visible counts four at a time in lanes). 'P3P + 4th point' is NumPy glue around the C P3P (pipeline.bench.p3p_only), so "
                 "its time is not comparable.")
    parts.append("\n" + "\n".join(("- " if md else "") + n for n in notes))
    g = nz.get("gn_vs_olae")
    if g:
        parts.append(f"\nGauss-Newton vs P3P + OLAE (ch. V.H): GN has the lower SPEED score in "
                     f"{100 * g['gn_better_fraction']:.1f} % of {g['cases']} cases; median ratio GN/OLAE "
                     f"{g['median_speed_ratio_gn_over_olae']:.3f}; mean score OLAE {g['mean_speed_olae']:.4g}, "
                     f"GN {g['mean_speed_gn']:.4g}.")
    q = nz.get("gn_vs_sqpnp")
    if q:
        parts.append(f"Gauss-Newton vs OpenCV SQPNP (globally optimal PnP) on the {q['cases']} cases both solved: "
                     f"median SPEED ratio GN/SQPNP {q['median_speed_ratio_gn_over_sqpnp']:.3f}, GN lower in "
                     f"{100 * q['gn_better_fraction']:.1f} %.")
    return "\n".join(parts)


# --------------------------------------------------------------------------- part 4: pose stage

def _pose_frames(target, camera, n_frames: int, view: str, rng, sigma: float = 0.5, distance: float = 5.0):
    """Frames of a 3U target seen near end-on (the 4 end-face emitters detected) or near corner-on
    (7 detected: all but the far vertex), tilted up to 20 degrees, ``sigma`` px pixel noise."""
    from .protocol import random_rotations

    P = target.positions
    half = np.asarray(target.box) / 2
    if view == "end":
        d_body = np.array([0.0, 0.0, 1.0])
    else:
        d_body = half / np.linalg.norm(half)
    # camera centre along d_body; small random roll/tilt keeps the visible set
    R = np.empty((n_frames, 3, 3))
    t = np.empty((n_frames, 3))
    small = random_rotations(n_frames, rng)
    for i in range(n_frames):
        # a rotation taking d_body to -z_cam (camera looks at the target along +z)
        z = -d_body
        x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R0 = np.stack([x, y, z])  # rows: camera axes in body coordinates
        # tilt by at most 20 degrees (axis-angle of a random rotation, scaled)
        w, V = np.linalg.eig(small[i])
        ang = math.acos(np.clip((np.trace(small[i]) - 1) / 2, -1, 1))
        axis = np.real(V[:, np.argmin(np.abs(w - 1))])
        a = math.radians(20.0) * ang / math.pi
        Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        Rs = np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx
        R[i] = Rs @ R0
        t[i] = np.array([0.0, 0.0, distance])
    X = np.einsum("fij,nj->fni", R, P) + t[:, None, :]
    s = np.sign(P)
    if view == "end":  # the 4 emitters of the +z end face are the ones detected
        keep = s[:, 2] > 0
    else:  # all but the far vertex
        keep = ~np.all(s == -np.sign(d_body), axis=1)
    vis = np.broadcast_to(keep, X.shape[:-1]).copy()
    uv = camera.project(X) + sigma * rng.standard_normal(X.shape[:-1] + (2,))
    b = np.full(X.shape, np.nan)
    b[vis] = camera.bearings(uv[vis])
    return {"R": R, "t": t, "vis": vis, "uv": uv, "b": b}


def run_pose(cfg: Config, prog: Progress) -> dict:
    import cv2

    from . import _core
    from .camera import load_camera
    from .solve import _target_blob, estimate_pose
    from .target import load_target

    out = {"target": "3u", "camera": cfg.camera, "frames": cfg.pose_frames, "noise_px": 0.5, "range_m": 5.0,
           "rows": []}
    target = load_target("3u")
    camera = load_camera(cfg.camera)
    rng = np.random.default_rng(cfg.seed + 200)
    P = target.positions
    K, dist = camera.K, camera.dist
    for view, nvis in (("end", 4), ("corner", 7)):
        fr = _pose_frames(target, camera, cfg.pose_frames, view, rng)
        counts = fr["vis"].sum(axis=1)
        keep = counts == nvis
        b, vis, uv = fr["b"][keep], fr["vis"][keep], fr["uv"][keep]
        Rt, tt = fr["R"][keep], fr["t"][keep]
        row = {"visible": nvis, "frames": int(keep.sum())}
        if keep.any():
            # flags of op_estimate_pose (pose.h): 1 Gauss-Newton, 4 no object-space Newton step
            for label, kw, flag in (("estimate_pose", {}, 0), ("estimate_pose + GN", {"gauss_newton": True}, 1),
                                    ("estimate_pose, newton_step=False", {"newton_step": False}, 4)):
                t0 = time.perf_counter_ns()
                res = estimate_pose(b, target, visible=vis, **kw)
                dt = time.perf_counter_ns() - t0
                R, t = _pose_out(res)
                e = speed_terms(R, t, Rt, tt)
                row[label + " batch ns/frame"] = dt / b.shape[0]
                row[label + " per call ns"] = _per_call_ns(
                    lambda: estimate_pose(b[0], target, visible=vis[0], **kw), cfg.pose_calls)
                row[label + " median rot deg"] = float(np.nanmedian(e["rot_deg"]))
                row[label + " median pos"] = float(np.nanmedian(e["pos"]))
                m = min(b.shape[0], 1000)
                reps = max(1, cfg.pose_frames // m)
                # the batch (four frames at a time in lanes) and one op_estimate_pose call per frame, alternated
                bb, vv = np.ascontiguousarray(b[:m]), np.ascontiguousarray(vis[:m], dtype=np.uint8)
                runs = {True: [], False: []}
                for _ in range(2):
                    for batch in (True, False):
                        runs[batch].append(_core.bench_pose(_target_blob(target), bb, vv, flag, reps, cfg.rounds,
                                                            batch)[0])
                row[label + " C loop ns/frame"] = float(min(r[0].min() for r in runs[True]))
                row[label + " C loop cpu ns/frame"] = float(min(r[1].min() for r in runs[True]))
                row[label + " C one frame per call cpu ns/frame"] = float(min(r[1].min() for r in runs[False]))
        idx = np.flatnonzero(vis[0])
        obj = np.ascontiguousarray(P[idx])
        img = np.ascontiguousarray(uv[0, idx])
        flags = [("AP3P", cv2.SOLVEPNP_AP3P)] if nvis == 4 else []
        flags.append(("SQPNP", cv2.SOLVEPNP_SQPNP))
        for name, flag in flags:
            row[f"cv2.solvePnP {name} per call ns"] = _per_call_ns(
                lambda: cv2.solvePnP(obj, img, K, dist, flags=flag), cfg.pose_calls)
            m = min(b.shape[0], 1000)
            Rs, ts = np.full((m, 3, 3), np.nan), np.full((m, 3), np.nan)
            for i in range(m):
                ok, rv, tv = cv2.solvePnP(obj, np.ascontiguousarray(uv[i, idx]), K, dist, flags=flag)
                if ok:
                    Rs[i], ts[i] = _cv_pose(rv, tv)
            e = speed_terms(Rs, ts, Rt[:m], tt[:m])
            row[f"cv2.solvePnP {name} median rot deg"] = float(np.nanmedian(e["rot_deg"]))
            row[f"cv2.solvePnP {name} median pos"] = float(np.nanmedian(e["pos"]))
        out["rows"].append(row)
        prog.step(f"pose {nvis} visible", 3)
    return out


def pose_table(ps: dict, md: bool = False) -> str:
    keys = []
    for r in ps["rows"]:
        for k in r:
            if k not in ("visible", "frames") and k not in keys:
                keys.append(k)
    rows = []
    for k in keys:
        vals = []
        for r in ps["rows"]:
            v = r.get(k)
            vals.append(_fmt(v, ".0f" if k.endswith("ns") or "ns/" in k else ".3g") if v is not None else "-")
        rows.append([k] + vals)
    heads = ["3U, camera " + ps["camera"]] + [f"{r['visible']} visible ({r['frames']} frames)" for r in ps["rows"]]
    note = f"\n{ps['note']}" if ps.get("note") else ""
    r4 = next((r for r in ps["rows"] if r["visible"] == 4), None)
    if r4 and "estimate_pose C loop ns/frame" in r4:
        c, call = r4["estimate_pose C loop cpu ns/frame"], r4["estimate_pose per call ns"]
        c_max, call_max = TARGETS["estimate_pose_4_batch_ns_max"], TARGETS["estimate_pose_call_ns_max"]
        one = r4.get("estimate_pose C one frame per call cpu ns/frame", float("nan"))
        note += (f"\n\nestimate_pose, 4 visible: {c:.0f} ns/frame in a C batch, thread CPU time (target <= "
                 f"{c_max:.0f}: {'met' if c <= c_max else 'NOT met'}; frames four at a time in lanes, {one:.0f} ns "
                 f"with one op_estimate_pose call per frame), {call / 1000:.1f} us per call from Python "
                 f"(target <= {call_max / 1000:.0f}: {'met' if call <= call_max else 'NOT met'})")
    return (_md_table if md else _table)(heads, rows) + note


# --------------------------------------------------------------------------- plots and files

def _plots(report: dict, folder: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    nz = report.get("noise")
    if nz and nz["cells"]:
        for axis_name, xs, fixed_key, fixed_val in (
                ("sigma_px", nz["sigmas_px"], "range_m", report["config"]["headline_range"]),
                ("range_m", nz["ranges_m"], "sigma_px", report["config"]["headline_sigma"])):
            pool = nz["ranges_m"] if fixed_key == "range_m" else nz["sigmas_px"]
            if fixed_val not in pool:
                fixed_val = pool[len(pool) // 2]
            fig, axes = plt.subplots(2, len(nz["targets"]), figsize=(6 * len(nz["targets"]), 8), squeeze=False)
            for j, tname in enumerate(nz["targets"]):
                for i, (metric, ylabel) in enumerate((("median_rot_deg", "median rotation error (deg)"),
                                                      ("median_pos", "median |dt| / range"))):
                    ax = axes[i][j]
                    for m in nz["methods"]:
                        ys = []
                        for x in xs:
                            rm, sg = (fixed_val, x) if axis_name == "sigma_px" else (x, fixed_val)
                            c = _cell(nz, tname, rm, sg, m)
                            ys.append(c.get(metric, np.nan) if c else np.nan)
                        if np.any(np.isfinite(ys)):
                            ax.plot(xs, ys, marker="o", label=m)
                    ax.set_xscale("log")
                    ax.set_yscale("log")
                    ax.set_xlabel("pixel noise sigma (px)" if axis_name == "sigma_px" else "range (m)")
                    ax.set_ylabel(ylabel)
                    ax.set_title(f"{tname}, {fixed_key.replace('_', ' ')} = {fixed_val}, camera {nz['camera']}")
                    ax.grid(True, which="both", alpha=0.3)
            axes[0][0].legend(fontsize=8)
            fig.tight_layout()
            name = "noise_vs_sigma.png" if axis_name == "sigma_px" else "noise_vs_range.png"
            fig.savefig(os.path.join(folder, name), dpi=110)
            plt.close(fig)
            files.append(name)
    acc = report.get("accuracy")
    if acc and acc.get("hist"):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        bins = np.asarray(acc["hist_bins_log10"])
        for ax, u in zip(axes, ("1", "3")):
            for name, counts in acc["hist"].get(u, {}).items():
                ax.stairs(counts, bins, label=name)
            th = THESIS_ACCURACY[int(u)]["kneip"]
            ax.axvline(math.log10(th["median"]), color="k", ls="--", lw=0.8, label="thesis Kneip median")
            ax.axvline(math.log10(th["max"]), color="k", ls=":", lw=0.8, label="thesis Kneip max")
            ax.set_yscale("log")
            ax.set_xlabel("log10 worst-corner error (exact zeros in the first bin)")
            ax.set_ylabel("trials")
            ax.set_title(f"P3P accuracy, u = {u}")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(folder, "accuracy_hist.png"), dpi=110)
        plt.close(fig)
        files.append("accuracy_hist.png")
    tm = report.get("time")
    if tm and tm["p3p"].get("3", {}).get("batch"):
        labels, wall, cpu = [], [], []
        for u in ("3", "1"):
            for v, r in tm["p3p"].get(u, {}).get("batch", {}).items():
                if isinstance(r, dict):
                    labels.append(f"{v} u={u}")
                    wall.append(r["ns"])
                    cpu.append(r["cpu_ns"])
        for v, r in tm["p3p"]["3"].get("thesis_solvers", {}).get("batch", {}).items():
            if v in THESIS_SOLVERS:  # the thesis's solvers as written, same problems
                labels.append(f"{v} (as written) u=3")
                wall.append(r["ns"])
                cpu.append(r["cpu_ns"])
        for k, r in tm["olae"].items():
            if r.get("100_problems"):
                for name in ("olae", "olae_tailored"):
                    labels.append(f"{name} {k}")
                    wall.append(r["100_problems"][name]["ns"])
                    cpu.append(r["100_problems"][name]["cpu_ns"])
        x = np.arange(len(labels))
        fig, ax = plt.subplots(figsize=(max(8, len(labels) * 0.8), 5))
        ax.bar(x - 0.2, wall, 0.4, label="CLOCK_MONOTONIC (least disturbed round)")
        ax.bar(x + 0.2, cpu, 0.4, label="thread CPU time")
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=40, ha="right", fontsize=8)
        ax.set_ylabel("ns per solve (C loop)")
        ax.set_title("Solver time on this machine (P3P: batch of distinct problems; OLAE: 100 problems)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(folder, "time.png"), dpi=110)
        plt.close(fig)
        files.append("time.png")
    return files


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o):
    """NaN/inf -> strings so report.json is strict JSON."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)):
        f = float(o)
        return f if math.isfinite(f) else ("inf" if f > 0 else "-inf" if f < 0 else "nan")
    if isinstance(o, np.integer):
        return int(o)
    return o


def headline(report: dict) -> list[str]:
    """The few numbers a README quotes."""
    out = []
    acc = report.get("accuracy")
    if acc:
        for u in (1, 3):
            r = next((r for r in acc["rows"] if r["u"] == u and r["solver"] == "kneip_orthogonal"
                      and r["subset"] == "all"), None)
            if r:
                th = THESIS_ACCURACY[u]["kneip"]
                out.append(f"P3P accuracy u={u} (kneip_orthogonal, {r['trials']} trials): {r['misses']} misses, "
                           f"median {r['median']:.3g}, max {r['max']:.3g} (thesis Kneip: median "
                           f"{th['median']:.3g}, max {th['max']:.3g})")
    tm = report.get("time")
    if tm:
        b = tm["p3p"].get("3", {}).get("batch")
        if b:
            n = b["kneip_normalized"]
            out.append(f"P3P time, {b.get('size')} distinct problems, u=3, thread CPU (wall) ns: kneip "
                       f"{b['kneip']['cpu_ns']:.0f} ({b['kneip']['ns']:.0f}), normalized {n['cpu_ns']:.0f} "
                       f"({n['ns']:.0f}), orthogonal {b['kneip_orthogonal']['cpu_ns']:.0f} "
                       f"({b['kneip_orthogonal']['ns']:.0f}); orthogonal/kneip "
                       f"{b['kneip_orthogonal']['cpu_ns'] / b['kneip']['cpu_ns']:.2f} (target 0.5, thesis 0.53); "
                       f"orthogonal vs normalized -{_pct_reduction(n['cpu_ns'], b['kneip_orthogonal']['cpu_ns']):.1f} %"
                       f" (thesis -42.0 %)")
        th = tm["p3p"].get("3", {}).get("thesis_solvers", {}).get("batch")
        if th:
            k11 = th["kneip_2011"]["cpu_ns"]
            py = tm["p3p"]["3"]["thesis_solvers"].get("interpreted")
            pyr = (f"; in plain Python {py['orthogonal_2011']['cpu_ns'] / py['kneip_2011']['cpu_ns']:.2f}"
                   if py else "")
            out.append(f"The thesis's solvers as written, in C, {th['size']} distinct problems, u=3, thread CPU ns: "
                       f"kneip_2011 {k11:.0f}, orthogonal_2011 {th['orthogonal_2011']['cpu_ns']:.0f} (ratio "
                       f"{th['orthogonal_2011']['cpu_ns'] / k11:.2f}; N = I: "
                       f"{th['orthogonal_2011, N = I']['cpu_ns'] / k11:.2f}{pyr}); thesis MATLAB 0.53")
        ol = tm["olae"].get("rect u=3", {}).get("100_problems")
        if ol:
            g, t_ = ol["olae"], ol["olae_tailored"]
            out.append(f"OLAE time, 100 problems, rect u=3, thread CPU (wall) ns: general {g['cpu_ns']:.0f} "
                       f"({g['ns']:.0f}), tailored {t_['cpu_ns']:.0f} ({t_['ns']:.0f}); tailored/general "
                       f"{t_['cpu_ns'] / g['cpu_ns']:.2f} (target 0.9, thesis 0.91)")
    nz = report.get("noise")
    if nz and nz.get("common_cases"):
        sm = nz["summary"]
        keys = ["P3P + 4th point", "P3P + OLAE, no Newton step (thesis)", "P3P + OLAE", "P3P + OLAE + GN", "cv2 AP3P (4 pts)",
                "cv2 SQPNP (all visible)",
                "cv2 ITERATIVE (all visible)"]
        out.append(f"Noise study, median SPEED score over the {nz['common_cases']} cases all methods solved: " +
                   ", ".join(f"{k} {sm[k]['median_speed_common']:.3g}" for k in keys
                             if sm[k].get("median_speed_common") is not None))
        g = nz.get("gn_vs_olae")
        if g:
            out.append(f"Gauss-Newton beats P3P + OLAE in {100 * g['gn_better_fraction']:.0f} % of cases "
                       f"(median SPEED ratio {g['median_speed_ratio_gn_over_olae']:.2f}); GN/SQPNP median ratio "
                       f"{nz.get('gn_vs_sqpnp', {}).get('median_speed_ratio_gn_over_sqpnp', float('nan')):.3f}")
    ps = report.get("pose")
    if ps:
        parts = []
        for r in ps["rows"]:
            if "estimate_pose C loop cpu ns/frame" in r:
                parts.append(f"{r['visible']} emitters {r['estimate_pose C loop cpu ns/frame']:.0f} ns/frame in C, "
                             f"{r['estimate_pose per call ns'] / 1000:.1f} us per call from Python")
        if parts:
            ap3p = next((r.get("cv2.solvePnP AP3P per call ns") for r in ps["rows"] if r["visible"] == 4), None)
            out.append("estimate_pose: " + "; ".join(parts) +
                       (f" (cv2.solvePnP AP3P: {ap3p / 1000:.1f} us per call)" if ap3p else ""))
    return out


def render_text(report: dict, md: bool = False) -> str:
    h = (lambda s: f"\n## {s}\n") if md else (lambda s: f"\n=== {s} ===")
    parts = []
    if md:
        m = report["machine"]
        parts.append("# orthopose bench report\n")
        parts.append(f"Command: `{report['command']}`  \nDate (UTC): {report['date_utc']}  \n"
                     f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; lanes build: "
                     f"{m.get('lanes_build', '?')}  \n"
                     f"Versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v) +
                     f"  \nGit: {m.get('git_commit')}  \nSeed: {report['config']['seed']}, "
                     f"quick: {report['config']['quick']}, wall time {report['wall_s']:.1f} s  \n"
                     f"Load average (1, 5, 15 min) at start {m.get('loadavg_at_start')}, at end "
                     f"{report.get('loadavg_at_end')} (other work on the machine inflates wall-clock times; "
                     "the thread-CPU-time columns are robust to it)\n")
    if "accuracy" in report:
        acc = report["accuracy"]
        parts.append(h(f"P3P accuracy (thesis Tables 2 and 3), {acc['trials']} trials per u"))
        parts.append(accuracy_table(acc, md))
        parts.append(f"\n'(in front)': only trials whose 3 points lie in front of the camera "
                     f"(fraction u=1: {acc['front_fraction']['1']:.3f}, u=3: {acc['front_fraction']['3']:.3f}); "
                     "OpenCV takes image points and cannot express the others. Thesis columns: its MATLAB Kneip.")
    if "time" in report:
        parts.append(h("Solver time (thesis Tables 7 to 10)"))
        parts.append(report["time"]["method"] + "\n")
        parts.append(time_tables(report["time"], md))
    if "noise" in report:
        parts.append(h("Noise study (the open question of ch. V.H)"))
        parts.append(report["noise"]["metric"] + " Visibility: " + report["noise"]["visibility"] + ".\n")
        parts.append(noise_tables(report["noise"], report["config"]["headline_range"],
                                  report["config"]["headline_sigma"], md))
        if md:
            parts.append("\n![error vs noise](noise_vs_sigma.png)\n\n![error vs range](noise_vs_range.png)\n")
    if "pose" in report:
        parts.append(h("Pose stage end to end"))
        parts.append(pose_table(report["pose"], md))
    lines = headline(report)
    if lines:
        parts.append(h("Headline"))
        parts.append("\n".join(("- " if md else "") + ln for ln in lines))
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- command line

def _parse_only(only: str | None) -> list[str]:
    if only is None:
        return list(PARTS)
    want = [p.strip() for p in only.split(",") if p.strip()]
    bad = [p for p in want if p not in PARTS]
    if bad or not want:
        raise UserError(f"--only: unknown part {', '.join(repr(b) for b in bad) or repr(only)}; "
                        f"choose from {', '.join(PARTS)} (comma-separated)")
    return [p for p in PARTS if p in want]


class _Staging:
    """Write into a temporary folder beside --out; move into place only when complete."""

    def __init__(self, out: str):
        self.out = os.path.abspath(out)
        if os.path.exists(self.out) and not os.path.isdir(self.out):
            raise UserError(f"--out {out}: exists and is not a directory")
        anc = self.out if os.path.isdir(self.out) else os.path.dirname(self.out)
        while not os.path.isdir(anc):
            if os.path.exists(anc):
                raise UserError(f"--out {out}: {anc} is a file, not a directory")
            parent = os.path.dirname(anc)
            if parent == anc:
                break
            anc = parent
        if not os.access(anc, os.W_OK | os.X_OK):
            raise UserError(f"--out {out}: cannot write in {anc} (permission denied); choose another folder")
        try:
            self.tmp = tempfile.mkdtemp(prefix=".orthopose-bench-", dir=anc)
        except OSError as exc:
            raise UserError(f"--out {out}: cannot write in {anc} ({exc.strerror}); choose another folder") from None

    def commit(self):
        if os.path.isdir(self.out):
            for name in os.listdir(self.tmp):
                os.replace(os.path.join(self.tmp, name), os.path.join(self.out, name))
            os.rmdir(self.tmp)
        else:
            os.makedirs(os.path.dirname(self.out), exist_ok=True)
            os.rename(self.tmp, self.out)
        self.tmp = None

    def abort(self):
        if self.tmp and os.path.isdir(self.tmp):
            shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp = None


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="solver accuracy and timing study (thesis Tables 2-3, 7-10; ch. V.H noise study)",
        description=("Re-measure the thesis's tables in compiled code, beside OpenCV: P3P accuracy (Tables 2, 3), "
                     "solver time timed inside C (Tables 7-10; the thesis's own two solvers, written as it "
                     "describes them, timed beside ours), the ch. V.H noise study (P3P, OLAE, "
                     "Gauss-Newton vs OpenCV, ESA SPEED score) and the pose stage end to end. "
                     "Prints tables; --out writes report.md, report.json and PNG plots."))
    p.add_argument("--only", metavar="PARTS", default=None,
                   help=f"run only these parts, comma-separated: {', '.join(PARTS)} (default: all)")
    p.add_argument("--trials", type=int, default=None,
                   help="accuracy trials per aspect ratio (default 100000; --quick: 2000)")
    p.add_argument("--quick", action="store_true", help="small counts: a smoke test that runs in seconds")
    p.add_argument("--out", metavar="DIR", default=None, help="write report.md, report.json and plots here")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--camera", default="mv1280", help="camera preset or YAML file for the noise study "
                                                     "and the pose stage (default mv1280)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    parts = _parse_only(args.only)
    if args.trials is not None and args.trials <= 0:
        raise UserError(f"--trials must be a positive number, got {args.trials}")
    from .camera import load_camera

    load_camera(args.camera)  # fail early on a bad camera
    staging = _Staging(args.out) if args.out else None
    try:
        cfg = Config.make(args.quick, args.trials, args.seed, args.camera, not args.no_progress)
        weights = {"accuracy": 25, "time": 40, "noise": 10 * len(cfg.noise_targets), "pose": 6}
        prog = Progress(sum(weights[p] for p in parts), cfg.progress)
        t_start = time.perf_counter()
        report = {"command": "orthopose bench " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["bench"]
                  else "orthopose bench (" + " ".join(f"--{k}={v}" for k, v in vars(args).items()
                                                      if k not in ("func", "command")) + ")",
                  "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
                  "machine": machine_info(),
                  "config": {k: v for k, v in vars(cfg).items() if k != "extra"}, "parts": parts}
        runners = {"accuracy": run_accuracy, "time": run_time, "noise": run_noise, "pose": run_pose}
        try:
            for part in parts:
                report[part] = runners[part](cfg, prog)
        finally:
            prog.close()
        report["wall_s"] = time.perf_counter() - t_start
        report["headline"] = headline(report)
        try:
            report["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
        except OSError:
            pass
        print(render_text(report))
        if staging:
            report["plots"] = _plots(report, staging.tmp)
            with open(os.path.join(staging.tmp, "report.json"), "w") as fh:
                json.dump(_clean(report), fh, indent=1, default=_json_default, allow_nan=False)
            with open(os.path.join(staging.tmp, "report.md"), "w") as fh:
                fh.write(render_text(report, md=True))
            staging.commit()
            print(f"wrote {args.out}: report.md, report.json, " + ", ".join(report["plots"]))
        return 0
    finally:
        if staging:
            staging.abort()
