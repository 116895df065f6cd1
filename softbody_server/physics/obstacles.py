"""Static and moving colliders (``[[obstacles]]``, issue 10): the floor's rule against any shape.

Each obstacle has a signed distance ``phi(x, t)`` (negative inside) with outward normal
``n = grad phi``: analytic for ``plane`` / ``sphere`` / ``box`` (rotation quaternion
``[w, x, y, z]``) / ``capsule``; a ``mesh`` through a signed distance grid made once at load
(:func:`mesh_distance_grid`: exact point-triangle distances in a narrow band around the surface,
the sign from the voxeliser's inside test, trilinear lookup). A moving obstacle translates with
``velocity`` between the simulated times ``start`` and ``stop``.

After every substep each movable particle with ``phi < 0`` is projected as the floor projects
(``kernels.contact.project_floor``): pushed out along ``n`` onto the surface, its normal velocity
relative to the obstacle removed (no restitution), and Coulomb friction on the relative
tangential velocity: it drops by ``mu`` times the normal velocity change, to zero at most (stick),
and the position follows the changed tangential velocity over the substep (as the fused floor
recomputes ``x = x0 + h v``). Verlet's previous position encodes the new velocity.

Tunnelling: a particle is caught only if its centre ends a substep inside; the simulator bounds
the substep so that no particle moves more than ``CFL`` of :attr:`ObstacleSet.thickness` (half
the thinnest obstacle's thickness) per substep (:meth:`Simulator.substep_count`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from softbody_server.physics.obstacle_mesh import (  # noqa: F401  (re-exported)
    MESH_BAND,
    mesh_distance_grid,
    nearest_triangle_distance,
)

PLANE, SPHERE, BOX, CAPSULE, MESH = range(5)
SHAPES = {"plane": PLANE, "sphere": SPHERE, "box": BOX, "capsule": CAPSULE, "mesh": MESH}
# row layout of the obstacle table (float64)
R_C = 0  # centre / plane point / capsule a / mesh grid origin (3)
R_U = 3  # plane normal / capsule b / box half extents / mesh grid shape (3)
R_RAD = 6  # sphere / capsule radius; mesh grid spacing
R_ROT = 7  # box rotation matrix, row-major world-from-local (9)
R_VEL = 16  # velocity (3)
R_START, R_STOP, R_MU, R_MESH0 = 19, 20, 21, 22  # moving window [s], friction, mesh data offset
R_COUNT = 23


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of a quaternion ``[w, x, y, z]`` (normalised here)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


@njit(inline="always")
def _shift(row, t):
    """Displacement [m] of a moving obstacle at time ``t`` and its velocity now."""
    t0 = row[R_START]
    t1 = row[R_STOP]
    tt = min(max(t, t0), t1)
    moving = t0 <= t < t1
    dt = tt - t0
    vx = row[R_VEL]
    vy = row[R_VEL + 1]
    vz = row[R_VEL + 2]
    if moving:
        return vx * dt, vy * dt, vz * dt, vx, vy, vz
    return vx * dt, vy * dt, vz * dt, 0.0, 0.0, 0.0


@njit(inline="always")
def _trilinear(data, o, nx, ny, nz, gx, gy, gz):
    """Value and gradient (grid units) of the trilinear interpolant at grid point (gx, gy, gz)."""
    i = min(max(int(math.floor(gx)), 0), nx - 2)
    j = min(max(int(math.floor(gy)), 0), ny - 2)
    k = min(max(int(math.floor(gz)), 0), nz - 2)
    fx = gx - i
    fy = gy - j
    fz = gz - k
    s = ny * nz
    b = o + i * s + j * nz + k
    c000 = data[b]
    c001 = data[b + 1]
    c010 = data[b + nz]
    c011 = data[b + nz + 1]
    c100 = data[b + s]
    c101 = data[b + s + 1]
    c110 = data[b + s + nz]
    c111 = data[b + s + nz + 1]
    c00 = c000 + (c001 - c000) * fz
    c01 = c010 + (c011 - c010) * fz
    c10 = c100 + (c101 - c100) * fz
    c11 = c110 + (c111 - c110) * fz
    c0 = c00 + (c01 - c00) * fy
    c1 = c10 + (c11 - c10) * fy
    val = c0 + (c1 - c0) * fx
    dx = c1 - c0
    d0z = (c001 - c000) + ((c011 - c010) - (c001 - c000)) * fy
    d1z = (c101 - c100) + ((c111 - c110) - (c101 - c100)) * fy
    dz = d0z + (d1z - d0z) * fx
    d0y = c01 - c00
    d1y = c11 - c10
    dy = d0y + (d1y - d0y) * fx
    return val, dx, dy, dz


@njit(inline="always")
def _distance(kind, row, data, x, y, z, t):
    """``(phi, nx, ny, nz, ux, uy, uz)``: signed distance [m], outward unit normal and the
    obstacle's velocity, at the point (x, y, z) and time t."""
    sx, sy, sz, ux, uy, uz = _shift(row, t)
    px = x - row[R_C] - sx
    py = y - row[R_C + 1] - sy
    pz = z - row[R_C + 2] - sz
    big = 1e30
    if kind == PLANE:
        nx = row[R_U]
        ny = row[R_U + 1]
        nz = row[R_U + 2]
        return px * nx + py * ny + pz * nz, nx, ny, nz, ux, uy, uz
    if kind == SPHERE or kind == CAPSULE:
        if kind == CAPSULE:
            bx = row[R_U] - row[R_C]
            by = row[R_U + 1] - row[R_C + 1]
            bz = row[R_U + 2] - row[R_C + 2]
            bb = bx * bx + by * by + bz * bz
            s = (px * bx + py * by + pz * bz) / bb if bb > 0 else 0.0
            s = min(max(s, 0.0), 1.0)
            px -= s * bx
            py -= s * by
            pz -= s * bz
        r = math.sqrt(px * px + py * py + pz * pz)
        if r == 0.0:
            return -row[R_RAD], 0.0, 1.0, 0.0, ux, uy, uz
        return r - row[R_RAD], px / r, py / r, pz / r, ux, uy, uz
    if kind == BOX:
        R = row[R_ROT : R_ROT + 9]
        # local = R^T p
        lx = R[0] * px + R[3] * py + R[6] * pz
        ly = R[1] * px + R[4] * py + R[7] * pz
        lz = R[2] * px + R[5] * py + R[8] * pz
        qx = abs(lx) - row[R_U]
        qy = abs(ly) - row[R_U + 1]
        qz = abs(lz) - row[R_U + 2]
        if qx > 0.0 or qy > 0.0 or qz > 0.0:
            ox = max(qx, 0.0)
            oy = max(qy, 0.0)
            oz = max(qz, 0.0)
            dd = math.sqrt(ox * ox + oy * oy + oz * oz)
            mx = math.copysign(ox, lx) / dd
            my = math.copysign(oy, ly) / dd
            mz = math.copysign(oz, lz) / dd
        else:
            dd = max(qx, max(qy, qz))
            mx = my = mz = 0.0
            if qx >= qy and qx >= qz:
                mx = math.copysign(1.0, lx)
            elif qy >= qz:
                my = math.copysign(1.0, ly)
            else:
                mz = math.copysign(1.0, lz)
        nx = R[0] * mx + R[1] * my + R[2] * mz
        ny = R[3] * mx + R[4] * my + R[5] * mz
        nz = R[6] * mx + R[7] * my + R[8] * mz
        return dd, nx, ny, nz, ux, uy, uz
    # MESH: trilinear lookup in the signed distance grid
    nxg = int(row[R_U])
    nyg = int(row[R_U + 1])
    nzg = int(row[R_U + 2])
    hg = row[R_RAD]
    gx = px / hg
    gy = py / hg
    gz = pz / hg
    if gx < 0 or gy < 0 or gz < 0 or gx > nxg - 1 or gy > nyg - 1 or gz > nzg - 1:
        return big, 0.0, 1.0, 0.0, ux, uy, uz
    val, dx, dy, dz = _trilinear(data, int(row[R_MESH0]), nxg, nyg, nzg, gx, gy, gz)
    g = math.sqrt(dx * dx + dy * dy + dz * dz)
    if g == 0.0:
        return val, 0.0, 1.0, 0.0, ux, uy, uz
    return val, dx / g, dy / g, dz / g, ux, uy, uz


