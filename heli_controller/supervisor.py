"""The fault-tolerance supervisor around the adaptive controller (docs/fault_tolerance.md).

At every sample the supervisor takes what the controller node has -- the measured state ``y``
(angles, and the rates the controller is given), the reference, and the command the
controller computed -- and returns the command to send.  In between it

1. estimates each actuator's effectiveness ``s_j`` against the nominal model of eqs. (1)-(4)
   (the residual model of docs/fault_tolerance.md, "Method"),
   ``X2_i' = F_i + W_i sum_j G_ij s_j u_j + b_i``: a *reference* least-squares fit per axis of
   the gain ``W_i`` (direction included) with every ``s_j`` at its belief, on high-passed
   signals, and a *fast* fit of ``s_p, s_y, b_p, b_y`` with the reference's ``W``;
2. decides between the hypotheses per actuator -- healthy, biased or weakened (no action),
   reversed, lost (stuck or dropout) -- by ``k``-sigma tests on the fast fit (the lost test
   also on a slower fit of the samples since the fast fit left its belief), with sigma from
   the encoders' quantisation through the rate filter (:func:`noise_sigma`), a reversal
   isolated by the residuals of the patterns :data:`REV_PATTERNS`;
3. accommodates: a reversed actuator's command is sent with its sign flipped, and the law's
   state set back to before the fault, its Nussbaum search held for :data:`RECOVER_S` (the
   adaptive law goes on); a lost actuator gets 0 V, and the healthy one holds one axis with
   the supervisor's own law on the fitted model (:data:`DEGRADED`), or brings the pitch down
   onto the lower stop (:data:`SAFE_DESCENT`, then :data:`AT_REST`, 0 V).

One implementation: the compiled closed loop (heli_2dof/sim/closed_loop.py) and the
controller node call :func:`supervise_into` with the same inputs, in the same order, so the
lockstep graph equals ``heli sim`` bit for bit.  The parameters travel as the float view of
one :data:`SUP` record (:meth:`SupervisorConfig.pack`), the state as a float vector of
:data:`N_STATE` entries (offsets below).  Off (no config), nothing of this module runs.
This module never imports rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from heli_common.errors import ConfigError
from heli_common.jit import clip, inline_kernel, kernel, record_of
from heli_common.schema import BOOL, CHOICE, FLOAT, FLOATS, INT, Param
from heli_sim.kernels import PLANT, drift, inertias

#: Modes (state entry MODE).
NOMINAL, ACCOMMODATED, DEGRADED, SAFE_DESCENT, AT_REST = 0, 1, 2, 3, 4
MODE_NAMES = ("nominal", "accommodated", "degraded", "safe_descent", "at_rest")
#: Hypotheses (state entry HYP_KIND).
NONE, REVERSED, LOST = 0, 1, 2
HYPOTHESIS_NAMES = ("none", "reversed", "lost")
AXES = ("pitch", "yaw")

#: The supervisor's parameters (:meth:`SupervisorConfig.pack`); ``nominal`` the controller's
#: nominal model (heli_sim.kernels.PLANT).
SUP = np.dtype([
    ("a_s", np.float64),  # pole of the supervisor's low-pass, exp(-w h)
    ("rate_order", np.float64), ("a_r", np.float64),  # the rate filter the measured rates went through
    ("lam_ref", np.float64), ("lam_fast", np.float64), ("lam_lost", np.float64),  # forgetting factors per sample
    ("inv_sigma_p", np.float64), ("inv_sigma_y", np.float64),  # 1 / sigma per axis [s^2/rad]
    ("k_sigma", np.float64), ("lost_ratio", np.float64), ("persist", np.float64),
    ("persist_lost", np.float64),  # samples the lost test must hold: the fast fit's time constant
    ("ready_rel", np.float64),  # W_i known to this relative standard error: detection armed
    ("stop_lo", np.float64), ("stop_hi", np.float64), ("stop_margin", np.float64),  # rad; lo > hi: no stops
    ("settle", np.float64),  # samples after a stop contact or a reconfiguration without fitting
    ("on_lost", np.float64),  # 0 hold, 1 descend
    ("descent_rate", np.float64),  # rad/s
    ("kp", np.float64), ("kd", np.float64), ("ki", np.float64),  # the degraded modes' law
    ("ulim_p", np.float64), ("ulim_y", np.float64),  # command limits [V]; 0: none
    ("prior", np.float64),  # weight of the prior (the nominal model, healthy actuators)
    ("prior_lost", np.float64),  # the lost test's fit's (LOST_PRIOR of it)
    ("lost_span", np.float64),  # samples of one window of the lost test's fit: it starts afresh after each
    ("kappa0", np.float64), ("n_kappa", np.float64),  # where the law's Nussbaum arguments are in its state
    ("nominal", PLANT),
])
N_SUP = SUP.itemsize // 8

# State offsets.
MODE, HYP_ACT, HYP_KIND, T_DETECT, S_BEL, HELD_AXIS, LOST_AXIS, N_RECONF = 0, 1, 2, 3, 4, 6, 7, 8
STARTED, V_PREV, PHI_PREV, PHI_PREV2 = 9, 10, 12, 18
ALPHA = 24  # the filtered measured acceleration (2)
REG = 26  # regressor filter states: channel c (6: axis * 3 + {F, pitch term, yaw term}) x 3 stages
REF_M = 44  # reference normal equations per axis: M (3 x 3) and r (3): 12 each
REF_TH = 68  # reference solution per axis [theta_F, W, b]
REF_SE = 74  # relative standard error of W per axis
#: An effectiveness fit's block of the state: its normal equations M (4 x 4) and r (4) from
#: its start, its solution [s_p, s_y, b_p, b_y] at FIT_TH, the standard errors of s at FIT_SE.
FIT_TH, FIT_SE, N_FIT = 20, 24, 26
FAST_M = 76  # the fast fit's block
FAST_TH = FAST_M + FIT_TH
FAST_SE = FAST_M + FIT_SE
COUNT_REV, COUNT_LOST = 102, 104  # persistence counters per actuator
INTEG, R_DESCENT, T_LOST_AXIS, GATE, T_REST, N_SAMPLES = 106, 107, 108, 109, 110, 111
READY, SETTLED = 112, 113  # the reference has known the gains to ready_rel; to SETTLED_REL (both latched)
N_DIRECTION = 114  # both actuators found reversed: the control directions flipped (eq. 4), no reconfiguration
#: The reversal hypotheses' residuals over the fast window: for each pattern of REV_PATTERNS and
#: each axis the weighted sums of the residual and of its square, then the window's weight.
HYP_SUMS = 115
#: pitch reversed, yaw reversed, both reversed; the lost hypotheses: pitch lost, yaw lost; and
#: each lost with the other actuator's sign the opposite of the belief
REV_PATTERNS = ((-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0))
BOTH = 2
#: The index into REV_PATTERNS of actuator j lost: LOST_PATTERN + j; and of j lost with the
#: other one's sign the opposite of the belief: LOST_OTHER_FLIPPED + j.
LOST_PATTERN = 3
LOST_OTHER_FLIPPED = 5
#: A reversal is declared when s_j + k se_j is below minus this: the midpoint between the lost
#: (0) and the reversed (-1) hypotheses, so that the fast fit's passage through negative values
#: while it follows a lost actuator (the law's command ramps as the axis falls) is not one.
REVERSED_BELOW = 0.5
HOLD_B = HYP_SUMS + 4 * len(REV_PATTERNS) + 1  # the degraded law's bias per axis (2)
REF_LP = HOLD_B + 2  # the reference fit's slow parts, per axis: of the regressor and of the left-hand side (4)
T_RECOVER = REF_LP + 4  # until when the law's Nussbaum search is held after a reversal [s]
YAW_REST, BRAKE = T_RECOVER + 1, T_RECOVER + 2  # at rest: the yaw to hold; the yaw brake's stage (BRAKE_*)
#: The lost test's fit: as the fast one, over the samples since the fast fit left its belief,
#: with the longer time constant ``supervisor_lost_window_s``, started afresh every such time
#: while the suspicion lasts; its normal equations, solution and the standard errors of ``s``;
#: the samples since the fast fit left its belief.
LOST_M = BRAKE + 1
LOST_TH = LOST_M + FIT_TH
LOST_SE = LOST_M + FIT_SE
LOST_N = LOST_M + N_FIT
#: The reversals declared per actuator (2): a flip and its undoing exhaust the hypothesis.
N_REVERSALS = LOST_N + 1
#: When each actuator was first found reversed [s] (2; meaningful once N_REVERSALS counts one).
T_FIRST_REV = N_REVERSALS + 2
#: The count of direction flips (N_DIRECTION) when each actuator was first found reversed (2).
DIR_AT_FIRST_REV = T_FIRST_REV + 2
#: The reference fit's block (normal equations, solution and standard errors of both axes),
#: and two copies of it, taken one fast-fit time constant apart while the fast fit agrees
#: with the belief: the older one (CERT_A), which the fast fit has seen a window of data
#: after, is what the reference's gains are checked against, and what a suspicion sets the
#: reference back to.
REF_BLOCK = REF_SE + 2 - REF_M
CERT_A = DIR_AT_FIRST_REV + 2
CERT_B = CERT_A + REF_BLOCK
CERT_N = CERT_B + REF_BLOCK  # samples since the last copy
READY_A, READY_B = CERT_N + 1, CERT_N + 2  # the reference was armed when CERT_A, CERT_B were taken
N_STATE = CERT_N + 3
#: After a reversal the law's Nussbaum arguments are held at their value from before the fault
#: for this long [s]: the supervisor has restored the direction, and the search the errors of
#: the fault's first samples would drive on would take the law into a wrong sign region.
RECOVER_S = 0.5
#: The reversals one actuator may be declared: its flip, and the flip back of a wrong one.
MAX_REVERSALS = 2
#: The reference fit sees its signals less their low-pass with this time constant [s]: what is
#: slower -- a bias, the paper's 1 rad/s fault and the law's compensation of it, which moves the
#: command with no effect on the acceleration -- is the fast fit's bias, not the axes' gains.
REF_HIGHPASS_S = 0.2
#: The degraded law's bias: the fast fit's, low-passed with this time constant [s].
HOLD_BIAS_S = 0.5

#: The recorded columns (:func:`record_into`): name and state offset (negative: the command
#: the controller computed, ``-1 - j``).
RECORD = (("sup_mode", MODE), ("sup_actuator", HYP_ACT), ("sup_hypothesis", HYP_KIND),
          ("sup_t_detect", T_DETECT), ("sup_lost_axis", LOST_AXIS), ("sup_reconfigurations", N_RECONF),
          ("sup_s_pitch", FAST_TH), ("sup_s_yaw", FAST_TH + 1), ("sup_se_pitch", FAST_SE),
          ("sup_se_yaw", FAST_SE + 1), ("sup_w_pitch", REF_TH + 1), ("sup_w_yaw", REF_TH + 4),
          ("sup_direction_flips", N_DIRECTION), ("sup_u_ctrl_pitch", -1), ("sup_u_ctrl_yaw", -2))
N_RECORD = len(RECORD)
_RECORD_INDEX = np.array([i for _, i in RECORD], dtype=np.int64)


# ----------------------------------------------------------------------------- parameters
def _parse_stops(key: str, value: Any) -> tuple[float, float]:
    v = np.asarray(value, dtype=float) if isinstance(value, (list, tuple)) else None
    if v is None or v.shape != (2,) or not np.all(np.isfinite(v)) or not (v[0] < v[1] or (v[0] == 0 == v[1])):
        raise ConfigError(f"{key}: expected [lower, upper] in deg with lower < upper, or [0, 0] (no stops), "
                          f"got {value!r}")
    return float(v[0]), float(v[1])


#: The supervisor's keys of the adaptive_controller section (heli_controller.adaptive.ADAPTIVE_SCHEMA).
SUPERVISOR_PARAMS = (
    Param("supervisor", BOOL, False, "the fault-tolerance supervisor around the law (docs/fault_tolerance.md): "
          "detects a reversed, stuck or lost actuator and accommodates it; off = the law alone, bit for bit"),
    Param("supervisor_encoder_counts", FLOATS, [0.0, 0.0], "encoder counts per revolution [pitch, yaw] the "
          "measured angles are quantised to, for the noise of the residual; 0 = exact angles", size=2,
          nonnegative=True, high=1e9),
    Param("supervisor_rate_order", INT, 0, "the filter the measured rates went through: 0 true rates, 1 or 2 the "
          "order of the filtered derivative of the angles (plant_sim.rate_estimation)", low=0, high=2),
    Param("supervisor_rate_cutoff_rad_s", FLOAT, 100.0, "cutoff of that filter (plant_sim.rate_cutoff_rad_s)",
          unit="rad/s", positive=True, high=1e6),
    Param("supervisor_filter_rad_s", FLOAT, 100.0, "cutoff of the supervisor's low-pass on both sides of the "
          "residual", unit="rad/s", positive=True, high=1e6),
    Param("supervisor_accel_floor", FLOAT, 1.0, "noise floor of the measured acceleration besides the "
          "encoders' (what the model leaves out on a fault-free run)", unit="rad/s^2", positive=True, high=1e6),
    Param("supervisor_k_sigma", FLOAT, 5.0, "a hypothesis is declared when its test holds by this many standard "
          "errors", positive=True, high=100.0),
    Param("supervisor_lost_ratio", FLOAT, 0.15, "an actuator with less effectiveness than this is lost; below "
          "minus this, reversed", positive=True, high=0.9),
    Param("supervisor_window_s", FLOAT, 0.05, "time constant of the fast fit of the effectiveness", unit="s",
          positive=True, high=100.0),
    Param("supervisor_lost_window_s", FLOAT, 0.5, "time constant of the lost test's fit of the effectiveness, "
          "over the samples since the fast fit left its belief, started afresh every this long", unit="s",
          positive=True, high=100.0),
    Param("supervisor_reference_s", FLOAT, 20.0, "time constant of the reference fit of the axes' gains",
          unit="s", positive=True, high=1e4),
    Param("supervisor_persist_s", FLOAT, 0.01, "a test must hold this long without a break (the lost test at "
          "least supervisor_window_s)", unit="s", nonnegative=True, high=10.0),
    Param("supervisor_pitch_stops_deg", FLOATS, [0.0, 0.0], "the rig's pitch stops [lower, upper] (no fitting "
          "near them; safe descent lands on the lower one); [0, 0] = none", unit="deg", size=2,
          parser=_parse_stops, accepts_text="[lower, upper] with lower < upper, or [0, 0]"),
    Param("supervisor_on_lost", CHOICE, "hold", "a lost actuator: hold (the healthy one holds an axis) or "
          "descend (with the yaw actuator lost, the pitch is brought down onto the lower stop, then 0 V)",
          choices=("hold", "descend")),
    Param("supervisor_descent_rate_deg_s", FLOAT, 20.0, "safe descent: the pitch's speed towards the lower stop",
          unit="deg/s", positive=True, high=1000.0),
    Param("supervisor_hold_gains", FLOATS, [100.0, 20.0, 100.0], "the degraded modes' law on the held axis: "
          "[kp (1/s^2), kd (1/s), ki (1/s^3)]", size=3, nonnegative=True, high=1e6),
)
SUPERVISOR_KEYS = tuple(p.name for p in SUPERVISOR_PARAMS)
#: The lost test's fit weighs its prior (every actuator as believed) by this fraction of the
#: fast fit's: it starts from the suspicion, and its estimate of a stuck actuator, whose
#: command the law moves away from the value held, is then the data's, not the belief's.
LOST_PRIOR = 0.1
#: The reference fit is frozen while a fast estimate is this many standard errors from its belief.
SUSPECT_SIGMA = 3.0
#: The reference fit stops learning once it has known both axes' gains W_i to this relative
#: standard error (in the degraded modes it learns on, the lost actuator taken as 0 V).
SETTLED_REL = 0.02
#: Safe descent: the pitch is on the lower stop within this much [rad] (0.25 deg, a few encoder counts).
LANDED = math.radians(0.25)
#: The stop margin: no fitting within it of a stop [deg].
STOP_MARGIN_DEG = 2.0
#: At rest with the yaw rotor lost, the yaw coasts for COAST_S [s] (a dropout's yaw stops within
#: it: the yaw's time constant J_y / mu_y is 0.2 to 0.3 s on the Quanser rig); a yaw that then
#: moves YAW_BRAKE [rad] (1 deg) from where it was engages the yaw brake: the lost rotor is
#: stuck and turns the yaw.
COAST_S = 1.0
YAW_BRAKE = math.radians(1.0)
#: The yaw brake's stages (state entry BRAKE): coasting, watching the yaw, braking (latched).
BRAKE_COAST, BRAKE_WATCH, BRAKE_ON = 0, 1, 2
#: The yaw brake keeps the pitch below level: its command leaves at least this fraction of
#: gravity's pull on the pitch at level (the model's), so that the pitch rests on its lower
#: stop, or settles where gravity balances the command, between the stop and level (a stable
#: equilibrium: below level gravity's torque grows as the pitch rises).
KEEP_DOWN = 0.1


@dataclass(frozen=True)
class SupervisorConfig:
    """The supervisor's settings (:data:`SUPERVISOR_PARAMS`) and the controller's command limits."""

    encoder_counts: tuple[float, float] = (0.0, 0.0)
    rate_order: int = 0
    rate_cutoff_rad_s: float = 100.0
    filter_rad_s: float = 100.0
    accel_floor: float = 1.0
    k_sigma: float = 5.0
    lost_ratio: float = 0.15
    window_s: float = 0.05
    lost_window_s: float = 0.5
    reference_s: float = 20.0
    persist_s: float = 0.01
    pitch_stops_deg: tuple[float, float] = (0.0, 0.0)
    on_lost: str = "hold"
    descent_rate_deg_s: float = 20.0
    hold_gains: tuple[float, float, float] = (100.0, 20.0, 100.0)
    command_limits: tuple[float, float] = (0.0, 0.0)
    #: The law's Nussbaum arguments in its state: first index and count.
    kappa_slice: tuple[int, int] = (0, 0)

    def sigma(self, h: float) -> np.ndarray:
        """The noise sigma of the measured acceleration per axis [rad/s^2] (:func:`noise_sigma`)."""
        return np.array([noise_sigma(c, self.rate_order, self.rate_cutoff_rad_s, self.filter_rad_s, h,
                                     self.accel_floor) for c in self.encoder_counts])

    def pack(self, nominal: np.ndarray, h: float) -> np.ndarray:
        """The float view of the :data:`SUP` record at the control period ``h`` [s]."""
        rec = np.zeros(1, SUP)
        sig = self.sigma(h)
        lo, hi = self.pitch_stops_deg
        kp, kd, ki = self.hold_gains
        fields = dict(
            a_s=math.exp(-self.filter_rad_s * h), rate_order=float(self.rate_order),
            a_r=math.exp(-self.rate_cutoff_rad_s * h),
            lam_ref=math.exp(-h / self.reference_s), lam_fast=math.exp(-h / self.window_s),
            lam_lost=math.exp(-h / self.lost_window_s),
            inv_sigma_p=1.0 / sig[0], inv_sigma_y=1.0 / sig[1], k_sigma=self.k_sigma,
            lost_ratio=self.lost_ratio, persist=float(max(1, round(self.persist_s / h))),
            persist_lost=float(max(1, round(max(self.persist_s, self.window_s) / h))), ready_rel=0.1,
            stop_lo=math.radians(lo) if lo < hi else 1.0, stop_hi=math.radians(hi) if lo < hi else -1.0,
            stop_margin=math.radians(STOP_MARGIN_DEG),
            settle=float(round(5.0 / (self.filter_rad_s * h) + (5.0 / (self.rate_cutoff_rad_s * h)
                                                                 if self.rate_order else 0.0))),
            on_lost=1.0 if self.on_lost == "descend" else 0.0, descent_rate=math.radians(self.descent_rate_deg_s),
            kp=kp, kd=kd, ki=ki, ulim_p=self.command_limits[0], ulim_y=self.command_limits[1], prior=1.0,
            prior_lost=LOST_PRIOR, lost_span=float(max(1, round(self.lost_window_s / h))),
            kappa0=float(self.kappa_slice[0]), n_kappa=float(self.kappa_slice[1]),
        )
        rec["nominal"] = nominal.view(PLANT)[0]
        for k, v in fields.items():
            rec[k] = v
        return rec.view(np.float64)


def supervisor_from_config(section: str, values: dict[str, Any], command_limits: tuple[float, float],
                           kappa_slice: tuple[int, int] = (0, 0)) -> SupervisorConfig | None:
    """The :class:`SupervisorConfig` of an adaptive_controller section, None when ``supervisor`` is off.

    ``values``: the section's values; ``value(name)`` parses each (heli_common.schema)."""
    by = {p.name: p for p in SUPERVISOR_PARAMS}

    def value(name: str) -> Any:
        p = by[name]
        return p.parse(f"{section}.{name}", values[name] if name in values else p.default)

    if not value("supervisor"):
        return None
    counts = value("supervisor_encoder_counts")
    return SupervisorConfig(
        encoder_counts=(float(counts[0]), float(counts[1])), rate_order=int(value("supervisor_rate_order")),
        rate_cutoff_rad_s=value("supervisor_rate_cutoff_rad_s"), filter_rad_s=value("supervisor_filter_rad_s"),
        accel_floor=value("supervisor_accel_floor"), k_sigma=value("supervisor_k_sigma"),
        lost_ratio=value("supervisor_lost_ratio"), window_s=value("supervisor_window_s"),
        lost_window_s=value("supervisor_lost_window_s"),
        reference_s=value("supervisor_reference_s"), persist_s=value("supervisor_persist_s"),
        pitch_stops_deg=value("supervisor_pitch_stops_deg"), on_lost=value("supervisor_on_lost"),
        descent_rate_deg_s=value("supervisor_descent_rate_deg_s"),
        hold_gains=tuple(float(g) for g in value("supervisor_hold_gains")), command_limits=command_limits,
        kappa_slice=kappa_slice)


