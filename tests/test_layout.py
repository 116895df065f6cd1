"""The constant-offset runs of ``physics.layout``: they cover every spring exactly once, read only
particle indices, and the kernels that use them agree with a neighbour-table gather and with the
contiguous block path to float32 rounding (bit for bit where the CPU's vector and scalar 1/sqrt
agree)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numba import njit

from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.layout import (
    GLANES,
    GROUP,
    build_group_runs,
    build_runs,
    cut_group_runs,
    padded_fill,
)
from softbody_server.physics.simulator import Simulator
from softbody_server.scene import default_scene


def _mesh(name: str, resolution: int, neighbours: int) -> Simulator:
    return Simulator(default_scene(name, resolution=resolution, neighbours=neighbours))


@pytest.mark.parametrize("neighbours", [6, 18, 26])
@pytest.mark.parametrize("mesh", ["bunny", "torus", "sphere"])
def test_group_runs_cover_every_spring_once(mesh, neighbours):
    m = _mesh(mesh, 12, neighbours).model
    nbr, groups = m.slot_neighbour, m.slot_groups
    K, P = nbr.shape
    G = len(groups)
    members = groups[groups >= 0]
    assert sorted(members.tolist()) == list(range(K))  # every slot in exactly one group
    assert G == -(-K // GROUP)  # no group needed beyond the fewest
    BL = kn.BLOCK
    covered = np.zeros((K, P), np.int32)
    for blk in range(-(-P // BL)):
        s, n = blk * BL, min(BL, P - blk * BL)
        for g in range(G):
            for row in m.runs[m.run_ptr[blk * G + g] : m.run_ptr[blk * G + g + 1]]:
                c0, length, first, end, *offs = (int(v) for v in row)
                assert 0 <= c0 <= first < end <= c0 + length <= n  # the loop covers the run
                if length != end - first:
                    assert length % GLANES == 0  # widened to whole vectors
                read = np.arange(s + c0, s + c0 + length)
                p = np.arange(s + first, s + end)
                starts_or_ends = np.zeros(2, bool)
                for k, o in zip(groups[g], offs, strict=True):
                    assert read[0] + o >= 0 and read[-1] + o < P  # every read is a particle
                    if k < 0:
                        continue
                    has = nbr[k, p] != p
                    starts_or_ends |= has[[0, -1]]
                    assert (nbr[k, p[has]] == p[has] + o).all()  # the member's one offset
                    covered[k, p[has]] += 1
                assert starts_or_ends.all()  # a run starts and ends on a spring
    springs = nbr != np.arange(P)
    assert (covered[springs] == 1).all() and (covered[~springs] == 0).all()
    R = m.run_ptr[-1]
    assert m.runs.shape[1] == 4 + GROUP and R <= len(m.runs)
    assert (m.runs[:R, 1] % GLANES == 0).mean() > 0.95  # almost no run has a scalar rest


def test_slot_groups_read_one_neighbouring_row():
    """26 neighbours, rows along z: the eight (dx, dy) triples, then the pair along the row."""
    m = Simulator(default_scene("cube", resolution=8)).model
    dirs, groups = m.slot_directions, m.slot_groups
    assert groups.shape == (9, GROUP) and (groups[8] == [4, 5, -1]).all()
    for g in groups[:8]:
        d = dirs[g]
        assert (d[:, :2] == d[0, :2]).all() and sorted(d[:, 2]) == [-1, 0, 1]


def test_group_runs_of_a_full_block_are_whole_blocks():
    m = Simulator(default_scene("cube", resolution=12)).model
    G = len(m.slot_groups)
    per_pair = np.diff(m.run_ptr).reshape(-1, G)
    assert np.median(per_pair) == 1  # most (block, group) pairs are one run
    assert m.run_ptr[-1] < 2 * per_pair.size


def test_group_runs_of_a_hand_made_table():
    # two slots in one group, blocks of 8: slot 0 offsets +2 +2 . +2 -1 -1 . +3 | . . .; slot 1
    # has a spring at +1 on particle 1 and 5 only
    nbr = np.array([[2, 3, 2, 5, 3, 4, 6, 10, 8, 9, 10], [0, 2, 2, 3, 4, 6, 6, 7, 8, 9, 10]],
                   np.int32)  # fmt: skip
    groups = np.array([[0, 1, -1]], np.int32)
    ptr, runs = build_group_runs(nbr, groups, 8, lanes=8)
    assert ptr.tolist() == [0, 3, 3]
    # (loop start, loop length, first, end, offsets): particle 4 breaks slot 0's offset; the
    # second run along the block cannot widen (it would leave the block or read before particle
    # 0); the runs are stored in the order 0, 2, 1 (even runs along the block, then odd ones)
    assert runs.tolist() == [[0, 8, 0, 4, 2, 1, 0], [0, 8, 7, 8, 3, 0, 0], [4, 2, 4, 6, -1, 1, 0]]


def test_runs_of_a_hand_made_table():
    # one slot, blocks of 8: offsets +2 +2 (none) +2 -1 -1 (none) +3 | three without springs
    nbr = np.array([[2, 3, 2, 5, 3, 4, 6, 10, 8, 9, 10]], np.int32)
    ptr, runs = build_runs(nbr, np.zeros((2, 1), np.uint8), 8, lanes=8)
    assert ptr.tolist() == [0, 3, 3]
    # (loop start, loop length, offset, first, end): the first run widens forward to 8 lanes,
    # the second cannot widen (it would leave the block or read before particle 0), the third
    # widens backward
    assert runs.tolist() == [[0, 8, 2, 0, 4], [4, 2, -1, 4, 6], [0, 8, 3, 7, 8]]
    ptr, runs = build_runs(nbr, np.zeros((2, 1), np.uint8), 8, lanes=1)
    assert runs.tolist() == [[0, 4, 2, 0, 4], [4, 2, -1, 4, 6], [7, 1, 3, 7, 8]]


def test_padded_fill():
    assert padded_fill(np.argwhere(np.ones((3, 4, 5)))) == 1.0
    assert padded_fill(np.array([[0, 0, 0], [1, 1, 1]])) == 0.25


# the former gather loop (neighbour table, self = no spring), same arithmetic as the kernels
@njit(fastmath=True, error_model="numpy")
def _gather_forces(X, V, nbr, slot_rest, k, b, F):
    K, P = nbr.shape
    one = X.dtype.type(1)
    tiny = X.dtype.type(1e-30)
    for p in range(P):
        fx = X.dtype.type(0)
        fy = X.dtype.type(0)
        fz = X.dtype.type(0)
        for kk in range(K):
            j = nbr[kk, p]
            dx = X[0, j] - X[0, p]
            dy = X[1, j] - X[1, p]
            dz = X[2, j] - X[2, p]
            inv_l = one / np.sqrt(max(dx * dx + dy * dy + dz * dz, tiny))
            fs = k * (one - slot_rest[kk] * inv_l)
            dvx = V[0, j] - V[0, p]
            dvy = V[1, j] - V[1, p]
            dvz = V[2, j] - V[2, p]
            fs += b * (dvx * dx + dvy * dy + dvz * dz) * inv_l * inv_l
            fx += fs * dx
            fy += fs * dy
            fz += fs * dz
        F[0, p] = fx
        F[1, p] = fy
        F[2, p] = fz


def _term_scale(X, V, nbr, slot_rest, k, b):
    """Per component, the sum over the particle's springs of |term| + k |d| [N] (float64):
    the magnitude that float32 rounding of the force sum scales with."""
    X = X.astype(np.float64)
    V = V.astype(np.float64)
    S = np.zeros_like(X)
    own = np.arange(X.shape[1])
    for kk in range(nbr.shape[0]):
        j = nbr[kk]
        d = X[:, j] - X
        length = np.sqrt(np.maximum((d * d).sum(0), 1e-30))
        fs = k * (1 - slot_rest[kk] / length) + b * ((V[:, j] - V) * d).sum(0) / length**2
        fs[j == own] = 0.0
        S += np.abs(fs * d) + k * np.abs(d)
    return S


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("neighbours", [6, 18, 26])
@pytest.mark.parametrize("mesh", ["bunny", "sphere", "torus"])
def test_run_forces_equal_a_gather_to_rounding(mesh, neighbours, parallel):
    sim = _mesh(mesh, 14, neighbours)
    m, s = sim.model, sim.state
    rng = np.random.default_rng(3)
    X = (s.x + rng.normal(0, 0.002, s.x.shape)).astype(m.dtype)
    V = rng.normal(0, 0.05, s.x.shape).astype(m.dtype)
    c = sim._arrays.c.copy()
    c[kn.C_INV_M] = 1  # the kernel's acceleration is then the force
    ker = kn.acceleration_kernel(kn.Effects(damping=True), m.dtype.name, parallel)
    A = np.empty_like(X)
    ker(X, V, *m.topology, m.frozen, s.f_ext, c, sim._arrays.scratch, A)
    F = np.empty_like(X)
    _gather_forces(X, V, m.slot_neighbour, m.slot_rest, c[kn.C_K], c[kn.C_B], F)
    # Bit for bit on the Intel Rocket Lake this was written on; in general fastmath lets LLVM
    # compute the vectorised loops' 1/sqrt (an estimate plus a Newton step) and contractions
    # differently from the scalar gather's: on a Zen 5 EPYC 2724 of 3123 components differ, by
    # at most 0.59 eps * S, where S is the sum of the terms' magnitudes (the float32 rounding
    # scale of the sum). A wrong neighbour or a lost spring is off by a whole term.
    S = _term_scale(X, V, m.slot_neighbour, m.slot_rest, float(c[kn.C_K]), float(c[kn.C_B]))
    eps = np.finfo(np.float32).eps
    assert np.all(np.abs(A.astype(np.float64) - F) <= 4 * eps * S)


def test_the_general_loop_alone_gives_the_same_forces_as_both_loops():
    """The serial kernels take only the general spring loop (``_block_springs_general``, less to
    compile); on a bunny with a block of whole 16-lane runs (and two without) its forces equal
    those of the kernel with both loops, bit for bit."""
    sim = _mesh("bunny", 12, 26)
    m, s = sim.model, sim.state
    G = len(m.slot_groups)
    whole = [not np.any(m.runs[m.run_ptr[b * G] : m.run_ptr[b * G + G], 1] % GLANES)
             for b in range(-(-m.particle_count // kn.BLOCK))]  # fmt: skip
    assert any(whole) and not all(whole)
    assert not sim._arrays.parallel and kn.general_loop(False, None)
    rng = np.random.default_rng(5)
    X = (s.x + rng.normal(0, 0.002, s.x.shape)).astype(m.dtype)
    V = rng.normal(0, 0.05, s.x.shape).astype(m.dtype)
    out = []
    for general in (False, True):
        ker = kn.acceleration_kernel(kn.Effects(damping=True), m.dtype.name, False, general)
        A = np.empty_like(X)
        ker(X, V, *m.topology, m.frozen, s.f_ext, sim._arrays.c, sim._arrays.scratch, A)
        out.append(A)
    assert np.array_equal(out[0], out[1]) and np.abs(out[0]).max() > 0


@pytest.mark.parametrize("body", ["bunny", "block"])
def test_forces_do_not_depend_on_how_runs_are_cut(body):
    """The same runs cut into loops of 16 and of 32 lanes: the same positions after 30 frames
    with damping, gravity, floor, pins and a local force, bit for bit. Every run is widened to
    whole vectors, so each lane takes the same vectorised arithmetic wherever its loop starts:
    the result depends on the springs, not on the layout."""
    from softbody_server.physics.benchmark import block_scene, mesh_scene
    from softbody_server.scene import Effects, Floor, Selector

    out = []
    for width in (None, 16, 32):
        if body == "block":
            eff = Effects(gravity=(0, -9.81, 0), floor=Floor(height=0.55),
                          pins=[Selector(above=1.3)])  # fmt: skip
            # 10 substeps: the explicit step is stable (one substep of 10 ms at k = 500 N/m,
            # 10 g blows the block up, and a diverging run cannot be compared)
            scene = dataclasses.replace(block_scene(12, effects=eff), substeps=10)
        else:
            scene = mesh_scene("bunny", 14, volume=False)
        sim = Simulator(scene)
        m = sim.model
        if width:
            m.run_ptr, m.runs = cut_group_runs(m.run_ptr, m.runs, width)
            assert m.run_ptr[-1] > len(m.slot_groups) * -(-m.particle_count // kn.BLOCK)
        sim.set_local_force(np.arange(0, m.particle_count, 9), [0.2, 0.0, 0.1])
        sim.step(30)
        out.append(np.asarray(sim.positions).copy())
    assert np.array_equal(out[0], out[1]) and np.array_equal(out[0], out[2])
    assert np.abs(out[0] - Simulator(scene).positions).max() > 0.01  # it moved


_TABLES = ("slot_neighbour", "slot_spring", "slot_rest", "slot_rest_table", "slot_stiffness_table",
           "slot_offset", "slot_groups", "slot_bits", "run_ptr", "runs", "frozen")  # fmt: skip


@pytest.mark.parametrize("case", ["bunny", "block", "non-uniform"])
def test_a_cut_derives_the_same_tables_as_a_rebuild(case):
    """``Model.without_particles`` patches the old tables instead of rebuilding them: every
    kernel table (and the uniform flag) equals a full ``rebuild_tables`` of the cut model."""
    import dataclasses

    from softbody_server.geometry.lattice import block_lattice
    from softbody_server.physics.builder import ModelBuilder

    if case == "bunny":
        model = _mesh("bunny", 12, 26).model
    else:
        lat = block_lattice((7, 6, 5), spacing=0.05, neighbours=26)
        rest = lat.rest_length.copy()
        if case == "non-uniform":
            rest *= 1.0 + 0.1 * np.random.default_rng(1).random(rest.shape)
        b = ModelBuilder()
        b.add_particles(lat.particle_pos, lat.particle_grid, lat.springs, rest, neighbours=26)
        model = b.finalize("float32")
    assert model.uniform == (case != "non-uniform")
    rng = np.random.default_rng(0)
    for _ in range(4):  # successive cuts, each from the previous model
        idx = rng.choice(model.particle_count, size=max(1, model.particle_count // 20))
        model, removed = model.without_particles(idx)
        assert removed
        fresh = dataclasses.replace(model)
        fresh.rebuild_tables()
        assert fresh.uniform == model.uniform
        for name in _TABLES:
            a, b = getattr(model, name), getattr(fresh, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name