@njit(inline="always")
def _respond(X, V, Xp, p, phi, nx, ny, nz, ux, uy, uz, mu, h, verlet):
    """Particle p, inside by ``phi < 0`` along the outward normal n of an obstacle moving at u:
    the contact rule of the module docstring (``Xp``, with ``verlet``, follows)."""
    X[0, p] -= phi * nx
    X[1, p] -= phi * ny
    X[2, p] -= phi * nz
    # velocity relative to the obstacle
    wx = V[0, p] - ux
    wy = V[1, p] - uy
    wz = V[2, p] - uz
    wn = wx * nx + wy * ny + wz * nz
    if wn < 0.0:
        tx = wx - wn * nx
        ty = wy - wn * ny
        tz = wz - wn * nz
        wt = math.sqrt(tx * tx + ty * ty + tz * tz)
        dwt = mu * (-wn)
        sc = (wt - dwt) / wt if wt > dwt else 0.0
        # removed normal part, reduced tangential part; the position follows the
        # tangential change over the substep (stick: no creep)
        cx = (sc - 1.0) * tx
        cy = (sc - 1.0) * ty
        cz = (sc - 1.0) * tz
        V[0, p] = ux + sc * tx
        V[1, p] = uy + sc * ty
        V[2, p] = uz + sc * tz
        X[0, p] += h * cx
        X[1, p] += h * cy
        X[2, p] += h * cz
    if verlet:  # (a later obstacle that touches p writes it again: the last one's stays)
        for a in range(3):
            Xp[a, p] = X[a, p] - h * V[a, p]


