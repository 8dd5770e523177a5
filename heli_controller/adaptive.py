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
conventional ``[eta_hat_p, eta_hat_y, kappa, W_hat (row-major n x 2)]``.  With per-axis
Nussbaum gains ``kappa`` becomes ``kappa_pitch, kappa_yaw``.

Sampled-data design options (:class:`DesignOptions`, docs/sampled_data.md).  All are off by
default, which is the paper's controller exactly (config/paper.yaml); config/realtime.yaml
turns on what a 500 Hz - 1 kHz loop needs.  Each option's rationale is next to it.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from heli_common.errors import ConfigError
from heli_common.schema import ANY, BOOL, CHOICE, FLOAT, FLOATS, INTS, Param, Section
from heli_common.validate import as_float, as_vector, check_keys
from heli_controller import kernels
from heli_controller.base import DIAG_C, DIAG_TERMS, Controller, cached_kernel_args, kernel_rhs, kernel_step
from heli_controller.nussbaum import nussbaum_gain
from heli_controller.rbf import LAYOUTS, PAPER_CENTERS, PAPER_WIDTH, RBFNetwork
from heli_controller.supervisor import SUPERVISOR_PARAMS, SupervisorConfig, supervisor_from_config
from heli_sim import kernels as sim_kernels
from heli_sim.params import PlantParams


@dataclass(frozen=True)
class AdaptiveGains:
    """Gains of eqs. (10), (18)-(20); defaults are the paper's section 4 settings.

    ``sigma1`` is not given in the paper; 1e-4 (docs/design.md section 3).
    """

    k1: np.ndarray = field(default_factory=lambda: np.array([25.0, 25.0]))  # K1 = diag(k1)
    k2: np.ndarray = field(default_factory=lambda: np.array([45.0, 45.0]))  # K2 = diag(k2)
    lam: float = 0.01  # lambda
    sigma: float = 1e-4
    gamma: float = 2.0  # Gamma
    gamma1: np.ndarray = field(default_factory=lambda: np.array([5.0, 5.0]))  # Gamma1 = diag(gamma1)
    sigma1: float = 1e-4


