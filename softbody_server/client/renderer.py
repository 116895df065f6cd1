"""OpenGL drawing and selection-buffer picking (compatibility profile, PyOpenGL).

The renderer draws what a :class:`~softbody_server.protocol.Topology` and the latest
:class:`~softbody_server.protocol.Frame` describe, in one of four modes:

- ``particles``: points coloured by particle stress (black at rest, red at stress ≥ 1);
- ``cubes``: the lattice cells, each shrunk to 80 % around its centre, corners coloured by
  particle stress, edges outlined (up to ``cube_outline_limit`` cells);
- ``springs``: lines coloured by spring stress;
- ``mesh``: the embedded surface mesh, Phong lighting with Gouraud shading from per-vertex
  normals (or per-pixel Phong with a GLSL 1.20 shader), modulated by a 3D volume texture
  (``glTexImage3D``, ``GL_REPEAT``, ``GL_LINEAR``) whose coordinates are the undeformed vertex
  positions.

All geometry goes through float32 vertex buffer objects (``glDrawArrays``/``glDrawElements``),
never immediate mode. Matrices come from :class:`~softbody_server.client.camera.Camera` and are
loaded with ``glLoadMatrixd`` so :meth:`Camera.project` predicts exactly where things land.

Picking (:meth:`Renderer.pick`) is the thesis's: ``glSelectBuffer``, ``glRenderMode(GL_SELECT)``,
``gluPickMatrix`` over a rectangle around the cursor, one name per particle.

Needs a current OpenGL context (made by :mod:`softbody_server.client.app`).
"""

from __future__ import annotations

import numpy as np
from OpenGL import GL, GLU

from softbody_server import protocol
from softbody_server.client.camera import Camera
from softbody_server.geometry.rays import hidden
from softbody_server.viz import stress_colours

MODES = ("particles", "cubes", "springs", "mesh")
BACKGROUND = (0.78, 0.80, 0.84, 1.0)
CUBE_SHRINK = 0.8

# quads of a cell with corners c = dx + 2 dy + 4 dz (outward winding)
_CUBE_QUADS = np.array(
    [0, 2, 6, 4, 1, 5, 7, 3, 0, 4, 5, 1, 2, 3, 7, 6, 0, 1, 3, 2, 4, 6, 7, 5], np.uint32
)
_CUBE_EDGES = np.array(
    [0, 1, 2, 3, 4, 5, 6, 7, 0, 2, 1, 3, 4, 6, 5, 7, 0, 4, 1, 5, 2, 6, 3, 7], np.uint32
)

_VERTEX_SHADER = """
#version 120
varying vec3 v_normal;
varying vec3 v_position;
void main() {
    v_normal = gl_NormalMatrix * gl_Normal;
    v_position = (gl_ModelViewMatrix * gl_Vertex).xyz;
    gl_TexCoord[0] = gl_TextureMatrix[0] * gl_MultiTexCoord0;
    gl_Position = ftransform();
}
"""

_FRAGMENT_SHADER = """
#version 120
uniform sampler3D volume;
uniform int use_texture;
varying vec3 v_normal;
varying vec3 v_position;
void main() {
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    vec3 l = normalize(gl_LightSource[0].position.xyz);
    vec3 v = normalize(-v_position);
    float diffuse = max(dot(n, l), 0.0);
    float specular = 0.0;
    if (diffuse > 0.0)
        specular = pow(max(dot(reflect(-l, n), v), 0.0), gl_FrontMaterial.shininess);
    vec3 base = use_texture == 1 ? texture3D(volume, gl_TexCoord[0].xyz).rgb
                                 : gl_FrontMaterial.diffuse.rgb;
    vec3 light = gl_LightModel.ambient.rgb + gl_LightSource[0].ambient.rgb
               + diffuse * gl_LightSource[0].diffuse.rgb;
    gl_FragColor = vec4(base * light
                        + specular * gl_LightSource[0].specular.rgb
                          * gl_FrontMaterial.specular.rgb, 1.0);
}
"""


