"""Body-body contacts inside the implicit-euler solve (issue 10: "implicit-euler inside its
solve as it treats the floor"): the penalty's Gauss-Newton block in the matrix, an active set on
the end-of-step force, and the substep bound that no longer grows with the contact stiffness.

The scene: tests/test_collisions.py's two-block stack (5^3 blocks of a = 0.1 m, k = 500 N/m,
10 g particles, the upper one offset by a / 2 and dropped from 0.2 m) with contacts 50 times
stiffer than the default (k_c = 25,000 N/m)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softbody_server.physics import timestep
from softbody_server.physics.solvers.implicit_euler import pairs, solver
from tests.test_collisions import (
    COLLIDE,
    FLOOR,
    A,
    D,
    block,
    body_slices,
    make,
    min_separation,
)

STIFF = 50 * 500.0
STACK = block(5, 0.4, (0, 0, 0)) + block(5, 0.4, (A / 2, 0.6, A / 2))


def stiff_stack(integrator="implicit-euler"):
    return make(integrator, STACK, FLOOR + COLLIDE + f"stiffness = {STIFF}\n")


def drop(sim, frames=60, per=5):
    """Step; returns (largest rise of the total energy over its start [J], closest approach of
    the two bodies [m], top [m]), or None when it diverged (non-finite or a blow-up event)."""
    e0 = sim.energy()["total"]
    s0, s1 = body_slices(sim)
    worst, closest = -math.inf, math.inf
    for _ in range(frames):
        sim.step(per)
        x = np.asarray(sim.positions, np.float64)
        if sim.events or not np.isfinite(x).all():
            return None
        worst = max(worst, sim.energy()["total"] - e0)
        closest = min(closest, min_separation(x, s0, s1))
    return worst, closest, float(np.asarray(sim.positions, np.float64)[:, 1].max())


def test_stiff_contacts_need_no_extra_substeps():
    """The explicit half-limit of k_c = 50 k asked 45 substeps a frame under implicit-euler;
    in the solve the bound is that of k_c capped at k (7), as under vbd (contacts in its local
    steps: tests/test_solver_contacts.py)."""
    sim = stiff_stack()
    assert sim.substep_count() == 7
    assert stiff_stack("vbd").substep_count() == 7
    assert timestep.contact_bounds(sim.model, sim.params)[0] == 8 * STIFF


@pytest.mark.parametrize("substeps", [None, 1])
def test_stiff_stack_is_stable_stacks_and_creates_no_energy(substeps):
    """At the bound's 7 substeps, and at a single substep of 10 ms: the upper block lands and
    stays stacked (top within 5 % of the two heights, no pair of the bodies closer than d / 2,
    the upper block above the lower), at rest, and the total energy (kinetic, springs, gravity,
    contacts) never rises above its start (no external work; tolerance 1e-6 of it)."""
    sim = stiff_stack()
    if substeps is not None:
        sim.substep_count = lambda: substeps
    assert_drops_onto_the_stack(sim, "implicit-euler")


def assert_drops_onto_the_stack(sim, integrator):
    """:func:`drop`; then the upper block is stacked (top within 5 % of the two heights, no
    pair of the bodies closer than d / 2, above the lower one), at rest, and the total energy
    never rose above its start (tolerance 1e-6 of it)."""
    out = drop(sim)
    assert out is not None
    worst, closest, top = out
    e0 = abs(make(integrator, STACK, FLOOR + COLLIDE).energy()["total"])
    assert worst <= 1e-6 * e0
    assert closest >= D / 2
    assert abs(top - 0.8) <= 0.05 * 0.8
    s0, s1 = body_slices(sim)
    x = np.asarray(sim.positions, np.float64)
    assert x[s1, 1].min() > x[s0, 1].max()
    assert sim.energy()["kinetic"] < 1e-3


def test_the_same_stack_with_explicit_contact_forces_fails(monkeypatch):
    """The same stack at the same 7 substeps with the contacts left as explicit forces of the
    implicit step (the treatment before): it diverges, or the upper block ends inside the
    lower one."""
    monkeypatch.setattr(solver, "in_solve", lambda kc, k: False)
    sim = stiff_stack()
    assert sim.substep_count() == 7
    out = drop(sim)
    if out is not None:
        worst, closest, top = out
        s0, s1 = body_slices(sim)
        x = np.asarray(sim.positions, np.float64)
        assert closest < D / 2 or abs(top - 0.8) > 0.05 * 0.8 or x[s1, 1].min() <= x[s0, 1].max()


def test_contact_matrix_is_symmetric_positive_semidefinite_with_its_diagonal():
    """The contacts' part of the system matrix, assembled column by column from the product
    (pairs._contact_product) of the resting stiff stack: symmetric to rounding, positive
    semi-definite, its diagonal the Jacobi preconditioner's (pairs._contact_system), and
    ``h^2 k_c n n^T`` on the normal of each pair in contact (no sticking anchor: mu = 0)."""
    sim = make("implicit-euler", STACK, FLOOR + COLLIDE + f"stiffness = {STIFF}\nfriction = 0.0\n")
    sim.step(200)
    ie = sim.solver
    args = ie.contacts.args
    surf, rs, cnt, nbr, NC, CC = args
    assert (CC[:, pairs.C_CA] > 0).sum() > 20  # pairs in contact
    assert not CC[:, pairs.C_CT].any()
    P = sim.model.particle_count
    free = np.ones((3, P))
    cols = []
    for j in range(3 * P):
        Y = np.zeros((3, P))
        Y.flat[j] = 1.0
        AP = np.zeros((3, P))
        pairs._contact_product(Y, *args, free, AP)
        cols.append(AP.ravel())
    M = np.array(cols).T
    scale = np.abs(M).max()
    assert scale > 0
    np.testing.assert_allclose(M, M.T, atol=1e-12 * scale)
    assert np.linalg.eigvalsh(M).min() >= -1e-9 * scale
    Dg = np.zeros((3, P))
    KV = np.zeros((3, P))
    pairs._contact_system(np.zeros((3, P)), *args, 1.0, Dg, KV)
    np.testing.assert_allclose(Dg.ravel(), np.diag(M), rtol=1e-12, atol=1e-15 * scale)
    # one pair: its block is CA n n^T with CA = h c_n + h^2 k_c
    k = int(np.flatnonzero(CC[:, pairs.C_CA] > 0)[0])
    i = int(np.searchsorted(rs, k, side="right") - 1)
    p, q = int(surf[i]), int(nbr[k])
    h = ie.contacts.h
    assert CC[k, pairs.C_CA] == pytest.approx(h * 0.5 + h * h * STIFF, rel=1e-12)
    n = NC[k]
    Y = np.zeros((3, P))
    Y[:, p] = n
    AP = np.zeros((3, P))
    single = CC.copy()
    single[:, pairs.C_CA] = 0.0
    single[k, pairs.C_CA] = CC[k, pairs.C_CA]
    pairs._contact_product(Y, surf, rs, cnt, nbr, NC, single, free, AP)
    np.testing.assert_allclose(AP[:, p], CC[k, pairs.C_CA] * n, rtol=1e-12)
    assert not AP[:, q].any()  # gathered: the partner's row holds the other side


def test_parallel_slot_table_pcg_carries_the_contacts(monkeypatch):
    """The parallel slot-table PCG (taken on many threads) has the same contact terms: the stiff
    stack dropped for 40 frames ends where the serial PCG's does (within 1e-4 m: two PCGs at
    tolerance 1e-3), then stays stacked without creating energy."""
    ref = stiff_stack()
    ref.step(40)
    monkeypatch.setattr(solver, "IMPLICIT_PARALLEL_THREADS", 1)
    sim = stiff_stack()
    sim._arrays.parallel = True
    sim.step(40)
    assert sim._arrays.parallel
    x = np.asarray(sim.positions, np.float64)
    assert np.abs(x - np.asarray(ref.positions, np.float64)).max() < 1e-4
    out = drop(sim)
    assert out is not None
    worst, closest, top = out
    assert worst <= 0.0 and closest >= D / 2 and abs(top - 0.8) <= 0.05 * 0.8
