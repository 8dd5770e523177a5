"""The simulated plant: eq. (4) plus optional hardware realism and physical state bounds.

Realism (all off in the ``paper`` configuration):

* amplifier saturation of the applied voltage (Quanser rig: +-24 V pitch, +-15 V yaw);
* encoder quantisation of the measured angles (4096 counts/rev pitch, 8192 yaw);
* seeded Gaussian measurement noise on angles and rates.

Saturation acts on the voltage that reaches the motors, i.e. after the fault injector.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from heli_2dof.validate import as_bool, as_choice, as_float, as_int, as_vector, check_keys
from heli_sim import dynamics, kernels
from heli_sim.dynamics import Uncertainty
from heli_sim.integrators import CONTINUOUS_METHODS, FIXED_STEP, get_fixed_step
from heli_sim.params import CENTRIPETAL_FORMS, PlantParams, get_param_set

QUANSER_VOLTAGE_LIMIT_V = (24.0, 15.0)
QUANSER_ENCODER_COUNTS = (4096, 8192)
#: Default physics (integration substep) rate: 10 kHz reproduces the continuous-time result
#: (DESIGN.md section 3).
DEFAULT_PHYSICS_RATE_HZ = 10000.0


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

    def __post_init__(self) -> None:
        self.x0 = np.zeros(4) if self.x0 is None else np.asarray(self.x0, dtype=float)
        if self.position_limit_rad is None:
            self.position_limit_rad = np.deg2rad([90.0, 360.0])
        if self.velocity_limit_rad_s is None:
            self.velocity_limit_rad_s = np.deg2rad([2000.0, 2000.0])
        self.rng = np.random.default_rng(self.seed)

    # -- input side ------------------------------------------------------------------
    def applied_voltage(self, u_f: np.ndarray) -> np.ndarray:
        """Voltage reaching the motors: ``u_f`` clipped by the amplifier, if enabled."""
        if self.voltage_limit_v is None:
            return u_f
        return np.clip(u_f, -self.voltage_limit_v, self.voltage_limit_v)

    def derivative(self, x: np.ndarray, u_f: np.ndarray) -> np.ndarray:
        """``x'`` of eq. (4) for the voltage ``u_f`` commanded to the amplifier."""
        return dynamics.derivative(x, self.applied_voltage(u_f), self.params, self.uncertainty)

    def substeps(self) -> int:
        """Physics substeps per control period (at least one)."""
        return max(1, int(round(self.physics_rate_hz / self.control_rate_hz)))

    def kernel_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(pp, unc, vlim, bounds, counts)`` of :mod:`heli_sim.kernels` (``unc`` ``(..., 5)``;
        ``vlim[0] = 0``: no saturation, ``counts[0] = 0``: no quantisation)."""
        key = (self.params, self.uncertainty, self.voltage_limit_v, self.position_limit_rad,
               self.velocity_limit_rad_s, self.encoder_counts)
        cached = getattr(self, "_kernel", None)
        if cached is not None and all(a is b for a, b in zip(cached[0], key)):
            return cached[1]
        vlim = np.zeros(2) if self.voltage_limit_v is None else np.asarray(self.voltage_limit_v, dtype=float)
        counts = np.zeros(2) if self.encoder_counts is None else np.asarray(self.encoder_counts, dtype=float)
        bounds = np.concatenate([self.position_limit_rad, self.velocity_limit_rad_s]).astype(float)
        args = (dynamics._pp(self.params), np.ascontiguousarray(dynamics.pack_uncertainty(self.uncertainty)),
                np.ascontiguousarray(vlim), np.ascontiguousarray(bounds), np.ascontiguousarray(counts))
        self._kernel = (key, args)
        return args

    def method_code(self) -> int:
        """The fixed-step integrator's code in :mod:`heli_sim.kernels` (unknown name: ConfigError)."""
        code = kernels.METHOD_CODES.get(self.integrator)
        if code is None:
            get_fixed_step(self.integrator)  # raises, naming the valid ones
        return code

    def advance(self, x: np.ndarray, u_f: np.ndarray, t: float, h: float, substeps: int | None = None) -> np.ndarray:
        """Advance from ``t`` to ``t + h`` holding ``u_f`` (zero-order hold), in ``substeps``
        equal RK4 (or Euler) steps of eq. (4) (heli_sim.kernels.advance_into)."""
        pp, unc, vlim, _, _ = self.kernel_args()
        n, method = int(substeps or self.substeps()), self.method_code()
        x = np.ascontiguousarray(x, dtype=float)
        u_f = np.ascontiguousarray(u_f, dtype=float)
        if x.ndim == 1 and u_f.ndim == 1 and unc.ndim == 1:
            return kernels.advance(pp, unc, vlim, x, u_f, float(h), n, method)
        batch = np.broadcast_shapes(x.shape[:-1], u_f.shape[:-1], unc.shape[:-1])
        rows = [np.ascontiguousarray(np.broadcast_to(a, batch + a.shape[-1:])).reshape(-1, a.shape[-1])
                for a in (x, u_f, unc)]
        out = np.empty(rows[0].shape)
        kernels.advance_rows(pp, rows[2], vlim, rows[0], rows[1], float(h), n, method, out)
        return out.reshape(batch + (4,))

    # -- output side -----------------------------------------------------------------
    def measure(self, x: np.ndarray) -> np.ndarray:
        """Measured state: quantised angles and noise, if enabled; else ``x`` itself."""
        y = x
        if self.encoder_counts is not None:
            q = 2.0 * np.pi / self.encoder_counts
            y = y.copy()
            y[..., :2] = np.round(y[..., :2] / q) * q
        if self.noise_std is not None:
            y = y + self.rng.standard_normal(np.shape(y)) * self.noise_std
        return y

    def in_bounds(self, x: np.ndarray) -> np.ndarray:
        """True where ``x`` is finite and inside the configured physical bounds."""
        ok = np.all(np.abs(x[..., :2]) <= self.position_limit_rad, axis=-1)
        ok &= np.all(np.abs(x[..., 2:]) <= self.velocity_limit_rad_s, axis=-1)
        return ok & np.all(np.isfinite(x), axis=-1)

    def bounds_margin(self, x: np.ndarray) -> float:
        """Smallest normalised distance to a bound (negative outside); for ODE events."""
        m = np.concatenate([1.0 - np.abs(x[:2]) / self.position_limit_rad,
                            1.0 - np.abs(x[2:]) / self.velocity_limit_rad_s])
        return float(np.min(m))


