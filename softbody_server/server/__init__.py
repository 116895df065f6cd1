"""The server's endpoints on top of :mod:`softbody_server.runtime`: :mod:`.native` (the native
client's WebSocket endpoint) and :mod:`.viewer` (the viser browser viewer). Importing this
package imports neither viser nor numba kernels."""

import sys

from softbody_server import protocol
from softbody_server.runtime import loop

# The wire protocol moved to ``softbody_server.protocol`` (shared by server and client). For one
# stage, ``softbody_server.server.protocol`` still names it (no file here, so git follows the
# rename of the module's text).
sys.modules[__name__ + ".protocol"] = protocol
sys.modules[__name__ + ".loop"] = loop  # moved to softbody_server.runtime.loop
