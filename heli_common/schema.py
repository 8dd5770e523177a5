"""Declarative parameter schemas: each parameter is defined once, everything else is generated.

A :class:`Param` states a parameter's name, kind (its type and shape), default, accepted
range, unit, whether it may change at run time, and what it means.  From that one
definition come:

* the parsing and validation of a config value (:meth:`Param.parse`), through the helpers of
  :mod:`heli_common.validate`, so every bad value gets the project's one message format,
  ``section.key: expected <what>, got <value>``;
* the words for what is accepted (:meth:`Param.accepts`), used in the ROS
  ``ParameterDescriptor.additional_constraints`` and in ``docs/parameters.md``;
* the ROS parameter type and scalar range (read by :mod:`heli_2dof.ros.nodes.parameters`).

Where the schemas live.  This module is the engine only; it imports nothing but the
foundation, so the numerical core uses it without rclpy.  Each section's schema sits next to
the maths that reads it:

* ``plant_sim``: :data:`heli_sim.plant.PLANT_SCHEMA`;
* ``adaptive_controller``: :data:`heli_controller.adaptive.ADAPTIVE_SCHEMA`;
* ``lqr_controller``: :data:`heli_controller.lqr.LQR_SCHEMA`;
* ``reference``: :data:`heli_reference.references.REFERENCE_SCHEMA`, a :class:`Variants`
  (one parameter set per reference ``type``);
* ``fault_injector``: :data:`heli_faults.faults.FAULT_SCHEMA`, a :class:`Variants` for each
  nested fault group ``faults.<name>``.

:mod:`heli_2dof.contract.params` adds to each the keys that only the node reads (timing, safety,
lifecycle, the recorder's bag) and generates ``docs/parameters.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from heli_common.errors import ConfigError
from heli_common.validate import (
    as_bool,
    as_choice,
    as_float,
    as_int,
    as_str,
    as_vector,
    check_keys,
    check_keys_qualified,
    describe_numbers,
)

# Kinds of parameter (type and shape).
FLOAT, INT, BOOL, STR, CHOICE = "float", "int", "bool", "str", "choice"
FLOATS, INTS, STRS = "floats", "ints", "strs"
#: A value whose shape depends on another parameter (validated by its ``parser``).
ANY = "any"
KINDS = (FLOAT, INT, BOOL, STR, CHOICE, FLOATS, INTS, STRS, ANY)

Parser = Callable[[str, Any], Any]


def _num(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class Param:
    """One parameter.  See the module docstring for what is generated from it.

    ``size`` is the length of a list kind (``None``: any length >= ``min_len``).
    ``positive``, ``nonnegative``, ``nonzero``, ``low``, ``high`` and ``allow_inf`` constrain
    numbers (of a list kind: every entry).  ``parser(key, value)`` replaces the generic
    parsing for values the kind cannot state (its ``accepts`` text says what it accepts);
    ``note`` adds a condition checked by the owner across keys (e.g. ``< period_s / 2``).
    ``default_text`` documents a default that is not a fixed value (``None`` default).
    """

    name: str
    kind: str
    default: Any
    description: str
    unit: str = ""
    size: int | None = None
    positive: bool = False
    nonnegative: bool = False
    nonzero: bool = False
    low: float | None = None
    high: float | None = None
    allow_inf: bool = False
    min_len: int = 1
    choices: tuple[str, ...] = ()
    tunable: bool = False
    required: bool = False
    note: str = ""
    parser: Parser | None = None
    accepts_text: str = ""
    default_text: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"parameter {self.name}: unknown kind {self.kind!r}")
        if self.kind == ANY and self.parser is None:
            raise ValueError(f"parameter {self.name}: kind 'any' needs a parser")

    # -- validation ----------------------------------------------------------------------
    def _numbers(self) -> dict[str, Any]:
        return dict(positive=self.positive, nonnegative=self.nonnegative, nonzero=self.nonzero,
                    low=self.low, high=self.high, allow_inf=self.allow_inf)

    def parse(self, key: str, value: Any) -> Any:
        """``value`` checked and cleaned (float, int, bool, str, float array, list), or
        :class:`ConfigError` ``key: expected ..., got ...``."""
        if self.parser is not None:
            return self.parser(key, value)
        k = self.kind
        if k == FLOAT:
            return as_float(key, value, **self._numbers())
        if k == INT:
            return as_int(key, value, low=self.low, high=self.high)
        if k == BOOL:
            return as_bool(key, value)
        if k == STR:
            return as_str(key, value)
        if k == CHOICE:
            return as_choice(key, value, self.choices)
        if k == FLOATS:
            return as_vector(key, value, self.size, min_len=self.min_len, **self._numbers())
        if k == INTS:
            if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, np.ndarray)):
                raise ConfigError(f"{key}: expected {self.accepts()}, got {value!r}")
            return [as_int(key, v, low=self.low, high=self.high) for v in value]
        if k == STRS:
            if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
                raise ConfigError(f"{key}: expected {self.accepts()}, got {value!r}")
            return [as_str(key, v) for v in value]
        raise AssertionError(k)  # pragma: no cover - ANY always has a parser

    # -- words ---------------------------------------------------------------------------
    def _bounds(self) -> str:
        lo = "0" if (self.positive or self.nonnegative) and self.low is None else (
            None if self.low is None else _num(self.low))
        lo_open = self.positive and self.low is None
        hi = None if self.high is None else _num(self.high)
        if lo is not None and hi is not None:
            return f" in {'(' if lo_open else '['}{lo}, {hi}]"
        if lo is not None:
            return f" {'>' if lo_open else '>='} {lo}"
        if hi is not None:
            return f" <= {hi}"
        return " (nonzero)" if self.nonzero else ""

    def accepts(self) -> str:
        """What is accepted, in words: ``2 positive finite numbers``, ``a number in (0, 1e5]``."""
        if self.accepts_text:
            text = self.accepts_text
        elif self.kind == FLOAT:
            text = ("a number" if self.allow_inf else "a finite number") + self._bounds()
        elif self.kind == INT:
            text = "an integer" + self._bounds()
        elif self.kind == BOOL:
            text = "true or false"
        elif self.kind == STR:
            text = "a string"
        elif self.kind == CHOICE:
            text = "one of " + ", ".join(self.choices)
        elif self.kind == FLOATS:
            text = describe_numbers(self.size, self.positive, self.nonnegative, self.nonzero, self.low, self.high)
        elif self.kind == INTS:
            text = "a list of integers" + self._bounds()
        elif self.kind == STRS:
            text = "a list of strings"
        else:  # pragma: no cover - ANY always has accepts_text
            text = "see the description"
        return f"{text}; {self.note}" if self.note else text

    def default_doc(self) -> str:
        """The default as documented (``default_text`` where it is not a fixed value)."""
        if self.default_text:
            return self.default_text
        if self.required:
            return "(required)"
        return format_value(self.default)

    def shape(self) -> str:
        """``scalar``, ``[2]``, ``[n]`` (any length) or ``scalar or [n]`` for kind any."""
        if self.kind in (FLOATS, INTS, STRS):
            return f"[{self.size}]" if self.size is not None else "[n]"
        return "scalar or [n]" if self.kind == ANY else "scalar"

    def type_name(self) -> str:
        """The type as documented: ``double``, ``double[]``, ``string``, ..."""
        return {FLOAT: "double", INT: "integer", BOOL: "bool", STR: "string", CHOICE: "string",
                FLOATS: "double[]", INTS: "integer[]", STRS: "string[]", ANY: "double or double[]"}[self.kind]

    def plain(self, parsed: Any) -> Any:
        """A parsed value as a plain value of the parameter's type (lists, Python floats)."""
        if parsed is None:
            return None
        if self.kind == FLOAT:
            return float(parsed)
        if self.kind == FLOATS:
            return [float(x) for x in parsed]
        if self.kind == INTS:
            return [int(x) for x in parsed]
        if self.kind == STRS:
            return [str(x) for x in parsed]
        if self.kind == ANY:
            return [float(x) for x in parsed] if np.ndim(parsed) else float(parsed)
        return parsed


