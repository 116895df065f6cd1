"""What both viewers draw the same way: stress colours and lattice-cell cubes.

The browser viewer (``server/viewer``) and the native client (``client/renderer``) use these, so
a body looks the same in both.
"""

from __future__ import annotations

import numpy as np


def stress_colours(stress: np.ndarray | None, count: int | None = None, *, dtype=np.uint8):
    """Black at rest to red under load: ``stress (N,)`` (0 rest, 1 very red; NaN: 0) ->
    ``(N, 3)`` RGB of ``dtype``: ``uint8`` 0..255 (viser) or a float type 0..1 (OpenGL).

    ``count``: the expected ``N``; a missing (``None``) or mismatched ``stress`` (a frame
    without that output, or of another topology) gives ``count`` black colours.
    """
    dtype = np.dtype(dtype)
    if stress is None or (count is not None and len(stress) != count):
        return np.zeros((count or 0, 3), dtype)
    level = np.nan_to_num(np.asarray(stress))
    out = np.zeros((len(level), 3), dtype)
    if dtype == np.uint8:
        out[:, 0] = np.clip(level * 255.0, 0.0, 255.0).astype(np.uint8)
    else:
        out[:, 0] = np.clip(level, 0.0, 1.0)
    return out


def cube_instances(positions: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(C, 3)`` and per-axis sizes ``(C, 3)`` of the (deformed) lattice cells [m]."""
    corners = positions[cells]  # (C, 8, 3); corner c = dx + 2 dy + 4 dz
    centres = corners.mean(axis=1)
    sizes = np.empty_like(centres)
    for axis, bit in enumerate((1, 2, 4)):
        lo = [c for c in range(8) if not c & bit]
        hi = [c | bit for c in lo]
        sizes[:, axis] = np.linalg.norm(corners[:, hi] - corners[:, lo], axis=2).mean(axis=1)
    return centres, sizes


def cell_stress(particle_stress: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """A cell's stress: the mean of its eight corners' ``(C,)``."""
    return particle_stress[cells].mean(axis=1)
