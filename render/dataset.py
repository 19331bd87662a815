"""Sequences with exact ground truth: per-frame rendering, sharding, resuming, parallel workers.

A sequence folder (DESIGN.md)::

    OUT_DIR/frames/000000.png ...   8- or 16-bit, mono or RGB
    OUT_DIR/camera.yaml             Camera.save (OpenCV FileStorage)
    OUT_DIR/target.yaml             Target.save
    OUT_DIR/groundtruth.tum         T_cam_target per frame, timestamps k / fps
    OUT_DIR/emitters.csv            frame,id,u,v,visible (exact distorted pixels)
    OUT_DIR/render.json             options, seed, versions

Every frame is a pure function of (configuration, seed, frame index): its noise
comes from ``SeedSequence([seed, frame])`` and the scene is rebuilt the same in
every process, so ``--jobs``, ``--resume`` and ``--shard`` give byte-identical
frames.  Each frame is written to a temporary name and renamed.
"""
from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field

import numpy as np

from pipeline.camera import Camera
from pipeline.target import Target
from pipeline.tum import write_tum

from .emitters import emitter_colours, emitter_states, splat
from .sensor import Sensor

PNG_TAIL = b"\x00\x00\x00\x00IEND\xaeB`\x82"


@dataclass
class SceneConfig:
    camera: Camera
    target: Target
    R: np.ndarray  # (n, 3, 3)
    t: np.ndarray  # (n, 3)
    sensor: Sensor = field(default_factory=Sensor)
    seed: int = 0
    fps: float = 10.0
    colour: str = "auto"  # auto | rgb | mono
    psf_sigma: float = 1.2  # px
    emitter_peak: float = 0.5  # peak of an in-focus spot, full-scale units at exposure 1
    body_gain: float = 1.0
    sun_az_el_deg: tuple = (30.0, 20.0)
    sun_intensity: float = 8.0
    stars: int = 0
    glints: int = 0
    glint_where: str = "body"  # body | image
    falloff_m: float = 0.0  # > 0: emitter brightness falls off as (falloff_m / range)^2
    earth: bool = False
    png_level: int = 1

    @property
    def n_frames(self) -> int:
        return len(self.R)

    @property
    def rgb(self) -> bool:
        if self.colour == "auto":
            return any(e.colour is not None for e in self.target.emitters)
        return self.colour == "rgb"

    def emitter_flux(self) -> float:
        # peak of a pixel-integrated Gaussian centred on a pixel ~= flux * (erf(0.5/(sqrt2 sigma)))^2
        g = math.erf(0.5 / (math.sqrt(2) * self.psf_sigma))
        return self.emitter_peak / (g * g)


def frame_name(k: int) -> str:
    return f"{k:06d}.png"


