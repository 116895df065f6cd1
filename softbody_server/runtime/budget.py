"""Where each slot of the simulation thread goes, and which missed deadlines a loaded machine
explains (issues 10 and 15: "100 Hz with < 1 % missed deadlines" on a shared machine).

Linux keeps, per thread, the time it ran on a CPU and the time it was *runnable but waiting for
a CPU* (``/proc/self/task/TID/schedstat``: run ns, wait ns, timeslices). :class:`SlotBudget`
reads both at each phase boundary of a slot (sleep, commands, step, publish, the rest) and splits
each phase's wall time into

- ``run``: on a CPU (the work itself, or the deadline spin);
- ``wait``: runnable, withheld by the machine (other processes: not the server's doing);
- ``blocked``: neither: waiting for the GIL held by another thread of the server (a viewer's
  streamer, viser's event loop), for a lock, or for the kernel's worker threads (whose own
  CPU wait during the step is counted as the step's ``wait``). The sleep phase's intended sleep
  is not ``blocked``: its ``blocked`` is a late wake-up that is not CPU wait (mostly the GIL
  taken back after the sleep; the timer's slack, tens of microseconds).

A step that ends ``late`` seconds after its deadline is a missed deadline; it is *explained by
CPU wait* when ``late <= wait + carried`` (within :data:`SLACK`): ``wait`` the CPU wait of the
slot (sleep included: a late wake-up), ``carried`` the part of the previous slot's lateness
that was itself explained (a late slot makes the next one start late; the loop catches up one
step at a time; a carried lateness is attributed to CPU wait first). The others
(``unexplained``) are the server's own: work longer than the slot, GIL held by other threads,
and the catch-up steps after such a slot (``unexplained_late_s`` sums only the new lateness).
Of those, ``gil_explained`` counts the misses whose remaining lateness fits in the slot's
``blocked`` time while another Python thread of the server waited for a CPU (the largest such
wait in the slot): the GIL holder was descheduled by the machine's load, which this thread
could only wait out. The rest are late with neither waiting for a CPU.

Reading a clock costs about 3 us (``pread`` on an open file, with the GIL held); where
``schedstat`` is missing every wait reads 0, so every miss counts as unexplained (the strict
figure).
"""

from __future__ import annotations

import collections
import ctypes
import os
import threading
import time

PHASES = ("sleep", "commands", "step", "publish", "other")
#: [s] lateness left after the CPU wait that still counts as explained (clock granularity: the
#: deadline check and the last schedstat read are microseconds apart)
SLACK = 50e-6


def _open(tid: int) -> int | None:
    try:
        return os.open(f"/proc/self/task/{tid}/schedstat", os.O_RDONLY)
    except OSError:
        return None


def _gil_pread():
    """libc's ``pread`` called *with the GIL held* (``ctypes.PyDLL``): ``os.pread`` releases
    the GIL around the system call, and getting it back from a busy viewer thread can take a
    switch interval (0.5 ms), which would make the measurement cost what it measures."""
    try:
        fn = ctypes.PyDLL(None).pread
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_long]
    fn.restype = ctypes.c_ssize_t
    return fn


_PREAD = _gil_pread()
_BUF = threading.local()


def _read(fd: int | None) -> tuple[int, int]:
    """``(run ns, wait ns)`` of the thread behind ``fd`` (0, 0 when unreadable). The run time
    of a thread reading its own is stale by up to a scheduler tick (the kernel adds the running
    slice at the next tick or switch); its wait is exact (it accrues only while not running)."""
    if fd is None:
        return 0, 0
    try:
        if _PREAD is not None:
            buf = getattr(_BUF, "buf", None) or _BUF.__dict__.setdefault(
                "buf", ctypes.create_string_buffer(64)
            )
            n = _PREAD(fd, buf, 64, 0)
            fields = buf.raw[: max(n, 0)].split()
        else:
            fields = os.pread(fd, 64, 0).split()
        return int(fields[0]), int(fields[1])
    except (OSError, IndexError, ValueError):
        return 0, 0


