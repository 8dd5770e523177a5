"""Reference trajectories yd(t) = [pitch_d, yaw_d] in rad, with exact yd' and yd''.

The controller of Wu et al. (2022) needs yd, yd' and yd'' (alpha1 = yd' - K1 Z1, eq. (10),
and the RBF input phi = [X1, X2, yd, yd', yd''], docs/design.md section 3).  Every reference
here returns all three from closed-form expressions, never from finite differences.

Calling convention::

    ref = reference_from_config({"type": "sine"})     # the paper's yd
    yd, yd_dot, yd_ddot = ref(t)                      # t: float or array of shape (N,)

Each output has shape ``np.shape(t) + (2,)``: the last axis is [pitch, yaw] in rad, rad/s
and rad/s^2.  Configuration is in degrees (``*_deg``) because that is how the paper and
users state amplitudes; the outputs are always SI (rad).

Types and their parameters (``reference.<key>``; defaults in brackets):

``sine`` (the default type; defaults are the paper's section 4 yd =
[10 pi/180 sin t, 15 pi/180 sin t])
    yd = offset + A sin(w t + phase).
    ``amplitude_deg`` [10, 15], ``frequency_rad_s`` [1, 1] (> 0), ``phase_rad`` [0, 0],
    ``offset_deg`` [0, 0].
``step``
    A smoothed step from ``offset_deg`` to ``offset_deg + amplitude_deg``.  The blend
    starts at ``step_time_s`` and ends at ``step_time_s + rise_time_s``; it is the quintic
    minimum-jerk polynomial s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, so yd, yd' and yd''
    are continuous (yd''' jumps at both ends of the blend).
    ``amplitude_deg`` [10, 15], ``offset_deg`` [0, 0], ``step_time_s`` [1.0] (>= 0),
    ``rise_time_s`` [1.0] (> 0).
``square``
    A square wave between ``offset - A`` and ``offset + A``, high in the first half of each
    period (as ``scipy.signal.square``).  Each edge is the same quintic blend over
    ``rise_time_s`` and starts at the edge time: the rising edge at t = k period_s, the
    falling edge at t = (k + 1/2) period_s.  So yd(0) = offset - A and yd reaches
    offset + A at t = rise_time_s.
    ``amplitude_deg`` [10, 15], ``period_s`` [10.0] (> 0), ``offset_deg`` [0, 0],
    ``rise_time_s`` [1.0] (> 0 and < period_s / 2).
``multisine``
    yd_j = offset_j + A_j sum_k sin(w_k t + phi_k), k = 1..K.  ``amplitude_deg`` is the
    amplitude of each component on that axis (the peak of the sum can reach K A_j).  The
    phases are Schroeder's, phi_k = -pi k (k - 1) / K (M. R. Schroeder, IEEE Trans. Inf.
    Theory 16(1), 1970), which keep the crest factor low; both axes use the same phases.
    ``amplitude_deg`` [4, 6], ``frequencies_rad_s`` [0.5, 1.0, 2.0] (a list of K >= 1
    positive numbers, shared by both axes), ``offset_deg`` [0, 0].
``chirp``
    A linear chirp yd = offset + A sin(phi(t)) whose instantaneous frequency rises (or
    falls) linearly from ``f0_hz`` at t = 0 to ``f1_hz`` at t = ``duration_s``; after the
    sweep it *continues at f1_hz* (phase and frequency continuous), and for t < 0 it runs
    at f0_hz.  yd and yd' are continuous everywhere; yd'' jumps at t = 0 and at
    t = duration_s by A cos(phi) 2 pi (f1 - f0) / duration_s, because the sweep rate
    phi'' switches on and off there.
    ``amplitude_deg`` [10, 15], ``f0_hz`` [0.05] (>= 0), ``f1_hz`` [0.5] (>= 0),
    ``duration_s`` [20.0] (> 0), ``offset_deg`` [0, 0].

``type`` defaults to ``sine``.  Unknown keys, an unknown type, wrong lengths, non-finite or
out-of-range values raise :class:`heli_common.errors.ConfigError` naming the key.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

import numpy as np

from heli_common.errors import ConfigError
from heli_common.schema import CHOICE, FLOAT, FLOATS, Param, Variants
from heli_reference import kernels

__all__ = [
    "REFERENCE_TYPES",
    "ChirpReference",
    "MultisineReference",
    "Reference",
    "SineReference",
    "REFERENCE_SCHEMA",
    "SquareReference",
    "StepReference",
    "reference_from_config",
    "schroeder_phases",
]

_DEG = math.pi / 180.0

Triple = tuple[np.ndarray, np.ndarray, np.ndarray]


def _vec2(value: Iterable[float] | float) -> np.ndarray:
    """A float copy of ``value`` broadcast to shape (2,) (one entry per axis)."""
    return np.array(np.broadcast_to(np.asarray(value, dtype=float), (2,)))


class Reference:
    """Base class: ``ref(t) -> (yd, yd_dot, yd_ddot)``, each of shape ``np.shape(t) + (2,)``.

    Subclasses implement :meth:`_evaluate` on times of shape ``(..., 1)`` so that the
    per-axis parameters of shape (2,) broadcast against them.
    """

    kind: ClassVar[str] = ""

    def __call__(self, t: float | np.ndarray) -> Triple:
        """Evaluate the reference (compiled: heli_reference.kernels).

        Parameters
        ----------
        t : float or numpy.ndarray
            Time(s) [s].

        Returns
        -------
        yd, yd_dot, yd_ddot : numpy.ndarray, shape np.shape(t) + (2,)
            [rad], [rad/s], [rad/s^2], per axis [pitch, yaw].
        """
        t = np.asarray(t, dtype=float)
        flat = np.ascontiguousarray(t).reshape(-1)
        out = [np.empty((flat.size, 2)) for _ in range(3)]
        kernels.evaluate_rows(self.kernel_args(), flat, *out)
        return tuple(o.reshape(t.shape + (2,)) for o in out)  # type: ignore[return-value]

    def kernel_args(self) -> np.ndarray:
        """The parameter vector ``R`` of :mod:`heli_reference.kernels`."""
        R = getattr(self, "_packed", None)
        if R is None:
            head = np.zeros(1, kernels.HEADER)
            head["kind"], head["amplitude"], head["offset"] = self._code, self.amplitude, self.offset
            R = self._packed = np.concatenate([head.view(np.float64), self._extra()])
        return R

    def _extra(self) -> list[float]:  # pragma: no cover - abstract
        """The fields of the type's record of :mod:`heli_reference.kernels`, in order."""
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and repr(self) == repr(other)

    __hash__ = object.__hash__

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if k != "_packed")
        return f"{type(self).__name__}({fields})"