def png_complete(path: str) -> bool:
    """A whole PNG: signature at the start and the IEND chunk at the end."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            if head != b"\x89PNG\r\n\x1a\n":
                return False
            fh.seek(-12, os.SEEK_END)
            return fh.read(12) == PNG_TAIL
    except OSError:
        return False


class FrameRenderer:
    """Renders frame k of a SceneConfig; one per process (owns an OpenGL context)."""

    def __init__(self, cfg: SceneConfig):
        from .scene import BodyRenderer

        self.cfg = cfg
        cam = cfg.camera
        self.body = BodyRenderer(cam, cfg.target.box, cfg.sun_az_el_deg, cfg.sun_intensity)
        self.colours = emitter_colours(cfg.target)
        self.background = self._background()

    def _background(self) -> np.ndarray | None:
        """Stars and Earth limb, fixed for the sequence (camera inertially pointed), (H, W, 3) or None."""
        cfg = self.cfg
        if not cfg.stars and not cfg.earth:
            return None
        W, H = cfg.camera.width, cfg.camera.height
        bg = np.zeros((H, W, 3), np.float32)
        rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), 0x57A2]))
        if cfg.earth:
            # a bright limb: a huge disc whose edge crosses the lower part of the image
            ang = rng.uniform(-0.6, 0.6)
            Rr = 3.0 * max(W, H)
            ux, uy = math.sin(ang), math.cos(ang)  # direction from the image centre to the disc centre
            edge = 0.25 + 0.4 * rng.uniform()  # where the limb crosses, as a fraction of the half-diagonal
            hd = 0.5 * math.hypot(W, H)
            cx0 = W / 2 + ux * (Rr + (1 - 2 * edge) * hd * 0.5)
            cy0 = H / 2 + uy * (Rr + (1 - 2 * edge) * hd * 0.5)
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            d = Rr - np.hypot(xx - cx0, yy - cy0)  # > 0 inside the Earth
            earth = np.clip(d / (0.006 * max(W, H)), 0, 1)
            rim = np.clip(1 - np.abs(d - 0.01 * max(W, H)) / (0.01 * max(W, H)), 0, 1)  # airglow
            bg += (earth * np.float32(0.45) + rim * np.float32(0.2))[..., None] * np.array([0.55, 0.7, 1.0], np.float32)
        if cfg.stars:
            uv = np.column_stack([rng.uniform(-0.5, W - 0.5, cfg.stars), rng.uniform(-0.5, H - 0.5, cfg.stars)])
            flux = cfg.emitter_flux() * np.exp(rng.uniform(np.log(0.03), np.log(0.6), cfg.stars))
            tint = 1.0 + 0.15 * rng.standard_normal((cfg.stars, 3))
            stars = np.zeros_like(bg)
            splat(stars, uv, flux[:, None] * np.clip(tint, 0.5, 1.5), cfg.psf_sigma)
            bg += stars * (1.0 - earth)[..., None] if cfg.earth else stars
        bg *= np.float32(cfg.sensor.exposure)
        if not cfg.rgb:
            import cv2

            bg = cv2.cvtColor(bg, cv2.COLOR_RGB2GRAY)
        return bg

    def render(self, k: int) -> np.ndarray:
        """The image of frame k: (H, W) mono or (H, W, 3) RGB, uint8 / uint16."""
        cfg = self.cfg
        rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), int(k)]))
        R, t = cfg.R[k], cfg.t[k]
        rad, cover = self.body.render(R, t, mono=not cfg.rgb)
        gain = np.float32(cfg.sensor.exposure * cfg.body_gain)
        signal = rad * gain if gain != 1 else rad
        if self.background is not None:
            bg = self.background
            signal = signal + (bg * (1.0 - cover) if bg.ndim == 2 else bg * (1.0 - cover)[..., None])
        flux = cfg.emitter_flux() * cfg.sensor.exposure
        # glints: exactly N false blobs a frame, where the sun catches the body (anywhere without it)
        if cfg.glints:
            n = cfg.glints
            if cfg.glint_where == "body":
                ys, xs = np.nonzero(cover > 0.5)
            else:
                ys = xs = np.zeros(0, int)
            if len(xs):
                pick = rng.integers(0, len(xs), n)
                uv = np.column_stack([xs[pick] + rng.uniform(-0.5, 0.5, n), ys[pick] + rng.uniform(-0.5, 0.5, n)])
            else:
                H, W = cover.shape
                uv = np.column_stack([rng.uniform(-0.5, W - 0.5, n), rng.uniform(-0.5, H - 0.5, n)])
            splat(signal, uv, flux * rng.uniform(0.3, 1.0, n)[:, None] * np.ones(3), cfg.psf_sigma)
        st = emitter_states(cfg.camera, cfg.target, R, t, k)
        vis = st["visible"]
        if np.any(vis):
            col = self.colours[vis]
            f = flux * (col if cfg.rgb else col.mean(axis=1, keepdims=True))
            if cfg.falloff_m:  # inverse-square: emitter_peak holds at falloff_m metres
                f = f * (cfg.falloff_m / np.linalg.norm(st["X_cam"][vis], axis=1))[:, None] ** 2
            splat(signal, st["uv"][vis], f, cfg.psf_sigma)
        return cfg.sensor.capture(signal, rng)

    def close(self):
        self.body.close()


def png_params(level: int = 1) -> list:
    """cv2.imwrite flags: 0 stored, 1 fast (Huffman only, no filter: noisy frames barely compress
    further), 2..9 zlib level with adaptive filters (smaller, slower)."""
    import cv2

    if level <= 1:
        return [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE,
                cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY if level else
                cv2.IMWRITE_PNG_STRATEGY_DEFAULT]
    return [cv2.IMWRITE_PNG_COMPRESSION, level]


def write_image(path: str, img: np.ndarray, level: int = 1) -> None:
    """PNG (8/16 bit), written to a temporary name in the same folder and renamed."""
    import cv2

    tmp = os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.tmp{os.getpid()}.png")
    out = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(tmp, out, png_params(level)):
        raise OSError(f"cannot write {tmp}")
    os.replace(tmp, path)


def write_groundtruth(out_dir: str, cfg: SceneConfig, options: dict) -> None:
    """camera.yaml, target.yaml, groundtruth.tum, emitters.csv, render.json (each whole or not at all)."""
    from .gl import versions

    n = cfg.n_frames
    cfg.camera.save(os.path.join(out_dir, "camera.yaml"))
    tpath = os.path.join(out_dir, "target.yaml")
    tmp = f".tmp{os.getpid()}"  # shards may write the same files at the same time
    cfg.target.save(tpath + tmp)
    os.replace(tpath + tmp, tpath)
    write_tum(os.path.join(out_dir, "groundtruth.tum"), np.arange(n) / cfg.fps, cfg.R, cfg.t)
    lines = ["frame,id,u,v,visible\n"]
    for k in range(n):
        st = emitter_states(cfg.camera, cfg.target, cfg.R[k], cfg.t[k], k)
        for e, (u, v), vis in zip(cfg.target.emitters, st["uv"], st["visible"]):
            lines.append(f"{k},{e.id},{float(u)!r},{float(v)!r},{int(vis)}\n")
    cpath = os.path.join(out_dir, "emitters.csv")
    with open(cpath + tmp, "w") as fh:
        fh.writelines(lines)
    os.replace(cpath + tmp, cpath)
    meta = {"orthopose_render": 1, "options": options, "seed": cfg.seed, "frames": n,
            "image": {"width": cfg.camera.width, "height": cfg.camera.height,
                      "channels": 3 if cfg.rgb else 1, "bit_depth": cfg.sensor.bit_depth},
            "versions": versions()}
    jpath = os.path.join(out_dir, "render.json")
    with open(jpath + tmp, "w") as fh:
        json.dump(meta, fh, indent=1, default=str)
    os.replace(jpath + tmp, jpath)


# ------------------------------------------------------------ workers

_worker: FrameRenderer | None = None
_worker_dir: str | None = None
_worker_error: BaseException | None = None


def _init_worker(cfg: SceneConfig, frames_dir: str) -> None:
    # never raise here: a Pool whose initializer fails respawns workers forever
    global _worker, _worker_dir, _worker_error
    _worker_dir = frames_dir
    # one rasteriser thread per worker: J processes already use the cores (same pixels either way)
    os.environ.setdefault("LP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)  # nor OpenCV's pool, which a forked child must not use
        _worker = FrameRenderer(cfg)
    except BaseException as exc:  # noqa: BLE001 - re-raised by _render_one in the parent
        _worker_error = exc


def _render_one(k: int) -> int:
    if _worker_error is not None:
        raise _worker_error
    img = _worker.render(k)
    write_image(os.path.join(_worker_dir, frame_name(k)), img, _worker.cfg.png_level)
    return k


def shard_frames(n: int, shard: tuple[int, int] | None) -> range:
    """Frames of shard K/N (1-based K): contiguous blocks, together exactly 0..n-1."""
    if shard is None:
        return range(n)
    K, N = shard
    return range((K - 1) * n // N, K * n // N)


def _remove_stale_temporaries(frames_dir: str, todo) -> None:
    """Temporaries a killed run left for the frames we are about to render (never other shards')."""
    mine = {f".{frame_name(k)}.tmp" for k in todo}
    for f in os.listdir(frames_dir):
        if f.startswith(".") and f[:f.find(".tmp") + 4] in mine:
            try:
                os.remove(os.path.join(frames_dir, f))
            except OSError:
                pass


def render_frames(cfg: SceneConfig, out_dir: str, frames, jobs: int = 1, resume: bool = False,
                  progress: bool = True, renderer: FrameRenderer | None = None) -> dict:
    """Render ``frames`` (indices) into ``out_dir/frames``; returns counts {rendered, skipped}.

    ``renderer``: an already made FrameRenderer to use in this process (jobs == 1).
    """
    global _worker, _worker_dir
    from tqdm import tqdm

    frames_dir = os.path.join(out_dir, "frames")
    os.makedirs(frames_dir, exist_ok=True)
    todo = [k for k in frames if not (resume and png_complete(os.path.join(frames_dir, frame_name(k))))]
    _remove_stale_temporaries(frames_dir, todo)
    skipped = len(frames) - len(todo)
    bar = tqdm(total=len(todo), unit="frame", desc="render", disable=not progress or not todo,
               file=sys.stderr, dynamic_ncols=True)
    try:
        if jobs <= 1 or len(todo) <= 1 or renderer is not None:
            if renderer is None:
                renderer = FrameRenderer(cfg)
            _worker, _worker_dir = renderer, frames_dir
            for k in todo:
                _render_one(k)
                bar.update(1)
        else:
            import multiprocessing as mp

            from . import gl

            fork_ok = sys.platform.startswith("linux") and not gl.context_created
            ctx = mp.get_context("fork" if fork_ok else "spawn")
            if fork_ok:  # done once here, inherited by every worker
                from .scene import distortion_map

                gl.import_pyrender()
                distortion_map(cfg.camera)
            with ctx.Pool(min(jobs, len(todo)), initializer=_init_worker, initargs=(cfg, frames_dir)) as pool:
                for _ in pool.imap_unordered(_render_one, todo, chunksize=1):
                    bar.update(1)
    finally:
        bar.close()
    return {"rendered": len(todo), "skipped": skipped}