@dataclass(frozen=True)
class DesignOptions:
    """Sampled-data design options; the defaults are the paper's controller (eqs. 17-21).

    ``nussbaum_per_axis``
        One Nussbaum argument per axis: ``kappa_i' = Z2_i Xi_i`` and
        ``u = G^-1 diag(N(kappa_p), N(kappa_y)) Xi`` (eq. 21 split by axis; the paper's
        ``kappa' = Z2^T Xi`` is their sum).  Rationale: with ``G G^-1 = I`` the closed loop
        of axis i is scaled by ``omega_i N``; one kappa gives both axes the same sign, so it
        cannot stabilise a rig whose two unknown directions differ (omega = diag(1, -1)).
    ``nussbaum_scale``, ``nussbaum_limit``
        ``N = scale kappa^2 cos(kappa)``, bounded smoothly by ``limit`` (0: unbounded); see
        :mod:`heli_controller.nussbaum` for the rationale of each.
    ``kappa_rate_max``
        Sampled stepper only: the largest rate of kappa, rad/s; in one control period h,
        kappa changes by at most ``kappa_rate_max * h`` (0: unlimited).  Rationale: eq. (21)
        integrated by Euler lets kappa jump across several periods of cos(kappa) in one
        sample once the errors are large: ``h Z2^T Xi`` grows with the square of the error.
        That is what happens when the control direction reverses on a converged loop: the
        search restarts at high gain, kappa lands in the right sign region and leaves it in
        the same sample.  Stated as a rate so one value serves every sample rate.  Too low a
        limit slows the search itself, and the errors of the wrong-signed phase grow
        (docs/sampled_data.md: 10 rad/s made 9 of 12 grid runs diverge; on reversals of
        both actuators 200 rad/s cut divergences from 68 to 1 of 134).
    ``kappa_deadzone``
        Stop kappa' (eq. 21) on an axis while ``|Z2_i|`` is below this value (rad/s; with one
        shared kappa: while ``|Z2|`` is; 0: no dead zone).  Rationale: once the direction is
        found, ``kappa' = Z2^T Xi`` is not zero on average -- the fault estimate makes
        ``Z2^T eta_hat`` a slow one-sided drift -- and in the first sign region kappa drifts
        past the peak of N towards its zero at pi/2, where the gain vanishes, the error
        grows and the search restarts violently.  The dead zone is the classical robust
        modification for adaptation on a residual error; above it eq. (21) is unchanged.
    ``eta_hat_limit``
        Sampled stepper only: project eta_hat onto the box ``|eta_hat_i| <= limit`` after
        each update (0: no bound).  Rationale: with the fault-estimate gain a 1 kHz loop
        needs for accuracy (gamma1 = 500), eta_hat integrates the large errors of the
        Nussbaum search phase, and a wound-up eta_hat kicks kappa onward (kappa' = Z2^T Xi
        contains Z2^T eta_hat).  The faults and model errors the design is for need
        |eta_hat| of a few units; the bound is the usual projection of robust adaptive
        control onto a known set.
    ``command_limit_v``
        Clip the command to +-limit V (0: no clip), e.g. to the amplifier's range: one
        number for both motors, or ``[pitch, yaw]`` (the Quanser rig: ``[24, 15]``).
    ``anti_windup``
        With ``command_limit_v``: on an axis whose command is clipped, kappa (that axis's,
        or the shared one), eta_hat of that axis and any increase of theta_hat are frozen
        (conditional integration), so the adaptive states do not wind up on an error the
        saturated actuator cannot remove.  Note: frozen kappa also stops the direction
        search while the wrong-signed command saturates (the case on an amplifier-limited
        rig); ``anti_windup_aux`` is the alternative that keeps the search going.

    Bounded-input options (the rig, config/quanser.yaml; docs/sampled_data.md "The rig"):

    ``anti_windup_aux``
        With ``command_limit_v``: the auxiliary anti-windup system of the input-saturation
        literature (the ``zeta`` system of Chen, Ge and Ren, Automatica 2011, here without its
        nonlinear term), ``zeta' = -K2 zeta + (Xi - Xi_c)``, and the adaptive laws (19)-(21)
        and the dead zone driven by ``Z2 - zeta`` instead of ``Z2``.  ``Xi_c`` is the part of
        ``Xi`` the clipped command delivers: with ``v = N Xi`` the nominal acceleration that
        ``u = G^-1 v`` asks for and ``v_c = G u_c`` what the clipped ``u_c`` gives,
        ``Xi - Xi_c = -(v_c - v) / N`` per axis.  Rationale: if the sign region is the right
        one (``omega N ~ -1``), the unmet demand raises Z2 by exactly what zeta integrates,
        so ``Z2 - zeta`` is the error the controller could have removed: kappa, eta_hat and
        theta_hat stop winding up on an error only the amplifier can be blamed for.  If the
        region is wrong, Z2 moves against zeta, ``Z2 - zeta`` grows and the search goes on --
        which freezing (``anti_windup``) would stop.  Where ``|N| < 1`` (between sign
        regions) 1 with N's sign is used for the division.  eta_hat and any increase of
        theta_hat are still frozen on a clipped axis (conditional integration): without it
        zeta, theta_hat and eta_hat feed each other through the unmet demand and run away
        (measured: a rig scenario with a 3 V bias step, non-finite at 19 s).
    ``governor_bandwidth``, ``governor_rate_max``, ``governor_accel_max``
        A reference governor (prefilter) in front of the law (0 bandwidth: off): the
        controller tracks ``r``, not ``yd``, with
        ``v_d = clip(yd' + w (yd - r), +-rate_max)``, ``r'' = clip(yd'' + 2 w (v_d - r'),
        +-accel_max)`` per axis (a second-order filter, damping 1/sqrt(2) while no limit
        binds; 0 for a limit: none), stepped with the controller's states.  It starts from
        the measured state at the first sample (``r = X1``, ``r' = X2``), so a rig at rest
        away from the reference, or a step, is a feasible trajectory for the plant, not an
        error of tens of degrees at once; ``r, r', r''`` replace ``yd, yd', yd''`` in eqs.
        (10) and (18) and in the RBF input.  Rationale: the law's gains were sized for small
        errors; a 30 deg error gives Xi of several hundred rad/s^2, kilovolts unclipped, and
        with the amplifier's limits a saturated search the fault estimate winds up on.
        ``rate_max`` and ``accel_max`` are matched to what the actuators can do
        (config/quanser.yaml: the yaw motor's 15 V give about 12 rad/s^2).  Sampled stepper only.
    ``kappa_max``
        A bounded Nussbaum search (0: unbounded): when ``|kappa|`` exceeds ``kappa_max`` it
        is moved back by 2 pi towards 0.  With the smooth bound ``nussbaum_limit``, N is
        ``+-limit`` over most of each sign region past the first, so kappa and kappa - 2 pi
        give almost the same gain and the same sign pattern repeats: the search keeps
        visiting both signs with kappa inside ``[-kappa_max, kappa_max]``.  Needs
        ``kappa_max >= 2 pi``.
    ``kappa_monotone``
        ``kappa_i' = max(Z2_i Xi_i, 0)`` (with ``anti_windup_aux``: ``Z2_i - zeta_i``): the
        search only moves on.  Rationale: with eq. (21) as it is, kappa' changes sign with
        ``Z2 Xi``, and a loop whose rates are estimated (a filtered derivative, a lag of a
        few ms) and whose motors saturate settles into a sliding motion of kappa across the
        zero of N between two sign regions (measured on config/quanser.yaml: kappa_pitch
        swinging between 1.3 and 2.2 around pi/2, the pitch at +-24 V and 20 deg off).  A
        monotone kappa passes through the zero; the dead zone stops it in a sign region
        once the error is small, and ``kappa_max`` keeps the search bounded.
    """

    nussbaum_per_axis: bool = False
    nussbaum_scale: float = 1.0
    nussbaum_limit: float = 0.0
    kappa_rate_max: float = 0.0
    kappa_deadzone: float = 0.0
    eta_hat_limit: float = 0.0
    command_limit_v: float | tuple[float, float] = 0.0
    anti_windup: bool = False
    anti_windup_aux: bool = False
    governor_bandwidth: float = 0.0
    governor_rate_max: tuple[float, float] = (0.0, 0.0)
    governor_accel_max: tuple[float, float] = (0.0, 0.0)
    kappa_max: float = 0.0
    kappa_monotone: bool = False

    def command_limits(self) -> tuple[float, float]:
        """``command_limit_v`` as ``(pitch, yaw)`` [V] (0: no clip)."""
        lim = self.command_limit_v
        if np.ndim(lim) == 0:
            return float(lim), float(lim)
        return float(lim[0]), float(lim[1])


