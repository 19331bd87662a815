"""``orthopose render OUT_DIR``: a synthetic sequence with exact ground truth."""
from __future__ import annotations

import argparse
import json
import os
import sys

EPILOG = """\
writes OUT_DIR/frames/000000.png..., camera.yaml, target.yaml, groundtruth.tum (T_cam_target,
timestamps frame/fps), emitters.csv (frame,id,u,v,visible: exact distorted pixel of every emitter)
and render.json.  Every frame is a pure function of (options, seed, frame index): --jobs, --resume
and --shard give byte-identical frames.

sun: --sun AZ,EL in degrees, camera frame: 0,0 = sun behind the camera (face seen fully lit),
AZ > 0 towards the image right, EL > 0 towards the image top, 180,0 = back-lit.

examples:
  orthopose render seq --target 3u --camera mv1280 --trajectory approach --frames 200
  orthopose render big --frames 100000 --shard 3/8 --jobs 2   # shard 3 of 8, merge by copying
"""


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 1024x1024, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _pair(text: str):
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AZ,EL in degrees, e.g. 30,20, got {text!r}") from None
    return a, b


def _shard(text: str):
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (shard K of N, 1 <= K <= N), got {text!r}") from None
    if not (n >= 1 and 1 <= k <= n):
        raise argparse.ArgumentTypeError(f"shard K/N needs 1 <= K <= N, got {text!r}")
    return k, n


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a synthetic image sequence with exact ground truth",
        description="Render a synthetic sequence of an emitter-lit cubesat with exact ground truth.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", metavar="OUT_DIR", help="sequence folder to write (created if missing)")
    g = p.add_argument_group("scene")
    g.add_argument("--target", default="3u", help="target preset (1u, 3u, rect) or target YAML file [3u]")
    g.add_argument("--camera", default="mv1280",
                   help="camera preset (mv1280, lowcost640, pinhole640) or camera YAML file [mv1280]")
    g.add_argument("--size", type=_size, metavar="WxH",
                   help="output size; the camera's intrinsics are scaled to it [camera's own]")
    g.add_argument("--sun", type=_pair, default=(30.0, 20.0), metavar="AZ,EL", help="sun direction, degrees [30,20]")
    g.add_argument("--sun-intensity", type=float, default=8.0, help="directional light intensity [8]")
    g.add_argument("--stars", type=int, default=0, metavar="N", help="N background stars [0]")
    g.add_argument("--glints", type=int, default=0, metavar="N",
                   help="N false blobs (sun glints) per frame, 0.3-1x an emitter's brightness [0]")
    g.add_argument("--glint-where", default="body", choices=["body", "image"],
                   help="glints on the body's silhouette (anywhere while it is out of view) or anywhere [body]")
    g.add_argument("--earth", action="store_true", help="a bright Earth-limb region in the background")
    g = p.add_argument_group("trajectory")
    g.add_argument("--trajectory", default="approach", metavar="KIND|FILE.tum",
                   help="approach: range from --range-start to --range-end; flyaround: one full turn at --range; "
                        "tumble: rotating at --rate-deg at --range; random: independent poses; or a TUM file of "
                        "T_cam_target poses (one frame a line; --frames takes the first N) [approach]")
    g.add_argument("--frames", type=int, default=None, metavar="N",
                   help="number of frames [100, or all poses of a TUM file]")
    g.add_argument("--fps", type=float, default=10.0, help="frame rate for the timestamps [10]")
    g.add_argument("--range-start", type=float, default=15.0, metavar="M", help="approach start range, m [15]")
    g.add_argument("--range-end", type=float, default=1.0, metavar="M", help="approach end range, m [1]")
    g.add_argument("--range", type=float, default=5.0, metavar="M", help="flyaround / tumble range, m [5]")
    g.add_argument("--rate-deg", type=float, default=None, metavar="DEG_S",
                   help="rotation rate, deg/s [approach 3, tumble 10]")
    g = p.add_argument_group("sensor")
    g.add_argument("--exposure", type=float, default=1.0, help="exposure multiplier on all light [1]")
    g.add_argument("--noise", type=float, default=0.5, metavar="DN",
                   help="read noise, 8-bit DN (0 together with --full-well 0: noiseless) [0.5]")
    g.add_argument("--full-well", type=float, default=4000.0, metavar="E",
                   help="electrons at full scale, sets shot noise (0: none) [4000]")
    g.add_argument("--bit-depth", type=int, default=8, choices=[8, 16], help="PNG bit depth [8]")
    g.add_argument("--colour", "--color", dest="colour", default="auto", choices=["auto", "rgb", "mono"],
                   help="output channels; auto = RGB if any emitter has a colour code [auto]")
    g.add_argument("--psf-sigma", type=float, default=1.2, metavar="PX", help="emitter PSF sigma, pixels [1.2]")
    g.add_argument("--emitter-peak", type=float, default=0.5, metavar="FRAC",
                   help="emitter spot peak at exposure 1, fraction of full scale [0.5]")
    g.add_argument("--falloff", type=float, default=0.0, metavar="M",
                   help="emitters dim with the inverse square of their range, --emitter-peak holding at M "
                        "metres (0: constant brightness) [0]")
    g = p.add_argument_group("dataset")
    g.add_argument("--png-level", type=int, default=1, choices=range(10), metavar="L",
                   help="PNG compression: 0 stored, 1 fast [1], 2-9 smaller and slower")
    g.add_argument("--seed", type=int, default=0, help="random seed [0]")
    g.add_argument("--jobs", "-j", type=int, default=1, metavar="J", help="worker processes [1]")
    g.add_argument("--resume", action="store_true", help="keep complete frames already in OUT_DIR/frames")
    g.add_argument("--shard", type=_shard, metavar="K/N", help="render only shard K of N (1-based)")
    g.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


