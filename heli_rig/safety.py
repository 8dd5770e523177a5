"""What the rig driver lets through to the amplifiers: the protective logic, without ROS.

:class:`Guard` decides the volts of every sample from the command and the measured state:

* **disarmed** (at start, after an e-stop, after a trip): 0 V;
* **protective limits**: an angle or rate beyond them trips the guard (0 V, disarmed, and
  the run ends); these are the rig's limits, distinct from the simulator's state bounds;
* **soft stops**: within ``soft_stop_deg`` of a pitch stop, the pitch command that drives
  further into that stop is scaled down linearly to 0 V at the stop;
* **amplifier limits**: the command is clipped to them.

A command that is not finite never reaches :meth:`Guard.volts` (the driver refuses it at
the topic); the guard answers 0 V for one all the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Guard:
    """``limits``: ``[|theta|, |psi|, |theta'|, |psi'|]`` (rad, rad/s); ``stops``: the pitch
    stops ``[lo, hi]`` rad; ``soft``: the soft-stop band [rad] (0: none); ``amp``: the
    amplifier limits [V]."""

    limits: np.ndarray
    stops: np.ndarray
    soft: float
    amp: np.ndarray
    armed: bool = False
    estopped: bool = False
    tripped: str = ""
    #: Samples whose pitch command the soft stops reduced.
    soft_limited: int = 0

    def arm(self) -> str:
        """Arm; '' if armed, else why not."""
        if self.tripped:
            return f"not armed: tripped ({self.tripped})"
        self.armed, self.estopped = True, False
        return ""

    def estop(self) -> None:
        self.armed, self.estopped = False, True

    # Both run at every sample on two or four numbers: plain floats, not numpy's small-array calls.
    def check(self, y: np.ndarray) -> str:
        """Trip (and say why) if the measured state ``y`` is past a protective limit."""
        if self.tripped:
            return self.tripped
        for i, (value, limit) in enumerate(zip(np.asarray(y, dtype=float).tolist(), self.limits.tolist())):
            if not abs(value) <= limit:  # NaN trips
                names = ("pitch", "yaw", "pitch rate", "yaw rate")
                unit = "deg" if i < 2 else "deg/s"
                self.tripped = (f"{names[i]} {math.degrees(value):.2f} {unit} beyond the protective limit "
                                f"+-{math.degrees(limit):g} {unit}")
                self.armed = False
                break
        return self.tripped

    def volts(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The volts to write for command ``u`` at the measured state ``y``."""
        v = np.asarray(u, dtype=float).tolist()
        if not self.armed or self.tripped or not all(math.isfinite(x) for x in v):
            return np.zeros(2)
        v = [min(max(x, -a), a) for x, a in zip(v, self.amp.tolist())]
        if self.soft > 0:
            lo, hi = self.stops.tolist()
            th = float(y[0])
            # positive pitch voltage drives the nose up (docs/rig.md, sign conventions)
            if v[0] > 0 and th > hi - self.soft:
                v[0] *= max(0.0, (hi - th) / self.soft)
                self.soft_limited += 1
            elif v[0] < 0 and th < lo + self.soft:
                v[0] *= max(0.0, (th - lo) / self.soft)
                self.soft_limited += 1
        return np.array(v)
