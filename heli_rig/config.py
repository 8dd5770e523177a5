"""The rig driver's own parameters and the rig built from them (backend, encoders, guard).

The plant section (:data:`heli_sim.plant.PLANT_SCHEMA`) describes the rig as well: its
``encoder_counts``, ``rate_estimation`` / ``rate_cutoff_rad_s``, ``voltage_limit_v``,
``pitch_stops_deg`` and ``initial_state`` (the rest pose: the angles at counts 0).  With
backend ``emulated`` the whole section is the emulated rig's model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from heli_common.errors import ConfigError
from heli_common.schema import CHOICE, FLOAT, FLOATS, INTS, STR, Param
from heli_rig.backend import BACKENDS, ChannelMap, Encoders, HilBackend, load_quanser_hil
from heli_rig.emulator import Card, hil_class, remote_hil
from heli_rig.safety import Guard
from heli_sim.plant import QUANSER_ENCODER_COUNTS, QUANSER_PITCH_STOPS_DEG, QUANSER_VOLTAGE_LIMIT_V, Plant

#: The parameters that only the rig driver has (docs/rig.md, docs/parameters.md).
RIG_PARAMS = (
    Param("backend", CHOICE, "emulated", "the card: emulated (the HIL API's emulator, driven by this section's "
          "plant model) or quanser_hil (Quanser's quanser.hardware.HIL, imported when the node starts)",
          choices=BACKENDS),
    Param("card_type", STR, "q2_usb", "quanser_hil: the HIL card type, as HIL.open takes it"),
    Param("card_id", STR, "0", "quanser_hil: the card's identifier, as HIL.open takes it"),
    Param("encoder_channels", INTS, [0, 1], "card encoder inputs of [pitch, yaw]", size=2, low=0, high=31),
    Param("analog_channels", INTS, [0, 1], "card analog outputs of [pitch, yaw] (to the amplifiers)", size=2,
          low=0, high=31),
    Param("encoder_sign", FLOATS, [1.0, 1.0], "+1 or -1 per axis: the sign of a count against the project's "
          "angles (nose up, yaw counter-clockwise seen from above: positive)", size=2, low=-1.0, high=1.0,
          note="each +1 or -1"),
    Param("emulator_socket", STR, "", "emulated: the Unix socket of a card served by another process "
          "(heli_rig.emulator.CardServer); '' = the card in this process"),
    Param("watchdog_period_s", FLOAT, 0.5, "the card's watchdog: 0 V on the outputs when the driver has not "
          "reloaded it for this long (a dead or stopped driver process); heli run --lockstep raises it to its "
          "lockstep timeout (30 s)", unit="s", positive=True, high=60.0),
    Param("protective_limit_deg", FLOATS, [45.0, 340.0], "|pitch|, |yaw| beyond which the driver writes 0 V and "
          "ends the run (the rig's protection, not the simulator's state bounds)", unit="deg", size=2,
          positive=True),
    Param("protective_rate_limit_deg_s", FLOATS, [400.0, 600.0], "|pitch rate|, |yaw rate| beyond which the "
          "driver writes 0 V and ends the run", unit="deg/s", size=2, positive=True),
    Param("soft_stop_deg", FLOAT, 5.0, "within this of a pitch stop the pitch command that drives further into "
          "it is scaled down to 0 V at the stop; 0 = no soft stops", unit="deg", nonnegative=True, high=45.0),
)

DEFAULT_STOPS_DEG = QUANSER_PITCH_STOPS_DEG


@dataclass
class Rig:
    """What the driver drives: the card, the encoder conversion and the guard (``card``: the
    emulated card in this process, if any)."""

    backend: HilBackend
    encoders: Encoders
    guard: Guard
    card: Card | None = None


def build_rig(values: Mapping[str, Any], plant: Plant, plant_section: Mapping[str, Any], h: float,
              section: str = "rig_driver") -> Rig:
    """The rig of the driver's parameter ``values`` (validated) and the plant section's model."""
    sign = np.asarray(values["encoder_sign"], dtype=float)
    if not np.all(np.abs(sign) == 1.0):
        raise ConfigError(f"{section}.encoder_sign: expected +1 or -1 per axis, got {sign.tolist()}")
    card = None
    if values["backend"] == "quanser_hil":
        hil = load_quanser_hil(f"{section}.backend")
    elif values["emulator_socket"]:
        hil = remote_hil(values["emulator_socket"])
    else:
        card = Card(plant, sign=sign)
        hil = hil_class(card)
    channels = ChannelMap(tuple(int(c) for c in values["encoder_channels"]),
                          tuple(int(c) for c in values["analog_channels"]))
    for name, pair in (("encoder_channels", channels.encoder), ("analog_channels", channels.analog)):
        if pair[0] == pair[1]:
            raise ConfigError(f"{section}.{name}: expected two different channels, got {list(pair)}")
    backend = HilBackend(hil, str(values["card_type"]), str(values["card_id"]), channels)
    counts = np.asarray(plant_section.get("encoder_counts", QUANSER_ENCODER_COUNTS), dtype=float)
    encoders = Encoders(counts_per_rev=counts, rest=plant.x0[:2].copy(), sign=sign, rate=plant.rate_args(), h=h)
    stops = np.deg2rad(plant_section.get("pitch_stops_deg", DEFAULT_STOPS_DEG))
    amp = np.asarray(plant_section.get("voltage_limit_v", QUANSER_VOLTAGE_LIMIT_V), dtype=float)
    limits = np.deg2rad(np.concatenate([values["protective_limit_deg"], values["protective_rate_limit_deg_s"]]))
    guard = Guard(limits=limits, stops=np.asarray(stops, dtype=float), soft=float(np.deg2rad(values["soft_stop_deg"])),
                  amp=amp)
    return Rig(backend, encoders, guard, card)