def _parse_limit(key: str, value: Any) -> float | tuple[float, float]:
    """command_limit_v: one number for both motors or ``[pitch, yaw]``, each >= 0."""
    if np.ndim(value) == 0:
        return as_float(key, value, nonnegative=True, high=1e9)
    v = as_vector(key, value, 2)
    if np.any(v < 0) or np.any(v > 1e9) or (np.any(v == 0) and np.any(v > 0)):
        raise ConfigError(f"{key}: expected a number in [0, 1e+09] or [pitch, yaw] both in (0, 1e+09], "
                          f"got {v.tolist()}")
    return float(v[0]), float(v[1])


def _parse_kappa0(key: str, value: Any) -> float | np.ndarray:
    """kappa(0): one number for every Nussbaum argument, or a list (its length is checked
    against the number of arguments by :func:`adaptive_from_config`)."""
    if np.ndim(value) == 0:
        return as_float(key, value)
    return as_vector(key, value, None)


_G, _D = AdaptiveGains(), DesignOptions()
#: The smallest lambda: its square (1e-300) is still a normal double, and the NN gain
#: 1/(2 lambda^2) finite.  Below it lambda^2 underflows and every command is non-finite.
LAMBDA_MIN = 1e-150
#: The largest theta_hat0 / (2 lambda^2), the weight of the NN term theta_hat / (2 lambda^2)
#: Z2 Psi^T Psi in the first command (eq. 18): the largest double.  Beyond it the weight is
#: infinite, and so is (or NaN, where Z2 = 0) the first command.
THETA_TERM_MAX = sys.float_info.max
_TUNE = " (tunable at run time)"