def _kind_loop(kind: int):
    """The projection loop over the particles for one obstacle of shape ``kind`` (a constant
    here: the compiled loop holds only that shape's distance; with every shape's branches in
    one loop a sphere cost 35 ns a particle, 5x this loop).

    A mesh first skips a particle outside its grid, or in a cell whose 8 corner values are all
    >= 0 (``cells[c0 + cell]`` = 0): the trilinear value there is >= 0 too (each lerp of two
    values >= 0 by a weight in [0, 1] rounds to >= 0), so it is not inside. The cell is the one
    :func:`_distance` interpolates in (the same arithmetic). One byte a particle instead of the
    8 corners and the gradient: a 10^3 block on a 98^3 grid, 3.2 instead of 37 us (written out
    in the loop: the same test in an inlined helper with two returns cost 12 us). A sphere
    skips a particle outside its ball grown by 1e-9 of the radius (no sqrt)."""

    @njit(inline="always")
    def loop(row, data, cells, c0, X, V, Xp, frozen, t, h, verlet):
        n = 0
        mu = row[R_MU]
        # the mesh grid's constants in locals (the loop's stores to X could alias ``row``)
        sx, sy, sz = _shift(row, t)[:3]
        ox, oy, oz, hg = row[R_C], row[R_C + 1], row[R_C + 2], row[R_RAD]
        gnx, gny, gnz = int(row[R_U]), int(row[R_U + 1]), int(row[R_U + 2])
        reach2 = (row[R_RAD] * (1.0 + 1e-9)) ** 2  # (a sphere's)
        for p in range(X.shape[1]):
            if frozen[p]:
                continue
            if kind == MESH:
                gx = (X[0, p] - ox - sx) / hg
                gy = (X[1, p] - oy - sy) / hg
                gz = (X[2, p] - oz - sz) / hg
                if not (0 <= gx <= gnx - 1 and 0 <= gy <= gny - 1 and 0 <= gz <= gnz - 1):
                    continue
                i = min(max(int(math.floor(gx)), 0), gnx - 2)
                j = min(max(int(math.floor(gy)), 0), gny - 2)
                k = min(max(int(math.floor(gz)), 0), gnz - 2)
                if cells[c0 + (i * (gny - 1) + j) * (gnz - 1) + k] == 0:
                    continue
            if kind == SPHERE:  # outside its ball grown by a rounding margin: phi > 0
                qx = X[0, p] - ox - sx
                qy = X[1, p] - oy - sy
                qz = X[2, p] - oz - sz
                if qx * qx + qy * qy + qz * qz > reach2:
                    continue
            phi, nx, ny, nz, ux, uy, uz = _distance(kind, row, data, X[0, p], X[1, p], X[2, p], t)
            if phi < 0.0:
                n += 1
                _respond(X, V, Xp, p, phi, nx, ny, nz, ux, uy, uz, mu, h, verlet)
        return n

    return loop


_PLANE_LOOP, _SPHERE_LOOP, _BOX_LOOP, _CAPSULE_LOOP, _MESH_LOOP = (
    _kind_loop(k) for k in (PLANE, SPHERE, BOX, CAPSULE, MESH)
)