def noise_sigma(counts: float, rate_order: int, rate_cutoff: float, filter_cutoff: float, h: float,
                floor: float) -> float:
    """The standard deviation of the measured acceleration's noise [rad/s^2]: the encoder's
    quantisation (white, variance ``q^2 / 12``, ``q = 2 pi / counts``) through the second
    difference over ``h`` and the rate filter (when the rates are estimated from the angles:
    ``rate_order`` > 0) and the supervisor's low-pass, from their impulse response; and
    ``floor`` added in quadrature.  With true rates or exact angles, the floor alone."""
    if counts <= 0.0 or rate_order == 0:
        return float(floor)
    q = 2.0 * math.pi / counts
    n = int(min(2e6, max(1000, 40.0 / (min(rate_cutoff, filter_cutoff) * h))))
    x = np.zeros(n)
    x[0], x[1], x[2] = 1.0 / h**2, -2.0 / h**2, 1.0 / h**2  # the second difference over h
    for a in [math.exp(-rate_cutoff * h)] * rate_order + [math.exp(-filter_cutoff * h)]:
        from scipy.signal import lfilter  # only when the noise is computed

        x = lfilter([1.0 - a], [1.0, -a], x)
    return float(math.sqrt(q * q / 12.0 * float(np.sum(x * x)) + floor * floor))


