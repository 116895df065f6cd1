"""The browser mesh as skinned meshes: the browser embeds the mesh, each frame moves the bones.

Sending every vertex of every frame costs 12 bytes per vertex per palette part (354 KB per frame
for the default bunny). Here each palette part (:mod:`.palette`) is one viser skinned mesh whose
bones are the points its vertices use, with 4 weights per vertex: each cell split into 24
tetrahedra (corners, face centres, cell centre: the points are those of the trilinear map,
means of 1, 4 or 8 particles; :func:`~softbody_server.runtime.attachment.refined_weights`),
the vertex's barycentric coordinates in its tetrahedron. That is exact for any affine
deformation of a cell and about 4 times closer to the trilinear map than a split into 6
tetrahedra on the corners alone (0.08 % against 0.32 % of the body size in a hard push).
Bones only translate (identity rotations) inside the part's scene node, whose pose
``(R, t)`` is the body's rigid motion since the nodes were made (a least-squares fit of the
particles, :func:`rigid_fit`), so three.js shows, for every vertex,

    v = R (v_key + sum_k w_k (b_k - b_k,key)) + t

where ``b`` are the bone positions sent (in the node's frame) and ``v_key``, ``b_key`` the bind
pose of the last *key frame*. A frame sends the node poses (2 messages per part) and one
``SetBonePositionMessage`` per bone that moved most since it was last sent: more than the
coarsest of :data:`SEND_STEPS` (fractions of the tolerance) that keeps the shown mesh within
the tolerance (every moved bone when none does): a body that swings or rotates sends few
bones. Positions are rounded to a power of two (:func:`quantum`, 1/4096 of the body's size or
finer), so the messages' float64 numbers carry few mantissa bits and compress well in viser's
zstd framing.

The server computes exactly what the browser will show (the formula above, from the quantised
bones) and compares it with the full-precision mesh (the physics's trilinear embedding): when a
vertex would be off by more than :data:`KEY_TOLERANCE` of the body's size, or a normal by more
than :data:`NORMAL_TOLERANCE_DEG` (bones that only translate keep the key frame's normals), the
frame is a key frame, and so is one whose bones would take more than :data:`BONE_BUDGET`
messages: the parts' vertices are re-sent as the new bind pose with the bones' bind positions
where the browser's bones already are (binary arrays only, no bone message: the bytes of a
plain frame for little CPU), each bone keeping its offset from its point until the next key.
So what the user sees stays within the tolerance of the full mesh,
and a body that moves rigidly or deforms smoothly costs only its node poses and a few bones.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from softbody_server.runtime.attachment import point_positions, refined_weights
from softbody_server.runtime.frames import Frame, Topology
from softbody_server.server.viewer.grab_hull import GrabHull
from softbody_server.server.viewer.palette import part_style
from softbody_server.server.viewer.render_nodes import RenderNodes

#: Largest distance between a vertex as shown and the full-precision mesh, as a fraction of the
#: body's size (the longest side of its rest bounding box), before a key frame.
KEY_TOLERANCE = 8e-4
#: Largest angle [degrees] between a normal as shown (the key frame's) and the full mesh's.
NORMAL_TOLERANCE_DEG = 20.0
#: Bone messages one frame may take (each costs the server ~3 us to queue and ~5 us per browser
#: to send); a frame that needs more is a key frame (binary arrays: bytes, not CPU).
BONE_BUDGET = 600
#: ... except in the first frame stepped with a new click's push: its bones go as bone messages
#: rather than as a key frame (354 KB: 140 ms on a 20 Mbit/s link, and a geometry rebuild in
#: the browser), so the push shows as soon as possible (issue 14's click-to-frame)
CLICK_BONE_BUDGET = 6000
#: A frame sends only the bones that moved (since they were last sent) more than the first of
#: these fractions of the tolerance that keeps the shown mesh within it, coarsest first (every
#: moved bone when none does): e.g. ~580 messages instead of ~5,200 at a quarter of it for the
#: default click's first frame (each ~3-8 us of server CPU to queue, and its send); a wobbling
#: body's frames cost ~20 % less server CPU, its bytes about the same (key frames dominate:
#: ``scripts/bench_stream.py --poke``, 6 runs alternated with the quarter-tolerance rule).
SEND_STEPS = (1.0, 0.875, 0.75, 0.5, 0.25)
#: Bone positions are rounded to 2^-k of the body's size with this k (or finer).
QUANTUM_BITS = 12


def rigid_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R (3, 3), t (3,))`` minimising ``sum |R a_i + t - b_i|^2`` (Kabsch; a proper
    rotation)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


def _wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    from viser import transforms

    return tuple(float(x) for x in transforms.SO3.from_matrix(r).wxyz)


def quantum(size: float) -> float:
    """The power of two bone positions are rounded to: at most ``size / 2**QUANTUM_BITS``."""
    return 2.0 ** math.floor(math.log2(max(size, 1e-9) / 2**QUANTUM_BITS))


class SkinnedMeshNodes(RenderNodes):
    """The deformed mesh as one skinned mesh per palette colour (see the module docstring)."""

    outputs = frozenset({"positions", "mesh"})

    def __init__(self, scene, on_drag, parts: Callable, *, opacity) -> None:
        super().__init__(scene, on_drag)
        self._parts_of = parts
        self.opacity = opacity
        self.key_frames = 0
        #: key frames for positions (the bones alone off by more than the tolerance), normals
        self.key_causes = {"positions": 0, "budget": 0, "normals": 0}
        self.bone_messages = 0
        #: [m] the worst distance of a vertex shown through its bones from the full mesh
        self.max_error = 0.0
        self._queue = getattr(scene, "_queue_scene_message", None)
        #: [s] simulated time of a click's push (:meth:`boost_after`); None: no pending click
        self._boost_after: float | None = None

    def boost_after(self, sim_time: float) -> None:
        """The first frame later than ``sim_time`` [s] (the push applied) may take
        :data:`CLICK_BONE_BUDGET` bone messages instead of becoming a key frame."""
        self._boost_after = float(sim_time)

    # ------------------------------------------------------------------------------ create
    def create(self, frame: Frame) -> None:
        topo: Topology = frame.topology
        if frame.mesh_vertices is None or not len(topo.faces) or topo.attachment is None:
            return
        rest = np.asarray(topo.rest_vertices, np.float64)
        self.size = float(np.ptp(rest, axis=0).max()) if len(rest) else 1.0
        self.q = quantum(self.size)
        self.tolerance = KEY_TOLERANCE * self.size
        self.min_cos = math.cos(math.radians(NORMAL_TOLERANCE_DEG))
        self.groups, self.particles, w = refined_weights(topo.attachment)
        self.w = w.astype(np.float64)
        self.alive = np.asarray(topo.alive, bool)
        self.delta = SEND_STEPS[-1] * self.tolerance  # the finest step
        parts = self._parts_of(topo)
        self.sent = self._quantised(point_positions(self.groups, frame.positions))
        self.pose = (np.eye(3), np.zeros(3))
        self.reference = np.asarray(frame.positions, np.float64)[self.alive]
        self._key(frame, self.sent)  # offsets 0
        bones_q = self.sent
        self.bones, self.local = [], []
        identity = np.array([1.0, 0.0, 0.0, 0.0])
        for i, (ids, faces) in enumerate(zip(parts.vertex_ids, parts.faces, strict=True)):
            part_particles = self.particles[ids]
            bones = np.unique(part_particles)
            local = np.searchsorted(bones, part_particles)
            # viser takes the 4 largest of a dense (V, B) weight matrix: the others are -inf so
            # that a negative weight (a vertex outside its cell) is among the 4 it keeps
            dense = np.full((len(ids), len(bones)), -np.inf, np.float32)
            np.put_along_axis(dense, local, w[ids], axis=1)
            handle = self.scene.add_mesh_skinned(
                f"/body/mesh/{i}",
                self.key_vertices[ids].astype(np.float32),
                faces,
                bone_wxyzs=np.tile(identity, (len(bones), 1)),
                bone_positions=bones_q[bones],
                skin_weights=dense,
                **part_style(parts.palette[i], self.opacity),
            )
            self.handles.append(handle)  # not draggable: the hull is (:mod:`.grab_hull`)
            self.bones.append(bones)
            self.local.append(local)
        self.part_ids = parts.vertex_ids
        self.hull = GrabHull(self.scene, self.on_drag, topo.cells, self.alive,
                             frame.positions, topo.cell_size)  # fmt: skip
        self.multiplicity = np.zeros(len(self.groups), np.int64)  # parts using each point
        for bones in self.bones:
            self.multiplicity[bones] += 1

    def _quantised(self, positions: np.ndarray) -> np.ndarray:
        return np.rint(np.asarray(positions, np.float64) / self.q) * self.q

    def _key(self, frame: Frame, true: np.ndarray) -> None:
        """A new bind pose in the node's frame: the bones where the browser has them (no bone
        message), the vertices that make the shown mesh the full-precision one
        (``R^T (v - t)``), and each bone's offset from its point (``true``), which later
        targets keep so that a stale bone's offset never shows."""
        r, t = self.pose
        self.key_vertices = (np.asarray(frame.mesh_vertices, np.float64) - t) @ r
        self.key_normals = np.asarray(frame.mesh_normals, np.float64) @ r
        self.key_bones = self.sent.copy()
        self.offset = self.sent - true

    # ------------------------------------------------------------------------------ update
    def shown_vertices(self, bones: np.ndarray | None = None, pose=None) -> np.ndarray:
        """``(V, 3) float64``: the vertices the browser shows for bone positions ``bones`` and
        node pose ``pose = (R, t)`` (default: those last sent)."""
        b = self.sent if bones is None else bones
        r, t = self.pose if pose is None else pose
        d = (b - self.key_bones)[self.particles]  # (V, 4, 3)
        return (self.key_vertices + np.einsum("vk,vkd->vd", self.w, d)) @ r.T + t

    def _error(self, frame: Frame, bones: np.ndarray, pose) -> float:
        """The worst distance [m] of a vertex as shown from the full-precision mesh."""
        off = self.shown_vertices(bones, pose) - np.asarray(frame.mesh_vertices, np.float64)
        return math.sqrt(np.einsum("vd,vd->v", off, off).max(initial=0.0))

    def _bones_for(self, frame: Frame) -> tuple[np.ndarray | None, np.ndarray, tuple]:
        """``(bones, true, pose)``: the node pose, the points where they are in the node's
        frame (``true``), and the bone positions to send; ``bones`` is ``None`` when the frame
        must be a key frame (the bones cannot show it within the tolerances, or only in more
        than :data:`BONE_BUDGET` messages; :data:`CLICK_BONE_BUDGET` for a click's first
        frame, :meth:`boost_after`)."""
        budget = BONE_BUDGET
        if self._boost_after is not None and frame.sim_time > self._boost_after:
            budget, self._boost_after = CLICK_BONE_BUDGET, None
        p = np.asarray(frame.positions, np.float64)
        r, t = rigid_fit(self.reference, p[self.alive])
        points = point_positions(self.groups, p)
        true = self._quantised((points - t) @ r)  # R^T (x - t), in the node's frame
        target = true + self.offset
        moves = np.einsum("pd,pd->p", target - self.sent, target - self.sent)
        for step in SEND_STEPS:  # the bones that moved most, as few as the tolerance allows
            bones = np.where((moves > (step * self.tolerance) ** 2)[:, None], target, self.sent)
            error = self._error(frame, bones, (r, t))
            if error <= self.tolerance:
                break
        else:  # the small moves add up somewhere: send every moved bone
            bones = target
            error = self._error(frame, bones, (r, t))
        if error > self.tolerance:
            self.key_causes["positions"] += 1
            return None, true, (r, t)
        if self._count(bones) > budget:
            self.key_causes["budget"] += 1
            return None, true, (r, t)
        normals = np.asarray(frame.mesh_normals, np.float64)
        if np.einsum("vd,vd->v", self.key_normals @ r.T, normals).min(initial=1.0) < self.min_cos:
            self.key_causes["normals"] += 1
            return None, true, (r, t)
        self.max_error = max(self.max_error, error)
        return bones, true, (r, t)

    def _count(self, bones: np.ndarray) -> int:
        """Bone messages that sending ``bones`` takes (a point is a bone of every part using it)."""
        return int(self.multiplicity[(bones != self.sent).any(axis=1)].sum())

    def prepare(self, frame: Frame) -> None:
        """The numpy part of :meth:`update` (the bones to send, a key frame or not), done
        outside viser's ``atomic()`` block: while that block is open viser sends nobody
        anything."""
        self._prepared = None
        if self.handles and frame.positions is not None and frame.mesh_vertices is not None:
            self._prepared = (frame, *self._bones_for(frame))

    def update(self, frame: Frame) -> int:
        prepared = getattr(self, "_prepared", None)
        if prepared is None or prepared[0] is not frame:
            self.prepare(frame)
            prepared = self._prepared
        self._prepared = None
        if prepared is None:
            return 0
        _, bones, true, self.pose = prepared
        r, t = self.pose
        self.hull.update((np.asarray(frame.positions, np.float64) - t) @ r, self._queue)
        if bones is None:  # binary arrays only: the bytes of a plain frame, little CPU
            self._key(frame, true)
            self.key_frames += 1
            nbytes = 0
            for handle, ids, part in zip(self.handles, self.part_ids, self.bones, strict=True):
                vertices = self.key_vertices[ids].astype(np.float32)
                handle.vertices = vertices
                handle.bone_positions = self.key_bones[part].astype(np.float32)
                nbytes += vertices.nbytes + 12 * len(part)
            self._send_pose()
            return nbytes
        changed = (bones != self.sent).any(axis=1)
        self.sent = bones
        self._send_pose()
        return self._send_bones(bones, changed)

    def _send_pose(self) -> None:
        """Every part's node pose, sent in every frame even when unchanged (the setters skip
        unchanged values): a browser's frame clock, and 2 small messages per part."""
        from viser._messages import SetOrientationMessage, SetPositionMessage

        r, t = self.pose
        wxyz, position = _wxyz(r), tuple(float(x) for x in t)
        for handle in self.handles + self.hull.all_handles()[:1]:
            if self._queue is None:
                handle.wxyz, handle.position = wxyz, position
                continue
            self._queue(SetOrientationMessage(handle.name, wxyz))
            self._queue(SetPositionMessage(handle.name, position))
            handle._impl.wxyz[:] = wxyz  # the handle shows what was sent
            handle._impl.position[:] = position

    @property
    def drag_handles(self) -> list:
        hull = getattr(self, "hull", None)
        return hull.handles if hull is not None else []

    def remove(self) -> None:
        hull = getattr(self, "hull", None)
        if hull is not None:
            hull.remove()
        super().remove()

    def _send_bones(self, bones_q: np.ndarray, changed: np.ndarray) -> int:
        """One ``SetBonePositionMessage`` per changed bone of every part; returns the bytes of
        their numbers (3 float64 each, before viser's compression)."""
        from viser._messages import SetBonePositionMessage

        count = 0
        for handle, bones in zip(self.handles, self.bones, strict=True):
            moved = np.flatnonzero(changed[bones])
            if not len(moved):
                continue
            values = bones_q[bones[moved]].tolist()
            if self._queue is not None:  # viser's own queue: 3 us a bone, its setter 25 us
                name, handles = handle.name, handle.bones
                for k, value in zip(moved.tolist(), values, strict=True):
                    self._queue(SetBonePositionMessage(name, k, tuple(value)))
                    handles[k]._impl.position[:] = value  # the handle shows what was sent
            else:
                for k, value in zip(moved.tolist(), values, strict=True):
                    handle.bones[k].position = value
            count += len(moved)
        self.bone_messages += count
        return 24 * count
