"""Calibration boards: spec parsing, geometry, printed image, detection.

Board specs (``--board``):

``chessboard:COLSxROWS:SQUARE``
    COLS x ROWS *inner* corners (what ``cv2.findChessboardCorners`` calls the
    pattern size), square side SQUARE in metres.  The printed board has
    (COLS+1) x (ROWS+1) squares, the top-left one black.

``charuco:COLSxROWS:SQUARE:MARKER:DICT``
    COLS x ROWS *squares* (OpenCV's ``CharucoBoard((COLS, ROWS), ...)``), so
    (COLS-1) x (ROWS-1) inner (ChArUco) corners; SQUARE and MARKER are the
    square and marker sides in metres, DICT an OpenCV predefined dictionary
    name such as ``DICT_5X5_100``.  Boards printed with the pre-4.6 layout
    (``setLegacyPattern``) need ``legacy=True`` (``--legacy`` on the CLI).

Board frame (both kinds): origin at the top-left outer corner of the squares,
X along the columns (right in the printed image), Y along the rows (down),
Z = X x Y into the board; the board occupies [0, W] x [0, H] with a white
quiet zone of one square around it (the "paper").  Object points are the inner
corners, ``(i+1)*s, (j+1)*s`` for corner (i, j), id ``j*(COLS_inner) + i``
(the same numbering as OpenCV's ChArUco corner ids).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import UserError

SPEC_HELP = ("chessboard:COLSxROWS:SQUARE (inner corners, metres), e.g. chessboard:9x6:0.025, or "
             "charuco:COLSxROWS:SQUARE:MARKER:DICT (squares, metres), e.g. charuco:11x8:0.030:0.022:DICT_5X5_100")

# smallest number of corners a view must give to be used at all
MIN_CORNERS = 6
# ChArUco: painted-out markers are trusted (chessboard window) only where the
# white gap between corner and marker is at least this wide in the image
GAP_PX = 1.5


@dataclass
class Board:
    kind: str  # "chessboard" | "charuco"
    cols: int  # chessboard: inner corners; charuco: squares
    rows: int
    square: float  # metres
    marker: float = 0.0  # metres (charuco)
    dictionary: str = ""  # e.g. DICT_5X5_100 (charuco)
    legacy: bool = False
    spec: str = ""
    _cv_board: object = field(default=None, repr=False, compare=False)

    # ------------------------------------------------------------ geometry
    @property
    def inner_size(self) -> tuple[int, int]:
        """(columns, rows) of inner corners."""
        if self.kind == "chessboard":
            return self.cols, self.rows
        return self.cols - 1, self.rows - 1

    @property
    def squares(self) -> tuple[int, int]:
        c, r = self.inner_size
        return c + 1, r + 1

    @property
    def n_corners(self) -> int:
        c, r = self.inner_size
        return c * r

    @property
    def extent(self) -> tuple[float, float]:
        """Width and height (metres) of the squared area."""
        sc, sr = self.squares
        return sc * self.square, sr * self.square

    @property
    def margin(self) -> float:
        """White quiet zone around the squares (metres) on the printed board."""
        return self.square

    def object_points(self) -> np.ndarray:
        """All inner corners ``(n_corners, 3)`` in the board frame, in id order."""
        c, r = self.inner_size
        j, i = np.mgrid[0:r, 0:c]
        pts = np.stack([(i.ravel() + 1) * self.square, (j.ravel() + 1) * self.square,
                        np.zeros(c * r)], axis=-1)
        return pts

    def paper_corners(self) -> np.ndarray:
        W, H = self.extent
        m = self.margin
        return np.array([[-m, -m, 0], [W + m, -m, 0], [W + m, H + m, 0], [-m, H + m, 0]], float)

    def describe(self) -> str:
        c, r = self.inner_size
        if self.kind == "chessboard":
            return (f"chessboard {self.cols}x{self.rows} inner corners ({c + 1}x{r + 1} squares), "
                    f"square {self.square * 1000:g} mm")
        return (f"ChArUco {self.cols}x{self.rows} squares ({c}x{r} corners), square {self.square * 1000:g} mm, "
                f"marker {self.marker * 1000:g} mm, {self.dictionary}{' (legacy pattern)' if self.legacy else ''}")

    # ------------------------------------------------------------ OpenCV
    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard`` (ChArUco only)."""
        if self.kind != "charuco":
            raise ValueError("cv_board is for ChArUco boards")
        if self._cv_board is None:
            import cv2

            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
            b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, d)
            if self.legacy:
                b.setLegacyPattern(True)
            self._cv_board = b
        return self._cv_board

    # ------------------------------------------------------------ printed image
    def texture(self, px_per_square: int = 64):
        """The printed board as a float image in [0, 1] and its texel size.

        Returns ``(img, texel)``: texel (col, row) covers board coordinates
        ``X in [(col - m)*texel, (col - m + 1)*texel)`` (same for Y) with
        ``m = px_per_square`` texels of quiet zone, so square edges fall exactly
        on texel edges.
        """
        p = int(px_per_square)
        sc, sr = self.squares
        if self.kind == "charuco":
            raw = self.cv_board().generateImage((sc * p + 2 * p, sr * p + 2 * p), marginSize=p, borderBits=1)
            img = raw.astype(np.float32) / 255.0
        else:
            rr, cc = np.mgrid[0:(sr + 2) * p, 0:(sc + 2) * p]
            qi, qj = cc // p - 1, rr // p - 1
            inside = (qi >= 0) & (qi < sc) & (qj >= 0) & (qj < sr)
            img = np.where(inside & ((qi + qj) % 2 == 0), 0.0, 1.0).astype(np.float32)
        return img, self.square / p

    def sample(self, X: np.ndarray, Y: np.ndarray, texture=None) -> np.ndarray:
        """Reflectance of the printed board at board coordinates (metres).

        Returns values in [0, 1] on the paper and NaN off it.  The chessboard is
        evaluated analytically; ChArUco by nearest texel of ``texture`` (whose
        square edges lie on texel edges, so edges are exact).
        """
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        W, H = self.extent
        m = self.margin
        on_paper = (X >= -m) & (X < W + m) & (Y >= -m) & (Y < H + m)
        if self.kind == "chessboard":
            qi = np.floor(X / self.square)
            qj = np.floor(Y / self.square)
            sc, sr = self.squares
            inside = (qi >= 0) & (qi < sc) & (qj >= 0) & (qj < sr)
            val = np.where(inside & (np.mod(qi + qj, 2) == 0), 0.0, 1.0)
        else:
            img, texel = texture if texture is not None else self.texture()
            p = int(round(self.square / texel))
            c = np.floor(X / texel).astype(np.int64) + p
            r = np.floor(Y / texel).astype(np.int64) + p
            c = np.clip(c, 0, img.shape[1] - 1)
            r = np.clip(r, 0, img.shape[0] - 1)
            val = img[r, c].astype(np.float64)
        return np.where(on_paper, val, np.nan)


