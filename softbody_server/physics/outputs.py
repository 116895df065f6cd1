"""What a simulator reports: spring lengths and stress, energy, speeds, the deformed skin.

:class:`Outputs` is mixed into :class:`~softbody_server.physics.simulator.Simulator`; it reads
``self.model``, ``self.state``, ``self.params`` and ``self.skin`` only.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from softbody_server.physics.kernels import checks as kn
from softbody_server.physics.kernels import outputs as ko
from softbody_server.physics.state import aligned_like

STRAIN_RED = 0.1  # |strain| shown as stress 1 ("very red")


class Outputs:
    @property
    def positions(self) -> np.ndarray:
        """``(P, 3)`` [m] view of the current positions (model dtype)."""
        return self.state.positions

    @property
    def velocities(self) -> np.ndarray:
        """``(P, 3)`` [m/s] view of the current velocities (model dtype)."""
        return self.state.velocities

    @property
    def alive(self) -> np.ndarray:
        """``(P,) bool``: False for particles removed by a cut."""
        return self.model.alive

    @property
    def rest_vertices(self) -> np.ndarray:
        """``(V, 3) float32`` [m] the attached meshes at rest (world frame)."""
        return self.skin.rest_vertices

    def spring_lengths(self) -> np.ndarray:
        """``(S,) float64`` [m] current length of each live spring."""
        return spring_lengths_at(self.model, self.state.x)

    def spring_stress(self) -> np.ndarray:
        """``(S,) float32``: |strain| / 0.1 per live spring (0 at rest, 1 = 10 % strain)."""
        return spring_stress_at(self.model, self.state.x)

    def particle_stress(self) -> np.ndarray:
        """``(P,) float32``: mean stress of a particle's springs (0 for none)."""
        return particle_stress_at(self.model, self.state.x)

    def output_snapshot(self, energy: bool = True) -> OutputSnapshot:
        """What :meth:`energy` (``energy``: else the stresses only), :meth:`particle_stress` and
        :meth:`spring_stress` return now, to be evaluated later on any thread
        (:class:`OutputSnapshot`)."""
        return OutputSnapshot(self, energy)

    def mesh_vertices(self) -> tuple[np.ndarray, np.ndarray]:
        """Deformed mesh ``(vertices (V, 3) float32, normals (V, 3) float32)``."""
        return self.skin.embed(self.state.positions)

    def vertex_visible(self) -> np.ndarray:
        """``(V,) bool``: a vertex is shown while its cell is alive."""
        return self.skin.vertex_visible(self.model.cell_alive)

    def visible_faces(self) -> np.ndarray:
        """``(F', 3) int32`` faces whose three vertices still have a live cell."""
        return self.skin.visible_faces(self.model.cell_alive)

    def energy(self) -> dict[str, float]:
        """``kinetic``, ``spring``, ``gravity`` (relative to y = 0) and ``total`` [J]."""
        p = self.params
        terms = {t.kind: (lambda t=t: t.energy(self.state.x)) for t in self._arrays.terms}
        return energy_at(self.model, self.state.x, self.state.v, p.particle_mass, p.stiffness,
                         p.gravity, terms)  # fmt: skip

    def obstacle_distance(self) -> np.ndarray:
        """``(P_live,)`` smallest signed distance [m] of each live particle to the obstacles
        (+inf without obstacles)."""
        obs = self._arrays.obstacles
        x = np.asarray(self.state.positions, np.float64)[self.model.alive]
        if obs is None:
            return np.full(x.shape[0], np.inf)
        return obs.signed_distance(x, self.time)

    def max_speed(self) -> float:
        """Largest particle speed [m/s]."""
        if self.model.particle_count == 0:
            return 0.0
        return float(kn.max_speed_kernel(self.state.v))

    def _effect_names(self) -> list[str]:
        """The compiled-in kernel effects (``local_force`` only while a viewer or script pushes:
        the force terms ride on that flag) and the force terms and obstacles by name."""
        names = [k for k, v in self._arrays.effects._asdict().items() if v]
        if not self.control.local_active and "local_force" in names:
            names.remove("local_force")
        names += [t.kind for t in self._arrays.terms]
        if self._arrays.obstacles is not None:
            names.append("obstacles")
        return names

    def describe(self) -> dict[str, Any]:
        """Particle/spring/cell counts, integrator, dt, substeps (for CLIs and viewers)."""
        return {
            "particles": int(self.model.alive.sum()),
            "springs": self.model.spring_count,
            "cells": int(self.model.cell_alive.sum()),
            "integrator": self.params.integrator,
            "integrator_in_use": self.integrator_in_use,  # what "auto" chose
            "dt": self.params.dt,
            "substeps": self.substep_count(),
            "effects": self._effect_names(),
        }


