"""Physical parameter sets of the 2-DOF helicopter.

Two sets are provided:

``paper``
    Table 2 of Wu et al. (2022).  The pitch centripetal term is kept as printed in eq. (1):
    ``M L psd^2 sin(th) cos(th)`` (``centripetal = "printed"``).
``quanser``
    The Quanser 2 DOF Helicopter specification (Kpp, Kyy, Kpy, Kyp, Bp, By, m_heli, l_cm,
    Jeq_p, Jeq_y).  Quanser's published model writes the centripetal term as
    ``m l^2 psd^2 sin cos`` (``centripetal = "quanser"``), which is dimensionally consistent.

All quantities are SI: kg, m, s, rad, V, N m.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from heli_common.errors import ConfigError

CENTRIPETAL_FORMS = ("printed", "quanser")


@dataclass(frozen=True)
class PlantParams:
    """Parameters of eqs. (1)-(2).

    Attributes:
        Jp, Jy: moments of inertia of the pitch and yaw axes [kg m^2].
        Kpp, Kpy, Kyp, Kyy: thrust torque gains [N m / V]; ``Kxy`` is the torque on axis x
            from motor y.
        mu_p, mu_y: viscous friction of pitch and yaw [N m s / rad].
        M: mass of the helicopter [kg].
        L: distance of the centre of mass from the pivot [m].
        g: gravitational acceleration [m / s^2].
        centripetal: ``"printed"`` for ``M L`` in the pitch centripetal term as eq. (1)
            prints it, ``"quanser"`` for Quanser's ``M L^2``.
    """

    name: str
    Jp: float
    Jy: float
    Kpp: float
    Kpy: float
    Kyp: float
    Kyy: float
    mu_p: float
    mu_y: float
    M: float
    L: float
    g: float = 9.81
    centripetal: str = "printed"

    def with_centripetal(self, form: str) -> PlantParams:
        if form not in CENTRIPETAL_FORMS:
            raise ConfigError(
                f"plant_sim.centripetal: expected one of {', '.join(CENTRIPETAL_FORMS)}, got {form!r}"
            )
        return replace(self, centripetal=form)


# Table 2 of the paper.
PAPER = PlantParams(
    name="paper",
    mu_p=0.0171,
    mu_y=0.232,
    Jp=0.0215,
    Jy=0.0237,
    Kpp=0.0015,
    Kpy=0.0021,
    Kyp=-0.0027,
    Kyy=0.0014,
    L=0.0071,
    M=1.075,
    g=9.81,
    centripetal="printed",
)

# Quanser 2 DOF Helicopter specification.
QUANSER = PlantParams(
    name="quanser",
    Kpp=0.204,
    Kyy=0.072,
    Kpy=0.0068,
    Kyp=0.0219,
    mu_p=0.800,
    mu_y=0.318,
    M=1.3872,
    L=0.186,
    Jp=0.0384,
    Jy=0.0432,
    g=9.81,
    centripetal="quanser",
)

PARAM_SETS = {"paper": PAPER, "quanser": QUANSER}


def get_param_set(name: str) -> PlantParams:
    """Return the named parameter set, or raise naming the valid ones."""
    try:
        return PARAM_SETS[name]
    except (KeyError, TypeError):
        raise ConfigError(
            f"plant_sim.param_set: expected one of {', '.join(PARAM_SETS)}, got {name!r}"
        ) from None