_NUM = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"


def parse_board(spec: str, legacy: bool = False) -> Board:
    """Parse a ``--board`` spec; a malformed one raises :class:`UserError` saying what is expected."""
    if not isinstance(spec, str) or not spec.strip():
        raise UserError(f"empty --board spec; expected {SPEC_HELP}")
    s = spec.strip()
    parts = s.split(":")
    kind = parts[0].lower()
    if kind not in ("chessboard", "charuco"):
        raise UserError(f"--board {spec!r}: unknown board kind {parts[0]!r}; expected {SPEC_HELP}")
    want = 3 if kind == "chessboard" else 5
    if len(parts) != want:
        raise UserError(f"--board {spec!r}: {kind} takes {want - 1} fields after the kind, got {len(parts) - 1}; "
                        f"expected {SPEC_HELP}")
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", parts[1])
    if not m:
        raise UserError(f"--board {spec!r}: size {parts[1]!r} must be COLSxROWS, e.g. 9x6")
    cols, rows = int(m.group(1)), int(m.group(2))

    def num(text, what):
        if not re.fullmatch(r"\s*" + _NUM + r"\s*", text):
            raise UserError(f"--board {spec!r}: {what} {text!r} must be a positive number in metres")
        v = float(text)
        if not (v > 0 and np.isfinite(v)):
            raise UserError(f"--board {spec!r}: {what} must be positive, got {text!r}")
        if v > 1.0:
            raise UserError(f"--board {spec!r}: {what} {v:g} m is larger than 1 m; sizes are in metres "
                            f"(25 mm is 0.025)")
        return v

    square = num(parts[2], "square size")
    if kind == "chessboard":
        if cols < 2 or rows < 2:
            raise UserError(f"--board {spec!r}: a chessboard needs at least 2x2 inner corners")
        if cols == rows:
            # square patterns are ambiguous under 90 degree rotation (corner order flips)
            pass
        if legacy:
            raise UserError("--legacy applies to ChArUco boards only")
        return Board("chessboard", cols, rows, square, spec=s)
    if cols < 2 or rows < 2 or (cols - 1) * (rows - 1) < 4:
        raise UserError(f"--board {spec!r}: a ChArUco board needs at least 3x2 squares")
    marker = num(parts[3], "marker size")
    if marker >= square:
        raise UserError(f"--board {spec!r}: the marker ({marker:g} m) must be smaller than the square ({square:g} m)")
    dname = parts[4].strip().upper()
    if not dname.startswith("DICT_"):
        dname = "DICT_" + dname
    import cv2

    if not hasattr(cv2.aruco, dname) or not re.fullmatch(r"DICT_[A-Z0-9_]+", dname):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise UserError(f"--board {spec!r}: unknown dictionary {parts[4]!r}; known: {', '.join(known)}")
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dname))
    need = (cols * rows) // 2
    have = d.bytesList.shape[0]
    if need > have:
        raise UserError(f"--board {spec!r}: the board needs {need} markers but {dname} has only {have}")
    return Board("charuco", cols, rows, square, marker, dname, bool(legacy), spec=s)