def format_value(value: Any) -> str:
    """A default as YAML would show it (``[1.0, 1.0]``, ``true``, ``''``, ``.inf``)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return repr(value) if value == "" else value
    if isinstance(value, float) and math.isinf(value):
        return ".inf" if value > 0 else "-.inf"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    return repr(value)


@dataclass(frozen=True)
class Section:
    """The parameters of one config section (or of one variant of a :class:`Variants`).

    ``qualified_unknown`` chooses the wording of an unknown key: ``section.key: unknown key``
    (True) or ``section: unknown key 'key'`` (False, the older sections' wording).
    """

    name: str
    params: tuple[Param, ...]
    description: str = ""
    qualified_unknown: bool = False
    by_name: dict[str, Param] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        if len(set(names)) != len(names):
            raise ValueError(f"section {self.name}: repeated parameter names")
        object.__setattr__(self, "by_name", {p.name: p for p in self.params})

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.by_name)

    def __getitem__(self, name: str) -> Param:
        return self.by_name[name]

    def __contains__(self, name: object) -> bool:
        return name in self.by_name

    def check_keys(self, cfg: Mapping[str, Any], section: str | None = None, extra_keys: Iterable[str] = ()) -> None:
        """Reject a key of ``cfg`` that is neither a parameter nor in ``extra_keys``."""
        allowed = (*self.keys, *extra_keys)
        (check_keys_qualified if self.qualified_unknown else check_keys)(section or self.name, cfg, allowed)

    def value(self, cfg: Mapping[str, Any], name: str, section: str | None = None) -> Any:
        """``cfg[name]`` parsed, or the parsed default when it is absent."""
        p = self.by_name[name]
        return p.parse(f"{section or self.name}.{name}", cfg[name] if name in cfg else p.default)

    def parse(self, cfg: Mapping[str, Any], section: str | None = None, *, extra_keys: Iterable[str] = (),
              defaults: bool = False) -> dict[str, Any]:
        """Check the keys and parse every given value (and, with ``defaults``, the defaults of
        the absent ones whose default is not ``None``), in the schema's order."""
        self.check_keys(cfg, section, extra_keys)
        out = {}
        for p in self.params:
            if p.name in cfg:
                out[p.name] = self.value(cfg, p.name, section)
            elif defaults and p.default is not None:
                out[p.name] = self.value(cfg, p.name, section)
        return out


@dataclass(frozen=True)
class Variants:
    """A section whose parameters depend on a selector (``type``): shared ones plus each
    variant's own.  A key shared by several variants may have a different default in each.
    """

    name: str
    selector: Param
    common: tuple[Param, ...]
    variants: dict[str, tuple[Param, ...]]
    description: str = ""

    def section(self, kind: str) -> Section:
        """The parameters of variant ``kind``: the selector, the shared ones, its own."""
        return Section(self.name, (self.selector, *self.common, *self.variants[kind]), qualified_unknown=True)

    def keys_for(self, kind: str) -> tuple[str, ...]:
        return self.section(kind).keys

    def union(self) -> tuple[Param, ...]:
        """Every parameter of every variant once, the first variant's definition winning."""
        seen: dict[str, Param] = {}
        for p in (self.selector, *self.common, *(q for ps in self.variants.values() for q in ps)):
            seen.setdefault(p.name, p)
        return tuple(seen.values())

    def param(self, name: str) -> Param | None:
        """The first definition of ``name`` (as :meth:`union`), or None."""
        return next((p for p in self.union() if p.name == name), None)
