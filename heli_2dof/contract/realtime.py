"""The real-time settings of the loop's processes as parameters: their schema and validation.

The names, defaults and accepted values of the settings that :mod:`heli_2dof.ros.rt` applies
(docs/nodes.md, "Real time"); :mod:`heli_2dof.contract.params` adds them to the sections of
the critical-path nodes.  This module imports no rclpy and touches no process setting.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from heli_common.errors import ConfigError
from heli_common.schema import BOOL, CHOICE, FLOAT, INT, STR, Param
from heli_common.validate import as_bool, as_choice, as_int

GC_MODES = ("manual", "auto")
#: Upper end of the accepted ``cpu_dma_latency_us`` (2 s: above that a request means nothing).
DMA_LATENCY_MAX_US = 2_000_000


def _check_affinity(key: str, value) -> str:
    parse_affinity(key, value)
    return value


#: The real-time settings every critical-path node declares (read-only; schema of
#: :mod:`heli_2dof.contract.params`, which adds them to those nodes' sections).
REALTIME_PARAMS: tuple[Param, ...] = (
    Param("rt_priority", INT, 0, "SCHED_FIFO priority of every thread of the process; 0 = the normal scheduler",
          low=0, high=99),
    Param("cpu_affinity", STR, "", "CPUs the process may run on, e.g. '1' or '0,1'; '' = unchanged",
          parser=_check_affinity, accepts_text="'' or comma-separated CPU numbers of this machine"),
    Param("lock_memory", BOOL, False, "mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the loop"),
    Param("gc", CHOICE, "manual", "Python garbage collection: manual (frozen start-up objects, automatic collection "
          "off, young generations collected each second between callbacks) or auto", choices=GC_MODES),
    Param("cpu_dma_latency_us", INT, -1, "wake-up latency limit of idle CPUs held on /dev/cpu_dma_latency while "
          "the process runs (system-wide); 0 = idle CPUs poll; -1 = the system's setting", low=-1,
          high=DMA_LATENCY_MAX_US, unit="us"),
    Param("rt_strict", BOOL, False, "a real-time setting the OS refuses ends the node (status 1) instead of a "
          "warning"),
    Param("parameter_requests_per_s", FLOAT, 50.0, "parameter service requests (get, set, describe, list) the "
          "node serves per second of wall time, with bursts of as many; more are refused with a reason and "
          "counted (parameter_requests_refused), so that a flood cannot starve the loop's thread; 0 = no limit",
          unit="1/s", nonnegative=True, high=1e6),
)
REALTIME_KEYS = tuple(p.name for p in REALTIME_PARAMS)


@dataclass(frozen=True)
class RealtimeSettings:
    priority: int = 0
    affinity: tuple[int, ...] = ()
    lock_memory: bool = False
    gc: str = "manual"
    strict: bool = False
    dma_latency_us: int = -1

    def merge(self, other: "RealtimeSettings") -> "RealtimeSettings":
        """The strictest of two (one process hosting two nodes)."""
        gc_mode = "manual" if "manual" in (self.gc, other.gc) else "auto"
        asked = [v for v in (self.dma_latency_us, other.dma_latency_us) if v >= 0]
        return RealtimeSettings(max(self.priority, other.priority), self.affinity or other.affinity,
                                self.lock_memory or other.lock_memory, gc_mode, self.strict or other.strict,
                                min(asked) if asked else -1)


def parse_affinity(key: str, value) -> tuple[int, ...]:
    if not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string of comma-separated CPU numbers (e.g. '1' or '0,1'), got {value!r}")
    if not value.strip():
        return ()
    cpus = []
    for part in value.split(","):
        part = part.strip()
        if not part.isdigit():
            raise ConfigError(f"{key}: expected comma-separated CPU numbers (e.g. '1' or '0,1'), got {value!r}")
        cpus.append(int(part))
    n = os.cpu_count() or 1
    bad = [c for c in cpus if c >= n]
    if bad:
        raise ConfigError(f"{key}: CPU {bad[0]} does not exist on this machine (CPUs 0..{n - 1}), got {value!r}")
    return tuple(sorted(set(cpus)))


def settings_from(node_name: str, values: dict) -> RealtimeSettings:
    """Validate the :data:`REALTIME_PARAMS` values of one node (``ConfigError`` naming the key)."""
    k = f"{node_name}."
    return RealtimeSettings(
        priority=as_int(k + "rt_priority", values.get("rt_priority", 0), low=0, high=99),
        affinity=parse_affinity(k + "cpu_affinity", values.get("cpu_affinity", "")),
        lock_memory=as_bool(k + "lock_memory", values.get("lock_memory", False)),
        gc=as_choice(k + "gc", values.get("gc", "manual"), GC_MODES),
        strict=as_bool(k + "rt_strict", values.get("rt_strict", False)),
        dma_latency_us=as_int(k + "cpu_dma_latency_us", values.get("cpu_dma_latency_us", -1), low=-1,
                              high=DMA_LATENCY_MAX_US),
    )
