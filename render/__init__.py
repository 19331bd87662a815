"""Synthetic images of emitter-lit cubesats with exact ground truth.

Importing the package selects headless OpenGL before anything imports
PyOpenGL: ``PYOPENGL_PLATFORM=egl`` unless the user set it (see
:mod:`render.gl`, which falls back to OSMesa when EGL cannot start).
"""
import os as _os
import sys as _sys

if not _os.environ.get("PYOPENGL_PLATFORM") and "OpenGL" not in _sys.modules:
    _os.environ["PYOPENGL_PLATFORM"] = "egl"
    _os.environ["ORTHOPOSE_PLATFORM_DEFAULTED"] = "egl"  # lets render.gl tell our default from the user's
