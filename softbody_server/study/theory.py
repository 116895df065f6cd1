"""Closed-form and directly solved references the studies and hard-case tests compare against.

Everything here works on plain arrays (the lattice's springs, rest lengths, per-spring stiffness,
masses, pinned mask), so it is independent of the integrators it judges:

- :func:`two_particle_motion`: the exact motion of two equal masses on one (damped) spring.
- :func:`omega_max`: the largest angular frequency of the linearised lattice at rest, from the
  assembled stiffness matrix (the quantity every explicit stability bound is written in).
- :func:`stability_bound`: the largest stable step of each explicit integrator for that
  frequency (semi-implicit Euler and Störmer–Verlet: 2/ω; Verlet with friction f:
  sqrt(4 − 2f)/ω; classic RK4: 2√2/ω on the imaginary axis).
- :func:`lattice_moduli`: the continuum elastic constants of a cubic mass-spring lattice
  (Cauchy solid), hence its Young's modulus and Poisson ratio.
- :func:`cantilever_deflection`: Euler–Bernoulli (+ Timoshenko shear) tip sag of a clamped bar.
- :func:`static_equilibrium`: the exact static solution of the discrete lattice under gravity
  (Newton's method on the total potential energy with a sparse solver), the reference for the
  cantilever's sag that no integrator is involved in.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

#: Integrators whose step is explicit (bounded by ~2/ω_max); anything else is treated as implicit.
EXPLICIT = ("semi-implicit-euler", "verlet", "rk4")


def two_particle_motion(t, *, mass, stiffness, damping, rest_length, stretch):
    """Exact separation of two equal masses joined by one damped spring, released at rest.

    Parameters
    ----------
    t : (T,) float64 array
        Times [s].
    mass : float
        Mass of each particle [kg]; the reduced mass is ``mass / 2``.
    stiffness : float
        Spring constant k [N/m].
    damping : float
        Damping b [N·s/m] on the relative velocity along the axis.
    rest_length : float
        Rest length l0 [m].
    stretch : float
        Initial extension r(0) − l0 [m]; initial relative velocity 0.

    Returns
    -------
    (T,) float64 array
        The separation r(t) [m].
    """
    t = np.asarray(t, dtype=np.float64)
    mu = mass / 2.0
    omega0 = math.sqrt(stiffness / mu)
    gamma = damping / (2.0 * mu)
    if gamma >= omega0:
        raise ValueError("two_particle_motion: only the underdamped case is implemented")
    omega_d = math.sqrt(omega0 * omega0 - gamma * gamma)
    envelope = np.exp(-gamma * t)
    return rest_length + stretch * envelope * (
        np.cos(omega_d * t) + (gamma / omega_d) * np.sin(omega_d * t)
    )


def two_particle_period(*, mass, stiffness, damping=0.0):
    """Period [s] of the two-particle oscillation: 2π/ω_d with ω0 = sqrt(k/μ), μ = m/2."""
    mu = mass / 2.0
    omega0 = math.sqrt(stiffness / mu)
    gamma = damping / (2.0 * mu)
    return 2.0 * math.pi / math.sqrt(omega0 * omega0 - gamma * gamma)


def measured_period(t, signal):
    """Mean period [s] of an oscillating signal from its upward zero crossings.

    Parameters
    ----------
    t : (T,) float64 array
        Sample times [s], increasing.
    signal : (T,) float64 array
        Zero-mean oscillation (e.g. separation minus rest length).

    Returns
    -------
    float
        The mean spacing of linearly interpolated upward zero crossings, or NaN when fewer than
        two crossings were seen.
    """
    s = np.asarray(signal, dtype=np.float64)
    idx = np.nonzero((s[:-1] < 0.0) & (s[1:] >= 0.0))[0]
    if idx.size < 2:
        return float("nan")
    frac = -s[idx] / (s[idx + 1] - s[idx])
    crossings = t[idx] + frac * (t[idx + 1] - t[idx])
    return float((crossings[-1] - crossings[0]) / (crossings.size - 1))


def stiffness_matrix(positions, springs, rest_length, stiffness, *, clamp=True):
    """Assembled tangent stiffness matrix of a spring network, ``(3P, 3P)`` scipy CSR [N/m].

    Each spring contributes ``k [n nᵀ + (1 − l0/l)(I − n nᵀ)]``; with ``clamp`` the geometric
    part is clamped at zero for compressed springs (keeps the matrix positive semi-definite, which
    is what Newton's method and the eigenvalue bound want).

    Parameters
    ----------
    positions : (P, 3) float64
        Where the matrix is evaluated [m] (the rest positions give the small-vibration matrix).
    springs : (S, 2) int
        Spring end indices.
    rest_length : (S,) float64
        Rest lengths l0 [m].
    stiffness : (S,) float64
        Spring constants [N/m].
    """
    positions = np.asarray(positions, dtype=np.float64)
    i, j = springs[:, 0].astype(np.int64), springs[:, 1].astype(np.int64)
    d = positions[j] - positions[i]
    length = np.linalg.norm(d, axis=1)
    n = d / np.maximum(length, 1e-300)[:, None]
    geo = 1.0 - rest_length / np.maximum(length, 1e-300)
    if clamp:
        geo = np.maximum(geo, 0.0)
    nn = n[:, :, None] * n[:, None, :]
    blocks = stiffness[:, None, None] * (nn + geo[:, None, None] * (np.eye(3)[None] - nn))
    rows, cols, vals = [], [], []
    a, b = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    for p, q, sign in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
        rows.append((3 * p[:, None, None] + a[None]).ravel())
        cols.append((3 * q[:, None, None] + b[None]).ravel())
        vals.append((sign * blocks).ravel())
    size = 3 * positions.shape[0]
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(size, size)
    )


def omega_max(positions, springs, rest_length, stiffness, masses, *, pinned=None):
    """Largest angular frequency [rad/s] of small vibrations about ``positions``.

    Solves the largest eigenvalue of ``M⁻¹ K`` (free particles only) with ARPACK; for tiny
    systems a dense solve. Springs are linearised at ``positions`` (the rest state gives
    ``K = Σ k n nᵀ``).

    Parameters
    ----------
    masses : (P,) float64 or float
        Particle masses [kg].
    pinned : (P,) bool, optional
        Pinned particles are removed from the eigenproblem.
    """
    p_count = positions.shape[0]
    k = stiffness_matrix(positions, springs, rest_length, stiffness)
    m = np.broadcast_to(np.asarray(masses, dtype=np.float64), (p_count,))
    free = np.ones(p_count, dtype=bool) if pinned is None else ~np.asarray(pinned, dtype=bool)
    dof = np.repeat(free, 3)
    inv_sqrt_m = np.repeat(1.0 / np.sqrt(m), 3)[dof]
    k = k[dof][:, dof]
    d = sp.diags(inv_sqrt_m)
    a = (d @ k @ d).tocsr()
    if a.shape[0] <= 300:
        lam = float(np.linalg.eigvalsh(a.toarray())[-1])
    else:
        lam = float(spla.eigsh(a, k=1, which="LA", return_eigenvectors=False, tol=1e-6)[0])
    return math.sqrt(max(lam, 0.0))


def stability_bound(integrator, omega, *, verlet_friction=0.01):
    """Largest stable step [s] of an explicit integrator for an undamped mode of frequency ω.

    semi-implicit Euler: 2/ω. Verlet with friction f (x⁺ = (2−f)x − (1−f)x⁻ + a h²): the
    characteristic roots stay in the unit circle while ω²h² ≤ 4 − 2f. Classic RK4: its
    stability region meets the imaginary axis at ±2√2. Implicit integrators: ``inf``.
    """
    if integrator == "semi-implicit-euler":
        return 2.0 / omega
    if integrator == "verlet":
        return math.sqrt(4.0 - 2.0 * verlet_friction) / omega
    if integrator == "rk4":
        return 2.0 * math.sqrt(2.0) / omega
    return math.inf


def lattice_moduli(spacing, stiffness_by_class):
    """Continuum elastic constants of a simple cubic mass-spring lattice (a Cauchy solid).

    ``C_ijkl = (1/h³) Σ_springs-per-particle k l² n_i n_j n_k n_l``. Per particle there are 3
    axis springs (l = h), 6 face diagonals (l = h√2) and 4 body diagonals (l = h√3).

    Parameters
    ----------
    spacing : float
        Lattice spacing h [m].
    stiffness_by_class : (3,) sequence of float
        k of the axis, face-diagonal and body-diagonal springs [N/m] (0 for an absent class:
        6 neighbours = (k, 0, 0), 18 = (k, k, 0), 26 = (k, k, k)).

    Returns
    -------
    dict
        ``c11``, ``c12`` (= c44) [Pa], ``young`` E along an axis [Pa], ``poisson`` ν.
        A 6-neighbour lattice has no shear stiffness (c12 = 0): E = c11 and ν = 0, and it cannot
        carry a bending load without the diagonals.
    """
    k1, k2, k3 = (float(v) for v in stiffness_by_class)
    h = float(spacing)
    c11 = (k1 + 2.0 * k2 + 4.0 / 3.0 * k3) / h
    c12 = (k2 + 4.0 / 3.0 * k3) / h
    young = (c11 - c12) * (c11 + 2.0 * c12) / (c11 + c12)
    return {"c11": c11, "c12": c12, "young": young, "poisson": c12 / (c11 + c12)}


def cantilever_deflection(*, length, side, young, poisson, line_load):
    """Tip deflection [m] of a clamped square bar under a uniform load.

    Euler–Bernoulli ``q L⁴ / (8 E I)`` with ``I = a⁴/12``, plus Timoshenko's shear term
    ``q L² / (2 κ G A)`` (κ = 5/6, G = E / (2(1+ν))).

    Parameters
    ----------
    length, side : float
        Bar length L and square cross-section side a [m].
    line_load : float
        Load per unit length q [N/m] (ρ g A for self-weight).
    """
    inertia = side**4 / 12.0
    area = side * side
    shear = young / (2.0 * (1.0 + poisson))
    bending = line_load * length**4 / (8.0 * young * inertia)
    return bending + line_load * length**2 / (2.0 * (5.0 / 6.0) * shear * area)


def potential_energy(positions, springs, rest_length, stiffness, masses, gravity):
    """Spring + gravity potential [J] (gravity measured from y = 0, ``-m g·x``)."""
    d = positions[springs[:, 1]] - positions[springs[:, 0]]
    stretch = np.linalg.norm(d, axis=1) - rest_length
    spring = 0.5 * float(np.sum(stiffness * stretch * stretch))
    grav = -float(np.sum(np.asarray(masses)[:, None] * positions * np.asarray(gravity)[None]))
    return spring + grav


def static_equilibrium(
    rest_positions,
    springs,
    rest_length,
    stiffness,
    masses,
    gravity,
    pinned,
    *,
    tolerance=1e-8,
    max_iterations=40,
):
    """Static equilibrium of the discrete lattice under gravity, solved directly.

    Newton's method on the total potential energy (springs + gravity) over the free particles,
    sparse direct solves, backtracking line search. Pinned particles stay at their rest position.

    Parameters
    ----------
    rest_positions : (P, 3) float64
        Start and pinned positions [m].
    springs, rest_length, stiffness
        As :func:`stiffness_matrix`.
    masses : (P,) float64
        [kg].
    gravity : (3,) float64
        [m/s²].
    pinned : (P,) bool or (P, 3) bool
        Fixed particles, or fixed coordinates (a frictionless floor fixes only ``y``); at least
        enough of them to remove rigid motions.
    tolerance : float
        Stop when the largest residual force is below ``tolerance × max |m g|``.

    Returns
    -------
    (P, 3) float64
        The equilibrium positions [m].
    """
    x = np.array(rest_positions, dtype=np.float64)
    m = np.broadcast_to(np.asarray(masses, dtype=np.float64), (x.shape[0],))
    g = np.asarray(gravity, dtype=np.float64)
    pinned = np.asarray(pinned, dtype=bool)
    free = ~np.broadcast_to(pinned[:, None] if pinned.ndim == 1 else pinned, x.shape).ravel()
    i, j = springs[:, 0].astype(np.int64), springs[:, 1].astype(np.int64)
    weight = m[:, None] * g[None]
    scale = max(float(np.abs(weight).max()), 1e-300)

    def residual(pos):
        d = pos[j] - pos[i]
        length = np.linalg.norm(d, axis=1)
        f = (stiffness * (length - rest_length) / np.maximum(length, 1e-300))[:, None] * d
        force = weight.copy()
        np.add.at(force, i, f)
        np.add.at(force, j, -f)
        return force.ravel()

    def energy(pos):
        return potential_energy(pos, springs, rest_length, stiffness, m, g)

    for _ in range(max_iterations):
        r = residual(x)
        if np.abs(r[free]).max() < tolerance * scale:
            return x
        e0 = energy(x)
        # The full Hessian converges quadratically near the (small-strain) solution; if its step
        # does not lower the energy, the clamped, positive semi-definite one always does.
        for clamp in (False, True):
            k = stiffness_matrix(x, springs, rest_length, stiffness, clamp=clamp)[free][:, free]
            # a tiny diagonal keeps zero-stiffness directions (a chain at rest, sideways) solvable
            k = k + sp.eye(k.shape[0]) * (1e-12 * float(np.abs(k.diagonal()).max()))
            dx = spla.spsolve(k.tocsc(), r[free])
            step, accepted = 1.0, False
            for _ls in range(30):
                trial = x.ravel().copy()
                trial[free] += step * dx
                trial = trial.reshape(x.shape)
                if energy(trial) <= e0 + 1e-14 * abs(e0):
                    accepted = True
                    break
                step *= 0.5
            if accepted:
                break
        x = trial
    return x
