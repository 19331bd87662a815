"""Calibration report: ``report.json`` (every figure), ``report.md`` and PNG plots.

Plots (matplotlib, Agg): ``per_view_rms.png`` (bar chart, rejected views in
red), ``coverage.png`` (heat map of the used corners on a grid of cells and the
fraction of cells reached), ``residuals.png`` (scatter of residual vectors and
a quiver plot over the image), ``uncertainty.png`` (1-sigma projection
uncertainty map, see :func:`calib.calibrate.uncertainty_map`).
"""
from __future__ import annotations

import json
import os

import numpy as np

from .calibrate import PARAM_NAMES, CalibResult, theta_of, uncertainty_map

COVERAGE_GRID = (8, 6)  # cells across, down


def coverage(points: np.ndarray, width: int, height: int, grid=COVERAGE_GRID):
    """Corner count per cell ``(rows, cols)`` and the fraction of cells with at least one corner."""
    gw, gh = grid
    H = np.zeros((gh, gw), int)
    if len(points):
        ci = np.clip((points[:, 0] + 0.5) * gw / width, 0, gw - 1e-9).astype(int)
        ri = np.clip((points[:, 1] + 0.5) * gh / height, 0, gh - 1e-9).astype(int)
        np.add.at(H, (ri, ci), 1)
    return H, float(np.mean(H > 0))


def _atomic(path: str, write):
    tmp = f"{path}.tmp{os.getpid()}{os.path.splitext(path)[1]}"
    write(tmp)
    os.replace(tmp, path)


