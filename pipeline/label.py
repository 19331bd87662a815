"""Which blob is which emitter.

Three ways, tried in this order by :mod:`pipeline.track`:

1. **Prediction** (:func:`associate`): while tracking, project the target at the
   predicted pose and take, for every emitter, the nearest unclaimed blob within
   a gate.
2. **Identity codes** (:func:`code_compatibility`): a blob whose colour does not
   match an emitter's colour cannot be that emitter; an emitter whose blink
   pattern is off in this frame (bit ``pattern[frame % len(pattern)]``) cannot
   be seen at all.  When the codes alone pair every blob with exactly one
   emitter, that is the labelling; otherwise they prune the geometric search.
3. **Geometric search** (:func:`search`): every ordered triple of blobs against
   every right-angle triple of the target, solved in one batched call of the
   tailored P3P per distinct leg pair ``(a, b)`` (the canonical solution depends
   only on the legs; each target triple with those legs is then one matrix
   product away).  Each candidate pose is verified by projecting every emitter
   and counting the blobs it explains within ``gate_px`` (inliers; one blob per
   emitter; an emitter the pose puts outside its emission cone or behind the
   body explains nothing).  The best ``refine_top`` distinct labellings are then
   refined (pose from their labels with the Gauss-Newton finish, re-association,
   once more) and must reproject every label within ``refine_gate_px``; the
   winner has the most labels, then the fewest emitters that should be visible
   but are not explained, then the lowest reprojection error.

Bounding the search: only the ``max_search_blobs`` brightest blobs (default 10)
enter the triples, in stages (first the 6 brightest, then all 10): with ``m``
blobs there are ``m (m-1) (m-2)`` ordered triples (720 for 10), times 24
oriented target triples (3U, 1U) times up to 4 P3P roots, so the worst case is
about 70 000 hypotheses, verified in vectorised NumPy in tens of ms.  A stage
stops the search when its winner explains every emitter it predicts visible.
Blobs beyond the triple cap still count as inliers during verification, up to
``max_verify_blobs`` (30) of them; verification projects every emitter under every
hypothesis with one matrix product and finds each emitter's nearest blob in one pass
per blob over ``(hypotheses, emitters)`` arrays (a few MB at the 70 000 worst case).

Symmetric targets without identity codes (the plain 1U and 3U presets: 8
identical vertex emitters on a box) are labelled only up to the body's
symmetry; :class:`Labelling` then has ``ambiguous=True`` and, when a prior pose
is given, the hypothesis nearest to it is chosen.  Only labellings that name
some spot differently count as ties: two that differ just in which of two
spots a pixel or two apart (an emitter and a glint on it) one emitter takes
are the same identification.

While tracking, :func:`associate` first estimates the common image shift of
the prediction (the median over the nearest pairs) and, when it is more than a
quarter of the gate, matches again around the shifted prediction with half the
gate: a glint that happens to sit at the stale prediction of an emitter the
prediction wrongly calls visible is then not taken for it.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .target import Target

__all__ = ["LabelConfig", "Labelling", "associate", "code_compatibility", "expected_visible", "search",
           "label_by_codes"]


@dataclass
class LabelConfig:
    """gate_px: an emitter's reprojection explains a blob within this distance (pixels).
    max_search_blobs: the geometric search uses at most the brightest N blobs in its triples.
    stages: blob counts of the search stages (each capped by max_search_blobs).
    min_inliers: a labelling needs at least this many emitters (4: one more than P3P).
    colour_tol: largest distance between a blob's and an emitter's normalised colour (0..~1.4).
    refine_top: this many of the best distinct labellings are refined (Gauss-Newton pose) and re-scored.
    refine_gate_px: after refinement, every labelled emitter must reproject this close to its blob.
    max_verify_blobs: at most this many (brightest) blobs can explain an emitter during the search.
    cone_margin_deg: emission cones widened by this to explain a blob, narrowed by it to count as missing.
    """

    gate_px: float = 3.0
    max_search_blobs: int = 10
    stages: tuple = (6, 10)
    min_inliers: int = 4
    colour_tol: float = 0.5
    refine_top: int = 6
    max_verify_blobs: int = 30
    cone_margin_deg: float = 10.0
    refine_gate_px: float = 1.0


@dataclass
class Labelling:
    """blob_of: (N_emitters,) blob index per emitter, -1 if not seen.

    R, t: pose of the winning hypothesis (None when no labelling was found).
    inliers: emitters labelled.  missing: emitters predicted visible but unexplained.
    rms_px: reprojection RMS of the labelled emitters (approximate: pinhole scale).
    hypotheses: number of pose hypotheses verified.  method: "track", "codes", "search" or "none".
    ambiguous: another hypothesis with different labels scored the same (symmetric target).
    """

    blob_of: np.ndarray
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    inliers: int = 0
    missing: int = 0
    rms_px: float = float("nan")
    hypotheses: int = 0
    method: str = "none"
    ambiguous: bool = False

    @property
    def ok(self) -> bool:
        return self.R is not None

    @property
    def ids(self):
        return np.flatnonzero(self.blob_of >= 0)


def _positions(target: Target) -> np.ndarray:
    """target.positions, cached on the target (the property builds a new array each call; the
    per-frame path reads it several times).  Rebuilt if the emitters change."""
    cache = target.__dict__.setdefault("_orthopose_label_cache", {})
    hit = cache.get("positions")
    key = (id(target.emitters), len(target.emitters))
    if hit is None or hit[0] != key:
        P = target.positions
        P.setflags(write=False)
        hit = cache["positions"] = (key, P)
    return hit[1]


# ------------------------------------------------------------------ codes

def _norm_colour(c) -> np.ndarray:
    c = np.maximum(np.asarray(c, dtype=float), 0.0)
    s = np.linalg.norm(c, axis=-1, keepdims=True)
    return np.where(s > 0, c / np.where(s > 0, s, 1), 1 / np.sqrt(3))


def _code_cache(target: Target) -> dict:
    """Per-target constants of the identity codes (rebuilt if the emitters change)."""
    cache = target.__dict__.setdefault("_orthopose_label_cache", {})
    key = ("codes", id(target.emitters), len(target.emitters))
    hit = cache.get(key)
    if hit is None:
        ecol = [e.colour for e in target.emitters]
        has = np.array([c is not None for c in ecol], bool)
        E = _norm_colour(np.array([c if c is not None else (1, 1, 1) for c in ecol], float).reshape(-1, 3))
        Em = np.array([ce if ce is not None else (0.5, 0.5, 0.5) for ce in ecol], float).reshape(-1, 3)
        usable = np.all((np.abs(Em) < 0.05) | (np.abs(Em - 1) < 0.05), axis=1) & (Em > 0.5).any(axis=1)
        on = Em > 0.5  # (N, 3)
        ones = np.ones(len(target), bool)
        ones.setflags(write=False)
        hit = cache[key] = dict(has=has, any=bool(has.any()), E=E, usable=usable, on=on, ecol=ecol,
                                blink=any(e.blink for e in target.emitters), ones=ones)
    return hit


def blink_on(target: Target, frame_index: int | None) -> np.ndarray:
    """(N,) bool: emitter is lit in this frame (no blink pattern or no frame index: True)."""
    cc = _code_cache(target)
    if frame_index is None or not cc["blink"]:
        return cc["ones"].copy()
    on = np.ones(len(target), bool)
    for n, e in enumerate(target.emitters):
        if e.blink:
            on[n] = e.blink[int(frame_index) % len(e.blink)] == "1"
    return on


def code_compatibility(target: Target, colours: np.ndarray | None, n_blobs: int,
                       frame_index: int | None = None, colour_tol: float = 0.35) -> np.ndarray:
    """(n_blobs, N) bool: blob could be emitter, by colour and blink codes (all True without codes)."""
    cc = _code_cache(target)
    comp = np.empty((n_blobs, len(target)), bool)
    comp[...] = blink_on(target, frame_index)[None, :] if cc["blink"] else True
    if colours is not None and n_blobs and cc["any"]:
        B = _norm_colour(colours)
        d = np.linalg.norm(B[:, None, :] - cc["E"][None, :, :], axis=-1)
        comp &= (d <= colour_tol) | ~cc["has"][None, :] | _mixture_compatible(colours, cc["ecol"], cc)
    return comp


def _mixture_compatible(colours: np.ndarray, ecol: list, cc: dict | None = None) -> np.ndarray:
    """(n, N) bool: blob colour = emitter colour + some white (a sun glint or the lit body merged into
    the spot): the emitter's lit channels are all near the blob's maximum and its dark channels clearly
    below them.  Emitters with a colour that is not a 0/1 channel pattern get False (distance test only)."""
    c = np.maximum(np.asarray(colours, float).reshape(-1, 3), 0.0)
    mx = c.max(axis=1, keepdims=True)
    c = np.where(mx > 0, c / np.where(mx > 0, mx, 1), 1.0)
    if cc is None:
        E = np.array([ce if ce is not None else (0.5, 0.5, 0.5) for ce in ecol], float).reshape(-1, 3)
        usable = np.all((np.abs(E) < 0.05) | (np.abs(E - 1) < 0.05), axis=1) & (E > 0.5).any(axis=1)
        on = E > 0.5  # (N, 3)
    else:
        usable, on = cc["usable"], cc["on"]
    cc_ = c[:, None, :]
    lit = np.where(on[None], cc_, np.inf).min(axis=2)
    dark = np.where(on[None], -np.inf, cc_).max(axis=2)
    return (lit >= 0.75) & (dark <= lit - 0.15) & usable[None, :]


def label_by_codes(comp: np.ndarray) -> np.ndarray | None:
    """Labels straight from the codes when they are unambiguous: every blob fits exactly one
    emitter and no emitter gets two blobs.  Returns blob_of (N,) or None."""
    if comp.size == 0 or comp.all():
        return None
    nb, N = comp.shape
    blob_of = np.full(N, -1)
    for b in range(nb):
        cand = np.flatnonzero(comp[b])
        if len(cand) != 1:
            return None
        if blob_of[cand[0]] >= 0:
            return None
        blob_of[cand[0]] = b
    # an emitter's code must also be unique among the emitters for a blob to identify it
    if np.any(comp.sum(axis=1) != 1):
        return None
    return blob_of


# ------------------------------------------------------------------ visibility

def _cones(target: Target, margin_deg: float):
    """(N, 3) cone axes and (N,) cosines of the half-angles (+ margin); (None, None) without cones."""
    key = ("_orthopose_cones", float(margin_deg))
    cache = target.__dict__.setdefault("_orthopose_label_cache", {})
    if key not in cache:
        nrm = np.zeros((len(target), 3))
        cosh = np.full(len(target), -2.0)  # no cone: always inside
        any_cone = False
        for n, e in enumerate(target.emitters):
            if e.normal is not None and e.half_angle_deg is not None:
                nrm[n] = e.normal
                cosh[n] = np.cos(np.radians(min(max(e.half_angle_deg + margin_deg, 0.0), 180.0)))
                any_cone = True
        cache[key] = (nrm, cosh) if any_cone else (None, None)
    return cache[key]


def _row_dots(target: Target, name: str, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(N,) row-wise dot products of two per-emitter arrays, cached on the target."""
    cache = target.__dict__.setdefault("_orthopose_label_cache", {})
    key = ("rowdots", name, id(target.emitters), len(target.emitters))
    if key not in cache:
        cache[key] = (np.asarray(A, float) * np.asarray(B, float)).sum(axis=1)
    return cache[key]