def spring_lengths_at(model, X) -> np.ndarray:
    """``(S,) float64`` [m] the length of each of ``model``'s springs at ``X (3, P)``."""
    out = np.empty(model.spring_count, np.float64)
    kn.spring_lengths(X, model.springs, out)
    return out


def spring_stress_at(model, X) -> np.ndarray:
    """:meth:`Outputs.spring_stress` of ``model`` at ``X`` (one compiled pass)."""
    out = np.empty(model.spring_count, np.float32)
    ko.spring_stress(X, model.springs, model.rest_length, STRAIN_RED, out)
    return out


def particle_stress_at(model, X) -> np.ndarray:
    """:meth:`Outputs.particle_stress` of ``model`` at ``X`` (two compiled passes)."""
    out = np.zeros(model.particle_count, np.float32)
    if model.spring_count:
        ko.particle_stress(spring_stress_at(model, X), model.slot_spring, out)
    return out


_BUFFERS = threading.local()


def _energy_buffers(n: int, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """This thread's scratch for :func:`energy_at` (at least ``n``, ``n`` and ``s`` float64):
    kept, so that an energy does not fault in fresh pages for megabytes of temporaries."""
    bufs = getattr(_BUFFERS, "arrays", None)
    if bufs is None or len(bufs[0]) < n or len(bufs[2]) < s:
        n0, s0 = (len(bufs[0]), len(bufs[2])) if bufs is not None else (0, 0)
        n, s = max(n, n0), max(s, s0)
        bufs = _BUFFERS.arrays = (np.empty(n), np.empty(n), np.empty(s))
    return bufs


def energy_at(model, X, V, mass, stiffness, gravity, terms) -> dict[str, float]:
    """:meth:`Outputs.energy` of ``model`` at ``X``, ``V (3, P)`` with these parameters;
    ``terms``: each force term's kind -> a function returning its energy [J]. One compiled
    pass (:func:`~softbody_server.physics.kernels.outputs.energy_terms`) writes the terms; numpy
    sums them, so the values are those of the numpy expression it replaced, bit for bit."""
    P, S = X.shape[1], model.spring_count
    kin, grav, spr = _energy_buffers(3 * P, S)
    g = np.asarray(gravity, np.float64)
    na, nm = ko.energy_terms(X, V, model.alive, model.pinned, g, model.springs,
                             model.rest_length, model.stiffness_scale, kin, grav, spr)  # fmt: skip
    # numpy sums the terms exactly as it summed the old expression's (3, n) and (S,) arrays
    kinetic = 0.5 * mass * float(kin[: 3 * na].sum())
    spring = 0.5 * stiffness * float(spr[:S].sum()) if S else 0.0
    gravity = -mass * float(grav[: 3 * nm].sum())
    energies = {kind: term() for kind, term in terms.items()}
    volume = energies.get("volume", 0.0)
    contact = energies.get("contacts", 0.0)
    return {
        "kinetic": kinetic,
        "spring": spring,
        "gravity": gravity,
        "volume": volume,
        "contact": contact,
        "total": kinetic + spring + gravity + volume + contact,
    }


class OutputSnapshot:
    """A simulator's energy and stresses as they are when this is made, evaluated later, on
    any thread (the viewers' frames: :class:`~softbody_server.runtime.frames.Lazy`).

    It holds private copies of the positions and velocities, the model (never changed: a cut or
    a neighbourhood change replaces it), the parameters the energy reads (by value:
    ``set_params`` changes them in place) and the volume term (rebuilt, not changed, on a cut
    or a change of stiffness). The other terms' energies are taken now: the contact term's
    rebuilds its grid in arrays the step uses. The kernels it runs are serial (no numba
    parallel kernel), so a viewer thread may run them while the simulation thread steps; the
    copies stay writeable, so they meet the kernels' compiled types."""

    def __init__(self, sim, energy: bool = True):
        self.model = sim.model
        self.x = aligned_like(sim.state.x)
        self.x[...] = sim.state.x
        self.energy_args = None
        if energy:
            p = sim.params
            v = aligned_like(sim.state.v)
            v[...] = sim.state.v
            terms = {}
            for t in sim._arrays.terms:
                if t.kind == "volume":
                    terms[t.kind] = lambda t=t: t.energy(self.x)
                else:
                    value = t.energy(sim.state.x)
                    terms[t.kind] = lambda value=value: value
            gravity = np.array(p.gravity, np.float64)
            self.energy_args = (v, p.particle_mass, p.stiffness, gravity, terms)

    def energy(self) -> dict[str, float]:
        """:meth:`Outputs.energy` when this was made (made with ``energy=True``)."""
        return energy_at(self.model, self.x, *self.energy_args)

    def spring_stress(self) -> np.ndarray:
        return spring_stress_at(self.model, self.x)

    def particle_stress(self) -> np.ndarray:
        return particle_stress_at(self.model, self.x)