# ----------------------------------------------------------------------------- kernels
@inline_kernel
def sup_record(S):
    """The :data:`SUP` record of the float vector ``S``."""
    return record_of(S, 0, SUP)


@kernel
def initial_state() -> np.ndarray:
    """A fresh supervisor state (:data:`N_STATE` entries): nominal, no hypothesis."""
    st = np.zeros(N_STATE)
    st[HYP_ACT] = -1.0
    st[T_DETECT] = -1.0
    st[S_BEL] = 1.0
    st[S_BEL + 1] = 1.0
    st[HELD_AXIS] = -1.0
    st[LOST_AXIS] = -1.0
    st[T_LOST_AXIS] = -1.0
    st[T_REST] = -1.0
    st[FAST_TH] = 1.0
    st[FAST_TH + 1] = 1.0
    return st


@inline_kernel
def _solve(A, b, n, out, work):
    """``out = A^-1 b`` for the leading ``n x n`` block (Gauss-Jordan with partial pivoting on
    ``work``, ``n x (n + 1 + n)``: the inverse is left in ``work[:, n + 1:]``); False if singular."""
    for i in range(n):
        for j in range(n):
            work[i, j] = A[i, j]
            work[i, n + 1 + j] = 1.0 if i == j else 0.0
        work[i, n] = b[i]
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(work[r, c]) > abs(work[p, c]):
                p = r
        if not abs(work[p, c]) > 0.0:
            return False
        if p != c:
            for j in range(2 * n + 1):
                tmp = work[c, j]
                work[c, j] = work[p, j]
                work[p, j] = tmp
        piv = work[c, c]
        for j in range(2 * n + 1):
            work[c, j] = work[c, j] / piv
        for r in range(n):
            if r != c:
                f = work[r, c]
                if f != 0.0:
                    for j in range(2 * n + 1):
                        work[r, j] = work[r, j] - f * work[c, j]
    for i in range(n):
        out[i] = work[i, n]
    return True