#: The adaptive_controller section (heli_common.schema).  The gains of eqs. (10), (18)-(20)
#: are tunable at run time; everything else is structural.  ``param_set`` and the node's own
#: keys are added by heli_2dof.contract.params.
ADAPTIVE_SCHEMA = Section("adaptive_controller", (
    Param("k1", FLOATS, _G.k1.tolist(), "K1 = diag(k1), eq. (10): alpha1 = yd' - K1 Z1", size=2, positive=True,
          tunable=True),
    Param("k2", FLOATS, _G.k2.tolist(), "K2 = diag(k2), eq. (18)", size=2, positive=True, tunable=True),
    Param("lambda", FLOAT, _G.lam, "lambda, eqs. (18)-(19): the NN gain is 1/(2 lambda^2); above 1e3 the "
          "gain is below 5e-7, the network off in all but name; below 1e-150 lambda^2 underflows "
          "and the gain is infinite", positive=True, low=LAMBDA_MIN, high=1e3, tunable=True),
    Param("sigma", FLOAT, _G.sigma, "leakage sigma of theta_hat, eq. (19)", nonnegative=True, tunable=True),
    Param("gamma", FLOAT, _G.gamma, "adaptation gain Gamma of theta_hat, eq. (19)", positive=True, tunable=True),
    Param("gamma1", FLOATS, _G.gamma1.tolist(), "Gamma1 = diag(gamma1), eq. (20)", size=2, positive=True,
          tunable=True),
    Param("sigma1", FLOAT, _G.sigma1, "leakage sigma1 of eta_hat, eq. (20) (not given by the paper)",
          nonnegative=True, tunable=True),
    Param("law", CHOICE, "proposed", "proposed (one-parameter RBF law, eq. 19) or conventional (Remark 3, full "
          "weight matrix)", choices=("proposed", "conventional")),
    Param("printed_signs", BOOL, False, "true: eqs. (19)-(20) with the printed (+) leakage signs (erratum)"),
    Param("rbf_centers", FLOATS, list(PAPER_CENTERS), "1-D RBF centre values c_i (mu_i = c_i * ones(10) for "
          "the diagonal layout)", note="at most MAX_RBF_NODES (10000) nodes: len for the diagonal layout, "
          "len ** len(rbf_grid_inputs) for the grid"),
    Param("rbf_width", FLOAT, PAPER_WIDTH, "RBF width b, eq. (6)", positive=True),
    Param("rbf_layout", CHOICE, "diagonal", "RBF centre layout: diagonal (the paper's) or a grid over "
          "rbf_grid_inputs", choices=LAYOUTS),
    Param("rbf_grid_inputs", INTS, [0, 1], "grid layout: indices into phi = [X1, X2, yd, yd', yd''] spanned by "
          "the grid", low=0, high=9, note="distinct"),
    Param("theta_hat0", FLOAT, 0.0, "theta_hat(0)", nonnegative=True,
          note="theta_hat0 / (2 lambda^2), its weight in the first command (eq. 18), finite (at most 1.797e308)"),
    Param("eta_hat0", FLOATS, [0.0, 0.0], "eta_hat(0) [pitch, yaw] (it enters Xi, eq. 18)", unit="rad/s^2",
          size=2),
    Param("kappa0", ANY, 0.0, "kappa(0), the Nussbaum argument (a list [pitch, yaw] with nussbaum_per_axis)",
          parser=_parse_kappa0, accepts_text="a finite number, or one per Nussbaum argument (2 with "
          "nussbaum_per_axis)"),
    # Sampled-data design options (DesignOptions; docs/sampled_data.md).
    Param("nussbaum_per_axis", BOOL, _D.nussbaum_per_axis, "one Nussbaum argument per axis (kappa_pitch, "
          "kappa_yaw): the two unknown control directions may differ"),
    Param("nussbaum_scale", FLOAT, _D.nussbaum_scale, "c in N = c kappa^2 cos(kappa)", positive=True, high=1e6),
    Param("nussbaum_limit", FLOAT, _D.nussbaum_limit, "smooth bound |N| <= limit (tanh); 0 = unbounded",
          nonnegative=True, high=1e9),
    Param("kappa_rate_max", FLOAT, _D.kappa_rate_max, "largest rate of kappa in the sampled step; 0 = unlimited",
          unit="rad/s", nonnegative=True, high=1e9),
    Param("kappa_deadzone", FLOAT, _D.kappa_deadzone, "kappa' = 0 on an axis while |Z2_i| is below this; "
          "0 = no dead zone", unit="rad/s", nonnegative=True, high=1e9),
    Param("eta_hat_limit", FLOAT, _D.eta_hat_limit, "bound |eta_hat_i| <= limit after each update; 0 = unbounded",
          nonnegative=True, high=1e9),
    Param("command_limit_v", ANY, _D.command_limit_v, "clip the command to +-limit, one number or [pitch, yaw]; "
          "0 = no clip", unit="V", parser=_parse_limit, accepts_text="a number in [0, 1e+09], or [pitch, yaw] "
          "both in (0, 1e+09]"),
    Param("anti_windup", BOOL, _D.anti_windup, "freeze the adaptive states of a clipped axis",
          note="needs command_limit_v > 0"),
    # Bounded-input options (the rig, config/quanser.yaml).
    Param("anti_windup_aux", BOOL, _D.anti_windup_aux, "auxiliary anti-windup system zeta' = -K2 zeta + "
          "(Xi - Xi_c); the adaptive laws use Z2 - zeta", note="needs command_limit_v > 0"),
    Param("governor_bandwidth", FLOAT, _D.governor_bandwidth, "reference governor started at the measured state: "
          "bandwidth w of its second-order filter; 0 = off", unit="rad/s", nonnegative=True, high=1e6),
    Param("governor_rate_max", FLOATS, list(_D.governor_rate_max), "governor: largest |r'| [pitch, yaw]; 0 = none",
          unit="deg/s", size=2, nonnegative=True, high=1e6),
    Param("governor_accel_max", FLOATS, list(_D.governor_accel_max), "governor: largest |r''| [pitch, yaw]; "
          "0 = none", unit="deg/s^2", size=2, nonnegative=True, high=1e7),
    Param("kappa_max", FLOAT, _D.kappa_max, "bounded Nussbaum search: |kappa| > kappa_max moves kappa back by "
          "2 pi; 0 = unbounded", unit="rad", nonnegative=True, high=1e6, note="0 or >= 2 pi"),
    Param("kappa_monotone", BOOL, _D.kappa_monotone, "kappa_i' = max(Z2_i Xi_i, 0): the search never moves back"),
    # The fault-tolerance supervisor around the law (heli_controller.supervisor; docs/fault_tolerance.md).
    *SUPERVISOR_PARAMS,
), description="the paper's adaptive neural fault-tolerant controller (eqs. 10, 17-21) or the conventional "
               "RBF law (Remark 3)")

