"""Hard cases for every integrator: nothing non-finite is ever published, energy is never
created, damped bodies come back to their rest shape, and the stability guard engages.

Every case steps a real :class:`Simulator` frame by frame through :class:`Tracker`, which after
each frame checks

- positions and velocities (what a viewer would receive) are finite and no watchdog event fired;
- ``E(t) <= E(0) + W(t) + tol``: total energy (kinetic + spring + gravity) never exceeds the
  initial energy plus the work of the external forces (``W += F · Δx`` per frame, exact for a
  force held constant over the frame; a live parameter jump or a cut re-bases ``E(0)`` by the
  energy it adds or removes). ``tol`` is derived from the step: semi-implicit Euler and Verlet
  conserve a shadow energy that differs from ``E`` by at most ``(ω_max h / 2) E_scale``
  (``ω_max`` of the rest lattice, ``h`` the substep); RK4 and backward Euler are dissipative
  for every stable step, so they get only a round-off / solver-tolerance allowance.

Lattices are small and runs short (the file must stay well under 3 minutes on 2 busy cores);
numba runs on one thread here (the bodies are far below the parallel threshold).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from softbody_server.errors import UserError
from softbody_server.params import INTEGRATORS
from softbody_server.physics import Simulator
from softbody_server.physics.simulator import MAX_DT
from softbody_server.scene import BodySpec, Effects, Floor, Material, Scene, Selector
from softbody_server.study import theory

EXPLICIT = tuple(i for i in INTEGRATORS if i in theory.EXPLICIT)
G_MAX = 20.0  # [m/s^2] the largest gravity the viewers' slider offers
SHAPE_TOL = 0.01  # rest-shape error allowed after damped recovery, fraction of body size


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    import numba

    old = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(old)


def make_sim(
    integrator,
    shape=(4, 4, 4),
    *,
    spacing=0.1,
    k=1.0e3,
    m=1.0e-2,
    b=0.5,
    gravity=(0.0, 0.0, 0.0),
    floor=False,
    friction=0.5,
    pins=(),
    offset=(0.0, 0.0, 0.0),
    dt=0.01,
    substeps="auto",
    neighbours=26,
    drag=0.0,
) -> Simulator:
    """A block of ``shape`` particles (a real scene, built by the simulator itself)."""
    scene = Scene(
        name="hard",
        bodies=[
            BodySpec(
                block=tuple(shape),
                size=spacing * max(max(shape) - 1, 1),
                neighbours=neighbours,
                offset=offset,
            )
        ],
        material=Material(stiffness=k, damping=b, particle_mass=m),
        effects=Effects(
            gravity=tuple(gravity),
            spring_damping=b > 0,
            drag=drag,
            floor=Floor(height=0.0, friction=friction, restitution=0.0) if floor else None,
            pins=list(pins),
        ),
        integrator=integrator,
        dt=dt,
        substeps=substeps,
        precision="float64",
    )
    return Simulator(scene)


def omega_max(sim: Simulator) -> float:
    m = sim.model
    return theory.omega_max(
        m.rest_positions,
        m.springs,
        m.rest_length,
        sim.params.stiffness * m.stiffness_scale,
        sim.params.particle_mass,
        pinned=m.pinned | ~m.alive,
    )


def shape_error(sim: Simulator) -> float:
    """RMS distance to the rest shape after the best rigid motion (Kabsch), / body size."""
    alive = sim.alive
    rest = sim.model.rest_positions[alive]
    x = np.asarray(sim.positions, np.float64)[alive]
    a = rest - rest.mean(axis=0)
    c = x - x.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ c)
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, 1.0, d]) @ vt  # a @ rot ≈ c
    size = float(np.ptp(sim.model.rest_positions, axis=0).max())
    return float(np.sqrt(((a @ rot - c) ** 2).sum(axis=1).mean()) / size)


class Tracker:
    """Steps a simulator and checks finiteness and the energy bound after every frame."""

    def __init__(self, sim: Simulator):
        self.sim = sim
        self.e0 = sim.energy()["total"]
        self.work = 0.0
        self.omega = omega_max(sim)
        m = sim.model
        mass = sim.params.particle_mass * int(m.alive.sum())
        g = float(np.linalg.norm(sim.params.gravity))
        size = float(np.ptp(m.rest_positions, axis=0).max())
        height = float(np.asarray(sim.positions)[:, 1].max())
        e = sim.energy()
        self.scale0 = e["kinetic"] + e["spring"] + mass * g * (height + size) + 1e-12
        self.worst = -math.inf  # largest (E - E0 - W) / tol seen

    def tolerance(self) -> float:
        scale = self.scale0 + abs(self.work)
        sim = self.sim
        if sim.params.integrator in ("semi-implicit-euler", "verlet"):
            h = sim.params.dt / sim.substep_count()
            return scale * (0.5 * self.omega * h + 1e-9)
        return scale * 1e-2  # dissipative; allowance for round-off and the PCG tolerance

    def rebase(self, change) -> None:
        """Apply ``change()`` (a parameter jump, a cut) and count the energy it adds as work."""
        before = self.sim.energy()["total"]
        change()
        self.work += self.sim.energy()["total"] - before
        self.omega = omega_max(self.sim)

    def step(self, frames: int) -> None:
        sim = self.sim
        for _ in range(frames):
            x_before = sim.state.x.copy()
            force = sim.state.f_ext.copy()
            stats = sim.step()
            assert not stats.events, [str(e) for e in stats.events]
            assert not sim.paused
            assert np.isfinite(sim.positions).all() and np.isfinite(sim.velocities).all()
            self.work += float(np.sum(force * (sim.state.x - x_before)))
            gain = sim.energy()["total"] - self.e0 - self.work
            tol = self.tolerance()
            self.worst = max(self.worst, gain / tol)
            assert gain <= tol, (
                f"t={sim.time:.3f}s: energy created {gain:.3g} J > tolerance {tol:.3g} J "
                f"({sim.params.integrator}, dt={sim.params.dt}, substeps={sim.substep_count()})"
            )

    def settle(self, seconds: float) -> None:
        self.step(int(round(seconds / self.sim.params.dt)))


# -- stiffness, step, force, mass --------------------------------------------------------------


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_stiff_springs_at_10ms(integrator):
    """k = 1e5 N/m, m = 1 g, dt = 10 ms (the largest allowed), released from a 5 % stretch."""
    sim = make_sim(integrator, (3, 3, 3), k=1.0e5, m=1.0e-3, b=0.2, dt=MAX_DT)
    if integrator in EXPLICIT:
        # theory says one 10 ms step is unstable by far: the guard must substep below the bound
        bound = theory.stability_bound(integrator, omega_max(sim))
        assert MAX_DT > 50 * bound
        assert sim.params.dt / sim.substep_count() <= bound
        assert sim.describe()["substeps"] == sim.substep_count()  # and it says so
    sim.state.x[0] *= 1.05
    sim.mark_good()
    tr = Tracker(sim)
    tr.step(14)
    stats = sim.step()
    assert stats.substeps == sim.substep_count() and stats.steps == stats.substeps
    tr.step(1)
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", EXPLICIT)
def test_guard_reports_an_unstable_fixed_step(integrator):
    """Fixed substeps = 1 above 2/ω_max: the watchdog restores, pauses and says why."""
    sim = make_sim(integrator, (3, 3, 3), k=1.0e5, m=1.0e-3, b=0.0, dt=MAX_DT, substeps=1)
    assert MAX_DT > theory.stability_bound(integrator, omega_max(sim))
    sim.state.x[0] *= 1.01
    sim.mark_good()
    for _ in range(200):
        stats = sim.step()
        assert np.isfinite(sim.positions).all() and np.isfinite(sim.velocities).all()
        if sim.paused:
            break
    assert sim.paused and sim.events, "an unstable explicit step ran on silently"
    text = str(sim.events[-1])
    assert "dt=0.01" in text and ("NaN" in text or "diverged" in text), text
    assert stats.paused


def test_largest_dt_is_the_cap():
    sim = make_sim("semi-implicit-euler", (2, 2, 2))
    sim.set_params(dt=MAX_DT)
    with pytest.raises(UserError, match="dt"):
        sim.set_params(dt=MAX_DT * 1.0001)
    with pytest.raises(UserError, match="dt"):
        sim.set_params(dt=float("nan"))


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_1000N_on_one_particle(integrator):
    """A 1000 N pull on one corner for 50 ms, then released: finite, no energy made, recovers."""
    sim = make_sim(integrator, (4, 4, 4), k=1.0e4, m=1.0e-2, b=2.0)
    tr = Tracker(sim)
    sim.set_local_force([0], (1000.0, 0.0, 0.0))
    tr.step(5)
    sim.clear_local_force()
    assert tr.work > 10.0  # the force really did work on the body
    tr.settle(1.0)
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_tiny_masses(integrator):
    """Particles of 1e-5 kg dropped on the floor under gravity."""
    sim = make_sim(
        integrator, (3, 3, 3), k=100.0, m=1.0e-5, b=2e-3, gravity=(0, -9.81, 0), floor=True,
        offset=(0.0, 0.1, 0.0),
    )  # fmt: skip
    tr = Tracker(sim)
    tr.settle(0.4)
    assert sim.positions[:, 1].min() >= -1e-9
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_live_stiffness_jump_x100(integrator):
    """k jumps ×100 in one step while the block is deformed and moving."""
    sim = make_sim(integrator, (3, 3, 3), k=1.0e3, m=1.0e-2, b=0.5)
    sim.state.x[1] *= 1.1
    sim.mark_good()
    tr = Tracker(sim)
    tr.step(3)
    sub_before = sim.substep_count()
    tr.rebase(lambda: sim.set_params(stiffness=1.0e5, damping=5.0))
    if integrator in EXPLICIT:
        assert sim.substep_count() >= 9 * sub_before  # the guard follows k live
    tr.step(30)
    assert shape_error(sim) < SHAPE_TOL


# -- topology --------------------------------------------------------------------------------


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_cut_half_the_lattice_mid_run(integrator):
    sim = make_sim(integrator, (6, 3, 3), gravity=(0, -9.81, 0), floor=True, offset=(0, 0.2, 0))
    tr = Tracker(sim)
    tr.step(20)
    rest = sim.model.rest_positions
    half = np.nonzero(rest[:, 0] < rest[:, 0].mean())[0]
    tr.rebase(lambda: sim.cut(half))
    assert int(sim.alive.sum()) == rest.shape[0] - half.size
    tr.settle(0.6)
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_one_cell_thick_sheet(integrator):
    """A 5×1×5-cell sheet (2 particles thick) dropped flat on the floor."""
    sim = make_sim(integrator, (6, 2, 6), gravity=(0, -9.81, 0), floor=True, offset=(0, 0.3, 0))
    tr = Tracker(sim)
    tr.settle(0.8)
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_single_isolated_cell(integrator):
    """One cube of 8 particles dropped on the floor."""
    sim = make_sim(integrator, (2, 2, 2), gravity=(0, -9.81, 0), floor=True, offset=(0, 0.3, 0))
    tr = Tracker(sim)
    tr.settle(0.8)
    assert sim.positions[:, 1].min() >= -1e-9
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_particles_left_dangling_by_a_cut(integrator):
    """A hanging block cut so that one particle holds the bottom layer and others fly free."""
    sim = make_sim(
        integrator, (4, 5, 4), gravity=(0, -9.81, 0), floor=True, offset=(0, 0.5, 0),
        pins=[Selector(above=0.5 + 0.4 - 1e-6)],
    )  # fmt: skip
    tr = Tracker(sim)
    tr.step(10)
    rest = sim.model.rest_positions
    layer = np.nonzero(np.isclose(rest[:, 1], 0.5 + 0.1))[0]  # the second layer from the bottom
    keep = layer[0]
    tr.rebase(lambda: sim.cut(layer[layer != keep]))
    springs = sim.model.springs
    bottom = np.nonzero(np.isclose(rest[:, 1], 0.5))[0]
    degree = np.bincount(springs.ravel(), minlength=rest.shape[0])
    assert (degree[bottom] > 0).any()  # still hanging from the kept particle ...
    tr.settle(0.8)  # ... while the freed parts fall onto the floor
    assert sim.positions[:, 1].min() >= -1e-9


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_crushed_flat_and_released(integrator):
    """Every particle squashed to 5 % of its height, then released (no gravity)."""
    sim = make_sim(integrator, (4, 4, 4), k=2.0e3, b=1.0)
    y = sim.state.x[1]
    y[...] = y.min() + 0.05 * (y - y.min())
    sim.state.x_prev[...] = sim.state.x
    sim.mark_good()
    tr = Tracker(sim)
    tr.settle(1.0)
    assert shape_error(sim) < SHAPE_TOL


# -- contact ---------------------------------------------------------------------------------


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_dropped_from_height_at_maximum_gravity(integrator):
    """2 m drop at g = 20 m/s² (≈ 9 m/s at impact) onto the floor."""
    sim = make_sim(
        integrator, (4, 4, 4), k=2.0e3, b=1.0, gravity=(0, -G_MAX, 0), floor=True,
        offset=(0, 2.0, 0),
    )  # fmt: skip
    if integrator == "verlet":
        # Verlet's friction f per substep is a global damping with terminal speed ≈ g h / f
        # (≈ 1 m/s here with f = 0.01): a smaller f lets it reach the 9 m/s impact
        sim.set_params(verlet_friction=0.001)
    tr = Tracker(sim)
    tr.settle(1.2)
    assert sim.positions[:, 1].min() >= -1e-9
    assert float(np.asarray(sim.positions)[:, 1].max()) < 0.5  # it landed
    # resting under 2 g: the bottom layer's strain is m g H / (2.7 k h^2) ≈ 0.1 %
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_pinned_and_stretched_hard(integrator):
    """Top layer pinned; the bottom layer pulled down hard (≈ 40 % strain), then released."""
    sim = make_sim(integrator, (3, 6, 3), k=1.0e3, b=0.5, pins=[Selector(above=0.5 - 1e-6)])
    rest = sim.model.rest_positions
    bottom = np.nonzero(rest[:, 1] < 1e-6)[0]
    tr = Tracker(sim)
    sim.set_local_force(bottom, (0.0, -60.0, 0.0))
    tr.step(30)
    stretch = float(rest[bottom, 1].mean() - np.asarray(sim.positions)[bottom, 1].mean())
    assert stretch > 0.1  # really stretched (the bar is 0.5 m long)
    sim.clear_local_force()
    tr.settle(1.0)
    x = np.asarray(sim.positions)
    assert np.sqrt(((x - rest) ** 2).sum(axis=1).mean()) < SHAPE_TOL * 0.5


@pytest.mark.parametrize("integrator", INTEGRATORS)
@pytest.mark.parametrize(
    ("friction", "push"),
    [(0.0, 5.0), (0.3, 5.0), (0.5, 2.0)],
    ids=["frictionless", "sliding", "sticking"],
)
def test_floor_friction_is_coulomb(integrator, friction, push):
    """A resting cell pushed along the floor: x = ½ max(0, a − μ g) t² (closed form)."""
    g = 9.81
    sim = make_sim(
        integrator, (2, 2, 2), k=2.0e3, b=1.0, gravity=(0, -g, 0), floor=True, friction=friction
    )
    if integrator == "verlet":
        sim.set_params(verlet_friction=0.0)  # no global damping: only the floor's friction
    tr = Tracker(sim)
    tr.settle(0.2)  # settle on the floor
    x0 = float(np.asarray(sim.positions)[:, 0].mean())
    sim.set_local_force(np.arange(8), (push * sim.params.particle_mass, 0.0, 0.0))
    t = 0.4
    tr.settle(t)
    moved = float(np.asarray(sim.positions)[:, 0].mean()) - x0
    expected = 0.5 * max(0.0, push - friction * g) * t * t
    # one frame of lag at the force switch and friction's O(h) start: 2 dt of motion at the end;
    # sticking: creep below 1 % of the frictionless distance
    a_eff = max(0.0, push - friction * g)
    tol = 2 * sim.params.dt * a_eff * t + 0.01 * 0.5 * push * t * t
    assert moved == pytest.approx(expected, abs=tol), (moved, expected)
