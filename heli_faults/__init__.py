"""Actuator fault models applied between the controller and the plant (no rclpy)."""

from heli_faults.faults import (
    ACTUATORS,
    FAULT_TYPES,
    BiasStep,
    DirectionReversal,
    Dropout,
    Fault,
    FaultSet,
    LossOfEffectiveness,
    SinusoidalBias,
    Stuck,
    faultset_from_config,
)

__all__ = [
    "ACTUATORS",
    "FAULT_TYPES",
    "BiasStep",
    "DirectionReversal",
    "Dropout",
    "Fault",
    "FaultSet",
    "LossOfEffectiveness",
    "SinusoidalBias",
    "Stuck",
    "faultset_from_config",
]
