"""Headless OpenGL selection and the pyrender shims (NumPy 2 `np.infty`, PyOpenGL 3.1.0 + EGL)."""
import json
import os
import subprocess
import sys

PROBE = r"""
import json, os, sys
import numpy as np
had_infty = hasattr(np, "infty")
import render.gl as gl
pyrender = gl.import_pyrender()
import OpenGL, trimesh
mesh = pyrender.Mesh.from_trimesh(trimesh.creation.box(extents=(1, 2, 3)))
bounds = mesh.bounds.tolist()          # pyrender 0.1.45 computes this with np.infty
r = gl.offscreen_renderer(32, 24)
scene = pyrender.Scene(bg_color=[0, 0, 0, 0])
scene.add(mesh)
scene.add(pyrender.IntrinsicsCamera(20, 20, 16, 12), pose=np.diag([1.0, 1, 1, 1]) + np.array(
    [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 10], [0, 0, 0, 0]]))
colour, depth = r.render(scene)
r.delete()
print(json.dumps({"had_infty": had_infty, "platform": os.environ.get("PYOPENGL_PLATFORM"),
                  "numpy": np.__version__, "pyopengl": OpenGL.__version__, "bounds": bounds,
                  "covered": int((depth > 0).sum()), "depth_max": float(depth.max())}))
"""


def probe(env_extra=None, drop=("PYOPENGL_PLATFORM",)):
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=120)


def test_egl_selected_by_default_and_pyrender_renders_with_the_shims():
    r = probe()
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["platform"] == "egl"
    if int(out["numpy"].split(".")[0]) >= 2:
        assert out["had_infty"] is False  # the alias really is ours
    assert out["bounds"] == [[-0.5, -1.0, -1.5], [0.5, 1.0, 1.5]]
    assert out["covered"] > 0 and 8.4 < out["depth_max"] < 8.6  # front face of the box at z = 10 - 1.5


def test_user_platform_is_respected_and_failure_is_explained():
    r = probe({"PYOPENGL_PLATFORM": "egl"})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["platform"] == "egl"
    r = probe({"PYOPENGL_PLATFORM": "nosuchplatform"})
    assert r.returncode != 0
    assert "UserError" in r.stderr and "install" in r.stderr


def test_egl_probe_and_shim_in_process():
    import numpy as np

    import render.gl as gl

    gl.add_numpy_aliases()
    assert np.infty == np.inf
    assert gl._egl_works()  # Mesa EGL works here with pyrender's pinned PyOpenGL 3.1.0
