"""The body: a pyrender + trimesh scene of the target box, lit by the sun, seen by the camera.

Conventions are handled here, once:

* the scene's world frame *is* the OpenCV camera frame (x right, y down,
  z forward); pyrender's camera looks down its -z with y up, so the camera
  node's pose is ``CV_TO_GL = diag(1, -1, -1)``;
* ``pyrender.IntrinsicsCamera`` maps ``cx`` to a pixel *edge* (window
  coordinate ``cx`` lies between pixels), OpenCV to a pixel *centre*: we pass
  ``cx + 0.5``, ``cy + 0.5`` (tested against ``cv2.projectPoints``);
* distortion: the body is rendered through a pinhole camera with a margin
  that covers the distorted field of view, then remapped (``cv2.remap``)
  with a map built from :class:`pipeline.camera.Camera`, so the body and the
  emitters (projected with ``Camera.project``) agree exactly.

Output of :meth:`BodyRenderer.render`: linear radiance ``(H, W, 3)`` float32
in [0, 1] (black space behind) and the body's coverage ``(H, W)`` float32 in
[0, 1] (anti-aliased alpha).
"""
from __future__ import annotations

import math

import numpy as np

from pipeline.camera import Camera

from .gl import import_pyrender, offscreen_renderer

CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # pose of the OpenGL camera in the OpenCV camera frame

#: materials: (base colour linear RGB, metallic, roughness)
ALUMINIUM = ((0.60, 0.61, 0.63), 0.5, 0.5)
SOLAR_PANEL = ((0.10, 0.12, 0.28), 0.3, 0.35)


def gl_principal_point(cx: float, cy: float) -> tuple[float, float]:
    """OpenCV principal point (pixel-centre origin) -> pyrender IntrinsicsCamera's (pixel-edge origin)."""
    return cx + 0.5, cy + 0.5


def sun_direction(az_deg: float, el_deg: float) -> np.ndarray:
    """Unit vector from the target towards the sun, camera frame.

    ``az = el = 0``: the sun is behind the camera (the face seen is fully lit);
    ``az > 0`` moves the sun to the camera's right (+x), ``el > 0`` up (-y);
    ``az = 180``: the sun is behind the target (back-lit, in the camera's view).
    """
    az, el = math.radians(az_deg), math.radians(el_deg)
    d = np.array([math.cos(el) * math.sin(az), -math.sin(el), -math.cos(el) * math.cos(az)])
    return d / np.linalg.norm(d)


def _look_pose(direction: np.ndarray) -> np.ndarray:
    """4x4 pose whose +z axis is ``direction`` (pyrender lights shine along their -z)."""
    z = direction / np.linalg.norm(direction)
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    return T


_LINEAR_LUT = ((np.arange(256, dtype=np.float64) / 255.0) ** 2.2).astype(np.float32)


def _cubic_upsample(g: np.ndarray, step: int, n: int, axis: int) -> np.ndarray:
    """Catmull-Rom interpolation along ``axis`` of samples ``g`` at ``-step, 0, step, ...`` onto ``0..n-1``."""
    j = np.arange(n) + step
    i, f = j // step, (j % step) / step
    w = np.stack([((-f + 2) * f - 1) * f / 2, ((3 * f - 5) * f * f + 2) / 2,
                  ((-3 * f + 4) * f + 1) * f / 2, (f - 1) * f * f / 2])  # (4, n)
    g = np.moveaxis(g, axis, -1)
    out = sum(g[..., i + m - 1] * w[m] for m in range(4))
    return np.moveaxis(out, -1, axis)


def _undistorted_grid(camera: Camera, step: int = 4, tol_px: float = 0.005) -> np.ndarray:
    """Undistorted normalised coordinates of every pixel, ``(H, W, 2)`` (NaN where undefined).

    Exact on a grid every ``step`` pixels, Catmull-Rom in between; checked
    against the exact inverse on a fixed sample of pixels, and computed exactly
    everywhere if the interpolation is off by more than ``tol_px`` there.
    """
    W, H = camera.width, camera.height

    def exact():
        uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        return camera.undistort_normalized(np.stack([uu, vv], axis=-1))

    if W * H <= 320 * 240:
        return exact()
    gu = np.arange(-step, W + 3 * step, step, dtype=float)
    gv = np.arange(-step, H + 3 * step, step, dtype=float)
    gxy = camera.undistort_normalized(np.stack(np.meshgrid(gu, gv), axis=-1))  # (Hc, Wc, 2)
    out = _cubic_upsample(_cubic_upsample(gxy, step, W, axis=1), step, H, axis=0)
    rng = np.random.default_rng(0)
    su, sv = rng.integers(0, W, 4000), rng.integers(0, H, 4000)
    ref = camera.undistort_normalized(np.column_stack([su, sv]).astype(float))
    got = out[sv, su]
    fin = np.isfinite(ref).all(axis=1)
    if not fin.all() or not np.isfinite(got).all():
        return exact()  # undefined regions: no interpolation across them
    err = np.abs(got - ref) * np.array([camera.fx, camera.fy])
    if np.max(err) > tol_px:
        return exact()
    return out


