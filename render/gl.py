"""Headless OpenGL for pyrender: platform selection and compatibility shims.

Call :func:`import_pyrender` (never ``import pyrender`` directly) from the
render package.  It

* picks the OpenGL platform *before* PyOpenGL is imported: the user's
  ``PYOPENGL_PLATFORM`` if set; otherwise EGL when ``libEGL`` can open a
  display (Mesa's llvmpipe software rasteriser on a machine without a GPU),
  else OSMesa when ``libOSMesa`` is installed; otherwise it raises a
  :class:`~pipeline.errors.UserError` saying what to install;
* adds the ``np.infty`` alias that pyrender 0.1.45 still uses (removed in
  NumPy 2.0) -- a runtime shim, pyrender itself is not modified.

PyOpenGL: pyrender 0.1.45 pins ``PyOpenGL==3.1.0``.  Its EGL platform works
with 3.1.0 and Mesa's libglvnd ``libEGL.so.1`` (checked here, and by
``tests/test_render_gl.py``), so no newer PyOpenGL is required; OSMesa with
3.1.0 needs ``libOSMesa`` and may need PyOpenGL >= 3.1.5 (which pip only
installs against pyrender's pin with ``--no-deps``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

import numpy as np

from pipeline.errors import UserError

INSTALL_HINT = (
    "install Mesa's EGL (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri libegl-mesa0) "
    "or OSMesa (apt-get install libosmesa6, then pip install 'PyOpenGL>=3.1.5' --no-deps), "
    "or set PYOPENGL_PLATFORM to a platform that works here (egl, osmesa, or unset with a display)"
)

_chosen: str | None = None
_pyrender = None
#: set once this process has made an OpenGL context (a forked child must not inherit one)
context_created = False


def add_numpy_aliases() -> None:
    """NumPy 2 removed ``np.infty``; pyrender 0.1.45 still uses it (Mesh.bounds)."""
    if not hasattr(np, "infty"):
        np.infty = np.inf  # type: ignore[attr-defined]


def _egl_works() -> bool:
    """Can libEGL open and initialise the default display?  Pure ctypes, PyOpenGL untouched."""
    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
    except OSError:
        return False
    try:
        vp, ui = ctypes.c_void_p, ctypes.c_uint
        egl.eglGetProcAddress.restype = vp
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        egl.eglInitialize.restype = ui
        egl.eglInitialize.argtypes = [vp, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int)]
        egl.eglTerminate.argtypes = [vp]
        major, minor = ctypes.c_int(), ctypes.c_int()
        # the way pyrender opens it: the first EGL device (Mesa lists its software device too)
        q_addr = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
        g_addr = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
        if q_addr and g_addr:
            query = ctypes.CFUNCTYPE(ui, ctypes.c_int, ctypes.POINTER(vp), ctypes.POINTER(ctypes.c_int))(q_addr)
            get = ctypes.CFUNCTYPE(vp, ui, vp, ctypes.POINTER(ctypes.c_int))(g_addr)
            n = ctypes.c_int()
            devs = (vp * 8)()
            if query(8, devs, ctypes.byref(n)) and n.value >= 1:
                dpy = get(0x313F, devs[0], None)  # EGL_PLATFORM_DEVICE_EXT
                if dpy and egl.eglInitialize(dpy, ctypes.byref(major), ctypes.byref(minor)):
                    egl.eglTerminate(dpy)
                    return True
            return False
        egl.eglGetDisplay.restype = vp
        egl.eglGetDisplay.argtypes = [vp]
        dpy = egl.eglGetDisplay(None)
        ok = bool(dpy) and bool(egl.eglInitialize(dpy, ctypes.byref(major), ctypes.byref(minor)))
        if ok:
            egl.eglTerminate(dpy)
        return ok
    except AttributeError:
        return False


def _osmesa_present() -> bool:
    return ctypes.util.find_library("OSMesa") is not None


def select_platform() -> str:
    """Set ``PYOPENGL_PLATFORM`` (unless the user did) and return it."""
    global _chosen
    if _chosen is not None:
        return _chosen
    user = os.environ.get("PYOPENGL_PLATFORM")
    if user and os.environ.get("ORTHOPOSE_PLATFORM_DEFAULTED") == user and "OpenGL" not in sys.modules:
        user = None  # our own default from render/__init__.py: probe it below
    if user:
        _chosen = user
        return user
    if "OpenGL" in sys.modules:
        # PyOpenGL already imported by someone else: its platform is fixed, go with it
        import OpenGL.platform  # noqa: F401

        _chosen = type(OpenGL.platform.PLATFORM).__name__.replace("Platform", "").lower() or "unknown"
        return _chosen
    if _egl_works():
        _chosen = "egl"
    elif _osmesa_present():
        _chosen = "osmesa"
    else:
        raise UserError(f"no usable headless OpenGL: neither EGL nor OSMesa could be initialised; {INSTALL_HINT}")
    os.environ["PYOPENGL_PLATFORM"] = _chosen
    return _chosen


def import_pyrender():
    """pyrender, imported with the platform selected and the NumPy shim in place."""
    global _pyrender
    if _pyrender is not None:
        return _pyrender
    platform = select_platform()
    add_numpy_aliases()
    try:
        import pyrender
    except Exception as exc:  # ImportError, OpenGL errors raised at import time
        raise UserError(f"cannot import pyrender with PYOPENGL_PLATFORM={platform} ({exc}); {INSTALL_HINT}") from None
    _pyrender = pyrender
    return pyrender


def offscreen_renderer(width: int, height: int):
    """A ``pyrender.OffscreenRenderer``, or a UserError naming what to install."""
    global context_created
    pyrender = import_pyrender()
    try:
        r = pyrender.OffscreenRenderer(int(width), int(height))
        context_created = True
        return r
    except Exception as exc:
        raise UserError(
            f"cannot create an offscreen OpenGL context (PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')}): "
            f"{type(exc).__name__}: {str(exc)[:200]}; {INSTALL_HINT}") from None


def versions() -> dict:
    out = {"pyopengl_platform": os.environ.get("PYOPENGL_PLATFORM")}
    for mod in ("numpy", "cv2", "pyrender", "trimesh", "OpenGL"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:
            out[mod] = None
    return out
