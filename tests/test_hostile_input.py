"""Issue 13 (items 5, 6, 8): hostile or careless scene files, CLI values and parameter values
give one line and exit 2 quickly; a failing step is reported like a watchdog event."""

from __future__ import annotations

import time

import numpy as np
import pytest

from softbody_server.cli import main
from softbody_server.physics import Simulator
from softbody_server.scene import parse_scene

BIG = "1" + "0" * 400  # an integer too large for a float

BAD_SCENES = {
    "substeps_1e9": "[simulation]\nsubsteps = 1000000000\n",
    "dt_1e-9": "[simulation]\ndt = 1e-9\n",
    "dt_1e-300": "[simulation]\ndt = 1e-300\n",
    "dt_big_int": f"[simulation]\ndt = {BIG}\n",
    "substeps_big_int": f"[simulation]\nsubsteps = {BIG}\n",
    "duration_nan": "[simulation]\nduration = nan\n",
    "duration_frames": "[simulation]\ndt = 1e-5\nduration = 3600\n",
    "stiffness_1e308": "[material]\nstiffness = 1e308\n",
    "stiffness_big_int": f"[material]\nstiffness = {BIG}\n",
    "mass_1e-300": "[material]\nparticle_mass = 1e-300\n",
    "offset_big_int": None,  # body-level, filled below
    "block_400": None,
    "block_1e6": None,
    "block_big_int": None,
    "pin_index_big_int": "[[effects.pins]]\nindices = [" + BIG + "]\n",
    "nested_100k": "a = " + "[" * 100_000 + "]" * 100_000 + "\n",
}
BODY = "[[bodies]]\nblock = [3, 3, 3]\n"
BODIES = {
    "offset_big_int": f"[[bodies]]\nblock = 3\noffset = [{BIG}, 0, 0]\n",
    "block_400": "[[bodies]]\nblock = [400, 400, 400]\n",
    "block_1e6": "[[bodies]]\nblock = [1000000, 2, 2]\n",
    "block_big_int": f"[[bodies]]\nblock = [{BIG}, 2, 2]\n",
}


@pytest.mark.parametrize("name", sorted(BAD_SCENES))
def test_bad_scene_is_one_line_and_exit_2_quickly(name, tmp_path, capsys):
    text = BODIES.get(name) or (BODY + BAD_SCENES[name])
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    t0 = time.perf_counter()
    assert main(["run", str(path), "--seconds", "0.01"]) == 2
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err.strip()
    assert err.startswith("softbody: error:") and "\n" not in err and len(err) < 300, err
    assert "Traceback" not in err
    assert elapsed < 2.0, f"{name}: {elapsed:.2f} s"


@pytest.mark.parametrize(
    "argv",
    [
        ["--seconds", "1e300"],
        ["--seconds", "nan"],
        ["--seconds", "-1"],
        ["--seconds", "inf"],
        ["--out", "{tmp}"],
        ["--out", "{tmp}/frames.txt"],
        ["--out", "{tmp}/missing/frames.npz"],
        ["--substeps", "1000000000"],
        ["--integrator", "leapfrog"],
    ],
)
def test_bad_run_options_are_one_line(argv, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    t0 = time.perf_counter()
    assert main(["run", "hanging", *argv]) == 2
    assert time.perf_counter() - t0 < 2.0
    err = capsys.readouterr().err.strip()
    assert err.startswith("softbody: error:") and "\n" not in err, err
    assert not list(tmp_path.parent.glob(f"{tmp_path.name}.npz"))  # never "<folder>.npz"


def test_out_writes_the_named_file(tmp_path):
    out = tmp_path / "frames.npz"
    assert main(["run", "hanging", "--seconds", "0.02", "--out", str(out)]) == 0
    assert out.is_file() and np.load(out)["positions"].shape[0] == 2


def test_a_failing_step_is_a_watchdog_event_not_a_silent_pause():
    """A value that breaks every step (as particle_mass = 1e-300 did before the ranges): the
    step reports the failure as an event, restores the last good state and pauses."""
    sim = Simulator(parse_scene({"bodies": [{"block": 3}], "effects": {"gravity": [0, -9.8, 0]}}))
    sim.step(2)
    good = np.array(sim.positions)
    sim.params.particle_mass = 0.0  # bypasses set_params' range on purpose
    stats = sim.step(3)
    assert sim.paused and stats.paused and stats.frames == 0
    assert len(stats.events) == 1 and sim.events == stats.events
    assert "ZeroDivisionError" in str(stats.events[0])
    assert np.array_equal(np.array(sim.positions), good)
