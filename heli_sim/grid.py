"""The sample grid of a sampled-data run: one definition for every loop (docs/design.md section 6).

A run at ``rate_hz`` samples at the integer-nanosecond stamps ``t_k = k * period_ns``,
``k = 0 .. n-1``, with ``period_ns = round(1e9 / rate_hz)`` and ``h = period_ns * 1e-9`` the
period every loop and the discrete designs use.  Between two samples the plant integrates
eq. (4) in ``substeps = round(physics_rate_hz * h)`` equal steps (at least one).

The in-process loops (``run_sampled``, ``run_batch``), the ``plant_sim`` node and the
controller nodes all take these numbers from :class:`SampleGrid`, so they compute with
bit-identical times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


#: The control rates a run accepts: a period of at most 1000 s, and of at least 1 us, the
#: shortest physics substep (``physics_rate_hz`` <= 1 MHz).
MIN_CONTROL_RATE_HZ = 1e-3
MAX_CONTROL_RATE_HZ = 1e6


def control_period_ns(rate_hz: float) -> int:
    """The control period in integer nanoseconds (the stamp grid of sampled runs)."""
    return max(1, int(round(1e9 / rate_hz)))


def period_s(period_ns: int) -> float:
    """The period ``h`` in s of a ``period_ns`` grid: ``period_ns * 1e-9``."""
    return period_ns * 1e-9


def sample_time(k: int, period_ns: int) -> tuple[int, float]:
    """Stamp ``t_k`` of sample ``k``: integer ns and float s.

    Sampled runs and the lockstep node graph both derive ``t_k`` from the integer stamp
    ``k * period_ns``, so every node computes with bit-identical times.
    """
    ns = k * period_ns
    return ns, ns * 1e-9


def substeps_per_period(physics_rate_hz: float, h: float) -> int:
    """Physics substeps per control period ``h``: ``round(physics_rate_hz * h)``, at least one."""
    return max(1, int(round(physics_rate_hz * h)))


@dataclass(frozen=True)
class SampleGrid:
    """``n`` samples ``t_k = k * period_ns`` ns apart, and the plant's substeps per period."""

    period_ns: int
    n: int
    substeps: int

    @classmethod
    def for_run(cls, rate_hz: float, duration_s: float, physics_rate_hz: float,
                substeps: int | None = None) -> SampleGrid:
        """The grid of a run of ``duration_s`` at ``rate_hz``: ``n = round(duration_s / h)``;
        ``substeps`` (when given and nonzero) overrides ``round(physics_rate_hz * h)``."""
        period_ns = control_period_ns(rate_hz)
        h = period_s(period_ns)
        return cls(period_ns, int(round(duration_s / h)), substeps or substeps_per_period(physics_rate_hz, h))

    @property
    def h(self) -> float:
        """The period in s (``period_ns * 1e-9``)."""
        return period_s(self.period_ns)

    def stamp(self, k: int) -> tuple[int, float]:
        """``t_k`` of sample ``k`` in integer ns and in s (:func:`sample_time`)."""
        return sample_time(k, self.period_ns)

    def stamps_ns(self) -> np.ndarray:
        """(n,) int64: every sample's stamp in ns."""
        return np.arange(self.n, dtype=np.int64) * self.period_ns

    def times(self) -> np.ndarray:
        """(n,) float: every sample's time in s, equal to :meth:`stamp` ``[1]`` bit for bit."""
        return self.stamps_ns() * 1e-9
