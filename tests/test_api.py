"""The public API documented in softbody_server/__init__.py works as written."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np

import softbody_server as sb


def test_the_documented_example_runs():
    doc = sb.__doc__
    code = textwrap.dedent(doc.split("::", 1)[1].split("Errors a user", 1)[0])
    code = code.replace("resolution=10", "resolution=5").replace("step(100)", "step(3)")
    env: dict = {}
    exec(compile(code, "softbody_server.__doc__", "exec"), env)
    sim = env["sim"]
    sim.step(2)
    assert np.isfinite(sim.positions).all() and sim.model.particle_count > 64
    assert env["verts"].dtype == np.float32 and env["stress"].dtype == np.float32
    assert set(env["energy"]) == {"kinetic", "spring", "gravity", "volume", "contact", "total"}
    assert len(sim.visible_faces()) == len(env["body"].mesh.faces)


def test_public_names_and_lazy_import():
    assert set(sb.__all__) <= set(dir(sb))
    for name in sb.__all__:
        assert getattr(sb, name) is not None
    out = subprocess.run(
        [sys.executable, "-c", "import sys, softbody_server; print('numba' in sys.modules)"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout.strip() == "False"
