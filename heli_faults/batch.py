"""The fault sets of a batch of scenarios as per-scenario arrays (vectorised :class:`FaultSet`).

A batch of B scenarios has B fault sets, one per scenario, each an ordered chain of faults
(:mod:`heli_faults.faults`).  :class:`BatchFaults` stores the j-th fault of every chain in
*slot* j as arrays with one row per scenario, and applies all rows at once.  It computes
exactly what ``FaultSet.apply`` computes, row by row and in the same order:

===========================  ======================================  ======================
fault type                   ``FaultSet`` (one row)                  slot arrays
===========================  ======================================  ======================
``sinusoidal_bias`` (eq. 9)  ``u += A cos(w t + phase)``             ``add = A cos(w t+ph)``
``bias_step``                ``u += bias_v``                         ``add = bias_v``
``loss_of_effectiveness``    ``u *= rho``                            ``gain = rho``
``direction_reversal``       ``u *= -1``                             ``gain = -1``
``stuck``                    ``u = value_v``, or ``u`` latched        ``hold``, ``latch``
``dropout``                  ``u = 0``                               ``hold`` (value 0)
===========================  ======================================  ======================

Each slot is applied as ``u = u * G + A`` on the rows where it is active (``start_s <= t <
end_s``) on its actuators, then ``u = held value`` where it holds.  ``G`` is 1 and ``A`` is 0
wherever the slot does not scale or add, and ``u * 1 + 0 == u`` and ``u * g + 0 == u * g``
exactly, so every row gets the same floating-point operations as its own ``FaultSet``; the
only possible difference is the last bit of ``cos`` (numpy's vectorised cosine against
``math.cos``).

:meth:`BatchFaults.coefficients` evaluates ``G`` and ``A`` for a block of sample times at
once, so the per-sample cost is two array operations per slot.  This module never imports
rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from heli_faults.faults import Fault, FaultSet

__all__ = ["BatchFaults", "FaultSlot"]


@dataclass
class FaultSlot:
    """The j-th fault of every scenario's chain; one row per scenario.

    Rows whose chain has fewer than j + 1 faults are never active (``start_s = inf``).
    """

    start_s: np.ndarray  # (B,)
    end_s: np.ndarray  # (B,)
    gain: np.ndarray  # (B, 2) multiplier: rho, -1, or 1 where the fault does not scale
    bias_v: np.ndarray  # (B, 2) constant addend (bias_step), 0 elsewhere
    sin_amp_v: np.ndarray  # (B, 2) sinusoidal addend amplitude (eq. 9), 0 elsewhere
    sin_w: np.ndarray  # (B,) rad/s
    sin_phase: np.ndarray  # (B,) rad
    hold: np.ndarray  # (B, 2) bool: the actuator holds a value (stuck, dropout)
    hold_v: np.ndarray  # (B, 2) the value held (value_v, 0 for dropout); ignored where latch
    latch: np.ndarray  # (B,) bool: stuck without value_v, holds its input latched at onset

    def __post_init__(self) -> None:
        self.any_sin = bool(np.any(self.sin_amp_v != 0.0))
        self.any_affine = bool(np.any(self.gain != 1.0) or np.any(self.bias_v != 0.0) or self.any_sin)
        self.any_hold = bool(np.any(self.hold))

    def take(self, rows: np.ndarray) -> FaultSlot:
        """The slot restricted to ``rows``."""
        return FaultSlot(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})

    def active(self, t: np.ndarray) -> np.ndarray:
        """``start_s <= t < end_s`` for sample times ``t`` ``(m,)``: shape ``(m, B)``."""
        t = np.asarray(t, dtype=float)[:, None]
        return (self.start_s <= t) & (t < self.end_s)


def _slot_row(fault: Fault | None) -> dict[str, object]:
    """The slot entries of one fault (None: an inactive filler)."""
    row: dict[str, object] = {
        "start_s": math.inf, "end_s": math.inf, "gain": np.ones(2), "bias_v": np.zeros(2),
        "sin_amp_v": np.zeros(2), "sin_w": 0.0, "sin_phase": 0.0, "hold": np.zeros(2, bool),
        "hold_v": np.zeros(2), "latch": False,
    }
    if fault is None:
        return row
    row["start_s"], row["end_s"] = fault.start_s, fault.end_s
    fault.batch_entries(row)  # each type sets its own entries (heli_faults.faults)
    return row


class BatchFaults:
    """The fault sets of B scenarios, applied to a ``(B, 2)`` command in one call.

    ``apply(t, u)`` equals ``np.stack([fs.apply(t, u[i]) for i, fs in enumerate(sets)])``
    (see the module docstring); a ``stuck`` fault latches, per row, the input of the first
    call inside its window, as :class:`~heli_faults.faults.Stuck` does.
    """

    def __init__(self, fault_sets: Sequence[FaultSet]):
        self.n = len(fault_sets)
        depth = max((len(fs) for fs in fault_sets), default=0)
        self.slots: list[FaultSlot] = []
        for j in range(depth):
            rows = [_slot_row(fs.faults[j] if j < len(fs) else None) for fs in fault_sets]
            self.slots.append(FaultSlot(**{
                name: np.array([r[name] for r in rows], dtype=bool if name in ("hold", "latch") else float)
                for name in rows[0]
            }))
        self.reset()

    def reset(self) -> None:
        """Forget the latched values (before a new run), as :meth:`FaultSet.reset`."""
        self._latched = [np.zeros(self.n, bool) for _ in self.slots]
        self._latched_v = [np.full((self.n, 2), np.nan) for _ in self.slots]

    def take(self, rows: np.ndarray) -> BatchFaults:
        """The batch restricted to ``rows`` (latched values kept)."""
        out = BatchFaults.__new__(BatchFaults)
        out.n = int(np.size(rows))
        out.slots = [s.take(rows) for s in self.slots]
        out._latched = [m[rows] for m in self._latched]
        out._latched_v = [v[rows] for v in self._latched_v]
        return out

    def onset_index(self, t: np.ndarray) -> np.ndarray:
        """Per row, the first index k with any fault active at ``t[k]``; ``len(t)`` if none."""
        t = np.asarray(t, dtype=float)
        first = np.full(self.n, t.size, dtype=np.int64)
        for s in self.slots:
            # t is increasing: the first sample >= start_s, if it is still before end_s.
            k = np.searchsorted(t, s.start_s, side="left")
            ok = k < t.size
            ok[ok] &= t[k[ok]] < s.end_s[ok]
            first = np.where(ok, np.minimum(first, k), first)
        return first

    def coefficients(self, t: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        """Per slot, ``(G, A, H)`` for the sample times ``t`` ``(m,)``.

        ``G``, ``A`` ``(m, B, 2)``: the slot maps ``u`` to ``u * G[k] + A[k]`` at ``t[k]``
        (1 and 0 where it is inactive or does not scale/add).  ``H`` ``(m, B, 2)`` bool:
        where it holds a value at ``t[k]``, or None if it never holds.
        """
        t = np.asarray(t, dtype=float)
        out = []
        for s in self.slots:
            act = s.active(t)[..., None]  # (m, B, 1)
            G = np.where(act, s.gain, 1.0)
            if s.any_sin:
                # eq. (9): f_u = A cos(w t + phase), t the absolute run time
                add = s.bias_v + s.sin_amp_v * np.cos(s.sin_w * t[:, None] + s.sin_phase)[..., None]
            else:
                add = np.broadcast_to(s.bias_v, G.shape)
            A = np.where(act, add, 0.0)
            H = (act & s.hold) if s.any_hold else None
            out.append((G, A, H))
        return out

    def apply_step(self, coeffs: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]], k: int,
                   u: np.ndarray) -> np.ndarray:
        """``u_f`` at sample ``k`` of a block whose :meth:`coefficients` are ``coeffs``."""
        u_f = u
        for j, (G, A, H) in enumerate(coeffs):
            s = self.slots[j]
            if s.any_affine:
                u_f = u_f * G[k] + A[k]
            if H is not None:
                h = H[k]
                if h.any():
                    value = s.hold_v
                    if s.latch.any():
                        latched, latched_v = self._latched[j], self._latched_v[j]
                        new = h.any(axis=-1) & s.latch & ~latched
                        if new.any():
                            latched_v[new] = u_f[new]
                            latched |= new
                        value = np.where(s.latch[:, None], latched_v, value)
                    u_f = np.where(h, value, u_f)
        return u_f if u_f is not u else u.copy()

    def apply(self, t: float, u: np.ndarray) -> np.ndarray:
        """``u_f`` for the commands ``u`` ``(B, 2)`` at one time ``t`` (a new array)."""
        return self.apply_step(self.coefficients(np.array([float(t)])), 0, np.asarray(u, dtype=float))