#: Config keys of the design options (ROS parameter names = field names).
DESIGN_KEYS = tuple(DesignOptions.__dataclass_fields__)
assert set(DESIGN_KEYS) <= set(ADAPTIVE_SCHEMA.keys)


def validate_design(section: str, values: dict[str, Any], base: DesignOptions | None = None) -> DesignOptions:
    """``base`` (default: the paper's) updated with the design keys in ``values``."""
    upd: dict[str, Any] = {}
    for key in DESIGN_KEYS:
        if key not in values:
            continue
        upd[key] = ADAPTIVE_SCHEMA.value(values, key, section)
    for key in ("governor_rate_max", "governor_accel_max"):
        if key in upd:
            upd[key] = tuple(float(a) for a in upd[key])
    opts = replace(base or DesignOptions(), **upd)
    for key in ("anti_windup", "anti_windup_aux"):
        if getattr(opts, key) and opts.command_limits()[0] == 0.0:
            raise ConfigError(f"{section}.{key}: needs {section}.command_limit_v > 0 (the clip it reacts to)")
    if 0.0 < opts.kappa_max < 2.0 * np.pi:
        raise ConfigError(f"{section}.kappa_max: expected 0 (unbounded) or >= 2 pi, got {opts.kappa_max:g}")
    return opts