@inline_kernel
def _reset_fit(st, m, prior):
    """The effectiveness fit of the block at ``m`` (:data:`FIT_TH`) back to its prior: every
    actuator as believed (s = 1), no bias."""
    for i in range(20):
        st[m + i] = 0.0
    for i in range(4):
        st[m + 5 * i] = prior
    st[m + 16] = prior
    st[m + 17] = prior
    th, se = m + FIT_TH, m + FIT_SE
    st[th], st[th + 1], st[th + 2], st[th + 3] = 1.0, 1.0, 0.0, 0.0
    st[se] = st[se + 1] = 1.0 / math.sqrt(prior)


@inline_kernel
def _reset_fast(S, st):
    """The fast fit and the lost test's back to their prior, the tests' counters and the
    patterns' sums to 0."""
    for f in range(2):  # one inlined copy of the reset for both fits
        _reset_fit(st, FAST_M if f == 0 else LOST_M, S.prior if f == 0 else S.prior_lost)
    st[LOST_N] = 0.0
    st[COUNT_REV] = st[COUNT_REV + 1] = st[COUNT_LOST] = st[COUNT_LOST + 1] = 0.0
    for i in range(4 * len(REV_PATTERNS) + 1):
        st[HYP_SUMS + i] = 0.0


@inline_kernel
def _hypothesis_sums(S, st, g, yv):
    """The residuals of the reversal patterns (:data:`REV_PATTERNS`), each axis's bias taken out
    over the window: one update of their weighted sums."""
    lam = S.lam_fast
    nh = len(REV_PATTERNS)
    for h in range(nh):
        sp, sy = REV_PATTERNS[h]
        for i in range(2):
            w = S.inv_sigma_p if i == 0 else S.inv_sigma_y
            e = w * (yv[i] - g[2 * i] * sp - g[2 * i + 1] * sy)
            o = HYP_SUMS + 4 * h + 2 * i
            st[o] = lam * st[o] + e
            st[o + 1] = lam * st[o + 1] + e * e
    o = HYP_SUMS + 4 * nh
    st[o] = lam * st[o] + 1.0


@inline_kernel
def _pattern_residuals(st):
    """The residual of each pattern of :data:`REV_PATTERNS` over the window, biases taken out
    (in units of sigma^2)."""
    nh = len(REV_PATTERNS)
    n = st[HYP_SUMS + 4 * nh]
    jh = np.empty(nh)
    for h in range(nh):
        j = 0.0
        for i in range(2):
            o = HYP_SUMS + 4 * h + 2 * i
            j += st[o + 1] - st[o] * st[o] / n
        jh[h] = j
    return jh


@inline_kernel
def _best_reversal(S, jh):
    """The index into :data:`REV_PATTERNS` of the pattern whose residual over the window
    (``jh``, :func:`_pattern_residuals`), biases taken out, is smallest; both actuators reversed
    only if that beats each other one by ``k_sigma^2`` (in units of sigma^2): a command that
    hardly varies over the window leaves its actuator's sign to the bias, and one fault is then
    the simpler explanation."""
    single = 0
    for h in range(BOTH):
        if jh[h] < jh[single]:
            single = h
    if jh[BOTH] < jh[single] - S.k_sigma * S.k_sigma:
        return BOTH
    return single


@inline_kernel
def _start(S, st, y):
    """The first sample: the filters at rest at the measured state, the fits at their priors."""
    pl = S.nominal
    st[STARTED] = 1.0
    st[V_PREV], st[V_PREV + 1] = y[2], y[3]
    f_p, f_y, _, _ = drift(pl, y[0], y[2], y[3])
    for c in range(6):
        st[PHI_PREV + c] = 0.0
        st[PHI_PREV2 + c] = 0.0
    st[PHI_PREV], st[PHI_PREV + 3] = f_p, f_y
    st[PHI_PREV2], st[PHI_PREV2 + 3] = f_p, f_y
    for s in range(3):
        st[REG + s] = f_p
        st[REG + 9 + s] = f_y
    for i in range(2):
        m0 = REF_M + 12 * i
        for j in range(12):
            st[m0 + j] = 0.0
        for j in range(3):
            st[m0 + 4 * j] = S.prior
        st[m0 + 9] = S.prior  # r = prior [1, 1, 0]: theta_F = 1, W = 1 (the nominal model)
        st[m0 + 10] = S.prior
        st[REF_TH + 3 * i] = 1.0
        st[REF_TH + 3 * i + 1] = 1.0
        st[REF_TH + 3 * i + 2] = 0.0
        st[REF_SE + i] = 1e9
    _copies_from_reference(st)
    _reset_fast(S, st)
    st[GATE] = S.settle


@inline_kernel
def _copy_reference(st, src, dst):
    """The reference fit's block (:data:`REF_BLOCK` entries) at ``src`` copied to ``dst``."""
    for i in range(REF_BLOCK):
        st[dst + i] = st[src + i]


@inline_kernel
def _copies_from_reference(st):
    """Both copies of the reference (CERT_A, CERT_B) set to it."""
    _copy_reference(st, REF_M, CERT_A)
    _copy_reference(st, REF_M, CERT_B)
    st[READY_A] = st[READY]
    st[READY_B] = st[READY]


@inline_kernel
def _filter(S, st, c, x):
    """Channel ``c`` of the regressors through the rate filter and the low-pass; the output."""
    o = REG + 3 * c
    v = x
    order = int(S.rate_order)
    for s in range(order):
        v = S.a_r * st[o + s] + (1.0 - S.a_r) * v
        st[o + s] = v
    v = S.a_s * st[o + 2] + (1.0 - S.a_s) * v
    st[o + 2] = v
    return v


@inline_kernel
def _fit_reference(S, st, i, phi0, phi1, yv, w, work, sol, one):
    """One exponentially weighted least-squares update of axis ``i``'s reference fit
    (regressors ``[phi0, phi1, one]`` weighted by ``w`` = 1 / sigma), and its solution."""
    m0 = REF_M + 12 * i
    lam = S.lam_ref
    reg0, reg1, reg2 = phi0 * w, phi1 * w, one * w
    yy = yv * w
    pr = (1.0 - lam) * S.prior
    regs = (reg0, reg1, reg2)
    for a in range(3):
        for b in range(3):
            st[m0 + 3 * a + b] = lam * st[m0 + 3 * a + b] + regs[a] * regs[b] + (pr if a == b else 0.0)
        st[m0 + 9 + a] = lam * st[m0 + 9 + a] + regs[a] * yy + (pr if a < 2 else 0.0)
    A = st[m0:m0 + 9].reshape((3, 3))
    if _solve(A, st[m0 + 9:m0 + 12], 3, sol, work):
        st[REF_TH + 3 * i], st[REF_TH + 3 * i + 1], st[REF_TH + 3 * i + 2] = sol[0], sol[1], sol[2]
        var_w = work[1, 3 + 1 + 1]
        wv = abs(sol[1])
        st[REF_SE + i] = math.sqrt(var_w) / wv if (var_w > 0.0 and wv > 0.0) else 1e9