class _Buffer:
    """One VBO (array or element buffer) that is re-filled when its data changes."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.id = int(GL.glGenBuffers(1))
        self.count = 0
        self.capacity = 0

    def upload(self, data: np.ndarray, *, usage: int = GL.GL_STREAM_DRAW) -> None:
        data = np.ascontiguousarray(data)
        GL.glBindBuffer(self.target, self.id)
        if data.nbytes > self.capacity or usage != GL.GL_STREAM_DRAW:
            GL.glBufferData(self.target, max(data.nbytes, 4), data if data.size else None, usage)
            self.capacity = data.nbytes
        elif data.nbytes:
            GL.glBufferSubData(self.target, 0, data.nbytes, data)
        GL.glBindBuffer(self.target, 0)
        self.count = data.size if self.target == GL.GL_ELEMENT_ARRAY_BUFFER else len(data)

    def delete(self) -> None:
        GL.glDeleteBuffers(1, [self.id])


class Renderer:
    """Draws a body; owns its GL objects (buffers, 3D texture, shader). One per context."""

    def __init__(self) -> None:
        self.topology: protocol.Topology | None = None
        self.texture_id: int | None = None
        self.texture_name = "none"
        self.per_pixel = False
        self.point_size = 5.0
        #: texture coordinates = undeformed positions × this (the server viewer's "Repeat")
        self.texture_repeat = 1.0
        #: cube outlines cost as much as the faces on llvmpipe: drawn up to this many cells
        self.cube_outline_limit = 3000
        self._program: int | None = None
        self._program_failed = False
        A, E = GL.GL_ARRAY_BUFFER, GL.GL_ELEMENT_ARRAY_BUFFER
        self._positions = _Buffer(A)
        self._colours = _Buffer(A)
        self._alive_index = _Buffer(E)
        self._cube_vertices = _Buffer(A)
        self._cube_colours = _Buffer(A)
        self._cube_quads = _Buffer(E)
        self._cube_edges = _Buffer(E)
        self._spring_vertices = _Buffer(A)
        self._spring_colours = _Buffer(A)
        self._mesh_vertices = _Buffer(A)
        self._mesh_normals = _Buffer(A)
        self._mesh_texcoords = _Buffer(A)
        self._mesh_faces = _Buffer(E)
        self._alive_indices = np.zeros(0, np.int32)
        self._mesh_ready = False
        self._obstacles = _ObstacleDrawing()
        GL.glClearColor(*BACKGROUND)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glShadeModel(GL.GL_SMOOTH)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        # Phong model, evaluated per vertex by the fixed pipeline (Gouraud shading)
        GL.glLightfv(GL.GL_LIGHT0, GL.GL_AMBIENT, (0.25, 0.25, 0.25, 1.0))
        GL.glLightfv(GL.GL_LIGHT0, GL.GL_DIFFUSE, (0.85, 0.85, 0.85, 1.0))
        GL.glLightfv(GL.GL_LIGHT0, GL.GL_SPECULAR, (0.5, 0.5, 0.5, 1.0))
        GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, (0.1, 0.1, 0.1, 1.0))
        GL.glLightModeli(GL.GL_LIGHT_MODEL_COLOR_CONTROL, GL.GL_SEPARATE_SPECULAR_COLOR)
        GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, GL.GL_TRUE)
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_AMBIENT, (1.0, 1.0, 1.0, 1.0))
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_DIFFUSE, (1.0, 1.0, 1.0, 1.0))
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_SPECULAR, (0.6, 0.6, 0.6, 1.0))
        GL.glMaterialf(GL.GL_FRONT_AND_BACK, GL.GL_SHININESS, 32.0)
        GL.glTexEnvi(GL.GL_TEXTURE_ENV, GL.GL_TEXTURE_ENV_MODE, GL.GL_MODULATE)

    # ------------------------------------------------------------------------------ inputs
    def set_topology(self, topology: protocol.Topology) -> None:
        """Upload what changes only with the topology (index buffers, texture coordinates)."""
        self.topology = topology
        self._alive_indices = np.flatnonzero(np.asarray(topology.alive)).astype(np.int32)
        self._alive_index.upload(self._alive_indices.astype(np.uint32), usage=GL.GL_STATIC_DRAW)
        cells = np.asarray(topology.cells)
        base = (np.arange(len(cells), dtype=np.uint32) * 8)[:, None]
        self._cube_quads.upload((base + _CUBE_QUADS).ravel(), usage=GL.GL_STATIC_DRAW)
        self._cube_edges.upload((base + _CUBE_EDGES).ravel(), usage=GL.GL_STATIC_DRAW)
        self._mesh_texcoords.upload(
            np.asarray(topology.mesh_rest, np.float32), usage=GL.GL_STATIC_DRAW
        )
        self._mesh_faces.upload(
            np.asarray(topology.faces, np.uint32).ravel(), usage=GL.GL_STATIC_DRAW
        )
        self._mesh_ready = False
        self._obstacles.set_topology(topology)

    def set_texture(self, name: str, volume: np.ndarray | None) -> None:
        """Use ``volume (n1,n2,n3,3) uint8`` indexed ``[x, y, z]`` as the mesh's 3D texture;
        ``None`` draws the mesh in plain white material."""
        self.texture_name = name
        if volume is None:
            return
        if self.texture_id is None:
            self.texture_id = int(GL.glGenTextures(1))
        GL.glBindTexture(GL.GL_TEXTURE_3D, self.texture_id)
        for param in (GL.GL_TEXTURE_WRAP_S, GL.GL_TEXTURE_WRAP_T, GL.GL_TEXTURE_WRAP_R):
            GL.glTexParameteri(GL.GL_TEXTURE_3D, param, GL.GL_REPEAT)
        GL.glTexParameteri(GL.GL_TEXTURE_3D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR)
        GL.glTexParameteri(GL.GL_TEXTURE_3D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
        # OpenGL's x (width) varies fastest: memory order [z][y][x]
        data = np.ascontiguousarray(np.asarray(volume, np.uint8).transpose(2, 1, 0, 3))
        nx, ny, nz = volume.shape[:3]
        GL.glTexImage3D(
            GL.GL_TEXTURE_3D, 0, GL.GL_RGB8, nx, ny, nz, 0, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, data
        )
        GL.glBindTexture(GL.GL_TEXTURE_3D, 0)

    @property
    def has_texture(self) -> bool:
        return self.texture_id is not None and self.texture_name != "none"

    # ------------------------------------------------------------------------------ drawing
    def _load_matrices(self, camera: Camera, width: int, height: int) -> None:
        GL.glViewport(0, 0, width, height)
        GL.glMatrixMode(GL.GL_PROJECTION)
        GL.glLoadMatrixd(camera.projection(width / max(height, 1)).T)
        GL.glMatrixMode(GL.GL_MODELVIEW)
        GL.glLoadMatrixd(camera.view().T)

    def draw(
        self, mode: str, frame: protocol.Frame | None, camera: Camera, width: int, height: int
    ) -> None:
        """Clear and draw the body in ``mode`` as of ``frame`` (nothing drawn before the first
        topology + frame)."""
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        if self.topology is None or frame is None or frame.positions is None:
            return
        self._load_matrices(camera, width, height)
        positions = np.asarray(frame.positions, np.float32)
        if len(positions) != len(self.topology.rest_positions):
            return
        if mode == "mesh" and frame.mesh_vertices is not None and frame.mesh_normals is not None:
            self._draw_mesh(frame)
        elif mode == "springs":
            self._draw_springs(positions, frame.spring_stress)
        elif mode == "cubes":
            self._draw_cubes(positions, frame.particle_stress)
        else:
            self._draw_particles(positions, frame.particle_stress)
        self._obstacles.draw(frame)

    def _draw_particles(self, positions: np.ndarray, stress: np.ndarray | None) -> None:
        self._positions.upload(positions)
        self._colours.upload(stress_colours(stress, len(positions), dtype=np.float32))
        GL.glPointSize(self.point_size)
        with _arrays(vertices=self._positions, colours=self._colours):
            _draw_indexed(GL.GL_POINTS, self._alive_index)

    def _draw_cubes(self, positions: np.ndarray, stress: np.ndarray | None) -> None:
        cells = np.asarray(self.topology.cells)
        if not len(cells):
            return
        corners = positions[cells]  # (C,8,3)
        centres = corners.mean(axis=1, keepdims=True)
        verts = (centres + CUBE_SHRINK * (corners - centres)).reshape(-1, 3)
        colours = stress_colours(stress, len(positions), dtype=np.float32)[cells].reshape(-1, 3)
        self._cube_vertices.upload(verts.astype(np.float32))
        self._cube_colours.upload(colours)
        GL.glEnable(GL.GL_POLYGON_OFFSET_FILL)
        GL.glPolygonOffset(1.0, 1.0)
        with _arrays(vertices=self._cube_vertices, colours=self._cube_colours):
            _draw_indexed(GL.GL_QUADS, self._cube_quads)
        GL.glDisable(GL.GL_POLYGON_OFFSET_FILL)
        if len(cells) > self.cube_outline_limit:
            return
        with _arrays(vertices=self._cube_vertices):
            GL.glColor3f(0.55, 0.55, 0.6)
            _draw_indexed(GL.GL_LINES, self._cube_edges)

    def _draw_springs(self, positions: np.ndarray, stress: np.ndarray | None) -> None:
        springs = np.asarray(self.topology.springs)
        if not len(springs):
            return
        verts = positions[springs].reshape(-1, 3)
        colours = np.repeat(stress_colours(stress, len(springs), dtype=np.float32), 2, axis=0)
        self._spring_vertices.upload(verts)
        self._spring_colours.upload(colours)
        with _arrays(vertices=self._spring_vertices, colours=self._spring_colours):
            GL.glDrawArrays(GL.GL_LINES, 0, len(verts))

    def _draw_mesh(self, frame: protocol.Frame) -> None:
        self._mesh_vertices.upload(np.asarray(frame.mesh_vertices, np.float32))
        self._mesh_normals.upload(np.asarray(frame.mesh_normals, np.float32))
        if self._mesh_vertices.count != self._mesh_texcoords.count:
            return  # a frame of another mesh (reload in flight)
        _headlight()
        textured = self.has_texture
        if textured:
            GL.glEnable(GL.GL_TEXTURE_3D)
            GL.glBindTexture(GL.GL_TEXTURE_3D, self.texture_id)
            GL.glMatrixMode(GL.GL_TEXTURE)
            GL.glLoadIdentity()
            GL.glScaled(self.texture_repeat, self.texture_repeat, self.texture_repeat)
            GL.glMatrixMode(GL.GL_MODELVIEW)
        program = self._shader() if self.per_pixel else None
        if program:
            GL.glUseProgram(program)
            GL.glUniform1i(GL.glGetUniformLocation(program, "volume"), 0)
            GL.glUniform1i(GL.glGetUniformLocation(program, "use_texture"), int(textured))
        with _arrays(
            vertices=self._mesh_vertices,
            normals=self._mesh_normals,
            texcoords=self._mesh_texcoords if textured else None,
        ):
            _draw_indexed(GL.GL_TRIANGLES, self._mesh_faces)
        if program:
            GL.glUseProgram(0)
        if textured:
            GL.glBindTexture(GL.GL_TEXTURE_3D, 0)
            GL.glDisable(GL.GL_TEXTURE_3D)
        GL.glDisable(GL.GL_LIGHTING)

    def _shader(self) -> int | None:
        """The per-pixel Phong program (compiled on first use; ``None`` if the driver refuses)."""
        if self._program is None and not self._program_failed:
            from OpenGL.GL import shaders

            try:
                self._program = shaders.compileProgram(
                    shaders.compileShader(_VERTEX_SHADER, GL.GL_VERTEX_SHADER),
                    shaders.compileShader(_FRAGMENT_SHADER, GL.GL_FRAGMENT_SHADER),
                    validate=False,
                )
            except Exception:  # noqa: BLE001 - fall back to Gouraud shading
                self._program_failed = True
        return self._program

    # ------------------------------------------------------------------------------ picking
    def pick(
        self,
        x: float,
        y: float,
        positions: np.ndarray,
        camera: Camera,
        width: int,
        height: int,
        *,
        size: tuple[float, float] = (16.0, 16.0),
        cull: bool = True,
    ) -> np.ndarray:
        """Indices of the alive particles inside a ``size`` [pixels] rectangle centred on the
        window point ``(x, y)`` (origin top-left, as glfw reports the cursor), by OpenGL
        selection: ``(n,) int32`` sorted by depth, nearest first. Draws nothing visible.

        ``cull``: name only the particles whose projection (numpy, same matrices) falls within
        the rectangle plus a 2-pixel margin; GL selection still decides every hit. ``False``
        names every alive particle, as the thesis did (≈ 3 µs per particle through PyOpenGL).
        """
        if self.topology is None or len(positions) != len(self.topology.rest_positions):
            return np.zeros(0, np.int32)
        alive = self._alive_indices
        if cull and len(alive):
            xy = camera.project(np.asarray(positions)[alive], width, height)
            inside = np.all(np.abs(xy - (x, y)) <= np.asarray(size) / 2 + 2.0, axis=1)
            alive = alive[inside & np.isfinite(xy).all(axis=1)]
            if not len(alive):
                return np.zeros(0, np.int32)
        GL.glSelectBuffer(4 * len(alive) + 64)
        GL.glRenderMode(GL.GL_SELECT)
        GL.glInitNames()
        GL.glPushName(0)
        GL.glViewport(0, 0, width, height)
        GL.glMatrixMode(GL.GL_PROJECTION)
        GL.glLoadIdentity()
        # window y grows downwards, OpenGL's upwards
        GLU.gluPickMatrix(x, height - y, size[0], size[1], (0, 0, width, height))
        GL.glMultMatrixd(camera.projection(width / max(height, 1)).T)
        GL.glMatrixMode(GL.GL_MODELVIEW)
        GL.glLoadMatrixd(camera.view().T)
        self._positions.upload(np.asarray(positions, np.float32))
        with _arrays(vertices=self._positions):
            load_name, draw_arrays, points = _RAW_LOAD_NAME, _RAW_DRAW_ARRAYS, GL.GL_POINTS
            for i in alive.tolist():
                load_name(i)
                draw_arrays(points, i, 1)
        hits = GL.glRenderMode(GL.GL_RENDER)
        if not hits:
            return np.zeros(0, np.int32)
        names = np.fromiter((h.names[-1] for h in hits), np.int64, len(hits))
        depth = np.fromiter((h.near for h in hits), np.float64, len(hits))
        names = names[np.argsort(depth, kind="stable")]
        # particles behind an obstacle are not picked (selection mode has no depth test)
        ob = self._obstacles  # as last drawn
        names = names[~hidden(ob._corners, eye=camera.eye, points=np.asarray(positions)[names],
                              owner=ob._owner, offsets=ob._offsets)]  # fmt: skip
        return names.astype(np.int32)

    # --------------------------------------------------------------------------- screenshots
    def read_pixels(self, width: int, height: int) -> np.ndarray:
        """The colour buffer as ``(height, width, 3) uint8``, top row first."""
        GL.glReadBuffer(GL.GL_BACK)
        data = GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
        return np.frombuffer(data, np.uint8).reshape(height, width, 3)[::-1].copy()


def _raw(name: str):
    """The unchecked C entry point of a GL 1.x function (per-particle picking calls it 2×P
    times; PyOpenGL's wrapper with error checking costs ~10× more per call)."""
    from OpenGL.raw.GL.VERSION import GL_1_0, GL_1_1

    return getattr(GL_1_0, name, None) or getattr(GL_1_1, name)


_RAW_LOAD_NAME = _raw("glLoadName")
_RAW_DRAW_ARRAYS = _raw("glDrawArrays")


def _draw_indexed(mode: int, index: _Buffer) -> None:
    """Draw the client arrays enabled by :class:`_arrays` through the element buffer ``index``
    (``uint32`` indices), leaving no element buffer bound."""
    GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, index.id)
    GL.glDrawElements(mode, index.count, GL.GL_UNSIGNED_INT, None)
    GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, 0)