class SineReference(Reference):
    """yd = offset + A sin(w t + phase); with the defaults, the paper's yd (section 4)."""

    kind = "sine"
    _code = kernels.SINE

    def __init__(
        self,
        amplitude_deg: Iterable[float] = (10.0, 15.0),
        frequency_rad_s: Iterable[float] = (1.0, 1.0),
        phase_rad: Iterable[float] = (0.0, 0.0),
        offset_deg: Iterable[float] = (0.0, 0.0),
    ) -> None:
        self.amplitude = _vec2(amplitude_deg) * _DEG
        self.frequency = _vec2(frequency_rad_s)
        self.phase = _vec2(phase_rad)
        self.offset = _vec2(offset_deg) * _DEG

    def _extra(self) -> list[float]:
        return [*self.frequency, *self.phase]


class StepReference(Reference):
    """Quintic (minimum-jerk) step from offset to offset + A over [t_s, t_s + rise]."""

    kind = "step"
    _code = kernels.STEP

    def __init__(
        self,
        amplitude_deg: Iterable[float] = (10.0, 15.0),
        offset_deg: Iterable[float] = (0.0, 0.0),
        step_time_s: float = 1.0,
        rise_time_s: float = 1.0,
    ) -> None:
        self.amplitude = _vec2(amplitude_deg) * _DEG
        self.offset = _vec2(offset_deg) * _DEG
        self.step_time_s = float(step_time_s)
        self.rise_time_s = float(rise_time_s)

    def _extra(self) -> list[float]:
        return [self.step_time_s, self.rise_time_s]