@njit(cache=True, nogil=True)
def project(X, V, Xp, frozen, kinds, table, data, cells, cell0, t, h, verlet):
    """Every obstacle's contact rule on the positions/velocities at the end of a substep of ``h``
    ending at time ``t`` (see the module docstring), obstacle by obstacle in table order (each
    particle meets them in that order, as a loop over particles would). ``cells``, ``cell0``:
    the mesh obstacles' cell flags (:func:`mesh_cell_flags`) and each obstacle's offset in them.
    Returns the number of contacts."""
    n_contacts = 0
    for o in range(kinds.shape[0]):
        kind = kinds[o]
        row = table[o]
        c0 = cell0[o]
        if kind == PLANE:
            n_contacts += _PLANE_LOOP(row, data, cells, c0, X, V, Xp, frozen, t, h, verlet)
        elif kind == SPHERE:
            n_contacts += _SPHERE_LOOP(row, data, cells, c0, X, V, Xp, frozen, t, h, verlet)
        elif kind == BOX:
            n_contacts += _BOX_LOOP(row, data, cells, c0, X, V, Xp, frozen, t, h, verlet)
        elif kind == CAPSULE:
            n_contacts += _CAPSULE_LOOP(row, data, cells, c0, X, V, Xp, frozen, t, h, verlet)
        else:
            n_contacts += _MESH_LOOP(row, data, cells, c0, X, V, Xp, frozen, t, h, verlet)
    return n_contacts


def mesh_cell_flags(kinds, table, data) -> tuple[np.ndarray, np.ndarray]:
    """``(cells uint8, cell0 int64)``: for each mesh obstacle o, ``cells[cell0[o] + cell]`` = 1
    when some corner of the grid cell has a value < 0 (cells numbered as the nodes, z fastest),
    else 0; the other obstacles' ``cell0`` is 0."""
    flags, cell0, n = [np.zeros(1, np.uint8)], np.zeros(len(kinds), np.int64), 1
    for o, (kind, row) in enumerate(zip(kinds, table, strict=True)):
        if kind != MESH:
            continue
        shape = tuple(int(v) for v in row[R_U : R_U + 3])
        o0 = int(row[R_MESH0])
        v = data[o0 : o0 + shape[0] * shape[1] * shape[2]].reshape(shape) < 0.0
        neg = np.zeros(tuple(s - 1 for s in shape), bool)
        for di in (0, 1):
            for dj in (0, 1):
                for dk in (0, 1):
                    neg |= v[di : shape[0] - 1 + di, dj : shape[1] - 1 + dj, dk : shape[2] - 1 + dk]
        cell0[o] = n
        flags.append(neg.astype(np.uint8).ravel())
        n += neg.size
    return np.concatenate(flags), cell0


@njit(cache=True, nogil=True)
def distances(P, kinds, table, data, t, out):
    """``out (N,)``: the smallest signed distance of each point ``P (N, 3)`` to the obstacles."""
    for i in range(P.shape[0]):
        best = 1e30
        for o in range(kinds.shape[0]):
            phi = _distance(kinds[o], table[o], data, P[i, 0], P[i, 1], P[i, 2], t)[0]
            best = min(best, phi)
        out[i] = best


