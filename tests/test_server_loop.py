"""SimulationLoop without a browser: rate, deadlines, command queue, frames, rest detection.

The loop is tested against a tiny stand-in simulator (only here: it lets a test control how long
a step takes, which a real simulator cannot); the app tests drive the real Simulator.
"""

from __future__ import annotations

import math
import threading
import time
import types

import numpy as np
import pytest
from live import cpu_wait, wait_for

from softbody_server.errors import UserError
from softbody_server.runtime import commands
from softbody_server.runtime.contract import Simulated
from softbody_server.runtime.loop import OUTPUTS, SimulationLoop


class StandInSimulator:
    """Implements the runtime's :class:`Simulated` contract (no mesh); counts output calls."""

    def __init__(self, step_s: float = 0.0, speed: float = 1.0):
        self.params = types.SimpleNamespace(dt=0.01)
        self.paused = False
        self.time = 0.0
        self.topology_version = 0
        self.events: list = []
        self.step_s = step_s
        self.speed = speed
        self.stall_next = 0.0
        self.steps = 0
        self.started: list[float] = []  # each step's start [s, perf_counter]
        outputs = ("mesh", "particle_stress", "spring_stress", "energy", "snapshot")
        self.calls = dict.fromkeys(outputs, 0)
        self.in_step = False
        p = 8
        self.model = types.SimpleNamespace(
            springs=np.array([[0, 1], [1, 2]], np.int32),
            cells=np.arange(8, dtype=np.int32).reshape(1, 8),
            cell_alive=np.ones(1, bool),
            cell_size=0.5,
            rest_positions=np.zeros((p, 3)),
            parts=[],
            obstacles=None,
        )
        self.skin = types.SimpleNamespace(parts=[])
        self.alive = np.ones(p, bool)
        self.positions = np.zeros((p, 3))
        self.rest_vertices = np.zeros((0, 3))

    @property
    def velocities(self):
        v = np.zeros((len(self.alive), 3))
        v[:, 0] = self.speed
        return v

    def step(self):
        if self.paused:  # as the real Simulator: a no-op while paused
            return
        self.in_step = True
        t0 = time.perf_counter()
        if self.stall_next:
            time.sleep(self.stall_next)
            self.stall_next = 0.0
        elif self.step_s:
            time.sleep(self.step_s)
        self.steps += 1
        self.started.append(t0)
        self.time += self.params.dt
        self.positions[:, 1] = self.time
        self.in_step = False

    def visible_faces(self):
        return np.zeros((0, 3), np.int32)

    def particle_stress(self):
        self.calls["particle_stress"] += 1
        return np.zeros(len(self.alive))

    def spring_stress(self):
        self.calls["spring_stress"] += 1
        return np.zeros(2)

    def energy(self):
        self.calls["energy"] += 1
        return {"kinetic": 0.0, "spring": 0.0, "gravity": 0.0, "total": 0.0}

    def output_snapshot(self, energy=True):
        # the outputs are constants: the snapshot's are this simulator's own (counted when read)
        self.calls["snapshot"] += 1
        return self

    def set_params(self, **changes):
        for k, v in changes.items():
            if not np.isfinite(v):
                raise UserError(f"{k}: must be a finite number, got {v}")
            setattr(self.params, k, v)

    def reset(self):
        self.time = 0.0

    def set_local_force(self, indices, force):
        pass

    def clear_local_force(self):
        pass

    def set_global_force(self, force):
        pass

    def cut(self, indices):
        return 0


def test_the_stand_in_and_the_simulator_implement_the_runtime_contract():
    from softbody_server.physics.simulator import Simulator

    assert isinstance(StandInSimulator(), Simulated)
    assert isinstance(Simulator.from_mesh("cube", resolution=2), Simulated)
    assert not isinstance(types.SimpleNamespace(step=lambda: None), Simulated)


def run_for(loop: SimulationLoop, seconds: float) -> None:
    with loop:
        time.sleep(seconds)


