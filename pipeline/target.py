"""Emitter layouts of cooperative targets, and their right-angle triples.

A target is a rigid body with light emitters at known body-frame positions
(metres).  What makes the tailored P3P applicable is a *right-angle triple*:
three emitters ``(i, j, k)`` with the angle at ``j`` a right angle.  For each
such triple we precompute, once per target, the rigid transform from the
solver's canonical frame (``P_i = (0,0,0)``, ``P_j = (a,0,0)``,
``P_k = (a,b,0)``) into the body frame, so that a P3P solution in the
canonical frame turns into a body pose with one matrix product.

YAML format (DESIGN.md)::

    name: 3u
    body: {box: [0.1, 0.1, 0.3405]}
    emitters:
      - id: A1
        position: [0.05, 0.05, 0.17025]
        normal: [0.577, 0.577, 0.577]   # optional
        half_angle_deg: 80              # optional
        colour: [1.0, 0.0, 0.0]         # optional
        blink: "1101"                   # optional
"""
from __future__ import annotations

import itertools
import math
import os
import reprlib
from dataclasses import dataclass, field

import numpy as np
import yaml

from .errors import UserError

#: cosine below which an angle counts as a right angle (about 0.06 degrees)
RIGHT_ANGLE_COS_TOL = 1e-3
#: most emitters a target may have (the right-angle search is cubic in their number)
MAX_EMITTERS = 64
#: largest accepted |coordinate| of an emitter position or box extent, metres
MAX_COORD_M = 1e6


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxset = 2, 4, 4, 4, 4


def _short(value, limit: int = 80) -> str:
    """repr() cut to ``limit`` characters, so a huge bad value cannot flood the message."""
    r = _REPR.repr(value)  # bounded depth and length: never walks a whole alias bomb
    return r if len(r) <= limit else r[: limit - 3] + "..."


@dataclass(frozen=True)
class Emitter:
    id: str
    position: np.ndarray  # (3,) metres, body frame
    normal: np.ndarray | None = None  # (3,) unit, axis of the emission cone
    half_angle_deg: float | None = None
    colour: tuple[float, float, float] | None = None  # linear RGB
    blink: str | None = None  # "1101": on/off per frame, repeating


@dataclass(frozen=True)
class RightAngleTriple:
    """Emitters ``(i, j, k)``, right angle at ``j``; ``a = |P_j - P_i|``, ``b = |P_k - P_j|``.

    ``R_body_canon``, ``t_body_canon`` map the canonical solver frame into the
    body frame: ``X_body = R_body_canon @ X_canon + t_body_canon``.
    """

    i: int
    j: int
    k: int
    a: float
    b: float
    R_body_canon: np.ndarray
    t_body_canon: np.ndarray

    @property
    def indices(self) -> tuple[int, int, int]:
        return (self.i, self.j, self.k)

    @property
    def is_square(self) -> bool:
        return math.isclose(self.a, self.b, rel_tol=1e-12)


