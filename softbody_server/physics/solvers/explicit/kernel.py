"""The explicit solvers' fused step: spring forces (``kernels.springs``) and the update in one
compiled loop over blocks, ``nsub`` substeps per launch (semi-implicit Euler or Verlet)."""

from __future__ import annotations

import functools

import numpy as np
from numba import njit, prange

from softbody_server.physics.kernels.springs import (
    BLOCK,
    C_B,
    C_DRAG,
    C_FLOOR_E,
    C_FLOOR_MU,
    C_FLOOR_Y,
    C_FX,
    C_FY,
    C_FZ,
    C_GX,
    C_GY,
    C_GZ,
    C_H,
    C_INV_M,
    C_K,
    C_VERLET_F,
    C_VMAX,
    Effects,
    _block_springs,
    _block_springs_general,
    _consts,
    general_loop,
)
from softbody_server.physics.volume import _cell_row, _gather_block


def _noalias() -> dict:
    """``njit`` options that declare the kernel's array arguments non-aliasing (LLVM
    ``noalias``), or none where this numba cannot say it.

    Without it LLVM must assume that a store into the force accumulators may change ``X`` or
    ``V``, so it versions every vectorised loop with a run-time overlap test: about 180
    instructions (36 pointer comparisons, with spills) before each loop. On a full block that is
    paid once per (block, slot); on a mesh body it is paid before every constant-offset run
    (:mod:`physics.layout`: 12-38 particles each), and it was most of the gap between a mesh and
    a block: splitting a 24^3 block's loops into runs of W particles cost a fixed 32 ns per run
    (``scripts/bench_runs.py``). The fused step's contract already forbids aliasing (its outputs
    must not alias its inputs; the inputs are only read, the scratch is its own), so the
    attribute states what the caller guarantees. numba has the flag (parfors set it on their
    gufuncs when they prove no aliasing) but does not expose it as an ``njit`` option in 0.68:
    it is registered here once.
    """
    try:
        from numba.core import cpu, options

        if not hasattr(cpu.CPUTargetOptions, "noalias"):
            cpu.CPUTargetOptions.noalias = options._mapping("noalias")
    except (ImportError, AttributeError):  # pragma: no cover - another numba
        return {}
    return {"noalias": True}


NOALIAS = _noalias()


