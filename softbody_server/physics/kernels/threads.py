"""How many threads a parallel kernel runs on: one, or all, chosen from measured step times.

Shared by every parallel launch (the explicit solvers' fused step, the volume and contact terms).
"""

from __future__ import annotations

import time

import numba
import numpy as np

# particles: below this the serial kernel is used. Parallel wins on an idle machine from ~500
# particles (13^3: 0.055 vs 0.08 ms), but on a loaded one a two-thread step waits for its slowest
# thread (frames of 60+ ms seen at 500 particles); serial keeps small bodies steady.
SERIAL_BELOW = 3000

# Parallel loops hand out blocks dynamically, CHUNK blocks at a time: on a shared machine a
# statically split step waits for a descheduled thread's whole half (measured at 47^3 with the
# machine loaded: median 4.1 ms static, 2.5 ms with chunks of 4 blocks; minimum 1.3 ms both).
CHUNK = 4


class ThreadTuner:
    """Chooses 1 or all threads for the parallel step from measured step times.

    On an idle machine two threads halve the step (47^3: 1.3 vs 2.6 ms); on a shared one a
    two-thread step waits at its barrier for a descheduled thread and takes a scheduler quantum
    (47^3 measured at a steady 8.0 ms median, 2.9 ms on one thread). The tuner keeps the median
    of the last few per-substep times of each choice, uses the faster one, and re-measures the
    other for ``TRY`` calls every ``EVERY`` calls, so it follows the machine's load.
    """

    EVERY = 64
    TRY = 3
    KEEP = 7

    def __init__(self, max_threads: int):
        self.options = (max_threads, 1) if max_threads > 1 else (1,)
        self.samples: dict[int, list[float]] = {t: [] for t in self.options}
        self.calls = 0

    def best(self) -> int:
        medians = {t: float(np.median(v)) for t, v in self.samples.items() if v}
        return min(medians, key=medians.get) if medians else self.options[0]

    def choose(self) -> int:
        self.calls += 1
        if len(self.options) == 1:
            return self.options[0]
        for t in self.options:
            if len(self.samples[t]) < self.TRY:
                return t
        best = self.best()
        if self.calls % self.EVERY < self.TRY:
            return next(t for t in self.options if t != best)
        return best

    def record(self, threads: int, seconds: float) -> None:
        v = self.samples[threads]
        v.append(seconds)
        if len(v) > self.KEEP:
            del v[0]


ADAPTIVE_THREADS = True  # False: always numba.get_num_threads() (``softbody bench --threads``)


def run_tuned(tuner: ThreadTuner, parallel: bool, kernel, args, chunk: int, steps: int = 1,
              single: tuple | None = None):  # fmt: skip
    """``kernel(*args)`` (a parallel kernel) on one thread, or on the thread count ``tuner``
    picks from measured times, with dynamic chunks of ``chunk``; the time per step (the call
    ran ``steps`` of them; 0: not recorded) goes back to the tuner. Returns the kernel's value.
    ``single = (kernel1, args1)``: what runs instead when the choice is one thread (a serial
    kernel that relies on walking its blocks in order, with the same results)."""
    before = numba.get_num_threads()
    if not parallel:
        threads = 1
    elif ADAPTIVE_THREADS:
        threads = tuner.choose()
    else:
        threads = before
    numba.set_num_threads(min(threads, before))
    try:
        t0 = time.perf_counter()
        if single is not None and min(threads, before) == 1:
            out = single[0](*single[1])
        else:
            with numba.parallel_chunksize(chunk):
                out = kernel(*args)
        if parallel and ADAPTIVE_THREADS and steps > 0:
            tuner.record(threads, (time.perf_counter() - t0) / steps)
        return out
    finally:
        numba.set_num_threads(before)
