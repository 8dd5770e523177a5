"""Integrators for the plant: fixed-step RK4 / Euler with physics substeps, and scipy's
``solve_ivp`` for continuous-time runs.  An unknown integrator name is an error (no silent
fallback)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from heli_common.errors import ConfigError

Rhs = Callable[[float, np.ndarray], np.ndarray]


def euler_step(f: Rhs, t: float, x: np.ndarray, h: float) -> np.ndarray:
    """One explicit Euler step (first order)."""
    return x + h * f(t, x)


def rk4_step(f: Rhs, t: float, x: np.ndarray, h: float) -> np.ndarray:
    """One classical Runge-Kutta step (fourth order)."""
    k1 = f(t, x)
    k2 = f(t + 0.5 * h, x + (0.5 * h) * k1)
    k3 = f(t + 0.5 * h, x + (0.5 * h) * k2)
    k4 = f(t + h, x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


FIXED_STEP: dict[str, Callable[[Rhs, float, np.ndarray, float], np.ndarray]] = {
    "rk4": rk4_step,
    "euler": euler_step,
}

#: Methods of scipy.integrate.solve_ivp accepted for continuous-time runs.
CONTINUOUS_METHODS = ("RK45", "DOP853", "RK23", "LSODA", "Radau", "BDF")


def get_fixed_step(name: str, key: str = "plant_sim.integrator"):
    """Return the fixed-step integrator called ``name``."""
    try:
        return FIXED_STEP[name]
    except (KeyError, TypeError):
        raise ConfigError(f"{key}: expected one of {', '.join(FIXED_STEP)}, got {name!r}") from None


def integrate_fixed(f: Rhs, t: float, x: np.ndarray, h: float, substeps: int, method: str = "rk4") -> np.ndarray:
    """Advance ``x`` from ``t`` to ``t + h`` with ``substeps`` equal fixed steps."""
    step = get_fixed_step(method)
    dt = h / substeps
    for i in range(substeps):
        x = step(f, t + i * dt, x, dt)
    return x