#: Gains that can be changed while running (ROS parameter names).
TUNABLE = tuple(p.name for p in ADAPTIVE_SCHEMA.params if p.tunable)


def validate_gains(section: str, values: dict[str, Any], base: AdaptiveGains) -> AdaptiveGains:
    """``base`` updated with ``values``.

    Parameters
    ----------
    section : str
        The config section, for messages.
    values : dict
        Tunable gains by their ROS names (``lambda``, ``k1``, ...).
    base : AdaptiveGains

    Returns
    -------
    AdaptiveGains

    Raises
    ------
    ConfigError
        A key that is not a tunable gain, or a value out of its range.
    """
    check_keys(section, values, TUNABLE)
    upd: dict[str, Any] = {}
    for key in values:
        upd["lam" if key == "lambda" else key] = ADAPTIVE_SCHEMA.value(values, key, section)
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
        design: DesignOptions | None = None,
    ):
        self.params = params
        self.gains = gains or AdaptiveGains()
        self.rbf = rbf or RBFNetwork.from_layout()
        if self.rbf.n_inputs != 10:
            raise ConfigError(f"rbf: expected 10 inputs [X1, X2, yd, yd', yd''], got {self.rbf.n_inputs}")
        self.printed_signs = printed_signs
        # +1 implements the erratum (negative leakage), -1 the printed form.
        self._leak = -1.0 if printed_signs else 1.0
        self.design = design or DesignOptions()
        #: Names of the Nussbaum arguments in ``c``: one shared, or one per axis.
        self.kappa_names = ("kappa_pitch", "kappa_yaw") if self.design.nussbaum_per_axis else ("kappa",)
        #: States of the bounded-input options, after the law's own (heli_controller.kernels).
        self.extra_names = (("zeta_pitch", "zeta_yaw") if self.design.anti_windup_aux else ()) + (
            ("r_pitch", "r_yaw", "r_dot_pitch", "r_dot_yaw", "governor_started")
            if self.design.governor_bandwidth > 0.0 else ())
        #: True when the design has a state that only the sampled stepper starts (the governor).
        self.sampled_only = self.design.governor_bandwidth > 0.0
        #: The fault-tolerance supervisor around the law (sampled runs), None: the law alone.
        self.supervisor: SupervisorConfig | None = None

    def set_gains(self, **gains: Any) -> None:
        """Change tunable gains (:func:`validate_gains`; on ConfigError the old ones stay)."""
        self.gains = validate_gains(self.name, gains, self.gains)

    # -- the compiled law (heli_controller.kernels: eqs. 10, 17-21 and the design options) --
    def kernel_args(self) -> kernels.KernelArgs:
        """The :class:`~heli_controller.kernels.KernelArgs` of this law, rebuilt when gains change."""
        key = (self.gains, self.design, self.rbf, self.params, self._leak)
        return cached_kernel_args(self, key, self._pack)

    def _pack(self) -> kernels.KernelArgs:
        g, d, rbf = self.gains, self.design, self.rbf
        cl_p, cl_y = d.command_limits()
        rate_p, rate_y = np.deg2rad(d.governor_rate_max)
        accel_p, accel_y = np.deg2rad(d.governor_accel_max)
        P = kernels.pack_gains(
            sim_kernels.pack_params(self.params),
            k1_p=g.k1[0], k1_y=g.k1[1], k2_p=g.k2[0], k2_y=g.k2[1], lambda_=g.lam, sigma=g.sigma, gamma=g.gamma,
            gamma1_p=g.gamma1[0], gamma1_y=g.gamma1[1], sigma1=g.sigma1, leak=self._leak,
            nussbaum_per_axis=float(d.nussbaum_per_axis), nussbaum_scale=d.nussbaum_scale,
            nussbaum_limit=d.nussbaum_limit, kappa_rate_max=d.kappa_rate_max, kappa_deadzone=d.kappa_deadzone,
            eta_hat_limit=d.eta_hat_limit, command_limit_p=cl_p, command_limit_y=cl_y,
            anti_windup=float(d.anti_windup), anti_windup_aux=float(d.anti_windup_aux), n_rbf=rbf.n_nodes,
            governor_bandwidth=d.governor_bandwidth, governor_rate_max_p=rate_p, governor_rate_max_y=rate_y,
            governor_accel_max_p=accel_p, governor_accel_max_y=accel_y, kappa_max=d.kappa_max,
            kappa_monotone=float(d.kappa_monotone),
        )
        centres = np.ascontiguousarray(rbf.centers, dtype=float)
        widths = np.ascontiguousarray(np.stack([rbf._inv_b2, rbf._mu_sq], axis=-1), dtype=float)
        return kernels.KernelArgs(self._kind, P, centres, widths)

    def rhs(self, t, x, ref, c):
        """``u`` of eq. (17) and ``c'`` of eqs. (19)-(21) (compiled, heli_controller.kernels)."""
        return kernel_rhs(self, x, ref, c)

    compiled_step = True  # step is kernel_step: guarded_step calls the kernel itself

    def step(self, t, x, ref, c, h):
        """Euler step of :meth:`rhs` over the period, with ``kappa_rate_max`` and
        ``eta_hat_limit`` if set (compiled, heli_controller.kernels)."""
        return kernel_step(self, x, ref, c, h)

    def _n(self, kappa: np.ndarray) -> np.ndarray:
        """Per-axis gain ``(..., 2)`` from the kappa slice ``(..., 1 or 2)``."""
        d = self.design
        n = nussbaum_gain(kappa, d.nussbaum_scale, d.nussbaum_limit)
        return n if d.nussbaum_per_axis else np.broadcast_to(n, n.shape[:-1] + (2,))

    def _diagnostic_sources(self, theta: int) -> tuple[tuple[str, int], ...]:
        """theta_hat (at ``theta``), eta_hat, kappa and N(kappa), Psi^T Psi, Z1, Z2
        (offsets heli_controller.base.DIAG_*; the terms of heli_controller.kernels)."""
        C, T = DIAG_C, DIAG_TERMS
        e, k = C + self._eta_slice.start, C + self._kappa_slice.start
        out = [("theta_hat", theta), ("eta_hat_pitch", e), ("eta_hat_yaw", e + 1)]
        if self.design.nussbaum_per_axis:
            out += [("kappa_pitch", k), ("kappa_yaw", k + 1), ("n_kappa_pitch", T + 5), ("n_kappa_yaw", T + 6)]
        else:
            out += [("kappa", k), ("n_kappa", T + 5)]
        return tuple(out + [("psi_sq", T + 4), ("z1_pitch", T), ("z1_yaw", T + 1), ("z2_pitch", T + 2),
                            ("z2_yaw", T + 3)])


