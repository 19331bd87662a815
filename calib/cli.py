"""Subcommands ``calibrate``, ``board`` and ``render-board``."""
from __future__ import annotations

import argparse
import os
import sys

from pipeline.errors import UserError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
BOARD_HELP = ("chessboard:COLSxROWS:SQUARE (inner corners; square side in metres), e.g. chessboard:9x6:0.025, or "
              "charuco:COLSxROWS:SQUARE:MARKER:DICT (squares, as OpenCV's CharucoBoard((COLS, ROWS), ...); "
              "metres), e.g. charuco:11x8:0.030:0.022:DICT_5X5_100")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate", help="calibrate a camera from images of a chessboard or ChArUco board",
        description="Detect the board in every image, calibrate (OpenCV), reject outlier views, and write "
                    "camera.yaml (OpenCV FileStorage) plus a ROS camera_info YAML beside it. Views without a "
                    "usable board are listed and skipped.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("images", nargs="*", metavar="IMAGE", help="image files or folders of images")
    p.add_argument("--board", required=True, metavar="SPEC", help=BOARD_HELP)
    p.add_argument("--legacy", action="store_true", help="ChArUco board printed with the pre-OpenCV-4.6 layout")
    p.add_argument("--out", default="camera.yaml", help="camera file to write (OpenCV FileStorage YAML)")
    p.add_argument("--ros-out", default=None, metavar="PATH",
                   help="ROS camera_info YAML (default: OUT's name with _ros, e.g. camera_ros.yaml)")
    p.add_argument("--report", default=None, metavar="DIR", help="write report.json, report.md and plots here")
    p.add_argument("--model", default="plumb_bob", choices=["plumb_bob", "rational", "fisheye"],
                   help="distortion model: 5, 8 or 4 (fisheye) coefficients")
    p.add_argument("--sb", action="store_true", help="chessboard: use cv2.findChessboardCornersSB")
    p.add_argument("--no-reject", action="store_true", help="keep every detected view (no outlier rejection)")
    p.add_argument("--reject-factor", type=float, default=3.0, metavar="F",
                   help="drop the worst view while its RMS > max(F x median, median + MARGIN)")
    p.add_argument("--reject-margin", type=float, default=0.2, metavar="MARGIN", help="MARGIN of the rule above (px)")
    p.add_argument("--corner-factor", type=float, default=5.0, metavar="F",
                   help="then drop single corners with residual > max(F x median corner residual, CMARGIN)")
    p.add_argument("--corner-margin", type=float, default=0.25, metavar="CMARGIN", help="CMARGIN of the rule above (px)")
    p.add_argument("--min-views", type=int, default=None, metavar="N",
                   help="fewest usable views accepted (None: 3 plumb_bob/fisheye, 5 rational)")
    p.add_argument("--skip-unreadable", action="store_true",
                   help="list and skip images that cannot be read instead of stopping")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_calibrate)

    b = sub.add_parser("board", help="write a printable calibration board image",
                       description="Write the board as a PNG for printing at 100 % scale, with its scale written "
                                   "on it and a check bar.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    b.add_argument("spec", metavar="SPEC", help=BOARD_HELP)
    b.add_argument("out", metavar="OUT.png")
    b.add_argument("--dpi", type=float, default=300.0)
    b.add_argument("--paper", default="A4", help="A0-A4, Letter, Legal, Tabloid or WxH in mm")
    b.add_argument("--legacy", action="store_true", help="ChArUco: pre-OpenCV-4.6 layout")
    b.set_defaults(func=run_board)

    r = sub.add_parser("render-board", help="render synthetic calibration views with exact ground truth",
                       description="Render views of a board at varied, realistic poses covering the image, "
                                   "exactly (inverse mapping through the camera model, supersampled), and write "
                                   "views/*.png, the true camera.yaml (+ camera_ros.yaml), board_poses.tum/.csv "
                                   "(T_cam_board) and corners.csv (true corner pixels).",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("out_dir", metavar="OUT_DIR")
    r.add_argument("--board", default="chessboard:9x6:0.03", metavar="SPEC", help=BOARD_HELP)
    r.add_argument("--legacy", action="store_true", help="ChArUco: pre-OpenCV-4.6 layout")
    r.add_argument("--camera", default="lowcost640", metavar="PRESET|FILE",
                   help="camera preset (mv1280, lowcost640, pinhole640) or camera YAML")
    r.add_argument("--views", type=int, default=20)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--supersample", type=int, default=4, help="N x N samples a pixel (box filter)")
    r.add_argument("--noise", type=float, default=1.0, help="Gaussian noise sigma, 8-bit grey levels")
    r.add_argument("--blur", type=float, default=0.0, help="Gaussian blur sigma (px) on every view")
    r.add_argument("--occlude", type=float, default=0.0, metavar="P",
                   help="probability that a view has an occluder over part of the board")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=run_render_board)


# ---------------------------------------------------------------- calibrate

def expand_images(items: list[str]) -> list[str]:
    out = []
    for it in items:
        if os.path.isdir(it):
            found = sorted(os.path.join(it, f) for f in os.listdir(it) if f.lower().endswith(IMAGE_EXTS))
            if not found:
                raise UserError(f"folder {it} holds no images ({', '.join(IMAGE_EXTS)})")
            out += found
        elif os.path.exists(it):
            out.append(it)
        else:
            raise UserError(f"image {it!r} does not exist")
    return out


def ros_path_for(out: str) -> str:
    root, ext = os.path.splitext(out)
    return f"{root}_ros{ext or '.yaml'}"


def run_calibrate(args) -> int:
    from .boards import parse_board

    board = parse_board(args.board, legacy=args.legacy)
    if not args.images:
        raise UserError("no images given; pass image files or a folder, e.g. orthopose calibrate views/ "
                        "--board chessboard:9x6:0.025")
    files = expand_images(args.images)
    out = args.out
    if os.path.isdir(out):
        raise UserError(f"--out {out} is a folder; give the camera file to write, e.g. {os.path.join(out, 'camera.yaml')}")
    out_dir = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(out_dir):
        raise UserError(f"folder of --out {out} does not exist")
    if not os.access(out_dir, os.W_OK):
        raise UserError(f"cannot write {out}: folder not writable")
    ros_out = args.ros_out or ros_path_for(out)
    if args.reject_factor <= 1 or args.reject_margin < 0:
        raise UserError("--reject-factor must be > 1 and --reject-margin >= 0")

    import numpy as np

    from .boards import Detection, detect, read_gray
    from .calibrate import calibrate_views

    dets = []
    sizes = {}
    it = files
    if not args.quiet:
        from tqdm import tqdm

        it = tqdm(files, desc="detect", unit="img", file=sys.stderr)
    for f in it:
        g = read_gray(f)
        if g is None:
            if not args.skip_unreadable:
                raise UserError(f"cannot read image {f} (not an image, or corrupt); remove it or pass "
                                f"--skip-unreadable")
            dets.append(Detection(f, False, "unreadable image"))
            continue
        sizes.setdefault((g.shape[1], g.shape[0]), []).append(f)
        dets.append(detect(board, g, f, sb=args.sb))
    if len(sizes) > 1:
        desc = "; ".join(f"{w}x{h}: {len(v)} (e.g. {v[0]})" for (w, h), v in sizes.items())
        raise UserError(f"images of different sizes ({desc}); calibrate one camera at one resolution at a time")
    skipped = [d for d in dets if not d.ok]
    for d in skipped:
        print(f"skipped {d.path}: {d.reason}", file=sys.stderr)
    if len(skipped) == len(dets):
        raise UserError(f"board not found in any of the {len(dets)} images; check --board ({board.describe()}; "
                        f"chessboard sizes count inner corners, ChArUco sizes count squares)")
    res = calibrate_views(dets, args.model, reject=not args.no_reject, factor=args.reject_factor,
                          margin=args.reject_margin, min_views=args.min_views,
                          corner_factor=args.corner_factor, corner_margin=args.corner_margin)
    for r in res.rejected:
        print(f"rejected {r['path']}: {r['reason']}", file=sys.stderr)
    rule = (f"drop the worst view while its RMS > max({args.reject_factor:g} x median view RMS, median + "
            f"{args.reject_margin:g} px), one at a time, recalibrating after each, keeping at least the model's "
            f"minimum views; then drop single corners with residual > max({args.corner_factor:g} x median corner "
            f"residual, {args.corner_margin:g} px) and calibrate again (at most 3 passes)"
            if not args.no_reject else "none (--no-reject)")
    settings = {"images": files, "board": board.spec, "legacy": board.legacy, "model": args.model,
                "sb": bool(args.sb), "rejection_rule": rule, "out": out, "ros_out": ros_out}
    rep = None
    if args.report:
        from .report import write_report

        rep = write_report(args.report, res, dets, board, settings)
    cam = res.camera
    extra = {"avg_reprojection_error": float(res.rms),
             # (n, 1): a 2-D matrix is written as !!opencv-matrix (a 1-D one would be !!opencv-nd-matrix)
             "per_view_reprojection_errors": np.asarray(res.per_view_rms, float).reshape(-1, 1),
             "calibration_board": board.spec, "calibration_views_used": len(res.views),
             "calibration_views_total": len(dets)}
    cam.save_ros(ros_out)
    cam.save(out, extra=extra)
    c, s = cam, res.std
    print(f"{board.describe()}: {len(res.views)} of {len(dets)} views used "
          f"({len(res.rejected)} rejected, {len(skipped)} without a board)")
    print(f"RMS reprojection error {res.rms:.4f} px; model {res.model}")
    print(f"fx {c.fx:.3f} +- {s['fx']:.3f}  fy {c.fy:.3f} +- {s['fy']:.3f}  "
          f"cx {c.cx:.3f} +- {s['cx']:.3f}  cy {c.cy:.3f} +- {s['cy']:.3f}")
    print("dist " + " ".join(f"{n}={v:.6g}" for n, v in zip(list(s)[4:], c.dist)))
    if rep is not None:
        print(f"corner coverage {100 * rep['coverage']['fraction_of_cells_reached']:.0f} % of cells; "
              f"report in {args.report}")
    print(f"wrote {out} and {ros_out}")
    return 0


# ---------------------------------------------------------------- board

def run_board(args) -> int:
    from .boards import parse_board, printable_image

    board = parse_board(args.spec, legacy=args.legacy)
    page, info = printable_image(board, args.dpi, args.paper)
    out = args.out
    d = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(d):
        raise UserError(f"folder of {out} does not exist")
    tmp = f"{out}.tmp{os.getpid()}.png"
    try:
        from PIL import Image

        Image.fromarray(page).save(tmp, dpi=(args.dpi, args.dpi))
    except ImportError:
        import cv2

        if not cv2.imwrite(tmp, page):
            raise UserError(f"could not write {out}")
    os.replace(tmp, out)
    print(f"wrote {out}: {board.describe()}, {info['page_px'][0]}x{info['page_px'][1]} px for {args.paper} at "
          f"{args.dpi:g} dpi; printed square {info['square_printed_mm']:.3f} mm (print at 100 %)")
    return 0


# ---------------------------------------------------------------- render-board

def run_render_board(args) -> int:
    from pipeline.camera import load_camera
    from render.board import render_board_views

    from .boards import parse_board

    board = parse_board(args.board, legacy=args.legacy)
    cam = load_camera(args.camera)
    info = render_board_views(args.out_dir, board, cam, views=args.views, seed=args.seed,
                              supersample=args.supersample, noise=args.noise, blur=args.blur,
                              occlude=args.occlude, progress=not args.quiet)
    print(f"wrote {info['views']} views of {board.describe()} to {args.out_dir}")
    return 0