_MAPS: dict = {}


def distortion_map(camera: Camera) -> "DistortionMap":
    """DistortionMap of a camera, computed once per process (forked workers inherit the parent's)."""
    key = (camera.K.tobytes(), camera.dist.tobytes(), camera.width, camera.height, camera.model)
    if key not in _MAPS:
        _MAPS[key] = DistortionMap(camera)
    return _MAPS[key]


class DistortionMap:
    """Pinhole render camera with a margin + the remap from it to the distorted camera.

    For an output (distorted) pixel ``(u, v)``, ``map_x[v, u], map_y[v, u]`` is
    where its ray lands in the pinhole image (``K_pin @ undistort(u, v)``).
    ``None`` maps mean the camera has no distortion: render at ``K`` directly.
    """

    def __init__(self, camera: Camera, max_scale: float = 1.6):
        self.camera = camera
        W, H = camera.width, camera.height
        if not np.any(camera.dist):
            self.K_pin, self.size = camera.K.copy(), (W, H)
            self.map_x = self.map_y = None
            return
        xy = _undistorted_grid(camera)
        ok = np.all(np.isfinite(xy), axis=-1)
        x, y = xy[..., 0], xy[..., 1]
        # pinhole focal: the camera's, reduced if the margin would exceed max_scale x the image
        pad = 2.0
        xmin, xmax = float(np.min(x[ok])), float(np.max(x[ok]))
        ymin, ymax = float(np.min(y[ok])), float(np.max(y[ok]))
        fx, fy = camera.fx, camera.fy
        s = min(1.0, max_scale * W / ((xmax - xmin) * fx + 2 * pad), max_scale * H / ((ymax - ymin) * fy + 2 * pad))
        fxp, fyp = fx * s, fy * s
        Wp = int(math.ceil((xmax - xmin) * fxp + 2 * pad)) + 1
        Hp = int(math.ceil((ymax - ymin) * fyp + 2 * pad)) + 1
        cxp, cyp = pad - xmin * fxp, pad - ymin * fyp
        self.K_pin = np.array([[fxp, 0, cxp], [0, fyp, cyp], [0, 0, 1.0]])
        self.size = (Wp, Hp)
        mx = np.where(ok, fxp * x + cxp, -10.0)
        my = np.where(ok, fyp * y + cyp, -10.0)
        self.map_x = mx.astype(np.float32)
        self.map_y = my.astype(np.float32)
        # fixed-point maps: faster remap, same result in every process
        import cv2

        self.m1, self.m2 = cv2.convertMaps(self.map_x, self.map_y, cv2.CV_16SC2)

    def remap(self, img: np.ndarray) -> np.ndarray:
        if self.map_x is None:
            return img
        import cv2

        return cv2.remap(img, self.m1, self.m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def box_mesh(extents, min_thickness: float = 1e-4):
    """trimesh box split into two materials: +-x/+-y faces solar panels, +-z faces aluminium."""
    import trimesh

    ext = np.maximum(np.asarray(extents, dtype=float), min_thickness)
    box = trimesh.creation.box(extents=ext)
    n = box.face_normals
    caps = np.abs(n[:, 2]) > 0.5
    return box.submesh([np.nonzero(~caps)[0]], append=True), box.submesh([np.nonzero(caps)[0]], append=True)


class BodyRenderer:
    """One offscreen renderer per process: the target body under the sun, in the camera's geometry."""

    def __init__(self, camera: Camera, box, sun_az_el_deg=(30.0, 20.0), sun_intensity: float = 8.0,
                 ambient: float = 0.03, znear: float = 0.01, zfar: float = 1e4):
        pyrender = import_pyrender()
        self.camera = camera
        self.dmap = distortion_map(camera)
        Kp = self.dmap.K_pin
        Wp, Hp = self.dmap.size
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[ambient] * 3)
        cxg, cyg = gl_principal_point(Kp[0, 2], Kp[1, 2])
        self.cam = pyrender.IntrinsicsCamera(Kp[0, 0], Kp[1, 1], cxg, cyg, znear=znear, zfar=zfar)
        self.znear = znear
        self.scene.add(self.cam, pose=CV_TO_GL)
        self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=sun_intensity),
                       pose=_look_pose(sun_direction(*sun_az_el_deg)))
        self.body = None
        if box is not None:
            h = np.maximum(np.asarray(box, float), 1e-4) / 2
            self._corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
            sides, caps = box_mesh(box)
            meshes = []
            for tm, (rgb, metal, rough) in ((sides, SOLAR_PANEL), (caps, ALUMINIUM)):
                mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[*rgb, 1.0], metallicFactor=metal,
                                                         roughnessFactor=rough)
                meshes.append(pyrender.Mesh.from_trimesh(tm, material=mat, smooth=False))
            prims = [p for m in meshes for p in m.primitives]
            self.body = self.scene.add(pyrender.Mesh(primitives=prims), pose=np.eye(4))
        self.renderer = offscreen_renderer(Wp, Hp)
        self._flags = pyrender.RenderFlags.RGBA

    def _crop(self, R, t):
        """Pinhole-image rectangle (x0, y0, w, h) holding the whole body, or None when it is all off-image.

        Rendering only this window (the principal point shifted by whole pixels,
        so the pixel grid is unchanged) is what makes far targets cheap.
        """
        Wp, Hp = self.dmap.size
        Xc = self._corners @ np.asarray(R, float).T + np.asarray(t, float)
        if np.any(Xc[:, 2] <= 2 * self.znear):
            return 0, 0, Wp, Hp
        Kp = self.dmap.K_pin
        u = Kp[0, 0] * Xc[:, 0] / Xc[:, 2] + Kp[0, 1] * Xc[:, 1] / Xc[:, 2] + Kp[0, 2]
        v = Kp[1, 1] * Xc[:, 1] / Xc[:, 2] + Kp[1, 2]
        x0, x1 = max(0, int(math.floor(u.min())) - 2), min(Wp, int(math.ceil(u.max())) + 3)
        y0, y1 = max(0, int(math.floor(v.min())) - 2), min(Hp, int(math.ceil(v.max())) + 3)
        if x0 >= x1 or y0 >= y1:
            return None
        q = 64  # few distinct framebuffer sizes
        w, h = min(Wp, -(-(x1 - x0) // q) * q), min(Hp, -(-(y1 - y0) // q) * q)
        return min(x0, Wp - w), min(y0, Hp - h), w, h

    def render(self, R: np.ndarray, t: np.ndarray, mono: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Linear radiance ``(H, W, 3)`` float32 in [0, 1] (``(H, W)`` when ``mono``) and coverage ``(H, W)``."""
        import cv2

        W, H = self.camera.width, self.camera.height
        crop = self._crop(R, t) if self.body is not None else None
        if crop is None:
            shape = (H, W) if mono else (H, W, 3)
            return np.zeros(shape, np.float32), np.zeros((H, W), np.float32)
        x0, y0, w, h = crop
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        self.scene.set_pose(self.body, T)
        Kp = self.dmap.K_pin
        self.cam.cx, self.cam.cy = gl_principal_point(Kp[0, 2] - x0, Kp[1, 2] - y0)
        self.renderer.viewport_width, self.renderer.viewport_height = w, h
        rgba, _depth = self.renderer.render(self.scene, flags=self._flags)
        Wp, Hp = self.dmap.size
        canvas = np.zeros((Hp, Wp, 4), np.uint8)
        canvas[y0:y0 + h, x0:x0 + w] = rgba
        canvas = self.dmap.remap(canvas)
        # pyrender's shader writes display values (gamma 1/2.2); undo it for a linear sensor
        colour = cv2.cvtColor(canvas, cv2.COLOR_RGBA2GRAY) if mono else np.ascontiguousarray(canvas[..., :3])
        rad = cv2.LUT(colour, _LINEAR_LUT)
        return rad, canvas[..., 3].astype(np.float32) * np.float32(1.0 / 255.0)

    def close(self) -> None:
        try:
            self.renderer.delete()
        except Exception:
            pass