class SquareReference(Reference):
    """Square wave offset +- A, high in the first half-period, edges quintic over ``rise``."""

    kind = "square"
    _code = kernels.SQUARE

    def __init__(
        self,
        amplitude_deg: Iterable[float] = (10.0, 15.0),
        period_s: float = 10.0,
        offset_deg: Iterable[float] = (0.0, 0.0),
        rise_time_s: float = 1.0,
    ) -> None:
        self.amplitude = _vec2(amplitude_deg) * _DEG
        self.period_s = float(period_s)
        self.offset = _vec2(offset_deg) * _DEG
        self.rise_time_s = float(rise_time_s)

    def _extra(self) -> list[float]:
        return [self.period_s, self.rise_time_s]


class MultisineReference(Reference):
    """yd_j = offset_j + A_j sum_k sin(w_k t + phi_k), Schroeder phases phi_k = -pi k(k-1)/K."""

    kind = "multisine"
    _code = kernels.MULTISINE

    def __init__(
        self,
        amplitude_deg: Iterable[float] = (4.0, 6.0),
        frequencies_rad_s: Iterable[float] = (0.5, 1.0, 2.0),
        offset_deg: Iterable[float] = (0.0, 0.0),
    ) -> None:
        self.amplitude = _vec2(amplitude_deg) * _DEG
        self.frequencies = np.array(frequencies_rad_s, dtype=float).reshape(-1)
        self.offset = _vec2(offset_deg) * _DEG
        self.phases = schroeder_phases(self.frequencies.size)

    def _extra(self) -> list[float]:
        return [float(self.frequencies.size), *self.frequencies, *self.phases]


def schroeder_phases(k: int) -> np.ndarray:
    """Schroeder's low-crest-factor phases phi_k = -pi k (k - 1) / K for k = 1..K."""
    idx = np.arange(1, k + 1, dtype=float)
    return -math.pi * idx * (idx - 1.0) / k


class ChirpReference(Reference):
    """Linear chirp offset + A sin(phi(t)), f0 -> f1 over [0, duration], then f1 onwards.

    phi(t) = 2 pi (f0 tc + c tc^2 / 2 + f0 min(t, 0) + f1 max(t - T, 0)) with
    tc = clip(t, 0, T) and c = (f1 - f0) / T, so phi' = 2 pi (f0 + c tc) and
    phi'' = 2 pi c inside (0, T), 0 outside.
    """

    kind = "chirp"
    _code = kernels.CHIRP

    def __init__(
        self,
        amplitude_deg: Iterable[float] = (10.0, 15.0),
        f0_hz: float = 0.05,
        f1_hz: float = 0.5,
        duration_s: float = 20.0,
        offset_deg: Iterable[float] = (0.0, 0.0),
    ) -> None:
        self.amplitude = _vec2(amplitude_deg) * _DEG
        self.f0_hz = float(f0_hz)
        self.f1_hz = float(f1_hz)
        self.duration_s = float(duration_s)
        self.offset = _vec2(offset_deg) * _DEG

    def _extra(self) -> list[float]:
        return [self.f0_hz, self.f1_hz, self.duration_s]


_CLASSES: dict[str, type[Reference]] = {
    cls.kind: cls
    for cls in (SineReference, StepReference, SquareReference, MultisineReference, ChirpReference)
}

#: The valid values of ``reference.type``.
REFERENCE_TYPES: tuple[str, ...] = tuple(_CLASSES)


def _amplitude(default: list[float], what: str = "amplitude [pitch, yaw]") -> Param:
    return Param("amplitude_deg", FLOATS, default, what, unit="deg", size=2)