class AdaptiveNNFTC(_AdaptiveBase):
    """The proposed controller: one-parameter RBF law, Nussbaum gain, fault estimate."""

    name = "adaptive"
    _kind = kernels.ADAPTIVE

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.state_names = ("theta_hat", "eta_hat_pitch", "eta_hat_yaw") + self.kappa_names + self.extra_names
        self._kappa_slice = slice(3, 3 + len(self.kappa_names))
        self._eta_slice = slice(1, 3)
        self.diagnostic_sources = self._diagnostic_sources(DIAG_C)
        self.kernel_args()


class ConventionalRBF(_AdaptiveBase):
    """Remark 3 baseline: full weight matrix ``W_hat`` (n x 2) instead of theta_hat."""

    name = "conventional"
    _kind = kernels.CONVENTIONAL

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        n = self.rbf.n_nodes
        self._kappa_slice = slice(2, 2 + len(self.kappa_names))
        self._eta_slice = slice(0, 2)
        self._w0 = self._kappa_slice.stop
        self.state_names = ("eta_hat_pitch", "eta_hat_yaw") + self.kappa_names + tuple(
            f"w_{i}_{j}" for i in range(n) for j in ("pitch", "yaw")
        ) + self.extra_names
        self.diagnostic_sources = self._diagnostic_sources(DIAG_C + self.n_states)  # the extra entry
        self.kernel_args()

    def diagnostic_extra(self, C: np.ndarray) -> np.ndarray:
        w = C[:, self._w0:self._w0 + 2 * self.rbf.n_nodes]
        return np.sum(w * w, axis=-1)  # ||W_hat||^2, shown as theta_hat: comparable with it


