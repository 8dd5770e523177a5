"""The paper's adaptive neural fault-tolerant controller and the conventional RBF baseline.

Proposed controller (Wu et al. 2022, eqs. 10, 17-21), with ``x = [X1, X2]``:

    Z1 = X1 - yd,  alpha1 = yd' - K1 Z1,  Z2 = X2 - alpha1                      (10)
    Xi = Z1 + K2 Z2 + F + theta_hat/(2 lambda^2) Z2 Psi^T Psi + eta_hat         (18)
    u  = G^-1 N(kappa) Xi,  N(kappa) = kappa^2 cos(kappa)                       (17)
    theta_hat' = Gamma [ 1/(2 lambda^2) Z2^T Z2 Psi^T Psi - sigma theta_hat ]   (19)*
    eta_hat'   = Gamma1 ( Z2 - sigma1 eta_hat )                                 (20)*
    kappa'     = Z2^T Xi                                                        (21)

(*) Sign erratum.  The paper prints ``+ sigma theta_hat`` in (19) and ``+ sigma1 eta_hat``
in (20).  Its own proof (eqs. 23-24) uses ``-sigma theta_tilde theta_hat`` and
``-sigma1 eta_tilde^T eta_hat``, which need the leakage terms to be negative; with the
printed signs the leakage is destabilising and the estimates drift.  We implement the
negative signs; ``printed_signs=True`` restores the printed form for comparison.

Conventional baseline (Remark 3): the n x 2 weight matrix ``W_hat`` replaces the single
parameter theta_hat,

    Xi = Z1 + K2 Z2 + F + W_hat^T Psi + eta_hat
    W_hat' = Gamma ( Psi Z2^T - sigma W_hat )

Controller state layout ``c``: proposed ``[theta_hat, eta_hat_p, eta_hat_y, kappa]``;
conventional ``[eta_hat_p, eta_hat_y, kappa, W_hat (row-major n x 2)]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from heli_2dof.errors import ConfigError
from heli_2dof.validate import as_bool, as_choice, as_float, as_int, as_vector, check_keys
from heli_controller.base import Controller, RefSample
from heli_controller.nussbaum import nussbaum
from heli_controller.rbf import LAYOUTS, PAPER_CENTERS, PAPER_WIDTH, RBFNetwork, rbf_input
from heli_sim import dynamics
from heli_sim.params import PlantParams


@dataclass(frozen=True)
class AdaptiveGains:
    """Gains of eqs. (10), (18)-(20); defaults are the paper's section 4 settings.

    ``sigma1`` is not given in the paper; 1e-4 (DESIGN.md section 3).
    """

    k1: np.ndarray = field(default_factory=lambda: np.array([25.0, 25.0]))  # K1 = diag(k1)
    k2: np.ndarray = field(default_factory=lambda: np.array([45.0, 45.0]))  # K2 = diag(k2)
    lam: float = 0.01  # lambda
    sigma: float = 1e-4
    gamma: float = 2.0  # Gamma
    gamma1: np.ndarray = field(default_factory=lambda: np.array([5.0, 5.0]))  # Gamma1 = diag(gamma1)
    sigma1: float = 1e-4


#: Gains that can be changed while running (ROS parameter names).
TUNABLE = ("k1", "k2", "lambda", "sigma", "gamma", "gamma1", "sigma1")


def validate_gains(section: str, values: dict[str, Any], base: AdaptiveGains) -> AdaptiveGains:
    """Return ``base`` updated with ``values`` (ROS names), or raise ConfigError."""
    check_keys(section, values, TUNABLE)
    upd: dict[str, Any] = {}
    for key, value in values.items():
        k = f"{section}.{key}"
        if key in ("k1", "k2", "gamma1"):
            upd[key] = as_vector(k, value, 2, positive=True)
        elif key == "lambda":
            upd["lam"] = as_float(k, value, positive=True)
        elif key == "gamma":
            upd[key] = as_float(k, value, positive=True)
        else:  # sigma, sigma1: leakage, may be zero
            upd[key] = as_float(k, value, nonnegative=True)
    return replace(base, **upd)


class _AdaptiveBase(Controller):
    """Shared error dynamics (eq. 10), Nussbaum gain and fault estimate (eq. 20)."""

    def __init__(
        self,
        params: PlantParams,
        gains: AdaptiveGains | None = None,
        rbf: RBFNetwork | None = None,
        *,
        printed_signs: bool = False,
    ):
        self.params = params
        self.gains = gains or AdaptiveGains()
        self.rbf = rbf or RBFNetwork.from_layout()
        if self.rbf.n_inputs != 10:
            raise ConfigError(f"rbf: expected 10 inputs [X1, X2, yd, yd', yd''], got {self.rbf.n_inputs}")
        self.printed_signs = printed_signs
        # +1 implements the erratum (negative leakage), -1 the printed form.
        self._leak = -1.0 if printed_signs else 1.0

    def set_gains(self, **gains: Any) -> None:
        self.gains = validate_gains(self.name, gains, self.gains)

    def _errors(self, x: np.ndarray, ref: RefSample):
        g = self.gains
        z1 = x[..., :2] - ref.yd  # eq. (10)
        alpha1 = ref.yd_dot - g.k1 * z1
        z2 = x[..., 2:] - alpha1
        psi = self.rbf(rbf_input(x, ref.yd, ref.yd_dot, ref.yd_ddot))
        return z1, z2, psi


class AdaptiveNNFTC(_AdaptiveBase):
    """The proposed controller: one-parameter RBF law, Nussbaum gain, fault estimate."""

    name = "adaptive"
    state_names = ("theta_hat", "eta_hat_pitch", "eta_hat_yaw", "kappa")

    def _xi(self, x, ref, c):
        g = self.gains
        z1, z2, psi = self._errors(x, ref)
        s = np.sum(psi * psi, axis=-1)  # Psi^T Psi
        theta_hat, eta_hat, kappa = c[..., 0], c[..., 1:3], c[..., 3]
        h = 0.5 / (g.lam * g.lam)  # 1 / (2 lambda^2)
        xi = z1 + g.k2 * z2 + dynamics.F(x, self.params) + (h * theta_hat * s)[..., None] * z2 + eta_hat  # (18)
        return z1, z2, s, xi, theta_hat, eta_hat, kappa, h

    def rhs(self, t, x, ref, c):
        g = self.gains
        z1, z2, s, xi, theta_hat, eta_hat, kappa, h = self._xi(x, ref, c)
        n = nussbaum(kappa)
        u = dynamics.matvec(dynamics.G_inv(x, self.params), n[..., None] * xi)  # (17)
        c_dot = np.empty_like(c)
        c_dot[..., 0] = g.gamma * (h * np.sum(z2 * z2, axis=-1) * s - self._leak * g.sigma * theta_hat)  # (19)*
        c_dot[..., 1:3] = g.gamma1 * (z2 - self._leak * g.sigma1 * eta_hat)  # (20)*
        c_dot[..., 3] = np.sum(z2 * xi, axis=-1)  # (21)
        return u, c_dot

    def diagnostics(self, t, x, ref, c):
        z1, z2, s, xi, theta_hat, eta_hat, kappa, _ = self._xi(x, ref, c)
        return {
            "theta_hat": float(theta_hat),
            "eta_hat_pitch": float(eta_hat[0]),
            "eta_hat_yaw": float(eta_hat[1]),
            "kappa": float(kappa),
            "n_kappa": float(nussbaum(kappa)),
            "psi_sq": float(s),
            "z1_pitch": float(z1[0]),
            "z1_yaw": float(z1[1]),
            "z2_pitch": float(z2[0]),
            "z2_yaw": float(z2[1]),
        }


class ConventionalRBF(_AdaptiveBase):
    """Remark 3 baseline: full weight matrix ``W_hat`` (n x 2) instead of theta_hat."""

    name = "conventional"

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        n = self.rbf.n_nodes
        self.state_names = ("eta_hat_pitch", "eta_hat_yaw", "kappa") + tuple(
            f"w_{i}_{j}" for i in range(n) for j in ("pitch", "yaw")
        )

    def _xi(self, x, ref, c):
        g = self.gains
        z1, z2, psi = self._errors(x, ref)
        eta_hat, kappa = c[..., 0:2], c[..., 2]
        w = c[..., 3:].reshape(c.shape[:-1] + (self.rbf.n_nodes, 2))
        nn = np.einsum("...ij,...i->...j", w, psi)  # W_hat^T Psi
        xi = z1 + g.k2 * z2 + dynamics.F(x, self.params) + nn + eta_hat
        return z1, z2, psi, w, xi, eta_hat, kappa

    def rhs(self, t, x, ref, c):
        g = self.gains
        z1, z2, psi, w, xi, eta_hat, kappa = self._xi(x, ref, c)
        n = nussbaum(kappa)
        u = dynamics.matvec(dynamics.G_inv(x, self.params), n[..., None] * xi)
        c_dot = np.empty_like(c)
        c_dot[..., 0:2] = g.gamma1 * (z2 - self._leak * g.sigma1 * eta_hat)
        c_dot[..., 2] = np.sum(z2 * xi, axis=-1)
        w_dot = g.gamma * (psi[..., :, None] * z2[..., None, :] - self._leak * g.sigma * w)
        c_dot[..., 3:] = w_dot.reshape(c.shape[:-1] + (-1,))
        return u, c_dot

    def diagnostics(self, t, x, ref, c):
        z1, z2, psi, w, xi, eta_hat, kappa = self._xi(x, ref, c)
        return {
            "theta_hat": float(np.sum(w * w)),  # ||W_hat||^2, comparable with theta_hat
            "eta_hat_pitch": float(eta_hat[0]),
            "eta_hat_yaw": float(eta_hat[1]),
            "kappa": float(kappa),
            "n_kappa": float(nussbaum(kappa)),
            "psi_sq": float(np.sum(psi * psi)),
            "z1_pitch": float(z1[0]),
            "z1_yaw": float(z1[1]),
            "z2_pitch": float(z2[0]),
            "z2_yaw": float(z2[1]),
        }


#: Config keys of the adaptive_controller section and their meaning.
CONFIG_KEYS = TUNABLE + (
    "param_set",
    "law",
    "printed_signs",
    "rbf_centers",
    "rbf_width",
    "rbf_layout",
    "rbf_grid_inputs",
    "theta_hat0",
    "eta_hat0",
    "kappa0",
)


def adaptive_from_config(
    cfg: dict[str, Any], params: PlantParams, section: str = "adaptive_controller", law: str | None = None
) -> Controller:
    """Build the proposed (``law: proposed``) or conventional controller from its section.

    ``param_set`` selects the nominal model the controller knows (``F`` and ``G``); it is
    read by the caller, who passes ``params``.
    """
    check_keys(section, cfg, CONFIG_KEYS)
    gains = validate_gains(section, {k: cfg[k] for k in TUNABLE if k in cfg}, AdaptiveGains())
    law = law or as_choice(f"{section}.law", cfg.get("law", "proposed"), ("proposed", "conventional"))
    rbf = RBFNetwork.from_layout(
        as_vector(f"{section}.rbf_centers", cfg.get("rbf_centers", list(PAPER_CENTERS))),
        as_float(f"{section}.rbf_width", cfg.get("rbf_width", PAPER_WIDTH), positive=True),
        as_choice(f"{section}.rbf_layout", cfg.get("rbf_layout", "diagonal"), LAYOUTS),
        [as_int(f"{section}.rbf_grid_inputs", i, low=0, high=9) for i in cfg.get("rbf_grid_inputs", [0, 1])],
    )
    printed = as_bool(f"{section}.printed_signs", cfg.get("printed_signs", False))
    cls = AdaptiveNNFTC if law == "proposed" else ConventionalRBF
    ctrl = cls(params, gains, rbf, printed_signs=printed)
    c0 = ctrl.initial_state()
    eta0 = as_vector(f"{section}.eta_hat0", cfg.get("eta_hat0", [0.0, 0.0]), 2)
    kappa0 = as_float(f"{section}.kappa0", cfg.get("kappa0", 0.0))
    if law == "proposed":
        c0[0] = as_float(f"{section}.theta_hat0", cfg.get("theta_hat0", 0.0), nonnegative=True)
        c0[1:3], c0[3] = eta0, kappa0
    else:
        c0[0:2], c0[2] = eta0, kappa0
    ctrl.set_initial_state(c0)
    return ctrl
