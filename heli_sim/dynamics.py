"""Equations of motion of the 2-DOF helicopter, paper eqs. (1)-(4).

State ``x = [theta, psi, theta_dot, psi_dot]`` (``X1 = x[..., :2]``, ``X2 = x[..., 2:]``),
input ``u = [Vp, Vy]`` in volts.  Every function broadcasts over leading batch dimensions:
``x`` has shape ``(..., 4)``, ``u`` shape ``(..., 2)``, ``F`` shape ``(..., 2)`` and ``G``
shape ``(..., 2, 2)``.  The same code therefore serves a single run and a batch of scenarios.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from heli_common.jit import kernel_array
from heli_sim import kernels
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


def packed_params(p: PlantParams) -> np.ndarray:
    """The packed parameters of ``p`` (heli_sim.kernels.pack_params), built once per set."""
    pp = _PACKED.get(p)
    if pp is None:
        pp = _PACKED[p] = kernels.pack_params(p)
    return pp


_PACKED: dict[PlantParams, np.ndarray] = {}


def _rows(a, width: int) -> tuple[tuple[int, ...], np.ndarray]:
    a = kernel_array(a)
    return a.shape[:-1], a.reshape(-1, width)


def pack_uncertainty(unc: Uncertainty, batch: tuple[int, ...] = ()) -> np.ndarray:
    """``[delta_f (2), delta_g, omega (2)]`` per row, shape ``batch + (5,)`` (heli_sim.kernels)."""
    df = np.asarray(unc.delta_f, dtype=float)
    dg = np.asarray(unc.delta_g, dtype=float)
    om = np.asarray(unc.omega, dtype=float)
    shape = np.broadcast_shapes(batch, df.shape[:-1], dg.shape, om.shape[:-1])
    out = np.empty(shape + (kernels.N_UNC,))
    out[..., 0:2] = df
    out[..., 2] = dg
    out[..., 3:5] = om
    return out


def inertias(theta, p: PlantParams):
    """Left-hand inertias of eqs. (1) and (2): ``Jp + M L^2`` and ``Jy + M L^2 cos^2 th``."""
    theta = kernel_array(theta)
    th = theta.reshape(-1)
    jp, jy = np.empty(th.shape), np.empty(th.shape)
    kernels.inertias_rows(packed_params(p), th, jp, jy)
    return jp.reshape(theta.shape), jy.reshape(theta.shape)


def F(x: np.ndarray, p: PlantParams) -> np.ndarray:
    """Drift term ``F(X1, X2)`` of eq. (3), shape ``(..., 2)`` (heli_sim.kernels.drift)."""
    batch, xr = _rows(x, 4)
    f, ginv = np.empty((xr.shape[0], 2)), np.empty((xr.shape[0], 4))
    kernels.drift_rows(packed_params(p), xr, f, ginv)
    return f.reshape(batch + (2,))


def G(x: np.ndarray, p: PlantParams) -> np.ndarray:
    """Input matrix ``G(X1)`` of eq. (3); depends on pitch only.  Shape ``(..., 2, 2)``."""
    jp, jy = inertias(np.asarray(x)[..., 0], p)
    row_p = np.stack([p.Kpp / jp, p.Kpy / jp], axis=-1)
    row_y = np.stack([p.Kyp / jy, p.Kyy / jy], axis=-1)
    return np.stack([row_p, row_y], axis=-2)


def G_inv(x: np.ndarray, p: PlantParams) -> np.ndarray:
    """Closed-form inverse of ``G`` (a 2x2 with pitch-dependent row scaling; heli_sim.kernels.g_inv)."""
    batch, xr = _rows(x, 4)
    f, ginv = np.empty((xr.shape[0], 2)), np.empty((xr.shape[0], 4))
    kernels.drift_rows(packed_params(p), xr, f, ginv)
    return ginv.reshape(batch + (2, 2))


def matvec(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched ``A @ v`` for ``A`` ``(..., 2, 2)`` and ``v`` ``(..., 2)``."""
    return np.einsum("...ij,...j->...i", A, v)


def derivative(
    x: np.ndarray, u_f: np.ndarray, p: PlantParams, unc: Uncertainty = NOMINAL
) -> np.ndarray:
    """State derivative of eq. (4) (heli_sim.kernels.derivative_into).

    ``X1' = X2`` and ``X2' = F + dF + omega (G + dG) u_f`` with ``dF = delta_f F`` and
    ``dG = delta_g G``; broadcasts over leading batch dimensions of ``x``, ``u_f`` and ``unc``.
    """
    x = np.asarray(x, dtype=float)
    u_f = np.asarray(u_f, dtype=float)
    batch = np.broadcast_shapes(x.shape[:-1], u_f.shape[:-1])
    un = pack_uncertainty(unc, batch)
    batch = un.shape[:-1]
    xr = kernel_array(np.broadcast_to(x, batch + (4,))).reshape(-1, 4)
    ur = kernel_array(np.broadcast_to(u_f, batch + (2,))).reshape(-1, 2)
    out = np.empty(xr.shape)
    kernels.derivative_rows(packed_params(p), np.ascontiguousarray(un).reshape(-1, kernels.N_UNC), xr, ur, out)
    return out.reshape(batch + (4,))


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
