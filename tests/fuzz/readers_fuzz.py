"""Mutation fuzzing of the file readers the tools expose to other people's files.

Shared by ``tests/test_hardening.py`` (short, fixed-seed runs in CI) and by the
long-run driver ``python3 tests/fuzz/fuzz_readers.py`` (see README.md here).

A *reader* takes a path and either returns a value or raises an error a user
can read.  The verdict on one input (:func:`run_one`):

* accepted: returned a value that passes the reader's invariants (finite,
  orthonormal rotations, positive sizes, ...);
* rejected cleanly: raised ``pipeline.errors.UserError``, or a ``ValueError`` /
  ``OSError`` subclass with a non-empty message (the CLI prints those cleanly);
* **finding**: any other exception (TypeError, OverflowError, RecursionError,
  KeyError, ...), an empty message, an accepted value that breaks an invariant,
  a RuntimeWarning (overflow / invalid value: garbage on the way), or taking
  longer than ``slow_s`` seconds (+1 s per 5 kB) on one file (a hang in the making).

Inputs come from seeds (valid files) mutated at three levels: the parsed
structure (replace / drop / duplicate nodes with nasty values), the text
(YAML syntax tokens, aliases, tags, truncation) and the raw bytes.
"""
from __future__ import annotations

import os
import random
import time
import traceback
import warnings
from dataclasses import dataclass, field

import numpy as np
import yaml

# ------------------------------------------------------------------ nasty values

NASTY_SCALARS = [
    None, True, False, 0, -1, 1, 2, 3, 7, 2**31, -2**63, 10**30, 10**400, -10**400,
    0.0, -0.0, 1e-320, 5e-324, 1e-300, 1e300, 1.7976931348623157e308, -1e308,
    float("nan"), float("inf"), float("-inf"), 0.5, 180.0, 181.0, -90.0,
    "", " ", "abc", "1", "1.5", "nan", "inf", "1e999", "0x10", "1_000", "\x00", "\u202e", "é" * 3,
    "0101", "2", "plumb_bob", "rational_polynomial", "equidistant", "fisheye", "rational", "unknown",
]


def nasty_value(rng: random.Random, depth: int = 0):
    """A random YAML-representable value, biased towards trouble."""
    r = rng.random()
    if depth > 3 or r < 0.6:
        return rng.choice(NASTY_SCALARS)
    if r < 0.75:
        return [nasty_value(rng, depth + 1) for _ in range(rng.choice([0, 1, 2, 3, 3, 4, 9]))]
    if r < 0.85:
        return [rng.uniform(-1e3, 1e3) for _ in range(rng.choice([2, 3, 4, 5, 8, 9, 12, 100]))]
    keys = ["rows", "cols", "data", "id", "position", "box", "dt", "x", 1, None]
    return {rng.choice(keys): nasty_value(rng, depth + 1) for _ in range(rng.randint(0, 4))}