@inline_kernel
def _fit_effectiveness(S, st, lam, prior, m, g, yv, work, sol):
    """One update of the effectiveness fit of the block at ``m`` (:data:`FIT_TH`; forgetting
    factor ``lam``, prior weight ``prior``): two equations (one per axis, weighted by
    1 / sigma) in ``[s_p, s_y, b_p, b_y]``; ``g`` = ``[W_p g_pp, W_p g_py, W_y g_yp, W_y g_yy]``,
    ``yv`` the two left-hand sides.  Solution and the standard errors of ``s``."""
    pr = (1.0 - lam) * prior
    for a in range(4):
        for b in range(4):
            st[m + 4 * a + b] *= lam
        st[m + 16 + a] *= lam
        st[m + 5 * a] += pr
    st[m + 16] += pr  # the prior s = 1
    st[m + 17] += pr
    for i in range(2):
        w = S.inv_sigma_p if i == 0 else S.inv_sigma_y
        r0, r1 = g[2 * i] * w, g[2 * i + 1] * w
        rb = w
        ib = 2 + i
        yy = yv[i] * w
        st[m + 0] += r0 * r0
        st[m + 1] += r0 * r1
        st[m + 4] += r1 * r0
        st[m + 5] += r1 * r1
        st[m + ib] += r0 * rb
        st[m + 4 + ib] += r1 * rb
        st[m + 4 * ib] += rb * r0
        st[m + 4 * ib + 1] += rb * r1
        st[m + 5 * ib] += rb * rb
        st[m + 16] += r0 * yy
        st[m + 17] += r1 * yy
        st[m + 16 + ib] += rb * yy
    A = st[m:m + 16].reshape((4, 4))
    th, se = m + FIT_TH, m + FIT_SE
    if _solve(A, st[m + 16:m + 20], 4, sol, work):
        for j in range(4):
            st[th + j] = sol[j]
        st[se] = math.sqrt(max(work[0, 5], 0.0))
        st[se + 1] = math.sqrt(max(work[1, 6], 0.0))


@inline_kernel
def _gain(pl, th, i, j):
    """``G_ij(theta)`` of the nominal model (eq. 3)."""
    jp, jy = inertias(pl, th)
    if i == 0:
        return (pl.Kpp if j == 0 else pl.Kpy) / jp
    return (pl.Kyp if j == 0 else pl.Kyy) / jy


@inline_kernel
def _declare_lost(S, st, t, j, y):
    """Actuator ``j`` lost: the held axis (the pitch if the healthy actuator can hold it against
    gravity within its limit, else the yaw), the other axis lost; the degraded mode, or the safe
    descent."""
    pl = S.nominal
    other = 1 - j
    ulim = S.ulim_p if other == 0 else S.ulim_y
    w_p = st[REF_TH + 1]
    grav = abs(st[REF_TH] * pl.M * pl.g * pl.L / inertias(pl, 0.0)[0])  # theta_F M g L / jp, at level
    reach = abs(w_p * _gain(pl, y[0], 0, other)) * ulim
    held = 0 if (ulim <= 0.0 or reach > grav) else 1
    st[S_BEL + j] = 0.0
    st[HOLD_B], st[HOLD_B + 1] = st[FAST_TH + 2], st[FAST_TH + 3]
    st[HELD_AXIS] = float(held)
    st[LOST_AXIS] = float(1 - held)
    st[T_LOST_AXIS] = t
    st[INTEG] = 0.0
    st[MODE] = float(DEGRADED)
    if S.on_lost != 0.0 and held == 0 and S.stop_lo < S.stop_hi:
        st[MODE] = float(SAFE_DESCENT)
        st[R_DESCENT] = y[0]


@inline_kernel
def _hold(S, st, y, yd, yd1, yd2, h, u_out):
    """The degraded modes' law: the healthy actuator holds the held axis on the reference fit's
    model; the lost actuator gets 0 V."""
    pl = S.nominal
    i = int(st[HELD_AXIS])
    lost = 0 if st[S_BEL] == 0.0 else 1
    j = 1 - lost
    mode = int(st[MODE])
    if mode == SAFE_DESCENT:
        r = st[R_DESCENT] - S.descent_rate * h
        rd = -S.descent_rate
        if r <= S.stop_lo:
            r, rd = S.stop_lo, 0.0
        st[R_DESCENT] = r
        rdd = 0.0
    else:
        r, rd, rdd = yd[i], yd1[i], yd2[i]
    e = r - y[i]
    ed = rd - y[2 + i]
    ad = rdd + S.kd * ed + S.kp * e + S.ki * st[INTEG]
    f_p, f_y, _, _ = drift(pl, y[0], y[2], y[3])
    f = f_p if i == 0 else f_y
    # the reference's gain; the fast fit's bias, which follows the lost actuator's torque,
    # low-passed (HOLD_BIAS_S) against the encoders' noise
    a = math.exp(-h / HOLD_BIAS_S)
    st[HOLD_B + i] = a * st[HOLD_B + i] + (1.0 - a) * st[FAST_TH + 2 + i]
    th_f, w, b = st[REF_TH + 3 * i], st[REF_TH + 3 * i + 1], st[HOLD_B + i]
    gain = w * _gain(pl, y[0], i, j)
    v = (ad - th_f * f - b) / gain if gain != 0.0 else 0.0
    lim = S.ulim_p if j == 0 else S.ulim_y
    vc = clip(v, -lim, lim) if lim > 0.0 else v
    if vc == v:  # conditional integration: no wind-up while the command is clipped
        st[INTEG] += h * e
    u_out[lost] = 0.0
    u_out[j] = vc * st[S_BEL + j]  # the belief's sign: a flipped healthy actuator stays flipped


@inline_kernel
def _brake(P, st, y, h, u_out):
    """At rest with the yaw rotor lost and stuck (its torque turns the yaw): the pitch rotor
    holds the yaw where the rig came to rest, against the lost rotor's torque (the fast fit's
    bias, as the degraded law counts it), within the command that leaves :data:`KEEP_DOWN` of
    gravity's pull on the pitch at level (the pitch stays below level); the lost rotor gets 0 V."""
    pl = P.nominal
    e = st[YAW_REST] - y[1]
    ad = P.kd * (-y[3]) + P.kp * e + P.ki * st[INTEG]
    f_y = drift(pl, y[0], 0.0, y[3])[1]
    f_p = drift(pl, 0.0, 0.0, 0.0)[0]  # gravity at level
    v = 0.0
    gain = st[REF_TH + 4] * _gain(pl, y[0], 1, 0)  # W_y G_yp: the pitch rotor on the yaw
    if gain != 0.0:
        v = (ad - st[REF_TH + 3] * f_y - st[HOLD_B + 1]) / gain
    lim = P.ulim_p if P.ulim_p > 0.0 else math.inf
    lo, hi = -lim, lim
    down = st[REF_TH] * f_p  # gravity's acceleration of the pitch at level (< 0)
    k = st[REF_TH + 1] * _gain(pl, y[0], 0, 0)  # W_p G_pp: the pitch rotor on the pitch
    room = -(1.0 - KEEP_DOWN) * down - st[HOLD_B]  # k v may add this much pitch acceleration
    if k > 0.0:
        hi = min(hi, room / k)
    elif k < 0.0:
        lo = max(lo, room / k)
    vc = clip(v, lo, hi) if lo <= hi else 0.0
    if vc == v:  # conditional integration, as the degraded law's
        st[INTEG] += h * e
    u_out[1] = 0.0
    u_out[0] = vc * st[S_BEL]


@inline_kernel
def _measure(P, st, h, y, reg):
    """The measured side (the change of the rates over the sample, through the low-pass) and,
    into ``reg``, the regressors of the samples that made that change, through the same filters."""
    if st[STARTED] == 0.0:
        _start(P, st, y)
    st[N_SAMPLES] += 1.0
    for i in range(2):
        a_raw = (y[2 + i] - st[V_PREV + i]) / h
        st[ALPHA + i] = P.a_s * st[ALPHA + i] + (1.0 - P.a_s) * a_raw
        st[V_PREV + i] = y[2 + i]
    for c in range(6):
        x = st[PHI_PREV + c] if P.rate_order == 0.0 else 0.5 * (st[PHI_PREV + c] + st[PHI_PREV2 + c])
        reg[c] = _filter(P, st, c, x)


