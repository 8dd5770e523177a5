"""Reference trajectories [pitch, yaw] with exact first and second derivatives (no rclpy)."""

from heli_reference.references import (
    REFERENCE_TYPES,
    ChirpReference,
    MultisineReference,
    Reference,
    SineReference,
    SquareReference,
    StepReference,
    reference_from_config,
    schroeder_phases,
)

__all__ = [
    "REFERENCE_TYPES",
    "ChirpReference",
    "MultisineReference",
    "Reference",
    "SineReference",
    "SquareReference",
    "StepReference",
    "reference_from_config",
    "schroeder_phases",
]