def _headlight() -> None:
    """Light on: a directional light fixed in eye space, above and behind the viewer (set
    with an identity modelview, so the camera carries it)."""
    GL.glPushMatrix()
    GL.glLoadIdentity()
    GL.glLightfv(GL.GL_LIGHT0, GL.GL_POSITION, (0.3, 0.6, 1.0, 0.0))
    GL.glPopMatrix()
    GL.glEnable(GL.GL_LIGHTING)
    GL.glEnable(GL.GL_LIGHT0)


class _arrays:  # noqa: N801 - used as a context manager, reads like a statement
    """Enable the client states for the given VBOs and point GL at them; undo on exit."""

    def __init__(self, *, vertices, colours=None, normals=None, texcoords=None) -> None:
        self.parts = [
            (GL.GL_VERTEX_ARRAY, vertices, lambda: GL.glVertexPointer(3, GL.GL_FLOAT, 0, None)),
            (GL.GL_COLOR_ARRAY, colours, lambda: GL.glColorPointer(3, GL.GL_FLOAT, 0, None)),
            (GL.GL_NORMAL_ARRAY, normals, lambda: GL.glNormalPointer(GL.GL_FLOAT, 0, None)),
            (
                GL.GL_TEXTURE_COORD_ARRAY,
                texcoords,
                lambda: GL.glTexCoordPointer(3, GL.GL_FLOAT, 0, None),
            ),
        ]

    def __enter__(self) -> None:
        for state, buf, pointer in self.parts:
            if buf is not None:
                GL.glBindBuffer(GL.GL_ARRAY_BUFFER, buf.id)
                GL.glEnableClientState(state)
                pointer()
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, 0)

    def __exit__(self, *exc) -> None:
        for state, buf, _ in self.parts:
            if buf is not None:
                GL.glDisableClientState(state)


