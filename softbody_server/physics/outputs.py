"""What a simulator reports: spring lengths and stress, energy, speeds, the deformed skin.

:class:`Outputs` is mixed into :class:`~softbody_server.physics.simulator.Simulator`; it reads
``self.model``, ``self.state``, ``self.params`` and ``self.skin`` only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from softbody_server.physics.kernels import checks as kn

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
        out = np.empty(self.model.spring_count, np.float64)
        kn.spring_lengths(self.state.x, self.model.springs, out)
        return out

    def spring_stress(self) -> np.ndarray:
        """``(S,) float32``: |strain| / 0.1 per live spring (0 at rest, 1 = 10 % strain)."""
        m = self.model
        if m.spring_count == 0:
            return np.zeros(0, np.float32)
        strain = np.abs(self.spring_lengths() / m.rest_length - 1.0)
        return (strain / STRAIN_RED).astype(np.float32)

    def particle_stress(self) -> np.ndarray:
        """``(P,) float32``: mean stress of a particle's springs (0 for none)."""
        m = self.model
        ss = self.spring_stress()
        tab = m.slot_spring
        has = tab >= 0
        if ss.size == 0:
            return np.zeros(m.particle_count, np.float32)
        vals = np.where(has, ss[np.maximum(tab, 0)], 0).sum(axis=0)
        cnt = has.sum(axis=0)
        return (vals / np.maximum(cnt, 1)).astype(np.float32)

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
        m = self.model
        p = self.params
        alive = m.alive
        v = self.state.v[:, alive].astype(np.float64)
        x = self.state.x[:, alive].astype(np.float64)
        kinetic = 0.5 * p.particle_mass * float((v * v).sum())
        if m.spring_count:
            ext = self.spring_lengths() - m.rest_length
            spring = 0.5 * p.stiffness * float((m.stiffness_scale * ext * ext).sum())
        else:
            spring = 0.0
        g = np.asarray(p.gravity, np.float64)
        movable = ~m.pinned[alive]
        gravity = -p.particle_mass * float((g[:, None] * x[:, movable]).sum())
        terms = {t.kind: t.energy(self.state.x) for t in self._arrays.terms}
        volume = terms.get("volume", 0.0)
        contact = terms.get("contacts", 0.0)
        return {
            "kinetic": kinetic,
            "spring": spring,
            "gravity": gravity,
            "volume": volume,
            "contact": contact,
            "total": kinetic + spring + gravity + volume + contact,
        }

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