# ---------------------------------------------------------------- detection

@dataclass
class Detection:
    path: str
    ok: bool
    reason: str = ""  # why the view is not usable (empty if ok)
    image_size: tuple[int, int] | None = None  # (width, height)
    image_points: np.ndarray | None = None  # (n, 2) float64, distorted pixels
    object_points: np.ndarray | None = None  # (n, 3) float64, board frame
    ids: np.ndarray | None = None  # (n,) corner ids (row-major inner-corner index)
    window: int = 0  # median cornerSubPix half-window used (px)

    @property
    def n(self) -> int:
        return 0 if self.image_points is None else len(self.image_points)


def subpix_windows(board: Board, pts: np.ndarray, ids: np.ndarray, factor: float = 0.5,
                   lo: int = 2, hi: int = 25) -> np.ndarray:
    """Half-window for ``cornerSubPix`` (per corner; today one value a view) from the apparent square size.

    ``factor`` x the smallest distance between two grid-neighbour corners
    detected in the view, clamped to [lo, hi]: large enough to average many
    edge pixels, never reaching another corner (or, with ``factor`` from the
    marker gap, a ChArUco marker).  A fixed window that is large against small
    squares biases those views.
    """
    c, _ = board.inner_size
    pos = {int(k): n for n, k in enumerate(ids)}
    near = np.full(len(ids), np.inf)
    for k, n in pos.items():
        for nb in ((k + 1) if (k % c) != c - 1 else None, k + c):
            if nb is not None and nb in pos:
                m = pos[nb]
                dd = float(np.hypot(*(pts[m] - pts[n])))
                near[n] = min(near[n], dd)
                near[m] = min(near[m], dd)
    if not np.any(np.isfinite(near)):
        return np.full(len(ids), lo, int)
    # one window for the view, from its smallest neighbour distance: per-corner windows
    # (larger on the near side of a tilted board) measured worse on rendered views
    w = int(np.clip(np.floor(factor * np.min(near[np.isfinite(near)])), lo, hi))
    return np.full(len(ids), w, int)


def _refine(gray, pts, wins):
    import cv2

    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    out = np.empty_like(pts, dtype=np.float64)
    for w in np.unique(wins):
        sel = wins == w
        p = np.ascontiguousarray(pts[sel].reshape(-1, 1, 2), dtype=np.float32)
        p = cv2.cornerSubPix(gray, p, (int(w), int(w)), (-1, -1), crit)
        out[sel] = p.reshape(-1, 2)
    return out


def read_gray(path: str):
    """Read an image as 8-bit grey; None if it cannot be read (the tracker's reader, then grey)."""
    import cv2

    from pipeline.sequence import read_image

    img, _ = read_image(str(path))
    if img is None:
        return None
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        return None
    if img.dtype != np.uint8:
        try:
            img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        except cv2.error:
            return None
    return img


def sharpness(gray) -> float:
    """Steepest edges (99.9th percentile gradient, px^-1) over the image's contrast.

    About 0.4 for a sharp board image, 0.1 for one blurred by a 4 px Gaussian.
    """
    import cv2

    g = gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8
    lo, hi = np.percentile(g, [1, 99])
    return float(np.percentile(np.hypot(gx, gy), 99.9) / max(1.0, hi - lo))


def _blur_hint(gray) -> str:
    s = sharpness(gray)
    return f"; the image looks blurred (sharpness {s:.2f}, sharp views ~0.3-0.5)" if s < 0.2 else ""


