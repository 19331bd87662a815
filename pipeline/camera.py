"""Camera intrinsics and distortion: pixels <-> bearings, YAML in and out.

Pixels follow OpenCV: origin at the centre of the top-left pixel, x right,
y down.  The camera frame is OpenCV's (x right, y down, z forward).

Models: ``plumb_bob`` (k1 k2 p1 p2 k3), ``rational`` (k1 k2 p1 p2 k3 k4 k5 k6)
and ``fisheye`` (OpenCV's equidistant model, k1..k4).

Files: OpenCV FileStorage YAML (``camera_matrix``, ``distortion_coefficients``,
``image_width``, ``image_height``) and ROS ``camera_info`` YAML
(``camera_matrix: {rows, cols, data}``, ``distortion_model``, ``distortion_coefficients``).
Both are read; :meth:`Camera.save` writes the OpenCV form.
"""
from __future__ import annotations

import os
import re
import reprlib
from dataclasses import dataclass, field

import numpy as np
import yaml

from .errors import UserError

MODELS = {"plumb_bob": 5, "rational": 8, "fisheye": 4}
#: largest image side accepted (OpenCV's own image I/O limit, 2**20 pixels)
MAX_IMAGE_SIDE = 1 << 20
#: most numbers a matrix field of a camera file may hold (checked before converting:
#: a YAML alias bomb must not turn into a gigantic array)
MAX_MATRIX_VALUES = 64
#: most numbers any matrix in a camera file may hold (per-view errors of a long calibration)
MAX_FILE_MATRIX_VALUES = 100_000


def _count_leaves(value, limit: int, depth: int = 0) -> int:
    """Number of scalars in nested lists, stopping early once over ``limit`` (or too deep)."""
    if isinstance(value, (list, tuple)):
        if depth > 3:
            return limit + 1
        n = 0
        for v in value:
            n += _count_leaves(v, limit - n, depth + 1)
            if n > limit:
                break
        return n
    return 1


