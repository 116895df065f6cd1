"""Scene files: the bundled examples load and run; bad input is one UserError naming the key."""

from __future__ import annotations

import numpy as np
import pytest

from softbody_server.assets import bundled_scenes
from softbody_server.cli import main
from softbody_server.errors import UserError
from softbody_server.physics import Simulator
from softbody_server.scene import load_scene, parse_scene

BLOCK = {"bodies": [{"block": 3}]}


def test_bundled_scenes_present():
    assert {"drop", "hanging", "stiff_block", "poke_bunny"} <= set(bundled_scenes())


@pytest.mark.parametrize("name", ["drop", "hanging", "stiff_block", "poke_bunny"])
def test_bundled_scene_runs_finite(name):
    scene = load_scene(name)
    assert scene.name == name and scene.source.name == f"{name}.toml"
    sim = Simulator(scene)
    stats = sim.step(30)
    assert stats.frames == 30 and not sim.events
    assert np.isfinite(np.asarray(sim.positions)).all()
    if scene.effects.floor is not None:
        assert np.asarray(sim.positions)[:, 1].min() >= scene.effects.floor.height - 1e-6


def test_poke_bunny_force_is_scripted():
    scene = load_scene("poke_bunny")
    sim = Simulator(scene)
    # the volume term's forces travel as external forces (the local-force kernel stays on with
    # it), so the switch of the scripted force's kernel variant shows with the term off
    sim.set_params(volume=False)
    ((force, mask),) = sim.control.scripted
    assert mask.sum() > 0
    sim.step(int(force.start / scene.dt) + 1)
    assert sim._arrays.effects.local_force
    assert np.allclose(sim.state.external_force[mask], force.force)
    sim.step(int((force.stop - force.start) / scene.dt) + 1)
    assert not sim._arrays.effects.local_force
    assert not np.any(sim.state.external_force[mask])


def test_hanging_scene_pins_the_top_layer():
    sim = Simulator(load_scene("hanging"))
    pinned = sim.model.pinned
    assert pinned.any()
    assert np.all(sim.model.rest_positions[pinned, 1] >= 1.49)


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"bodies": []}, "bodies"),
        ({}, "bodies"),
        ({**BLOCK, "simulation": {"dt": 0.02}}, "simulation.dt"),
        ({**BLOCK, "simulation": {"integrator": "leapfrog"}}, "simulation.integrator"),
        ({**BLOCK, "simulation": {"substeps": 0}}, "simulation.substeps"),
        ({**BLOCK, "material": {"stiffness": -5}}, "material.stiffness"),
        ({**BLOCK, "material": {"particle_mass": "heavy"}}, "material.particle_mass"),
        ({**BLOCK, "material": {"stifness": 5}}, "material.stifness"),
        ({"bodies": [{"block": 3, "neighbours": 8}]}, "bodies[0].neighbours"),
        ({"bodies": [{"block": 3, "mesh": "cube"}]}, "bodies[0]"),
        ({"bodies": [{"mesh": "cube", "grid_size": 0.1, "resolution": 4}]}, "bodies[0]"),
        ({**BLOCK, "effects": {"gravity": [0, -9.81]}}, "effects.gravity"),
        ({**BLOCK, "effects": {"floor": {"restitution": 2}}}, "effects.floor.restitution"),
        ({**BLOCK, "effects": {"pins": [{}]}}, "effects.pins[0]"),
        (
            {
                **BLOCK,
                "effects": {"forces": [{"force": [1, 0, 0], "above": 0, "start": 2, "stop": 1}]},
            },
            "effects.forces[0].stop",
        ),  # fmt: skip
        ({**BLOCK, "effects": {"forces": [{"above": 0}]}}, "effects.forces[0].force"),
        ({**BLOCK, "color": "red"}, "color"),
    ],
)
def test_validation_names_the_key(data, key):
    with pytest.raises(UserError) as info:
        parse_scene(data, where="s.toml")
    msg = str(info.value)
    assert msg.startswith(f"s.toml: {key}") and "\n" not in msg


