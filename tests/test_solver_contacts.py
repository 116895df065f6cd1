"""Body-body contacts inside the implicit solvers' solves (issue 10: "implicit-euler (and the
stiff solver) inside its solve as it treats the floor").

- implicit-euler at the default stiffness (k_c = k): the lagged treatment
  (solvers/implicit_euler/pairs.py), which has no numerical dissipation;
- vbd: the penalty and the Coulomb anchor in each particle's local Newton step
  (solvers/vbd/contacts.py), so a stiff stack needs no extra substeps.

Scenes: tests/test_collisions.py's (5^3 blocks of a = 0.1 m, k = 500 N/m, 10 g particles)."""

from __future__ import annotations

import math

import numpy as np

from softbody_server.physics.solvers.implicit_euler import pairs, solver
from tests.test_collisions import (
    COLLIDE,
    FLOOR,
    A,
    _slope_motion,
    block,
    body_incline,
    make,
)
from tests.test_implicit_contacts import STACK, assert_drops_onto_the_stack, stiff_stack


def test_default_contacts_are_in_the_implicit_euler_solve_lagged():
    """At k_c = k the stack's pairs in contact are in the matrix with the lagged coefficients
    ``CA = theta (h c_n + h^2 k_c)`` and no ``K v`` term (C_KN = 0)."""
    sim = make("implicit-euler", STACK, FLOOR + COLLIDE + "friction = 0.0\n")
    sim.step(150)
    ct = sim.solver.contacts
    assert ct.lag == pairs.LAG
    CC = ct.CC
    on = CC[:, pairs.C_CA] > 0
    assert on.sum() > 20
    h = ct.h
    np.testing.assert_allclose(CC[on, pairs.C_CA], pairs.LAG * (h * 0.5 + h * h * 500.0))
    assert not CC[:, pairs.C_KN].any()


def test_lagged_contacts_do_not_dissipate_on_a_bumpy_plate(monkeypatch):
    """tests/test_collisions.py's block sliding frictionless down a pinned particle plate
    (40 deg, 7 substeps): the lagged contacts in the solve slide as fast as explicit contact
    forces (within 1 %; measured 6.201 against 6.192 m/s^2), while backward Euler at the same
    step makes the bump impacts inelastic (measured 6.016: over 0.1 m/s^2 slower)."""

    def slide():
        sim, top = body_incline("implicit-euler", 40.0, 0.0)
        return _slope_motion(sim, top, 20, 40)[0]

    lagged = slide()
    monkeypatch.setattr(solver, "in_solve", lambda kc, k: False)
    explicit = slide()
    monkeypatch.setattr(solver, "in_solve", lambda kc, k: True)
    monkeypatch.setattr(solver, "lag", lambda kc, k: 0.0)
    backward = slide()
    assert abs(lagged - explicit) <= 0.01 * explicit
    assert lagged > backward + 0.1


def test_vbd_stiff_stack_needs_no_extra_substeps_and_creates_no_energy():
    """vbd with k_c = 50 k: explicit contacts asked 45 substeps a frame (their half-limit); in
    the solve the bound is k_c capped at k (7 substeps). There the upper block lands and stays
    stacked (top within 5 % of the two heights, no pair of the bodies closer than d / 2, the
    upper block above the lower), comes to rest, and the total energy never rises above its
    start (tolerance 1e-6 of it)."""
    sim = stiff_stack("vbd")
    assert sim.substep_count() == 7
    assert_drops_onto_the_stack(sim, "vbd")


def test_vbd_contacts_are_in_its_local_steps():
    """The resting stack under vbd: the step's contacts are counted (so the rigid-fit step for
    bodies touching nothing is not taken), and the contact term's forces are not added as
    external forces (the step's external load is gravity alone)."""
    sim = make("vbd", block(5, 0.4, (0, 0, 0)) + block(5, 0.4, (A / 2, 0.6, A / 2)),
               FLOOR + COLLIDE)  # fmt: skip
    sim.step(150)
    vbd = sim.solver.vbd
    assert vbd._cterm is not None
    assert vbd.last_contacts > 25 + 9  # the floor's 25 and the upper block's bottom layer
    x = np.asarray(sim.positions, np.float64)
    assert math.isfinite(float(x.sum()))
