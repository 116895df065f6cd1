"""The obstacle projection's mesh cell flags skip only particles that cannot be inside."""

import numpy as np

from softbody_server.physics import obstacles as ob


def _sphere_grid(n=20, hg=0.05, r=0.3):
    """A mesh-obstacle row whose signed distance grid is a sphere's (exact, not band-clamped)."""
    g = np.stack(np.meshgrid(*[np.arange(n) * hg] * 3, indexing="ij"), -1)
    data = np.concatenate([[0.0], (np.linalg.norm(g - 0.45, axis=-1) - r).ravel()])
    row = np.zeros(ob.R_COUNT)
    row[ob.R_C : ob.R_C + 3] = 0.05
    row[ob.R_U : ob.R_U + 3] = n
    row[ob.R_RAD] = hg
    row[ob.R_MESH0] = 1
    row[ob.R_MU] = 0.4
    row[ob.R_STOP] = 1e300
    return np.array([ob.MESH]), row[None], data


def test_mesh_cell_flags_skip_only_outside_cells():
    kinds, table, data = _sphere_grid()
    cells, cell0 = ob.mesh_cell_flags(kinds, table, data)
    assert 0 < cells[1:].mean() < 0.5  # the cells at and inside the surface
    rng = np.random.default_rng(3)
    for dtype in (np.float32, np.float64):
        X = rng.random((3, 5000)).astype(dtype)
        V = (rng.random((3, 5000)) - 0.5).astype(dtype)
        frozen = np.zeros(5000, np.uint8)
        out = []
        for flags in (cells, np.ones_like(cells)):  # the flags, and every cell looked up
            x, v, xp = X.copy(), V.copy(), X.copy()
            n = ob.project(x, v, xp, frozen, kinds, table, data, flags, cell0, 0.5,
                           dtype(1e-3), True)  # fmt: skip
            out.append((n, x, v, xp))
        assert out[0][0] == out[1][0] > 100
        for a, b in zip(out[0][1:], out[1][1:], strict=True):
            np.testing.assert_array_equal(a, b)
