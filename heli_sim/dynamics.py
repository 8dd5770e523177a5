"""Equations of motion of the 2-DOF helicopter, paper eqs. (1)-(4).

State ``x = [theta, psi, theta_dot, psi_dot]`` (``X1 = x[..., :2]``, ``X2 = x[..., 2:]``),
input ``u = [Vp, Vy]`` in volts.  Every function broadcasts over leading batch dimensions:
``x`` has shape ``(..., 4)``, ``u`` shape ``(..., 2)``, ``F`` shape ``(..., 2)`` and ``G``
shape ``(..., 2, 2)``.  The same code therefore serves a single run and a batch of scenarios.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from heli_sim.params import PlantParams


@dataclass(frozen=True)
class Uncertainty:
    """Model uncertainty and unknown control direction of eq. (4).

    ``dF = delta_f * F`` (elementwise, per axis), ``dG = delta_g * G`` and
    ``omega = diag(omega)``.  ``omega`` entries are nonzero and may have either sign.
    Arrays may carry leading batch dimensions: ``delta_f`` and ``omega`` ``(..., 2)``,
    ``delta_g`` ``(...)``.
    """

    delta_f: np.ndarray = field(default_factory=lambda: np.zeros(2))
    delta_g: np.ndarray | float = 0.0
    omega: np.ndarray = field(default_factory=lambda: np.ones(2))


NOMINAL = Uncertainty()


def _terms(th, thd, psd, p: PlantParams, sin, cos):
    """Drift accelerations ``F`` and inertias of eqs. (1)-(2): ``(f_p, f_y, j_p, j_y)``."""
    s, c = sin(th), cos(th)
    ML2 = p.M * p.L * p.L
    jp = p.Jp + ML2 + 0.0 * th  # Jp + M L^2, eq. (1) (broadcast to th's shape)
    jy = p.Jy + ML2 * c * c  # Jy + M L^2 cos^2(th), eq. (2)
    # eq. (1): pitch centripetal term.  The paper prints M L; Quanser's model has M L^2.
    cent = (p.M * p.L if p.centripetal == "printed" else ML2) * psd * psd * s * c
    f_p = (-p.M * p.g * p.L * c - p.mu_p * thd - cent) / jp
    f_y = (-p.mu_y * psd + 2.0 * ML2 * psd * thd * s * c) / jy  # eq. (2)
    return f_p, f_y, jp, jy


def inertias(theta, p: PlantParams):
    """Left-hand inertias of eqs. (1) and (2): ``Jp + M L^2`` and ``Jy + M L^2 cos^2 th``."""
    theta = np.asarray(theta, dtype=float)
    _, _, jp, jy = _terms(theta, 0.0 * theta, 0.0 * theta, p, np.sin, np.cos)
    return jp, jy


def F(x: np.ndarray, p: PlantParams) -> np.ndarray:
    """Drift term ``F(X1, X2)`` of eq. (3), shape ``(..., 2)``."""
    x = np.asarray(x, dtype=float)
    f_p, f_y, _, _ = _terms(x[..., 0], x[..., 2], x[..., 3], p, np.sin, np.cos)
    return np.stack([f_p, f_y], axis=-1)


def G(x: np.ndarray, p: PlantParams) -> np.ndarray:
    """Input matrix ``G(X1)`` of eq. (3); depends on pitch only.  Shape ``(..., 2, 2)``."""
    jp, jy = inertias(np.asarray(x)[..., 0], p)
    row_p = np.stack([p.Kpp / jp, p.Kpy / jp], axis=-1)
    row_y = np.stack([p.Kyp / jy, p.Kyy / jy], axis=-1)
    return np.stack([row_p, row_y], axis=-2)


def G_inv(x: np.ndarray, p: PlantParams) -> np.ndarray:
    """Closed-form inverse of ``G`` (a 2x2 with pitch-dependent row scaling)."""
    jp, jy = inertias(np.asarray(x)[..., 0], p)
    det = p.Kpp * p.Kyy - p.Kpy * p.Kyp  # det(G) * jp * jy
    row0 = np.stack([p.Kyy * jp, -p.Kpy * jy], axis=-1) / det
    row1 = np.stack([-p.Kyp * jp, p.Kpp * jy], axis=-1) / det
    return np.stack([row0, row1], axis=-2)


def matvec(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched ``A @ v`` for ``A`` ``(..., 2, 2)`` and ``v`` ``(..., 2)``."""
    return np.einsum("...ij,...j->...i", A, v)