#: Keys of the plant_sim section that the plant model reads.
PLANT_KEYS = (
    "param_set", "centripetal", "omega", "delta_f", "delta_g", "integrator", "physics_rate_hz",
    "control_rate_hz", "initial_state", "saturation", "voltage_limit_v", "quantization",
    "encoder_counts", "noise_std", "seed", "position_limit_deg", "velocity_limit_deg_s",
    "continuous_method", "rtol", "atol",
)


def plant_from_config(cfg: dict[str, Any], section: str = "plant_sim", extra_keys=()) -> Plant:
    """Build a :class:`Plant` from the ``plant_sim`` parameter section, validating every key.

    Fixed parameter names (DESIGN.md section 9): ``omega`` (two nonzero floats, diag(omega)),
    ``delta_f`` (two floats, dF = delta_f * F) and ``delta_g`` (a float, dG = delta_g * G).
    """
    check_keys(section, cfg, PLANT_KEYS + tuple(extra_keys))
    k = lambda name: f"{section}.{name}"  # noqa: E731
    params = get_param_set(cfg.get("param_set", "paper"))
    if "centripetal" in cfg:
        params = params.with_centripetal(as_choice(k("centripetal"), cfg["centripetal"], CENTRIPETAL_FORMS))
    unc = Uncertainty(
        delta_f=as_vector(k("delta_f"), cfg.get("delta_f", [0.0, 0.0]), 2, low=-0.99, high=10.0),
        delta_g=as_float(k("delta_g"), cfg.get("delta_g", 0.0), low=-0.99, high=10.0),
        omega=as_vector(k("omega"), cfg.get("omega", [1.0, 1.0]), 2, nonzero=True),
    )
    saturation = as_bool(k("saturation"), cfg.get("saturation", False))
    quantization = as_bool(k("quantization"), cfg.get("quantization", False))
    noise = as_vector(k("noise_std"), cfg.get("noise_std", [0.0, 0.0, 0.0, 0.0]), 4, nonnegative=True)
    physics = as_float(k("physics_rate_hz"), cfg.get("physics_rate_hz", DEFAULT_PHYSICS_RATE_HZ), positive=True)
    control = as_float(k("control_rate_hz"), cfg.get("control_rate_hz", 1000.0), positive=True)
    return Plant(
        params=params,
        uncertainty=unc,
        integrator=as_choice(k("integrator"), cfg.get("integrator", "rk4"), FIXED_STEP),
        physics_rate_hz=physics,
        control_rate_hz=control,
        x0=as_vector(k("initial_state"), cfg.get("initial_state", [0.0, 0.0, 0.0, 0.0]), 4),
        voltage_limit_v=as_vector(k("voltage_limit_v"), cfg.get("voltage_limit_v", list(QUANSER_VOLTAGE_LIMIT_V)), 2, positive=True) if saturation else None,
        encoder_counts=as_vector(k("encoder_counts"), cfg.get("encoder_counts", list(QUANSER_ENCODER_COUNTS)), 2, positive=True) if quantization else None,
        noise_std=noise if np.any(noise > 0) else None,
        seed=as_int(k("seed"), cfg.get("seed", 0), low=0),
        position_limit_rad=np.deg2rad(as_vector(k("position_limit_deg"), cfg.get("position_limit_deg", [90.0, 360.0]), 2, positive=True)),
        velocity_limit_rad_s=np.deg2rad(as_vector(k("velocity_limit_deg_s"), cfg.get("velocity_limit_deg_s", [2000.0, 2000.0]), 2, positive=True)),
        continuous_method=as_choice(k("continuous_method"), cfg.get("continuous_method", "RK45"), CONTINUOUS_METHODS),
        rtol=as_float(k("rtol"), cfg.get("rtol", 1e-8), positive=True),
        atol=as_float(k("atol"), cfg.get("atol", 1e-10), positive=True),
    )
