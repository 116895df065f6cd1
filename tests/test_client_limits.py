"""What a viewer may ask of the server (issue 13, item 2), and reloads that do not stall it.

A request over the operator's limits (``softbody serve --max-particles / --max-substeps``) or one
whose measured step cost predicts a stall is refused with a message that says why; the body and
its parameters stay. A reload builds off the simulation thread: the current body keeps stepping
until the new one is ready.
"""

from __future__ import annotations

import threading
import time

import pytest

from softbody_server.errors import UserError
from softbody_server.physics import Simulator
from softbody_server.runtime import commands
from softbody_server.runtime.loop import ClientLimits, SimulationLoop


def cube(resolution=3):
    return Simulator.from_mesh("cube", resolution=resolution)


@pytest.fixture
def loop():
    sim = cube()
    sim.warm_up()
    lp = SimulationLoop(sim, log_every=0, limits=ClientLimits(max_particles=100, max_substeps=40))
    lp.start()
    yield lp
    lp.stop()


def wait_for(predicate, timeout=10.0):
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.01)
    return True


def test_substeps_over_the_limit_are_refused_and_nothing_changes(loop):
    before = loop.params["substeps"]
    with pytest.raises(UserError, match=r"over this server's limit of 40 \(softbody serve "):
        loop.send(commands.SetParams({"substeps": 41})).result(5)
    assert loop.params["substeps"] == before
    loop.send(commands.SetParams({"substeps": 12})).result(5)
    assert loop.params["substeps"] == 12


def test_a_substep_count_that_would_stall_the_loop_is_refused(loop):
    loop.limits = ClientLimits(max_particles=100, max_substeps=10_000)
    assert wait_for(lambda: loop.stats.step_ms > 0)
    with pytest.raises(UserError, match=r"would take about \d+ ms per 10 ms frame"):
        loop.send(commands.SetParams({"substeps": 10_000})).result(5)
    assert loop.params["substeps"] != 10_000


def test_a_reload_over_the_particle_limit_keeps_the_current_body(loop):
    current = loop.simulator
    with pytest.raises(UserError, match=r"over this server's limit of 100 .*--max-particles"):
        loop.send(commands.Reload(lambda: cube(8))).result(30)
    assert loop.simulator is current
    new = loop.send(commands.Reload(lambda: cube(2))).result(30)
    assert loop.simulator is new and new.model.particle_count <= 100


def test_a_reload_builds_off_the_simulation_thread(loop):
    building = threading.Event()
    release = threading.Event()
    threads = []

    def build():
        threads.append(threading.current_thread().name)
        building.set()
        release.wait(10)
        return cube(2)

    future = loop.send(commands.Reload(build))
    assert building.wait(10)
    t0 = loop.simulator.time
    # the current body keeps stepping while the new one is being built
    assert wait_for(lambda: loop.simulator.time > t0 + 0.1)
    release.set()
    new = future.result(30)
    assert loop.simulator is new
    assert threads == ["softbody-build"]


def test_serve_refuses_a_bad_limit_in_one_line(capsys):
    from softbody_server.cli import main

    rc = main(["serve", "cube", "--resolution", "2", "--port", "0", "--native-port", "0",
               "--max-particles", "0", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "--max-particles: must be >= 1" in err
