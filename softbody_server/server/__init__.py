"""The server's endpoints on top of :mod:`softbody_server.runtime`: :mod:`.native` (the native
client's WebSocket endpoint) and :mod:`.viewer` (the viser browser viewer). Importing this
package imports neither viser nor numba kernels."""