@functools.cache
def explicit_step_kernel(scheme: str, effects: Effects, dtype_name: str, parallel: bool,
                         volume: bool = False, general: bool | None = None,
                         order: bool = False):  # fmt: skip
    """A compiled fused step (forces + update) for ``scheme`` in ``{"euler", "verlet"}``.

    Signature of the returned kernel::

        kernel(X, V, Xp, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, frozen,
               fext, c, scratch, Xo, Vo, Xpo, nsub, vrows, voffs, vMT, vcoef, vS, vG, vgptr, vgseg,
               vcptr, vscr)

    ``X, V, Xp (3, P)`` [m, m/s, m] in; ``Xo, Vo, Xpo (3, P)`` out (must not alias the inputs);
    the topology ``run_ptr .. kscale_tab`` is :attr:`Model.topology` (see ``_SPRING_LOOP_DOC``):
    ``slot_rest (K,)`` [m]; ``rest_tab, kscale_tab (K, P)`` used only when ``effects.table``;
    ``frozen (P,) uint8``; ``fext (3, P)`` [N]; ``c (C_COUNT,)`` coefficients;
    ``scratch (nblocks, 3, BLOCK)`` force accumulators.

    ``volume``: the inversion-recovery term (``physics.volume``) is part of the step: every
    substep first computes the cells' gradient matrices (one parallel loop over the cell rows),
    then each block gathers its particles' volume forces, together with ``fext``, into
    ``vscr (nblocks, 3, BLOCK)`` where the update adds the external force; ``vrows .. vcptr``
    are :meth:`VolumeTerm.fused_arrays`. Without it those arguments are unused (any arrays).

    ``order`` (with ``volume``, serial kernels only): the blocks, walked in order, compute the
    cells filed under their own particles just before they gather (``vrows`` then holds
    :attr:`VolumeTerm.pieces`, ``vcptr`` each block's, ``volume_layout.block_pieces``), so the
    gradients are read back from L2, not from L3 after a whole-body pass. The arithmetic of
    each cell and each gather is the same, so are the results.

    ``general``: only the general spring loop (``kernels.springs._block_springs_general``: the
    same bits, about 40 % less compile time); default: in the serial kernels.

    Why the per-particle update below is one 110-line loop and not helpers: moving any part of
    it into an ``inline="always"`` helper (the acceleration, the scheme's update and clamp, or
    only the floor rule) changes the compiled arithmetic (fastmath contraction and vectorisation
    of the loop follow the IR's shape): 3 of the 40 golden runs (pile, poke_bunny, press under
    semi-implicit-euler) then differ in the last bits, which a pure refactor may not do. The
    spring loop is already apart (:func:`_block_springs`, a whole loop inlined, which keeps the
    machine code).
    """
    DAMP, GRAV, GF, LF, FLOOR, FROZEN, DRAG, CLAMP, TABLE = effects
    VERLET = scheme == "verlet"
    ZERO, ONE, TWO, TINY = _consts(dtype_name)
    BL = BLOCK
    PAR = parallel
    VOL = volume
    ORDER = volume and order and not parallel
    GEN = general_loop(parallel, general)

    FT = np.dtype(dtype_name).type

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy", **NOALIAS)
    def kernel(
        XA, VA, XpA, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, frozen, fext,
        c, scratch, XB, VB, XpB, nsub, vrows, voffs, vMT, vcoef, vS, vG, vgptr, vgseg,
        vcptr, vscr,
    ):  # fmt: skip
        _par = PAR  # referenced so that the closure (numba's cache key) differs per variant
        _vol = VOL
        _ord = ORDER
        P = XA.shape[1]
        k = c[C_K]
        b = c[C_B]
        inv_m = c[C_INV_M]
        h = c[C_H]
        nblk = (P + BL - 1) // BL
        for it in range(nsub):
            # double buffering: even substeps read A and write B, odd ones the reverse
            if it % 2 == 0:
                X, V, Xp, Xo, Vo, Xpo = XA, VA, XpA, XB, VB, XpB
            else:
                X, V, Xp, Xo, Vo, Xpo = XB, VB, XpB, XA, VA, XpA
            if VOL and not ORDER:
                # the cells' gradient matrices at this substep's positions (race-free: each
                # row writes its own cells' columns); the blocks below only read them
                for r in prange(vrows.shape[0]):
                    _cell_row(X, vrows, voffs, vMT, vcoef, vG, r, ONE)
            for blk in prange(nblk):
                s = blk * BL
                n = min(BL, P - s)
                f = scratch[blk]
                # spring (+ damping) forces of this block, see _SPRING_LOOP_DOC (GEN: only
                # the general loop, the serial kernels)
                if GEN:
                    _block_springs_general(X, V, run_ptr, runs, groups, bits, slot_rest,
                                           rest_tab, kscale_tab, k, b, blk, s, n, f, TABLE,
                                           DAMP, FT, ZERO, ONE, TINY)  # fmt: skip
                else:
                    _block_springs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab,
                                   kscale_tab, k, b, blk, s, n, f, TABLE, DAMP, FT, ZERO, ONE,
                                   TINY)  # fmt: skip
                if ORDER:
                    # this block's cells (it and the blocks before it wrote those it reads)
                    for r in range(vcptr[blk], vcptr[blk + 1]):
                        _cell_row(X, vrows, voffs, vMT, vcoef, vG, r, ONE)
                if VOL:
                    # one thread walking in order reuses one block's scratch (stays in L1)
                    vf = vscr[0] if ORDER else vscr[blk]
                    # external + volume forces of the block's particles (a gather, no scatter)
                    _gather_block(vgptr, vgseg, vG, fext, blk, s, vf, 0, LF, ZERO)
                for i in range(n):
                    p = np.uintp(s + i)
                    if FROZEN:
                        if frozen[p]:
                            for a in range(3):
                                Xo[a, p] = X[a, p]
                                Vo[a, p] = ZERO
                                if VERLET:
                                    Xpo[a, p] = X[a, p]
                            continue
                    fx = f[0, i]
                    fy = f[1, i]
                    fz = f[2, i]
                    if VOL:
                        fx += vf[0, i]
                        fy += vf[1, i]
                        fz += vf[2, i]
                    elif LF:
                        fx += fext[0, p]
                        fy += fext[1, p]
                        fz += fext[2, p]
                    if GF:
                        fx += c[C_FX]
                        fy += c[C_FY]
                        fz += c[C_FZ]
                    ax = fx * inv_m
                    ay = fy * inv_m
                    az = fz * inv_m
                    if GRAV:
                        ax += c[C_GX]
                        ay += c[C_GY]
                        az += c[C_GZ]
                    x0 = X[0, p]
                    y0 = X[1, p]
                    z0 = X[2, p]
                    if VERLET:
                        # thesis form: x+ = (2 - f) x - (1 - f) x- + a h^2
                        if DRAG:
                            dr = c[C_DRAG] * inv_m
                            ax -= dr * V[0, p]
                            ay -= dr * V[1, p]
                            az -= dr * V[2, p]
                        keep = ONE - c[C_VERLET_F]
                        h2 = h * h
                        x = x0 + keep * (x0 - Xp[0, p]) + ax * h2
                        y = y0 + keep * (y0 - Xp[1, p]) + ay * h2
                        z = z0 + keep * (z0 - Xp[2, p]) + az * h2
                        vx = (x - x0) / h
                        vy = (y - y0) / h
                        vz = (z - z0) / h
                    else:
                        vx = V[0, p] + h * ax
                        vy = V[1, p] + h * ay
                        vz = V[2, p] + h * az
                        if DRAG:
                            # implicit in the drag term: unconditionally stable
                            dfac = ONE / (ONE + c[C_DRAG] * inv_m * h)
                            vx *= dfac
                            vy *= dfac
                            vz *= dfac
                    if CLAMP:
                        vmax = c[C_VMAX]
                        sp2 = vx * vx + vy * vy + vz * vz
                        if sp2 > vmax * vmax:
                            sc = vmax / np.sqrt(sp2)
                            vx *= sc
                            vy *= sc
                            vz *= sc
                            if VERLET:
                                x = x0 + vx * h
                                y = y0 + vy * h
                                z = z0 + vz * h
                    if not VERLET:
                        x = x0 + h * vx
                        y = y0 + h * vy
                        z = z0 + h * vz
                    if VERLET:
                        xpx = x0
                        xpy = y0
                        xpz = z0
                    if FLOOR:
                        fy0 = c[C_FLOOR_Y]
                        if y < fy0:
                            y = fy0
                            vn = vy
                            if vn < ZERO:
                                e = c[C_FLOOR_E]
                                vy = -e * vn
                                # Coulomb: the tangential speed drops by mu * normal impulse / m
                                vt = np.sqrt(vx * vx + vz * vz)
                                dvt = c[C_FLOOR_MU] * (ONE + e) * (-vn)
                                if vt > dvt:
                                    sc = (vt - dvt) / vt
                                else:
                                    sc = ZERO
                                vx *= sc
                                vz *= sc
                                x = x0 + h * vx
                                z = z0 + h * vz
                            elif vy < ZERO:
                                vy = ZERO
                            if VERLET:
                                # encode the post-contact velocity in the previous position
                                xpx = x - vx * h
                                xpy = y - vy * h
                                xpz = z - vz * h
                    Xo[0, p] = x
                    Xo[1, p] = y
                    Xo[2, p] = z
                    Vo[0, p] = vx
                    Vo[1, p] = vy
                    Vo[2, p] = vz
                    if VERLET:
                        Xpo[0, p] = xpx
                        Xpo[1, p] = xpy
                        Xpo[2, p] = xpz

    return kernel