_OFFSET = Param("offset_deg", FLOATS, [0.0, 0.0], "offset [pitch, yaw]", unit="deg", size=2)
_RISE = Param("rise_time_s", FLOAT, 1.0, "duration of the quintic blend", unit="s", positive=True)

#: The reference section (heli_common.schema): ``type`` selects one of :data:`REFERENCE_TYPES`,
#: each with its own keys and defaults (the defaults of the classes above).
REFERENCE_SCHEMA = Variants(
    "reference",
    selector=Param("type", CHOICE, "sine", "reference type", choices=REFERENCE_TYPES),
    common=(),
    variants={
        "sine": (
            _amplitude([10.0, 15.0]),
            Param("frequency_rad_s", FLOATS, [1.0, 1.0], "angular frequency [pitch, yaw]", unit="rad/s", size=2,
                  positive=True),
            Param("phase_rad", FLOATS, [0.0, 0.0], "phase [pitch, yaw]", unit="rad", size=2),
            _OFFSET,
        ),
        "step": (
            _amplitude([10.0, 15.0], "step height [pitch, yaw]"),
            _OFFSET,
            Param("step_time_s", FLOAT, 1.0, "time at which the blend starts", unit="s", nonnegative=True),
            _RISE,
        ),
        "square": (
            _amplitude([10.0, 15.0]),
            Param("period_s", FLOAT, 10.0, "period", unit="s", positive=True),
            _OFFSET,
            Param("rise_time_s", FLOAT, 1.0, "duration of the quintic blend of each edge", unit="s", positive=True,
                  note="< period_s / 2"),
        ),
        "multisine": (
            _amplitude([4.0, 6.0], "amplitude of each component [pitch, yaw]"),
            Param("frequencies_rad_s", FLOATS, [0.5, 1.0, 2.0], "component frequencies (shared by both axes)",
                  unit="rad/s", positive=True),
            _OFFSET,
        ),
        "chirp": (
            _amplitude([10.0, 15.0]),
            Param("f0_hz", FLOAT, 0.05, "start frequency", unit="Hz", nonnegative=True),
            Param("f1_hz", FLOAT, 0.5, "frequency at duration_s and after", unit="Hz", nonnegative=True),
            Param("duration_s", FLOAT, 20.0, "sweep duration", unit="s", positive=True),
            _OFFSET,
        ),
    },
    description="the reference trajectory yd(t) with exact yd' and yd''",
)


def reference_from_config(
    cfg: Mapping[str, Any] | None,
    section: str = "reference",
    *,
    extra_keys: Iterable[str] = (),
) -> Reference:
    """Build the reference described by the parameter dict ``cfg`` (see the module docstring).

    Parameters
    ----------
    cfg : mapping or None
        The reference node's parameters, e.g. ``{"type": "sine", "amplitude_deg":
        [10.0, 15.0]}``.  Missing keys take the documented defaults; ``None`` or ``{}``
        gives the paper's sine.
    section : str
        The prefix of error messages (``reference.frequency_rad_s: ...``).
    extra_keys : iterable of str
        Keys that belong to the caller (for example a node's publish rate); accepted and
        ignored.

    Returns
    -------
    Reference

    Raises
    ------
    ConfigError
        An unknown type or key, or a bad value (a square wave's ``rise_time_s`` not below
        half its period included); the message names the key.
    """
    if cfg is None:
        cfg = {}
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{section}: expected a mapping of parameters, got {cfg!r}")
    kind = REFERENCE_SCHEMA.selector.parse(f"{section}.type", cfg.get("type", "sine"))
    kwargs = REFERENCE_SCHEMA.section(kind).parse(cfg, section, extra_keys=extra_keys, defaults=True)
    kwargs.pop("type")
    ref = _CLASSES[kind](**kwargs)
    if isinstance(ref, SquareReference) and not ref.rise_time_s < 0.5 * ref.period_s:
        raise ConfigError(
            f"{section}.rise_time_s: expected a number < period_s / 2 = {0.5 * ref.period_s:g}, "
            f"got {ref.rise_time_s:g}"
        )
    return ref