OBSTACLE_COLOUR = (0.36, 0.5, 0.66)
"""The scene's obstacles are drawn lit, flat shaded, in this slate blue (as the browser)."""


class _ObstacleDrawing:
    """The topology's obstacles (issue 10): their triangles, each vertex moved by its
    obstacle's offset from the frame; uploaded again only when the offsets change."""

    def __init__(self) -> None:
        self._vertices = _Buffer(GL.GL_ARRAY_BUFFER)
        self._normals = _Buffer(GL.GL_ARRAY_BUFFER)
        self._corners = np.zeros((0, 3), np.float32)  # (3M, 3) the faces' corners at t = 0
        self._owner = np.zeros(0, np.int64)  # obstacle of each corner
        self._offsets: np.ndarray | None = None

    def set_topology(self, topology: protocol.Topology) -> None:
        v, f, owner = topology.obstacle_vertices, topology.obstacle_faces, topology.obstacle_owner
        if v is None or f is None or owner is None or not len(f):
            self._corners = np.zeros((0, 3), np.float32)
            return
        tri = np.asarray(v, np.float32)[np.asarray(f)]  # (M, 3, 3)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self._corners = tri.reshape(-1, 3)
        self._owner = np.asarray(owner, np.int64)[np.asarray(f).ravel()]
        self._normals.upload(np.repeat(n, 3, axis=0).astype(np.float32), usage=GL.GL_STATIC_DRAW)
        self._offsets = None

    def draw(self, frame: protocol.Frame) -> None:
        if not len(self._corners):
            return
        offsets = frame.obstacle_offsets
        offsets = np.zeros((0, 3), np.float32) if offsets is None else np.asarray(offsets)
        if self._offsets is None or not np.array_equal(offsets, self._offsets):
            moved = self._corners.copy()
            if len(offsets) > self._owner.max():
                moved += offsets[self._owner]
            self._vertices.upload(moved)
            self._offsets = offsets.copy()
        _headlight()
        GL.glEnable(GL.GL_COLOR_MATERIAL)
        GL.glColorMaterial(GL.GL_FRONT_AND_BACK, GL.GL_AMBIENT_AND_DIFFUSE)
        GL.glColor3f(*OBSTACLE_COLOUR)
        with _arrays(vertices=self._vertices, normals=self._normals):
            GL.glDrawArrays(GL.GL_TRIANGLES, 0, len(self._corners))
        GL.glDisable(GL.GL_COLOR_MATERIAL)
        GL.glDisable(GL.GL_LIGHTING)
        # colour material wrote the obstacles' colour into the material: the body's is white
        GL.glColor3f(1.0, 1.0, 1.0)
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_AMBIENT, (1.0, 1.0, 1.0, 1.0))
        GL.glMaterialfv(GL.GL_FRONT_AND_BACK, GL.GL_DIFFUSE, (1.0, 1.0, 1.0, 1.0))
