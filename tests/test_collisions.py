"""Collisions (issue 10): bodies against each other, against themselves, and against obstacles.

Blocks of spacing a = 0.1 m (5 x 5 x 5, 0.4 m), k = 500 N/m, b = 0.5 N s/m, 10 g particles unless
a test says otherwise; the contact distance is d = 0.8 a (the default radius 0.4 a).
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from softbody_server.errors import UserError
from softbody_server.params import IMPLICIT, INTEGRATORS
from softbody_server.physics.collide import RADIUS_FRACTION, ContactTerm
from softbody_server.physics.simulator import Simulator
from softbody_server.scene import parse_scene

A = 0.1
D = 2 * RADIUS_FRACTION * A  # contact distance
G = 9.81

HEAD = """
[simulation]
integrator = "{integrator}"
precision = "float64"
verlet_friction = 0.0
[material]
stiffness = 500.0
damping = 0.5
particle_mass = 0.01
[effects]
gravity = [0.0, -9.81, 0.0]
"""


def make(integrator, body_toml, extra="", head_extra=""):
    text = HEAD.format(integrator=integrator) + head_extra + extra + body_toml
    return Simulator(parse_scene(tomllib.loads(text)))


def block(n, size, offset, nz=None, ny=None):
    nx = n
    return (f"[[bodies]]\nblock = [{nx}, {ny or n}, {nz or n}]\nsize = {size}\n"
            f"offset = [{offset[0]}, {offset[1]}, {offset[2]}]\n")  # fmt: skip


FLOOR = "[effects.floor]\nfriction = 0.5\n"
COLLIDE = "[effects.collisions]\n"


def body_slices(sim):
    return [slice(p.particle_start, p.particle_start + p.particle_count) for p in sim.model.parts]


def min_separation(x, s0, s1):
    a, b = x[s0], x[s1]
    return float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min())


# -- the broad phase against brute force --------------------------------------------------------


def brute_force(sim, term, X, V, anchors=None):
    """O(P^2) reference of the contact forces (the module's formula, no hash grid).

    ``anchors``: ``{(p, q): anchor}`` of the previous evaluation (the pairs' relative positions
    less their tangential spring extensions); the dict is replaced by this evaluation's."""
    x, v = X.T.astype(np.float64), V.T.astype(np.float64)
    body = term.body_of
    grid = term.grid
    P = x.shape[0]
    F = np.zeros((P, 3))
    par = term.par
    d, kc, cn, mu, kt = par[0], par[1], par[2], par[3], par[8]
    old = dict(anchors or {})
    new = {}
    alive = term.surface  # live particles with a missing lattice neighbour
    for p in range(P):
        for q in range(P):
            if p == q or not (alive[p] and alive[q]):
                continue
            if body[p] == body[q]:
                if not term.par[7] or np.all(np.abs(grid[p] - grid[q]) <= 1):
                    continue
            elif not term.par[6]:
                continue
            r = x[p] - x[q]
            dist = np.linalg.norm(r)
            if dist >= d:
                continue
            n = r / dist
            w = v[p] - v[q]
            wn = w @ n
            fn = kc * (d - dist) - cn * wn
            if fn <= 0:
                continue
            F[p] += fn * n
            if mu <= 0:
                continue
            ext = np.zeros(3)
            if (p, q) in old:
                ext = r - old[(p, q)]
                ext -= (ext @ n) * n
                if np.linalg.norm(ext) > mu * fn / kt:
                    ext *= mu * fn / kt / np.linalg.norm(ext)
            new[(p, q)] = r - ext
            ft = -kt * ext - cn * (w - wn * n)
            if np.linalg.norm(ft) > mu * fn:
                ft *= mu * fn / np.linalg.norm(ft)
            F[p] += ft
    if anchors is not None:
        anchors.clear()
        anchors.update(new)
    return F.T


@pytest.mark.parametrize("self_contacts", [False, True])
def test_hash_grid_matches_brute_force_and_newton_third_law(self_contacts):
    """Two overlapping, randomly jittered blocks: the hashed gather finds exactly the brute-force
    pairs (no missed pair, no pair counted twice), and the forces sum to zero (third law), at a
    first evaluation (new contacts: no anchors) and at a second one that reads the tangential
    anchors the first left. Only surface particles collide (4^3: 56 of 64; the brute force
    uses the same set)."""
    extra = COLLIDE + ("self = true\n" if self_contacts else "")
    sim = make("semi-implicit-euler", block(4, 0.3, (0, 0, 0)) + block(4, 0.3, (0.13, 0.21, 0.05)),
               extra)  # fmt: skip
    rng = np.random.default_rng(1)
    x = np.asarray(sim.positions, np.float64) + rng.normal(0, 0.04, (sim.model.particle_count, 3))
    v = rng.normal(0, 0.5, x.shape)
    sim.set_state(positions=x, velocities=v)
    term = next(t for t in sim._arrays.terms if t.kind == "contacts")
    term.h = 0.001
    X, V = sim.state.x, sim.state.v
    anchors = {}
    got = term.forces(X, V)
    ref = brute_force(sim, term, X, V, anchors)
    assert np.abs(ref).max() > 1.0  # contacts do happen
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    assert np.abs(got.sum(axis=1)).max() < 1e-9 * np.abs(got).sum()
    n, e = term.pairs(X)
    assert n > 10 and e > 0
    # a second evaluation, moved: the anchors of the first hold (stick) or slide (the cone)
    X2 = X + rng.normal(0, 0.004, X.shape)
    got = term.forces(X2, V)
    ref = brute_force(sim, term, X2, V, anchors)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    assert np.abs(got.sum(axis=1)).max() < 1e-9 * np.abs(got).sum()
    assert len(anchors) > 10


def test_dead_particles_and_lattice_neighbours_never_collide():
    sim = make("semi-implicit-euler", block(4, 0.3, (0, 0, 0)), COLLIDE + "self = true\n")
    term = sim._arrays.terms[0]
    term.h = 0.001
    # the undeformed lattice: nothing within d except lattice neighbours
    assert term.pairs(sim.state.x)[0] == 0
    # squash the body to 40 %: non-neighbours come within d
    x = np.asarray(sim.positions, np.float64) * np.array([1.0, 0.4, 1.0])
    sim.set_state(positions=x)
    n0 = term.pairs(sim.state.x)[0]
    assert n0 > 0
    sim.cut(np.arange(0, sim.model.particle_count, 2))
    n1 = term.pairs(sim.state.x)[0]
    assert n1 < n0
    f = term.forces(sim.state.x, sim.state.v)
    assert not f[:, ~sim.model.alive].any()


# -- stacking ----------------------------------------------------------------------------------


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_two_blocks_stack_at_rest(integrator):
    """A 5^3 block dropped onto another, offset by a / 2 so that its particles sit in the pockets
    of the lower block's top face: they never come closer than d / 2, and end stacked at rest at
    the closed-form height 2 x 0.4 + sqrt(d^2 - a^2 / 2) (within 5 % of the sum of the heights;
    within 1 % of the closed form, the rest being the blocks' compression under their weight)."""
    sim = make(integrator, block(5, 0.4, (0, 0, 0)) + block(5, 0.4, (A / 2, 0.6, A / 2)),
               FLOOR + COLLIDE)  # fmt: skip
    s0, s1 = body_slices(sim)
    closest = math.inf
    for _ in range(60):
        sim.step(5)
        closest = min(closest, min_separation(np.asarray(sim.positions, np.float64), s0, s1))
    x = np.asarray(sim.positions, np.float64)
    top = x[:, 1].max()
    assert closest >= D / 2
    assert abs(top - 0.8) <= 0.05 * 0.8
    assert top == pytest.approx(0.8 + math.sqrt(D * D - A * A / 2), rel=0.01)
    # at rest (from 1.6 J at impact); the backward-Euler solvers (implicit-euler, vbd) treat the
    # contacts explicitly inside their implicit step and keep a small contact jitter (measured
    # 0.2-4 mJ)
    assert sim.energy()["kinetic"] < (5e-3 if integrator in IMPLICIT else 1e-3)
    assert x[s1, 1].min() > x[s0, 1].max()  # the upper block is above the lower one


def test_default_radius_closes_face_gaps():
    """The issue's proposed radius a / 4 (d = a / 2) lets the offset block sink into the lower
    one (a particle over a square face is a / sqrt(2) = 0.71 a from its corners); the default
    0.4 a does not."""
    tops = {}
    for radius in (A / 4, 0.0):
        extra = FLOOR + COLLIDE + f"radius = {radius}\n"
        bodies = block(5, 0.4, (0, 0, 0)) + block(5, 0.4, (A / 2, 0.6, A / 2))
        sim = make("semi-implicit-euler", bodies, extra)
        sim.step(150)
        tops[radius] = float(np.asarray(sim.positions)[:, 1].max())
    assert tops[A / 4] < 0.6  # sunk (measured 0.40: the upper block ends inside the lower)
    assert tops[0.0] > 0.8


# -- obstacles ---------------------------------------------------------------------------------


def incline(integrator, degrees, mu=0.5):
    th = math.radians(degrees)
    n = np.array([0.0, math.cos(th), math.sin(th)])
    extra = (f'[[obstacles]]\nshape = "plane"\npoint = [0.0, 0.0, 0.0]\n'
             f"normal = [0.0, {n[1]}, {n[2]}]\nfriction = {mu}\n")  # fmt: skip
    sim = make(integrator, block(3, 0.2, (0, 0, 0)), extra)
    rest = np.asarray(sim.model.rest_positions, np.float64)
    rest = rest - rest.mean(0)
    rot = np.array([[1, 0, 0], [0, math.cos(th), math.sin(th)], [0, -math.sin(th), math.cos(th)]])
    pos = rest @ rot
    pos = pos - (pos @ n).min() * n + 1e-4 * n
    sim.set_state(positions=pos)
    return sim, n, np.array([0.0, -math.sin(th), math.cos(th)])


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_incline_slides_with_coulomb_acceleration(integrator):
    """tan 40 deg > mu = 0.5: the block slides down with a = g (sin - mu cos) = 2.548 m/s^2; the
    tolerance: one substep's gravity impulse over the 1 s window (h g / 1 s), plus 1 %."""
    sim, n, down = incline(integrator, 40.0)
    th = math.radians(40.0)
    sim.step(20)
    v0 = np.asarray(sim.velocities, np.float64).mean(0) @ down
    t0 = sim.time
    sim.step(100)
    v1 = np.asarray(sim.velocities, np.float64).mean(0) @ down
    a = (v1 - v0) / (sim.time - t0)
    exact = G * (math.sin(th) - 0.5 * math.cos(th))
    h = sim.params.dt / sim.substep_count()
    assert abs(a - exact) <= 0.01 * exact + h * G / (sim.time - t0)
    assert sim.obstacle_distance().min() >= -1e-9


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_incline_sticks_below_the_friction_angle(integrator):
    """tan 20 deg < mu = 0.5: the block stays put (drift below 1 mm over 1 s)."""
    sim, n, down = incline(integrator, 20.0)
    sim.step(10)
    c0 = np.asarray(sim.positions, np.float64).mean(0)
    sim.step(100)
    c1 = np.asarray(sim.positions, np.float64).mean(0)
    assert abs((c1 - c0) @ down) < 1e-3


def body_incline(integrator, degrees, mu):
    """A 3^3 block (a = 0.1 m) resting on a pinned plate 0.8 m long of spacing 0.02 m (2 layers),
    the slope made by tilting gravity by ``degrees`` about x (down the slope: +z). Contact radius
    0.04 m (d = 4 plate spacings, about 13 plate particles under each block particle), so the
    plate's particle bumps are small and their phases under the block's 9 bottom particles
    differ."""
    th = math.radians(degrees)
    head = HEAD.replace("gravity = [0.0, -9.81, 0.0]",
                        f"gravity = [0.0, {-G * math.cos(th)}, {G * math.sin(th)}]")  # fmt: skip
    text = (head.format(integrator=integrator)
            + f"[effects.collisions]\nradius = 0.04\nfriction = {mu}\n"
            + "[[effects.pins]]\nbox = [[-1.0, -1.0, -1.0], [2.0, 0.03, 2.0]]\n"
            + block(21, 0.8, (-0.1, 0.0, 0.0), nz=41, ny=2)
            + block(3, 0.2, (0.0, 0.1, 0.1)))  # fmt: skip
    sim = Simulator(parse_scene(tomllib.loads(text)))
    return sim, body_slices(sim)[1]


def _slope_motion(sim, top, settle, frames):
    """(acceleration [m/s^2] and displacement [m] of the block down the slope) over ``frames``
    after ``settle`` frames."""
    sim.step(settle)
    v0 = np.asarray(sim.velocities, np.float64)[top, 2].mean()
    z0 = np.asarray(sim.positions, np.float64)[top, 2].mean()
    t0 = sim.time
    sim.step(frames)
    v1 = np.asarray(sim.velocities, np.float64)[top, 2].mean()
    z1 = np.asarray(sim.positions, np.float64)[top, 2].mean()
    return (v1 - v0) / (sim.time - t0), z1 - z0


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_body_on_an_inclined_body_sticks_below_the_friction_angle(integrator):
    """Body-body friction, tan 20 deg < mu = 0.5: after settling (0.6 s) the block does not move
    down the plate: under 0.1 mm over 1 s (the tangential anchors hold; the regularised
    friction before them crept at 1.4 cm/s)."""
    sim, top = body_incline(integrator, 20.0, 0.5)
    _, dz = _slope_motion(sim, top, 60, 100)
    assert abs(dz) < 1e-4
    assert not sim.events


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_body_on_an_inclined_body_slides_with_coulomb_acceleration(integrator):
    """Body-body friction, tan 40 deg > mu = 0.5: the block slides; friction takes
    mu g cos(theta) = 3.757 m/s^2 off the frictionless slide on the same plate within 2 % plus
    the dt tolerance 2 h g / T (the block's own velocity against the plate's bumps, measured
    frictionless at 6.19 instead of g sin(theta) = 6.31 m/s^2, is the same in both runs), and
    the acceleration is g (sin - mu cos) = 2.548 m/s^2 within 6 % (the bumps' 0.12 m/s^2
    included). Energy: the pile and press tests."""
    th = math.radians(40.0)
    sim0, top = body_incline(integrator, 40.0, 0.0)
    a0, _ = _slope_motion(sim0, top, 20, 40)
    sim, top = body_incline(integrator, 40.0, 0.5)
    a, dz = _slope_motion(sim, top, 20, 40)
    h = sim.params.dt / sim.substep_count()
    friction = 0.5 * G * math.cos(th)
    assert abs((a0 - a) - friction) <= 0.02 * friction + 2 * h * G / 0.4
    exact = G * (math.sin(th) - 0.5 * math.cos(th))
    assert abs(a - exact) <= 0.06 * exact
    assert dz > 0.1 and not sim.events


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_sheet_drapes_over_a_sphere(integrator):
    """A one-cell-thick 11 x 11 sheet (spacing 0.06 m) dropped centred on a sphere of radius
    0.15 m: no particle centre ever inside the sphere at a frame's end, and over 0.5-1.5 s its
    corners hang on average more than 3 cm below its centre (it drapes, it does not stay flat)."""
    extra = ('[[obstacles]]\nshape = "sphere"\ncentre = [0.3, 0.0, 0.3]\nradius = 0.15\n'
             "friction = 0.3\n")  # fmt: skip
    sim = make(integrator, block(11, 0.6, (0, 0.2, 0), ny=2), extra)
    worst = math.inf
    droop = []
    order = None
    for f in range(150):
        sim.step(1)
        worst = min(worst, float(sim.obstacle_distance().min()))
        x = np.asarray(sim.positions, np.float64)
        if order is None:
            order = np.argsort(((x[:, [0, 2]] - 0.3) ** 2).sum(1))
        if f >= 50:
            droop.append(x[order[:4], 1].mean() - x[order[-8:], 1].mean())
    assert worst >= -1e-9
    assert np.mean(droop) > 0.03


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_fast_body_does_not_tunnel_through_a_thin_plate(integrator):
    """A block falling 5 m (10 m/s at the plate) onto a 2 cm plate: every particle ends above
    it; the substep bound (speed x substep <= CFL x half thickness) is what catches it."""
    extra = ('[[obstacles]]\nshape = "box"\ncentre = [0.1, 0.0, 0.1]\n'
             "half_extents = [1.0, 0.01, 1.0]\n")  # fmt: skip
    sim = make(integrator, block(3, 0.2, (0, 5.0, 0)), extra)
    sim.set_state(velocities=np.tile([0.0, -9.9, 0.0], (sim.model.particle_count, 1)))
    for _ in range(40):
        sim.step(2)
        assert np.asarray(sim.positions)[:, 1].min() >= 0.01 - 1e-9
    assert sim.substep_count() >= 1


def test_without_the_sections_no_term_is_compiled_in():
    sim = make("semi-implicit-euler", block(3, 0.2, (0, 0.5, 0)), FLOOR)
    assert sim._arrays.terms == () and sim._arrays.obstacles is None
    assert sim.energy()["contact"] == 0.0
    assert sim.substep_count() == math.ceil(sim.params.dt / (0.9 * sim.critical_step()) - 1e-9)


# -- self contacts -----------------------------------------------------------------------------


def hairpin(integrator, self_contacts):
    """A 16 x 2 x 2 bar (spacing a = 0.05 m) folded by hand into a hairpin: its right half
    mirrored over x = 0.4 m and lifted to 0.15-0.2 m, above the left half lying on the floor."""
    extra = FLOOR + COLLIDE + f"self = {'true' if self_contacts else 'false'}\n"
    sim = make(integrator, block(16, 0.75, (0, 0, 0), nz=2, ny=2), extra)
    x = np.asarray(sim.model.rest_positions, np.float64).copy()
    right = x[:, 0] > 0.375
    far = x[:, 0] > 0.55  # the upper layer's end, away from the hinge
    x[right, 0] = 0.8 - x[right, 0]
    x[right, 1] = 0.2 - x[right, 1]
    sim.set_state(positions=x)
    # the hinge is cut away: the upper half falls freely onto the lower one (pure self contact,
    # no elastic unfolding); the halves are still one body
    sim.cut(np.flatnonzero(np.isin(sim.model.particle_grid[:, 0], (7, 8))))
    return sim, far & sim.model.alive


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_folded_bar_does_not_pass_through_itself(integrator):
    """The hairpin's upper layer falls onto the lower one: with ``self = true`` it stays on top of
    the lower layer (top at 0.05 m, contact distance d = 0.04 m) for 0.6 s; without, it falls
    through to the floor (the test can fail)."""
    low = {}
    for sc in (True, False):
        sim, far = hairpin(integrator, sc)
        lowest = math.inf
        for _ in range(60):
            sim.step(1)
            lowest = min(lowest, float(np.asarray(sim.positions)[far, 1].min()))
        assert not sim.events
        low[sc] = lowest
    assert low[True] > 0.05 + 0.8 * 0.05 / 2
    assert low[False] < 0.02


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_fold_scene_folds_neatly(integrator):
    """The bundled ``fold`` scene (a 16 x 2 x 2 bar, a = 0.05 m, its left half pinned, the right
    half lifted over and pressed down; self contacts, d = a): at no frame is a flap particle over
    the bar lower than the bar's top layer (y = 0.05) plus d / 4 (measured: d / 2, 0.075 m), so
    none passes into or through the other layer; at the end the flap lies flat on the bar, its
    two layers at 0.05 + d = 0.10 m and 0.15 m within 2 cm (main's scene left a flap layer at
    0.047 m: in the bar), the flap's end back over the bar."""
    from softbody_server.runtime.builder import default_builder

    sim = default_builder("fold")
    sim.set_params(integrator=integrator)
    g = np.asarray(sim.model.particle_grid)
    flap = g[:, 0] >= 9  # the unpinned half (rest x >= 0.45)
    lowest = math.inf
    for _ in range(300):
        sim.step(1)
        x = np.asarray(sim.positions, np.float64)
        over = flap & (x[:, 0] > 0.02) & (x[:, 0] < 0.38)
        if over.any():
            lowest = min(lowest, float(x[over, 1].min()))
    assert not sim.events
    assert lowest >= 0.05 + 0.05 / 4
    x = np.asarray(sim.positions, np.float64)
    for layer, height in ((1, 0.10), (0, 0.15)):  # folded over: the flap is upside down
        sel = flap & (g[:, 1] == layer) & (x[:, 0] < 0.38)
        assert sel.sum() >= 6
        assert np.abs(x[sel, 1] - height).max() <= 0.02
    assert x[flap, 0].min() < 0.3


# -- hard cases --------------------------------------------------------------------------------


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_pile_of_four_bodies_creates_no_energy(integrator):
    """Four blocks dropped onto each other: the total energy (kinetic + spring + gravity +
    contact, the tangential anchors' springs included) never rises above its start (no
    external work), they end piled (no pair of bodies closer than d / 2) and nothing diverges.
    Each block sits over the pockets of the one below (offset a / 2): offsets of 0.3 a put the
    particles on the bumps' flanks, tilted 27 deg, where mu = 0.5 (26.6 deg) lets them slide
    off and the soft stack topples, as Coulomb friction should."""
    bodies = "".join(block(3, 0.2, (0.05 * (i % 2), 0.3 * i, 0.05 * (i % 2))) for i in range(4))
    sim = make(integrator, bodies, FLOOR + COLLIDE)
    e0 = sim.energy()["total"]
    worst = -math.inf
    sl = body_slices(sim)
    closest = math.inf
    for _ in range(50):
        sim.step(4)
        worst = max(worst, sim.energy()["total"] - e0)
        x = np.asarray(sim.positions, np.float64)
        for i in range(4):
            for j in range(i + 1, 4):
                closest = min(closest, min_separation(x, sl[i], sl[j]))
    assert not sim.events
    assert worst <= 1e-6 * abs(e0) + 1e-6
    assert closest >= D / 2
    tops = [np.asarray(sim.positions)[s, 1].min() for s in sl]
    assert tops == sorted(tops)  # still piled in order


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_press_squeezes_a_block_into_the_floor(integrator):
    """A box moving down at 0.2 m/s from t = 0.2 s to 0.9 s presses a 0.4 m block resting on the
    floor to 0.26 m: no particle inside the box or below the floor at any frame's end, and the
    block is squashed under it (its top within one substep's travel of the box's bottom)."""
    extra = FLOOR + (
        '[[obstacles]]\nshape = "box"\ncentre = [0.2, 0.6, 0.2]\n'
        "half_extents = [0.5, 0.1, 0.5]\nvelocity = [0.0, -0.2, 0.0]\nstart = 0.2\nstop = 0.9\n"
    )
    sim = make(integrator, block(5, 0.4, (0, 0.0, 0)), extra)
    worst = math.inf
    for _ in range(50):
        sim.step(2)
        worst = min(worst, float(sim.obstacle_distance().min()))
        assert np.asarray(sim.positions)[:, 1].min() >= -1e-9
    assert not sim.events
    assert worst >= -1e-9
    top = float(np.asarray(sim.positions)[:, 1].max())
    assert top == pytest.approx(0.6 - 0.1 - 0.2 * 0.7, abs=0.01)


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_collision_during_a_cut(integrator):
    """Half of the upper block is cut away while it falls onto the lower one: the remaining
    particles still land on it (never within d / 2), the dead ones take no part."""
    sim = make(integrator, block(4, 0.3, (0, 0, 0)) + block(4, 0.3, (A / 2, 0.5, A / 2)),
               FLOOR + COLLIDE)  # fmt: skip
    s0, s1 = body_slices(sim)
    sim.step(15)
    upper = np.arange(s1.start, s1.stop)
    sim.cut(upper[: upper.size // 2])
    closest = math.inf
    for _ in range(40):
        sim.step(3)
        x = np.asarray(sim.positions, np.float64)
        live = np.flatnonzero(sim.model.alive[s1]) + s1.start
        closest = min(
            closest, float(np.sqrt(((x[s0][:, None] - x[live][None]) ** 2).sum(-1)).min())
        )
    assert not sim.events
    assert closest >= D / 2


# -- the scene format --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("[effects.collisions]\nradius = -1\n", "effects.collisions.radius: must be >= 0"),
        ("[effects.collisions]\nsticky = true\n", "effects.collisions.sticky: unknown key"),
        ('[[obstacles]]\nshape = "cone"\n', "obstacles[0].shape: must be one of"),
        ('[[obstacles]]\nshape = "sphere"\ncentre = [0, 0, 0]\n', "obstacles[0].radius: missing"),
        ('[[obstacles]]\nshape = "plane"\npoint = [0, 0, 0]\nnormal = [0, 0, 0]\n',
         "obstacles[0].normal: must be a non-zero vector"),
        ('[[obstacles]]\nshape = "box"\ncentre = [0, 0, 0]\nhalf_extents = [1, 1, 1]\n'
         "start = 2.0\nstop = 1.0\n", "obstacles[0].stop: must be after start"),
    ],
)  # fmt: skip
def test_scene_errors_name_the_key(extra, message):
    text = HEAD.format(integrator="rk4") + extra + block(3, 0.2, (0, 0, 0))
    with pytest.raises(UserError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_scene(tomllib.loads(text), where="s.toml")


def test_mesh_obstacle_signed_distance(tmp_path):
    """The bundled sphere mesh as an obstacle: the grid's signed distance matches the sphere's
    within two grid cells (mesh facets + trilinear interpolation), with the right sign."""
    extra = '[[obstacles]]\nshape = "mesh"\nmesh = "sphere"\nsize = 0.5\noffset = [0, 0, 0]\n'
    sim = make("semi-implicit-euler", block(3, 0.2, (0, 1.0, 0)), extra)
    obs = sim._arrays.obstacles
    lo, hi = obs.table[0, 0:3], obs.table[0, 0:3] + (obs.table[0, 3:6] - 1) * obs.table[0, 6]
    centre, radius = (lo + hi) / 2, 0.25
    rng = np.random.default_rng(0)
    pts = centre + rng.uniform(-0.3, 0.3, (2000, 3))
    r = np.linalg.norm(pts - centre, axis=1)
    near = np.abs(r - radius) < 2 * obs.table[0, 6]
    got = obs.signed_distance(pts[near])
    inside_grid = got < 1e29  # beyond the grid (outside the mesh's box): no contact
    assert (r[near][~inside_grid] > radius).all()
    np.testing.assert_allclose(got[inside_grid], r[near][inside_grid] - radius,
                               atol=2 * obs.table[0, 6])  # fmt: skip
    assert (obs.signed_distance(pts[r < 0.2]) < 0).all()
    assert (obs.signed_distance(pts[r > 0.3]) > 0).all()


def test_contact_term_interface():
    sim = make("rk4", block(3, 0.2, (0, 0, 0)) + block(3, 0.2, (0, 0.15, 0)), COLLIDE)
    term = sim._arrays.terms[0]
    assert isinstance(term, ContactTerm)
    assert term.distance == pytest.approx(D)
    assert sim.energy()["contact"] > 0  # overlapping at the start: penalty energy counted


def test_mesh_grid_matches_exact_point_triangle_distances():
    """The torus (4096 faces) as an obstacle: within one grid cell of the surface (where the 8
    nodes of a lookup all lie in the exact band) the grid's |phi| is the exact point-triangle
    distance to 0.1 cell, and points moved
    1.5 cells along the outward vertex normal are outside (phi > 0), inward inside (phi < 0)."""
    from softbody_server.assets import resolve_mesh
    from softbody_server.collision_scene import build_obstacles, parse_collisions
    from softbody_server.geometry.mesh import load_mesh
    from softbody_server.physics.obstacles import nearest_triangle_distance

    _, specs = parse_collisions({"obstacles": [{"shape": "mesh", "mesh": "torus", "size": 0.5}]})
    obs = build_obstacles(specs)
    hg = obs.table[0, 6]
    mesh = load_mesh(resolve_mesh("torus"))
    v = mesh.vertices * 0.5
    rng = np.random.default_rng(0)
    pts = v[rng.integers(0, len(v), 2000)] + rng.normal(0, 2 * hg, (2000, 3))
    exact = np.empty(len(pts))
    nearest_triangle_distance(v, mesh.faces.astype(np.int64), pts, exact)
    got = obs.signed_distance(pts)
    near = (got < 1e29) & (exact < hg)
    assert near.sum() > 300
    assert np.abs(np.abs(got[near]) - exact[near]).max() < 0.1 * hg
    idx = rng.integers(0, len(v), 500)
    n = mesh.normals[idx]
    assert (obs.signed_distance(v[idx] + 1.5 * hg * n) > 0).all()
    assert (obs.signed_distance(v[idx] - 1.5 * hg * n) < 0).all()


@pytest.mark.parametrize(
    ("name", "contacts", "obstacles"),
    [("pile", True, False), ("drape", False, True), ("press", False, True), ("fold", True, False)],
)
def test_bundled_collision_scenes_load_and_step(name, contacts, obstacles):
    from softbody_server.scene import load_scene

    sim = Simulator(load_scene(name))
    assert any(t.kind == "contacts" for t in sim._arrays.terms) == contacts
    assert (sim._arrays.obstacles is not None) == obstacles
    if name == "pile":
        assert len(sim.model.parts) == 4
    sim.step(10)
    assert not sim.events
    assert (sim.obstacle_distance() >= -1e-6).all()


def test_reset_forgets_the_friction_anchors():
    """Two blocks that start in contact: a reset replays the run bit for bit (the anchors of the
    first run are forgotten, not applied to the restarted state); a global force (a wind)
    keeps them."""
    bodies = block(3, 0.2, (0, 0, 0)) + block(3, 0.2, (0.02, 0.2 + 0.9 * D, 0.0))
    sim = make("semi-implicit-euler", bodies, FLOOR + COLLIDE)
    sim.step(30)
    first = np.array(sim.positions)
    term = next(t for t in sim._arrays.terms if t.kind == "contacts")
    assert term._anchors[0][2].sum() > 0  # resting contacts hold anchors
    sim.set_global_force(np.zeros(3))
    assert term._anchors[0][2].sum() > 0
    sim.reset()
    assert term._anchors[0][2].sum() == 0
    sim.step(30)
    np.testing.assert_array_equal(np.asarray(sim.positions), first)
