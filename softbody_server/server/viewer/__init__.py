"""The browser viewer (viser): :class:`~.app.ViewerApp` and its parts.

``app`` (lifecycle, streaming, commands), ``panel`` (the GUI and the input gate), ``nodes`` (one
class per render mode), ``picking`` (ray and grab-point selection), ``palette`` (texture colours
as mesh parts), ``forces`` (global force and pulses), ``uploads`` (bounded, deleted uploads).
"""

from softbody_server.server.viewer.app import ViewerApp
from softbody_server.server.viewer.nodes import RENDER_MODES

__all__ = ["RENDER_MODES", "ViewerApp"]