def _paths(obj, prefix=()):
    """Every (path) to a node of a nested dict/list structure, the root included."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


def _get(obj, path):
    for p in path:
        obj = obj[p]
    return obj


def mutate_structure(doc, rng: random.Random):
    """Copy of ``doc`` with 1-3 structural mutations."""
    doc = yaml.safe_load(yaml.safe_dump(doc))  # deep copy through YAML
    for _ in range(rng.randint(1, 3)):
        paths = list(_paths(doc))
        path = rng.choice(paths)
        if not path:
            if rng.random() < 0.1:
                doc = nasty_value(rng)
            continue
        parent, key = _get(doc, path[:-1]), path[-1]
        op = rng.random()
        if op < 0.55:
            parent[key] = nasty_value(rng)
        elif op < 0.7:
            del parent[key]
        elif op < 0.8 and isinstance(parent, list):
            parent.insert(key, parent[key])  # duplicate (ids repeat, lists grow)
        elif op < 0.9:
            val = parent[key]
            if isinstance(val, list) and val:
                del val[rng.randrange(len(val))]
            elif isinstance(val, (int, float)) and not isinstance(val, bool):
                try:
                    parent[key] = val * rng.choice([-1, 0, 1e-300, 1e300, 2, 0.5])
                except OverflowError:
                    parent[key] = float("inf")
        elif isinstance(parent, dict):
            parent[rng.choice(["junk", "emitters", "name", "body", "camera_matrix", 42])] = nasty_value(rng)
    return doc


YAML_TOKENS = ["&a ", "*a", "*b", "!!python/object:os.system ", "!!binary ", "!!opencv-matrix ", "!foo ",
               "!!set ", "!!omap ", "? ", ": ", "- ", "{", "}", "[", "]", ",", "\t", "\n", "  ", "#", "'", '"',
               "%YAML:1.0\n", "%TAG ! tag:x:\n", "---\n", "...\n", "|\n", ">\n", "\x00", "\r", "\ufeff",
               "1e400", ".nan", ".inf", "-.inf", "0x1F", "0o17", "1:2:3", "~", "<<: *a\n", "\\u"]


def mutate_text(text: str, rng: random.Random) -> str:
    for _ in range(rng.randint(1, 4)):
        n = len(text)
        pos = rng.randint(0, n)
        op = rng.random()
        if op < 0.35:
            text = text[:pos] + rng.choice(YAML_TOKENS) + text[pos:]
        elif op < 0.55 and n:
            end = min(n, pos + rng.randint(1, 20))
            text = text[:pos] + text[end:]
        elif op < 0.7 and n:
            text = text[:pos]  # truncation
        elif op < 0.85 and n:
            a = rng.randrange(n)
            b = min(n, a + rng.randint(1, 40))
            text = text[:pos] + text[a:b] + text[pos:]  # splice a copy
        else:
            text = text[:pos] + chr(rng.choice([rng.randint(0, 127), rng.randint(128, 0x10FFFF)])) + text[pos:]
    return text


def mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        op = rng.random()
        if op < 0.4 and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op < 0.6 and b:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif op < 0.75:
            i = rng.randint(0, len(b))
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op < 0.9 and b:
            del b[rng.randrange(len(b)):][: rng.randint(1, 16)]
        elif b:
            del b[rng.randint(0, len(b)):]  # truncation
    return bytes(b)


# ------------------------------------------------------------------ alias bombs and deep nesting

def alias_bomb(key_path: str, levels: int = 9, width: int = 9) -> str:
    """YAML whose value at ``key_path`` (e.g. ``camera_matrix``) expands to width**levels scalars."""
    lines = [f"l0: &l0 [{', '.join(['1'] * width)}]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]")
    lines.append(f"{key_path}: *l{levels - 1}")
    return "\n".join(lines) + "\n"


def deep_nesting(depth: int = 3000, open_="[", close="]") -> str:
    return open_ * depth + close * depth + "\n"


# ------------------------------------------------------------------ readers and their invariants

def _rot_ok(R, tol=1e-6) -> bool:
    R = np.asarray(R, dtype=float)
    if R.size == 0:
        return True
    R = R.reshape(-1, 3, 3)
    if not np.all(np.isfinite(R)):
        return False
    err = np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max()
    return err < tol and np.all(np.linalg.det(R) > 0)


def check_target(t) -> str | None:
    P = t.positions
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3 or not np.all(np.isfinite(P)):
        return "positions not a finite (N>=3, 3) array"
    if len(set(t.ids)) != len(t.ids):
        return "duplicate ids accepted"
    for tr in t.triples:
        if not (np.isfinite(tr.a) and np.isfinite(tr.b) and tr.a > 0 and tr.b > 0):
            return "triple with bad legs"
        if not _rot_ok(tr.R_body_canon, 1e-9) or not np.all(np.isfinite(tr.t_body_canon)):
            return "triple with a non-orthonormal / non-finite canonical frame"
        # the canonical points must map onto the emitters (up to the right-angle tolerance)
        Pc = np.array([[0, 0, 0], [tr.a, 0, 0], [tr.a, tr.b, 0]], dtype=float)
        Pb = Pc @ tr.R_body_canon.T + tr.t_body_canon
        scale = max(1.0, float(np.abs(P[list(tr.indices)]).max()))
        if np.abs(Pb - P[list(tr.indices)]).max() > 1e-2 * max(tr.a, tr.b) + 1e-9 * scale:
            return "triple frame does not map onto its emitters"
    for e in t.emitters:
        if e.normal is not None and (not np.all(np.isfinite(e.normal)) or abs(np.linalg.norm(e.normal) - 1) > 1e-9):
            return "non-unit normal accepted"
        if e.half_angle_deg is not None and not (0 < e.half_angle_deg <= 180):
            return "half angle out of range accepted"
    if t.box is not None and (not np.all(np.isfinite(t.box)) or np.any(t.box < 0)):
        return "bad box accepted"
    return None


def check_camera(c) -> str | None:
    from pipeline.camera import MODELS

    if c.K.shape != (3, 3) or not np.all(np.isfinite(c.K)) or c.fx <= 0 or c.fy <= 0:
        return "bad camera matrix accepted"
    if c.model not in MODELS or c.dist.shape != (MODELS[c.model],) or not np.all(np.isfinite(c.dist)):
        return "bad distortion accepted"
    if not (isinstance(c.width, int) and isinstance(c.height, int) and c.width > 0 and c.height > 0):
        return "bad image size accepted"
    return None


def check_tum(res) -> str | None:
    ts, R, t = res
    n = len(ts)
    if ts.shape != (n,) or R.shape != (n, 3, 3) or t.shape != (n, 3):
        return "inconsistent shapes"
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(t))):
        return "non-finite values accepted"
    if not _rot_ok(R, 1e-9):
        return "rotation not orthonormal"
    return None


def _readers():
    from pipeline.camera import load_camera
    from pipeline.target import load_target
    from pipeline.tum import read_tum

    return {
        "target": (load_target, check_target),
        "camera": (load_camera, check_camera),
        "tum": (read_tum, check_tum),
    }


READERS: dict = {}


def reader(name):
    if not READERS:
        READERS.update(_readers())
    return READERS[name]


#: readers with their own seeds / generator / hostile inputs: name -> (seeds(), gen(rng, seeds), special())
CUSTOM: dict = {}


def register_reader(name, fn, check, seeds=None, gen=None, special=None):
    """Hook for readers that land later (board specs, image decoding)."""
    if not READERS:
        READERS.update(_readers())
    READERS[name] = (fn, check)
    if seeds is not None:
        CUSTOM[name] = (seeds, gen, special)


# ------------------------------------------------------------------ seeds

def seed_inputs(name: str) -> list[bytes]:
    """Valid files for reader ``name`` (bytes), the starting points of mutation."""
    import tempfile

    out: list[bytes] = []
    if name in CUSTOM:
        return list(CUSTOM[name][0]())
    if name == "target":
        from pipeline.target import PRESETS

        for p in PRESETS.values():
            out.append(yaml.safe_dump(p().to_dict(), sort_keys=False).encode())
        out.append(b"name: tri\nemitters:\n  - {id: a, position: [0, 0, 0]}\n  - {id: b, position: [0.1, 0, 0]}\n"
                   b"  - {id: c, position: [0.1, 0.2, 0], normal: [0, 0, 1], half_angle_deg: 80,"
                   b" colour: [1, 0, 0], blink: '1101'}\nbody: {box: [0.1, 0.2, 0.0]}\n")
    elif name == "camera":
        from pipeline.camera import PRESETS, preset_camera

        with tempfile.TemporaryDirectory() as d:
            for p in PRESETS:
                c = preset_camera(p)
                c.save(os.path.join(d, "c.yaml"))
                with open(os.path.join(d, "c.yaml"), "rb") as fh:
                    out.append(fh.read())
                out.append(yaml.safe_dump(c.to_ros_dict(), sort_keys=False).encode())
        out.append(b"camera_matrix: [[500, 0, 320], [0, 500, 240], [0, 0, 1]]\n"
                   b"distortion_coefficients: [0.1, -0.05, 0, 0, 0.01, 0.002, 0.001, 0.0005]\n"
                   b"image_width: 640\nimage_height: 480\n")
        out.append(b"camera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n"
                   b"distortion_model: equidistant\ndistortion_coefficients: {rows: 1, cols: 4, data: [0.1, 0.01, 0, 0]}\n"
                   b"image_width: 640\nimage_height: 480\n")
    elif name == "tum":
        from pipeline.tum import format_tum_line, matrix_from_quat

        rng = np.random.default_rng(1)
        lines = ["# timestamp tx ty tz qx qy qz qw"]
        for i in range(6):
            q = rng.normal(size=4)
            lines.append(format_tum_line(0.1 * i, matrix_from_quat(q), rng.normal(size=3)))
        out.append(("\n".join(lines) + "\n").encode())
        out.append(b"1.0,0,0,1,0,0,0,1\r\n2.0,0,0,1,0,0,0.7071,0.7071\r\n")
    else:
        raise KeyError(name)
    return out


# ------------------------------------------------------------------ one input, and a run

@dataclass
class Verdict:
    status: str  # "accepted", "rejected", "finding"
    detail: str = ""
    seconds: float = 0.0


def run_one(name: str, data: bytes, workdir: str, slow_s: float = 20.0) -> Verdict:
    fn, check = reader(name)
    path = os.path.join(workdir, f"input_{name}")
    with open(path, "wb") as fh:
        fh.write(data)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = fn(path)
            status, detail = "accepted", ""
            bad = check(res)
            if bad:
                status, detail = "finding", f"accepted but {bad}"
        except Exception as exc:  # noqa: BLE001 - classifying is the point
            from pipeline.errors import UserError

            msg = str(exc)
            if isinstance(exc, (UserError, ValueError, OSError)) and msg.strip():
                status, detail = "rejected", f"{type(exc).__name__}: {msg[:200]}"
            else:
                status = "finding"
                detail = f"{type(exc).__name__}: {msg[:300]}\n" + "".join(traceback.format_exc(limit=-4))
    dt = time.perf_counter() - t0
    runtime = [w for w in caught if issubclass(w.category, RuntimeWarning)]
    if runtime and status != "finding":
        status, detail = "finding", f"RuntimeWarning: {runtime[0].message} ({runtime[0].filename}:{runtime[0].lineno})"
    # a hang detector, not a speed test: generous, and PyYAML (pure Python) may take ~1 s per 20 kB
    if dt > slow_s + len(data) / 5_000 and status != "finding":
        status, detail = "finding", f"took {dt:.1f} s on a {len(data)}-byte input"
    return Verdict(status, detail, dt)


def generate(name: str, rng: random.Random, seeds: list[bytes]) -> bytes:
    """One fuzz input for reader ``name``."""
    if name in CUSTOM:
        return CUSTOM[name][1](rng, seeds)
    base = rng.choice(seeds)
    r = rng.random()
    if name in ("target", "camera") and r < 0.45:
        try:
            doc = yaml.safe_load(base.decode("utf-8").replace("!!opencv-matrix", "").replace("%YAML 1.2\n---\n", ""))
        except yaml.YAMLError:
            doc = None
        if doc is not None:
            text = yaml.safe_dump(mutate_structure(doc, rng), sort_keys=False)
            if rng.random() < 0.3:
                text = mutate_text(text, rng)
            return text.encode("utf-8", "surrogatepass")
    if name == "tum" and r < 0.45:
        toks = ["nan", "inf", "-inf", "1e400", "-0", "1_0", "0x10", "", "1e-400", "1e200", "5e-324", "١", ",", "#",
                "0 0 0 0", "\u00a0", "+1", "1.", ".5", "1e", "--1", "True"]
        lines = base.decode().splitlines()
        i = rng.randrange(len(lines))
        parts = lines[i].split()
        for _ in range(rng.randint(1, 3)):
            if parts and rng.random() < 0.7:
                parts[rng.randrange(len(parts))] = rng.choice(toks)
            else:
                parts.insert(rng.randint(0, len(parts)), rng.choice(toks))
        lines[i] = " ".join(parts)
        return ("\n".join(lines) + rng.choice(["\n", "", "\r\n"])).encode("utf-8", "surrogatepass")
    if r < 0.8:
        return mutate_text(base.decode("utf-8"), rng).encode("utf-8", "surrogatepass")
    if r < 0.97:
        return mutate_bytes(base, rng)
    return bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))


@dataclass
class Stats:
    tried: int = 0
    accepted: int = 0
    rejected: int = 0
    findings: list = field(default_factory=list)  # (bytes, Verdict)

    def line(self, name: str) -> str:
        return (f"{name}: inputs tried {self.tried}, accepted {self.accepted}, rejected cleanly {self.rejected}, "
                f"unexpected (findings) {len(self.findings)}")


def fuzz(name: str, iterations: int, seed: int, workdir: str, extra_inputs=(), progress=None) -> Stats:
    rng = random.Random(seed)
    seeds = seed_inputs(name)
    st = Stats()
    inputs = list(extra_inputs)
    for n in range(iterations + len(inputs)):
        data = inputs[n] if n < len(inputs) else generate(name, rng, seeds)
        v = run_one(name, data, workdir)
        st.tried += 1
        if v.status == "accepted":
            st.accepted += 1
        elif v.status == "rejected":
            st.rejected += 1
        else:
            st.findings.append((data, v))
        if progress is not None:
            progress(1)
    return st


def special_inputs(name: str) -> list[bytes]:
    """Hand-made hostile inputs that random mutation would rarely reach."""
    if name in CUSTOM:
        return list(CUSTOM[name][2]()) if CUSTOM[name][2] else []
    key = {"target": "emitters", "camera": "camera_matrix", "tum": "x"}.get(name, "x")
    out = [deep_nesting().encode(), deep_nesting(3000, "{a: ", "}").encode(), alias_bomb(key).encode(),
           b"", b"\xff\xfe\x00\x00", b"\x89PNG\r\n\x1a\n" + bytes(32)]
    if name == "target":
        out.append(("emitters:\n" + "".join(f"  - {{id: e{i}, position: [{i % 7}, {i % 5}, {i % 3}]}}\n"
                                            for i in range(1000))).encode())
        out.append(alias_bomb("p").encode().replace(b"p: *l8", b"emitters: [{position: *l8}, {position: [0,0,0]}]"))
        valid = b"emitters: [{id: a, position: [0,0,0]}, {id: b, position: [1,0,0]}, {id: c, position: [1,1,0]}]\n"
        out.append(alias_bomb("name").encode() + valid)
        out.append(alias_bomb("x").encode() + valid.replace(b"id: a,", b"id: *l8,"))
        out.append(alias_bomb("x").encode() + valid.replace(b"id: c,", b"id: c, blink: *l8,"))
    if name == "camera":
        out.append(b"%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix {rows: 1e400, cols: 3, dt: d, data: [1]}\n")
        out.append(b"camera_matrix: [1,0,0,0,1,0,0,0,1]\nimage_width: " + b"9" * 5000 + b"\nimage_height: 1\n")
    if name == "tum":
        out.append(b"0 0 0 0 1e200 1e200 1e200 1e200\n")
        out.append(b"0 " * 200_000 + b"\n")
        out.append(b"\xef\xbb\xbf0 0 0 0 0 0 0 1\n")
    return out