@inline_kernel
def _near_stop(P, st, y):
    """True near a pitch stop; fitting is gated there and for ``settle`` samples after."""
    near = P.stop_lo < P.stop_hi and (y[0] < P.stop_lo + P.stop_margin or y[0] > P.stop_hi - P.stop_margin)
    if near:
        st[GATE] = P.settle
    elif st[GATE] > 0.0:
        st[GATE] -= 1.0
    return near


@inline_kernel
def _learn(P, st, h, mode, reg, g, yv, work, sol):
    """The fits of one sample: the reference (the axes' gains) and the fast one (each
    actuator's effectiveness), and the reversal patterns' sums; ``(ready, suspect)``."""
    # armed once the reference has known both gains to ready_rel (a gain it has not learnt
    # would make any effectiveness look like a fault), and from then on: the gains are
    # constants of the plant, and a fault whose data shrink one (its relative error up) must
    # not disarm the tests that would catch it
    ready = st[READY] != 0.0 or (st[REF_SE] < P.ready_rel and st[REF_SE + 1] < P.ready_rel)
    st[READY] = 1.0 if ready else 0.0
    if st[REF_SE] < SETTLED_REL and st[REF_SE + 1] < SETTLED_REL:
        st[SETTLED] = 1.0
    # once it is ready, the reference learns only while the fast fit agrees with the belief
    # (every s_j within SUSPECT_SIGMA standard errors of 1): new data of a fault, richer than
    # the healthy past, would otherwise take it over within the fast fit's window; and only
    # while each axis's gain stays within SUSPECT_SIGMA of its standard errors (and within
    # ready_rel) of CERT_A's: the fast fit reads s against these gains, and a fault whose data
    # drag them along keeps s near 1
    th_a, se_a = CERT_A + REF_TH - REF_M, CERT_A + REF_SE - REF_M
    ready_a = st[READY_A] != 0.0  # the reference was armed when CERT_A was taken
    suspect = False
    if ready:
        for j in range(2):
            wa = st[th_a + 3 * j + 1]
            if (abs(st[FAST_TH + j] - 1.0) > SUSPECT_SIGMA * st[FAST_SE + j]
                    or (ready_a and abs(st[REF_TH + 3 * j + 1] - wa)
                        > max(SUSPECT_SIGMA * st[se_a + j], P.ready_rel) * abs(wa))):
                suspect = True
    # ... and, while the belief is that every actuator works, only until it knows the axes'
    # gains to SETTLED_REL: they are constants of the plant, and a fault's rich data, taken
    # with a slow drift of the fast fit that no test catches yet, would teach it the fault
    settled = st[SETTLED] != 0.0 and mode <= ACCOMMODATED
    if suspect and ready_a and st[LOST_N] == 0.0:  # the suspicion's first sample: the data since CERT_A unlearnt
        _copy_reference(st, CERT_A, REF_M)
        _copies_from_reference(st)
    a = math.exp(-h / REF_HIGHPASS_S)
    for i in range(2):
        # theta_F at the nominal 1 (F, G u and a bias are all but collinear at a hover), the
        # signals less their slow parts (REF_HIGHPASS_S): W alone is learnt
        phi, yy = reg[3 * i + 1] + reg[3 * i + 2], st[ALPHA + i] - reg[3 * i]
        o = REF_LP + 2 * i
        st[o] = a * st[o] + (1.0 - a) * phi
        st[o + 1] = a * st[o + 1] + (1.0 - a) * yy
        if not suspect and not settled:
            w = P.inv_sigma_p if i == 0 else P.inv_sigma_y
            _fit_reference(P, st, i, 0.0, phi - st[o], yy - st[o + 1], w, work, sol, 0.0)
    if not suspect:  # the copies a window apart: CERT_A is between one and two windows old
        st[CERT_N] += 1.0
        if st[CERT_N] >= P.persist_lost:
            _copy_reference(st, CERT_B, CERT_A)
            _copy_reference(st, REF_M, CERT_B)
            st[READY_A] = st[READY_B]
            st[READY_B] = st[READY]
            st[CERT_N] = 0.0
    for i in range(2):
        wi = st[REF_TH + 3 * i + 1]
        g[2 * i] = wi * reg[3 * i + 1]
        g[2 * i + 1] = wi * reg[3 * i + 2]
        yv[i] = st[ALPHA + i] - st[REF_TH + 3 * i] * reg[3 * i]
    # the fast fit; while suspect, the lost test's too (one inlined copy of the update for both)
    for f in range(2 if suspect else 1):
        _fit_effectiveness(P, st, P.lam_fast if f == 0 else P.lam_lost, P.prior if f == 0 else P.prior_lost,
                           FAST_M if f == 0 else LOST_M, g, yv, work, sol)
    if suspect:  # the lost test's fit, and the patterns, on the samples since the fast fit left its belief
        st[LOST_N] += 1.0
        # afresh every window: over a longer memory the law's compensation of a slow disturbance
        # (the paper's bias) moves the command with no effect, as a lost actuator does
        if st[LOST_N] % P.lost_span == 0.0:
            _reset_fit(st, LOST_M, P.prior_lost)
    else:
        _reset_fit(st, LOST_M, P.prior_lost)
        st[LOST_N] = 0.0
        for i in range(4 * len(REV_PATTERNS) + 1):
            st[HYP_SUMS + i] = 0.0
    _hypothesis_sums(P, st, g, yv)
    return ready, suspect


@inline_kernel
def _directions_flipped(P, st):
    """Both actuators reversed: omega -> -omega, inside eq. (4), the law's own Nussbaum search;
    the reference takes the new directions, the commands are untouched."""
    _negate_directions(st)
    _reset_fast(P, st)
    st[GATE] = P.settle


@inline_kernel
def _negate_directions(st):
    """The reference's gains (and its copies) negated: the control directions flipped,
    counted in N_DIRECTION."""
    for i in range(2):
        m0 = REF_M + 12 * i
        for a in range(3):
            if a != 1:
                st[m0 + 3 * a + 1] = -st[m0 + 3 * a + 1]
                st[m0 + 3 * 1 + a] = -st[m0 + 3 * 1 + a]
        st[m0 + 9 + 1] = -st[m0 + 9 + 1]
        st[REF_TH + 3 * i + 1] = -st[REF_TH + 3 * i + 1]
    _copies_from_reference(st)
    st[N_DIRECTION] += 1.0


@inline_kernel
def _reversed(P, st, t, j, c_next, csnap):
    """Actuator ``j`` found reversed: its command's sign flipped from now on, the law's state
    set back to ``csnap`` and its search held for RECOVER_S."""
    for i in range(c_next.shape[0]):
        c_next[i] = csnap[i]
    st[T_RECOVER] = t + RECOVER_S
    st[S_BEL + j] = -st[S_BEL + j]
    if st[N_REVERSALS + j] == 0.0:
        st[T_FIRST_REV + j] = t
        st[DIR_AT_FIRST_REV + j] = st[N_DIRECTION]
    st[N_REVERSALS + j] += 1.0
    st[HYP_ACT], st[HYP_KIND], st[T_DETECT] = float(j), float(REVERSED), t
    st[N_RECONF] += 1.0
    nominal = st[S_BEL] == 1.0 and st[S_BEL + 1] == 1.0
    st[MODE] = float(NOMINAL if nominal else ACCOMMODATED)
    for c in (j + 1, 3 + j + 1):  # the recent past as the new belief sees it
        for s in range(3):
            st[REG + 3 * c + s] = -st[REG + 3 * c + s]
        st[PHI_PREV + c] = -st[PHI_PREV + c]
        st[PHI_PREV2 + c] = -st[PHI_PREV2 + c]
    _reset_fast(P, st)
    st[GATE] = P.settle


