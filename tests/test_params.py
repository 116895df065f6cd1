"""The parameter schema: one validator, ranges that refuse values every step would fail on, GUI
ranges that always contain the current value, and the live list the protocol reads."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softbody_server import params
from softbody_server.errors import UserError
from softbody_server.physics import Simulator
from softbody_server.physics.solvers import REGISTRY
from softbody_server.scene import Scene, parse_scene

BLOCK = {"bodies": [{"block": 3}]}


def block_sim() -> Simulator:
    return Simulator(parse_scene(BLOCK))


def test_integrator_names_match_the_steppers():
    assert params.INTEGRATORS == tuple(REGISTRY)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("stiffness", 1e308),
        ("stiffness", 10**400),
        ("stiffness", float("inf")),
        ("particle_mass", 1e-300),
        ("damping", -1.0),
        ("dt", 1e-9),
        ("substeps", 10**9),
        ("substeps", 2.5),
        ("neighbours", 7),
        ("neighbours", True),
        ("integrator", "leapfrog"),
        ("gravity", [0, 1]),
        ("gravity", [0, 10**400, 0]),
        ("implicit_max_iterations", 10**30),
        ("verlet_friction", 1.0),
    ],
)
def test_live_ranges_refuse_in_one_line(name, value):
    sim = block_sim()
    before = sim.params.as_dict()
    with pytest.raises(UserError) as info:
        sim.set_params(**{name: value})
    msg = str(info.value)
    assert msg.startswith(f"{name}: ") and "\n" not in msg and len(msg) < 200
    assert sim.params.as_dict() == before  # nothing applied


def test_refused_batch_applies_nothing():
    sim = block_sim()
    with pytest.raises(UserError):
        sim.set_params(stiffness=800.0, particle_mass=0.0)
    assert sim.params.stiffness == 500.0


def test_neighbours_one_message():
    messages = set()
    for call in (
        lambda: params.check_neighbours(7),
        lambda: block_sim().set_params(neighbours=7),
        lambda: parse_scene({"bodies": [{"block": 3, "neighbours": 7}]}),
    ):
        with pytest.raises(UserError) as info:
            call()
        messages.add(str(info.value).split("neighbours: ", 1)[1])
    assert messages == {"must be 6, 18 or 26 (got 7)"}


def test_every_live_parameter_round_trips_through_set_params():
    sim = block_sim()
    for name in params.LIVE:
        value = getattr(sim.params, name)
        sim.set_params(**{name: list(value) if isinstance(value, tuple) else value})
        assert getattr(sim.params, name) == value
    assert set(params.live_values(sim.params)) == set(params.LIVE)
    assert params.live_values(sim.params)["gravity"] == [0.0, 0.0, 0.0]


def test_params_defaults_are_the_scene_defaults():
    scene = Scene()
    assert params.SCHEMA["stiffness"].default == scene.material.stiffness
    assert params.SCHEMA["dt"].default == scene.dt
    assert params.SCHEMA["substeps"].default == scene.substeps


@pytest.mark.parametrize(
    ("name", "current"),
    [
        ("resolution", 49),
        ("resolution", 1),
        ("resolution", 100),
        ("gravity", 9.81),
        ("gravity", -9.81),
        ("gravity", -50.0),
        ("stiffness", 1e5),
        ("particle_mass", 1e-6),
        ("damping", 0.0),
        ("force_strength", 2.0),
    ],
)
def test_gui_range_contains_the_current_value(name, current):
    lo, hi, step = params.gui_range(name, current)
    assert lo <= current <= hi and step > 0 and math.isfinite(hi)
    kw = params.gui_slider(name, current)
    assert kw["min"] <= kw["initial_value"] <= kw["max"]


def test_gui_defaults_unchanged():
    assert params.gui_range("resolution", 10) == (2.0, 48.0, 1.0)
    assert params.gui_range("gravity", -9.81) == (-20.0, 0.0, 0.1)
    assert params.gui_range("stiffness", 500.0) == (0.0, 5000.0, 1.0)
    assert params.gui_range("particle_mass", 0.01) == pytest.approx((1e-4, 0.1, 1e-4))


def test_number_validator_is_usable_by_the_protocol():
    assert params.number(np.float32(1.5), "x") == 1.5
    for bad in (True, "1", None, 10**400, float("nan")):
        with pytest.raises(UserError, match="^x: "):
            params.number(bad, "x")


def test_markdown_table_lists_every_parameter():
    table = params.markdown_table()
    for name in params.SCHEMA:
        assert f"`{name}`" in table


def test_viewer_starts_with_values_outside_the_old_slider_ranges():
    """Issue 13 item 5: serve --resolution 49 (or 1, 100) and upward gravity gave a traceback
    from add_slider; the slider ranges now come from the schema and contain the value."""
    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp

    sim = default_builder("cube", resolution=4)
    sim.set_params(gravity=(0.0, 9.81, 0.0), stiffness=2e6)
    for resolution in (49, 1, 100):
        app = ViewerApp(SimulationLoop(sim, log_every=0), port=0, source="cube",
                        resolution=resolution, texture="checker")  # fmt: skip
        try:
            assert app.gui_grid.value == resolution
            assert app.gui_gravity.value == pytest.approx(9.81)
            assert app.gui_k.max >= 2e6
        finally:
            app.stop()


def test_readme_table_is_the_schema():
    from pathlib import Path

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    table = readme.split("<!-- params table -->\n", 1)[1].split("\n<!-- /params table -->", 1)[0]
    assert table == params.markdown_table()