def build_report(result: CalibResult, detections: list, board, settings: dict) -> dict:
    cam = result.camera
    names = PARAM_NAMES[result.model]
    th = theta_of(cam)
    pts = np.concatenate(result.points)
    H, frac = coverage(pts, cam.width, cam.height)
    us, vs, sig = uncertainty_map(cam, result.cov)
    res = np.concatenate(result.residuals)
    per_view = []
    used = {i: k for k, i in enumerate(result.views)}
    rej = {r["index"]: r for r in result.rejected}
    for i, d in enumerate(detections):
        e = {"file": d.path, "status": "used" if i in used else ("rejected" if i in rej else "skipped"),
             "corners": d.n, "subpix_half_window_px": d.window}
        if i in used:
            e["rms_px"] = float(result.per_view_rms[used[i]])
            e["corners_dropped"] = result.dropped_corners.get(i, 0)
            e["rvec"] = [float(v) for v in result.rvecs[used[i]]]
            e["tvec_m"] = [float(v) for v in result.tvecs[used[i]]]
        elif i in rej:
            e["rms_px"] = rej[i]["rms"]
            e["reason"] = rej[i]["reason"]
        else:
            e["reason"] = d.reason
        per_view.append(e)
    return {
        "board": {"spec": board.spec, "description": board.describe(), "legacy": board.legacy},
        "model": result.model,
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_matrix": [[float(v) for v in row] for row in cam.K],
        "distortion_coefficients": [float(v) for v in cam.dist],
        "parameters": {n: float(v) for n, v in zip(names, th)},
        "std_1sigma": result.std,
        "std_1sigma_opencv": result.std_opencv,
        "covariance": [[float(v) for v in row] for row in result.cov],
        "rms_px": result.rms,
        "residual_sigma_px": result.sigma_px,
        "n_views_total": len(detections),
        "n_views_used": len(result.views),
        "n_views_rejected": len(result.rejected),
        "n_views_skipped": sum(1 for d in detections if not d.ok),
        "n_corners_used": int(len(pts)),
        "views": per_view,
        "rejection_rule": settings.get("rejection_rule"),
        "rounds": result.rounds,
        "coverage": {"grid_cells": list(COVERAGE_GRID), "fraction_of_cells_reached": frac,
                     "counts": H.tolist()},
        "projection_uncertainty_px": {"max": float(sig.max()), "median": float(np.median(sig)),
                                      "min": float(sig.min()), "centre": float(sig[sig.shape[0] // 2,
                                                                                   sig.shape[1] // 2]),
                                      "grid_u": us.tolist(), "grid_v": vs.tolist(),
                                      "sigma": sig.tolist()},
        "residual_mean_px": [float(v) for v in res.mean(axis=0)],
        "settings": settings,
    }, (pts, H, us, vs, sig, res)


def _plots(outdir: str, result: CalibResult, detections, rep: dict, extra):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts, H, us, vs, sig, res = extra
    cam = result.camera
    # per-view RMS
    fig, ax = plt.subplots(figsize=(max(6, 0.3 * len(detections)), 3.5))
    labels, vals, cols = [], [], []
    for v in rep["views"]:
        if "rms_px" in v:
            labels.append(os.path.basename(v["file"]))
            vals.append(v["rms_px"])
            cols.append("tab:blue" if v["status"] == "used" else "tab:red")
    ax.bar(range(len(vals)), vals, color=cols)
    ax.set_xticks(range(len(vals)))
    ax.set_xticklabels(labels, rotation=90, fontsize=6)
    ax.axhline(result.rms, color="k", lw=0.8, ls="--", label=f"overall RMS {result.rms:.3f} px")
    if result.rounds:
        ax.axhline(result.rounds[-1]["threshold"], color="tab:red", lw=0.8, ls=":", label="rejection threshold")
    ax.set_ylabel("view RMS (px)")
    ax.set_title("per-view reprojection RMS (red: rejected)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    _atomic(os.path.join(outdir, "per_view_rms.png"), lambda p: fig.savefig(p, dpi=110))
    plt.close(fig)
    # coverage
    fig, ax = plt.subplots(figsize=(6.4, 4.8 * cam.height / cam.width + 0.8))
    im = ax.imshow(H, extent=(-0.5, cam.width - 0.5, cam.height - 0.5, -0.5), cmap="viridis",
                   interpolation="nearest")
    ax.plot(pts[:, 0], pts[:, 1], ".", ms=1, color="w", alpha=0.5)
    fig.colorbar(im, ax=ax, label="corners per cell")
    ax.set_title(f"corner coverage: {100 * rep['coverage']['fraction_of_cells_reached']:.0f} % of "
                 f"{H.shape[1]}x{H.shape[0]} cells reached")
    ax.set_xlim(-0.5, cam.width - 0.5)
    ax.set_ylim(cam.height - 0.5, -0.5)
    fig.tight_layout()
    _atomic(os.path.join(outdir, "coverage.png"), lambda p: fig.savefig(p, dpi=110))
    plt.close(fig)
    # residuals
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.6))
    a1.plot(res[:, 0], res[:, 1], ".", ms=2, alpha=0.6)
    lim = max(1e-3, float(np.max(np.abs(res))) * 1.1)
    a1.set_xlim(-lim, lim)
    a1.set_ylim(lim, -lim)
    a1.set_aspect("equal")
    a1.set_xlabel("du (px)")
    a1.set_ylabel("dv (px)")
    a1.set_title(f"residuals (detected - model), RMS {result.rms:.3f} px")
    scale = 0.015 * cam.width / max(1e-9, float(np.sqrt(np.mean(np.sum(res ** 2, 1)))))
    a2.quiver(pts[:, 0], pts[:, 1], res[:, 0] * scale, -res[:, 1] * scale, angles="xy", scale_units="xy",
              scale=1, width=0.002)
    a2.set_xlim(-0.5, cam.width - 0.5)
    a2.set_ylim(cam.height - 0.5, -0.5)
    a2.set_aspect("equal")
    a2.set_title(f"residual vectors over the image (x{scale:.0f})")
    fig.tight_layout()
    _atomic(os.path.join(outdir, "residuals.png"), lambda p: fig.savefig(p, dpi=110))
    plt.close(fig)
    # uncertainty
    fig, ax = plt.subplots(figsize=(6.4, 4.8 * cam.height / cam.width + 0.8))
    im = ax.imshow(sig, extent=(us[0], us[-1], vs[-1], vs[0]), cmap="magma", interpolation="bilinear")
    cs = ax.contour(us, vs, sig, colors="w", linewidths=0.6)
    ax.clabel(cs, fontsize=6, fmt="%.2g")
    ax.plot(pts[:, 0], pts[:, 1], ".", ms=0.8, color="c", alpha=0.4)
    fig.colorbar(im, ax=ax, label="1-sigma projection uncertainty (px)")
    ax.set_title("projection uncertainty from the intrinsic covariance")
    fig.tight_layout()
    _atomic(os.path.join(outdir, "uncertainty.png"), lambda p: fig.savefig(p, dpi=110))
    plt.close(fig)


def _markdown(rep: dict) -> str:
    p, s = rep["parameters"], rep["std_1sigma"]
    L = [f"# Calibration report", "",
         f"- board: {rep['board']['description']} (`{rep['board']['spec']}`)",
         f"- model: `{rep['model']}`, image {rep['image_width']}x{rep['image_height']}",
         f"- views: {rep['n_views_total']} given, {rep['n_views_used']} used, {rep['n_views_rejected']} rejected "
         f"as outliers, {rep['n_views_skipped']} without a usable board; {rep['n_corners_used']} corners",
         f"- RMS reprojection error: **{rep['rms_px']:.4f} px**",
         f"- corner coverage: {100 * rep['coverage']['fraction_of_cells_reached']:.0f} % of a "
         f"{rep['coverage']['grid_cells'][0]}x{rep['coverage']['grid_cells'][1]} grid of cells",
         f"- projection uncertainty (1-sigma): centre {rep['projection_uncertainty_px']['centre']:.3f} px, "
         f"median {rep['projection_uncertainty_px']['median']:.3f} px, max "
         f"{rep['projection_uncertainty_px']['max']:.3f} px",
         f"- outlier rule: {rep['rejection_rule']}", "",
         "| parameter | value | 1-sigma |", "|---|---|---|"]
    for n in p:
        L.append(f"| {n} | {p[n]:.6g} | {s[n]:.3g} |")
    L += ["", "| view | status | corners | RMS (px) | note |", "|---|---|---|---|---|"]
    for v in rep["views"]:
        rms = f"{v['rms_px']:.4f}" if "rms_px" in v else ""
        note = v.get("reason", "") or (f"{v['corners_dropped']} corners dropped" if v.get("corners_dropped") else "")
        L.append(f"| {os.path.basename(v['file'])} | {v['status']} | {v['corners']} | {rms} | {note} |")
    L += ["", "![per-view RMS](per_view_rms.png)", "", "![coverage](coverage.png)", "",
          "![residuals](residuals.png)", "", "![uncertainty](uncertainty.png)", ""]
    return "\n".join(L)


def write_report(outdir: str, result: CalibResult, detections: list, board, settings: dict) -> dict:
    os.makedirs(outdir, exist_ok=True)
    rep, extra = build_report(result, detections, board, settings)
    _plots(outdir, result, detections, rep, extra)

    def wjson(p):
        with open(p, "w") as fh:
            json.dump(rep, fh, indent=1, allow_nan=True)

    _atomic(os.path.join(outdir, "report.json"), wjson)

    def wmd(p):
        with open(p, "w") as fh:
            fh.write(_markdown(rep))

    _atomic(os.path.join(outdir, "report.md"), wmd)
    return rep
