"""The simulation server: :mod:`.loop` (the simulation thread, viewer-independent) and :mod:`.app`
(the viser browser viewer). Importing this package imports neither viser nor numba kernels."""
