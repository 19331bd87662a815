"""Build of the C solver core as a CPython extension.

Metadata lives in pyproject.toml; this file only declares the extension,
because setuptools' Extension needs NumPy's include path at build time.
"""
import glob

import numpy
from setuptools import Extension, setup

# pipeline/core: the solver core; pipeline/core/thesis: the thesis's solvers as it wrote them, which
# only `orthopose bench` calls (its timing experiment repeated in C)
core_sources = sorted(glob.glob("pipeline/core/*.c")) + sorted(glob.glob("pipeline/core/thesis/*.c"))

setup(
    ext_modules=[
        Extension(
            "pipeline._core",
            sources=core_sources,
            include_dirs=["pipeline/core", "pipeline/core/thesis", numpy.get_include()],
            define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
            # -fno-math-errno: lets the lane loops (lanes.h) use vector square roots; nothing reads errno
            extra_compile_args=["-std=c99", "-O2", "-Wall", "-Wextra", "-fno-math-errno"],
        )
    ]
)
