"""Actuator fault models: what the plant receives, u_f, given the controller's command u.

``u`` is the voltage command [Vp, Vy] in V, shape ``(..., 2)``; a :class:`FaultSet` maps it to
``u_f`` of the same shape.  The paper's fault is the additive bias of eq. (9),
``u_f = u + f_u(t)``, with ``f_u = [5 cos t, -5 cos t]`` for t >= 5 s and 0 before
(Wu et al. 2022, section 4); it is the ``sinusoidal_bias`` type below.

Every fault acts on the actuators listed in ``actuators`` and is active for
``start_s <= t < end_s``.  Outside that window, and on the other actuator, it passes its input
through unchanged.  Faults are applied one after another, sorted by ``(order, name)``, so
each fault sees the output of the faults before it.

YAML schema (fault_injector node)
---------------------------------
ROS 2 parameters cannot hold lists of dicts, so each fault is a group of nested parameters
``faults.<name>.<key>``, where ``<name>`` is any identifier (letters, digits, ``_``; it names
the fault in diagnostics)::

    fault_injector:
      ros__parameters:
        faults:
          paper_bias:                     # the paper's fault, eq. (9)
            type: sinusoidal_bias
            actuators: [pitch, yaw]
            start_s: 5.0
            amplitude_v: [5.0, -5.0]
            frequency_rad_s: 1.0
            phase_rad: 0.0
          weak_yaw:
            type: loss_of_effectiveness
            actuators: [yaw]
            start_s: 12.0
            end_s: 15.0
            rho: [1.0, 0.4]
            order: 1

``faults`` missing, empty or null means no faults.  The flat form of the same parameters,
``{"faults.paper_bias.type": "sinusoidal_bias", ...}`` (as ``--set`` and rclpy give them), is
accepted too.

Keys shared by every type (defaults in brackets):

``type``
    required; one of :data:`FAULT_TYPES`.
``actuators`` [[pitch, yaw]]
    the actuators the fault acts on: a non-empty list of ``pitch`` and/or ``yaw``.
``start_s`` [0.0]
    onset time in s, >= 0.
``end_s`` [never]
    end time in s, > start_s; leave it out (or ``.inf``) for a fault that never ends.
``order`` [0]
    integer; faults are applied in increasing ``(order, name)``.

Per-type keys.  Vectors are ``[pitch, yaw]``; entries for actuators not listed in
``actuators`` are ignored.

``sinusoidal_bias``  (eq. (9): u_f = u + f_u)
    f_u = amplitude_v * cos(frequency_rad_s * t + phase_rad), with t the absolute run time
    (as in the paper, not the time since onset).  ``amplitude_v`` [[5.0, -5.0]],
    ``frequency_rad_s`` [1.0] (>= 0), ``phase_rad`` [0.0].  The defaults are the paper's;
    the paper's onset needs ``start_s: 5.0``.
``loss_of_effectiveness``
    u_f = rho * u.  ``rho`` (required): 2 numbers in [0, 1].
``stuck``
    the actuator holds a constant.  Without ``value_v`` it holds the value of its input at
    onset: the input of the first call to :meth:`FaultSet.apply` with start_s <= t < end_s
    is latched and held until end_s (clear it with :meth:`FaultSet.reset`).  ``value_v``
    [none]: 2 numbers in V to hold instead.
``bias_step``
    u_f = u + bias_v.  ``bias_v`` (required): 2 numbers in V.
``direction_reversal``
    u_f = -u.  No extra keys.
``dropout``
    u_f = 0.  No extra keys.

Integration note: u_f jumps at each start_s and end_s.  An ODE solver must stop at
:meth:`FaultSet.breakpoints` and restart there; then the first right-hand-side call of the
segment that begins at a stuck fault's start_s is the one that latches, at t = start_s.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

import numpy as np

from heli_common.errors import ConfigError
from heli_common.schema import CHOICE, FLOAT, FLOATS, INT, STRS, Param, Variants
from heli_common.validate import as_choice, as_float, as_vector, check_keys_qualified
from heli_faults import kernels as _k

__all__ = [
    "ACTUATORS",
    "FAULT_TYPES",
    "BiasStep",
    "DirectionReversal",
    "Dropout",
    "FAULT_SCHEMA",
    "Fault",
    "FaultSet",
    "LossOfEffectiveness",
    "SinusoidalBias",
    "Stuck",
    "faultset_from_config",
]

#: Actuator names, in the order of the entries of u = [Vp, Vy].
ACTUATORS: tuple[str, ...] = ("pitch", "yaw")

_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _vec2(value: Iterable[float] | float) -> np.ndarray:
    return np.array(np.broadcast_to(np.asarray(value, dtype=float), (2,)))


class Fault:
    """One actuator fault, active on ``actuators`` for ``start_s <= t < end_s``.

    Subclasses implement :meth:`_apply`, which modifies a private copy of the signal in place,
    and :meth:`_values`, the type-specific diagnostics.  Build faults from a config with
    :func:`faultset_from_config`, which validates every key; the constructors trust their
    arguments.
    """

    kind: ClassVar[str] = ""

    def __init__(
        self,
        name: str,
        *,
        actuators: Iterable[str] = ACTUATORS,
        start_s: float = 0.0,
        end_s: float | None = None,
        order: int = 0,
    ) -> None:
        self.name = str(name)
        self.actuators = tuple(a for a in ACTUATORS if a in set(actuators))
        self.start_s = float(start_s)
        self.end_s = math.inf if end_s is None else float(end_s)
        self.order = int(order)
        #: True for the actuators this fault acts on, shape (2,).
        self.mask = np.array([a in self.actuators for a in ACTUATORS])

    def is_active(self, t: float) -> bool:
        """Whether the fault acts at time ``t`` (start_s <= t < end_s)."""
        return self.start_s <= t < self.end_s

    def reset(self) -> None:
        """Forget any state (only :class:`Stuck` has some)."""

    def _apply(self, t: float, u_f: np.ndarray, *, latch: bool = True) -> None:
        """Apply the fault, when it is active, to ``u_f`` (shape (..., 2)) in place."""
        raise NotImplementedError  # pragma: no cover - abstract

    # The type's compiled form, next to its _apply: its record of the table of heli_faults.kernels.
    def compiled_row(self, r: np.void) -> bool:
        """Fill this type's fields of its :data:`heli_faults.kernels.FAULT` record (the row of
        :func:`heli_faults.kernels.pack`); False if the type has no compiled form."""
        return False

    def _values(self, t: float, active: bool) -> dict[str, float]:
        """Type-specific diagnostic values at ``t``."""
        return {}

    def __repr__(self) -> str:
        end = "" if math.isinf(self.end_s) else f", end_s={self.end_s!r}"
        return (
            f"{type(self).__name__}({self.name!r}, actuators={list(self.actuators)!r}, "
            f"start_s={self.start_s!r}{end}, order={self.order!r})"
        )


class SinusoidalBias(Fault):
    """The paper's bias fault, eq. (9): u_f = u + f_u, f_u = A cos(w t + phase) per actuator.

    The defaults A = [5, -5] V, w = 1 rad/s, phase = 0 with ``start_s=5.0`` give the fault of
    the paper's section 4.  ``t`` is the absolute run time.
    """

    kind = "sinusoidal_bias"

    def __init__(
        self,
        name: str,
        *,
        amplitude_v: Iterable[float] = (5.0, -5.0),
        frequency_rad_s: float = 1.0,
        phase_rad: float = 0.0,
        **common: Any,
    ) -> None:
        super().__init__(name, **common)
        self.amplitude_v = _vec2(amplitude_v)
        self.frequency_rad_s = float(frequency_rad_s)
        self.phase_rad = float(phase_rad)
        self._amp = np.where(self.mask, self.amplitude_v, 0.0)

    def bias(self, t: float) -> np.ndarray:
        """f_u(t) of eq. (9) on the faulty actuators (0 elsewhere), ignoring the time window."""
        return self._amp * math.cos(self.frequency_rad_s * t + self.phase_rad)

    def compiled_row(self, r: np.void) -> bool:
        r["kind"], (r["value_p"], r["value_y"]), r["w"], r["phase"] = _k.SIN, self._amp, self.frequency_rad_s, self.phase_rad
        return True

    def _apply(self, t: float, u_f: np.ndarray, *, latch: bool = True) -> None:
        u_f += self._amp * math.cos(self.frequency_rad_s * t + self.phase_rad)

    def _values(self, t: float, active: bool) -> dict[str, float]:
        f = self.bias(t) if active else np.zeros(2)
        return {"f_pitch_v": float(f[0]), "f_yaw_v": float(f[1])}


class LossOfEffectiveness(Fault):
    """u_f = rho * u on the faulty actuators, rho in [0, 1]."""

    kind = "loss_of_effectiveness"

    def __init__(self, name: str, *, rho: Iterable[float], **common: Any) -> None:
        super().__init__(name, **common)
        self.rho = _vec2(rho)
        self._gain = np.where(self.mask, self.rho, 1.0)

    def compiled_row(self, r: np.void) -> bool:
        r["kind"], (r["value_p"], r["value_y"]) = _k.LOE, self._gain
        return True

    def _apply(self, t: float, u_f: np.ndarray, *, latch: bool = True) -> None:
        u_f *= self._gain

    def _values(self, t: float, active: bool) -> dict[str, float]:
        g = self._gain if active else np.ones(2)
        return {"rho_pitch": float(g[0]), "rho_yaw": float(g[1])}


class Stuck(Fault):
    """The faulty actuators hold a constant: ``value_v``, or their input latched at onset.

    The latch is taken on the first :meth:`FaultSet.apply` call inside the window and has the
    shape of that call's ``u``, so batched commands latch one value per row.  It is kept
    until :meth:`reset`.
    """

    kind = "stuck"

    def __init__(
        self, name: str, *, value_v: Iterable[float] | None = None, **common: Any
    ) -> None:
        super().__init__(name, **common)
        self.value_v = None if value_v is None else _vec2(value_v)
        self._latched: np.ndarray | None = None

    @property
    def latched(self) -> np.ndarray | None:
        """The latched input (a copy), or None before onset / with ``value_v``."""
        return None if self._latched is None else self._latched.copy()

    def reset(self) -> None:
        self._latched = None

    def compiled_row(self, r: np.void) -> bool:
        r["kind"] = _k.STUCK
        if self.value_v is not None:
            (r["value_p"], r["value_y"]), r["holds_value"] = self.value_v, 1.0
        return True

    def _apply(self, t: float, u_f: np.ndarray, *, latch: bool = True) -> None:
        hold = self.value_v
        if hold is None:
            hold = self._latched
            if hold is None:
                if not latch:  # preview (describe): it would hold its current input
                    return
                hold = self._latched = u_f.copy()
        try:
            np.copyto(u_f, hold, where=self.mask)
        except ValueError as exc:
            raise ValueError(
                f"stuck fault {self.name!r} latched a command of shape {hold.shape} and cannot "
                f"hold it for a command of shape {u_f.shape}; call reset() between runs"
            ) from exc

    def _values(self, t: float, active: bool) -> dict[str, float]:
        hold = self.value_v if self.value_v is not None else self._latched
        if hold is None or hold.shape != (2,):
            return {"hold_pitch_v": math.nan, "hold_yaw_v": math.nan}
        return {"hold_pitch_v": float(hold[0]), "hold_yaw_v": float(hold[1])}


class BiasStep(Fault):
    """u_f = u + bias_v on the faulty actuators."""

    kind = "bias_step"

    def __init__(self, name: str, *, bias_v: Iterable[float], **common: Any) -> None:
        super().__init__(name, **common)
        self.bias_v = _vec2(bias_v)
        self._bias = np.where(self.mask, self.bias_v, 0.0)

    def compiled_row(self, r: np.void) -> bool:
        r["kind"], (r["value_p"], r["value_y"]) = _k.BIAS, self._bias
        return True

    def _apply(self, t: float, u_f: np.ndarray, *, latch: bool = True) -> None:
        u_f += self._bias

    def _values(self, t: float, active: bool) -> dict[str, float]:
        b = self._bias if active else np.zeros(2)
        return {"bias_pitch_v": float(b[0]), "bias_yaw_v": float(b[1])}


class DirectionReversal(Fault):
    """u_f = -u on the faulty actuators (the control direction flips)."""

    kind = "direction_reversal"

    def __init__(self, name: str, **common: Any) -> None:
        super().__init__(name, **common)
        self._gain = np.where(self.mask, -1.0, 1.0)

    def compiled_row(self, r: np.void) -> bool:
        r["kind"], (r["value_p"], r["value_y"]) = _k.REV, self._gain
        return True

    def _apply(self, t: float, u_f: np.ndarray, *, latch: bool = True) -> None:
        u_f *= self._gain


class Dropout(Fault):
    """u_f = 0 on the faulty actuators (exactly 0, even for a non-finite input)."""

    kind = "dropout"

    def compiled_row(self, r: np.void) -> bool:
        r["kind"] = _k.DROP
        return True

    def _apply(self, t: float, u_f: np.ndarray, *, latch: bool = True) -> None:
        np.copyto(u_f, 0.0, where=self.mask)


_CLASSES: dict[str, type[Fault]] = {
    cls.kind: cls
    for cls in (SinusoidalBias, LossOfEffectiveness, Stuck, BiasStep, DirectionReversal, Dropout)
}

#: The valid values of ``faults.<name>.type``.
FAULT_TYPES: tuple[str, ...] = tuple(_CLASSES)


def _as_signal(u: Any) -> np.ndarray:
    """A float copy of ``u``, checked to have shape (..., 2)."""
    u_f = np.array(u, dtype=float)
    if u_f.ndim == 0 or u_f.shape[-1] != 2:
        raise ValueError(f"u: expected shape (..., 2) = [Vp, Vy], got shape {u_f.shape}")
    return u_f


class FaultSet:
    """An ordered set of faults: u_f = f_n(... f_1(u)), sorted by ``(order, name)``."""

    def __init__(self, faults: Iterable[Fault] = ()) -> None:
        ordered = sorted(faults, key=lambda f: (f.order, f.name))
        names = [f.name for f in ordered]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ConfigError(f"fault names must be unique; repeated: {', '.join(dupes)}")
        self.faults: tuple[Fault, ...] = tuple(ordered)
        self.names: tuple[str, ...] = tuple(names)
        # (start, end, fault._apply) in application order: no attribute lookups per call.
        self._plan = tuple((f.start_s, f.end_s, f._apply) for f in self.faults)

    def __len__(self) -> int:
        return len(self.faults)

    def __repr__(self) -> str:
        return f"FaultSet({list(self.faults)!r})"

    def apply(self, t: float, u: np.ndarray) -> np.ndarray:
        """The faulty command u_f for the command ``u`` at time ``t``; ``u`` is untouched.

        Parameters
        ----------
        t : float
            Time [s]; a fault is active for ``start_s <= t < end_s``.
        u : numpy.ndarray, shape (..., 2)
            Voltage command [pitch, yaw] [V].

        Returns
        -------
        numpy.ndarray, shape (..., 2)
            Always a new array [V].
        """
        u_f = _as_signal(u)
        t = float(t)
        for start, end, apply in self._plan:
            if start <= t < end:
                apply(t, u_f)
        return u_f

    def reset(self) -> None:
        """Clear latched state (the values held by ``stuck`` faults), e.g. before a new run."""
        for f in self.faults:
            f.reset()

    def breakpoints(self) -> list[float]:
        """Sorted, distinct, finite start and end times: where u_f may jump."""
        times = {f.start_s for f in self.faults} | {f.end_s for f in self.faults}
        return sorted(x for x in times if math.isfinite(x))

    def onset_index(self, t: np.ndarray) -> int:
        """The first index k with a fault active at ``t[k]`` (``t`` increasing); ``len(t)`` if none."""
        t = np.asarray(t, dtype=float)
        first = t.size
        for f in self.faults:
            k = int(np.searchsorted(t, f.start_s, side="left"))  # the first sample >= start_s
            if k < t.size and t[k] < f.end_s:
                first = min(first, k)
        return first

    def active(self, t: float) -> list[str]:
        """Names of the faults active at ``t``, in application order."""
        return [f.name for f in self.faults if f.is_active(t)]

    def describe(self, t: float, u: np.ndarray) -> list[dict[str, Any]]:
        """Per-fault diagnostics at ``t`` for a single command ``u`` of shape (2,).

        Each entry is ``{"name", "type", "active", "actuators", "values"}``; ``values`` maps
        names to floats: ``start_s``, ``end_s`` (inf if never), the fault's input and output
        ``u_in_pitch_v``, ``u_in_yaw_v``, ``u_out_pitch_v``, ``u_out_yaw_v`` along the chain,
        and the type's own values (``f_*_v``, ``rho_*``, ``hold_*_v``, ``bias_*_v``).
        It does not change any state: a stuck fault that has not latched yet is shown holding
        its current input.
        """
        u_f = _as_signal(u)
        if u_f.shape != (2,):
            raise ValueError(f"u: expected shape (2,) = [Vp, Vy], got shape {u_f.shape}")
        t = float(t)
        out: list[dict[str, Any]] = []
        for f in self.faults:
            u_in = u_f.copy()
            active = f.is_active(t)
            if active:
                f._apply(t, u_f, latch=False)
            values = {
                "start_s": f.start_s,
                "end_s": f.end_s,
                "u_in_pitch_v": float(u_in[0]),
                "u_in_yaw_v": float(u_in[1]),
                "u_out_pitch_v": float(u_f[0]),
                "u_out_yaw_v": float(u_f[1]),
            }
            values.update(f._values(t, active))
            out.append(
                {
                    "name": f.name,
                    "type": f.kind,
                    "active": active,
                    "actuators": list(f.actuators),
                    "values": values,
                }
            )
        return out


# --- configuration -------------------------------------------------------------------------

def _nest(section: str, cfg: Mapping[Any, Any]) -> dict[str, Any]:
    """Turn flat ROS 2 names (``faults.a.type``) into nested dicts; nested input is kept."""
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        path = f"{section}.{key}"
        if isinstance(value, Mapping):
            value = _nest(path, value)
        parts = str(key).split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{path}: conflicts with a value given for a prefix of it")
        _merge(path, node, parts[-1], value)
    return out


def _merge(path: str, node: dict[str, Any], leaf: str, value: Any) -> None:
    if leaf not in node:
        node[leaf] = value
    elif isinstance(node[leaf], dict) and isinstance(value, dict):
        for k, v in value.items():  # a group given partly flat, partly nested
            _merge(f"{path}.{k}", node[leaf], k, v)
    else:
        raise ConfigError(f"{path}: given twice (once flat, once nested)")


def _parse_actuators(key: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(f"{key}: expected a non-empty list of pitch and/or yaw, got {value!r}")
    acts = [as_choice(f"{key}[{i}]", a, ACTUATORS) for i, a in enumerate(value)]
    if len(set(acts)) != len(acts):
        raise ConfigError(f"{key}: expected each of pitch, yaw at most once, got {value!r}")
    return tuple(acts)


def _parse_end(key: str, value: Any) -> float | None:
    return None if value is None else as_float(key, value, allow_inf=True)


def _parse_value_v(key: str, value: Any) -> np.ndarray | None:
    return None if value is None else as_vector(key, value, 2)


#: One fault group ``faults.<name>`` (heli_common.schema): ``type`` selects one of
#: :data:`FAULT_TYPES`; the shared keys, then each type's own (module docstring).
FAULT_SCHEMA = Variants(
    "faults.<name>",
    selector=Param("type", CHOICE, None, "fault type", choices=FAULT_TYPES, required=True),
    common=(
        Param("actuators", STRS, list(ACTUATORS), "the actuators the fault acts on", parser=_parse_actuators,
              accepts_text="a non-empty list of pitch and/or yaw, each at most once"),
        Param("start_s", FLOAT, 0.0, "onset time", unit="s", nonnegative=True),
        Param("end_s", FLOAT, None, "end time; the fault is active for start_s <= t < end_s", unit="s",
              parser=_parse_end, allow_inf=True, note="> start_s", default_text="never (.inf)"),
        Param("order", INT, 0, "faults are applied in increasing (order, name)"),
    ),
    variants={
        "sinusoidal_bias": (
            Param("amplitude_v", FLOATS, [5.0, -5.0], "f_u = amplitude_v cos(frequency_rad_s t + phase_rad), "
                  "eq. (9); per actuator", unit="V", size=2),
            Param("frequency_rad_s", FLOAT, 1.0, "angular frequency of f_u", unit="rad/s", nonnegative=True),
            Param("phase_rad", FLOAT, 0.0, "phase of f_u", unit="rad"),
        ),
        "loss_of_effectiveness": (
            Param("rho", FLOATS, None, "u_f = rho u, per actuator", size=2, low=0.0, high=1.0, required=True),
        ),
        "stuck": (
            Param("value_v", FLOATS, None, "the value held, per actuator", unit="V", size=2, parser=_parse_value_v,
                  accepts_text="2 finite numbers", default_text="the input at onset"),
        ),
        "bias_step": (
            Param("bias_v", FLOATS, None, "u_f = u + bias_v, per actuator", unit="V", size=2, required=True),
        ),
        "direction_reversal": (),
        "dropout": (),
    },
    description="one actuator fault; u_f = u outside start_s <= t < end_s and on the other actuator",
)


def _parse_fault(path: str, name: str, params: Any) -> Fault:
    if not isinstance(params, Mapping):
        raise ConfigError(f"{path}: expected a group of parameters (type, start_s, ...), "
                          f"got {params!r}")
    if "type" not in params:
        raise ConfigError(f"{path}.type: missing; expected one of {', '.join(FAULT_TYPES)}")
    kind = FAULT_SCHEMA.selector.parse(f"{path}.type", params["type"])
    schema = FAULT_SCHEMA.section(kind)
    schema.check_keys(params, path)
    for p in schema.params:
        if p.required and p.name not in params:
            raise ConfigError(f"{path}.{p.name}: missing; required for type {kind}")
    kw = schema.parse(params, path)
    kw.pop("type")
    start = kw.setdefault("start_s", 0.0)
    if kw.get("end_s") is not None and not kw["end_s"] > start:
        raise ConfigError(f"{path}.end_s: expected a number > start_s = {start:g}, got {params['end_s']!r}")
    return _CLASSES[kind](name, **{k: v for k, v in kw.items() if v is not None})


def faultset_from_config(
    cfg: Mapping[str, Any] | None,
    section: str = "fault_injector",
    *,
    extra_keys: Iterable[str] = (),
) -> FaultSet:
    """Build the :class:`FaultSet` described by the fault_injector parameters ``cfg``.

    Parameters
    ----------
    cfg : mapping or None
        The node's parameters, ``{"faults": {<name>: {<key>: value}}}`` (see the module
        docstring for the schema); flat names ``"faults.<name>.<key>"`` work too.
        ``None``, ``{}`` or no ``faults`` gives an empty set.
    section : str
        The prefix of error messages, e.g.
        ``fault_injector.faults.paper_bias.amplitde_v: unknown key ...``.
    extra_keys : iterable of str
        Top-level keys that belong to the caller (the node's other parameters); accepted
        and ignored.

    Returns
    -------
    FaultSet

    Raises
    ------
    ConfigError
        An unknown key or type, a missing required key or a bad value.
    """
    if cfg is None:
        cfg = {}
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{section}: expected a mapping of parameters, got {cfg!r}")
    extra = set(extra_keys)
    nested = _nest(section, {k: v for k, v in cfg.items() if k not in extra})
    check_keys_qualified(section, nested, {"faults", *extra})
    groups = nested.get("faults")
    if groups is None:
        groups = {}
    if not isinstance(groups, Mapping):
        raise ConfigError(
            f"{section}.faults: expected a group of named faults (faults.<name>.<key>), "
            f"got {groups!r}"
        )
    faults = []
    for name, params in groups.items():
        path = f"{section}.faults.{name}"
        if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
            raise ConfigError(
                f"{path}: expected a fault name of letters, digits and _ (not starting with a "
                "digit)"
            )
        faults.append(_parse_fault(path, name, params))
    return FaultSet(faults)