def test_holds_the_rate_and_counts_no_misses_when_steps_are_short():
    sim = StandInSimulator(step_s=0.001)
    loop = SimulationLoop(sim, rate=100.0, log_every=0)
    with loop:
        thread = loop._thread.native_id
        waited0 = cpu_wait(thread=thread)
        time.sleep(1.5)
        waited = cpu_wait(thread=thread) - waited0
    # ``waited``: how long the kernel kept the loop's thread runnable but off a CPU (a loaded
    # machine; ~0 on an idle one). A step it delays past its slot is a real miss the loop must
    # count, but not the loop's doing, so each bound below allows for that and no more.
    late = waited / loop.period  # [periods]
    stats, started = loop.stats, np.array(sim.started)
    # Deadline-driven: every 10 ms slot since the first step was stepped or, far behind, skipped
    # (counted): steps track wall time, not 10 ms + step time (which would be 15 slots behind).
    slots = sim.steps - 1 + stats.skipped_steps
    span = (started[-1] - started[0]) / loop.period
    assert abs(slots - span) <= 2 + late, (slots, span, late)
    # A step ends 9 ms before its deadline, so each miss takes 9 ms of delay.
    allowed = 0.05 * sim.steps + waited / (loop.period - sim.step_s)
    assert stats.missed_deadlines < allowed, (stats.missed_deadlines, allowed)
    # The reported rates (the last stats window, 0.2 s or more): 100 Hz and real time, give or
    # take the steps a delay moved into or out of it (the largest lag behind the schedule).
    lag = np.max(started - started[0] - loop.period * np.arange(len(started))) / loop.period
    shift = max(lag, 0.0) / 0.2
    assert 90 - shift <= stats.physics_hz <= 110 + shift, (stats.physics_hz, shift)
    assert stats.real_time_factor == pytest.approx(stats.physics_hz * 0.01, rel=1e-6)


def test_slow_steps_are_counted_as_missed_deadlines():
    sim = StandInSimulator(step_s=0.015)  # longer than the 10 ms period
    loop = SimulationLoop(sim, rate=100.0, log_every=0, max_lag=1000)
    run_for(loop, 1.0)
    assert 40 <= sim.steps <= 70  # no faster than the step allows
    assert loop.stats.missed_deadlines >= sim.steps - 2
    assert loop.stats.real_time_factor < 0.8


def test_far_behind_skips_ahead_instead_of_bursting():
    sim = StandInSimulator(step_s=0.0)
    loop = SimulationLoop(sim, rate=100.0, log_every=0, max_lag=5)
    with loop:
        time.sleep(0.3)
        sim.stall_next = 0.3  # one step takes 30 periods
        time.sleep(0.35)
        before = sim.steps
        time.sleep(0.2)
        after = sim.steps
    # After the stall the loop resumes at 100 Hz (about 20 steps in 0.2 s), not a burst of ~30.
    assert after - before <= 25
    assert loop.stats.skipped_steps >= 20


def test_commands_run_in_order_between_steps():
    sim = StandInSimulator(step_s=0.002)
    loop = SimulationLoop(sim, log_every=0)
    seen: list[tuple[int, bool]] = []
    with loop:
        futures = [loop.submit(lambda s, i=i: seen.append((i, s.in_step)) or i) for i in range(200)]
        results = [f.result(timeout=5) for f in futures]
    assert results == list(range(200))
    assert [i for i, _ in seen] == list(range(200))
    assert not any(in_step for _, in_step in seen)


def test_command_errors_fail_their_future_but_not_the_loop():
    sim = StandInSimulator()
    loop = SimulationLoop(sim, log_every=0)
    with loop:
        bad = loop.send(commands.SetParams({"dt": float("nan")}))
        with pytest.raises(UserError, match="dt"):
            bad.result(timeout=5)
        with pytest.raises(ZeroDivisionError):
            loop.submit(lambda s: 1 / 0).result(timeout=5)
        steps = sim.steps
        assert loop.send(commands.SetParams({"dt": 0.005})).result(timeout=5) is None
        wait_for(lambda: sim.steps > steps, 10, "steps after the errors")
        assert loop.running
    assert sim.params.dt == 0.005


