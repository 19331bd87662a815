"""Readers that landed after the first three: calibration-board specs and image frames.

Importing this module registers them with :mod:`readers_fuzz` (each only if its
module is importable): ``board`` (calib.boards.parse_board on a spec string),
``image`` (pipeline.sequence.read_image, the track frame reader) and
``gray`` (calib.boards.read_gray, the calibration image reader).
"""
from __future__ import annotations

import random
import struct
import zlib

import numpy as np

import readers_fuzz as rf

# ------------------------------------------------------------------ board specs

BOARD_SEEDS = [b"chessboard:9x6:0.025", b"charuco:11x8:0.030:0.022:DICT_5X5_100", b"charuco:5x7:0.04:0.03:4X4_50",
               b"chessboard:2x2:1", b"CHARUCO:3x3:0.02:0.015:DICT_APRILTAG_36h11"]
BOARD_TOKENS = [":", "x", "X", "0", "1", "-1", "1e400", "nan", "inf", "0.0", "1e-320", "99999999999999999999",
                "DICT_", "DICT_4X4_1000", "ARUCO_ORIGINAL", "charuco", "chessboard", " ", "\t", "\x00", "\udcff",
                "٣", "1_0", "0x10", "..", ".5", "5.", "e5", "1" * 5000]


def parse_board_file(path):
    from calib.boards import parse_board

    with open(path, "rb") as fh:
        spec = fh.read().decode("utf-8", "surrogateescape")  # what argv gives for undecodable bytes
    return parse_board(spec)


def check_board(b) -> str | None:
    if not (b.cols >= 2 and b.rows >= 2 and 0 < b.square <= 1.0):
        return "board with bad size accepted"
    if b.kind == "charuco" and not (b.marker is not None and 0 < b.marker < b.square):
        return "ChArUco marker not smaller than the square accepted"
    if b.kind not in ("chessboard", "charuco"):
        return "unknown kind accepted"
    return None


def gen_board(rng: random.Random, seeds):
    s = rng.choice(seeds).decode()
    for _ in range(rng.randint(1, 3)):
        parts = s.split(":")
        op = rng.random()
        if op < 0.5 and parts:
            parts[rng.randrange(len(parts))] = rng.choice(BOARD_TOKENS) if rng.random() < 0.7 else \
                "".join(rng.choice(BOARD_TOKENS) for _ in range(rng.randint(1, 3)))
        elif op < 0.7:
            parts.insert(rng.randint(0, len(parts)), rng.choice(BOARD_TOKENS))
        elif op < 0.8 and parts:
            del parts[rng.randrange(len(parts))]
        s = ":".join(parts)
        if op >= 0.8:
            s = rf.mutate_text(s, rng)
    try:
        return s.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:  # a lone surrogate outside the escape range: write it raw
        return s.encode("utf-8", "surrogatepass")


# ------------------------------------------------------------------ images

def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def image_seeds() -> list[bytes]:
    import cv2

    rng = np.random.default_rng(6)
    out = []
    for shape, dtype in (((24, 32), np.uint8), ((24, 32), np.uint16), ((16, 20, 3), np.uint8), ((16, 20, 3), np.uint16),
                         ((8, 8, 4), np.uint8)):
        img = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype)
        for ext in (".png", ".tiff"):
            ok, buf = cv2.imencode(ext, img)
            if ok:
                out.append(buf.tobytes())
    return out


def hostile_pngs() -> list[bytes]:
    """PNG headers with valid CRCs that lie: huge sizes, bad depth/colour combinations, missing data."""
    sig = b"\x89PNG\r\n\x1a\n"
    end = _png_chunk(b"IEND", b"")
    out = []
    for w, h, depth, colour in ((20000, 20000, 8, 0), (0x7FFFFFFF, 1, 8, 0), (1, 0, 8, 0), (4, 4, 3, 2), (4, 4, 16, 3),
                                (4, 4, 8, 7), (65535, 65535, 16, 6)):
        ihdr = _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0))
        out.append(sig + ihdr + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + end)
    # decompression bomb in miniature: 4000 x 4000 zeros, a few kB on disk
    raw = zlib.compress(b"\x00" * (4001 * 4000), 9)
    out.append(sig + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 4000, 4000, 8, 0, 0, 0, 0)) + _png_chunk(b"IDAT", raw) + end)
    # a TIFF header claiming a huge strip
    out.append(b"II*\x00\x08\x00\x00\x00" + struct.pack("<H", 3) + struct.pack("<HHII", 256, 4, 1, 100000)
               + struct.pack("<HHII", 257, 4, 1, 100000) + struct.pack("<HHII", 273, 4, 1, 8) + b"\x00" * 4)
    return out


def gen_image(rng: random.Random, seeds):
    base = rng.choice(seeds)
    r = rng.random()
    if r < 0.35:  # truncation anywhere (the classic half-written frame)
        return base[: rng.randint(0, len(base))]
    if r < 0.45 and base[:8] == b"\x89PNG\r\n\x1a\n":  # truncated but with an IEND tacked on (passes a tail check)
        return base[: rng.randint(8, len(base))] + _png_chunk(b"IEND", b"")
    return rf.mutate_bytes(base, rng)


def read_image_file(path):
    from pipeline.sequence import read_image

    img, why = read_image(path)
    if img is None:
        if not (isinstance(why, str) and why):
            return ("bad", "None without a reason")
        raise ValueError(why)  # the documented clean refusal
    return img


def read_gray_file(path):
    from calib.boards import read_gray

    img = read_gray(path)
    if img is None:
        raise ValueError("cannot be read")  # documented: None
    return img


def check_image(img) -> str | None:
    if isinstance(img, tuple):
        return img[1]
    if not isinstance(img, np.ndarray) or img.size == 0 or img.ndim not in (2, 3):
        return "not a non-empty 2-D/3-D array"
    if img.ndim == 3 and img.shape[2] != 3:
        return f"{img.shape[2]} channels"
    return None


def check_gray(img) -> str | None:
    if not isinstance(img, np.ndarray) or img.ndim != 2 or img.dtype != np.uint8 or img.size == 0:
        return "not a non-empty 8-bit grey image"
    return None


def _register():
    try:
        import calib.boards  # noqa: F401
        rf.register_reader("board", parse_board_file, check_board, seeds=lambda: list(BOARD_SEEDS), gen=gen_board,
                           special=lambda: [b"", b":" * 10000, b"charuco:" + b"9" * 5000 + b"x9:0.1:0.05:DICT_4X4_50",
                                            b"chessboard:9x6:" + b"1" * 5000])
        rf.register_reader("gray", read_gray_file, check_gray, seeds=image_seeds, gen=gen_image, special=hostile_pngs)
    except ImportError:
        pass
    try:
        import pipeline.sequence  # noqa: F401
        rf.register_reader("image", read_image_file, check_image, seeds=image_seeds, gen=gen_image, special=hostile_pngs)
    except ImportError:
        pass


_register()
