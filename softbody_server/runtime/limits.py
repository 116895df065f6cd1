"""What a viewer may ask of the server: the operator's limits, checked before a command runs."""

from __future__ import annotations

import dataclasses

from softbody_server.errors import UserError


@dataclasses.dataclass(frozen=True)
class ClientLimits:
    """What a viewer (browser or native client) may ask of the server: the operator's
    ``softbody serve --max-particles / --max-substeps``. A request over them is refused with a
    notice that says why; the body and the parameters stay. The operator's own command line is
    not a request (it may go beyond, with a warning)."""

    max_particles: int = 30_000  # a body a viewer reloads [particles]
    max_substeps: int = 100  # a fixed substep count a viewer sets
    #: a substep change is refused when the measured step cost predicts more than this many
    #: frame periods per frame (the loop would stall)
    stall_periods: float = 2.0

    def check_params(self, changes, loop) -> None:
        sub = changes.get("substeps")
        if isinstance(sub, int) and not isinstance(sub, bool):
            if sub > self.max_substeps:
                raise UserError(
                    f"substeps: {sub} is over this server's limit of {self.max_substeps} "
                    "(softbody serve --max-substeps)"
                )
            stats = loop.stats
            now = max(int(loop.last_substeps), 1)
            if stats.step_ms > 0 and sub > now:
                predicted = stats.step_ms * sub / now
                budget = self.stall_periods * 1e3 * loop.period
                if predicted > budget:
                    raise UserError(
                        f"substeps: {sub} would take about {predicted:.0f} ms per "
                        f"{1e3 * loop.period:.0f} ms frame (measured {stats.step_ms:.1f} ms at "
                        f"{now}); refused so that the simulation keeps its rate"
                    )

    def check_body(self, simulator) -> None:
        n = int(simulator.model.particle_count)
        if n > self.max_particles:
            raise UserError(
                f"reload: {n} particles is over this server's limit of {self.max_particles} "
                "(softbody serve --max-particles); choose a coarser grid"
            )
