"""LQR baselines: the paper's Fig. 2 LQR and Quanser's FF+LQR+I lab controller.

Design functions
    :func:`lqr_continuous`, :func:`lqr_discrete` (exact zero-order-hold discretisation, see
    :func:`discretize_zoh`, then :func:`dlqr`), and the Riccati residuals
    :func:`riccati_residual_continuous` / :func:`riccati_residual_discrete` used by the
    tests.

Controllers (docs/design.md section 3.3, "Baselines")
    :class:`PaperLQR` (``name = "lqr"``)
        The nominal model linearised at the operating point ``theta = psi = 0``, rates 0,
        ``u0`` the equilibrium voltage (``G u0 = -F``), with the equilibrium feedforward
        evaluated at the reference.  The paper (section 4, Fig. 2) does not give its weights;
        the defaults are Quanser's lab weights ``Q = diag(200, 200, 100, 100)``, ``R = I``.
    :class:`QuanserLQRI` (``name = "lqr_i"``)
        Quanser's FF+LQR+I: integral action on the tracking error, ``Q = diag(200, 150, 100,
        200, 50, 50)``, ``R = I``, gravity feedforward ``M g L cos(theta_d) / Kpp`` and
        +-5 V integrator anti-windup.

Both controllers know only the nominal model (a :class:`~heli_sim.params.PlantParams`),
never the plant's uncertainty ``dF``, ``dG`` or control direction ``omega``.  With
``control_period_s=None`` they use the continuous-time ARE gains; with a period ``h`` they
use the discrete-time ARE gains of the loop sampled at ``h`` with a zero-order hold, which is
what :meth:`~heli_controller.base.Controller.step` implements.

Units: angles in rad, rates in rad/s, voltages in V.  This module never imports rclpy.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from heli_common.errors import ConfigError
from heli_common.schema import CHOICE, FLOAT, FLOATS, Param, Section
from heli_common.validate import as_float, as_vector, check_keys
from heli_controller import kernels
from heli_controller.base import (DIAG_C, DIAG_TERMS, DIAG_U, Controller, RefSample, cached_kernel_args, kernel_rhs,
                                  kernel_step)
from heli_sim import kernels as sim_kernels
from heli_sim.dynamics import F, G_inv, linearize, matvec
from heli_sim.params import PlantParams

__all__ = [
    "LQRDesign",
    "PaperLQR",
    "QuanserLQRI",
    "discretize_zoh",
    "dlqr",
    "equilibrium_voltage",
    "lqr_continuous",
    "lqr_discrete",
    "lqr_from_config",
    "operating_point",
    "riccati_residual_continuous",
    "riccati_residual_discrete",
]

#: Quanser's lab weights for the state-feedback LQR, x = [theta, psi, theta', psi'].
Q_PAPER_DEFAULT = (200.0, 200.0, 100.0, 100.0)
#: Quanser's lab weights for FF+LQR+I, x = [theta, psi, theta', psi', int e_theta, int e_psi].
Q_LQRI_DEFAULT = (200.0, 150.0, 100.0, 200.0, 50.0, 50.0)
R_DEFAULT = (1.0, 1.0)
INTEGRATOR_LIMIT_V_DEFAULT = 5.0

_SYM_RTOL = 1e-10
_EIG_RTOL = 1e-12


# --------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------
def _as_matrix(name: str, M: ArrayLike, n: int, m: int) -> np.ndarray:
    """Return ``M`` as a finite float ``(n, m)`` array (python-control ``_check_shape``)."""
    try:
        arr = np.array(M, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} matrix: expected ({n}, {m}) numbers, got {M!r}") from None
    if arr.shape != (n, m):
        raise ConfigError(
            f"Incompatible dimensions of {name} matrix; expected ({n}, {m}) but found {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} matrix: expected finite entries, found {arr.tolist()}")
    return arr


def _check_symmetric(name: str, M: np.ndarray) -> np.ndarray:
    scale = max(1.0, float(np.max(np.abs(M))))
    if np.max(np.abs(M - M.T)) > _SYM_RTOL * scale:
        raise ConfigError(f"{name} matrix: expected a symmetric matrix, found {M.tolist()}")
    return 0.5 * (M + M.T)


def _check_weights(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike):
    """Validate shapes and definiteness: Q symmetric PSD, R symmetric PD."""
    A_arr = np.array(A, dtype=float)
    if A_arr.ndim != 2 or A_arr.shape[0] != A_arr.shape[1]:
        raise ConfigError(
            f"Incompatible dimensions of A matrix; expected (n, n) but found {A_arr.shape}"
        )
    n = A_arr.shape[0]
    A_arr = _as_matrix("A", A_arr, n, n)
    B_arr = np.array(B, dtype=float)
    if B_arr.ndim != 2:
        raise ConfigError(
            f"Incompatible dimensions of B matrix; expected ({n}, m) but found {B_arr.shape}"
        )
    m = B_arr.shape[1]
    B_arr = _as_matrix("B", B_arr, n, m)
    Q_arr = _check_symmetric("Q", _as_matrix("Q", Q, n, n))
    R_arr = _check_symmetric("R", _as_matrix("R", R, m, m))
    eq = np.linalg.eigvalsh(Q_arr)
    if eq.min() < -_EIG_RTOL * max(1.0, float(np.abs(eq).max())):
        raise ConfigError(
            f"Q matrix: expected positive semidefinite, found eigenvalues {eq.tolist()}"
        )
    er = np.linalg.eigvalsh(R_arr)
    if not er.min() > _EIG_RTOL * float(np.abs(er).max()):
        raise ConfigError(f"R matrix: expected positive definite, found eigenvalues {er.tolist()}")
    return A_arr, B_arr, Q_arr, R_arr


def _weight_matrix(name: str, value: ArrayLike, n: int, *, definite: bool) -> np.ndarray:
    """A weight given as a diagonal (``n`` numbers) or as a full ``(n, n)`` matrix."""
    try:
        arr = None if isinstance(value, (str, bytes)) else np.array(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is not None and arr.ndim == 2:
        return _as_matrix(name, arr, n, n)
    diag = as_vector(name, value, n, positive=definite, nonnegative=not definite)
    return np.diag(diag)


# --------------------------------------------------------------------------------------
# design functions
# --------------------------------------------------------------------------------------
def lqr_continuous(
    A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time linear quadratic regulator.

    For the system ``x' = A x + B u`` and the cost

    .. math:: J = \\int_0^\\infty (x^T Q x + u^T R u)\\, dt

    the optimal state feedback is ``u = -K x`` with

    .. math:: K = R^{-1} B^T P,

    where ``P`` is the stabilising solution of the continuous algebraic Riccati equation

    .. math:: A^T P + P A - P B R^{-1} B^T P + Q = 0.

    Parameters
    ----------
    A : (n, n) array_like
        Dynamics matrix.
    B : (n, m) array_like
        Input matrix.
    Q : (n, n) array_like
        State weight, symmetric positive semidefinite.
    R : (m, m) array_like
        Input weight, symmetric positive definite.

    Returns
    -------
    K : (m, n) ndarray
        State feedback gain.
    P : (n, n) ndarray
        Solution of the Riccati equation.

    Raises
    ------
    ConfigError
        On wrong shapes, a non-symmetric or indefinite weight, or when no stabilising
        solution exists (for example ``(A, B)`` not stabilisable, or an undamped mode of
        ``A`` that ``Q`` does not see).

    References
    ----------
    python-control ``control.lqr``; scipy ``scipy.linalg.solve_continuous_are``.
    """
    A_, B_, Q_, R_ = _check_weights(A, B, Q, R)
    try:
        import scipy.linalg  # the designs only: imported when an LQR is designed

        P = scipy.linalg.solve_continuous_are(A_, B_, Q_, R_)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(
            f"LQR: the continuous Riccati equation has no stabilising solution ({exc})"
        ) from None
    K = np.linalg.solve(R_, B_.T @ P)
    eig = np.linalg.eigvals(A_ - B_ @ K)
    if not np.all(np.isfinite(K)) or eig.real.max() >= 0.0:
        raise ConfigError(f"LQR: no stabilising gain; closed-loop eigenvalues {eig.tolist()}")
    return K, P