def check_theta_hat0(section: str, theta_hat0: float, lam: float) -> float:
    """``theta_hat0``, or ConfigError with its accepted range for this ``lambda``: the NN term
    of the first command, theta_hat0 / (2 lambda^2) Z2 Psi^T Psi (eq. 18), overflows beyond
    :data:`THETA_TERM_MAX`."""
    high = THETA_TERM_MAX * (2.0 * lam * lam)  # inf for lambda > ~0.7: every finite theta_hat0
    if theta_hat0 > high:
        raise ConfigError(f"{section}.theta_hat0: expected a number in [0, {high:.6g}] with lambda = {lam:g} "
                          f"(theta_hat0 / (2 lambda^2) must be finite), got {theta_hat0:g}")
    return theta_hat0


#: Config keys of the adaptive_controller section (:data:`ADAPTIVE_SCHEMA`).
CONFIG_KEYS = ADAPTIVE_SCHEMA.keys


def adaptive_from_config(
    cfg: dict[str, Any], params: PlantParams, section: str = "adaptive_controller", law: str | None = None
) -> Controller:
    """Build the proposed (``law: proposed``) or conventional controller from its section.

    Parameters
    ----------
    cfg : dict
        The section's values (without ``param_set``, which the caller reads).
    params : PlantParams
        The nominal model the controller knows (``F`` and ``G``).
    section : str
        The section's name, for messages.
    law : {"proposed", "conventional"}, optional
        Overrides the section's ``law``.

    Returns
    -------
    AdaptiveNNFTC or ConventionalRBF
        With its initial state from ``theta_hat0``, ``eta_hat0`` and ``kappa0``.

    Raises
    ------
    ConfigError
        An unknown key or a value out of range, naming ``section.key``.
    """
    ADAPTIVE_SCHEMA.check_keys(cfg, section)
    gains = validate_gains(section, {k: cfg[k] for k in TUNABLE if k in cfg}, AdaptiveGains())
    value = lambda name: ADAPTIVE_SCHEMA.value(cfg, name, section)  # noqa: E731
    law = law or value("law")
    rbf = RBFNetwork.from_layout(value("rbf_centers"), value("rbf_width"), value("rbf_layout"),
                                 value("rbf_grid_inputs"))
    printed = value("printed_signs")
    design = validate_design(section, cfg)
    cls = AdaptiveNNFTC if law == "proposed" else ConventionalRBF
    ctrl = cls(params, gains, rbf, printed_signs=printed, design=design)
    ks = ctrl._kappa_slice
    ctrl.supervisor = supervisor_from_config(section, cfg, design.command_limits(), (ks.start, ks.stop - ks.start))
    c0 = ctrl.initial_state()
    eta0 = value("eta_hat0")
    kappa0 = value("kappa0")
    if np.ndim(kappa0) == 0:  # one value for every Nussbaum argument
        kappa0 = [kappa0] * len(ctrl.kappa_names)
    kappa0 = as_vector(f"{section}.kappa0", kappa0, len(ctrl.kappa_names))
    if law == "proposed":
        c0[0] = check_theta_hat0(section, value("theta_hat0"), gains.lam)
        c0[1:3] = eta0
    else:
        c0[0:2] = eta0
    c0[ctrl._kappa_slice] = kappa0
    ctrl.set_initial_state(c0)
    return ctrl
