"""Real-time execution settings of the loop's processes (docs/nodes.md, "Real time").

What ros2_control's controller manager exposes, as read-only node parameters of the
critical-path nodes (plant_sim, reference, fault_injector, the controllers), declared from
:data:`heli_2dof.contract.realtime.REALTIME_PARAMS`:

``rt_priority`` (int, 0 = the normal scheduler)
    SCHED_FIFO priority 1..99 for every thread of the process (the executor's and the DDS
    middleware's: a message is only as fast as the thread that receives it).
``cpu_affinity`` (str, '' = unchanged)
    the CPUs the process may run on, e.g. ``'1'`` or ``'0,1'``.
``lock_memory`` (bool)
    ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault inside a control step.
``gc`` (``manual`` | ``auto``)
    ``manual`` (the default): the objects built at start-up are frozen (``gc.freeze``) and
    automatic collection is off; the young generations are collected by a 1 s wall timer,
    between callbacks, so a collection never runs inside a control step.  ``auto``: Python's
    default.
``cpu_dma_latency_us`` (int, -1 = the system's setting)
    a PM QoS request on ``/dev/cpu_dma_latency`` held while the process runs, as cyclictest
    makes it: idle CPUs may only enter idle states that wake up within this many
    microseconds; 0 keeps them polling.  On a virtual machine a halted vCPU wakes late and
    runs the first microseconds of the next sample with cold caches (docs/nodes.md,
    "Composition and real-time settings", has the figures).  The request is system-wide
    and ends when the process exits (the kernel drops it with the file).
``parameter_requests_per_s`` (float, 0 = no limit)
    the parameter services run on the loop's thread (rclpy serves them on the node's
    executor): requests beyond this rate are refused at once, with a reason, and counted
    (:class:`heli_2dof.ros.nodes.parameters.ParameterRequestLimit`).
``rt_strict`` (bool)
    what happens when the OS refuses a setting (no ``CAP_SYS_NICE`` / ``RLIMIT_RTPRIO``, an
    ``RLIMIT_MEMLOCK`` too small, a CPU that does not exist): false (the default) logs one
    warning naming the setting, the reason and the remedy, and runs without it; true ends
    the node with status 1.

In a component container (:mod:`heli_2dof.ros.container`) the settings are per process: the
highest priority, the first non-empty affinity, the lowest wake-up latency, and
lock_memory / strict if any node asks for them apply to the whole container.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import os
import struct

from heli_2dof.contract.realtime import RealtimeSettings
from heli_2dof.ros.nodes.timers import wall_timer
from heli_common.errors import HeliRunError

#: Wall period of the manual collection of the young generations.
GC_PERIOD_S = 1.0
MCL_CURRENT, MCL_FUTURE = 1, 2
#: The kernel's PM QoS interface for the CPUs' wake-up latency (a 32-bit value in us).
DMA_LATENCY_DEVICE = "/dev/cpu_dma_latency"


class LatencyHistogram:
    """Latencies in fixed 10 us bins up to 200 ms (and one overflow bin): O(1) per sample,
    so the 1 s status costs a cumulative sum over the bins, not a sort of the history.

    Percentiles are the upper edge of the bin that reaches the quantile (resolution 10 us),
    over every sample of the run.
    """

    BIN_S = 1e-5
    BINS = 20000

    def __init__(self) -> None:
        import numpy as np

        self._np = np
        self.counts = np.zeros(self.BINS + 1, dtype=np.int64)
        self.n = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        i = int(seconds / self.BIN_S) if seconds > 0.0 else 0
        self.counts[i if i < self.BINS else self.BINS] += 1
        self.n += 1
        if seconds > self.max_s:
            self.max_s = seconds

    def percentile_ms(self, q: float) -> str:
        if not self.n:
            return "n/a"
        i = int(self._np.searchsorted(self._np.cumsum(self.counts), q / 100.0 * self.n, side="left"))
        if i >= self.BINS:
            return f"{self.max_s * 1e3:.3f}"
        return f"{min((i + 1) * self.BIN_S, self.max_s) * 1e3:.3f}"

    def max_ms(self) -> str:
        return f"{self.max_s * 1e3:.3f}" if self.n else "n/a"


class Deferred:
    """Work that must not delay the loop, run once the loop has closed for a sample.

    A node calls :meth:`defer` for what is not on the critical path (the controller's
    ``/heli/controller_state``).  In a process that hosts plant_sim (a container), plant_sim
    is the ``closer``: it calls :meth:`run` once the command for its newest sample has come
    back, i.e. at the start of the idle time before its next step, so the deferred work
    never sits between a state and its command.  Without a closer in the process the work
    runs at once (after the caller's own publications).  At most ``LIMIT`` items wait.
    """

    LIMIT = 64

    def __init__(self) -> None:
        from collections import deque

        self.queue = deque()
        self.closer = False
        self.deferred = 0

    def defer(self, fn, *args) -> None:
        if not self.closer:
            fn(*args)
            return
        self.queue.append((fn, args))
        self.deferred += 1
        if len(self.queue) > self.LIMIT:
            self.run()

    def run(self) -> None:
        q = self.queue
        while q:
            fn, args = q.popleft()
            fn(*args)


#: This process's deferred work (one per process: composed nodes share it).
DEFERRED = Deferred()


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


#: The open /dev/cpu_dma_latency of this process: the request lasts while it stays open.
_DMA_LATENCY_FD: list[int] = []


def hold_dma_latency(us: int) -> None:
    """Ask for idle-state wake-ups within ``us`` microseconds until the process exits (or
    the next call); ``OSError`` if the device is missing or not writable."""
    fd = os.open(DMA_LATENCY_DEVICE, os.O_WRONLY | os.O_CLOEXEC)
    try:
        os.write(fd, struct.pack("i", us))
    except OSError:
        os.close(fd)
        raise
    while _DMA_LATENCY_FD:
        os.close(_DMA_LATENCY_FD.pop())
    _DMA_LATENCY_FD.append(fd)


def apply(s: RealtimeSettings, log=None) -> list[str]:
    """Apply ``s`` to this process; returns the refusals (one line each, with the remedy).

    ``strict`` turns a refusal into :class:`HeliRunError`.  ``log(text)`` receives each
    refusal as a warning otherwise.
    """
    problems: list[str] = []
    if s.affinity:
        try:
            for tid in _threads():
                os.sched_setaffinity(tid, s.affinity)
        except OSError as exc:
            problems.append(f"cpu_affinity {','.join(map(str, s.affinity))}: refused by the OS ({exc.strerror})")
    if s.priority:
        try:
            for tid in _threads():
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(s.priority))
        except OSError as exc:
            why = "not permitted" if exc.errno == errno.EPERM else exc.strerror
            problems.append(f"rt_priority {s.priority}: SCHED_FIFO {why}; it needs CAP_SYS_NICE or an rtprio limit "
                            f">= {s.priority} (ulimit -r, /etc/security/limits.conf); running at normal priority")
    if s.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            problems.append(f"lock_memory: mlockall failed ({os.strerror(err)}); it needs CAP_IPC_LOCK or a memlock "
                            "limit above the process size (ulimit -l); memory is not locked")
    if s.dma_latency_us >= 0:
        try:
            hold_dma_latency(s.dma_latency_us)
        except OSError as exc:
            problems.append(f"cpu_dma_latency_us {s.dma_latency_us}: {DMA_LATENCY_DEVICE} refused ({exc.strerror}); "
                            "it needs root or write access to it (a udev rule); idle CPUs keep the system's "
                            "wake-up latency")
    if s.gc == "manual":
        gc.collect()
        gc.freeze()  # start-up objects are never scanned again
        gc.disable()
    if problems:
        if s.strict:
            raise HeliRunError("real-time settings refused (rt_strict): " + "; ".join(problems))
        for p in problems:
            if log is not None:
                log(p)
    return problems


def collect_young() -> None:
    """The manual collection (generations 0 and 1), run between callbacks."""
    gc.collect(1)


def apply_to_process(nodes) -> None:
    """``run_nodes``' hook: merge the nodes' ``rt_settings`` and apply them to this process.

    Nodes without real-time settings (recorder, replay) leave the process as it is.  A
    refusal under ``rt_strict`` raises :class:`HeliRunError` (the node exits 1).
    """
    merged = None
    for node in nodes:
        s = getattr(node, "rt_settings", None)
        if s is not None:
            merged = s if merged is None else merged.merge(s)
    if merged is None:
        return
    first = nodes[0]
    apply(merged, log=lambda text: first.get_logger().warning(text))
    if merged.gc == "manual":
        first._heli_gc_timer = wall_timer(first, GC_PERIOD_S, collect_young)
    first.get_logger().info(
        f"real-time settings: priority {merged.priority or 'normal'}, "
        f"affinity {','.join(map(str, merged.affinity)) or 'unchanged'}, "
        f"memory {'locked' if merged.lock_memory else 'not locked'}, gc {merged.gc}, "
        f"idle wake-up {'as the system has it' if merged.dma_latency_us < 0 else f'<= {merged.dma_latency_us} us'}")