@inline_kernel
def _reversed_beats_the_band(s, se, k):
    """The fit's ``s`` (standard error ``se``) says reversed: -1 explains its window better
    than every value of the band [0, 1] (lost to healthy) by ``k^2`` sigma^2, the fit's
    residual being ``(x - s)^2 / se^2`` about its minimum: ``s < -1/2 - k^2 se^2 / 2``; or
    ``s + k se < -1/2``.  From noise either has a probability below Phi(-k), whatever se."""
    return s < -REVERSED_BELOW - min(k * se, 0.5 * k * k * se * se)


@inline_kernel
def _decide(P, st, t, y, c_next, csnap):
    """The k-sigma tests on the fast fit and the lost test's (a reversal: -1 beats the band
    [0, 1], :func:`_reversed_beats_the_band`; lost: within ``lost_ratio`` of 0), with their
    persistence, and the reconfiguration they call for: a reversal (which one, by the
    patterns' residuals), or a lost actuator."""
    k, r = P.k_sigma, P.lost_ratio
    for j in range(2):
        s, se = st[FAST_TH + j], st[FAST_SE + j]
        # an actuator flipped and flipped back has shown a sign no window agrees on (a stuck
        # actuator whose effect the law's moves mimic): its reversal test is spent, the lost
        # test decides
        spent = st[N_REVERSALS + j] >= MAX_REVERSALS
        # the lost test's fit, whose prior weighs a tenth, once it knows s to 2 / k (where the
        # band test is the less conservative): with less, over a long suspicion, it drifts
        # with what the model leaves out
        lost_fit_rev = st[LOST_SE + j] < 2.0 / k and _reversed_beats_the_band(st[LOST_TH + j], st[LOST_SE + j], k)
        rev = _reversed_beats_the_band(s, se, k) or lost_fit_rev
        st[COUNT_REV + j] = st[COUNT_REV + j] + 1.0 if rev and not spent else 0.0
        lost = abs(s) + k * se < r or abs(st[LOST_TH + j]) + k * st[LOST_SE + j] < r
        st[COUNT_LOST + j] = st[COUNT_LOST + j] + 1.0 if lost else 0.0
    # a reversal: which one -- pitch, yaw or both -- by the patterns' residuals (the free
    # fit of s can put a reversed actuator's coupling on the other one)
    pattern = -1
    if st[COUNT_REV] >= P.persist or st[COUNT_REV + 1] >= P.persist:
        jh = _pattern_residuals(st)
        pattern = _best_reversal(P, jh)
        # a reversal, of one actuator or both, only if its pattern fits the window at least as
        # well as each actuator's being lost (as a lost one must fit as well as both reversed,
        # _lost_beats_both): the law's moves against a stuck rotor's missing torque, which the
        # bias holds, can look like a wrong sign for a while
        if jh[pattern] > min(jh[LOST_PATTERN], jh[LOST_PATTERN + 1]):
            pattern = -1
        # one actuator that does not beat both reversed by k^2 (early in a reversal of both,
        # one actuator's effect shows first) waits for the fast fit's own k-sigma test
        elif (pattern < BOTH and jh[BOTH] < jh[pattern] + k * k
              and not st[FAST_TH + pattern] + k * st[FAST_SE + pattern] < -REVERSED_BELOW):
            pattern = -1
    if pattern == BOTH:
        _directions_flipped(P, st)
    for j in range(2):
        if pattern == j and st[N_REVERSALS + j] < MAX_REVERSALS:
            _reversed(P, st, t, j, c_next, csnap)
            break
        if st[COUNT_LOST + j] >= P.persist_lost and _lost_beats_both(st, j):
            st[HYP_ACT], st[HYP_KIND], st[T_DETECT] = float(j), float(LOST), t
            st[N_RECONF] += 1.0
            _undo_flips_of_the_same_episode(P, st, j)
            _declare_lost(P, st, t, j, y)
            _reset_fast(P, st)
            break


@inline_kernel
def _undo_flips_of_the_same_episode(S, st, j):
    """Actuator ``j`` is lost: a flip of the other actuator came from a misreading of the same
    fault (a stuck actuator's torque that the law's moves made look like a reversal of the other
    one), and is undone, unless the window since the suspicion fits it better than its undoing
    by ``k_sigma^2`` (in units of sigma^2: one fault, not two, is the simpler explanation).  If
    ``j`` was first taken for reversed itself, a flip of the other actuator, and of both
    directions, made since then came from that misreading too, and is undone.  The healthy
    actuator then holds its axis with its own sign and gain."""
    o = 1 - j
    jh = _pattern_residuals(st)
    if st[S_BEL + o] == -1.0 and jh[LOST_OTHER_FLIPPED + j] < jh[LOST_PATTERN + j] + S.k_sigma * S.k_sigma:
        st[S_BEL + o] = 1.0
    if st[N_REVERSALS + j] == 0.0:
        return
    if st[N_REVERSALS + o] > 0.0 and st[S_BEL + o] == -1.0 and st[T_FIRST_REV + o] >= st[T_FIRST_REV + j]:
        st[S_BEL + o] = 1.0
    if (st[N_DIRECTION] - st[DIR_AT_FIRST_REV + j]) % 2.0 == 1.0:
        _negate_directions(st)


@inline_kernel
def _lost_beats_both(st, j):
    """Actuator ``j`` lost explains the window better than both actuators reversed: while the
    law's own Nussbaum search follows the flipped directions of eq. (4), the fast fit passes
    through 0, where a lost actuator's test fires too, but the reversed pattern fits."""
    jh = _pattern_residuals(st)
    return jh[LOST_PATTERN + j] <= jh[BOTH]


@inline_kernel
def _command(P, st, t, h, y, yd, yd1, yd2, u, u_out):
    """The command to send in the supervisor's mode: the law's (signs as believed), the
    degraded law's, or 0 V at rest."""
    mode = int(st[MODE])
    if mode == SAFE_DESCENT and st[R_DESCENT] <= P.stop_lo and y[0] <= P.stop_lo + LANDED:
        mode = AT_REST  # landed: the ramp is down and the pitch on its stop
        st[MODE] = float(AT_REST)
    if mode == AT_REST:
        u_out[0] = 0.0
        u_out[1] = 0.0
        if st[T_REST] < 0.0:
            st[T_REST] = t
        if st[S_BEL + 1] == 0.0:  # the yaw rotor lost: the yaw brake's stages
            if st[BRAKE] == BRAKE_COAST and t >= st[T_REST] + COAST_S:
                st[BRAKE], st[YAW_REST], st[INTEG] = float(BRAKE_WATCH), y[1], 0.0
            elif st[BRAKE] == BRAKE_WATCH and abs(y[1] - st[YAW_REST]) > YAW_BRAKE:
                st[BRAKE] = float(BRAKE_ON)
            if st[BRAKE] == BRAKE_ON:
                _brake(P, st, y, h, u_out)
    elif mode >= DEGRADED:
        _hold(P, st, y, yd, yd1, yd2, h, u_out)
    else:
        u_out[0] = u[0] * st[S_BEL]
        u_out[1] = u[1] * st[S_BEL + 1]


@inline_kernel
def _remember(pl, st, y, u_out):
    """What the plant gets, as the supervisor believes, for the next samples' regressors."""
    e_p = u_out[0] * st[S_BEL]
    e_y = u_out[1] * st[S_BEL + 1]
    f_p, f_y, _, _ = drift(pl, y[0], y[2], y[3])
    for c in range(6):
        st[PHI_PREV2 + c] = st[PHI_PREV + c]
    st[PHI_PREV] = f_p
    st[PHI_PREV + 1] = _gain(pl, y[0], 0, 0) * e_p
    st[PHI_PREV + 2] = _gain(pl, y[0], 0, 1) * e_y
    st[PHI_PREV + 3] = f_y
    st[PHI_PREV + 4] = _gain(pl, y[0], 1, 0) * e_p
    st[PHI_PREV + 5] = _gain(pl, y[0], 1, 1) * e_y