def test_frames_carry_only_requested_outputs_and_are_read_only():
    sim = StandInSimulator()
    loop = SimulationLoop(sim, stream_hz=50, log_every=0)
    with loop:
        sub = loop.subscribe({"positions"})
        frame = sub.wait(timeout=2)
        assert frame is not None
        assert frame.positions.dtype == np.float32 and frame.positions.shape == (8, 3)
        assert frame.mesh_vertices is None and frame.energy is None
        assert sim.calls["mesh"] == 0 and sim.calls["spring_stress"] == 0
        assert sim.calls["snapshot"] == 0
        with pytest.raises(ValueError):
            frame.positions[0, 0] = 1.0
        assert frame.topology.springs.shape == (2, 2)
        sub.outputs = {"mesh", "energy"}
        time.sleep(0.2)
        frame = sub.wait(timeout=2)
        assert frame.mesh_vertices is not None and frame.energy["total"] == 0.0
        with pytest.raises(UserError, match="unknown frame output"):
            sub.outputs = {"colours"}
        sub.close()
        calls = dict(sim.calls)
        time.sleep(0.2)
        assert sim.calls == calls  # nobody subscribed: nothing computed
    assert OUTPUTS >= {"positions", "mesh"}


def test_energy_and_stresses_are_evaluated_once_by_the_thread_that_reads_them():
    sim = StandInSimulator()
    loop = SimulationLoop(sim, stream_hz=50, log_every=0)
    with loop:
        sub = loop.subscribe({"positions", "energy", "particle_stress"})
        frame = sub.wait(timeout=2)
        assert frame is not None
        assert sim.calls["snapshot"] >= 1
        assert sim.calls["energy"] == 0 and sim.calls["particle_stress"] == 0  # nobody read
        readers = [threading.Thread(target=lambda: (frame.energy, frame.particle_stress))
                   for _ in range(4)]  # fmt: skip
        for t in readers:
            t.start()
        for t in readers:
            t.join()
        assert sim.calls["energy"] == 1 and sim.calls["particle_stress"] == 1
        assert frame.energy["total"] == 0.0 and frame.particle_stress.dtype == np.float32
        with pytest.raises(ValueError):
            frame.particle_stress[0] = 1.0
        deadline = time.monotonic() + 60
        while len(loop.history()) < 60 and time.monotonic() < deadline:
            time.sleep(0.05)
        # evaluates what no viewer read, one frame in plot_every (the plot's rate)
        recent = [e for _, _, e in loop.history()[-50:]]
        sub.close()
    sampled = [i for i, e in enumerate(recent) if not math.isnan(e)]
    assert loop.plot_every == 5 and len(sampled) == 10
    assert set(np.diff(sampled)) == {5} and all(recent[i] == 0.0 for i in sampled)


def test_a_snapshot_gives_the_outputs_of_its_moment_after_steps_cuts_and_changes():
    """The snapshot a frame's outputs come from equals the simulator's outputs when it was
    taken, bit for bit, whatever the simulator did since (the volume term is evaluated late)."""
    from softbody_server.physics.simulator import Simulator

    sim = Simulator.from_mesh("cube", resolution=4)
    sim.set_params(volume=True)
    sim.set_global_force((0.0, 0.0, 0.05))
    for _ in range(3):
        sim.step()
    snap = sim.output_snapshot()
    stresses = sim.output_snapshot(energy=False)
    energy, ps, ss = sim.energy(), sim.particle_stress(), sim.spring_stress()
    assert energy["volume"] != 0.0 and ss.any()
    sim.step()
    sim.set_params(stiffness=2 * sim.params.stiffness, particle_mass=0.02,
                   gravity=(0.0, -5.0, 0.0))  # fmt: skip
    sim.cut([0, 1, 2])
    sim.step()
    assert sim.energy() != energy
    assert snap.energy() == energy
    for later in (snap, stresses):
        assert np.array_equal(later.particle_stress(), ps)
        assert np.array_equal(later.spring_stress(), ss)


