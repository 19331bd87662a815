"""Hardening (issue #6): bad input never crashes, hangs or corrupts anything.

* Python readers (target YAML, camera YAML in OpenCV and ROS form, TUM files,
  and later board specs / image frames): hypothesis ``@given`` over raw bytes
  and structurally wrong YAML, a fixed-seed mutation fuzzer, the checked-in
  corpus of inputs that once broke something (tests/corpus/<reader>/), and
  one regression test per fix.  Anything but ``UserError`` or a
  ``ValueError``/``OSError`` with a message is a finding (tests/fuzz/readers_fuzz.py).
* C core: built with AddressSanitizer + UndefinedBehaviorSanitizer (gcc),
  running the core's known-answer driver and a deterministic random/mutation
  fuzzer for a fixed number of inputs; the libFuzzer build is smoked when clang
  is there (see tests/fuzz/README.md for the long runs).

The long runs (>= 1e7 C inputs, tens of thousands per reader) are documented in
tests/fuzz/README.md; CI runs the short smokes here.
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "fuzz"))

import readers_fuzz as rf  # noqa: E402

from pipeline.camera import load_camera  # noqa: E402
from pipeline.errors import UserError  # noqa: E402
from pipeline.target import load_target  # noqa: E402
from pipeline.tum import matrix_from_quat, read_tum  # noqa: E402

CORPUS = os.path.join(HERE, "corpus")
BASE_READERS = ["target", "camera", "tum"]

HYP = settings(max_examples=100, deadline=None, derandomize=True, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _assert_clean(name, data, tmp_path):
    v = rf.run_one(name, data, str(tmp_path))
    assert v.status != "finding", f"{name} reader on {data[:200]!r}...: {v.detail}"
    return v


# ---------------------------------------------------------------- hypothesis over the readers

yaml_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
    | st.sampled_from(rf.NASTY_SCALARS[:40]),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8) | st.integers(), inner, max_size=4),
    max_leaves=12,
)


@pytest.mark.parametrize("name", BASE_READERS)
@HYP
@given(data=st.binary(max_size=3000))
def test_readers_on_arbitrary_bytes(name, data, tmp_path):
    _assert_clean(name, data, tmp_path)


@pytest.mark.parametrize("name", ["target", "camera"])
@HYP
@given(data=st.data())
def test_yaml_readers_on_structurally_wrong_documents(name, data, tmp_path):
    seeds = rf.seed_inputs(name)
    base = seeds[data.draw(st.integers(0, len(seeds) - 1), label="seed")]
    doc = yaml.safe_load(base.decode().replace("!!opencv-matrix", "").replace("%YAML 1.2\n---\n", ""))
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        paths = [p for p in rf._paths(doc) if p]
        path = data.draw(st.sampled_from(paths), label="path")
        parent = rf._get(doc, path[:-1])
        if data.draw(st.booleans(), label="delete"):
            del parent[path[-1]]
        else:
            parent[path[-1]] = data.draw(yaml_values, label="value")
    _assert_clean(name, yaml.safe_dump(doc).encode(), tmp_path)


@HYP
@given(lines=st.lists(st.lists(st.sampled_from(
    ["0", "1", "-1", "0.5", "nan", "inf", "-inf", "1e400", "1e200", "5e-324", "1_0", "0x1", "", "#", ",", "+1",
     "1e", "\u0661", "\u00a0", "\x00", "True"]) | st.floats().map(repr) | st.text(max_size=4), max_size=10),
    max_size=6))
def test_tum_reader_on_wrong_lines(lines, tmp_path):
    _assert_clean("tum", "\n".join(" ".join(ln) for ln in lines).encode("utf-8", "surrogatepass"), tmp_path)


# ---------------------------------------------------------------- fixed-seed mutation fuzzing + hostile inputs

@pytest.mark.parametrize("name,iterations", [("target", 300), ("camera", 300), ("tum", 1500)])
def test_mutation_fuzz_smoke(name, iterations, tmp_path):
    stats = rf.fuzz(name, iterations, seed=6, workdir=str(tmp_path), extra_inputs=rf.special_inputs(name))
    assert stats.tried == iterations + len(rf.special_inputs(name))
    assert stats.accepted > 0 and stats.rejected > 0  # the fuzzer reaches both sides
    assert not stats.findings, "\n\n".join(f"{d[:300]!r}\n{v.detail}" for d, v in stats.findings[:3])


def _corpus_files():
    out = []
    if os.path.isdir(CORPUS):
        for reader in sorted(os.listdir(CORPUS)):
            if reader == "core":  # C inputs: replayed by the sanitizer fuzz smoke below
                continue
            for f in sorted(os.listdir(os.path.join(CORPUS, reader))):
                out.append(pytest.param(reader, os.path.join(CORPUS, reader, f), id=f"{reader}/{f}"))
    return out


#: corpus inputs that still show a finding in a file this suite does not own (strict xfail: fix -> XPASS -> drop here)
KNOWN_FINDINGS: dict = {}  # corpus files of open findings (strict xfail); none open


def _load_extra_readers():
    try:
        import extra_readers  # noqa: F401  (registers board / image readers once they exist)
    except ImportError:
        pass
    rf.reader("target")


@pytest.mark.parametrize("name,path", _corpus_files())
def test_corpus_replay(name, path, tmp_path, request):
    key = f"{name}/{os.path.basename(path)}"
    if key in KNOWN_FINDINGS:
        request.applymarker(pytest.mark.xfail(strict=True, reason=KNOWN_FINDINGS[key]))
    _load_extra_readers()
    if name not in rf.READERS:
        pytest.skip(f"reader {name!r} not available yet")
    with open(path, "rb") as fh:
        _assert_clean(name, fh.read(), tmp_path)


@pytest.mark.parametrize("name,iterations", [("board", 1500), ("image", 600), ("gray", 600)])
def test_mutation_fuzz_smoke_later_readers(name, iterations, tmp_path):
    """Board specs (calib.boards.parse_board) and frame decoding (pipeline.sequence.read_image,
    calib.boards.read_gray) on truncated/corrupt PNG and TIFF files."""
    _load_extra_readers()
    if name not in rf.READERS:
        pytest.skip(f"reader {name!r} not available")
    hostile = rf.special_inputs(name)
    stats = rf.fuzz(name, iterations, seed=6, workdir=str(tmp_path), extra_inputs=hostile)
    assert stats.accepted > 0 and stats.rejected > 0
    assert not stats.findings, "\n\n".join(f"{d[:100]!r}\n{v.detail}" for d, v in stats.findings[:3])


@pytest.mark.parametrize("name", ["gray", "image"])
def test_image_readers_refuse_a_header_claiming_huge_dimensions(name, tmp_path):
    """Regression: cv2.imdecode raised cv2.error (a traceback in the CLI) on a PNG header claiming
    65535x65535 pixels; calib.boards.read_gray and pipeline.sequence.read_image now refuse the file."""
    _load_extra_readers()
    if name not in rf.READERS:
        pytest.skip(f"reader {name!r} not available")
    import extra_readers

    v = rf.run_one(name, extra_readers.hostile_pngs()[6], str(tmp_path))
    assert v.status == "rejected", v.detail


# ---------------------------------------------------------------- regression tests, one per fix

def _write(tmp_path, text, name="f.yaml"):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return str(p)


TRI = "emitters:\n  - {id: a, position: [0, 0, 0]}\n  - {id: b, position: [0.1, 0, 0]}\n  - {id: c, position: [0.1, 0.2, 0]}\n"
CAM = "camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\nimage_width: 640\nimage_height: 480\n"


@pytest.mark.parametrize("text,words", [pytest.param(*a, id=f"target-{n}") for n, a in enumerate([
    (TRI.replace("[0.1, 0, 0]", "[" + str(10**400) + ", 0, 0]"), "3 numbers"),  # was OverflowError
    (TRI.replace("[0.1, 0, 0]", "[1.0e300, 0, 0]"), "magnitude"),  # was inf legs / overflow warnings
    (TRI.replace("position: [0.1, 0.2, 0]}", "position: [0.1, 0.2, 0], half_angle_deg: " + str(10**400) + "}"),
     "half_angle_deg"),  # was OverflowError
    (TRI.replace("position: [0.1, 0.2, 0]}", "position: [0.1, 0.2, 0], normal: [0, 1.0e308, 1]}"), "magnitude"),
    (rf.deep_nesting(1500), "nested too deeply"),  # was RecursionError
    (TRI.replace("[0.1, 0, 0]", "[" + "9" * 5000 + ", 0, 0]"), "digits"),  # bare ValueError without the file name
    ("emitters:\n" + "".join(f"  - {{id: e{i}, position: [{i}, 0, {i % 2}]}}\n" for i in range(3000)), "at most 64"),
    (rf.alias_bomb("p").replace("p: *l8", "emitters: [{position: *l8}, {position: [0,0,0]}, {position: [1,0,0]}]"),
     "3 finite numbers"),  # was: np.asarray over 9**9 shared nodes (memory, minutes)
    (rf.alias_bomb("name") + TRI, "name must be a string"),  # was: str() walking 9**9 nodes
    (rf.alias_bomb("x") + TRI.replace("{id: a,", "{id: *l8,"), "id must be a string"),
])])
def test_target_reader_fixes(tmp_path, text, words):
    with pytest.raises(UserError) as exc:
        load_target(_write(tmp_path, text))
    assert words in str(exc.value) and len(str(exc.value)) < 400


def test_target_tiny_normal_is_normalised_exactly(tmp_path):
    t = load_target(_write(tmp_path, TRI.replace("[0.1, 0.2, 0]}", "[0.1, 0.2, 0], normal: [5.0e-324, 0, 0]}")))
    np.testing.assert_array_equal(t.emitters[2].normal, [1.0, 0.0, 0.0])


@pytest.mark.parametrize("text,words", [pytest.param(*a, id=f"camera-{n}") for n, a in enumerate([
    (CAM.replace("640", ".inf"), "integers"),  # was OverflowError
    (CAM.replace("640", str(10**30)), "beyond"),  # was accepted, then OverflowError in OpenCV
    (CAM.replace("[500,", "[" + str(10**400) + ","), "numbers"),  # was OverflowError
    ("camera_matrix: {rows: .inf, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\nimage_width: 1\nimage_height: 1\n",
     "integers"),  # was OverflowError
    ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix {rows: .inf, cols: 3, dt: d, data: [1,0,0,0,1,0,0,0,1]}\n",
     "opencv-matrix"),  # was OverflowError
    (rf.deep_nesting(1500, "{a: ", "}"), "nested too deeply"),  # was RecursionError
    (rf.alias_bomb("camera_matrix") + "image_width: 1\nimage_height: 1\n", "short list"),  # was a 9**9 array
    ("%YAML:1.0\n---\n" + rf.alias_bomb("x").replace("x: *l8", "camera_matrix: !!opencv-matrix {rows: 3, cols: 3, data: *l8}"),
     "opencv-matrix"),
    (CAM.replace("640", "9" * 5000), "digits"),
])])
def test_camera_reader_fixes(tmp_path, text, words):
    with pytest.raises(UserError) as exc:
        load_camera(_write(tmp_path, text))
    assert words in str(exc.value) and len(str(exc.value)) < 400


def test_camera_non_string_keys_are_not_kept_as_extras(tmp_path):
    cam = load_camera(_write(tmp_path, CAM + "1: 2\nnote: kept\n"))
    assert cam.extra == {"note": "kept"}
    cam.save(tmp_path / "out.yaml")  # would fail on an int key
    assert load_camera(str(tmp_path / "out.yaml")).extra.get("note") == "kept"


def test_tum_huge_quaternion_gives_the_same_rotation(tmp_path):
    q = np.array([0.2, -0.5, 0.3, 0.78])
    small = _write(tmp_path, "0 1 2 3 " + " ".join(repr(float(v)) for v in q) + "\n", "a.tum")
    huge = _write(tmp_path, "0 1 2 3 " + " ".join(repr(float(v) * 1e200) for v in q) + "\n", "b.tum")
    _, R1, _ = read_tum(small)
    _, R2, _ = read_tum(huge)  # the norm overflowed to inf: R was identity-like garbage
    np.testing.assert_allclose(R2, R1, atol=1e-15)
    np.testing.assert_allclose(R1[0] @ R1[0].T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(matrix_from_quat(q * 1e-200), matrix_from_quat(q), atol=1e-15)


def test_tum_byte_order_mark_is_accepted(tmp_path):
    line = "0.5 1 2 3 0 0 0.6 0.8\n"
    a = read_tum(_write(tmp_path, line, "a.tum"))
    b = read_tum(_write(tmp_path, b"\xef\xbb\xbf" + line.encode(), "b.tum"))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_tum_long_bad_line_gives_a_short_message(tmp_path):
    with pytest.raises(UserError) as exc:
        read_tum(_write(tmp_path, "x" * 1_000_000 + " 1 2 3 4 5 6 7\n", "a.tum"))
    assert len(str(exc.value)) < 300


# ---------------------------------------------------------------- C core under AddressSanitizer + UBSan

import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402

ROOT = os.path.dirname(HERE)
CORE = os.path.join(ROOT, "pipeline", "core")
FUZZ = os.path.join(HERE, "fuzz")
CORE_SOURCES = [os.path.join(CORE, f) for f in ("p3p.c", "olae.c", "pose.c")]
SAN_FLAGS = ["-std=c99", "-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined,float-cast-overflow",
             "-fno-sanitize-recover=all", "-Wall", "-Wextra"]
SAN_ENV = {**os.environ, "ASAN_OPTIONS": "abort_on_error=1:detect_leaks=1",
           "UBSAN_OPTIONS": "abort_on_error=1:print_stacktrace=1"}
#: generated inputs of the CI smoke (about 10-30 s under the sanitizers on 2 busy cores)
C_SMOKE_INPUTS = 150_000
C_SMOKE_SEED = 6
SANITIZER_MARKS = ("AddressSanitizer", "runtime error:", "LeakSanitizer", "UndefinedBehaviorSanitizer")


def _cc():
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc") or shutil.which("clang")


@pytest.fixture(scope="module")
def san_build(tmp_path_factory):
    """The sanitizer builds of the known-answer driver and the fuzzer (skip when no compiler/runtime)."""
    cc = _cc()
    if not cc or not all(os.path.exists(s) for s in CORE_SOURCES):
        pytest.skip("no C compiler, or the C core is not there")
    out = tmp_path_factory.mktemp("san")
    probe = out / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    r = subprocess.run([cc, *SAN_FLAGS, "-o", str(out / "probe"), str(probe)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"{cc} cannot build with -fsanitize=address,undefined here: {r.stderr[:200]}")
    exes = {}
    for name, srcs in {"core_known": ["core_known.c", "core_fuzz.c"], "core_fuzz": ["core_fuzz.c", "core_fuzz_main.c"]}.items():
        exe = str(out / name)
        r = subprocess.run([cc, *SAN_FLAGS, "-o", exe, *[os.path.join(FUZZ, s) for s in srcs], *CORE_SOURCES, "-lm"],
                           capture_output=True, text=True)
        assert r.returncode == 0, f"sanitizer build of {name} failed:\n{r.stderr}"
        exes[name] = exe
    return exes


def _no_sanitizer_report(r):
    for mark in SANITIZER_MARKS:
        assert mark not in r.stderr, f"sanitizer report:\n{r.stderr[-4000:]}"
    assert r.returncode >= 0, f"killed by signal {-r.returncode}:\n{r.stderr[-4000:]}"


def test_core_known_answers_under_sanitizers(san_build):
    r = subprocess.run([san_build["core_known"]], capture_output=True, text=True, env=SAN_ENV, timeout=300)
    _no_sanitizer_report(r)
    assert r.returncode == 0 and "0 failed" in r.stdout, r.stdout + r.stderr


@pytest.fixture(scope="module")
def c_smoke(san_build):
    """One sanitizer fuzz run: the checked-in corpus, then C_SMOKE_INPUTS generated inputs, violations counted."""
    corpus = sorted(os.path.join(CORPUS, "core", f) for f in os.listdir(os.path.join(CORPUS, "core")))
    r = subprocess.run([san_build["core_fuzz"], "--survey", str(C_SMOKE_INPUTS), str(C_SMOKE_SEED), *corpus],
                       capture_output=True, text=True, env=SAN_ENV, timeout=900,
                       cwd=os.path.dirname(san_build["core_fuzz"]))  # a crash input lands there, not in the repo
    violations = {}
    for m in re.finditer(r"^VIOLATIONS (\d+) x (\w+): (.*?) \(first", r.stdout, re.M):
        violations[(m.group(2), m.group(3))] = int(m.group(1))
    return r, violations, len(corpus)


def test_core_fuzz_smoke_no_crash_no_sanitizer_report(c_smoke):
    r, _, ncorpus = c_smoke
    _no_sanitizer_report(r)
    assert r.returncode in (0, 1), r.stdout + r.stderr[-3000:]
    assert f"corpus files replayed {ncorpus}, inputs generated {C_SMOKE_INPUTS}" in r.stdout, r.stdout


def test_core_fuzz_smoke_olae_and_pose_invariants(c_smoke):
    """OLAE and the pose stage: orthonormal R, finite t, documented failure values, bounded counts."""
    _, violations, _ = c_smoke
    bad = {k: v for k, v in violations.items() if not k[0].startswith("op_p3p")}
    assert not bad, bad


def test_core_fuzz_smoke_p3p_invariants(c_smoke):
    """Every P3P variant: count in 0..4, each R orthonormal to 1e-9 with det +1, R and t finite.

    Regression (finding of issue #6, fixed in pipeline/core/p3p.c 6ba9601): rotations up to
    |R R^T - I| ~ 1e9 for near-collinear points, ~1e-6 for narrow-field small targets and bearings
    non-unit within the 1e-6 tolerance, an infinite t for a = 1e308 (tests/corpus/core/p3p-*.bin)."""
    _, violations, _ = c_smoke
    bad = {k: v for k, v in violations.items() if k[0].startswith("op_p3p")}
    assert not bad, bad


def _clang():
    for c in ("clang", "clang-19", "clang-16", "clang-15", "clang-14"):
        if shutil.which(c):
            return shutil.which(c)
    return None


def test_core_libfuzzer_smoke(tmp_path):
    clang = _clang()
    if not clang or not all(os.path.exists(s) for s in CORE_SOURCES):
        pytest.skip("clang (libFuzzer) not installed: the gcc fuzzer above is the CI check")
    exe = str(tmp_path / "core_libfuzzer")
    r = subprocess.run([clang, "-g", "-O1", "-fsanitize=fuzzer,address,undefined,float-cast-overflow",
                        "-fno-sanitize-recover=all", "-DOP_LIBFUZZER", "-o", exe, os.path.join(FUZZ, "core_fuzz.c"),
                        *CORE_SOURCES, "-lm"], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"clang cannot link libFuzzer here: {r.stderr[:300]}")
    work = tmp_path / "corpus"
    work.mkdir()
    r = subprocess.run([exe, "-runs=20000", "-max_len=1672", "-seed=6", str(work), os.path.join(CORPUS, "core")],
                       capture_output=True, text=True, env={**SAN_ENV, "OP_FUZZ_SURVEY": "1"}, timeout=600,
                       cwd=str(tmp_path))
    _no_sanitizer_report(r)
    assert r.returncode == 0 and "Done 20000 runs" in r.stderr, r.stderr[-3000:]


# ---------------------------------------------------------------- soak smoke: orthopose track, memory flat

def test_track_soak_smoke_memory_stays_flat(tmp_path):
    """300 frames (the shipped sample re-read in a loop) through ``orthopose track`` with VmRSS sampled:
    after warm-up the resident memory must not keep growing (generous bound; the long run is in
    tests/fuzz/README.md)."""
    sample = os.path.join(ROOT, "data", "sample")
    if not (os.path.isdir(os.path.join(sample, "frames")) and os.path.exists("/proc/self/status")):
        pytest.skip("needs data/sample and /proc")
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    import soak_track

    res = soak_track.run_soak(sample, 300, "", str(tmp_path), interval=0.2, warmup=0.2)
    assert res["returncode"] == 0, res["stderr_tail"]
    assert res["frames_processed"] == 300 and res["frames_with_pose"] > 200
    assert "growth_after_warmup_mb" in res, res
    assert res["growth_after_warmup_mb"] < 30.0, res