def _vertex_signs(target: Target):
    """(N, 3) signs of the emitters' coordinates when every emitter is a vertex of the body box (cached),
    else None."""
    cache = target.__dict__.setdefault("_orthopose_label_cache", {})
    key = ("vertex_signs", id(target.emitters), len(target.emitters))
    if key not in cache:
        out = None
        if target.box is not None and np.all(np.asarray(target.box) > 0):
            P = _positions(target)
            h = np.asarray(target.box, float) / 2
            if np.allclose(np.abs(P), h[None, :], rtol=0, atol=1e-9):
                out = np.sign(P)
        cache[key] = out
    return cache[key]


def expected_visible(target: Target, R: np.ndarray, t: np.ndarray, camera: Camera | None = None,
                     frame_index: int | None = None, cone_margin_deg: float = 0.0,
                     also_margin_deg: float | None = None):
    """(..., N) bool: emitter in front of the camera, inside its emission cone, not hidden by the body box,
    lit (blink) and, with a camera, inside the image.  ``cone_margin_deg`` widens (> 0) or narrows (< 0)
    every emission cone: the search lets an emitter explain a blob with a wider cone and counts it as
    missing only with a narrower one, so poses near a cone's edge are not judged on a coin toss.
    With ``also_margin_deg``, returns the pair (visible with cone_margin_deg, visible with also_margin_deg)
    from one pass over the poses."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    P = _positions(target)
    if camera is not None:
        Xc = np.einsum("...ij,nj->...ni", R, P) + t[..., None, :]
        vis = Xc[..., 2] > 1e-9
    else:
        vis = (R[..., 2, :] @ P.T + t[..., 2:3]) > 1e-9
    C = -(np.swapaxes(R, -1, -2) @ t[..., None])[..., 0]  # camera centre in the body frame
    nrm, cosh = _cones(target, cone_margin_deg)
    vis2 = None
    if nrm is not None:
        # (C - P_n) . nrm_n and |C - P_n| without the (..., N, 3) differences
        dot = C @ nrm.T - _row_dots(target, "pn", P, nrm)
        d2 = (C * C).sum(axis=-1)[..., None] - 2.0 * (C @ P.T) + _row_dots(target, "pp", P, P)
        cosang = dot / np.sqrt(np.maximum(d2, 1e-24))
        if also_margin_deg is not None:
            vis2 = vis & (cosang >= _cones(target, also_margin_deg)[1])
        vis &= (cosang >= cosh)
    elif also_margin_deg is not None:
        vis2 = vis.copy()
    vsign = _vertex_signs(target)
    if vsign is not None:
        # every emitter sits on a box vertex: it is hidden exactly when the line of sight points into the
        # box's corner (towards the inside of all three faces meeting there), i.e. the camera is not
        # beyond any of those faces.  Same answer as the segment test below, a fraction of its cost.
        h = np.asarray(target.box, float) / 2
        beyond = (C[..., 0:1] * vsign[:, 0]) > h[0]
        beyond |= (C[..., 1:2] * vsign[:, 1]) > h[1]
        beyond |= (C[..., 2:3] * vsign[:, 2]) > h[2]
        vis &= beyond
        if vis2 is not None:
            vis2 &= beyond
    elif target.box is not None and np.all(target.box > 0):
        h = np.asarray(target.box) / 2
        to_cam = C[..., None, :] - P  # (..., N, 3)
        d = to_cam / np.maximum(np.linalg.norm(to_cam, axis=-1), 1e-12)[..., None]
        # segment from the emitter (nudged 1 mm towards the camera) to the camera: does it cross the box?
        start = P + d * 1e-3
        seg = C[..., None, :] - start
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / seg
            t1 = (-h - start) * inv
            t2 = (h - start) * inv
        tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
        inside0 = np.all(np.abs(start) < h, axis=-1)
        hit = ((tmax >= np.maximum(tmin, 0)) & (tmin <= 1)) | inside0
        vis &= ~hit
        if vis2 is not None:
            vis2 &= ~hit
    on = blink_on(target, frame_index)
    vis &= on
    if camera is not None:
        uv = camera.project(Xc)
        inimg = (uv[..., 0] >= -0.5) & (uv[..., 0] <= camera.width - 0.5) & \
            (uv[..., 1] >= -0.5) & (uv[..., 1] <= camera.height - 0.5)
        vis &= inimg
        if vis2 is not None:
            vis2 &= inimg
    if vis2 is not None:
        vis2 &= on
        return vis, vis2
    return vis


# ------------------------------------------------------------------ prediction

def associate(target: Target, camera: Camera, uv: np.ndarray, R, t, gate_px: float,
              comp: np.ndarray | None = None, frame_index: int | None = None,
              cone_margin_deg: float = 10.0, pred_uv: np.ndarray | None = None,
              visible: np.ndarray | None = None, shift_check: bool = True) -> np.ndarray:
    """blob_of (N,): for each emitter predicted visible at pose (R, t), the nearest blob within gate_px,
    each blob used once (closest pairs first).  ``pred_uv`` (N, 2) and ``visible`` (N,), when the caller
    has them for this pose already, save projecting again.  ``shift_check``: when the nearest pairs agree on
    a common shift of more than a quarter of the gate, match again around the shifted prediction with half
    the gate (at least 1.5 px)."""
    N = len(target)
    blob_of = np.full(N, -1)
    uv = np.asarray(uv, float).reshape(-1, 2)
    if len(uv) == 0:
        return blob_of
    if pred_uv is None:
        Xc = np.asarray(R) @ _positions(target).T + np.asarray(t).reshape(3, 1)
        pred = camera.project(Xc.T)
    else:
        pred = pred_uv
    vis = expected_visible(target, R, t, None, frame_index, cone_margin_deg) if visible is None else visible
    d = np.linalg.norm(pred[:, None, :] - uv[None, :, :], axis=-1)
    d[~vis] = np.inf
    if comp is not None:
        d[~comp.T] = np.inf
    d[~np.isfinite(d)] = np.inf
    if shift_check and np.isfinite(gate_px) and gate_px > 1.5:
        # the prediction is off mostly by a common image shift (a pose a frame old): estimate that shift from
        # the nearest pairs and match again around the shifted prediction with half the gate, so a glint that
        # happens to sit near an emitter's unshifted prediction (a hidden one the prediction calls visible)
        # is not taken for it when the emitters themselves moved by a pixel or two
        near = d.argmin(axis=1)
        okn = np.isfinite(d[np.arange(N), near]) & (d[np.arange(N), near] <= gate_px)
        if okn.sum() >= 3:
            dd = np.sort(uv[near[okn]] - pred[okn], axis=0)  # the median shift (np.median costs ~10x more)
            sh = 0.5 * (dd[(len(dd) - 1) // 2] + dd[len(dd) // 2])
            if float(np.hypot(*sh)) > 0.25 * gate_px:
                pred = pred + sh
                d = np.linalg.norm(pred[:, None, :] - uv[None, :, :], axis=-1)
                d[~vis] = np.inf
                if comp is not None:
                    d[~comp.T] = np.inf
                d[~np.isfinite(d)] = np.inf
                gate_px = max(0.5 * gate_px, 1.5)
    if len(uv) <= N and np.all(np.sum(d <= gate_px, axis=0) <= 1) and np.all(np.sum(d <= gate_px, axis=1) <= 1):
        # every emitter has at most one blob in its gate and vice versa (the usual tracked frame)
        e, b = np.nonzero(d <= gate_px)
        blob_of[e] = b
        return blob_of
    order = np.argsort(d, axis=None)
    used = np.zeros(len(uv), bool)
    for flat in order:
        e, b = divmod(int(flat), len(uv))
        if d[e, b] > gate_px:
            break
        if blob_of[e] < 0 and not used[b]:
            blob_of[e] = b
            used[b] = True
    return blob_of


# ------------------------------------------------------------------ geometric search

_PERM_CACHE: dict[int, np.ndarray] = {}
_TRIPLE_CACHE: dict[int, tuple] = {}


def _perms(m: int) -> np.ndarray:
    if m not in _PERM_CACHE:
        _PERM_CACHE[m] = np.array(list(itertools.permutations(range(m), 3)), dtype=int).reshape(-1, 3)
    return _PERM_CACHE[m]


def _oriented_triples(target: Target):
    """Target right-angle triples oriented so the first leg is the shorter (a <= b), grouped by (a, b).

    Returns a list of ``(a, b, idx (G,3), R_canon_body (G,3,3), t_body_canon (G,3))``.
    An ordered blob triple solved with legs (a, b) covers both orientations of every corner.
    """
    key = id(target)
    hit = _TRIPLE_CACHE.get(key)
    if hit is not None and hit[0] is target:
        return hit[1]
    P = target.positions
    groups: dict = {}
    for tr in target.triples:
        i, j, k, a, b = tr.i, tr.j, tr.k, tr.a, tr.b
        if a > b * (1 + 1e-12):
            i, k, a, b = k, i, b, a
        ex = (P[j] - P[i]) / a
        ey = (P[k] - P[j]) / b
        ey = ey - ex * (ex @ ey)
        ey /= np.linalg.norm(ey)
        Rbc = np.column_stack([ex, ey, np.cross(ex, ey)])
        g = groups.setdefault((round(a, 12), round(b, 12)), [])
        g.append(((i, j, k), Rbc, P[i].copy()))
    out = []
    for (a, b), items in groups.items():
        idx = np.array([it[0] for it in items], dtype=int)
        Rcb = np.array([it[1].T for it in items])  # canonical <- body rotation
        tbc = np.array([it[2] for it in items])
        out.append((a, b, idx, Rcb, tbc))
    _TRIPLE_CACHE[key] = (target, out)
    return out


def _p3p(bearings: np.ndarray, a: float, b: float):
    """Batched tailored P3P of one right-angle triple (the square solver when a == b)."""
    from . import p3p

    if abs(a - b) <= 1e-12 * max(a, b):
        return p3p.kneip_square(bearings, a)
    return p3p.kneip_orthogonal(bearings, a, b)


def search(target: Target, camera: Camera, uv: np.ndarray, bearings: np.ndarray,
           config: LabelConfig | None = None, comp: np.ndarray | None = None,
           frame_index: int | None = None, prior=None) -> Labelling:
    """Geometric labelling by exhaustive triple search (see the module docstring).

    uv: (n, 2) blob pixels, brightest first; bearings: (n, 3) their unit bearings.
    comp: optional (n, N) code compatibility.  prior: optional (R, t) to break symmetric ties.
    """
    cfg = config or LabelConfig()
    N = len(target)
    n = len(uv)
    none = Labelling(np.full(N, -1))
    if n < 3:
        return none
    if comp is None:
        comp = np.ones((n, N), bool)
    nv = min(n, cfg.max_verify_blobs)  # blobs that may explain an emitter (brightest first)
    uv, bearings, comp, n = uv[:nv], bearings[:nv], comp[:nv], nv
    f = 0.5 * (camera.fx + camera.fy)
    gate = cfg.gate_px / f
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_all = bearings[:, :2] / bearings[:, 2:3]
    xy_all = np.where(np.isfinite(xy_all), xy_all, 1e6)
    P = target.positions
    total = 0
    tried = 0
    pool: list = []
    for stage in cfg.stages:
        m = min(stage, cfg.max_search_blobs, n)
        if m < 3 or m <= tried:
            continue
        res = _search_stage(target, camera, P, xy_all, bearings, comp, m, tried, gate, frame_index, cfg)
        tried = m
        if res is None:
            continue
        total += res["hypotheses"]
        got = _refine_candidates(target, camera, xy_all, bearings, comp, res["cands"], cfg, frame_index)
        if not got:
            # every one of the best few failed refinement (hypotheses that took glints for hidden emitters
            # score more inliers than the right one): refine the runners-up too (3 x as many, all of them,
            # so that a symmetric tie among them is still seen)
            more = res["more"]()
            if more:
                got = _refine_candidates(target, camera, xy_all, bearings, comp, more, cfg, frame_index)
        pool.extend(got)
        pool.sort(key=lambda c: (-c["inliers"], c["missing"], c["rms"]))
        if pool and pool[0]["inliers"] >= cfg.min_inliers and pool[0]["missing"] == 0:
            break
    if not pool or pool[0]["inliers"] < cfg.min_inliers:
        return Labelling(np.full(N, -1), hypotheses=total)
    best = pool[0]
    # ambiguity: equally good refined labellings that differ (symmetric targets)
    # (two labellings that give every blob they share the same emitter are not a symmetric ambiguity: they
    # only differ in which of two nearly coincident spots, an emitter and a glint on top of it, one emitter
    # takes)
    ties = [c for c in pool[1:] if c["inliers"] == best["inliers"] and c["missing"] == best["missing"]
            and c["rms"] <= 1.5 * best["rms"] + 0.05 * gate
            and _identity_conflict(c["blob_of"], best["blob_of"], xy_all, gate)]
    amb = bool(ties)
    if amb and prior is not None:
        R0 = np.asarray(prior[0])
        allc = [best] + ties
        ang = [np.arccos(np.clip((np.trace(R0.T @ c["R"]) - 1) / 2, -1, 1)) for c in allc]
        best = allc[int(np.argmin(ang))]
    return Labelling(best["blob_of"], best["R"], best["t"], int(best["inliers"]), int(best["missing"]),
                     float(best["rms"] * f), total, "search", amb)


def _identity_conflict(bo1: np.ndarray, bo2: np.ndarray, xy: np.ndarray, same: float) -> bool:
    """Do two labellings name the same spot differently?  True when a blob labelled by both gets different
    emitters, or an emitter labelled by both gets blobs more than ``same`` apart (normalised coordinates:
    distinct spots, not a spot and a glint merged into it)."""
    e1 = np.flatnonzero(bo1 >= 0)
    name1 = dict(zip(bo1[e1].tolist(), e1.tolist()))
    for e in np.flatnonzero(bo2 >= 0).tolist():
        b = int(bo2[e])
        if b in name1 and name1[b] != e:
            return True
        b1 = int(bo1[e])
        if b1 >= 0 and b1 != b and float(np.hypot(*(xy[b1] - xy[b]))) > same:
            return True
    return False


def _pose_of_labels(target, bearings, bo):
    """estimate_pose with the Gauss-Newton finish from the bearings of the blobs ``bo`` names (one entry
    per emitter, -1: not seen): ``(R, t)``, or None when it finds no pose."""
    from .solve import estimate_pose

    m = bo >= 0
    b = np.full((len(bo), 3), np.nan)
    b[m] = bearings[bo[m]]
    pr = estimate_pose(b, target, gauss_newton=True)
    return (np.asarray(pr.R), np.asarray(pr.t)) if bool(pr.ok) else None


def _refine_candidates(target, camera, xy_all, bearings, comp, cands, cfg, frame_index):
    """Refine each candidate labelling (pose from its labels with the Gauss-Newton finish), then count again
    the emitters it explains within ``refine_gate_px``: a P3P pose from three noisy blobs extrapolates
    poorly to the others, the refined one does not."""
    N = len(target)
    f = 0.5 * (camera.fx + camera.fy)
    g2 = (cfg.refine_gate_px / f) ** 2
    out = []
    P = target.positions
    for c in cands:
        bo = c["blob_of"]
        m = bo >= 0
        if m.sum() < 3:
            continue
        if m.sum() >= 4:
            pose = _pose_of_labels(target, bearings, bo)
            if pose is None:
                continue
            R, t = pose
        else:
            R, t = c["R"], c["t"]
        for _ in range(2):  # re-associate at the refined pose (may pick up emitters), refine once more
            Xc = P @ R.T + t
            if np.any(Xc[:, 2] <= 0):
                break
            proj = Xc[:, :2] / Xc[:, 2:3]
            d2 = ((proj[:, None, :] - xy_all[None]) ** 2).sum(-1)
            d2 = np.where(comp.T, d2, np.inf)
            j = np.argmin(d2, axis=1)
            dmin = d2[np.arange(N), j]
            vis = expected_visible(target, R, t, None, frame_index, cfg.cone_margin_deg)
            matched = (dmin < g2) & vis
            bo = _unique_labels(j, matched, dmin)
            m = bo >= 0
            if m.sum() < 4:
                break
            pose = _pose_of_labels(target, bearings, bo)
            if pose is None:
                break
            R, t = pose
        m = bo >= 0
        if m.sum() < 3:
            continue
        fits = False
        for _drop in range(2):
            Xc = P @ R.T + t
            if np.any(Xc[m, 2] <= 0):
                break
            proj = Xc[:, :2] / Xc[:, 2:3]
            e2 = ((proj[m] - xy_all[bo[m]]) ** 2).sum(-1)
            if not np.any(e2 > g2):
                fits = True
                break
            # a label the refined pose cannot place (a glint a hypothesis took for a hidden emitter): drop
            # the worst one and refine again, while 4 remain
            if m.sum() <= cfg.min_inliers:
                break
            bo = bo.copy()
            bo[np.flatnonzero(m)[int(np.argmax(e2))]] = -1
            m = bo >= 0
            pose = _pose_of_labels(target, bearings, bo)
            if pose is None:
                break
            R, t = pose
        if not fits:
            continue
        vis = expected_visible(target, R, t, None, frame_index, -cfg.cone_margin_deg)
        out.append(dict(blob_of=bo, R=R, t=t, inliers=int(m.sum()), missing=int((vis & ~m).sum()),
                        rms=float(np.sqrt(e2.mean()))))
    return out


def _search_stage(target, camera, P, xy_all, bearings, comp, m, skip_below, gate, frame_index, cfg):
    N = P.shape[0]
    perms = _perms(m)
    if skip_below >= 3:  # only triples that use at least one blob new in this stage
        perms = perms[perms.max(axis=1) >= skip_below]
    Rs, ts, trip_b, trip_e = [], [], [], []
    for a, b, idx, Rcb, tbc in _oriented_triples(target):
        # code compatibility of (blob triple, target triple): (T, G)
        ok = comp[perms[:, 0]][:, idx[:, 0]] & comp[perms[:, 1]][:, idx[:, 1]] & comp[perms[:, 2]][:, idx[:, 2]]
        rows = np.flatnonzero(ok.any(axis=1))
        if rows.size == 0:
            continue
        Rc, tc, _ = _p3p(bearings[perms[rows]], a, b)  # (T,4,3,3), (T,4,3)
        good = np.isfinite(tc[..., 2]) & (tc[..., 2] > 0)  # (T,4)
        # body pose per (T, 4, G): R = Rc @ Rcb_g ; t = tc - R @ t_bc_g
        sel = good[:, :, None] & ok[rows][:, None, :]
        if not sel.any():
            continue
        qi, si, gi = np.nonzero(sel)
        Rh = Rc[qi, si] @ Rcb[gi]
        th = tc[qi, si] - np.einsum("hij,hj->hi", Rh, tbc[gi])
        Rs.append(Rh), ts.append(th)
        trip_b.append(perms[rows[qi]]), trip_e.append(idx[gi])
    if not Rs:
        return None
    Rh = np.concatenate(Rs)
    th = np.concatenate(ts)
    H = len(Rh)
    # every emitter under every hypothesis: one matrix product, (H, 3, N)
    Xc = (Rh.reshape(H * 3, 3) @ P.T).reshape(H, 3, N)
    Xc += th[:, :, None]
    front = Xc[:, 2] > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / Xc[:, 2]
        px = np.where(front, Xc[:, 0] * iz, 1e6)
        py = np.where(front, Xc[:, 1] * iz, 1e6)
    # nearest compatible blob of every emitter under every hypothesis: one pass per blob over (H, N)
    # arrays (a reduction over a short last axis costs far more than these few whole-array operations)
    j = np.zeros((H, N), dtype=int)
    dmin = np.full((H, N), np.inf)
    compT = comp.T  # (N, nb)
    every = bool(compT.all())
    d2 = np.empty((H, N))
    tmp = np.empty((H, N))
    better = np.empty((H, N), bool)
    for bi in range(len(xy_all)):
        np.subtract(px, xy_all[bi, 0], out=d2)
        d2 *= d2
        np.subtract(py, xy_all[bi, 1], out=tmp)
        tmp *= tmp
        d2 += tmp
        if not every:
            d2[:, ~compT[:, bi]] = np.inf
        np.less(d2, dmin, out=better)
        j[better] = bi
        np.minimum(dmin, d2, out=dmin)
    vis, vis_narrow = expected_visible(target, Rh, th, None, frame_index, cfg.cone_margin_deg,
                                       also_margin_deg=-cfg.cone_margin_deg)
    # an emitter the hypothesis says is hidden (cone, body) cannot explain a blob
    matched = (dmin < gate * gate) & vis
    vis = vis & vis_narrow
    tag = np.where(matched, j, -1 - np.arange(N)[None, :])
    srt = np.sort(tag, axis=1)
    dup = ((srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] >= 0)).sum(axis=1)
    inl = matched.sum(axis=1) - dup
    missing = (vis & ~matched).sum(axis=1)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.where(matched, dmin, 0).sum(axis=1) / np.maximum(matched.sum(axis=1), 1))
    # lexicographic key: inliers, then fewer missing, then lower rms
    key = inl * 1e6 - missing * 1e3 - np.minimum(rms / gate, 0.999) * 1e2
    # the best few distinct labellings go on to refinement (more, lazily, if none of them survives)
    order = np.argsort(-key)
    seen: set = set()
    pos = [0]

    def take(n):
        out = []
        while pos[0] < min(len(order), 400) and len(out) < n:
            q = order[pos[0]]
            pos[0] += 1
            if inl[q] < cfg.min_inliers - 1:
                pos[0] = len(order)
                break
            bo = _unique_labels(j[q], matched[q], dmin[q])
            tb = tuple(bo)
            if tb in seen:
                continue
            seen.add(tb)
            out.append(dict(key=float(key[q]), blob_of=bo, R=Rh[q], t=th[q], inliers=int(inl[q]),
                            missing=int(missing[q]), rms=float(rms[q])))
        return out

    cands = take(cfg.refine_top)
    return dict(cands=cands, hypotheses=H, more=lambda: take(3 * cfg.refine_top))


def _unique_labels(j, matched, dmin) -> np.ndarray:
    """Emitter -> blob with each blob kept by its closest emitter only."""
    N = len(j)
    blob_of = np.full(N, -1)
    for e in np.argsort(np.where(matched, dmin, np.inf)):
        if not matched[e]:
            break
        if j[e] not in blob_of:
            blob_of[e] = j[e]
    return blob_of