@dataclass
class Camera:
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (n,) per MODELS
    width: int
    height: int
    model: str = "plumb_bob"
    extra: dict = field(default_factory=dict)  # other keys read from / written to the file

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        if self.model not in MODELS:
            raise UserError(f"unknown distortion model {self.model!r}; known: {', '.join(MODELS)}")
        d = np.asarray(self.dist, dtype=float).ravel()
        n = MODELS[self.model]
        if d.size > n and not np.any(d[n:]):
            d = d[:n]
        if d.size < n:
            d = np.concatenate([d, np.zeros(n - d.size)])
        if d.size != n:
            raise UserError(f"model {self.model} takes {n} distortion coefficients, got {d.size}")
        self.dist = d
        if not (np.all(np.isfinite(self.K)) and np.all(np.isfinite(self.dist))):
            raise UserError("camera matrix and distortion must be finite")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise UserError(f"focal lengths must be positive, got fx={self.K[0, 0]}, fy={self.K[1, 1]}")
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise UserError(f"image size must be positive, got {self.width}x{self.height}")
        if self.width > MAX_IMAGE_SIDE or self.height > MAX_IMAGE_SIDE:
            raise UserError(f"image size {self.width}x{self.height} is beyond {MAX_IMAGE_SIDE} pixels a side")

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)

    # ------------------------------------------------------------ geometry
    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates ``(..., 2)`` -> distorted normalised coordinates."""
        xy = np.asarray(xy, dtype=float)
        x, y = xy[..., 0], xy[..., 1]
        d = self.dist
        if self.model == "fisheye":
            r = np.hypot(x, y)
            th = np.arctan(r)
            th2 = th * th
            thd = th * (1 + th2 * (d[0] + th2 * (d[1] + th2 * (d[2] + th2 * d[3]))))
            with np.errstate(invalid="ignore", divide="ignore"):
                s = np.where(r > 1e-12, thd / r, 1.0)
            return np.stack([x * s, y * s], axis=-1)
        r2 = x * x + y * y
        k1, k2, p1, p2, k3 = d[:5]
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if self.model == "rational":
            k4, k5, k6 = d[5:8]
            radial = radial / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, X_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(..., 3)`` -> distorted pixels ``(..., 2)`` (as ``cv2.projectPoints``).

        Points at or behind the camera centre (z <= 0) give NaN.
        """
        X = np.asarray(X_cam, dtype=float)
        z = X[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            xy = X[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        xd = self.distort_normalized(xy)
        u = self.K[0, 0] * xd[..., 0] + self.K[0, 1] * xd[..., 1] + self.K[0, 2]
        v = self.K[1, 1] * xd[..., 1] + self.K[1, 2]
        return np.stack([u, v], axis=-1)

    def undistort_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels ``(..., 2)`` -> ideal normalised coordinates ``(..., 2)``.

        The C core inverts the rational/plumb_bob model by Newton's method with
        the analytic Jacobian, so ``project`` and ``bearings`` are exact inverses
        (~1e-12 px) even in the corners of strongly distorted lenses, where
        OpenCV's fixed-point iteration stops short.  Fisheye lenses, and points
        where Newton does not converge, take OpenCV's estimate polished by
        numerical Newton steps.
        """
        from . import _core

        uv = np.asarray(uv, dtype=float)
        shape = uv.shape
        flat = uv.reshape(-1, 2)
        if flat.shape[0] == 0:
            return np.zeros(shape)
        if self.model == "fisheye":
            return self._undistort_polished(flat).reshape(shape)
        y = (flat[:, 1] - self.cy) / self.fy
        x = (flat[:, 0] - self.cx - self.K[0, 1] * y) / self.fx
        k8 = np.zeros(8)
        k8[: self.dist.size] = self.dist
        xy, ok = _core.undistort(k8, np.stack([x, y], axis=-1))
        if not ok.all():
            bad = ~ok & np.isfinite(flat).all(axis=1)
            if bad.any():
                xy[bad] = self._undistort_polished(flat[bad])
        return xy.reshape(shape)

    def _undistort_polished(self, flat: np.ndarray) -> np.ndarray:
        """OpenCV's undistortion ``(n, 2)`` pixels -> normalised, then Newton steps on our forward model."""
        import cv2

        pts = np.ascontiguousarray(flat.reshape(-1, 1, 2))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        if self.model == "fisheye":
            xy = cv2.fisheye.undistortPoints(pts, self.K, self.dist, criteria=crit).reshape(-1, 2)
        else:
            xy = cv2.undistortPoints(pts, self.K, self.dist, criteria=crit).reshape(-1, 2)
        target = np.stack([(pts[:, 0, 0] - self.cx - self.K[0, 1] * (pts[:, 0, 1] - self.cy) / self.fy) / self.fx,
                           (pts[:, 0, 1] - self.cy) / self.fy], axis=-1)
        h = 1e-7
        for _ in range(4):
            r = self.distort_normalized(xy) - target
            jx = (self.distort_normalized(xy + [h, 0]) - self.distort_normalized(xy - [h, 0])) / (2 * h)
            jy = (self.distort_normalized(xy + [0, h]) - self.distort_normalized(xy - [0, h])) / (2 * h)
            det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
            with np.errstate(invalid="ignore", divide="ignore"):
                dx = (jy[:, 1] * r[:, 0] - jy[:, 0] * r[:, 1]) / det
                dy = (-jx[:, 1] * r[:, 0] + jx[:, 0] * r[:, 1]) / det
            step = np.stack([dx, dy], axis=-1)
            xy = np.where(np.isfinite(step), xy - step, xy)
        return xy

    def bearings(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels ``(..., 2)`` -> unit bearing vectors ``(..., 3)`` in the camera frame."""
        xy = self.undistort_normalized(uv)
        b = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return b / np.linalg.norm(b, axis=-1, keepdims=True)

    # ------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, extra: dict | None = None) -> None:
        """Write OpenCV FileStorage YAML; the file appears whole or not at all."""
        import cv2

        path = os.fspath(path)
        tmp = f"{path}.tmp{os.getpid()}.yaml"
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", int(self.width))
            fs.write("image_height", int(self.height))
            fs.write("camera_matrix", self.K)
            fs.write("distortion_coefficients", self.dist.reshape(1, -1))
            fs.write("distortion_model", self.model)
            for k, v in {**self.extra, **(extra or {})}.items():
                if isinstance(v, (list, tuple, np.ndarray)):
                    arr = np.asarray(v, dtype=float)
                    # a 1-D array would be written as !!opencv-nd-matrix; a column reads everywhere
                    fs.write(k, arr.reshape(-1, 1) if arr.ndim == 1 else arr)
                elif isinstance(v, (int, float, str)):
                    fs.write(k, v)
                # nested mappings (ROS rectification/projection blocks) have no FileStorage form: dropped
        finally:
            fs.release()
        os.replace(tmp, path)

    def to_ros_dict(self, name: str = "camera") -> dict:
        P = np.hstack([self.K, np.zeros((3, 1))])
        return {
            "image_width": self.width,
            "image_height": self.height,
            "camera_name": name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in self.K.ravel()]},
            "distortion_model": {"plumb_bob": "plumb_bob", "rational": "rational_polynomial",
                                 "fisheye": "equidistant"}[self.model],
            "distortion_coefficients": {"rows": 1, "cols": int(self.dist.size),
                                        "data": [float(v) for v in self.dist]},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in np.eye(3).ravel()]},
            "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in P.ravel()]},
        }

    def save_ros(self, path: str | os.PathLike, name: str = "camera") -> None:
        path = os.fspath(path)
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as fh:
            yaml.safe_dump(self.to_ros_dict(name), fh, sort_keys=False)
        os.replace(tmp, path)


# ---------------------------------------------------------------- presets

PRESETS = {
    # 1280x1024 machine-vision camera, 1/1.8" sensor, 12 mm lens: mild barrel distortion
    "mv1280": dict(K=[[2400.0, 0, 639.5], [0, 2400.0, 511.5], [0, 0, 1]],
                   dist=[-0.12, 0.08, 0.0002, -0.0001, 0.0], width=1280, height=1024),
    # 640x480 low-cost module, wide lens: strong barrel distortion, off-centre principal point
    "lowcost640": dict(K=[[520.0, 0, 322.4], [0, 520.0, 241.1], [0, 0, 1]],
                       dist=[-0.28, 0.09, 0.0008, -0.0005, -0.012], width=640, height=480),
    # same optics as lowcost640 but distortion-free, for tests and solver studies
    "pinhole640": dict(K=[[520.0, 0, 319.5], [0, 520.0, 239.5], [0, 0, 1]],
                       dist=[0, 0, 0, 0, 0], width=640, height=480),
}


def preset_camera(name: str) -> Camera:
    try:
        p = PRESETS[name]
    except KeyError:
        raise UserError(f"unknown camera preset {name!r}; known: {', '.join(PRESETS)}") from None
    return Camera(np.array(p["K"]), np.array(p["dist"]), p["width"], p["height"])


_ROS_MODELS = {"plumb_bob": "plumb_bob", "rational_polynomial": "rational", "rational": "rational",
               "equidistant": "fisheye", "fisheye": "fisheye"}


def load_camera(spec: str | os.PathLike) -> Camera:
    """A preset name or a camera YAML file (OpenCV FileStorage or ROS camera_info)."""
    s = os.fspath(spec)
    if s in PRESETS:
        return preset_camera(s)
    if not os.path.exists(s):
        raise UserError(f"camera {s!r} is neither a preset ({', '.join(PRESETS)}) nor an existing file")
    try:
        with open(s, "rb") as fh:
            text = fh.read().decode("utf-8")
    except UnicodeDecodeError:
        raise UserError(f"camera file {s}: not a text file") from None
    try:
        doc = _parse_yaml_opencv_or_ros(text)
    except yaml.YAMLError as exc:
        raise UserError(f"camera file {s}: not valid YAML ({exc})") from None
    except RecursionError:
        raise UserError(f"camera file {s}: nested too deeply to be a camera file") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise UserError(f"camera file {s}: {exc}") from None
    if not isinstance(doc, dict):
        raise UserError(f"camera file {s}: expected a mapping with camera_matrix and image_width/height")
    try:
        return _camera_from_doc(doc)
    except UserError as exc:
        raise UserError(f"camera file {s}: {exc}") from None


def _parse_yaml_opencv_or_ros(text: str):
    # OpenCV FileStorage writes a "%YAML:1.0" directive and "!!opencv-matrix" tags,
    # neither of which PyYAML accepts; strip/teach them rather than depend on cv2 here.
    text = re.sub(r"^%YAML[: ]1\.\d+\s*\n", "", text)
    text = re.sub(r"^---\s*$", "", text, count=1, flags=re.M) if text.lstrip().startswith("---") else text

    class _Loader(yaml.SafeLoader):
        pass

    def _matrix(loader, node):
        m = loader.construct_mapping(node, deep=True)
        try:
            if _count_leaves(m["data"], MAX_FILE_MATRIX_VALUES) > MAX_FILE_MATRIX_VALUES:
                raise ValueError("too many values")
            if "sizes" in m:  # !!opencv-nd-matrix: what FileStorage writes for 1-D arrays
                return np.asarray(m["data"], dtype=float).reshape([int(v) for v in m["sizes"]])
            return np.asarray(m["data"], dtype=float).reshape(int(m["rows"]), int(m["cols"]))
        except (KeyError, TypeError, ValueError, OverflowError):
            raise yaml.YAMLError("malformed !!opencv-matrix (needs rows, cols, data)") from None

    _Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", _matrix)
    _Loader.add_constructor("tag:yaml.org,2002:opencv-nd-matrix", _matrix)
    _Loader.add_multi_constructor("!", lambda loader, suffix, node: loader.construct_mapping(node, deep=True)
                                  if isinstance(node, yaml.MappingNode) else loader.construct_scalar(node))
    return yaml.load(text, Loader=_Loader)


def _matrix_from(value, what: str, shape=None) -> np.ndarray:
    if isinstance(value, dict):
        data = value.get("data")
        rows, cols = value.get("rows"), value.get("cols")
    else:
        data, rows, cols = value, None, None
    if _count_leaves(data, MAX_MATRIX_VALUES) > MAX_MATRIX_VALUES:
        raise UserError(f"{what} must be a short list of numbers (at most {MAX_MATRIX_VALUES})")
    try:
        arr = np.asarray(data, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise UserError(f"{what} must be numbers, got {_short(data)}") from None
    if arr.ndim == 0:
        raise UserError(f"{what} must be a list of numbers")
    arr = arr.ravel()
    if rows is not None and cols is not None:
        try:
            if int(rows) * int(cols) != arr.size:
                raise UserError(f"{what}: rows*cols = {_short(rows)}*{_short(cols)} but {arr.size} values")
        except (TypeError, ValueError, OverflowError):
            raise UserError(f"{what}: rows and cols must be integers") from None
    if shape is not None:
        if arr.size != int(np.prod(shape)):
            raise UserError(f"{what} must have {int(np.prod(shape))} values, got {arr.size}")
        arr = arr.reshape(shape)
    return arr


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxset = 2, 4, 4, 4, 4


def _short(value, limit: int = 80) -> str:
    """Bounded repr() for messages: a huge bad value must not flood the terminal."""
    r = _REPR.repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _camera_from_doc(doc: dict) -> Camera:
    if "camera_matrix" not in doc:
        raise UserError("missing camera_matrix")
    K = _matrix_from(doc["camera_matrix"], "camera_matrix", (3, 3))
    dist = _matrix_from(doc.get("distortion_coefficients", [0, 0, 0, 0, 0]), "distortion_coefficients")
    model = doc.get("distortion_model")
    if isinstance(model, str):
        model = _ROS_MODELS.get(model.strip().lower())
        if model is None:
            raise UserError(f"unknown distortion_model {_short(doc['distortion_model'])}; "
                            f"known: {', '.join(_ROS_MODELS)}")
    else:
        model = "rational" if dist.size in (8, 12, 14) and np.any(dist[5:8]) else "plumb_bob"
    if model != "fisheye" and dist.size not in (4, 5, 8, 12, 14):
        raise UserError(f"distortion_coefficients must have 4, 5, 8, 12 or 14 values, got {dist.size}")
    if model != "fisheye" and dist.size > 8 and np.any(dist[8:]):
        raise UserError("thin-prism / tilted distortion terms (k7+) are not supported")
    if model != "fisheye" and dist.size > 8:
        dist = dist[:8]
    try:
        w, h = int(doc["image_width"]), int(doc["image_height"])
    except KeyError as exc:
        raise UserError(f"missing {exc.args[0]}") from None
    except (TypeError, ValueError, OverflowError):
        raise UserError("image_width and image_height must be integers") from None
    known = {"camera_matrix", "distortion_coefficients", "distortion_model", "image_width", "image_height"}
    extra = {k: v for k, v in doc.items() if isinstance(k, str) and k not in known}
    return Camera(K, dist, w, h, model=model, extra=extra)
