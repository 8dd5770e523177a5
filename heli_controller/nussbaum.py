"""Nussbaum-type gain for the unknown control direction, paper eq. (17) and Lemma 1.

``N(kappa) = kappa^2 cos(kappa)``: its running integral swings to both +inf and -inf,
so the adaptive ``kappa`` (eq. 21) searches for the sign of the control direction.

Sampled-data options (docs/sampled_data.md; both off in the paper's setting):

* ``scale`` c: ``N(kappa) = c kappa^2 cos(kappa)``.  Still a Nussbaum function for any
  c > 0.  Rationale: the first sign region (0, pi/2), where the search starts, has
  ``|N| <= 0.56``; for a negative control direction of magnitude 0.5 the loop there is too
  weak to hold the pitch against gravity before kappa runs on into the next, wrong-signed
  region.  c = 4 makes the first region strong enough to stop in.
* ``limit`` n_max: ``N_s = n_max tanh(N / n_max)``, a smooth bound on ``|N|`` that keeps
  its sign pattern.  Rationale: ``|N|`` grows like kappa^2, and the sampled loop's gain is
  ``|omega N| (K2 + theta_hat Psi^T Psi / (2 lambda^2))``; once it exceeds about 2 / h the
  zero-order-hold loop is unstable, errors grow, kappa grows faster (eq. 21) and the search
  runs away.  The bound keeps the loop gain within what the sample rate can carry.  A
  bounded N is no longer Nussbaum in the strict sense: the design relies on the bounded
  magnitude, times the smallest |omega| expected, being enough to dominate (documented
  assumption of the sampled-data design).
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


def nussbaum_gain(kappa: np.ndarray | float, scale: float = 1.0, limit: float = 0.0) -> np.ndarray:
    """The gain the controller applies: ``scale * N(kappa)``, bounded smoothly by ``limit``.

    ``limit = 0`` means unbounded; ``scale = 1, limit = 0`` is eq. (17) exactly.
    """
    n = nussbaum(kappa)
    if scale != 1.0:
        n = scale * n
    if limit > 0.0:
        n = limit * np.tanh(n / limit)
    return n
