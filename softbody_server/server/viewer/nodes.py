"""The body's viser scene nodes: one class per render mode, each creating and updating its own.

A render mode's class names the frame outputs it needs (``outputs``), ``create``\\ s its nodes
from a frame and ``update``\\ s them from later frames of the same topology (returning the array
bytes handed to viser). :class:`BodyNodes` picks the classes for the current view (a mode, plus
the translucent mesh with a lattice mode) and rebuilds on a new topology.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from softbody_server.runtime.frames import Frame, Topology
from softbody_server.server.viewer.palette import PaletteMesh, part_style
from softbody_server.server.viewer.render_nodes import RenderNodes
from softbody_server.server.viewer.skinned import SkinnedMeshNodes
from softbody_server.viz import cell_stress, cube_instances, stress_colours

CUBE_SCALE = 0.85
"""Each cell's box is drawn this fraction of its size (gaps show the lattice)."""


_BOX_VERTICES = np.array(
    [[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], np.float32
)
_BOX_FACES = np.array(
    [
        [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6],  # -z, +z
        [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],  # -y, +y
        [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],  # -x, +x
    ],
    np.uint32,
)  # fmt: skip


class MeshNodes(RenderNodes):
    """The deformed mesh, one plain mesh node per palette colour (opaque, or translucent over a
    lattice mode)."""

    outputs = frozenset({"positions", "mesh"})

    def __init__(self, scene, on_drag, parts: Callable[[Topology], PaletteMesh], *, opacity):
        super().__init__(scene, on_drag)
        self._parts_of = parts
        self.opacity = opacity
        self.parts: PaletteMesh | None = None

    def create(self, frame: Frame) -> None:
        topo = frame.topology
        if frame.mesh_vertices is None or not len(topo.faces):
            return
        self.parts = parts = self._parts_of(topo)
        for i, (ids, faces) in enumerate(zip(parts.vertex_ids, parts.faces, strict=True)):
            handle = self.scene.add_mesh_simple(
                f"/body/mesh/{i}",
                frame.mesh_vertices[ids],
                faces,
                **part_style(parts.palette[i], self.opacity),
            )
            handle.on_drag(self.on_drag)
            self.handles.append(handle)

    def update(self, frame: Frame) -> int:
        if self.parts is None or frame.mesh_vertices is None:
            return 0
        nbytes = 0
        for handle, ids in zip(self.handles, self.parts.vertex_ids, strict=True):
            v = frame.mesh_vertices[ids]
            handle.vertices = v
            nbytes += v.nbytes
        return nbytes


MESH_STREAMS: dict[str, type[RenderNodes]] = {"skinned": SkinnedMeshNodes, "plain": MeshNodes}
"""How the browser mesh is streamed: ``skinned`` (default: bones, the browser embeds;
:mod:`.skinned`) or ``plain`` (every vertex position in every frame)."""
#: The default of :class:`BodyNodes` (``$SOFTBODY_MESH_STREAM`` overrides it: benchmarks).
MESH_STREAM = os.environ.get("SOFTBODY_MESH_STREAM", "skinned")
if MESH_STREAM not in MESH_STREAMS:
    MESH_STREAM = "skinned"


class ParticleNodes(RenderNodes):
    """The alive particles as a point cloud coloured by particle stress."""

    outputs = frozenset({"positions", "particle_stress"})

    def create(self, frame: Frame) -> None:
        if frame.positions is None:
            return
        topo = frame.topology
        alive = topo.alive
        handle = self.scene.add_point_cloud(
            "/body/particles",
            frame.positions[alive],
            stress_colours(frame.particle_stress[alive]),
            point_size=max(topo.cell_size * 0.25, 0.004),
            point_shape="circle",
            precision="float32",
        )
        self.handles.append(handle)

    def update(self, frame: Frame) -> int:
        if not self.handles or frame.positions is None:
            return 0
        alive = frame.topology.alive
        node = self.handles[0]
        points = frame.positions[alive]
        colours = stress_colours(frame.particle_stress[alive])
        node.points = points
        node.colors = colours
        return points.nbytes + colours.nbytes


class SpringNodes(RenderNodes):
    """The springs as line segments coloured by spring stress."""

    outputs = frozenset({"positions", "spring_stress"})

    @staticmethod
    def _arrays(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        points = frame.positions[frame.topology.springs]
        colours = np.repeat(stress_colours(frame.spring_stress)[:, None, :], 2, axis=1)
        return points, colours

    def create(self, frame: Frame) -> None:
        if frame.positions is None:
            return
        points, colours = self._arrays(frame)
        self.handles.append(
            self.scene.add_line_segments(
                "/body/springs", points, colours, thickness=1.5, thickness_units="screen"
            )
        )

    def update(self, frame: Frame) -> int:
        if not self.handles or frame.spring_stress is None:
            return 0
        points, colours = self._arrays(frame)
        node = self.handles[0]
        node.points = points
        node.colors = colours
        return points.nbytes + colours.nbytes


class CubeNodes(RenderNodes):
    """One box per lattice cell (instanced), coloured by the mean stress of its corners."""

    outputs = frozenset({"positions", "particle_stress"})

    def create(self, frame: Frame) -> None:
        cells = frame.topology.cells
        if frame.positions is None or not len(cells):
            return
        centres, sizes = cube_instances(frame.positions, cells)
        handle = self.scene.add_batched_meshes_simple(
            "/body/cubes",
            _BOX_VERTICES,
            _BOX_FACES,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(centres), 1)),
            batched_positions=centres,
            batched_scales=CUBE_SCALE * sizes,
            batched_colors=stress_colours(cell_stress(frame.particle_stress, cells)),
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        handle.on_drag(self.on_drag)
        self.handles.append(handle)

    def update(self, frame: Frame) -> int:
        if not self.handles or frame.particle_stress is None:
            return 0
        cells = frame.topology.cells
        node = self.handles[0]
        centres, sizes = cube_instances(frame.positions, cells)
        colours = stress_colours(cell_stress(frame.particle_stress, cells))
        node.batched_positions = centres
        node.batched_scales = CUBE_SCALE * sizes
        node.batched_colors = colours
        return centres.nbytes // 2 + sizes.nbytes // 2 + colours.nbytes


LATTICE_MODES: dict[str, type[RenderNodes]] = {
    "particles": ParticleNodes,
    "springs": SpringNodes,
    "cubes": CubeNodes,
}
RENDER_MODES = ("mesh", *LATTICE_MODES)


def effective_mode(mode: str, topology: Topology | None) -> str:
    """The render mode, except that a body without a mesh shows its cubes in mesh mode."""
    if mode == "mesh" and topology is not None and len(topology.faces) == 0:
        return "cubes"
    return mode


def outputs_for(mode: str, topology: Topology | None, *, mesh_with_lattice: bool) -> set[str]:
    """The frame outputs a view needs (energy always: the stats plot)."""
    wanted = set(MeshNodes.outputs if mode == "mesh" else LATTICE_MODES[mode].outputs)
    if topology is not None and len(topology.faces) == 0:
        wanted |= CubeNodes.outputs  # no mesh: mesh mode shows the cubes
    if mode != "mesh" and mesh_with_lattice:
        wanted |= {"mesh"}
    return wanted | {"energy"}


def frame_body(server, topology: Topology) -> None:
    """Aim ``server``'s initial camera at the body's rest box and lay a floor grid under it,
    sized to the body (the browser viewer and recordings frame a body alike)."""
    rest = np.asarray(topology.rest_positions, np.float64)
    if len(rest):
        lo, hi = rest.min(axis=0), rest.max(axis=0)
        centre, extent = (lo + hi) / 2, float(max((hi - lo).max(), 0.1))
    else:
        centre, extent = np.array([0.5, 0.5, 0.5]), 1.0
    server.initial_camera.look_at = tuple(centre - [0.0, 0.1 * extent, 0.0])
    server.initial_camera.position = tuple(centre + [0.0, 0.5 * extent, 1.9 * extent])
    server.scene.add_grid(
        "/floor",
        width=4.0 * extent,
        height=4.0 * extent,
        plane="xz",
        cell_size=0.25 * extent,
        section_size=extent,
        position=(float(centre[0]), 0.0, float(centre[2])),
    )


class BodyNodes:
    """The nodes of the current view: the (translucent) mesh and one lattice mode."""

    def __init__(
        self,
        scene,
        on_drag: Callable,
        parts: Callable[[Topology], PaletteMesh],
        *,
        mesh_stream: str | None = None,
    ):
        self.scene = scene
        self.on_drag = on_drag
        self.parts = parts
        self.mesh_stream = mesh_stream or MESH_STREAM
        self.shown: list[RenderNodes] = []
        self.version = -1

    def rebuild(self, frame: Frame, mode: str, *, mesh_with_lattice: bool) -> None:
        """Remove what is shown and create the nodes of ``mode`` from ``frame``."""
        self.remove()
        mode = effective_mode(mode, frame.topology)
        if mode == "mesh" or mesh_with_lattice:
            opacity = None if mode == "mesh" else 0.35
            mesh = MESH_STREAMS[self.mesh_stream]
            if frame.topology.attachment is None:
                mesh = MeshNodes  # the skinned mesh needs the attachment
            self.shown.append(mesh(self.scene, self.on_drag, self.parts, opacity=opacity))
        if mode in LATTICE_MODES:
            self.shown.append(LATTICE_MODES[mode](self.scene, self.on_drag))
        for nodes in self.shown:
            nodes.create(frame)
        self.version = frame.topology.version

    def prepare(self, frame: Frame) -> None:
        """What may be computed before viser's ``atomic()`` block (see ``update``)."""
        for nodes in self.shown:
            if hasattr(nodes, "prepare"):
                nodes.prepare(frame)

    def update(self, frame: Frame) -> int:
        return sum(nodes.update(frame) for nodes in self.shown)

    def remove(self) -> None:
        for nodes in self.shown:
            nodes.remove()
        self.shown = []

    def handles(self) -> list:
        return [h for nodes in self.shown for h in nodes.handles]
