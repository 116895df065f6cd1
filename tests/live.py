"""Helpers for tests that run a real Simulator + SimulationLoop behind a server.

Imported as ``from live import ...`` (like ``conftest``); softbody_server is imported lazily so a
test that never starts the viewer does not import viser.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np


@contextmanager
def native_server(resolution: int, token: str, **endpoint_options):
    """``(loop, endpoint)``: a cube of ``resolution`` cells without gravity (at rest: only the
    test's forces move it), stepped by a loop and served by a started native endpoint."""
    from softbody_server.physics.simulator import Simulator
    from softbody_server.runtime.builder import warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.native import NativeEndpoint

    sim = Simulator.from_mesh("cube", resolution=resolution)
    sim.set_params(gravity=(0.0, 0.0, 0.0))
    warm_up(sim)  # a cold numba cache must not eat a test's push window
    loop = SimulationLoop(sim, log_every=0).start()
    endpoint = NativeEndpoint(loop, port=0, token=token, source="cube", **endpoint_options)
    endpoint.start()
    yield loop, endpoint
    endpoint.stop()
    loop.stop()


@contextmanager
def viewer_server():
    """``(app, loop)``: the viser viewer of a warmed-up 4-cell cube, its loop started."""
    from softbody_server.runtime.builder import default_builder, warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp

    sim = default_builder("cube", resolution=4)
    warm_up(sim)
    loop = SimulationLoop(sim, log_every=0)
    app = ViewerApp(loop, port=0, source="cube", resolution=4, texture="checker")
    loop.start()
    yield app, loop
    app.stop()
    loop.stop()


def wait_for(predicate, timeout=20.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def positions(loop) -> np.ndarray:
    """The simulation's particle positions, read on the simulation thread."""
    return loop.submit(lambda sim: np.array(sim.positions, np.float64)).result(10)
