"""The explicit step's stability limit and the substep count ("auto" substeps)."""

from __future__ import annotations

import functools
import math

import numpy as np

from softbody_server.geometry.lattice import directions
from softbody_server.params import IMPLICIT, MAX_SUBSTEPS
from softbody_server.physics.volume import volume_stiffness_bound

AUTO_SAFETY = 0.9  # fraction of the estimated critical step used by "auto" substeps


@functools.cache
def lattice_lambda_max(neighbours: int) -> float:
    """Largest eigenvalue of the infinite lattice's stiffness operator per unit ``k``.

    The symbol of ``sum_d k u_d u_d^T (y_p - y_{p+d})`` at wave vector ``theta`` is
    ``S(theta) = sum_d (1 - cos theta.d) u_d u_d^T`` (d over all slot directions); its largest
    eigenvalue over ``theta`` in ``[0, pi]^3`` (sampled on a grid that contains the maximiser
    ``(0, 0, pi)``): 4 (6 neighbours), 12 (18), 52/3 (26).
    """
    d = directions(neighbours).astype(np.float64)
    u = d / np.linalg.norm(d, axis=1)[:, None]
    t = np.linspace(0.0, np.pi, 25)
    theta = np.stack(np.meshgrid(t, t, t, indexing="ij"), axis=-1).reshape(-1, 3)
    phase = 1.0 - np.cos(theta @ d.T)
    sym = np.einsum("nk,ka,kb->nab", phase, u, u)
    return float(np.linalg.eigvalsh(sym)[:, -1].max())


def critical_step(model, params) -> float:
    """Stability limit [s] of the explicit step, from the stiffest lattice mode.

    A lattice's stiffness matrix is a sum of spring terms ``k u u^T``; a finite (carved) lattice
    has a subset of the infinite lattice's terms, so its largest eigenvalue is at most the
    infinite lattice's ``lambda k_max`` (:func:`lattice_lambda_max`: 4, 12, 52/3 for 6/18/26
    neighbours; a chain gives the familiar omega^2 = 4 k / m). Damping shares the mode:
    ``gamma = lambda b / m``. Semi-implicit Euler on ``x'' = -omega^2 x - gamma x'`` is stable
    for ``h^2 omega^2 + 2 h gamma < 4``, i.e. ``h < 4 / (gamma + sqrt(gamma^2 + 4 omega^2))``.
    """
    m, p = model, params
    if m.spring_count == 0:
        return math.inf
    lam = lattice_lambda_max(m.neighbours)
    k_max = p.stiffness * (float(m.stiffness_scale.max()) if m.spring_count else 1.0)
    kc, bc = contact_bounds(model, p)
    omega2 = (lam * k_max + volume_stiffness_bound(model, p) + kc) / p.particle_mass
    gamma = (lam * p.damping + bc) / p.particle_mass
    return 4.0 / (gamma + math.sqrt(gamma * gamma + 4.0 * omega2))


def contact_bounds(model, params, material: bool = False) -> tuple[float, float]:
    """``(stiffness [N/m], damping [N s/m])`` the contact term adds per particle (Gershgorin
    over ``collide.CONTACTS`` contacts, each ``2 k_c`` on a row); ``(0, 0)`` without it.
    ``material``: as if ``k_c`` were the material's stiffness (the default ``k_c``)."""
    col = model.collisions
    if col is None:
        return 0.0, 0.0
    from softbody_server.physics.collide import CONTACTS

    kc = params.stiffness if material else (col.stiffness or params.stiffness)
    return 2.0 * CONTACTS * kc, 2.0 * CONTACTS * params.damping


# the backward-Euler solvers with contacts: substep <= this x 2 / omega_contact (0.9 lets an
# offset block tip off the one below: tests/test_collisions.py::test_two_blocks_stack_at_rest)
IMPLICIT_CONTACT = 0.5
#: the implicit solvers that put the contact term's stiffness into their solve
#: (solvers/implicit_euler/pairs.py, solvers/vbd/contacts.py): omega_contact from k_c at most
#: the material's stiffness
CONTACTS_IN_SOLVE = ("implicit-euler", "vbd")
CFL = 0.5  # a particle moves at most this fraction of the contact length per substep


def contact_length(arrays) -> float:
    """[m] the shortest distance a particle must not cross in one substep: the contact
    distance and half the thinnest obstacle's thickness (inf without either)."""
    lengths = [t.distance for t in arrays.terms if t.kind == "contacts"]
    if arrays.obstacles is not None:
        lengths.append(arrays.obstacles.thickness)
    return min(lengths) if lengths else math.inf


def contact_substeps(model, params, arrays, *, max_speed, pushing: bool,
                     integrator: str) -> int:  # fmt: skip
    """Substeps a frame needs so that no particle crosses a contact (CFL-like): the speed bound
    is the current largest speed [m/s] (``max_speed()``, asked only when there are contacts)
    plus what gravity and the push strength add over a frame,
    plus the obstacles' speed; a substep moves at most ``CFL`` of the contact length.
    The backward-Euler solvers keep the contact term's explicit stability limit
    (``IMPLICIT_CONTACT`` of it), but implicit-euler and vbd have their stiffness in the solve
    (:data:`CONTACTS_IN_SOLVE`): stable at any substep (a stack at one substep of 10 ms with
    k_c = 50 k: tests/test_implicit_contacts.py), so a contact stiffer than the material costs
    no substeps; the same bound with k_c capped at the material's stiffness k is kept as the
    contacts' time resolution, which friction over a bumpy body needs (a block sliding down a
    particle plate at one substep of 10 ms: 4.8 instead of 2.5 m/s^2, its bump impacts too
    inelastic). 1 without contacts and obstacles."""
    L = contact_length(arrays)
    if not math.isfinite(L):
        return 1
    p = params
    g = float(np.linalg.norm(p.gravity))
    push = p.force_strength / p.particle_mass if pushing else 0.0
    vobs = arrays.obstacles.max_speed() if arrays.obstacles is not None else 0.0
    vmax = max_speed() + p.dt * (g + push) + vobs
    if p.velocity_clamp > 0:
        vmax = min(vmax, p.velocity_clamp + vobs)
    n = math.ceil(vmax * p.dt / (CFL * L) - 1e-9)
    if integrator in IMPLICIT:
        k = contact_bounds(model, p)[0]
        if integrator in CONTACTS_IN_SOLVE:
            k = min(k, contact_bounds(model, p, material=True)[0])
        if k > 0:
            n = max(n, math.ceil(p.dt * math.sqrt(k / p.particle_mass) / (2 * IMPLICIT_CONTACT)))
    return int(min(MAX_SUBSTEPS, max(1, n)))


def substep_count(model, params, integrator: str | None = None, contact: int = 1) -> int:
    """Integrator steps per frame (fixed, or from :func:`critical_step` for "auto"), at least
    ``contact`` (:func:`contact_substeps`, 1 without contacts and obstacles).

    ``integrator``: the one that runs (what ``integrator = "auto"`` chose; default
    ``params.integrator``). Under ``"auto"`` the fixed substep count is ignored."""
    p = params
    integrator = integrator or p.integrator
    if p.substeps != "auto" and p.integrator != "auto":
        return max(int(p.substeps), contact)
    if integrator in IMPLICIT:
        return contact
    crit = AUTO_SAFETY * critical_step(model, params)
    return int(min(MAX_SUBSTEPS, max(contact, math.ceil(p.dt / crit - 1e-9))))
