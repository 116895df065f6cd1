"""The contact term's pair list with a skin (issue 10): kept between force evaluations, it misses
no contact, and every contact keeps its own friction anchor (no per-particle limit).

The reference is the O(P^2) brute force of tests/test_collisions.py (the module's formula with
its own anchors, no grid, no list), evaluated at every force evaluation of a real run.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_collisions import COLLIDE, FLOOR, block, brute_force, make

from softbody_server.physics.collide import SKIN


def _anchors_of(term) -> dict:
    """The term's tangential anchors as the brute force keeps them: ``{(p, q): anchor}``."""
    rs, cnt, nbr, act, ar = term._lists[0]
    out = {}
    for i, p in enumerate(term.surface_index):
        for k in range(rs[i], rs[i] + cnt[i]):
            if act[k]:
                out[(int(p), int(nbr[k]))] = np.array(ar[k], np.float64)
    return out


def _checked_run(sim, term, substeps: int, h: float) -> dict:
    """Run ``substeps`` substeps of ``h``; at every evaluation of the contact term compare its
    forces with the brute force's (each with its own anchors). Returns counts and the worst
    relative difference."""
    anchors = _anchors_of(term)
    seen = {"evaluations": 0, "contacts": 0, "worst": 0.0}
    builds = term.builds
    inner = term.with_external

    def checked(X, V, f_ext, parallel):
        ref = brute_force(sim, term, X, V, anchors)
        got = inner(X, V, f_ext, parallel) - f_ext
        scale = max(np.abs(ref).max(), 1e-300)
        seen["worst"] = max(seen["worst"], float(np.abs(got - ref).max() / scale))
        seen["evaluations"] += 1
        seen["contacts"] += int((np.abs(ref).sum(axis=0) > 0).sum())
        return f_ext + got

    term.with_external = checked
    try:
        for _ in range(substeps):
            sim.substep(h)
    finally:
        del term.with_external
    seen["builds"] = term.builds - builds
    return seen


@pytest.mark.parametrize(("integrator", "substeps"), [("semi-implicit-euler", 160), ("rk4", 50)])
def test_skin_list_misses_no_contact_in_a_falling_pile(integrator, substeps):
    """Four blocks dropped onto each other and the floor, checked from the first impacts on
    (0.15 s) through the bounces: the forces from the kept list equal the brute force's to
    rounding at every evaluation (the anchors of the first evaluation after a rebuild carried
    over too), while the list is rebuilt at only a fraction of them (the skin bound holds)."""
    bodies = "".join(block(3, 0.2, (0.05 * (i % 2), 0.3 * i, 0.05 * (i % 2))) for i in range(4))
    sim = make(integrator, bodies, FLOOR + COLLIDE)
    term = next(t for t in sim._arrays.terms if t.kind == "contacts")
    assert term.skin == SKIN > 0
    sim.step(15)
    h = sim.params.dt / sim.substep_count()
    seen = _checked_run(sim, term, substeps, h)
    assert seen["contacts"] > 10 * seen["evaluations"]  # the pile is in contact throughout
    assert seen["worst"] < 1e-9
    assert 0 < seen["builds"] < seen["evaluations"] / 4


def test_more_than_sixteen_contacts_each_keep_an_anchor():
    """A contact radius of 1.5 lattice spacings (d = 3 a): a particle of the upper block touches
    about 30 of the lower's. Every one of its contacts keeps its tangential anchor: the forces
    of a second evaluation (which reads the first's anchors: stick and slide) equal the brute
    force's, whose anchors have no per-particle limit; the forces sum to zero (third law)."""
    extra = "[effects.collisions]\nradius = 0.15\n"
    sim = make("semi-implicit-euler", block(5, 0.4, (0, 0, 0)) + block(5, 0.4, (0.03, 0.3, 0.02)),
               extra)  # fmt: skip
    term = next(t for t in sim._arrays.terms if t.kind == "contacts")
    term.h = 0.001
    X = sim.state.x.copy()
    rng = np.random.default_rng(3)
    V = rng.normal(0, 0.2, X.shape)
    anchors = {}
    got = term.forces(X, V)
    ref = brute_force(sim, term, X, V, anchors)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    per_particle = np.bincount([p for p, _ in anchors], minlength=X.shape[1])
    assert per_particle.max() > 16  # the case an anchor table of 16 slots per particle dropped
    # a tangential move below and beyond the cone: the anchors' springs act on every contact
    X2 = X + rng.normal(0, 0.01, X.shape)
    got = term.forces(X2, V)
    ref = brute_force(sim, term, X2, V, anchors)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    assert np.abs(got.sum(axis=1)).max() < 1e-9 * np.abs(got).sum()


def test_bodies_falling_side_by_side_keep_their_list():
    """Two blocks side by side in contact range, falling freely together (no floor) for 0.3 s:
    each moves far beyond the skin, but not relative to the other, so the list of the first
    evaluation is kept (the skin bounds the bodies' relative displacement, not each particle's);
    its forces still equal the brute force's at every evaluation."""
    sim = make("semi-implicit-euler", block(3, 0.2, (0, 0.5, 0)) + block(3, 0.2, (0.28, 0.5, 0)),
               COLLIDE)  # fmt: skip
    term = next(t for t in sim._arrays.terms if t.kind == "contacts")
    sim.step(1)
    h = sim.params.dt / sim.substep_count()
    n = int(round(0.3 / h))
    x0 = sim.state.x.copy()
    seen = _checked_run(sim, term, n, h)
    fall = float(np.min(x0[1] - sim.state.x[1]))
    assert fall > 10 * (term.reach - term.distance)  # 0.44 m: 11 skins
    assert term._lists[0][1].sum() > 0  # the list holds the pairs across the gap
    assert seen["builds"] == 0
    assert seen["worst"] < 1e-9
