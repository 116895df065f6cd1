"""``integrator = "auto"``: the cheapest method that is stable for the scene.

Both candidates are stable at any k, mass and dt: explicit ``semi-implicit-euler`` with
``substeps = "auto"`` (``n = ceil(dt / (0.9 h_crit))`` substeps per frame, ``h_crit`` the
stable-step estimate :meth:`Simulator.critical_step`) and ``vbd`` (one backward-Euler step per
frame). Their costs per frame are ``n`` explicit substeps against one ``vbd`` step, and one
``vbd`` step (10 sweeps, one thread, the colour-major SIMD sweeps) was measured to cost as much
as 14 (12^3) to 29 (24^3) explicit substeps of the same body (``scripts/bench_stiff.py``, stiff
block resting on the floor, load 4-5: 0.86 vs 8.5/232 ms at 8^3 (23), 1.93 vs 31.6/232 at 12^3
(14), 8.7 vs 112/232 at 20^3 (18), 30.2 vs 242/232 at 24^3 (29)). The threshold, 20, sits
inside that range: where the costs are close the explicit method, the more accurate one (no
numerical damping: backward Euler's own error on the stiff block is 13-18 % of its size against
the rk4 reference), is kept.

The choice is a pure function of the parameters and the topology (no timing at run time), so a
scene runs the same on every machine; the simulator re-evaluates it after every change of k,
mass, dt, neighbourhood or topology.
"""

from __future__ import annotations

import math

from softbody_server.physics.solvers.vbd import DEFAULT_ITERATIONS

EXPLICIT = "semi-implicit-euler"
STIFF = "vbd"
VBD_STEP_IN_SUBSTEPS = 20.0  # one vbd step (10 sweeps) costs 14-29 explicit substeps
AUTO_SAFETY = 0.9  # as the simulator's "auto" substeps


def explicit_substeps(dt: float, critical_step: float) -> int:
    """Explicit substeps per frame that ``substeps = "auto"`` would take."""
    if not math.isfinite(critical_step):
        return 1
    return max(1, math.ceil(dt / (AUTO_SAFETY * critical_step) - 1e-9))


def choose(integrator: str, dt: float, critical_step: float) -> str:
    """The integrator to run for ``integrator`` (itself unless it is ``"auto"``)."""
    if integrator != "auto":
        return integrator
    n = explicit_substeps(dt, critical_step)
    breakeven = VBD_STEP_IN_SUBSTEPS * DEFAULT_ITERATIONS / 10
    return EXPLICIT if n <= breakeven else STIFF
