"""The one interface every controller implements (docs/design.md section 4).

A controller is an ODE system with internal state ``c``:

* ``rhs(t, x, ref, c) -> (u, c_dot)``: the output ``u(t, x, c)`` and the state derivative
  ``c'(t, x, c)``, computed together because they share intermediate terms;
* ``step(t, x, ref, c, h) -> (u, c_next)``: the sampled-data stepper, built from ``rhs``.
  The plant state is sampled at ``t`` and held for the control period ``h`` (zero-order
  hold), so ``c`` is advanced by one explicit Euler step over the period.

The continuous-time runner integrates ``c`` together with the plant using ``rhs``; the
sampled runner and the ROS node call ``step``.  All arrays broadcast over leading batch
dimensions: ``x`` ``(..., 4)``, reference fields ``(..., 2)``, ``c`` ``(..., n_states)``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RefSample:
    """Reference at one instant: ``yd``, ``yd'`` and ``yd''``, each ``(..., 2)`` in rad."""

    yd: np.ndarray
    yd_dot: np.ndarray
    yd_ddot: np.ndarray


class Controller(ABC):
    """Base class of all controllers."""

    #: Short name used on the command line and in bags (``adaptive``, ``lqr``, ...).
    name: str = "controller"
    #: Names of the entries of the controller state ``c``.
    state_names: tuple[str, ...] = ()

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    #: Configured initial state, or None for zeros.
    _c0: np.ndarray | None = None

    def initial_state(self, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
        """Controller state at t = 0: zeros unless :meth:`set_initial_state` was called."""
        if self._c0 is None:
            return np.zeros(batch_shape + (self.n_states,))
        return np.broadcast_to(self._c0, batch_shape + self._c0.shape).copy()

    def set_initial_state(self, c0: np.ndarray) -> None:
        c0 = np.asarray(c0, dtype=float)
        if c0.shape != (self.n_states,):
            raise ValueError(f"initial state: expected shape ({self.n_states},), got {c0.shape}")
        self._c0 = c0.copy()

    @abstractmethod
    def rhs(
        self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(u, c_dot)``: the voltage command and the controller state derivative."""

    def step(
        self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray, h: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sampled-data step over one control period ``h``: ``(u_k, c_{k+1})``."""
        u, c_dot = self.rhs(t, x, ref, c)
        return u, c + h * c_dot

    def diagnostics(
        self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray
    ) -> dict[str, float]:
        """Named internal signals for ``/heli/controller_state`` (single run, not batched)."""
        return {name: float(v) for name, v in zip(self.state_names, np.asarray(c).ravel())}

    def set_gains(self, **gains) -> None:
        """Change tunable gains; takes effect at the next call of ``rhs``/``step``."""
        raise NotImplementedError(f"{self.name} has no runtime-tunable gains")


def guarded_step(
    ctrl: Controller, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray, bool]:
    """One control step as the controller node takes it: ``(u_k, c_{k+1}, ok)``.

    :meth:`Controller.step` with floating-point warnings silenced; a non-finite result (or
    an arithmetic error) gives ``u = 0 V`` and keeps ``c``, with ``ok`` False
    (docs/nodes.md "Input guards").  The node and the regression replay both step this way,
    so a replayed lockstep run reproduces the recorded commands exactly.
    """
    try:
        with np.errstate(all="ignore"):
            u, c_next = ctrl.step(t, x, ref, c, h)
        ok = bool(np.all(np.isfinite(u)) and np.all(np.isfinite(c_next)))
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        ok = False
    if not ok:
        return np.zeros(2), c, False
    return np.asarray(u, dtype=float), c_next, True