@dataclass
class Target:
    name: str
    emitters: list[Emitter]
    box: np.ndarray | None = None  # (3,) body extents, centred on the origin
    triples: list[RightAngleTriple] = field(default_factory=list)

    def __post_init__(self):
        if len(self.emitters) < 3:
            raise UserError(f"target {self.name!r} has {len(self.emitters)} emitters; at least 3 are needed")
        if len(self.emitters) > MAX_EMITTERS:
            raise UserError(f"target {self.name!r} has {len(self.emitters)} emitters; at most {MAX_EMITTERS} "
                            "are supported")
        ids = [e.id for e in self.emitters]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise UserError(f"target {self.name!r}: emitter ids must be unique, repeated: {dupes}")
        if not self.triples:
            self.triples = find_right_angle_triples(self.positions)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) emitter positions in the body frame, metres."""
        return np.array([e.position for e in self.emitters], dtype=float)

    @property
    def ids(self) -> list[str]:
        return [e.id for e in self.emitters]

    def __len__(self) -> int:
        return len(self.emitters)

    def index(self, emitter_id: str) -> int:
        try:
            return self.ids.index(emitter_id)
        except ValueError:
            raise KeyError(f"target {self.name!r} has no emitter {emitter_id!r}") from None

    def to_dict(self) -> dict:
        out: dict = {"name": self.name}
        if self.box is not None:
            out["body"] = {"box": [float(v) for v in self.box]}
        ems = []
        for e in self.emitters:
            d: dict = {"id": e.id, "position": [float(v) for v in e.position]}
            if e.normal is not None:
                d["normal"] = [float(v) for v in e.normal]
            if e.half_angle_deg is not None:
                d["half_angle_deg"] = float(e.half_angle_deg)
            if e.colour is not None:
                d["colour"] = [float(v) for v in e.colour]
            if e.blink is not None:
                d["blink"] = e.blink
            ems.append(d)
        out["emitters"] = ems
        return out

    def save(self, path: str | os.PathLike) -> None:
        with open(path, "w") as fh:
            yaml.safe_dump(self.to_dict(), fh, sort_keys=False, default_flow_style=None)


def find_right_angle_triples(positions: np.ndarray, cos_tol: float = RIGHT_ANGLE_COS_TOL) -> list[RightAngleTriple]:
    """All right-angle triples of a point set, one per unordered pair of legs.

    ``(i, j, k)`` and ``(k, j, i)`` describe the same corner; only ``i < k`` is kept.
    Sorted best-conditioned first (longest shorter leg), so callers that want
    "a good triple" can take the first visible one.
    """
    P = np.asarray(positions, dtype=float)
    out = []
    for j in range(len(P)):
        for i, k in itertools.combinations([m for m in range(len(P)) if m != j], 2):
            u, v = P[j] - P[i], P[k] - P[j]
            a, b = float(np.linalg.norm(u)), float(np.linalg.norm(v))
            if a < 1e-9 or b < 1e-9:
                continue
            if abs(np.dot(u, v)) / (a * b) > cos_tol:
                continue
            ex, ey = u / a, v / b
            ey = ey - ex * np.dot(ex, ey)  # make the frame exactly orthonormal
            ey /= np.linalg.norm(ey)
            R = np.column_stack([ex, ey, np.cross(ex, ey)])
            out.append(RightAngleTriple(i, j, k, a, b, R, P[i].copy()))
    out.sort(key=lambda tr: -min(tr.a, tr.b))
    return out


# ---------------------------------------------------------------- presets

_SIGNS = list(itertools.product((-1, 1), repeat=3))


def box_target(name: str, extents) -> Target:
    """Emitters at the 8 vertices of a box centred on the body origin.

    Ids name the vertex by the signs of its coordinates, e.g. ``+x-y+z``; each
    emitter faces outwards along the vertex diagonal with an 85 degree cone.
    """
    ext = np.asarray(extents, dtype=float)
    ems = []
    for s in _SIGNS:
        s = np.array(s, dtype=float)
        eid = "".join(f"{'+' if v > 0 else '-'}{ax}" for v, ax in zip(s, "xyz"))
        ems.append(Emitter(eid, s * ext / 2, normal=s / np.sqrt(3.0), half_angle_deg=85.0))
    return Target(name, ems, box=ext)


def rect_target(a: float = 0.1, b: float = 0.3, name: str = "rect") -> Target:
    """Flat ``a x b`` rectangle of 4 emitters in the body x-y plane (the thesis's test target, u = b / a)."""
    corners = [(-a / 2, -b / 2), (a / 2, -b / 2), (a / 2, b / 2), (-a / 2, b / 2)]
    ems = [Emitter(f"R{n + 1}", np.array([x, y, 0.0]), normal=np.array([0.0, 0.0, 1.0]), half_angle_deg=85.0)
           for n, (x, y) in enumerate(corners)]
    return Target(name, ems, box=np.array([a, b, 0.0]))


PRESETS = {
    "rect": lambda: rect_target(),
    "1u": lambda: box_target("1u", [0.1, 0.1, 0.1135]),
    "3u": lambda: box_target("3u", [0.1, 0.1, 0.3405]),
}


def load_target(spec: str | os.PathLike) -> Target:
    """A preset name (``rect``, ``1u``, ``3u``) or the path of a target YAML file."""
    s = str(spec)
    if s in PRESETS:
        return PRESETS[s]()
    if not os.path.exists(s):
        raise UserError(f"target {s!r} is neither a preset ({', '.join(PRESETS)}) nor an existing file")
    try:
        with open(s, encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        raise UserError(f"target file {s}: not valid YAML ({exc})") from None
    except UnicodeDecodeError:
        raise UserError(f"target file {s}: not a text file") from None
    except RecursionError:
        raise UserError(f"target file {s}: nested too deeply to be a target file") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise UserError(f"target file {s}: {exc}") from None
    return target_from_dict(doc, source=s)


def _vec3(value, what: str, source: str) -> np.ndarray:
    # check the shape before converting: np.asarray on a YAML alias bomb would
    # build a gigantic array, and Python ints beyond float range overflow
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise UserError(f"{source}: {what} must be 3 finite numbers, got {_short(value)}")
    try:
        v = np.array([float(x) for x in value], dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise UserError(f"{source}: {what} must be a list of 3 numbers, got {_short(value)}") from None
    if not np.all(np.isfinite(v)) or np.any(np.abs(v) > MAX_COORD_M):
        raise UserError(f"{source}: {what} must be 3 finite numbers of magnitude <= {MAX_COORD_M:g}, "
                        f"got {_short(value)}")
    return v


def _scalar_str(value, what: str, source: str) -> str:
    # str() of a nested YAML alias bomb would walk billions of shared nodes
    if isinstance(value, (list, tuple, dict, set)):
        raise UserError(f"{source}: {what} must be a string, got {type(value).__name__}")
    return str(value)


def target_from_dict(doc, source: str = "target") -> Target:
    if not isinstance(doc, dict):
        raise UserError(f"{source}: expected a mapping with 'emitters', got {type(doc).__name__}")
    raw = doc.get("emitters")
    if not isinstance(raw, list) or not raw:
        raise UserError(f"{source}: 'emitters' must be a non-empty list of {{id, position}}")
    if len(raw) > MAX_EMITTERS:
        raise UserError(f"{source}: {len(raw)} emitters; at most {MAX_EMITTERS} are supported")
    ems = []
    for n, e in enumerate(raw):
        if not isinstance(e, dict) or "position" not in e:
            raise UserError(f"{source}: emitter #{n} needs at least 'position' (and an 'id')")
        eid = _scalar_str(e.get("id", f"E{n}"), f"emitter #{n} id", source)
        where = f"emitter {eid!r}"
        normal = e.get("normal")
        if normal is not None:
            normal = _vec3(normal, f"{where} normal", source)
            nn = np.abs(normal).max()
            if nn == 0:
                raise UserError(f"{source}: {where} normal is zero")
            normal = normal / nn  # scale first: the norm of a denormal vector is inexact
            normal = normal / np.linalg.norm(normal)
        half = e.get("half_angle_deg")
        if half is not None:
            try:
                half = float(half)
            except (TypeError, ValueError, OverflowError):
                raise UserError(f"{source}: {where} half_angle_deg must be a number") from None
            if not 0 < half <= 180:
                raise UserError(f"{source}: {where} half_angle_deg must be in (0, 180], got {half}")
        colour = e.get("colour")
        if colour is not None:
            colour = tuple(float(c) for c in _vec3(colour, f"{where} colour", source))
        blink = e.get("blink")
        if blink is not None:
            blink = _scalar_str(blink, f"{where} blink", source)
            if not blink or set(blink) - {"0", "1"}:
                raise UserError(f"{source}: {where} blink must be a string of 0 and 1, got {_short(blink)}")
        ems.append(Emitter(eid, _vec3(e["position"], f"{where} position", source), normal, half, colour, blink))
    box = None
    body = doc.get("body")
    if isinstance(body, dict) and "box" in body:
        box = _vec3(body["box"], "body box", source)
        if np.any(box < 0):
            raise UserError(f"{source}: body box extents must be >= 0")
    return Target(_scalar_str(doc.get("name", "custom"), "name", source), ems, box=box)