def native_threads() -> list[int]:
    """Thread ids of this process that Python did not start (the kernels' worker pool)."""
    try:
        tids = {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return []
    python = {t.native_id for t in threading.enumerate()}
    return sorted(tids - python)


def set_nice(tids: list[int], nice: int) -> str | None:
    """Give the threads ``tids`` the nice value ``nice`` (Linux: per thread); returns why not
    (None: done). Below 0 needs ``CAP_SYS_NICE`` (or ``RLIMIT_NICE``)."""
    if not hasattr(os, "setpriority"):
        return "this system has no per-thread nice value"
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, int(nice))
        except OSError as exc:
            return f"nice {nice}: {exc.strerror or exc}"
    return None


def thread_times() -> dict[str, tuple[float, float]]:
    """``{thread name: (run s, CPU wait s)}`` of every thread of this process (threads of one
    name summed; threads Python did not start are ``native``): a benchmark diffs two readings
    to split the server's CPU between physics, the streamer, viser's event loop, ...."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[str, tuple[float, float]] = {}
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return out
    for tid in tids:
        fd = _open(tid)
        run, wait = _read(fd)
        if fd is not None:
            os.close(fd)
        name = names.get(tid, "native")
        r0, w0 = out.get(name, (0.0, 0.0))
        out[name] = (r0 + 1e-9 * run, w0 + 1e-9 * wait)
    return out


class SlotBudget:
    """Per-phase wall / run / wait / blocked totals of the simulation thread and the missed
    deadlines split by cause (see the module docstring). Only the simulation thread calls
    :meth:`mark` and :meth:`end_slot`; :meth:`snapshot` may be read from any thread."""

    def __init__(self) -> None:
        self._fd: int | None = None
        self._workers: list[int] = []  # fds of the kernels' worker threads
        self._worker_tids: list[int] = []
        self._others: dict[int, int] = {}  # the process's other Python threads: tid -> fd
        self._others_wait: list[int] = []  # their CPU wait at the slot's start [ns]
        self._slot_blocked = 0.0
        self.gil_explained = 0  # unexplained misses that a waiting GIL holder explains
        self.totals = {p: [0.0, 0.0, 0.0, 0.0] for p in PHASES}  # wall, run, wait, blocked [s]
        self.slots = 0
        self.missed = 0
        self.explained = 0
        self.late_s = 0.0  # summed lateness of the missed steps
        self.wait_excess_s = 0.0  # CPU wait read beyond a phase's wall time (read late)
        self.unexplained_late_s = 0.0
        self._carried = 0.0  # lateness carried into this slot: explained by CPU wait ...
        self._carried_own = 0.0  # ... and not
        self._slot_wait = 0.0
        self._slot = dict.fromkeys(PHASES, (0.0, 0.0, 0.0))
        #: the last unexplained misses: (late s, {phase: (wall, run, wait)})
        self.recent_unexplained: collections.deque = collections.deque(maxlen=50)
        self._t = 0.0
        self._clock = (0, 0)

    def start(self, now: float) -> None:
        """On the simulation thread, before its first slot."""
        self._fd = _open(threading.get_native_id())
        self.refresh_workers()
        self._t, self._clock = now, self._own()

    def _own(self) -> tuple[int, int]:
        """This thread's ``(run ns, wait ns)``: the run time from its CPU clock (exact), the
        wait from ``schedstat``."""
        return time.thread_time_ns(), _read(self._fd)[1]

    def refresh_workers(self) -> bool:
        """Find the kernels' worker threads again (they start with the first parallel kernel);
        returns whether they changed."""
        self._refresh_others()
        tids = native_threads()
        if tids == self._worker_tids:
            return False
        for fd in self._workers:
            os.close(fd)
        self._worker_tids = tids
        self._workers = [fd for fd in map(_open, tids) if fd is not None]
        return True

    def _refresh_others(self) -> None:
        own = threading.get_native_id()
        tids = {t.native_id for t in threading.enumerate()} - {own, None}
        if set(self._others) == tids:
            return
        for fd in self._others.values():
            os.close(fd)
        self._others = {t: fd for t in sorted(tids) if (fd := _open(t)) is not None}
        self._others_wait = [_read(fd)[1] for fd in self._others.values()]

    def _other_wait(self) -> float:
        """The largest CPU wait of another Python thread since the last call [s]."""
        now = [_read(fd)[1] for fd in self._others.values()]
        d = max((b - a for a, b in zip(self._others_wait, now, strict=False)), default=0)
        self._others_wait = now
        return 1e-9 * max(d, 0)

    @property
    def worker_tids(self) -> list[int]:
        return list(self._worker_tids)

    def _worker_clocks(self) -> list[tuple[int, int]]:
        return [_read(fd) for fd in self._workers]

    def mark(self, phase: str, worker_wait0: list[tuple[int, int]] | None = None,
             asleep: float = 0.0) -> None:  # fmt: skip
        """The phase ``phase`` ended now; ``worker_wait0``: the worker threads' wait at its
        start (:meth:`worker_mark`), to add theirs to it; ``asleep``: the time it meant to sleep
        [s] (not counted as blocked). The wall clock and the thread's clocks are read together
        (a forced GIL switch between them would move a wait to the wrong phase)."""
        now, (run, wait) = time.perf_counter(), self._own()
        wall = now - self._t
        d_run = 1e-9 * (run - self._clock[0])
        d_wait = 1e-9 * (wait - self._clock[1])
        if worker_wait0:  # the kernel waits for its slowest worker: the largest wait counts
            pairs = zip(worker_wait0, self._worker_clocks(), strict=True)
            # only a worker that ran in the phase (a serial kernel leaves the pool alone)
            late = max((b[1] - a[1] for a, b in pairs if b != a), default=0)
            d_wait += 1e-9 * max(0, late)
        # The kernel's wait can show up a read late (measured here: a sleep of 27 ms read 60 ms
        # of wait after a preempted chunk; its clock is the run queue's, not perf_counter's):
        # a phase may read more wait than it lasted. It is kept (the slot's sum is what
        # explains a miss) and the excess counted (``wait_excess_s``).
        self.wait_excess_s += max(0.0, d_wait - max(0.0, wall - d_run))
        t = self.totals[phase]
        t[0] += wall
        t[1] += d_run
        t[2] += d_wait
        blocked = max(0.0, wall - d_run - d_wait - asleep)
        t[3] += blocked
        self._slot_blocked += blocked
        w, r, q = self._slot[phase]
        self._slot[phase] = (w + wall, r + d_run, q + d_wait)
        self._slot_wait += d_wait
        self._t, self._clock = now, (run, wait)

    def worker_mark(self) -> list[tuple[int, int]] | None:
        """Each worker thread's ``(run, wait)`` now [ns] (None without workers): pass it to the
        :meth:`mark` that ends a phase which may run a parallel kernel."""
        return self._worker_clocks() if self._workers else None

    def end_slot(self, late: float) -> bool:
        """A slot ended ``late`` seconds after its deadline (<= 0: on time); returns whether a
        miss is explained by CPU wait."""
        self.slots += 1
        explained = True
        gil_wait = min(self._slot_blocked, self._other_wait())
        if late > 0:
            self.missed += 1
            self.late_s += late
            e = min(late, self._carried + self._slot_wait)  # CPU wait's share, spent first
            u = late - e
            explained = u <= SLACK
            if explained:
                self.explained += 1
            else:
                self.recent_unexplained.append((late, dict(self._slot)))
                if u <= gil_wait + SLACK:
                    self.gil_explained += 1
            self.unexplained_late_s += max(0.0, u - self._carried_own)  # new lateness only
            self._carried, self._carried_own = e, u
        else:
            self._carried = self._carried_own = 0.0
        self._slot_wait = self._slot_blocked = 0.0
        self._slot = dict.fromkeys(PHASES, (0.0, 0.0, 0.0))
        return explained

    def rebase(self) -> None:
        """The schedule restarted (a stall, a pause): no slot is open, no lateness carries."""
        self._carried = self._carried_own = 0.0
        self._slot_wait = 0.0
        self._slot = dict.fromkeys(PHASES, (0.0, 0.0, 0.0))

    def snapshot(self) -> dict:
        """Totals since start (a benchmark diffs two with :func:`budget_delta`)."""
        return {
            "slots": self.slots,
            "missed": self.missed,
            "missed_explained_by_cpu_wait": self.explained,
            "missed_unexplained": self.missed - self.explained,
            "missed_unexplained_gil_holder_waited": self.gil_explained,
            "late_s": self.late_s,
            "unexplained_late_s": self.unexplained_late_s,
            "wait_excess_s": self.wait_excess_s,
            **{
                f"{p}_{k}_s": v
                for p, t in self.totals.items()
                for k, v in zip(("wall", "run", "wait", "blocked"), t, strict=True)
            },
        }


def budget_delta(before: dict, after: dict) -> dict:
    """What happened between two :meth:`SlotBudget.snapshot` s, per slot in ms where a time:
    ``{slots, missed, missed_explained_by_cpu_wait, missed_unexplained, ..., step_run_ms, ...}``."""
    d = {k: after[k] - before[k] for k in after}
    slots = max(1, d["slots"])
    counts = ("slots", "missed", "missed_explained_by_cpu_wait", "missed_unexplained",
              "missed_unexplained_gil_holder_waited")  # fmt: skip
    out = {k: d[k] for k in counts}
    out["slot_missed_fraction"] = d["missed"] / slots
    out["missed_unexplained_fraction"] = d["missed_unexplained"] / slots
    out["late_ms_per_miss"] = 1e3 * d["late_s"] / max(1, d["missed"])
    out["unexplained_late_ms_total"] = 1e3 * d["unexplained_late_s"]
    out["cpu_wait_read_late_ms_total"] = 1e3 * d["wait_excess_s"]
    for k, v in d.items():
        if k.endswith("_s") and k not in ("late_s", "unexplained_late_s", "wait_excess_s"):
            out[k[:-2] + "_ms_per_slot"] = 1e3 * v / slots
    return out


#: the server's threads by name prefix (viser's event loop thread has no name of its own: a
#: benchmark adds its name, ``ViserServer._websock_server._server_thread.name``)
SERVER_ROLES = {
    "softbody-sim": "physics",
    "native": "kernel_workers",
    "softbody-viser": "streamer",
    "softbody-native": "native_endpoint",
    "ThreadPoolExecutor": "viser_callbacks",
    "MainThread": "driver",
}


def window_start(budget: SlotBudget) -> dict:
    """Readings to diff at the end of a benchmark's window (:func:`window_figures`)."""
    return {"budget": budget.snapshot(), "threads": thread_times()}


def window_figures(budget: SlotBudget, start: dict, frames: int, roles: dict[str, str]) -> dict:
    """The slot budget over the window since ``start`` (:func:`budget_delta`) and each thread's
    CPU and CPU wait per published frame [ms] (``frames``), named by ``roles`` (thread name
    prefix -> role, e.g. :data:`SERVER_ROLES`; other threads are summed under ``other``)."""
    out = budget_delta(start["budget"], budget.snapshot())
    after, before = thread_times(), start["threads"]
    per: dict[str, list[float]] = {}
    for name, (run, wait) in after.items():
        r0, w0 = before.get(name, (0.0, 0.0))
        role = next((r for p, r in roles.items() if name.startswith(p)), "other")
        acc = per.setdefault(role, [0.0, 0.0])
        acc[0] += run - r0
        acc[1] += wait - w0
    n = max(1, frames)
    for role, (run, wait) in sorted(per.items()):
        out[f"cpu_ms_per_frame_{role}"] = 1e3 * run / n
        out[f"cpu_wait_ms_per_frame_{role}"] = 1e3 * wait / n
    return out