@kernel
def supervise_into(S, st, t, h, y, yd, yd1, yd2, u, c_next, csnap, u_out):
    """One sample of the supervisor: ``u_out``, the command to send, from the controller's ``u``.

    ``S``: the float view of a :data:`SUP` record; ``st``: the state (:func:`initial_state`),
    updated in place; ``y``: the measured state the controller saw; ``yd``, ``yd1``, ``yd2``:
    the reference of the sample; ``c_next``: the controller's state after its step, and
    ``csnap`` (as long) the supervisor's copy of it from before the newest suspicion: at a
    reversal ``c_next`` is set back to it, so that the law goes on from where the fault found
    it (the Nussbaum search it began meanwhile undone).  The caller records ``st``
    (:func:`record_into`)."""
    P = sup_record(S)
    work = np.empty((4, 9))
    sol = np.empty(4)
    reg = np.empty(6)
    _measure(P, st, h, y, reg)
    near = _near_stop(P, st, y)
    mode = int(st[MODE])
    snapshot = True  # no suspicion: the law's state is what a reversal would go back to
    if st[GATE] == 0.0 and not near and mode < SAFE_DESCENT:
        g = np.empty(4)
        yv = np.empty(2)
        ready, suspect = _learn(P, st, h, mode, reg, g, yv, work, sol)
        snapshot = not suspect
        if ready and mode <= ACCOMMODATED:
            _decide(P, st, t, y, c_next, csnap)
    if t < st[T_RECOVER]:  # the search held where the fault found it (RECOVER_S)
        for i in range(int(P.kappa0), int(P.kappa0 + P.n_kappa)):
            c_next[i] = csnap[i]
        snapshot = False
    if snapshot and st[N_SAMPLES] > 0.0:
        for i in range(c_next.shape[0]):
            csnap[i] = c_next[i]
    _command(P, st, t, h, y, yd, yd1, yd2, u, u_out)
    _remember(P.nominal, st, y, u_out)


@inline_kernel
def record_into(st, u, row):
    """The recorded columns (:data:`RECORD`) of the state ``st`` and the controller's command ``u``."""
    for i in range(N_RECORD):
        k = _RECORD_INDEX[i]
        row[i] = st[k] if k >= 0 else u[-1 - k]


@kernel
def record_rows(st, u, row):
    """:func:`record_into`, called from Python."""
    record_into(st, u, row)


def code_name(names: tuple[str, ...], code: float) -> str:
    """The name of a recorded code (a mode, a hypothesis, an actuator or an axis): ``names[code]``,
    '' for -1 (none)."""
    return names[int(code)] if code >= 0 else ""


def describe(row: np.ndarray) -> dict[str, Any]:
    """The supervisor's mode, hypothesis, actuator, detection time, lost axis and number of
    reconfigurations in a recorded row (:data:`RECORD`), as plain values."""
    col = {name: float(v) for (name, _), v in zip(RECORD, row)}
    return {
        "mode": code_name(MODE_NAMES, col["sup_mode"]),
        "hypothesis": code_name(HYPOTHESIS_NAMES, col["sup_hypothesis"]),
        "actuator": code_name(AXES, col["sup_actuator"]),
        "detection_s": col["sup_t_detect"] if col["sup_t_detect"] >= 0 else None,
        "lost_axis": code_name(AXES, col["sup_lost_axis"]),
        "reconfigurations": int(col["sup_reconfigurations"]),
    }


#: The per-run outcome of :func:`run_outcome`, as integer codes and times (one array each in a
#: batch of runs): the number of reconfigurations, the first one's time, hypothesis and
#: actuator (-1 / NaN: none), and the last row's mode and lost axis.
OUTCOME = ("sup_reconfigurations", "sup_first_s", "sup_first_hypothesis", "sup_first_actuator", "sup_mode",
           "sup_lost_axis")


def run_outcome(rows: np.ndarray) -> dict[str, float]:
    """What the supervisor did over a run, from its recorded rows ``(N, N_RECORD)``
    (:data:`RECORD`): the :data:`OUTCOME` values.  The first reconfiguration is the first row
    whose count of reconfigurations is positive; its time is that row's detection time."""
    rec = {name: j for j, (name, _) in enumerate(RECORD)}
    out = {"sup_reconfigurations": 0.0, "sup_first_s": math.nan, "sup_first_hypothesis": -1.0,
           "sup_first_actuator": -1.0, "sup_mode": float(NOMINAL), "sup_lost_axis": -1.0}
    if rows.shape[0] == 0:
        return out
    last = rows[-1]
    out["sup_reconfigurations"] = float(last[rec["sup_reconfigurations"]])
    out["sup_mode"] = float(last[rec["sup_mode"]])
    out["sup_lost_axis"] = float(last[rec["sup_lost_axis"]])
    fired = np.flatnonzero(rows[:, rec["sup_reconfigurations"]] > 0)
    if fired.size:
        first = rows[fired[0]]
        out["sup_first_s"] = float(first[rec["sup_t_detect"]])
        out["sup_first_hypothesis"] = float(first[rec["sup_hypothesis"]])
        out["sup_first_actuator"] = float(first[rec["sup_actuator"]])
    return out


def status_values(row: np.ndarray) -> tuple[dict[str, str], str]:
    """The ``heli/run`` status values of a run's last recorded row (``supervisor_*``), and the
    warning of a run the supervisor reconfigured ('' if it did not): a run whose commands the
    supervisor changed never reads as a plain completed run."""
    d = describe(row)
    values = {"supervisor_mode": d["mode"], "supervisor_hypothesis": d["hypothesis"],
              "supervisor_actuator": d["actuator"],
              "supervisor_detection_s": "" if d["detection_s"] is None else f"{d['detection_s']:.4f}",
              "supervisor_lost_axis": d["lost_axis"], "supervisor_reconfigurations": str(d["reconfigurations"])}
    return values, status_text(values)


def status_text(values: dict[str, str]) -> str:
    """The warning of a run the supervisor reconfigured, from its status values
    (:func:`status_values`; the controller node's ``/diagnostics`` carry the same): '' if it did not."""
    n = values.get("supervisor_reconfigurations", "0")
    if n in ("0", ""):
        return ""
    what = {"reversed": "reversed: its command's sign flipped",
            "lost": "lost: 0 V to it"}.get(values.get("supervisor_hypothesis", ""), "")
    text = (f"supervisor: {n} reconfiguration(s); the last at {values.get('supervisor_detection_s', '?')} s, "
            f"{values.get('supervisor_actuator', '?')} actuator {what}; mode {values.get('supervisor_mode', '?')}")
    if values.get("supervisor_lost_axis"):
        text += f", {values['supervisor_lost_axis']} axis lost"
    return text


class BoundSupervisor:
    """The supervisor of one controller at one period, as the controller node calls it: the
    parameters packed once, the state and the output buffers its own.  The node calls it after
    the controller's step with the same inputs as :func:`heli_2dof.sim.closed_loop.run_block`,
    so the lockstep graph's commands are ``heli sim``'s.

    :meth:`__call__` returns the command to send (this object's buffer, rewritten by the next
    call); :attr:`row` then holds the recorded columns of the sample (:data:`RECORD`)."""

    __slots__ = ("S", "h", "state", "row", "_u", "_csnap")

    def __init__(self, config: SupervisorConfig, nominal: np.ndarray, h: float, n_states: int) -> None:
        self.h = float(h)
        self.S = config.pack(nominal, self.h)
        self.state = initial_state()
        self.row = np.zeros(N_RECORD)
        self._u = np.empty(2)
        self._csnap = np.zeros(n_states)

    def __call__(self, t: float, y: np.ndarray, yd: np.ndarray, yd1: np.ndarray, yd2: np.ndarray,
                 u: np.ndarray, c_next: np.ndarray) -> np.ndarray:
        """The command to send; ``c_next`` (the controller's new state) may be set back in place."""
        supervise_into(self.S, self.state, t, self.h, y, yd, yd1, yd2, u, c_next, self._csnap, self._u)
        record_rows(self.state, u, self.row)
        return self._u

    def warm_up(self) -> None:
        """Compile (or load) the kernels on a throwaway state, before the first sample."""
        st, z, c = initial_state(), np.zeros(2), np.zeros(self._csnap.shape[0])
        supervise_into(self.S, st, 0.0, self.h, np.zeros(4), z, z, z, z, c, c.copy(), np.empty(2))
        record_rows(st, z, np.empty(N_RECORD))
