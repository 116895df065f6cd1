"""The viewer's grid slider is capped from the measured step cost (issue 15): its maximum is the
largest grid predicted to step within the budget, and the server refuses grids above it."""

from __future__ import annotations

import dataclasses

import pytest

from softbody_server.errors import UserError
from softbody_server.server.viewer.stream import GRID_BUDGET_MS, GRID_LIMITS, grid_cap


@pytest.mark.parametrize("per_cell_us", [0.05, 0.3, 1.0, 2.5])
@pytest.mark.parametrize("measured_at", [12, 16, 24])
def test_the_cap_is_the_largest_grid_the_cost_model_fits_in_the_budget(per_cell_us, measured_at):
    """An injected cost model, a frame costing ``c r^3``: measured at one grid, the cap is the
    largest grid whose predicted frame fits the budget (within the limits, never below the
    running grid)."""

    def cost_ms(r):
        return 1e-3 * per_cell_us * r**3

    cap = grid_cap(measured_at, cost_ms(measured_at))
    lo, hi = GRID_LIMITS
    assert max(lo, measured_at) <= cap <= hi
    if cap < hi and cap > measured_at:
        assert cost_ms(cap) <= GRID_BUDGET_MS * (1 + 1e-9) < cost_ms(cap + 1)
    if cap == measured_at and measured_at > lo:
        assert cost_ms(measured_at + 1) > GRID_BUDGET_MS  # nothing larger fits
    if cap == hi:
        assert cost_ms(hi) <= GRID_BUDGET_MS


def test_the_cap_follows_the_measurement():
    caps = [grid_cap(16, ms) for ms in (0.2, 0.5, 1.0, 2.0, 5.0, 20.0)]
    assert caps == sorted(caps, reverse=True)  # a slower step never gets a larger slider
    assert caps[0] > caps[-1]
    assert grid_cap(10, 0.625) == 20  # 10 (5 / 0.625)^(1/3) = 20 exactly
    assert grid_cap(20, 5.0) == 20  # at the budget: the running grid
    assert grid_cap(40, 50.0) == 40  # over the budget: still contains the running grid
    assert grid_cap(4, 1e-6) == GRID_LIMITS[1]
    assert grid_cap(4, 1e3) == GRID_LIMITS[0]


def test_the_viewer_panel_shows_the_fitted_maximum_and_refuses_grids_above_it():
    """The real viewer (viser panel, loop not started): a stats window with a measured step
    time sets the grid slider's maximum to :func:`grid_cap`; a value above it is refused, and a
    chosen grid above a lower maximum comes down to it."""
    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp
    from softbody_server.server.viewer.panel import check_value

    sim = default_builder("cube", resolution=4)
    loop = SimulationLoop(sim, log_every=0)
    app = ViewerApp(loop, port=0, source="cube", resolution=10, texture="checker")
    try:
        handle = app.gui_grid
        assert handle.max == 48  # the schema's range until something is measured
        moving = dataclasses.replace(loop.stats, paused=False, at_rest=False)
        app._fit_grid_slider(dataclasses.replace(moving, step_ms=0.625))
        assert handle.max == grid_cap(10, 0.625) == 20
        check_value(handle, 20)
        with pytest.raises(UserError, match="outside"):
            check_value(handle, 21)
        app.panel.set_quietly(handle, 18)  # a viewer chose 18, not reloaded yet
        app._fit_grid_slider(dataclasses.replace(moving, step_ms=2.5))  # slower: 10 * 2^(1/3)
        assert handle.max == grid_cap(10, 2.5) == 12
        assert handle.value == 12 and app.panel.value(handle) == 12
        # nothing measured while paused or at rest: the maximum stays
        app._fit_grid_slider(dataclasses.replace(moving, step_ms=0.01, paused=True))
        app._fit_grid_slider(dataclasses.replace(moving, step_ms=0.01, at_rest=True))
        assert handle.max == 12
        app._fit_grid_slider(dataclasses.replace(moving, step_ms=0.04))  # 10 (5 / 0.04)^(1/3) = 50
        assert handle.max == grid_cap(10, 0.04) == 50
    finally:
        app.stop()
