"""The browser mesh as skinned meshes: the browser embeds the mesh, each frame moves the bones.

Sending every vertex of every frame costs 12 bytes per vertex per palette part (354 KB per frame
for the default bunny). Here the mesh is skinned meshes (a palette part's chunks, below) whose
bones are the points their vertices use, with 4 weights per vertex: each cell split into 24
tetrahedra (corners, face centres, cell centre: the points are those of the trilinear map,
means of 1, 4 or 8 particles; :func:`~softbody_server.runtime.attachment.refined_weights`),
the vertex's barycentric coordinates in its tetrahedron. That is exact for any affine
deformation of a cell and about 4 times closer to the trilinear map than a split into 6
tetrahedra on the corners alone (0.08 % against 0.32 % of the body size in a hard push).
Each palette part is split on a coarse spatial grid into *chunks* (:mod:`.chunks`), one
viser skinned mesh each, all under one parent node (``/body/mesh``). Bones only translate
(identity rotations) inside it; its pose ``(R, t)`` is the body's rigid motion since the nodes
were made (a least-squares fit of the particles, :func:`rigid_fit`), so three.js shows, for
every vertex copy (a *row* of a chunk),

    v = R (v_key + sum_k w_k (b_k - b_k,key)) + t

where ``b`` are the chunk's bone positions sent (in the node's frame) and ``v_key``, ``b_key``
the chunk's bind pose of its last *key*. A frame sends the parent's pose (2 messages) and one
``SetBonePositionMessage`` per bone that moved most since it was last sent: more than the
coarsest of :data:`SEND_STEPS` (fractions of the tolerance) that keeps the shown mesh within
the tolerance (every moved bone when none does): a body that swings or rotates sends few
bones. Positions are rounded to a power of two (:func:`quantum`, 1/4096 of the body's size or
finer), so the messages' float64 numbers carry few mantissa bits and compress well in viser's
zstd framing.

The server computes exactly what the browser will show (the formula above, from the quantised
bones) and compares it with the full-precision mesh (the physics's trilinear embedding). When a
vertex would be off by more than :data:`KEY_TOLERANCE` of the body's size, or a normal by more
than :data:`NORMAL_TOLERANCE_DEG` (bones that only translate keep the key's normals), or the
bones would take more than :data:`BONE_BUDGET` messages, an ordinary frame keys every chunk:
their vertices are re-sent as the new bind pose with the bones' bind positions where the
browser's bones already are (binary arrays only, no bone message), each bone keeping its offset
from its point until the next key. The first frame with a click's push (:meth:`~SkinnedMeshNodes.
boost_after`) is planned per chunk instead: the cells under the click deform past what the
4-weight skinning shows (~0.45 % of the size for the default click on the default bunny), so
that frame used to re-send the whole mesh (353 KB on the wire, 140 ms on a 20 Mbit/s link);
now it keys only the chunks that need it (and those whose vertex copies would be more than
:data:`SEAM_TOLERANCE` from a keyed neighbour's) and moves the other chunks' bones (121 KB).
So what the user sees stays within the tolerance of the full mesh, and a body that moves
rigidly or deforms smoothly costs only its node pose and a few bones.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from softbody_server.runtime.attachment import point_positions, refined_weights
from softbody_server.runtime.frames import Frame, Topology
from softbody_server.server.viewer.chunks import (
    choose_bones,
    chunk_max,
    seam_chunks,
    split_chunks,
)
from softbody_server.server.viewer.chunks import norm2 as _norm2
from softbody_server.server.viewer.grab_hull import GrabHull
from softbody_server.server.viewer.palette import part_style
from softbody_server.server.viewer.render_nodes import RenderNodes

#: Largest distance between a vertex as shown and the full-precision mesh, as a fraction of the
#: body's size (the longest side of its rest bounding box), before a key frame.
KEY_TOLERANCE = 8e-4
#: Largest distance between two copies of a vertex as shown (in two chunks keyed at different
#: frames), as a fraction of the body's size, before the chunks are keyed: a crack between
#: chunks at most this wide (0.25 px of a body 600 px tall).
SEAM_TOLERANCE = KEY_TOLERANCE / 2
#: [bytes] a bone message's estimated share of the wire (msgpack, zstd): a chunk whose bone
#: messages would cost more than its key's arrays (12 bytes a row and a bone) is keyed instead.
MESSAGE_BYTES = 24
#: A frame whose keyed chunks hold more than this fraction of the key bytes of all chunks
#: keys them all (a wobbling body's frame): its bones would cost messages for little.
KEY_ALL = 0.6
#: Largest angle [degrees] between a normal as shown (the key frame's) and the full mesh's.
NORMAL_TOLERANCE_DEG = 20.0
#: Bone messages one frame may take (each costs the server ~3 us to queue and ~5 us per browser
#: to send); a frame that needs more is a key frame (binary arrays: bytes, not CPU).
BONE_BUDGET = 600
#: ... except in the first frame stepped with a new click's push, planned chunk by chunk (the
#: module docstring): the chunks away from the dent go as bones, up to this many messages
#: (~11 bytes each on the wire), so the push shows as soon as possible (issue 14's
#: click-to-frame)
CLICK_BONE_BUDGET = 6000
#: ... and so are the frames after it, up to this many in all, until one keys a chunk (the dent
#: shows): a push applied just before a frame moves little in it (one physics step of two)
CLICK_FRAMES = 3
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
    """The deformed mesh as skinned chunks of the palette parts (see the module docstring)."""

    outputs = frozenset({"positions", "mesh"})

    def __init__(self, scene, on_drag, parts: Callable, *, opacity, grid: int | None = None):
        super().__init__(scene, on_drag)
        self._parts_of = parts
        self.opacity = opacity
        self.grid = grid
        #: frames with a key (some chunk re-sent), and chunks re-sent over all frames
        self.key_frames = 0
        self.chunk_keys = 0
        #: frames with chunks keyed because of each cause
        self.key_causes = {"positions": 0, "budget": 0, "normals": 0, "bytes": 0, "seams": 0}
        self.bone_messages = 0
        #: [m] the worst distance of a vertex shown through its bones from the full mesh
        self.max_error = 0.0
        self.chunk_handles: list = []
        self._queue = getattr(scene, "_queue_scene_message", None)
        #: [s] simulated time of a click's push (:meth:`boost_after`); None: no pending click
        self._boost_after: float | None = None

    def boost_after(self, sim_time: float) -> None:
        """The first frame later than ``sim_time`` [s] (the push applied) may take
        :data:`CLICK_BONE_BUDGET` bone messages before chunks are keyed for the budget."""
        self._boost_after = float(sim_time)
        self._boost_frames = 0

    # ------------------------------------------------------------------------------ create
    def create(self, frame: Frame) -> None:
        topo: Topology = frame.topology
        if frame.mesh_vertices is None or not len(topo.faces) or topo.attachment is None:
            return
        rest = np.asarray(topo.rest_vertices, np.float64)
        self.size = float(np.ptp(rest, axis=0).max()) if len(rest) else 1.0
        self.q = quantum(self.size)
        self.tolerance = KEY_TOLERANCE * self.size
        self.seam = SEAM_TOLERANCE * self.size
        self.min_cos = math.cos(math.radians(NORMAL_TOLERANCE_DEG))
        self.groups, particles, w = refined_weights(topo.attachment)
        self.alive = np.asarray(topo.alive, bool)
        parts = self._parts_of(topo)
        self.layout = lay = split_chunks(
            parts.vertex_ids, parts.faces, rest, particles, w, len(self.groups), self.grid
        )
        self.key_bytes = 12 * (np.diff(lay.row_start) + np.diff(lay.slot_start))  # per chunk
        self.pose = (np.eye(3), np.zeros(3))
        self.reference = np.asarray(frame.positions, np.float64)[self.alive]
        true = self._true(frame, self.pose)
        self.sent, self.key_bones = true.copy(), true.copy()
        self.offset = np.zeros_like(true)
        local, normals = self._local_mesh(frame, self.pose)
        self.key_normals = normals()
        self.anchor = local - lay.skin @ self.key_bones  # shown = anchor + skin @ bones
        self.key_local = local.copy()  # (R, 3) the rows at their last key (node frame)
        self.shown = local.copy()  # (R, 3) the rows as the browser shows them (node frame)
        #: every chunk keyed at the same frame since (copies of a vertex show alike)
        self.synced = True
        self.frame_node = self.scene.add_frame("/body/mesh", show_axes=False)
        identity = np.array([1.0, 0.0, 0.0, 0.0])
        for c, faces in enumerate(lay.faces):
            rows, slots = lay.rows(c), lay.slots(c)
            n = slots.stop - slots.start
            # viser takes the 4 largest of a dense (V, B) weight matrix: the others are -inf so
            # that a negative weight (a vertex outside its cell) is among the 4 it keeps
            dense = np.full((rows.stop - rows.start, n), -np.inf, np.float32)
            np.put_along_axis(dense, lay.row_slots[rows] - slots.start, w[lay.row_vertex[rows]],
                              axis=1)  # fmt: skip
            handle = self.scene.add_mesh_skinned(
                f"/body/mesh/{c}",
                local[rows].astype(np.float32),
                faces,
                bone_wxyzs=np.tile(identity, (n, 1)),
                bone_positions=self.key_bones[slots],
                skin_weights=dense,
                **part_style(parts.palette[lay.part[c]], self.opacity),
            )
            self.chunk_handles.append(handle)  # not draggable: the hull is (:mod:`.grab_hull`)
        self.handles = [*self.chunk_handles, self.frame_node]  # children removed first
        self._bones_of = [h.bones for h in self.chunk_handles]
        self._row_slices = [lay.rows(c) for c in range(len(lay))]
        self._slot_slices = [lay.slots(c) for c in range(len(lay))]
        self.hull = GrabHull(self.scene, self.on_drag, topo.cells, self.alive,
                             frame.positions, topo.cell_size)  # fmt: skip

    def _quantised(self, positions: np.ndarray) -> np.ndarray:
        return np.rint(np.asarray(positions, np.float64) / self.q) * self.q

    def _true(self, frame: Frame, pose) -> np.ndarray:
        """``(S, 3)``: each slot's point in the node's frame, ``R^T (x - t)``, quantised."""
        r, t = pose
        points = point_positions(self.groups, np.asarray(frame.positions, np.float64))
        return self._quantised((points - t) @ r)[self.layout.slot_point]

    def _local_mesh(self, frame: Frame, pose) -> tuple[np.ndarray, Callable[[], np.ndarray]]:
        """``(R, 3)`` each row's full-precision vertex in the node's frame, and a function
        giving its normal there (computed when asked)."""
        r, t = pose
        rows = self.layout.row_vertex
        vertices = np.take((np.asarray(frame.mesh_vertices, np.float64) - t) @ r, rows, axis=0)
        cache = []

        def normals() -> np.ndarray:
            if not cache:
                cache.append(np.take(np.asarray(frame.mesh_normals, np.float64) @ r, rows, axis=0))
            return cache[0]

        return vertices, normals

    # ------------------------------------------------------------------------------ update
    def shown_rows(self, bones: np.ndarray | None = None, pose=None) -> np.ndarray:
        """``(R, 3) float64``: every chunk row (a vertex copy, the layout's ``row_vertex``) as
        the browser shows it for slot bone positions ``bones`` and node pose ``pose = (R, t)``
        (default: those last sent)."""
        r, t = self.pose if pose is None else pose
        if bones is None and self.shown is None:
            self.shown = self.anchor + self.layout.skin @ self.sent
        local = self.shown if bones is None else self.anchor + self.layout.skin @ bones
        return local @ r.T + t

    def _plan(self, frame: Frame):
        """``(keyed (C,) mask, bones (S, 3), true (S, 3), pose, local, normals, shown)``: the node
        pose, the chunks to re-send (a key) and the bones to send to the others.

        An ordinary frame is planned as a whole (:meth:`_plan_all`): every chunk keyed, or
        none. The first frame with a click's push (:meth:`boost_after`) keys only the chunks
        that need it (:meth:`_plan_chunks`)."""
        click = self._boost_after is not None and frame.sim_time > self._boost_after
        if click:
            self._boost_frames += 1
            if self._boost_frames >= CLICK_FRAMES:
                self._boost_after = None
        p = np.asarray(frame.positions, np.float64)
        pose = rigid_fit(self.reference, p[self.alive])
        true = self._true(frame, pose)
        local, normals = self._local_mesh(frame, pose)
        target = true + self.offset
        plan = self._plan_chunks if click else self._plan_all
        keyed, bones, shown, error = plan(target, local, normals)
        if click and keyed.any():  # the dent shows: the frames after it are ordinary
            self._boost_after = None
        if keyed.all():
            bones, shown = self.sent.copy(), local
        else:
            self.max_error = max(self.max_error, error)
        return keyed, bones, true, pose, local, normals, shown

    def _plan_all(self, target, local, normals):
        """An ordinary frame: the bones that moved most, as few as the tolerance allows (the
        coarsest of :data:`SEND_STEPS` for the whole mesh, so copies of a point move alike), or
        a key of every chunk when no step shows the mesh within the tolerances, when the bones
        take more than :data:`BONE_BUDGET` messages, or when, after a click's frame keyed some
        chunks only, two copies of a vertex would be more than :data:`SEAM_TOLERANCE` apart."""
        lay = self.layout
        every = np.ones(len(lay), bool)
        tol2 = self.tolerance**2
        if self.synced:  # every copy of a point moved alike since the key: one of each will do
            n = len(self.groups)
            target_x, sent_x = np.zeros((n, 3)), np.zeros((n, 3))  # moves since the key
            target_x[lay.slot_point] = target - self.key_bones
            sent_x[lay.slot_point] = self.sent - self.key_bones
            vertex = lay.vertex_row
            anchor_x, local_x, skin = self.key_local[vertex], local[vertex], lay.vertex_skin
        else:
            target_x, sent_x, anchor_x, local_x, skin = (
                target,
                self.sent,
                self.anchor,
                local,
                lay.skin,
            )
        moves = _norm2(target_x - sent_x)

        def trial(step):  # the bones that moved more than step * tolerance, what they show
            bones = np.where((moves > (step * self.tolerance) ** 2)[:, None], target_x, sent_x)
            shown = anchor_x + skin @ bones
            return bones, shown, _norm2(shown - local_x).max(initial=0.0)

        bones, shown, error = trial(SEND_STEPS[0])  # the fewest bones (a body moving rigidly)
        if error <= tol2:
            pass
        elif trial(0.0)[2] > tol2:  # every moved bone: else no step will do
            self.key_causes["positions"] += 1
            return every, target, local, 0.0
        else:
            for step in (*SEND_STEPS[1:], 0.0):
                bones, shown, error = trial(step)
                if error <= tol2:
                    break
        error = math.sqrt(error)
        if self.synced:  # the rows as shown: computed when asked (:meth:`shown_rows`)
            bones, shown = self.key_bones + bones[lay.slot_point], None
        if int((bones != self.sent).any(axis=1).sum()) > BONE_BUDGET:
            self.key_causes["budget"] += 1
            return every, bones, shown, error
        if np.einsum("rd,rd->r", self.key_normals, normals()).min(initial=1.0) < self.min_cos:
            self.key_causes["normals"] += 1
            return every, bones, shown, error
        if not self.synced and seam_chunks(lay, ~every, shown, local, self.seam).any():
            self.key_causes["seams"] += 1
            return every, bones, shown, error
        return ~every, bones, shown, error

    def _plan_chunks(self, target, local, normals):
        """A click's first frame: per chunk, the bones that moved most (the coarsest of
        :data:`SEND_STEPS` that shows it within the tolerance), and keys of the chunks whose
        bones cannot show them within the tolerances, whose bone messages would cost more
        bytes than their key (:data:`MESSAGE_BYTES`), beyond :data:`CLICK_BONE_BUDGET`
        messages (the chunks with most messages per key byte first), or with a copy of a
        vertex more than :data:`SEAM_TOLERANCE` from another copy; every chunk when those
        hold more than :data:`KEY_ALL` of the key bytes."""
        lay = self.layout
        bones, shown, keyed = choose_bones(
            lay, self.anchor, self.sent, target, local, [t * self.tolerance for t in SEND_STEPS]
        )
        self._cause("positions", keyed)
        count = np.bincount(lay.slot_chunk[(bones != self.sent).any(axis=1)], minlength=len(lay))
        costly = ~keyed & (MESSAGE_BYTES * count > self.key_bytes)
        self._cause("bytes", costly)
        keyed |= costly
        dots = np.einsum("rd,rd->r", self.key_normals, normals())
        bent = ~keyed & (chunk_max(-dots, lay.row_start) > -self.min_cos)
        self._cause("normals", bent)
        keyed |= bent
        over = np.zeros(len(lay), bool)
        left = int(count[~keyed].sum()) - CLICK_BONE_BUDGET
        if left > 0:  # the chunks with most messages per byte of their key
            order = np.argsort(-(count / np.maximum(self.key_bytes, 1)) - keyed)
            take = np.cumsum(count[order]) - count[order] < left
            over[order[take & ~keyed[order]]] = True
        self._cause("budget", over)
        keyed |= over
        seams = seam_chunks(lay, keyed, shown, local, self.seam)
        self._cause("seams", seams)
        keyed |= seams
        if self.key_bytes[keyed].sum() > KEY_ALL * self.key_bytes.sum():
            keyed[:] = True  # most of the mesh: all of it, and no bone message
        rows, slots = keyed[lay.row_chunk], keyed[lay.slot_chunk]
        shown[rows], bones[slots] = local[rows], self.sent[slots]
        free = ~rows
        error = math.sqrt(_norm2(shown[free] - local[free]).max(initial=0.0))
        return keyed, bones, shown, error

    def _cause(self, name: str, chunks: np.ndarray) -> None:
        if chunks.any():
            self.key_causes[name] += 1

    def prepare(self, frame: Frame) -> None:
        """The numpy part of :meth:`update` (the chunks to key, the bones to send), done
        outside viser's ``atomic()`` block: while that block is open viser sends nobody
        anything."""
        self._prepared = None
        if self.handles and frame.positions is not None and frame.mesh_vertices is not None:
            self._prepared = (frame, *self._plan(frame))

    def update(self, frame: Frame) -> int:
        prepared = getattr(self, "_prepared", None)
        if prepared is None or prepared[0] is not frame:
            self.prepare(frame)
            prepared = self._prepared
        self._prepared = None
        if prepared is None:
            return 0
        _, keyed, bones, true, self.pose, local, normals, self.shown = prepared
        r, t = self.pose
        self.hull.update((np.asarray(frame.positions, np.float64) - t) @ r, self._queue)
        changed = (bones != self.sent).any(axis=1)
        self.sent = bones
        self._send_pose()
        nbytes = self._send_bones(bones, changed)
        if keyed.any():
            nbytes += self._key(keyed, true, local, normals)
        return nbytes

    def _key(self, keyed: np.ndarray, true, local, normals) -> int:
        """Re-send the ``keyed`` chunks as a new bind pose: their bones' bind positions where
        the browser has them (no bone message), the vertices that make them show the
        full-precision mesh (``local``), and each bone's offset from its point (``true``),
        which later targets keep so that a stale bone's offset never shows. Returns the bytes
        of the arrays."""
        from viser._messages import SceneNodeUpdateMessage

        lay = self.layout
        moved = np.zeros(len(lay), bool)  # chunks whose bones' bind positions change
        if keyed.all():  # a whole key (a wobbling body's frames): no masks
            moved[lay.slot_chunk[(self.key_bones != self.sent).any(axis=1)]] = True
            self.key_bones, self.offset = self.sent.copy(), self.sent - true
            self.key_normals, self.anchor = normals(), local - lay.skin @ self.sent
            self.key_local = local
        else:
            rows = np.flatnonzero(keyed[lay.row_chunk])
            slots = np.flatnonzero(keyed[lay.slot_chunk])
            moved[lay.slot_chunk[slots[(self.key_bones[slots] != self.sent[slots]).any(1)]]] = True
            self.key_bones[slots] = self.sent[slots]
            self.offset[slots] = self.sent[slots] - true[slots]
            self.key_normals[rows] = normals()[rows]
            self.anchor[rows] = local[rows] - (lay.skin @ self.key_bones)[rows]
            self.key_local[rows] = local[rows]
        self.synced = bool(keyed.all()) or (self.synced and not keyed.any())
        self.key_frames += 1
        vertices, binds = local.astype(np.float32), self.key_bones.astype(np.float32)
        nbytes = 0
        moved = moved.tolist()
        for c in np.flatnonzero(keyed).tolist():  # fresh arrays, never written again
            handle, v = self.chunk_handles[c], vertices[self._row_slices[c]]
            updates = {"vertices": v}
            nbytes += v.nbytes
            if moved[c]:
                updates["bone_positions"] = b = binds[self._slot_slices[c]]
                nbytes += b.nbytes
            self.chunk_keys += 1
            if self._queue is None:
                for name, value in updates.items():
                    setattr(handle, name, value)
                continue
            props = handle._impl.props  # what the handle shows is what was sent
            for name, value in updates.items():
                setattr(props, name, value)
            self._queue(SceneNodeUpdateMessage(handle.name, updates))
        return nbytes

    def _send_pose(self) -> None:
        """The chunks' parent node pose (and the hull's), sent in every frame even when
        unchanged (the setters skip unchanged values): a browser's frame clock."""
        from viser._messages import SetOrientationMessage, SetPositionMessage

        r, t = self.pose
        wxyz, position = _wxyz(r), tuple(float(x) for x in t)
        for handle in [self.frame_node, *self.hull.all_handles()[:1]]:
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
        self.chunk_handles = []

    def _send_bones(self, bones: np.ndarray, changed: np.ndarray) -> int:
        """One ``SetBonePositionMessage`` per changed slot (a bone of a chunk); returns the
        bytes of their numbers (3 float64 each, before viser's compression)."""
        from viser._messages import SetBonePositionMessage

        lay = self.layout
        moved = np.flatnonzero(changed)
        if not len(moved):
            return 0
        chunks = lay.slot_chunk[moved]
        local = (moved - lay.slot_start[chunks]).tolist()
        values = bones[moved].tolist()
        names = [h.name for h in self.chunk_handles]
        for c, k, value in zip(chunks.tolist(), local, values, strict=True):
            bone = self._bones_of[c][k]
            if self._queue is not None:  # viser's own queue: 3 us a bone, its setter 25 us
                self._queue(SetBonePositionMessage(names[c], k, tuple(value)))
                bone._impl.position[:] = value  # the handle shows what was sent
            else:
                bone.position = value
        self.bone_messages += len(moved)
        return 24 * len(moved)