class ObstacleSet:
    """The compiled obstacles of a scene (:attr:`solvers.base.StepArrays.obstacles`)."""

    def __init__(self, kinds, table, data, thickness: float, specs=(), meshes=None):
        self.kinds = np.ascontiguousarray(kinds, np.int64)
        self.table = np.ascontiguousarray(table, np.float64)
        self.data = np.ascontiguousarray(data, np.float64) if len(data) else np.zeros(1)
        self.thickness = float(thickness)  # [m] smallest half-thickness (tunnelling bound)
        self.specs = list(specs)
        self.cells, self.cell0 = mesh_cell_flags(self.kinds, self.table, self.data)
        # {obstacle index: (vertices (N, 3), faces (M, 3))} of the mesh obstacles (drawing)
        self.meshes = dict(meshes or {})
        self.time = 0.0  # [s] simulated time of the state the next substep starts from
        self.last_contacts = 0
        self._surface = None

    def project(self, X, V, Xp, frozen, h: float, verlet: bool) -> None:
        self.time += h
        t = X.dtype.type
        self.last_contacts = project(X, V, Xp, frozen, self.kinds, self.table, self.data,
                                     self.cells, self.cell0, self.time, t(h), verlet)  # fmt: skip

    def signed_distance(self, points, t: float | None = None) -> np.ndarray:
        """``(N,)`` smallest signed distance [m] of ``points (N, 3)`` at time t (default: now)."""
        pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        out = np.empty(pts.shape[0])
        distances(pts, self.kinds, self.table, self.data, self.time if t is None else t, out)
        return out

    def max_speed(self) -> float:
        v = self.table[:, R_VEL : R_VEL + 3]
        return float(np.linalg.norm(v, axis=1).max()) if len(v) else 0.0

    def offsets(self, t: float) -> np.ndarray:
        """``(K, 3) float32``: each obstacle's displacement [m] at time ``t`` from its pose at
        t = 0 (moving obstacles translate; the viewers add it to :meth:`surface`)."""
        out = np.zeros((len(self.kinds), 3), np.float32)
        for o, row in enumerate(self.table):
            out[o] = _shift(row, float(t))[:3]
        return out

    @property
    def moving(self) -> bool:
        """True when some obstacle has a velocity (its offsets change with time)."""
        return bool(np.any(self.table[:, R_VEL : R_VEL + 3]))

    def surface(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the viewers draw, at t = 0: ``(vertices (N, 3) float32 [m], faces (M, 3) int32,
        owner (N,) int32)``, ``owner`` the obstacle of each vertex. Analytic shapes are
        tessellated (a plane: a square of :data:`PLANE_HALF` around its point), a mesh is its
        own triangles. Made once and kept (read-only)."""
        if self._surface is None:
            vs, fs, owner, n = [], [], [], 0
            for o, (kind, row) in enumerate(zip(self.kinds, self.table, strict=True)):
                if kind == MESH:
                    v, f = self.meshes.get(o, (np.zeros((0, 3)), np.zeros((0, 3), np.int64)))
                else:
                    v, f = tessellate(int(kind), row)
                vs.append(np.asarray(v, np.float32).reshape(-1, 3))
                fs.append(np.asarray(f, np.int64).reshape(-1, 3) + n)
                owner.append(np.full(len(vs[-1]), o, np.int32))
                n += len(vs[-1])
            arrays = (
                np.concatenate(vs) if vs else np.zeros((0, 3), np.float32),
                (np.concatenate(fs) if fs else np.zeros((0, 3))).astype(np.int32),
                np.concatenate(owner) if owner else np.zeros(0, np.int32),
            )
            for a in arrays:
                a.flags.writeable = False
            self._surface = arrays
        return self._surface


# -- drawing: triangle meshes of the analytic shapes ----------------------------------------

PLANE_HALF = 3.0  # [m] half the side of the square drawn for a plane
_RINGS, _SEGMENTS = 12, 24  # a sphere's latitude rings and longitude segments when drawn


def _uv_sphere(split: bool = False):
    """Unit sphere about +z: ``(vertices, faces, upper)``, ``upper`` marking the rings with
    z >= 0; ``split`` doubles the equator ring so a capsule can move its upper half."""
    theta = np.linspace(0.0, math.pi, _RINGS + 1)
    half = _RINGS // 2
    if split:
        theta = np.concatenate([theta[: half + 1], theta[half:]])
    phi = np.linspace(0.0, 2.0 * math.pi, _SEGMENTS, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    v = np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), ct), axis=-1)
    upper = np.repeat(np.arange(len(theta)) <= half, _SEGMENTS)
    faces = []
    for i in range(len(theta) - 1):
        for j in range(_SEGMENTS):
            a = i * _SEGMENTS + j
            b = i * _SEGMENTS + (j + 1) % _SEGMENTS
            faces += [(a, a + _SEGMENTS, b), (b, a + _SEGMENTS, b + _SEGMENTS)]
    return v.reshape(-1, 3), np.array(faces, np.int64), upper


def _frame_of(axis) -> np.ndarray:
    """A rotation taking +z to the unit vector ``axis`` (columns: two normals and the axis)."""
    z = np.asarray(axis, np.float64)
    z = z / np.linalg.norm(z)
    t = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(t, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def tessellate(kind: int, row) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (N, 3), faces (M, 3))`` of an analytic obstacle (a table row) at t = 0,
    faces wound outward."""
    c = np.asarray(row[R_C : R_C + 3], np.float64)
    u = np.asarray(row[R_U : R_U + 3], np.float64)
    if kind == PLANE:
        R = _frame_of(u)
        s = PLANE_HALF
        corners = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], np.float64)
        return c + corners @ R.T, np.array([[0, 1, 2], [0, 2, 3]])
    if kind == SPHERE:
        v, f, _ = _uv_sphere()
        return c + row[R_RAD] * v, f
    if kind == CAPSULE:
        v, f, upper = _uv_sphere(split=True)
        axis = u - c
        length = float(np.linalg.norm(axis))
        R = _frame_of(axis if length > 0 else (0.0, 0.0, 1.0))
        w = (row[R_RAD] * v) @ R.T + c
        # the upper hemisphere (about +axis) sits on b, the lower one on a
        w[upper] += axis
        return w, f
    if kind == BOX:
        R = np.asarray(row[R_ROT : R_ROT + 9], np.float64).reshape(3, 3)
        local = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], float)
        faces = np.array([
            [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
            [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],
        ])  # fmt: skip
        return c + (local * u) @ R.T, faces
    raise ValueError(f"no tessellation for obstacle kind {kind}")
