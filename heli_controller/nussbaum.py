"""Nussbaum-type gain for the unknown control direction, paper eq. (17) and Lemma 1.

``N(kappa) = kappa^2 cos(kappa)``: its running integral swings to both +inf and -inf,
so the adaptive ``kappa`` (eq. 21) searches for the sign of the control direction.
"""

from __future__ import annotations

import numpy as np


def nussbaum(kappa: np.ndarray | float) -> np.ndarray:
    """``N(kappa) = kappa^2 cos(kappa)`` (eq. 17)."""
    kappa = np.asarray(kappa, dtype=float)
    return kappa * kappa * np.cos(kappa)


def nussbaum_derivative(kappa: np.ndarray | float) -> np.ndarray:
    """``dN/dkappa = 2 kappa cos(kappa) - kappa^2 sin(kappa)``."""
    kappa = np.asarray(kappa, dtype=float)
    return 2.0 * kappa * np.cos(kappa) - kappa * kappa * np.sin(kappa)