def test_stream_rate_is_a_fraction_of_the_physics_rate():
    sim = StandInSimulator()
    loop = SimulationLoop(sim, rate=100, stream_hz=50, log_every=0)
    frames = []
    with loop:
        sub = loop.subscribe({"positions"}, callback=frames.append)
        steps0 = sim.steps
        time.sleep(1.2)
        sub.close()
        steps = sim.steps - steps0
    # Every second step (100 Hz / 50 Hz) is published, however many steps a loaded machine let
    # it take (the rate itself is the rate test's), except that a step behind schedule defers
    # its frame to the next (each missed deadline at most one frame).
    assert steps > 20
    missed = loop.stats.missed_deadlines
    assert steps / 2 - missed - 2 <= len(frames) <= steps / 2 + 2, (len(frames), steps, missed)
    assert all(b.index > a.index for a, b in zip(frames, frames[1:], strict=False))


def test_behind_schedule_frames_wait_for_a_step_on_time_up_to_one_stream_period():
    """Steps longer than the slot (always behind): each frame waits one stream period more, so
    the catch-up steps do not also pay for frames (every 4th step at 100 / 50 Hz, not every
    2nd); the viewers still get frames."""
    sim = StandInSimulator(step_s=0.012)
    loop = SimulationLoop(sim, rate=100, stream_hz=50, log_every=0, max_lag=1000)
    frames = []
    with loop:
        sub = loop.subscribe({"positions"}, callback=frames.append)
        time.sleep(0.1)
        steps0, frames0 = sim.steps, len(frames)
        time.sleep(1.0)
        sub.close()
        steps, published = sim.steps - steps0, len(frames) - frames0
    assert steps > 20
    assert published == pytest.approx(steps / 4, abs=2), (published, steps)


def test_a_version_bump_that_keeps_the_model_keeps_the_topology():
    """A Reset without cuts bumps the simulator's topology version but restores the same model:
    the loop keeps its Topology (viewers keep their scene); a new model (a cut) makes a new one."""
    sim = StandInSimulator()
    loop = SimulationLoop(sim, log_every=0)
    with loop:
        first = loop.topology
        loop.submit(lambda s: setattr(s, "topology_version", s.topology_version + 1)).result(5)
        loop.submit(lambda s: None).result(5)  # one more turn of the loop
        assert loop.topology is first
        cut = types.SimpleNamespace(**vars(sim.model))
        cut.springs = sim.model.springs[:1]

        def replace(s):
            s.model = cut
            s.topology_version += 1

        loop.submit(replace).result(5)
        wait_for(lambda: loop.topology is not first, 5, "a new topology")
        assert loop.topology.spring_count == 1
        assert loop.topology.version == first.version + 2


def test_rest_stops_frames_and_a_command_resumes_them():
    sim = StandInSimulator(speed=0.0)
    loop = SimulationLoop(sim, rest_seconds=0.2, log_every=0)
    frames = []
    with loop:
        loop.subscribe({"positions"}, callback=frames.append)
        wait_for(lambda: loop.at_rest, 10, "rest")
        n = len(frames)
        time.sleep(0.3)
        assert len(frames) <= n + 1  # at most the final "at rest" frame
        sim.speed = 1.0
        loop.send(commands.SetParams({"dt": 0.01})).result(timeout=10)
        wait_for(lambda: not loop.at_rest and len(frames) >= n + 10, 10, "frames again")


def test_paused_loop_does_not_step_and_single_step_advances_one():
    sim = StandInSimulator()
    loop = SimulationLoop(sim, log_every=0)
    with loop:
        loop.send(commands.SetPaused(True)).result(timeout=2)
        time.sleep(0.05)
        n = sim.steps
        time.sleep(0.3)
        assert sim.steps == n
        loop.send(commands.StepOnce()).result(timeout=2)
        assert sim.steps == n + 1
        loop.send(commands.SetPaused(False)).result(timeout=10)
        wait_for(lambda: sim.steps > n + 5, 10, "steps again")


