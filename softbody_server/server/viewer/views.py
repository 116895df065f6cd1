"""Each browser's own view of the one shared body: render mode, texture, "mesh with lattice".

A :class:`View` belongs to one viser client: its View and Texture controls live in that
client's GUI (``client.gui``), so one browser switching to springs or to the wood texture
changes nothing in another. While every browser shows the same, one set of nodes in the
server's scene is broadcast to all (viser serialises each update once: the cost of one view);
once they differ, each browser gets its own nodes in its own scene (``client.scene``: sent to
that browser only), at the cost of one serialisation per browser. The camera is each browser's
own already (viser). What is shared stays on the server's GUI: the model, the physics
parameters, the forces.

The colours a texture gives the mesh (sampled once per topology) and its palette split are
cached, so browsers with the same texture share one computation.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from softbody_server.runtime.frames import Frame, Topology
from softbody_server.server.viewer.nodes import BodyNodes, outputs_for
from softbody_server.server.viewer.palette import PaletteMesh, make_palette, split_by_palette

CACHE_SIZE = 8
"""(topology, texture, repeat) palette splits kept (a few textures in use at once)."""


class TextureCache:
    """Vertex colours per (topology, texture), one palette per (body, texture) (kept across
    cuts, as the mesh keeps its colours), and the palette split per topology."""

    def __init__(self) -> None:
        self.body = 0  # bumped by new_body(): a reload gets new palettes
        self._colours: OrderedDict = OrderedDict()
        self._palettes: OrderedDict = OrderedDict()
        self._parts: OrderedDict = OrderedDict()

    def new_body(self) -> None:
        self.body += 1

    @staticmethod
    def _get(table: OrderedDict, key, make):
        value = table.get(key)
        if value is None:
            value = table[key] = make()
            while len(table) > CACHE_SIZE:
                table.popitem(last=False)
        table.move_to_end(key)
        return value

    def parts(self, topo: Topology, name: str, volume: np.ndarray, repeat: float) -> PaletteMesh:
        from softbody_server.textures import sample_trilinear

        texture = (name, float(repeat), id(volume))

        def sample():
            return sample_trilinear(volume, topo.rest_vertices * repeat)

        colours = self._get(self._colours, (topo.version, *texture), sample)
        palette = self._get(
            self._palettes, (self.body, *texture), lambda: make_palette(colours, topo.faces)
        )
        return self._get(
            self._parts,
            (topo.version, id(palette)),
            lambda: split_by_palette(colours, topo.faces, palette),
        )


class View:
    """One browser's view: what it shows, its scene nodes, and whether they need rebuilding.

    Args:
        client: the viser ``ClientHandle`` (``None``: the server's shared scene, for scripts
            and benchmarks without browsers).
        scene: where its nodes go (``client.scene``).
        on_drag: the node drag callback (grab and drag).
        cache: the shared :class:`TextureCache`.
    """

    def __init__(self, client, scene, *, mode: str, mesh_with_lattice: bool, texture_name: str,
                 volume: np.ndarray, repeat: float, on_drag: Callable,
                 cache: TextureCache) -> None:  # fmt: skip
        self.client = client
        self.mode = mode
        self.mesh_with_lattice = bool(mesh_with_lattice)
        self.texture_name = texture_name
        self.volume = volume
        self.repeat = float(repeat)
        self.cache = cache
        self.nodes = BodyNodes(scene, on_drag, self.mesh_parts)
        self.needs_rebuild = True
        self.controls: list = []  # its GUI controls (the panel's gate forgets them with it)

    @property
    def key(self) -> tuple:
        """What this view shows: views with equal keys can share one set of nodes."""
        return (self.mode, self.mesh_with_lattice, self.texture_name, self.repeat, id(self.volume))

    def show_like(self, other: View) -> None:
        """Show what ``other`` shows (the shared view following the browsers' common one)."""
        if other.key != self.key:
            self.mode, self.mesh_with_lattice = other.mode, other.mesh_with_lattice
            self.texture_name, self.volume, self.repeat = (
                other.texture_name,
                other.volume,
                other.repeat,
            )
            self.needs_rebuild = True

    @property
    def shown(self) -> bool:
        return bool(self.nodes.shown)

    def mesh_parts(self, topo: Topology) -> PaletteMesh:
        return self.cache.parts(topo, self.texture_name, self.volume, self.repeat)

    def ready(self, frame: Frame) -> bool:
        """Whether ``frame`` carries every output this view's nodes are made from. A frame
        published for the outputs wanted before a browser connected or switched its mode lacks
        some (the mesh): nodes built from it would show nothing until the next topology."""
        wanted = outputs_for(self.mode, frame.topology, mesh_with_lattice=self.mesh_with_lattice)
        return all(getattr(frame, name) is not None for name in wanted - {"energy"})

    def apply(self, frame: Frame, atomic) -> int | None:
        """Write ``frame`` into this view's nodes inside ``atomic()``; returns the array bytes
        handed to viser, or ``None`` when the nodes need rebuilding and ``frame`` lacks what
        they are made from (:meth:`ready`): they wait for a later frame."""
        topo = frame.topology
        if self.needs_rebuild or self.nodes.version != topo.version:
            if not self.ready(frame):
                return None
            self.nodes.remove()
            self.needs_rebuild = True
            with atomic():
                self.nodes.rebuild(frame, self.mode, mesh_with_lattice=self.mesh_with_lattice)
            self.needs_rebuild = False
            sent = (frame.positions, frame.mesh_vertices, frame.particle_stress)
            return sum(getattr(a, "nbytes", 0) for a in sent)
        self.nodes.prepare(frame)  # numpy first: viser sends nothing inside atomic()
        with atomic():
            return self.nodes.update(frame)

    def remove(self) -> None:
        """Remove its nodes (they are made again when it is next applied)."""
        self.nodes.remove()
        self.needs_rebuild = True