def discretize_zoh(A: ArrayLike, B: ArrayLike, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``x' = A x + B u`` with period ``dt``.

    .. math::
        \\exp\\left(\\begin{bmatrix} A & B \\\\ 0 & 0 \\end{bmatrix} dt\\right)
        = \\begin{bmatrix} A_d & B_d \\\\ 0 & I \\end{bmatrix},
        \\qquad A_d = e^{A\\,dt},\\ B_d = \\int_0^{dt} e^{A s}\\, ds\\, B.

    Returns ``(Ad, Bd)`` with the shapes of ``(A, B)``.
    """
    dt = as_float("control_period_s", dt, positive=True)
    A_ = np.array(A, dtype=float)
    B_ = np.array(B, dtype=float)
    if A_.ndim != 2 or A_.shape[0] != A_.shape[1]:
        raise ConfigError(
            f"Incompatible dimensions of A matrix; expected (n, n) but found {A_.shape}"
        )
    n = A_.shape[0]
    if B_.ndim != 2 or B_.shape[0] != n:
        m_txt = B_.shape[1] if B_.ndim == 2 else "m"
        raise ConfigError(
            f"Incompatible dimensions of B matrix; expected ({n}, {m_txt}) but found {B_.shape}"
        )
    m = B_.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A_
    M[:n, n:] = B_
    import scipy.linalg

    E = scipy.linalg.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def dlqr(
    Ad: ArrayLike, Bd: ArrayLike, Q: ArrayLike, R: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete-time linear quadratic regulator for ``x_{k+1} = Ad x_k + Bd u_k``.

    Minimises :math:`J = \\sum_k (x_k^T Q x_k + u_k^T R u_k)` with ``u_k = -K x_k``,

    .. math:: K = (R + B_d^T P B_d)^{-1} B_d^T P A_d,

    where ``P`` is the stabilising solution of the discrete algebraic Riccati equation

    .. math::
        A_d^T P A_d - P - A_d^T P B_d (R + B_d^T P B_d)^{-1} B_d^T P A_d + Q = 0.

    Parameters and errors as :func:`lqr_continuous`; the closed loop ``Ad - Bd K`` is
    checked to be Schur (spectral radius < 1).
    """
    A_, B_, Q_, R_ = _check_weights(Ad, Bd, Q, R)
    try:
        import scipy.linalg

        P = scipy.linalg.solve_discrete_are(A_, B_, Q_, R_)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(
            f"LQR: the discrete Riccati equation has no stabilising solution ({exc})"
        ) from None
    K = np.linalg.solve(R_ + B_.T @ P @ B_, B_.T @ P @ A_)
    eig = np.linalg.eigvals(A_ - B_ @ K)
    if not np.all(np.isfinite(K)) or np.abs(eig).max() >= 1.0:
        raise ConfigError(f"LQR: no stabilising gain; closed-loop eigenvalues {eig.tolist()}")
    return K, P


def lqr_discrete(
    A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain for the continuous plant ``(A, B)`` sampled with a zero-order hold at ``dt``.

    ``(A, B)`` is discretised exactly by :func:`discretize_zoh` and the discrete Riccati
    equation is solved by :func:`dlqr`:
    ``K = (R + Bd^T P Bd)^{-1} Bd^T P Ad``.  ``Q`` and ``R`` weigh each sample (the same
    ratio as the continuous cost; scaling both by ``dt`` leaves ``K`` unchanged).

    Returns ``(K, P)``; ``K`` is ``(m, n)`` and the control law is ``u_k = -K x_k``.
    """
    Ad, Bd = discretize_zoh(A, B, dt)
    return dlqr(Ad, Bd, Q, R)


def riccati_residual_continuous(
    A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, P: ArrayLike
) -> float:
    """Relative residual of the continuous ARE.

    .. math::
        \\frac{\\|A^T P + P A - P B R^{-1} B^T P + Q\\|_F}
             {\\|A^T P\\|_F + \\|P A\\|_F + \\|P B R^{-1} B^T P\\|_F + \\|Q\\|_F}

    The denominator is the size of the terms that cancel, so the value is near machine
    precision for an accurate solution whatever the scaling of the problem.
    """
    A, B, Q, R, P = (np.asarray(M, dtype=float) for M in (A, B, Q, R, P))
    PA = P @ A
    PBRBP = P @ B @ np.linalg.solve(R, B.T @ P)
    res = PA.T + PA - PBRBP + Q
    norm = np.linalg.norm
    return float(norm(res) / (2.0 * norm(PA) + norm(PBRBP) + norm(Q)))


def riccati_residual_discrete(
    Ad: ArrayLike, Bd: ArrayLike, Q: ArrayLike, R: ArrayLike, P: ArrayLike
) -> float:
    """Relative residual of the discrete ARE.

    .. math::
        \\frac{\\|A_d^T P A_d - P - A_d^T P B_d (R + B_d^T P B_d)^{-1} B_d^T P A_d + Q\\|_F}
             {\\|A_d^T P A_d\\|_F + \\|P\\|_F
              + \\|A_d^T P B_d (R + B_d^T P B_d)^{-1} B_d^T P A_d\\|_F + \\|Q\\|_F}
    """
    Ad, Bd, Q, R, P = (np.asarray(M, dtype=float) for M in (Ad, Bd, Q, R, P))
    APA = Ad.T @ P @ Ad
    BPA = Bd.T @ P @ Ad
    corr = BPA.T @ np.linalg.solve(R + Bd.T @ P @ Bd, BPA)
    res = APA - P - corr + Q
    norm = np.linalg.norm
    return float(norm(res) / (norm(APA) + norm(P) + norm(corr) + norm(Q)))


# --------------------------------------------------------------------------------------
# model at the operating point
# --------------------------------------------------------------------------------------
def equilibrium_voltage(xd: np.ndarray, p: PlantParams) -> np.ndarray:
    """Voltage that holds the nominal model at rest at ``xd``: ``u = -G^{-1}(xd) F(xd)``.

    With zero rates this is ``Kmat^{-1} [M g L cos(theta), 0]`` (``Kmat`` the thrust-gain
    matrix): the gravity feedforward generalised for the cross-couplings ``Kpy``, ``Kyp``.
    Broadcasts over leading dimensions of ``xd`` ``(..., 4)``.
    """
    return -matvec(G_inv(xd, p), F(xd, p))


def operating_point(p: PlantParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x0, u0, A, B)``: the nominal model linearised at ``theta = psi = 0``, at rest.

    ``u0`` solves ``G(x0) u0 = -F(x0)``.  ``A`` and ``B`` come from
    :func:`heli_sim.dynamics.linearize` with the nominal model (no uncertainty, omega = I).
    """
    x0 = np.zeros(4)
    u0 = equilibrium_voltage(x0, p)
    A, B = linearize(x0, u0, p)
    return x0, u0, A, B


@dataclass(frozen=True)
class LQRDesign:
    """One LQR design: the matrices its Riccati equation was solved for, and the result.

    ``A``, ``B`` are continuous-time when ``dt is None`` and the sampled-data (ZOH) matrices
    otherwise, so ``riccati_residual_continuous(A, B, Q, R, P)`` or
    ``riccati_residual_discrete(A, B, Q, R, P)`` checks the design.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray
    P: np.ndarray
    dt: float | None

    @property
    def closed_loop_eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A - self.B @ self.K)


def _period(control_period_s: float | None) -> float | None:
    if control_period_s is None:
        return None
    return as_float("control_period_s", control_period_s, positive=True)


# --------------------------------------------------------------------------------------
# the paper's Fig. 2 baseline
# --------------------------------------------------------------------------------------
class PaperLQR(Controller):
    """LQR of the paper's Fig. 2: linearised nominal model plus equilibrium feedforward.

    .. math::
        u = u_{ff}(y_d) - K (x - [y_d, \\dot y_d]),\\qquad
        u_{ff}(y_d) = -G^{-1}(x_d) F(x_d),\\ x_d = [y_d, 0, 0]

    ``K`` is the LQR gain of ``(A, B)`` = the nominal model linearised at ``theta = psi = 0``,
    rates 0, ``u0 = -G^{-1} F`` (:func:`operating_point`).  ``u_ff`` is the gravity
    feedforward generalised for the thrust cross-couplings: it holds the nominal model at
    rest at any constant reference.  The controller has no states.

    The paper does not give its LQR weights (section 4 only says "we designed an LQR
    controller after linearizing"); the defaults are Quanser's lab weights
    ``Q = diag(200, 200, 100, 100)``, ``R = I``.

    Parameters
    ----------
    params : PlantParams
        The nominal model.  The plant's uncertainty and ``omega`` are not known.
    q : array_like, optional
        4 diagonal entries of ``Q``, or the full ``(4, 4)`` matrix.
    r : array_like, optional
        2 diagonal entries of ``R``, or the full ``(2, 2)`` matrix.
    control_period_s : float, optional
        ``None`` for the continuous-time ARE gain; otherwise the discrete ARE gain of the
        loop sampled with a zero-order hold at this period.

    Raises
    ------
    ConfigError
        A weight of the wrong shape, not finite, not symmetric, ``Q`` not positive
        semi-definite or ``R`` not positive definite; a period that is not positive; no
        stabilising gain.
    """

    name = "lqr"
    state_names = ()
    n_weights = 4

    def __init__(
        self,
        params: PlantParams,
        *,
        q: ArrayLike | None = None,
        r: ArrayLike | None = None,
        control_period_s: float | None = None,
    ) -> None:
        self.params = params
        self.control_period_s = _period(control_period_s)
        self.x0, self.u0, self.A, self.B = operating_point(params)
        self.design = self._design(
            Q_PAPER_DEFAULT if q is None else q, R_DEFAULT if r is None else r
        )

    # -- gains ---------------------------------------------------------------------------
    def _design(self, q: ArrayLike, r: ArrayLike) -> LQRDesign:
        Q = _weight_matrix(f"{self.name}.q", q, self.n_weights, definite=False)
        R = _weight_matrix(f"{self.name}.r", r, 2, definite=True)
        A, B = self._design_system()
        if self.control_period_s is None:
            K, P = lqr_continuous(A, B, Q, R)
        else:
            K, P = dlqr(A, B, Q, R)
        return LQRDesign(A=A, B=B, Q=Q, R=R, K=K, P=P, dt=self.control_period_s)

    def _design_system(self) -> tuple[np.ndarray, np.ndarray]:
        if self.control_period_s is None:
            return self.A, self.B
        return discretize_zoh(self.A, self.B, self.control_period_s)

    @property
    def K(self) -> np.ndarray:
        """State feedback gain ``(2, 4)``."""
        return self.design.K

    def set_gains(self, **gains: Any) -> None:
        """Redesign with new weights ``q=...`` and/or ``r=...`` (diagonals or matrices).

        The new gain is computed and validated first; on a :class:`ConfigError` the old gain
        stays in force.  Takes effect at the next call of ``rhs``/``step``.
        """
        check_keys(self.name, gains, ("q", "r"))
        q = gains.get("q", self.design.Q)
        r = gains.get("r", self.design.R)
        self.design = self._design(q, r)  # raises before assigning

    # -- control law (compiled: heli_controller.kernels) -----------------------------------
    def kernel_args(self) -> kernels.KernelArgs:
        """The :class:`~heli_controller.kernels.KernelArgs` of this LQR: ``matrix1 = K``."""
        return cached_kernel_args(self, (self.design, self.params), self._pack)

    def _pack(self) -> kernels.KernelArgs:
        P = kernels.pack_gains(sim_kernels.pack_params(self.params))
        return kernels.KernelArgs(kernels.LQR, P, np.ascontiguousarray(self.design.K, dtype=float), np.zeros((4, 2)))

    def rhs(self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray):
        """``u = u_ff(yd) - K (x - [yd, yd'])``; no states."""
        return kernel_rhs(self, x, ref, c)

    compiled_step = True  # step is kernel_step: guarded_step calls the kernel itself

    def step(self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray, h: float):
        return kernel_step(self, x, ref, c, h)

    #: e, u_ff and u (offsets heli_controller.base.DIAG_*)
    diagnostic_sources = (("e_theta", DIAG_TERMS), ("e_psi", DIAG_TERMS + 1), ("u_ff_pitch", DIAG_TERMS + 7),
                          ("u_ff_yaw", DIAG_TERMS + 8), ("u_pitch", DIAG_U), ("u_yaw", DIAG_U + 1))


# --------------------------------------------------------------------------------------
# Quanser's FF+LQR+I
# --------------------------------------------------------------------------------------
class QuanserLQRI(Controller):
    """Quanser's lab controller FF+LQR+I, with integrator anti-windup.

    Augmented state ``[theta, psi, theta', psi', xi_theta, xi_psi]`` with the integrated
    tracking error ``xi' = e = y - yd`` (sign convention: ``e`` is measured minus desired,
    the same as ``Z1`` of eq. (10)).  The LQR gain ``K = [K_x, K_i]`` of the augmented
    linearised model gives

    .. math::
        u = u_{ff} - K_x (x - [y_d, \\dot y_d]) - \\mathrm{sat}_{\\pm V_i}(K_i \\xi),\\qquad
        u_{ff} = [M g L \\cos\\theta_d / K_{pp},\\ 0]

    (:func:`heli_sim.dynamics.gravity_voltage`).  Unlike :class:`PaperLQR`, the feedforward
    is Quanser's pitch-only one: the yaw torque ``Kyp Vp_ff`` it causes is left to the
    integrator.

    Anti-windup (``integrator_limit_v``, default 5 V): the integral voltage
    ``v = K_i xi`` is kept in the box ``|v_j| <= V_i`` by conditional integration written in
    the state derivative, so the continuous-time ODE stays well posed (a bounded,
    piecewise-continuous right-hand side; no state resets inside the integrator):

    * ``v' = K_i e``; a channel ``j`` with ``v_j >= V_i`` and ``v'_j > 0`` (or ``v_j <= -V_i``
      and ``v'_j < 0``) has ``v'_j`` set to 0, and ``xi' = K_i^{-1} v'``.  The other
      channel keeps integrating.
    * The output uses ``sat(v)``, so the clamp also holds when ``v`` is outside the box
      (after a gain change or an initial state outside it).
    * :meth:`step` (sampled data) additionally projects ``xi_{k+1}`` back onto the box, since
      one Euler step can overshoot it.

    ``K_i`` must be nonsingular (it is for any ``Q`` that weighs both integrators).

    With ``control_period_s = h`` the gain is the discrete LQR of the model the sampled
    controller implements: the plant ZOH-discretised and the integrator advanced by the
    Euler step of :meth:`step`, ``xi_{k+1} = xi_k + h (y_k - yd_k)``.

    Parameters
    ----------
    params : PlantParams
        Nominal model.
    q : array_like, optional
        6 diagonal entries of ``Q`` or a ``(6, 6)`` matrix; default
        ``diag(200, 150, 100, 200, 50, 50)``.
    r : array_like, optional
        2 diagonal entries of ``R`` or a ``(2, 2)`` matrix; default ``I``.
    control_period_s : float, optional
        As :class:`PaperLQR`.
    integrator_limit_v : float
        Per-channel bound of the integral action's voltage [V].

    Raises
    ------
    ConfigError
        As :class:`PaperLQR`; a singular integral gain; a bad ``integrator_limit_v``.
    """

    name = "lqr_i"
    state_names = ("int_e_theta", "int_e_psi")
    n_weights = 6

    def __init__(
        self,
        params: PlantParams,
        *,
        q: ArrayLike | None = None,
        r: ArrayLike | None = None,
        control_period_s: float | None = None,
        integrator_limit_v: float = INTEGRATOR_LIMIT_V_DEFAULT,
    ) -> None:
        self.params = params
        self.control_period_s = _period(control_period_s)
        self.integrator_limit_v = as_float(
            f"{self.name}.integrator_limit_v", integrator_limit_v, positive=True
        )
        self.x0, self.u0, self.A, self.B = operating_point(params)
        self._set_design(
            self._design(Q_LQRI_DEFAULT if q is None else q, R_DEFAULT if r is None else r)
        )

    # -- gains ---------------------------------------------------------------------------
    def _design_system(self) -> tuple[np.ndarray, np.ndarray]:
        C = np.hstack([np.eye(2), np.zeros((2, 2))])
        Aa = np.zeros((6, 6))
        Ba = np.zeros((6, 2))
        if self.control_period_s is None:
            Aa[:4, :4] = self.A
            Aa[4:, :4] = C  # xi' = y - yd
            Ba[:4] = self.B
        else:
            h = self.control_period_s
            Ad, Bd = discretize_zoh(self.A, self.B, h)
            Aa[:4, :4] = Ad
            Aa[4:, :4] = h * C  # xi_{k+1} = xi_k + h (y_k - yd_k), as in step()
            Aa[4:, 4:] = np.eye(2)
            Ba[:4] = Bd
        return Aa, Ba

    def _design(self, q: ArrayLike, r: ArrayLike) -> LQRDesign:
        Q = _weight_matrix(f"{self.name}.q", q, self.n_weights, definite=False)
        R = _weight_matrix(f"{self.name}.r", r, 2, definite=True)
        A, B = self._design_system()
        if self.control_period_s is None:
            K, P = lqr_continuous(A, B, Q, R)
        else:
            K, P = dlqr(A, B, Q, R)
        K_i = K[:, 4:]
        if np.linalg.cond(K_i) > 1e12:
            raise ConfigError(
                f"{self.name}: the integral gain K_i = {K_i.tolist()} is singular; "
                "weigh both integrator states in q"
            )
        return LQRDesign(A=A, B=B, Q=Q, R=R, K=K, P=P, dt=self.control_period_s)

    def _set_design(self, design: LQRDesign) -> None:
        # one tuple, replaced at once, so rhs never sees a half-updated gain set
        K_i = design.K[:, 4:]
        self._gains = (design, design.K[:, :4].copy(), K_i.copy(), np.linalg.inv(K_i))

    @property
    def design(self) -> LQRDesign:
        return self._gains[0]

    @property
    def K(self) -> np.ndarray:
        """Augmented gain ``[K_x, K_i]``, ``(2, 6)``."""
        return self._gains[0].K

    @property
    def K_x(self) -> np.ndarray:
        return self._gains[1]

    @property
    def K_i(self) -> np.ndarray:
        """Integral gain ``(2, 2)``."""
        return self._gains[2]

    def set_gains(self, **gains: Any) -> None:
        """Redesign with new ``q``/``r`` and/or set ``integrator_limit_v``.

        Everything is validated before anything changes; on a :class:`ConfigError` the old
        gains stay in force.  The integral voltage ``K_i xi`` changes with ``K_i`` (the
        controller state belongs to the runner), and the clamp applies at once.
        """
        check_keys(self.name, gains, ("q", "r", "integrator_limit_v"))
        limit = self.integrator_limit_v
        if "integrator_limit_v" in gains:
            limit = as_float(
                f"{self.name}.integrator_limit_v", gains["integrator_limit_v"], positive=True
            )
        design = self.design
        if "q" in gains or "r" in gains:
            design = self._design(gains.get("q", design.Q), gains.get("r", design.R))
        self._set_design(design)
        self.integrator_limit_v = limit

    # -- control law (compiled: heli_controller.kernels) -----------------------------------
    def kernel_args(self) -> kernels.KernelArgs:
        """The :class:`~heli_controller.kernels.KernelArgs` of this LQR: ``matrix1 = K_x``,
        ``matrix2 = [K_i; K_i^-1]``, ``gains.integrator_limit_v``."""
        return cached_kernel_args(self, (self._gains, self.params, self.integrator_limit_v), self._pack)

    def _pack(self) -> kernels.KernelArgs:
        _, K_x, K_i, K_i_inv = self._gains
        P = kernels.pack_gains(sim_kernels.pack_params(self.params), integrator_limit_v=self.integrator_limit_v)
        return kernels.KernelArgs(kernels.LQR_I, P, np.ascontiguousarray(K_x, dtype=float),
                                  np.ascontiguousarray(np.vstack([K_i, K_i_inv]), dtype=float))

    def rhs(self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray):
        return kernel_rhs(self, x, ref, c)

    compiled_step = True  # step is kernel_step: guarded_step calls the kernel itself

    def step(self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray, h: float):
        """Euler step of ``xi`` over one period, projected so that ``|K_i xi| <= limit``."""
        return kernel_step(self, x, ref, c, h)

    #: e, the integrals, u_ff, the integral action, the windup flags and u
    #: (offsets heli_controller.base.DIAG_*)
    diagnostic_sources = tuple(zip(
        ("e_theta", "e_psi", "int_e_theta", "int_e_psi", "u_ff_pitch", "u_ff_yaw", "u_i_pitch", "u_i_yaw",
         "windup_pitch", "windup_yaw", "u_pitch", "u_yaw"),
        (DIAG_TERMS, DIAG_TERMS + 1, DIAG_C, DIAG_C + 1, DIAG_TERMS + 7, DIAG_TERMS + 8, DIAG_TERMS + 9,
         DIAG_TERMS + 10, DIAG_TERMS + 11, DIAG_TERMS + 12, DIAG_U, DIAG_U + 1)))


# --------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------
VARIANTS = {"paper": PaperLQR, "ff_lqr_i": QuanserLQRI}

#: The lqr_controller section (heli_common.schema).  One section serves both variants: the
#: weights of the other variant are accepted, validated and unused.  ``param_set`` and the
#: node's own keys are added by heli_2dof.contract.params.
LQR_SCHEMA = Section("lqr_controller", (
    Param("variant", CHOICE, "paper", "paper (Fig. 2 LQR with equilibrium feedforward) or ff_lqr_i (Quanser "
          "FF+LQR+I)", choices=tuple(VARIANTS)),
    Param("q", FLOATS, list(Q_PAPER_DEFAULT), "diag(Q) of variant paper, x = [theta, psi, theta', psi']",
          size=PaperLQR.n_weights, nonnegative=True, tunable=True),
    Param("qi", FLOATS, list(Q_LQRI_DEFAULT), "diag(Qi) of variant ff_lqr_i, [x, int e_theta, int e_psi]",
          size=QuanserLQRI.n_weights, nonnegative=True, tunable=True),
    Param("r", FLOATS, list(R_DEFAULT), "diag(R), [Vp, Vy]", size=2, positive=True, tunable=True),
    Param("integrator_limit_v", FLOAT, INTEGRATOR_LIMIT_V_DEFAULT, "ff_lqr_i: anti-windup bound of the integral "
          "voltage", unit="V", positive=True, tunable=True),
), description="the LQR baselines: the paper's LQR (Fig. 2) and Quanser's FF+LQR+I")
CONFIG_KEYS = LQR_SCHEMA.keys


def lqr_from_config(
    cfg: Mapping[str, Any],
    params: PlantParams,
    control_period_s: float | None = None,
    section: str = "lqr_controller",
) -> Controller:
    """Build an LQR baseline from its config section.

    ``cfg`` keys (all optional):

    ``variant``
        ``"paper"`` (:class:`PaperLQR`, default) or ``"ff_lqr_i"`` (:class:`QuanserLQRI`).
    ``q``
        Diagonal of ``Q`` of ``paper``: 4 non-negative numbers (states [th, ps, th', ps']).
    ``qi``
        Diagonal of ``Qi`` of ``ff_lqr_i``: 6 non-negative numbers (the states plus the two
        error integrals).  Separate keys let one section serve both variants.
    ``r``
        Diagonal of ``R``: 2 positive numbers.
    ``integrator_limit_v``
        Anti-windup bound [V] of ``ff_lqr_i`` (positive, default 5.0).  Accepted and
        validated but unused for ``paper``, so one section serves both variants.

    Parameters
    ----------
    cfg : mapping
        The section's values (keys above).
    params : PlantParams
        The nominal model the design linearises.
    control_period_s : float, optional
        Positive: a discrete design for this period [s]; None: continuous.
    section : str
        The section's name, for messages.

    Returns
    -------
    PaperLQR or QuanserLQRI

    Raises
    ------
    ConfigError
        Naming ``section.key``: an unknown key, a bad value, or weights with which the
        design fails.
    """
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{section}: expected a mapping of parameters, got {cfg!r}")
    v = LQR_SCHEMA.parse(cfg, section)
    cls = VARIANTS[v.get("variant", "paper")]
    q_key = "qi" if cls is QuanserLQRI else "q"
    q = v.get(q_key)
    r = v.get("r")
    limit = LQR_SCHEMA.value(cfg, "integrator_limit_v", section)
    period = None
    if control_period_s is not None:
        period = as_float(f"{section}.control_period_s", control_period_s, positive=True)
    try:
        if cls is QuanserLQRI:
            return QuanserLQRI(
                params, q=q, r=r, control_period_s=period, integrator_limit_v=limit
            )
        return PaperLQR(params, q=q, r=r, control_period_s=period)
    except ConfigError as exc:
        raise ConfigError(f"{section}: {exc}") from None