def derivative(
    x: np.ndarray, u_f: np.ndarray, p: PlantParams, unc: Uncertainty = NOMINAL
) -> np.ndarray:
    """State derivative of eq. (4).

    ``X1' = X2`` and ``X2' = F + dF + omega (G + dG) u_f`` with ``dF = delta_f F`` and
    ``dG = delta_g G``; ``G u_f`` is formed row by row (``(Kpp Vp + Kpy Vy) / j_p``, ...).
    """
    if np.ndim(x) == 1 and np.ndim(u_f) == 1 and np.ndim(unc.omega) == 1:
        # One state: Python floats and ``math`` run the same expressions ~10x faster than
        # 0-d numpy arithmetic.  A batch takes the numpy branch.  The maths is below, once.
        th, thd, psd = float(x[0]), float(x[2]), float(x[3])
        if not math.isfinite(th):  # math.sin raises where np.sin gives NaN: keep NaN semantics
            return np.full(4, math.nan)
        vp, vy = float(u_f[0]), float(u_f[1])
        df_p, df_y = float(unc.delta_f[0]), float(unc.delta_f[1])
        om_p, om_y = float(unc.omega[0]), float(unc.omega[1])
        gain, sin, cos = 1.0 + float(unc.delta_g), math.sin, math.cos
    else:
        th, thd, psd = x[..., 0], x[..., 2], x[..., 3]
        vp, vy = u_f[..., 0], u_f[..., 1]
        df_p, df_y = unc.delta_f[..., 0], unc.delta_f[..., 1]
        om_p, om_y = unc.omega[..., 0], unc.omega[..., 1]
        gain, sin, cos = 1.0 + np.asarray(unc.delta_g), np.sin, np.cos
    f_p, f_y, jp, jy = _terms(th, thd, psd, p, sin, cos)
    a_p = (1.0 + df_p) * f_p + om_p * gain * (p.Kpp * vp + p.Kpy * vy) / jp
    a_y = (1.0 + df_y) * f_y + om_y * gain * (p.Kyp * vp + p.Kyy * vy) / jy
    if isinstance(a_p, float):
        return np.array((thd, psd, a_p, a_y))
    out = np.empty(np.broadcast_shapes(np.shape(x), np.shape(a_p) + (4,)))
    out[..., 0] = x[..., 2]
    out[..., 1] = x[..., 3]
    out[..., 2] = a_p
    out[..., 3] = a_y
    return out


def gravity_voltage(theta: np.ndarray | float, p: PlantParams) -> np.ndarray:
    """Pitch voltage that balances gravity at pitch ``theta``: ``M g L cos(theta) / Kpp``."""
    return p.M * p.g * p.L * np.cos(theta) / p.Kpp


def linearize(
    x0: np.ndarray, u0: np.ndarray, p: PlantParams, unc: Uncertainty = NOMINAL
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians ``A = df/dx`` and ``B = df/du`` of eq. (4) at ``(x0, u0)``.

    Used by the LQR designs (paper Fig. 2 baseline).  Single operating point, no batch.
    """
    x0 = np.asarray(x0, dtype=float)
    u0 = np.asarray(u0, dtype=float)
    th, thd, psd = x0[0], x0[2], x0[3]
    s, c = np.sin(th), np.cos(th)
    ML2 = p.M * p.L * p.L
    jp = p.Jp + ML2
    jy = p.Jy + ML2 * c * c
    djy = -2.0 * ML2 * s * c  # d jy / d theta
    kc = p.M * p.L if p.centripetal == "printed" else ML2
    df = np.asarray(unc.delta_f, dtype=float) + 1.0
    wg = np.asarray(unc.omega, dtype=float) * (1.0 + float(np.asarray(unc.delta_g)))
    c2 = c * c - s * s  # cos(2 th) = d(sin cos)/d th
    # pitch: f_p = (-M g L c - mu_p thd - kc psd^2 s c) / jp ; g-row constant in theta
    dfp = np.array([p.M * p.g * p.L * s - kc * psd * psd * c2, 0.0, -p.mu_p, -2.0 * kc * psd * s * c]) / jp
    # yaw: f_y = N / jy with N = -mu_y psd + 2 ML2 psd thd s c, plus (Kyp Vp + Kyy Vy) / jy
    n_y = -p.mu_y * psd + 2.0 * ML2 * psd * thd * s * c
    tau_y = p.Kyp * u0[0] + p.Kyy * u0[1]
    dny = np.array([2.0 * ML2 * psd * thd * c2, 0.0, 2.0 * ML2 * psd * s * c, -p.mu_y + 2.0 * ML2 * thd * s * c])
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2] = df[0] * dfp
    A[3] = df[1] * dny / jy
    A[3, 0] -= (df[1] * n_y + wg[1] * tau_y) * djy / (jy * jy)  # theta-dependence of jy
    B = np.zeros((4, 2))
    B[2:] = wg[:, None] * G(x0, p)
    return A, B
