"""3x3 algebra written out for the compiled kernels (the mesh embedding, the volume term)."""

from __future__ import annotations

import numba


@numba.njit(inline="always")
def cofactor_columns(a0, a1, a2, b0, b1, b2, c0, c1, c2):
    """The cofactor matrix of ``[a b c]`` (columns ``a, b, c``), by columns: ``b x c``,
    ``c x a``, ``a x b`` (9 values, column after column)."""
    return (
        b1 * c2 - b2 * c1, b2 * c0 - b0 * c2, b0 * c1 - b1 * c0,
        c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0,
        a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0,
    )  # fmt: skip
