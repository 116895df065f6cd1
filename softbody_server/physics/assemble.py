"""What a kernel launch needs besides the state, assembled from model + params + control:
the compiled-in effect flags (:func:`effects`) and the :class:`StepArrays` bundle
(:func:`step_arrays`: coefficients, scratch, floor, solver settings)."""

from __future__ import annotations

import numpy as np

from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.kernels.threads import SERIAL_BELOW
from softbody_server.physics.solvers.base import StepArrays
from softbody_server.physics.state import aligned_empty
from softbody_server.physics.volume import build_volume_term


def effects(model, params, control) -> kn.Effects:
    """Which terms the step computes (an absent effect is compiled out)."""
    p, m = params, model
    return kn.Effects(
        damping=p.damping > 0,
        gravity=any(g != 0 for g in p.gravity),
        global_force=control.global_active,
        # the volume and contact forces travel as external forces
        local_force=control.local_active or p.volume or m.collisions is not None,
        floor=m.floor is not None,
        frozen=bool(m.frozen.any()),
        drag=p.drag > 0,
        clamp=p.velocity_clamp > 0,
        table=not m.uniform,
    )


def coefficients(model, params, control) -> np.ndarray:
    """``(C_COUNT,)`` kernel coefficients in the model dtype (k, b, 1/m, g, F, floor, ...)."""
    p, m = params, model
    c = np.zeros(kn.C_COUNT, m.dtype)
    c[kn.C_K] = p.stiffness
    c[kn.C_B] = p.damping
    c[kn.C_INV_M] = 1.0 / p.particle_mass
    c[kn.C_GX : kn.C_GZ + 1] = p.gravity
    c[kn.C_FX : kn.C_FZ + 1] = control.global_force
    fl = m.floor
    if fl is not None:
        c[kn.C_FLOOR_Y] = fl.height
        c[kn.C_FLOOR_MU] = fl.friction
        c[kn.C_FLOOR_E] = fl.restitution
    c[kn.C_DRAG] = p.drag
    c[kn.C_VMAX] = p.velocity_clamp
    c[kn.C_VERLET_F] = p.verlet_friction
    return c


def step_arrays(model, params, control, old: StepArrays | None = None) -> StepArrays:
    """A fresh bundle; the scratch and the force terms survive from ``old`` when they fit."""
    m, p = model, params
    nblk = (m.particle_count + kn.BLOCK - 1) // kn.BLOCK
    if old is not None and old.scratch.shape[0] == nblk and old.scratch.dtype == m.dtype:
        scratch = old.scratch
    else:
        scratch = aligned_empty((nblk, 3, kn.BLOCK), m.dtype)
        scratch.fill(0)
    fl = m.floor
    return StepArrays(
        model=m,
        effects=effects(m, p, control),
        c=coefficients(m, p, control),
        scratch=scratch,
        parallel=m.particle_count >= SERIAL_BELOW,
        floor=tuple(fl) if fl is not None else None,
        vmax=p.velocity_clamp,
        implicit_rtol=p.implicit_tolerance,
        implicit_max_iterations=p.implicit_max_iterations,
        terms=terms(m, p, old),
        obstacles=m.obstacles,
    )


def terms(model, params, old: StepArrays | None = None) -> tuple:
    """The force terms of the model's effects, in order: volume, contacts (each reused from
    ``old`` while it still fits, so its preallocated arrays survive a parameter change)."""
    out = []
    prev = {t.kind: t for t in old.terms} if old is not None else {}
    vol = _volume(model, params, prev.get("volume"))
    if vol is not None:
        out.append(vol)
    if model.collisions is not None:
        out.append(_contacts(model, params, prev.get("contacts")))
    return tuple(out)


def _contacts(model, params, prev):
    """The particle contact term (``[effects.collisions]``), coefficients from the material."""
    from softbody_server.physics.collide import ContactTerm, default_radius, surface_particles

    col, p = model.collisions, params
    coef = dict(
        radius=col.radius or default_radius(model),
        stiffness=col.stiffness or p.stiffness,
        damping=p.damping,
        friction=col.friction,
        mass=p.particle_mass,
        bodies=col.bodies,
        self_contacts=col.self_contacts,
    )
    if prev is not None and prev.model is model:
        prev.set_coefficients(**coef)  # keep the preallocated arrays
        return prev
    if prev is not None and prev.total.shape[1] == model.particle_count:
        prev.model = model
        prev.set_coefficients(**coef)
        prev.surface = surface_particles(model)  # cuts expose new surface
        return prev
    return ContactTerm(model, **coef)


def _volume(model, params, prev):
    """The inversion-recovery term (``params.volume``), reused while model and k stay."""
    if not params.volume:
        return None
    key = (id(model), params.volume_stiffness, params.stiffness)
    if prev is not None and prev.key == key:
        return prev
    term = build_volume_term(model, params.volume_stiffness, params.stiffness)
    term.key = key
    return term
