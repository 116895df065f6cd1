"""Compatibility for one stage: the browser viewer moved to :mod:`softbody_server.server.viewer`
(and its shared parts to :mod:`softbody_server.runtime` and :mod:`softbody_server.viz`)."""

from softbody_server.runtime.builder import default_builder, resolve_source, warm_up
from softbody_server.server.viewer.app import MAX_UPLOAD_FACES, StreamStats, ViewerApp
from softbody_server.server.viewer.forces import PULSE_SECONDS
from softbody_server.server.viewer.nodes import RENDER_MODES
from softbody_server.server.viewer.palette import (
    PALETTE_SIZE,
    PaletteMesh,
    make_palette,
    split_by_palette,
)
from softbody_server.server.viewer.panel import TOOLS
from softbody_server.server.viewer.picking import (
    CLICK_FORCE_SECONDS,
    direction_from_angles,
    pick_particles,
)
from softbody_server.server.viewer.uploads import MAX_UPLOAD_BYTES
from softbody_server.viz import cube_instances, stress_colours

__all__ = [
    "CLICK_FORCE_SECONDS",
    "MAX_UPLOAD_BYTES",
    "MAX_UPLOAD_FACES",
    "PALETTE_SIZE",
    "PULSE_SECONDS",
    "RENDER_MODES",
    "TOOLS",
    "PaletteMesh",
    "StreamStats",
    "ViewerApp",
    "cube_instances",
    "default_builder",
    "direction_from_angles",
    "make_palette",
    "pick_particles",
    "resolve_source",
    "split_by_palette",
    "stress_colours",
    "warm_up",
]