def test_replace_simulator_failure_keeps_the_current_body():
    sim = StandInSimulator()
    loop = SimulationLoop(sim, log_every=0)

    def broken():
        raise UserError("broken.obj: not a mesh")

    with loop:
        with pytest.raises(UserError, match="broken.obj"):
            loop.send(commands.Reload(broken)).result(timeout=2)
        assert loop.simulator is sim
        other = StandInSimulator()
        loop.send(commands.Reload(lambda: other)).result(timeout=10)
        wait_for(lambda: other.steps > 0, 10, "the new simulator stepping")
        assert loop.simulator is other
        assert loop.topology.version >= 1_000_000


def test_submit_from_many_threads():
    sim = StandInSimulator()
    loop = SimulationLoop(sim, log_every=0)
    counter = []
    with loop:
        threads = [
            threading.Thread(
                target=lambda: [loop.submit(lambda s: counter.append(1)) for _ in range(50)]
            )
            for _ in range(4)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        loop.submit(lambda s: None).result(timeout=2)
    assert len(counter) == 200


def test_protocol_messages_map_onto_the_same_commands_the_viewer_sends():
    from softbody_server import protocol as p

    idx = np.array([3, 1], np.int32)
    push = commands.from_message(p.LocalForce(indices=idx, direction=(0.0, 0.0, -2.0), strength=4))
    assert isinstance(push, commands.SetLocalForce)
    assert push.indices.dtype == np.int64 and list(push.indices) == [3, 1]
    np.testing.assert_array_equal(push.force, [0.0, 0.0, -4.0])
    assert commands.from_message(p.LocalForce(indices=idx[:0], direction=(1, 0, 0), strength=1)) \
        == commands.ClearLocalForce()  # fmt: skip
    with pytest.raises(UserError, match="zero vector"):
        commands.from_message(p.LocalForce(indices=idx, direction=(0, 0, 0), strength=1))
    assert isinstance(commands.from_message(p.Cut(indices=idx)), commands.Cut)
    assert commands.from_message(p.SetParams(changes={"dt": 0.005})).changes == {"dt": 0.005}
    np.testing.assert_array_equal(
        commands.from_message(p.GlobalForce(force=(1.0, 2.0, 3.0))).force, [1.0, 2.0, 3.0]
    )
    assert commands.from_message(p.Ping(id=1, client_time=0.0)) is None
    sim = StandInSimulator()
    commands.apply(commands.TogglePause(), sim)
    assert sim.paused
    commands.apply(commands.StepOnce(), sim)
    assert sim.paused and sim.steps == 1
    with pytest.raises(TypeError):
        commands.apply(commands.Reload(lambda: sim), sim)  # the loop swaps simulators itself


# ------------------------------------------------------------------ the slot budget (issue 10/15)
def test_budget_carries_an_explained_lateness_into_the_catch_up_steps():
    from softbody_server.runtime.budget import SlotBudget

    b = SlotBudget()
    b._slot_wait = 0.025  # a 25 ms wait for the CPU ...
    assert b.end_slot(0.024)  # ... explains a 24 ms late step
    assert b.end_slot(0.016)  # the catch-up steps start late because of it: explained too
    assert b.end_slot(0.008)
    assert b.end_slot(-0.001)  # caught up: nothing carried
    b._slot_wait = 0.001
    assert not b.end_slot(0.004)  # 3 ms of the server's own
    assert not b.end_slot(0.002)  # its catch-up step: the server's too, but no new lateness
    assert (b.missed, b.explained) == (5, 3)
    assert b.unexplained_late_s == pytest.approx(0.003)


def test_budget_tells_a_gil_holder_waiting_for_the_cpu_from_the_servers_own_lateness():
    from softbody_server.runtime.budget import SlotBudget

    b = SlotBudget()
    b._other_wait = lambda: 0.010  # another thread (holding the GIL) waited 10 ms for a CPU
    b._slot_wait, b._slot_blocked = 0.001, 0.006  # this one waited 1 ms, was blocked 6 ms
    assert not b.end_slot(0.005)  # 4 ms late beyond its own wait ...
    assert b.gil_explained == 1  # ... within the blocked time while the holder waited
    assert b.end_slot(-0.001)
    b._other_wait = lambda: 0.0  # nobody waited: the server's own
    b._slot_wait, b._slot_blocked = 0.001, 0.006
    assert not b.end_slot(0.005)
    assert b.gil_explained == 1 and b.snapshot()["missed_unexplained_gil_holder_waited"] == 1


def test_budget_counts_a_slow_step_as_the_servers_own_miss():
    """A step that sleeps 15 ms (longer than the slot, using no CPU) misses every deadline, and
    the budget says it was not CPU wait: blocked or waiting, not running."""
    sim = StandInSimulator(step_s=0.015)
    loop = SimulationLoop(sim, rate=100.0, log_every=0, max_lag=1000)
    run_for(loop, 1.0)
    b = loop.budget.snapshot()
    assert b["missed"] >= sim.steps - 2
    assert b["missed_explained_by_cpu_wait"] + b["missed_unexplained"] == b["missed"]
    assert b["missed_unexplained"] >= 1
    assert b["step_blocked_s"] + b["step_wait_s"] >= 0.95 * 0.015 * sim.steps
    assert b["step_run_s"] < 0.5 * b["step_wall_s"]
    assert loop.stats.missed_unexplained == b["missed_unexplained"]


def test_budget_explains_misses_from_a_cpu_shared_with_busy_processes():
    """The loop's thread pinned to one CPU with two busy processes: a 4 ms step of real work
    takes about three times as long and misses, and the budget finds the CPU wait behind it."""
    import os
    import subprocess
    import sys

    if not hasattr(os, "sched_setaffinity") or not os.path.exists("/proc/self/schedstat"):
        pytest.skip("needs Linux's affinity and schedstat")
    cpu = min(os.sched_getaffinity(0))

    class Busy(StandInSimulator):
        def step(self):
            end = time.thread_time() + 0.004  # CPU time: 4 ms of work however long it waits
            while time.thread_time() < end:
                pass
            super().step()

    spin = f"import os\nos.sched_setaffinity(0, {{{cpu}}})\nprint(flush=True)\nwhile True: pass"
    busy = [subprocess.Popen([sys.executable, "-c", spin], stdout=subprocess.PIPE) for _ in "ab"]
    try:
        for p in busy:
            p.stdout.readline()  # spinning on that CPU (a loaded machine starts Python slowly)
        sim = Busy()
        loop = SimulationLoop(sim, rate=100.0, log_every=0, max_lag=1000)
        with loop:
            os.sched_setaffinity(loop._thread.native_id, {cpu})
            time.sleep(0.3)
            b0 = loop.budget.snapshot()
            time.sleep(1.5)
            b1 = loop.budget.snapshot()
    finally:
        for p in busy:
            p.kill()
            p.wait()
    missed = b1["missed"] - b0["missed"]
    explained = b1["missed_explained_by_cpu_wait"] - b0["missed_explained_by_cpu_wait"]
    assert missed >= 20, (missed, b1)
    assert explained >= 0.8 * missed, (explained, missed)
    assert b1["step_wait_s"] - b0["step_wait_s"] > b1["step_run_s"] - b0["step_run_s"]


def test_nice_sets_the_simulation_threads_priority_only():
    import os

    if not hasattr(os, "setpriority"):
        pytest.skip("no per-thread nice value on this system")
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    loop = SimulationLoop(StandInSimulator(), log_every=0, nice=base + 3)  # raising: always allowed
    with loop:
        wait_for(lambda: loop.stats.steps > 0, 10, "steps")
        assert os.getpriority(os.PRIO_PROCESS, loop._thread.native_id) == base + 3
        assert loop.nice_refused is None
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base