def test_load_scene_errors(tmp_path):
    with pytest.raises(UserError, match="no such scene"):
        load_scene(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[simulation\n")
    with pytest.raises(UserError, match="invalid TOML"):
        load_scene(bad)
    good = tmp_path / "mine.toml"
    good.write_text("[[bodies]]\nblock = [2, 3, 4]\n[effects]\ngravity = [0, -1, 0]\n")
    scene = load_scene(good)
    assert scene.name == "mine" and scene.bodies[0].block == (2, 3, 4)
    assert Simulator(scene).model.particle_count == 24


def test_softbody_run_cli(tmp_path, capsys):
    out = tmp_path / "frames.npz"
    assert main(["run", "hanging", "--seconds", "0.2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for word in ("steps", "wall", "real-time factor", "energy", "watchdog"):
        assert word in text
    frames = np.load(out)
    assert frames["positions"].shape[0] == 20 and np.isfinite(frames["positions"]).all()
    assert main(["run", str(tmp_path / "nope.toml")]) == 2
    assert "softbody: error:" in capsys.readouterr().err


def test_softbody_bench_cli(capsys):
    import json

    assert main(["bench", "step", "--resolution", "6", "--neighbours", "18",
                 "--integrator", "verlet", "--steps", "20", "--json"]) == 0  # fmt: skip
    result = json.loads(capsys.readouterr().out)
    assert result["particles"] == 216 and result["springs"] == 3 * 6 * 6 * 5 + 3 * 2 * 6 * 5 * 5
    assert result["ms_per_step"] > 0 and "compile_ms" in result
    assert main(["bench", "step", "--resolution", "4", "--neighbours", "7"]) == 2


def test_softbody_bench_step_mesh(capsys):
    """``bench step --mesh`` times the body the viewer builds, with the scene's effects."""
    import json

    from softbody_server.physics import Simulator as Sim
    from softbody_server.scene import default_scene

    assert main(["bench", "step", "--mesh", "bunny", "--resolution", "6", "--steps", "5",
                 "--json"]) == 0  # fmt: skip
    r = json.loads(capsys.readouterr().out)
    built = Sim(default_scene("bunny", resolution=6)).model
    assert (r["body"], r["particles"], r["springs"]) == (
        "bunny", built.particle_count, built.spring_count)  # fmt: skip
    assert set(r["effects"]) >= {"damping", "gravity", "floor", "volume"}
    assert r["ms_per_frame"] == pytest.approx(r["ms_per_step"] * r["substeps"])
    assert main(["bench", "step", "--mesh", "bunny", "--resolution", "6", "--steps", "5",
                 "--no-damping", "--no-floor", "--no-gravity", "--no-volume",
                 "--json"]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out)["effects"] == []
    assert main(["bench", "step", "--mesh", "nope"]) == 2
    assert "--mesh: unknown 'nope'" in capsys.readouterr().err


def test_default_scene_rejects_unknown_options():
    from softbody_server.scene import default_scene

    assert default_scene("cube", resolution=4).bodies[0].resolution == 4
    with pytest.raises(UserError, match="unknown body option 'resolutoin'"):
        Simulator.from_mesh("cube", resolutoin=4)
    with pytest.raises(UserError, match="not both"):
        default_scene("cube", resolution=4, grid_size=0.25)


def test_the_documented_reference_is_a_valid_scene():
    import textwrap
    import tomllib

    import softbody_server.scene as scene_module

    doc = scene_module.__doc__
    block = doc.split("Complete reference", 1)[1].split("::", 1)[1]
    text = textwrap.dedent(block)
    scene = parse_scene(tomllib.loads(text), where="reference")
    assert scene.bodies[0].mesh == "bunny" and scene.effects.floor is not None
    assert scene.effects.pins and scene.effects.forces