MAX_FRAMES = 10_000_000
MAX_SIZE = 8192  # px a side: OpenGL framebuffer limits and memory

#: options that do not change what is rendered
_RUN_ONLY = {"out_dir", "jobs", "resume", "shard", "quiet", "func", "command"}


def _scaled_camera(camera, size):
    from pipeline.camera import Camera

    if size is None or tuple(size) == camera.size:
        return camera
    W, H = size
    sx, sy = W / camera.width, H / camera.height
    K = camera.K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return Camera(K, camera.dist.copy(), W, H, model=camera.model)


def run(args) -> int:
    import numpy as np

    from pipeline.camera import load_camera
    from pipeline.errors import UserError
    from pipeline.target import load_target

    from . import gl
    from .dataset import FrameRenderer, SceneConfig, render_frames, shard_frames, write_groundtruth
    from .sensor import Sensor
    from .trajectory import TRAJECTORIES, check_trajectory, make_trajectory

    from_file = args.trajectory not in TRAJECTORIES
    if from_file and not (os.path.isfile(args.trajectory) or args.trajectory.endswith(".tum")):
        raise UserError(f"unknown trajectory {args.trajectory!r}: use one of {', '.join(TRAJECTORIES)} "
                        "or the path of a TUM pose file")
    if args.frames is not None and not 1 <= args.frames <= MAX_FRAMES:
        raise UserError(f"--frames must be 1..{MAX_FRAMES}, got {args.frames} (split bigger sets into folders)")
    if args.size is not None and max(args.size) > MAX_SIZE:
        raise UserError(f"--size at most {MAX_SIZE} px a side, got {args.size[0]}x{args.size[1]}")
    if not 0 < args.fps < float("inf"):
        raise UserError(f"--fps must be a positive finite number, got {args.fps}")
    if args.jobs < 1:
        raise UserError(f"--jobs must be at least 1, got {args.jobs}")
    for name in ("exposure", "noise", "full_well", "emitter_peak", "sun_intensity", "falloff"):
        if not getattr(args, name) >= 0:
            raise UserError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not 0.3 <= args.psf_sigma <= 50:
        raise UserError(f"--psf-sigma must be 0.3..50 px, got {args.psf_sigma}")
    if not (0 <= args.stars <= 100000 and 0 <= args.glints <= 1000):
        raise UserError("--stars must be 0..100000 and --glints 0..1000")
    target = load_target(args.target)
    camera = _scaled_camera(load_camera(args.camera), args.size)
    if max(camera.size) > MAX_SIZE:
        raise UserError(f"camera image {camera.width}x{camera.height} is larger than {MAX_SIZE} px a side")
    if from_file:
        from pipeline.tum import read_tum

        if not os.path.isfile(args.trajectory):
            raise UserError(f"trajectory file {args.trajectory!r} does not exist")
        _, R, t = read_tum(args.trajectory)
        if len(R) == 0:
            raise UserError(f"trajectory file {args.trajectory}: no poses")
        n = len(R) if args.frames is None else args.frames
        if n > len(R):
            raise UserError(f"--frames {n} but {args.trajectory} holds only {len(R)} poses")
        R, t = R[:n], t[:n]
    else:
        R, t = make_trajectory(args.trajectory, 100 if args.frames is None else args.frames, camera,
                               seed=args.seed, fps=args.fps, range_start=args.range_start,
                               range_end=args.range_end, range_=args.range, rate_deg=args.rate_deg, target=target)
    in_view = check_trajectory(R, t, camera, target.box, target.positions)
    if not np.all(in_view):
        print(f"orthopose render: warning: the target is out of view in {int(np.sum(~in_view))} of "
              f"{len(in_view)} frames", file=sys.stderr)
    gl.select_platform()  # fail early, before writing anything, when there is no OpenGL
    cfg = SceneConfig(camera=camera, target=target, R=R, t=t,
                      sensor=Sensor(args.exposure, args.noise, args.full_well, args.bit_depth),
                      seed=args.seed, fps=args.fps, colour=args.colour, psf_sigma=args.psf_sigma,
                      emitter_peak=args.emitter_peak, sun_az_el_deg=tuple(args.sun),
                      sun_intensity=args.sun_intensity, stars=args.stars, glints=args.glints,
                      glint_where=args.glint_where, earth=args.earth, falloff_m=args.falloff,
                      png_level=args.png_level)
    options = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items() if k not in _RUN_ONLY}
    options["frames"] = len(R)

    out = args.out_dir
    try:
        os.makedirs(os.path.join(out, "frames"), exist_ok=True)
        probe = os.path.join(out, f".write-test{os.getpid()}")
        with open(probe, "w") as fh:
            fh.write("ok")
        os.remove(probe)
    except OSError as exc:
        raise UserError(f"cannot write to {out!r}: {exc.strerror or exc}") from None
    meta_path = os.path.join(out, "render.json")
    if args.resume and os.path.exists(meta_path):
        try:
            with open(meta_path) as fh:
                old = json.load(fh).get("options")
        except (OSError, ValueError, AttributeError):
            old = None
        if old is not None and old != json.loads(json.dumps(options)):
            diff = sorted(k for k in set(old) | set(options) if old.get(k) != json.loads(json.dumps(options)).get(k))
            raise UserError(f"{out} holds a render with different options ({', '.join(diff)}); "
                            "use the same options to --resume, or a new folder")
    frames = list(shard_frames(cfg.n_frames, args.shard))
    renderer = None
    if args.jobs == 1:
        renderer = FrameRenderer(cfg)  # OpenGL trouble shows here, before anything is written
    try:
        write_groundtruth(out, cfg, options)
        res = render_frames(cfg, out, frames, jobs=args.jobs, resume=args.resume, progress=not args.quiet,
                            renderer=renderer)
    finally:
        if renderer is not None:
            renderer.close()
    what = f"shard {args.shard[0]}/{args.shard[1]}: " if args.shard else ""
    print(f"{what}{res['rendered']} frames rendered, {res['skipped']} already complete, in {out}/frames")
    return 0
