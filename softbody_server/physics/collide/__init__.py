"""Particle contacts between bodies and within a body (``[effects.collisions]``, issue 10).

Every live particle is a sphere of the contact ``radius`` r; two particles closer than the
contact distance ``d = 2 r`` repel with the penalty force

    f_n = max(k_c (d - |x_p - x_q|) - c_n w_n, 0) n,   n = (x_p - x_q) / |x_p - x_q|,

(``w_n`` the normal relative velocity, ``c_n`` the material's damping b: dissipative only, and the
clamp at 0 never pulls), plus Coulomb friction by a persistent tangential anchor per contact pair
(the spring-and-slider of Cundall & Strack 1979): the pair keeps the relative position
``a = r - s`` where its tangential spring is relaxed; at each force evaluation

    s = P_t (r - a)  limited to |s| <= mu f_n / k_t  (the anchor slides along with the cone),
    f_t = -k_t s - c_n w_t  limited to |f_t| <= mu f_n,

with ``P_t`` the projection onto the contact plane and ``k_t = k_c`` (the pair's stiffness
matrix stays k_c I, so the explicit stability bound is unchanged). A new contact starts with
s = 0. Below the cone the spring holds the pair still (no creep: a block on a 20 deg incline of
another body moves under 0.1 mm/s); on it the friction is exactly mu f_n (sliding at
g (sin - mu cos)). Each pair's anchor lives in its slots of the pair list (below), one per
side, both written by the pair's one evaluation (the partner's side mirrored: exactly the
negated anchor that side's formula gives): race-free, every contact has one (no per-particle
limit; until the pair list an anchor table of 16 slots per particle gave contacts beyond the
16th damping-only friction), and the implicit solves read either side. Anchors are cleared on
a reset, a change of the contact coefficients and a cut. Friction and damping only dissipate,
the anchor's slide and the loss of an anchor only lose its spring energy; the elastic parts
``1/2 k_c (d - r)^2`` and ``1/2 k_t |s|^2`` per pair are counted in
:meth:`ContactTerm.energy`, so contacts create no energy (the hard-case rule).

Which pairs: surface particles (:func:`surface_particles`) of different bodies when ``bodies``,
of one body when ``self``, except lattice neighbours (same body, integer grid coordinates within
1 on every axis); dead and interior particles never collide. Particles are numbered body by
body in ``[[bodies]]`` order (:meth:`Model.from_lattices`); ``body_of`` maps a particle to its
body.

Broad phase: a pair list with a skin (a Verlet list, :mod:`.pairlist`), built from a uniform
grid (a counting sort, the equivalent of Teschner et al. 2003's spatial hash without hashing):
at a build every pair closer than the reach ``d (1 + SKIN)`` is listed, and the list is kept
while no two bodies have moved relative to each other by more than the skin since (bounded per
pair of bodies from each body's displacements: the distance of their centres plus each one's
spread; bodies whose boxes were farther apart than the reach may move by their gap less d;
checked at every force evaluation: one pass over the surface particles while none moved
half the skin, else two, three when each body's box of displacements does not settle it):
until then every pair closer than d is in it, so no contact is missed (bodies falling side
by side keep their list)
(tests/test_collision_pairlist.py: the forces equal the brute force's at every evaluation of a
falling pile). The grid covers the bounding box of the particles that can collide, with cells
of edge ``reach`` (coarser only when the box would need more than ``8 P`` cells), numbered x
fastest, so the three cells of a row around a particle are one contiguous range of the sorted
particles (no hash collisions to filter); a build finds each pair once, from a half stencil
of 5 such ranges (:mod:`.build`), and writes it into both rows; rows out of reach are skipped.
Which particles enter the grid: surface particles only, and without self contacts only those
inside another body's bounding box grown by the reach (for two stacked bodies: the contact
layer). Each pair is evaluated ONCE, at its owner slot (the side that listed it), which adds
the force to its particle and leaves the negated force and the mirrored anchor in the twin
slot, the partner's slot of the pair; a second pass adds each row's twin slots in slot order.
Each parallel pass writes only its rows' columns and slots (a twin has one owner), so there are
no races, the sums are the same on any thread count, and Newton's third law holds to rounding.
The list's slots are allocated when the term is built and grown only when a build needs more
than any before (amortised; every other array is allocated once).

Defaults: ``radius = 0`` -> ``RADIUS_FRACTION`` a (a = the smallest lattice spacing). The issue
proposed a / 4 (d = a / 2); but a particle centred over another lattice's square cell face is
a / sqrt(2) = 0.71 a from the face's four corners, so with d = a / 2 an offset block sinks into
the one below (measured: tests/test_collisions.py::test_default_radius_closes_face_gaps).
``RADIUS_FRACTION = 0.4`` (d = 0.8 a) closes the gaps. ``stiffness = 0`` -> k_c = the spring
stiffness k; the explicit step's stability bound adds :attr:`ContactTerm.eigen_bound`.

The package: :mod:`.slots` (the parameter and grid slot numbers; import them from there),
:mod:`.grid` (the broad phase's grid), :mod:`.pairlist` (the pair list and its skin check),
:mod:`.contact` (the pair response, the anchors and the pair count), :mod:`.term`
(:class:`ContactTerm`, :func:`surface_particles`, :func:`default_radius`).
"""

from softbody_server.physics.collide.contact import contact_forces_parallel, contact_pairs
from softbody_server.physics.collide.grid import build_grid
from softbody_server.physics.collide.slots import CONTACTS, RADIUS_FRACTION, SKIN
from softbody_server.physics.collide.term import ContactTerm, default_radius, surface_particles

__all__ = [
    "CONTACTS",
    "RADIUS_FRACTION",
    "SKIN",
    "ContactTerm",
    "build_grid",
    "contact_forces_parallel",
    "contact_pairs",
    "default_radius",
    "surface_particles",
]
