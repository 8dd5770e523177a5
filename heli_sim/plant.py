"""The simulated plant: eq. (4) plus optional hardware realism and physical state bounds.

Realism (all off in the ``paper`` configuration):

* amplifier saturation of the applied voltage (Quanser rig: +-24 V pitch, +-15 V yaw);
* encoder quantisation of the measured angles (4096 counts/rev pitch, 8192 yaw);
* rates estimated from the (quantised) angles by a filtered derivative, as Quanser's
  courseware does (``rate_estimation``): the measurement then carries the estimate, not the
  true rate;
* the mechanical pitch range: inelastic stops (``stops``, ``pitch_stops_deg``), the lower one
  being where the rig rests.  A stop clamps the pitch and zeroes the velocity into it; it is
  part of the physics, not a bound that ends the run;
* seeded Gaussian measurement noise on angles and rates (added last).

Saturation acts on the voltage that reaches the motors, i.e. after the fault injector.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from heli_common.errors import ConfigError
from heli_common.jit import kernel_array
from heli_common.schema import BOOL, CHOICE, FLOAT, FLOATS, INT, Param, Section
from heli_sim import dynamics, kernels
from heli_sim.dynamics import Uncertainty
from heli_sim.grid import (MAX_CONTROL_RATE_HZ, MIN_CONTROL_RATE_HZ, control_period_ns, period_s,
                           substeps_per_period)
from heli_sim.integrators import CONTINUOUS_METHODS, FIXED_STEP, get_fixed_step
from heli_sim.params import CENTRIPETAL_FORMS, PARAM_SETS, PlantParams, get_param_set

QUANSER_VOLTAGE_LIMIT_V = (24.0, 15.0)
QUANSER_ENCODER_COUNTS = (4096, 8192)
#: Pitch range of the mechanical stops of the Quanser 2 DOF Helicopter [deg]: nose down at
#: rest on the lower stop.
QUANSER_PITCH_STOPS_DEG = (-40.0, 40.0)
#: How :meth:`Plant.bounds_message` begins for a NaN or infinite state (a run's status stays
#: ``state_bounds``; :func:`heli_2dof.analysis.metrics.status_text` words it from this).
NON_FINITE_STATE = "plant state became non-finite"
#: Rate estimators (:func:`heli_sim.kernels.estimate_rates_into`): the filter order.
RATE_ESTIMATORS = {"none": 0, "first_order": 1, "second_order": 2}
#: Default physics (integration substep) rate: 10 kHz reproduces the continuous-time result
#: (docs/design.md section 3).
DEFAULT_PHYSICS_RATE_HZ = 10000.0
#: The highest physics rate: a substep of 1 us, as short as the control period at the highest
#: control rate; the plant integrates 1e6 substeps for each second of a run there.
MAX_PHYSICS_RATE_HZ = 1e6
#: The highest noise seed: a ROS integer parameter is an int64.
MAX_SEED = 2**63 - 1


@dataclass
class Plant:
    """Eq. (4) with uncertainty, realism and bounds.  ``x = [theta, psi, theta', psi']``."""

    params: PlantParams
    uncertainty: Uncertainty
    integrator: str = "rk4"
    physics_rate_hz: float = DEFAULT_PHYSICS_RATE_HZ
    control_rate_hz: float = 1000.0
    x0: np.ndarray = None  # type: ignore[assignment]
    voltage_limit_v: np.ndarray | None = None
    encoder_counts: np.ndarray | None = None
    noise_std: np.ndarray | None = None  # [theta, psi, theta', psi'] (rad, rad/s)
    seed: int = 0
    position_limit_rad: np.ndarray = None  # type: ignore[assignment]
    velocity_limit_rad_s: np.ndarray = None  # type: ignore[assignment]
    continuous_method: str = "RK45"
    rtol: float = 1e-8
    atol: float = 1e-10
    #: ``[lo, hi]`` of the pitch stops [rad], or None (no stops).
    pitch_stops_rad: np.ndarray | None = None
    #: Rate estimator: none, first_order or second_order (:data:`RATE_ESTIMATORS`).
    rate_estimation: str = "none"
    #: Cutoff ``wc`` of the filtered derivative [rad/s].
    rate_cutoff_rad_s: float = 100.0
    #: The rate estimator's state (``(..., N_MEAS)``), None until the first :meth:`measure`.
    meas_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.x0 = np.zeros(4) if self.x0 is None else np.asarray(self.x0, dtype=float)
        if self.position_limit_rad is None:
            self.position_limit_rad = np.deg2rad([90.0, 360.0])
        if self.velocity_limit_rad_s is None:
            self.velocity_limit_rad_s = np.deg2rad([2000.0, 2000.0])
        self.rng = np.random.default_rng(self.seed)

    # -- input side ------------------------------------------------------------------
    def applied_voltage(self, u_f: np.ndarray) -> np.ndarray:
        """Voltage reaching the motors: ``u_f`` clipped by the amplifier, if enabled.

        Parameters
        ----------
        u_f : numpy.ndarray, shape (..., 2)
            Commanded voltage [pitch, yaw] after the fault injector [V].

        Returns
        -------
        numpy.ndarray, shape (..., 2)
            ``u_f`` itself without saturation.
        """
        if self.voltage_limit_v is None:
            return u_f
        return np.clip(u_f, -self.voltage_limit_v, self.voltage_limit_v)

    def derivative(self, x: np.ndarray, u_f: np.ndarray) -> np.ndarray:
        """``x'`` of eq. (4) for the voltage ``u_f`` commanded to the amplifier.

        Parameters
        ----------
        x : numpy.ndarray, shape (4,)
            State ``[theta, psi, theta', psi']`` [rad, rad/s].
        u_f : numpy.ndarray, shape (2,)
            Commanded voltage [V] (saturated by :meth:`applied_voltage`).

        Returns
        -------
        numpy.ndarray, shape (4,)
            [rad/s, rad/s^2].
        """
        return dynamics.derivative(x, self.applied_voltage(u_f), self.params, self.uncertainty)

    def substeps(self) -> int:
        """Physics substeps per control period at ``control_rate_hz`` (:class:`heli_sim.grid.SampleGrid`'s rule)."""
        return substeps_per_period(self.physics_rate_hz, period_s(control_period_ns(self.control_rate_hz)))

    def kernel_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(pp, unc, vlim, bounds, counts)`` of :mod:`heli_sim.kernels` (``unc`` ``(..., 5)``;
        ``vlim[0] = 0``: no saturation, ``counts[0] = 0``: no quantisation).  The rig options:
        :meth:`stops` and :meth:`rate_args`."""
        key = (self.params, self.uncertainty, self.voltage_limit_v, self.position_limit_rad,
               self.velocity_limit_rad_s, self.encoder_counts, self.pitch_stops_rad)
        cached = getattr(self, "_kernel", None)
        if cached is not None and all(a is b for a, b in zip(cached[0], key)):
            return cached[1]
        vlim = np.zeros(2) if self.voltage_limit_v is None else np.asarray(self.voltage_limit_v, dtype=float)
        counts = np.zeros(2) if self.encoder_counts is None else np.asarray(self.encoder_counts, dtype=float)
        bounds = np.concatenate([self.position_limit_rad, self.velocity_limit_rad_s]).astype(float)
        args = (dynamics.packed_params(self.params), np.ascontiguousarray(dynamics.pack_uncertainty(self.uncertainty)),
                np.ascontiguousarray(vlim), np.ascontiguousarray(bounds), np.ascontiguousarray(counts))
        self._kernel = (key, args)
        return args

    def stops(self) -> np.ndarray:
        """``stops`` of :func:`heli_sim.kernels.stop_into`: ``[lo, hi]`` rad, ``[-inf, inf]`` without stops."""
        if self.pitch_stops_rad is None:
            return np.array([-np.inf, np.inf])
        return np.ascontiguousarray(self.pitch_stops_rad, dtype=float)

    def rate_args(self) -> np.ndarray:
        """``rate = [order, a, (1 - a) / h]`` of :func:`heli_sim.kernels.estimate_rates_into`
        at the control period ``h`` (``a = exp(-wc h)``; ``order = 0``: true rates)."""
        order = RATE_ESTIMATORS[self.rate_estimation]
        if order == 0:
            return np.zeros(3)
        h = period_s(control_period_ns(self.control_rate_hz))
        a = float(np.exp(-self.rate_cutoff_rad_s * h))
        return np.array([float(order), a, (1.0 - a) / h])

    def reset_measurement(self) -> None:
        """Forget the rate estimator's state: the next :meth:`measure` starts it afresh."""
        self.meas_state = None

    def method_code(self) -> int:
        """The fixed-step integrator's code in :mod:`heli_sim.kernels`.

        Raises
        ------
        ConfigError
            ``integrator`` is not a fixed-step integrator.
        """
        code = kernels.METHOD_CODES.get(self.integrator)
        if code is None:
            get_fixed_step(self.integrator)  # raises, naming the valid ones
        return code

    def advance(self, x: np.ndarray, u_f: np.ndarray, t: float, h: float, substeps: int | None = None) -> np.ndarray:
        """Advance from ``t`` to ``t + h`` holding ``u_f`` (zero-order hold).

        Parameters
        ----------
        x : numpy.ndarray, shape (..., 4)
            State(s) at ``t`` [rad, rad/s].
        u_f : numpy.ndarray, shape (..., 2)
            Commanded voltage [V]; broadcast against ``x`` (and a batch of uncertainties).
        t : float
            Start time [s].
        h : float
            Step [s].
        substeps : int, optional
            Equal integrator steps of eq. (4) in ``h``; :meth:`substeps` when None.

        Returns
        -------
        numpy.ndarray, shape (..., 4)
            The state(s) at ``t + h``, pitch stops applied.

        Raises
        ------
        ConfigError
            As :meth:`method_code`.
        """
        pp, unc, vlim, _, _ = self.kernel_args()
        stops = self.stops()
        n, method = int(substeps or self.substeps()), self.method_code()
        x = kernel_array(x)
        u_f = kernel_array(u_f)
        if x.ndim == 1 and u_f.ndim == 1 and unc.ndim == 1:
            return kernels.advance(pp, unc, vlim, stops, x, u_f, float(h), n, method)
        batch = np.broadcast_shapes(x.shape[:-1], u_f.shape[:-1], unc.shape[:-1])
        rows = [kernel_array(np.broadcast_to(a, batch + a.shape[-1:])).reshape(-1, a.shape[-1])
                for a in (x, u_f, unc)]
        out = np.empty(rows[0].shape)
        kernels.advance_rows(pp, rows[2], vlim, stops, rows[0], rows[1], float(h), n, method, out)
        return out.reshape(batch + (4,))

    # -- output side -----------------------------------------------------------------
    def measure(self, x: np.ndarray) -> np.ndarray:
        """Measured state: quantised angles, estimated rates and noise, if enabled.

        With a rate estimator, call once per sample (it advances the estimator).

        Parameters
        ----------
        x : numpy.ndarray, shape (..., 4)
            True state(s) [rad, rad/s].

        Returns
        -------
        numpy.ndarray, shape (..., 4)
            The measurement; ``x`` itself with no realism enabled.
        """
        y = x
        if self.rate_estimation != "none":
            _, _, _, _, counts = self.kernel_args()
            xr = np.ascontiguousarray(np.reshape(x, (-1, 4)), dtype=float)
            if self.meas_state is None or self.meas_state.shape[0] != xr.shape[0]:
                self.meas_state = np.empty((xr.shape[0], kernels.N_MEAS))
                for r in range(xr.shape[0]):
                    kernels.init_measurement_into(counts, xr[r], self.meas_state[r])
            y = np.empty(xr.shape)
            kernels.measure_rows(counts, self.rate_args(), xr, self.meas_state, y)
            y = y.reshape(np.shape(x))
        elif self.encoder_counts is not None:
            q = 2.0 * np.pi / self.encoder_counts
            y = y.copy()
            y[..., :2] = np.round(y[..., :2] / q) * q
        if self.noise_std is not None:
            y = y + self.rng.standard_normal(np.shape(y)) * self.noise_std
        return y

    def in_bounds(self, x: np.ndarray) -> np.ndarray:
        """True where ``x`` is finite and inside the configured physical bounds.

        One state goes through the compiled :func:`heli_sim.kernels.in_bounds` (the bounds
        are finite, so its ``abs(x) <= bound`` also refuses inf and NaN).

        Parameters
        ----------
        x : numpy.ndarray, shape (4,) or (..., 4)
            State(s) [rad, rad/s].

        Returns
        -------
        bool or numpy.ndarray of bool, shape (...)
        """
        if np.ndim(x) == 1:
            return kernels.in_bounds(self.kernel_args()[3], np.asarray(x, dtype=float))
        ok = np.all(np.abs(x[..., :2]) <= self.position_limit_rad, axis=-1)
        ok &= np.all(np.abs(x[..., 2:]) <= self.velocity_limit_rad_s, axis=-1)
        return ok & np.all(np.isfinite(x), axis=-1)

    def bounds_message(self, t: float, x: np.ndarray) -> str:
        """The one-line reason of a run stopped with a state not :meth:`in_bounds`.

        Either way the run's status is ``state_bounds``.

        Parameters
        ----------
        t : float
            Time of the state [s].
        x : numpy.ndarray, shape (4,)
            The state [rad, rad/s].

        Returns
        -------
        str
            Outside the bounds (state and limits in degrees), or, beginning with
            :data:`NON_FINITE_STATE`, NaN or infinite.
        """
        deg = np.rad2deg(x)
        if not np.all(np.isfinite(x)):
            return (f"{NON_FINITE_STATE} at t={t:.4f} s: pitch={deg[0]:.2f} deg, yaw={deg[1]:.2f} deg, "
                    f"rates=({deg[2]:.1f}, {deg[3]:.1f}) deg/s")
        return (
            f"plant state left its bounds at t={t:.4f} s: pitch={deg[0]:.2f} deg, yaw={deg[1]:.2f} deg, "
            f"rates=({deg[2]:.1f}, {deg[3]:.1f}) deg/s; limits +-{np.rad2deg(self.position_limit_rad).tolist()} deg, "
            f"+-{np.rad2deg(self.velocity_limit_rad_s).tolist()} deg/s"
        )

    def bounds_margin(self, x: np.ndarray) -> float:
        """Smallest normalised distance to a bound, for ODE events.

        Parameters
        ----------
        x : numpy.ndarray, shape (4,)
            State [rad, rad/s].

        Returns
        -------
        float
            ``min(1 - |x_i| / limit_i)``: in [0, 1] inside, negative outside.
        """
        m = np.concatenate([1.0 - np.abs(x[:2]) / self.position_limit_rad,
                            1.0 - np.abs(x[2:]) / self.velocity_limit_rad_s])
        return float(np.min(m))


#: The plant_sim section's model parameters (heli_common.schema; the node adds its own keys
#: in heli_2dof.contract.params).  Structural: none can change while a run goes on.
PLANT_SCHEMA = Section("plant_sim", (
    Param("param_set", CHOICE, "paper", "plant parameter set: paper (Table 2) or quanser (Quanser's specification)",
          choices=tuple(PARAM_SETS)),
    Param("centripetal", CHOICE, None, "pitch centripetal term: printed (M L, eq. 1 as printed) or quanser (M L^2)",
          choices=CENTRIPETAL_FORMS, default_text="the param set's (paper: printed, quanser: quanser)"),
    Param("omega", FLOATS, [1.0, 1.0], "diag(omega): unknown control direction and gain of eq. (4) [pitch, yaw]",
          size=2, nonzero=True),
    Param("delta_f", FLOATS, [0.0, 0.0], "model uncertainty dF = delta_f * F, per axis [pitch, yaw]", size=2,
          low=-0.99, high=10.0),
    Param("delta_g", FLOAT, 0.0, "model uncertainty dG = delta_g * G", low=-0.99, high=10.0),
    Param("integrator", CHOICE, "rk4", "fixed-step integrator of the physics substeps", choices=tuple(FIXED_STEP)),
    Param("physics_rate_hz", FLOAT, DEFAULT_PHYSICS_RATE_HZ, "physics (integration substep) rate; at most "
          "1 MHz, a substep of 1 us, as short as the control period at the highest control rate", unit="Hz",
          positive=True, high=MAX_PHYSICS_RATE_HZ),
    Param("control_rate_hz", FLOAT, 1000.0, "control (sample) rate; period_ns = round(1e9 / rate)", unit="Hz",
          low=MIN_CONTROL_RATE_HZ, high=MAX_CONTROL_RATE_HZ),
    Param("initial_state", FLOATS, [0.0, 0.0, 0.0, 0.0], "x(0) = [theta, psi, theta', psi']", unit="rad, rad/s",
          size=4),
    Param("saturation", BOOL, False, "amplifier saturation of the applied voltage (voltage_limit_v)"),
    Param("voltage_limit_v", FLOATS, list(QUANSER_VOLTAGE_LIMIT_V),
          "amplifier limits [pitch, yaw] (used when saturation is true)", unit="V", size=2, positive=True),
    Param("quantization", BOOL, False, "encoder quantisation of the measured angles (encoder_counts)"),
    Param("encoder_counts", FLOATS, [float(c) for c in QUANSER_ENCODER_COUNTS],
          "encoder counts per revolution [pitch, yaw] (used when quantization is true)", size=2, positive=True),
    Param("rate_estimation", CHOICE, "none", "rates in the measurement: none (the true rates) or estimated from the "
          "(quantised) angles by a filtered derivative s wc/(s+wc) (first_order) or s wc^2/(s+wc)^2 (second_order)",
          choices=tuple(RATE_ESTIMATORS)),
    Param("rate_cutoff_rad_s", FLOAT, 100.0, "cutoff wc of the filtered derivative (used with rate_estimation)",
          unit="rad/s", positive=True, high=1e6),
    Param("stops", BOOL, False, "inelastic mechanical pitch stops (pitch_stops_deg): clamp the pitch, zero the "
          "velocity into the stop; not a run-ending bound"),
    Param("pitch_stops_deg", FLOATS, list(QUANSER_PITCH_STOPS_DEG), "pitch range [lower, upper] of the stops "
          "(used when stops is true; the lower one is the rest position)", unit="deg", size=2, low=-89.0,
          high=89.0, note="lower < upper"),
    Param("noise_std", FLOATS, [0.0, 0.0, 0.0, 0.0], "measurement noise std [theta, psi, theta', psi']",
          unit="rad, rad/s", size=4, nonnegative=True),
    Param("seed", INT, 0, "seed of the measurement noise; at most 2**63 - 1, the range of the ROS integer "
          "parameter that the plant_sim node holds it in", low=0, high=MAX_SEED),
    Param("position_limit_deg", FLOATS, [90.0, 360.0], "state bounds |theta|, |psi|; the run stops outside them",
          unit="deg", size=2, positive=True),
    Param("velocity_limit_deg_s", FLOATS, [2000.0, 2000.0], "state bounds |theta'|, |psi'|", unit="deg/s", size=2,
          positive=True),
    Param("continuous_method", CHOICE, "RK45", "solve_ivp method of continuous runs (not used by the node)",
          choices=tuple(CONTINUOUS_METHODS)),
    Param("rtol", FLOAT, 1e-8, "solve_ivp rtol of continuous runs (not used by the node)", positive=True),
    Param("atol", FLOAT, 1e-10, "solve_ivp atol of continuous runs (not used by the node)", positive=True),
), description="the simulated plant: eq. (4), its uncertainty, hardware realism and state bounds")

#: Keys of the plant_sim section that the plant model reads.
PLANT_KEYS = PLANT_SCHEMA.keys


def plant_from_config(cfg: dict[str, Any], section: str = "plant_sim", extra_keys=()) -> Plant:
    """Build a :class:`Plant` from the ``plant_sim`` parameter section.

    Fixed parameter names (docs/design.md section 9): ``omega`` (two nonzero floats, diag(omega)),
    ``delta_f`` (two floats, dF = delta_f * F) and ``delta_g`` (a float, dG = delta_g * G).

    Parameters
    ----------
    cfg : dict
        The section's values; missing keys take :data:`PLANT_SCHEMA`'s defaults.
    section : str
        The section's name, for messages.
    extra_keys : iterable of str
        Keys that may be present and are not the plant's (the node's own).

    Returns
    -------
    Plant

    Raises
    ------
    ConfigError
        A key unknown or out of :data:`PLANT_SCHEMA`'s range; with ``stops``, lower stop
        not below the upper one or an initial pitch outside them; an initial state
        outside the state bounds.
    """
    v = PLANT_SCHEMA.parse(cfg, section, extra_keys=extra_keys, defaults=True)
    params = get_param_set(v["param_set"])
    if "centripetal" in v:
        params = params.with_centripetal(v["centripetal"])
    unc = Uncertainty(delta_f=v["delta_f"], delta_g=v["delta_g"], omega=v["omega"])
    noise = v["noise_std"]
    stops = None
    if v["stops"]:
        lo, hi = (float(a) for a in v["pitch_stops_deg"])
        if not lo < hi:
            raise ConfigError(f"{section}.pitch_stops_deg: expected [lower, upper] with lower < upper, got "
                              f"[{lo:g}, {hi:g}]")
        th0 = float(np.rad2deg(v["initial_state"][0]))
        if not lo <= th0 <= hi:
            raise ConfigError(f"{section}.initial_state: the initial pitch {th0:g} deg is outside the stops "
                              f"[{lo:g}, {hi:g}] deg (pitch_stops_deg)")
        stops = np.deg2rad([lo, hi])
    plant = Plant(
        params=params,
        uncertainty=unc,
        integrator=v["integrator"],
        physics_rate_hz=v["physics_rate_hz"],
        control_rate_hz=v["control_rate_hz"],
        x0=v["initial_state"],
        voltage_limit_v=v["voltage_limit_v"] if v["saturation"] else None,
        encoder_counts=v["encoder_counts"] if v["quantization"] else None,
        noise_std=noise if np.any(noise > 0) else None,
        seed=v["seed"],
        position_limit_rad=np.deg2rad(v["position_limit_deg"]),
        velocity_limit_rad_s=np.deg2rad(v["velocity_limit_deg_s"]),
        continuous_method=v["continuous_method"],
        rtol=v["rtol"],
        atol=v["atol"],
        pitch_stops_rad=stops,
        rate_estimation=v["rate_estimation"],
        rate_cutoff_rad_s=v["rate_cutoff_rad_s"],
    )
    if not plant.in_bounds(plant.x0[None])[0]:  # the run would end before its first sample
        raise ConfigError(f"{section}.initial_state: expected a state inside the state bounds |theta|, |psi| <= "
                          f"{_degrees(v['position_limit_deg'])} deg (position_limit_deg) and |theta'|, |psi'| <= "
                          f"{_degrees(v['velocity_limit_deg_s'])} deg/s (velocity_limit_deg_s), got "
                          f"[{', '.join(f'{d:g}' for d in plant.x0)}] rad, rad/s")
    return plant


def _degrees(pair) -> str:
    return "[" + ", ".join(f"{float(d):g}" for d in pair) + "]"