def _refine_charuco(board: Board, gray, pts, ids, marker_corners):
    """Sub-pixel ChArUco corners with the markers painted out.

    The detected markers are filled with the paper's white (their quads grown
    by ~0.5 px for the anti-aliased rim), so the neighbourhood of a corner
    looks like a plain chessboard and the chessboard window (0.5 x square) can
    be used.  A corner with fewer than its two adjacent markers detected (an
    occluded or missed marker could sit in its window), or whose white gap
    between corner and marker is under GAP_PX (1.5 px), keeps a window inside that gap
    (0.8 x gap).
    """
    import cv2

    gap = (board.square - board.marker) / (2 * board.square)
    small = subpix_windows(board, pts, ids, factor=min(0.5, 0.8 * gap))
    big = subpix_windows(board, pts, ids, factor=0.5)
    quads = [np.asarray(q, np.float64).reshape(4, 2) for q in (marker_corners or [])]
    g2 = gray.copy()
    centres = np.array([q.mean(axis=0) for q in quads]) if quads else np.zeros((0, 2))
    for q, c in zip(quads, centres):
        side = max(1.0, float(np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1))))
        grown = c + (q - c) * (1.0 + 1.0 / side)
        x0, y0 = np.floor(grown.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(grown.max(axis=0)).astype(int) + 3
        patch = gray[max(0, y0):max(0, y1), max(0, x0):max(0, x1)]
        if patch.size == 0:
            continue
        lo_, hi_ = np.percentile(patch, [5, 95])
        bright = patch[patch > 0.5 * (lo_ + hi_)]
        white = int(round(float(np.median(bright)))) if bright.size else int(hi_)
        cv2.fillConvexPoly(g2, np.round(grown * 16).astype(np.int32), white, cv2.LINE_AA, shift=4)
    wins = small.copy()
    if len(centres):
        d = np.linalg.norm(pts[:, None, :] - centres[None, :, :], axis=-1)
        near = 2.0 * big[:, None]  # ~ the nearest neighbour distance
        n_adj = np.sum(d < 1.3 * near, axis=1)  # adjacent marker centres are ~0.7 square away, others >= 1.6
        # painting is trusted only where the white gap is several pixels wide
        wins = np.where((n_adj >= 2) & (gap * near[:, 0] >= GAP_PX), big, small)
    return _refine(g2, pts, wins), int(np.median(wins))


def detect(board: Board, gray: np.ndarray, path: str = "", sb: bool = False) -> Detection:
    """Find the board in one grey image; a :class:`Detection` either way (reason if not usable)."""
    import cv2

    size = (int(gray.shape[1]), int(gray.shape[0]))
    if board.kind == "chessboard":
        pattern = board.inner_size
        if sb:
            found, corners = cv2.findChessboardCornersSB(
                gray, pattern, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        else:
            found, corners = cv2.findChessboardCorners(
                gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found or corners is None:
            return Detection(path, False, "board not found (a chessboard must be wholly visible)"
                             + _blur_hint(gray), size)
        pts = corners.reshape(-1, 2).astype(np.float64)
        ids = np.arange(board.n_corners)
        win = 0
        if not sb:
            wins = subpix_windows(board, pts, ids)
            pts = _refine(gray, pts, wins)
            win = int(np.median(wins))
        return Detection(path, True, "", size, pts, board.object_points()[ids], ids, win)

    cb = board.cv_board()
    cp = cv2.aruco.CharucoParameters()
    cp.tryRefineMarkers = True  # look again for markers the board layout predicts
    det = cv2.aruco.CharucoDetector(cb, cp)
    ch_corners, ch_ids, marker_corners, marker_ids = det.detectBoard(gray)
    nmark = 0 if marker_ids is None else len(marker_ids)
    if ch_ids is None or len(ch_ids) == 0:
        why = "no ChArUco markers found" if nmark == 0 else f"{nmark} markers found but no ChArUco corner"
        if nmark >= 4:
            why += ("; a board printed with the other layout? try " +
                    ("without --legacy" if board.legacy else "--legacy"))
        return Detection(path, False, f"board not found ({why})" + _blur_hint(gray), size)
    ids = ch_ids.ravel().astype(int)
    pts = ch_corners.reshape(-1, 2).astype(np.float64)
    if len(ids) < MIN_CORNERS:
        return Detection(path, False, f"only {len(ids)} ChArUco corners found (need >= {MIN_CORNERS})", size)
    if cb.checkCharucoCornersCollinear(ch_ids):
        return Detection(path, False, "ChArUco corners found are collinear", size)
    pts, win = _refine_charuco(board, gray, pts, ids, marker_corners)
    obj, img = cb.matchImagePoints(pts.reshape(-1, 1, 2).astype(np.float32), ch_ids)
    obj = board.object_points()[ids]  # same as matchImagePoints' but in float64
    if len(obj) != len(img):
        return Detection(path, False, "ChArUco corner ids did not match the board", size)
    return Detection(path, True, "", size, pts, obj, ids, win)


# ---------------------------------------------------------------- printable board

PAPERS_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0), "A2": (420.0, 594.0), "A1": (594.0, 841.0),
             "A0": (841.0, 1189.0), "LETTER": (215.9, 279.4), "LEGAL": (215.9, 355.6),
             "TABLOID": (279.4, 431.8)}


def printable_image(board: Board, dpi: float = 300.0, paper: str = "A4") -> tuple[np.ndarray, dict]:
    """The board on a page at ``dpi``, with its scale written on it.

    The square side is rounded to whole pixels (sharp edges); the text states
    the printed size that results.  Returns ``(uint8 image, info)``.
    """
    import cv2

    if not (dpi > 0 and np.isfinite(dpi)):
        raise UserError(f"--dpi must be positive, got {dpi}")
    key = paper.strip().upper()
    if key not in PAPERS_MM and not re.fullmatch(r"\d+(\.\d+)?X\d+(\.\d+)?", key):
        raise UserError(f"--paper {paper!r}: known sizes {', '.join(PAPERS_MM)} or WxH in mm (e.g. 300x400)")
    pw, ph = PAPERS_MM[key] if key in PAPERS_MM else tuple(float(v) for v in key.split("X"))
    mm2px = dpi / 25.4
    sq_px = int(round(board.square * 1000 * mm2px))
    if sq_px < 8:
        raise UserError(f"square of {board.square * 1000:g} mm is only {sq_px} px at {dpi:g} dpi; raise --dpi")
    sc, sr = board.squares
    bw, bh = sc * sq_px, sr * sq_px  # the white page around the squares is the quiet zone
    text_h = int(round(15 * mm2px))
    edge = int(round(6 * mm2px))  # printers' unprintable edge
    page_w, page_h = int(round(pw * mm2px)), int(round(ph * mm2px))
    if bw > bh and page_w < page_h:  # landscape
        page_w, page_h, pw, ph = page_h, page_w, ph, pw
    if bw + 2 * edge > page_w or bh + text_h + 2 * edge > page_h:
        need_w, need_h = (bw + 2 * edge) / mm2px, (bh + text_h + 2 * edge) / mm2px
        raise UserError(f"{board.describe()} needs {need_w:.0f} x {need_h:.0f} mm but {paper} is "
                        f"{pw:g} x {ph:g} mm; use a larger --paper or smaller squares")
    tex, _ = board.texture(sq_px)
    tex = tex[sq_px:-sq_px, sq_px:-sq_px]
    page = np.full((page_h, page_w), 255, np.uint8)
    x0 = (page_w - bw) // 2
    y0 = max(edge, (page_h - bh - text_h) // 2)
    page[y0:y0 + bh, x0:x0 + bw] = (tex * 255).round().astype(np.uint8)
    printed_mm = sq_px / mm2px
    lines = [board.describe(), f"spec: {board.spec}",
             f"square = {printed_mm:.3f} mm when printed at {dpi:g} dpi, 100 % scale (no 'fit to page'). "
             f"Check: the bar is {5 * printed_mm:.1f} mm."]
    scale = max(0.4, 3.2 * mm2px / 30.0)
    th = max(1, int(round(scale * 1.5)))
    y = y0 + bh + int(4.5 * mm2px)
    for ln in lines:
        cv2.putText(page, ln, (x0, y), cv2.FONT_HERSHEY_SIMPLEX, scale, 0, th, cv2.LINE_AA)
        y += int(round(3.6 * mm2px))
    bar_y = y + int(round(1.0 * mm2px))  # scale bar, 5 squares long, below the text
    page[bar_y:bar_y + max(2, th), x0:x0 + 5 * sq_px] = 0
    info = {"dpi": dpi, "paper": paper, "square_px": sq_px, "square_printed_mm": printed_mm,
            "square_requested_mm": board.square * 1000, "page_px": [page_w, page_h]}
    return page, info
