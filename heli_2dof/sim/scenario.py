"""Building a validated :class:`~heli_2dof.sim.loop.Scenario` from a config.

Everything is validated here, before any bag is created, so bad input never leaves a bag
behind.  The controller knows only the nominal model of its section's ``param_set``
(default: the plant's); the plant's ``delta_f``, ``delta_g`` and ``omega`` stay unknown
to it.
"""

from __future__ import annotations

from typing import Any

from heli_2dof.registry import CONTROLLER_NAMES, CONTROLLERS as CHOICES
from heli_2dof.contract.params import schema
from heli_2dof.sim.config import Config, core_section
from heli_common.errors import ConfigError
from heli_2dof.sim.loop import Scenario
from heli_common.validate import as_float
from heli_controller.adaptive import adaptive_from_config
from heli_controller.base import Controller
from heli_controller.lqr import lqr_from_config
from heli_faults.faults import faultset_from_config
from heli_reference.references import reference_from_config
from heli_sim.grid import MAX_CONTROL_RATE_HZ, MIN_CONTROL_RATE_HZ, control_period_ns, period_s
from heli_sim.params import get_param_set
from heli_sim.plant import plant_from_config

#: The controller names (:data:`heli_2dof.registry.CONTROLLER_NAMES`).
CONTROLLERS = CONTROLLER_NAMES
#: plant_sim keys that are not part of the plant model (the run length; heli_2dof.contract.params).
PLANT_RUN_KEYS = tuple(p.name for p in schema("plant_sim").run)
#: The highest control rate a run accepts (``--rate``).
MAX_RATE_HZ = MAX_CONTROL_RATE_HZ


def _model(section: str, cfg: dict[str, Any], default: str):
    """The nominal model a controller knows: its own ``param_set``, else the plant's."""
    name = schema(section).param("param_set").parse(f"{section}.param_set", cfg.get("param_set", default))
    return get_param_set(name)


def build_controller(cfg: Config, name: str, control_period_s: float | None) -> Controller:
    """The controller ``name`` (adaptive|conventional|lqr|lqr_i) from its config section."""
    choice = CHOICES.get(name) if isinstance(name, str) else None
    if choice is None:
        raise ConfigError(f"--controller: expected one of {', '.join(CONTROLLERS)}, got {name!r}")
    plant_set = cfg.get("plant_sim", {}).get("param_set", "paper")
    sec = core_section(cfg, choice.node)
    params = _model(choice.node, sec, plant_set)
    sec.pop("param_set", None)
    if choice.node == "adaptive_controller":
        return adaptive_from_config(sec, params, **{choice.option: choice.value})
    sec[choice.option] = choice.value
    return lqr_from_config(sec, params, control_period_s=control_period_s)


def check_run_length(duration_key: str, duration_s: float, rate_key: str, rate_hz: float, period: float,
                     what: str) -> None:
    """Refuse a run of no sample: ``duration_s`` shorter than one ``period`` (the control
    period of a sampled run, the recording period of a continuous one) at ``rate_hz``."""
    if duration_s < period * (1.0 - 1e-9):
        faster = f", or raise the rate to at least {1.0 / duration_s:g} Hz" if duration_s * MAX_RATE_HZ >= 1.0 else ""
        raise ConfigError(f"{duration_key}: expected a run of at least one {what} ({period:g} s at {rate_key} "
                          f"{rate_hz:g} Hz), got {duration_s:g} s; lengthen the run{faster}")


def build_scenario(
    cfg: Config, controller: str, *, mode: str, rate_hz: float | None = None, duration_s: float | None = None
) -> Scenario:
    """Validate ``cfg`` and assemble the closed loop for ``heli sim``.

    Parameters
    ----------
    cfg : Config
        ``{node: parameters}`` (:func:`heli_2dof.sim.config.load_config`).
    controller : str
        One of :data:`CONTROLLERS`.
    mode : {"sampled", "continuous"}
        The runner the scenario is for.
    rate_hz : float, optional
        ``--rate``: the control rate [Hz], in [MIN_CONTROL_RATE_HZ, MAX_RATE_HZ];
        ``plant_sim.control_rate_hz`` when None.
    duration_s : float, optional
        ``--duration`` [s], in (0, 1e5]; ``plant_sim.duration_s`` when None.

    Returns
    -------
    Scenario

    Raises
    ------
    ConfigError
        An unknown controller; a key of any section unknown or out of range; a run shorter
        than one control period; in continuous mode, a sampled-data option (pitch stops,
        rate estimation, the reference governor).
    """
    plant_cfg = core_section(cfg, "plant_sim")
    run = {k: plant_cfg.pop(k) for k in PLANT_RUN_KEYS if k in plant_cfg}
    plant = plant_from_config(plant_cfg)
    if mode == "continuous" and (plant.pitch_stops_rad is not None or plant.rate_estimation != "none"):
        key = "stops" if plant.pitch_stops_rad is not None else "rate_estimation"
        raise ConfigError(f"plant_sim.{key}: a sampled-data rig option; --mode continuous integrates eq. (4) "
                          "without it (use --mode sampled, or set it off)")
    if rate_hz is not None:
        plant.control_rate_hz = as_float("--rate", rate_hz, low=MIN_CONTROL_RATE_HZ, high=MAX_RATE_HZ)
    duration_key = "--duration" if duration_s is not None else "plant_sim.duration_s"
    if duration_s is not None:
        duration_s = as_float("--duration", duration_s, positive=True, high=1e5)
    else:
        duration = schema("plant_sim").param("duration_s")
        duration_s = duration.parse("plant_sim.duration_s", run.get("duration_s", duration.default))
    # The sampled period on the integer-ns stamp grid, as run_sampled and the nodes use it.
    period = period_s(control_period_ns(plant.control_rate_hz)) if mode == "sampled" else None
    if period is not None:
        check_run_length(duration_key, duration_s, "--rate" if rate_hz is not None else "plant_sim.control_rate_hz",
                         plant.control_rate_hz, period, "control period")
    ctrl = build_controller(cfg, controller, period)
    if mode == "continuous" and getattr(ctrl, "sampled_only", False):
        raise ConfigError("adaptive_controller.governor_bandwidth: the reference governor starts from the measured "
                          "state at the first sample, a sampled-data option; use --mode sampled, or set it to 0")
    if mode == "continuous" and getattr(ctrl, "supervisor", None) is not None:
        raise ConfigError("adaptive_controller.supervisor: the fault-tolerance supervisor works on the sampled "
                          "measurements and commands; use --mode sampled, or set it false")
    ref = reference_from_config(core_section(cfg, "reference"))
    faults = faultset_from_config(core_section(cfg, "fault_injector"))
    return Scenario(plant, ctrl, ref, faults, duration_s)
