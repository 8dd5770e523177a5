"""Validation helpers shared by every config section and node parameter.

Each helper either returns a clean value or raises :class:`ConfigError` whose message names
the key, the value found and what was expected, for example::

    adaptive_controller.k1: expected 2 positive finite numbers, got [25, -1]
"""

from __future__ import annotations

import array
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from heli_common.errors import ConfigError


#: Longest value shown in a message; longer ones are cut to 77 characters and "...".
_FMT_LIMIT = 80


def short_repr(value: Any) -> str:
    """``repr(value)``, cut to :data:`_FMT_LIMIT` characters: how every message shows a value.

    Only a bounded prefix of the repr is ever built (:func:`_bounded_repr`), so a value with
    millions of entries, or a deeply nested or self-referencing one, is formatted in
    microseconds; a value whose repr fits is shown exactly as ``repr`` shows it."""
    text = _bounded_repr(value, _FMT_LIMIT + 1)
    return text if len(text) <= _FMT_LIMIT else text[:_FMT_LIMIT - 3] + "..."


_fmt = short_repr


def _bounded_repr(value: Any, budget: int) -> str:
    """``repr(value)`` if it is at most ``budget`` characters, else a string longer than
    ``budget`` that starts like it (built in time proportional to ``budget``)."""
    if budget <= 0:
        return "."  # the caller has gone over its budget already; any character will do
    if isinstance(value, bool) or value is None or isinstance(value, (float, np.floating)):
        return repr(value)
    if isinstance(value, (int, np.integer)):
        bits = int(value).bit_length()
        return repr(value) if bits <= 4 * budget else f"<an integer of {bits} bits>"
    if isinstance(value, (str, bytes)):
        return repr(value[: budget + 2])  # the quotes and the first characters
    if isinstance(value, (list, tuple, dict)):
        if isinstance(value, dict):
            opening, closing, items = "{", "}", value.items()
        elif isinstance(value, list):
            opening, closing, items = "[", "]", value
        else:
            opening, closing, items = "(", ",)" if len(value) == 1 else ")", value
        parts, used = [opening], 1
        for k, item in enumerate(items):
            if k:
                parts.append(", ")
                used += 2
            if isinstance(value, dict):
                key = _bounded_repr(item[0], budget - used)
                parts.append(key + ": ")
                used += len(key) + 2
                item = item[1]
            text = _bounded_repr(item, budget - used)
            parts.append(text)
            used += len(text)
            if used > budget:
                return "".join(parts)
        parts.append(closing)
        return "".join(parts)
    if isinstance(value, array.array):
        if not len(value):
            return repr(value)
        head = f"array({value.typecode!r}, "
        return head + _bounded_repr(value[:budget].tolist(), budget - len(head)) + (")" if len(value) <= budget else "")
    return repr(value)  # numpy arrays summarise themselves; other objects are small


def check_keys(section: str, given: Mapping[str, Any], allowed: Iterable[str]) -> None:
    """Reject keys of ``given`` that are not in ``allowed``, naming the valid ones."""
    allowed = sorted(set(allowed))
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{section}: unknown key {unknown[0]!r}; valid keys are: {', '.join(allowed)}"
        )


def check_keys_qualified(section: str, given: Mapping[Any, Any], allowed: Iterable[str]) -> None:
    """Like :func:`check_keys`, but the message starts with the full ``section.<key>`` name."""
    allowed = set(allowed)
    unknown = sorted((k for k in given if k not in allowed), key=str)
    if unknown:
        check_keys(f"{section}.{unknown[0]}", {unknown[0]: None}, allowed)


def as_float(
    key: str,
    value: Any,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    nonzero: bool = False,
    low: float | None = None,
    high: float | None = None,
    allow_inf: bool = False,
) -> float:
    """Return ``value`` as a finite float, checking sign and range constraints."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f"{key}: expected a number, got {_fmt(value)}")
    x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ConfigError(f"{key}: expected a finite number, got {_fmt(value)}")
    _check_range(key, x, value, positive, nonnegative, nonzero, low, high)
    return x


def _check_range(key, x, shown, positive, nonnegative, nonzero, low, high) -> None:
    if positive and not x > 0:
        raise ConfigError(f"{key}: expected a positive number (> 0), got {_fmt(shown)}")
    if nonnegative and not x >= 0:
        raise ConfigError(f"{key}: expected a non-negative number (>= 0), got {_fmt(shown)}")
    if nonzero and x == 0:
        raise ConfigError(f"{key}: expected a nonzero number, got {_fmt(shown)}")
    if low is not None and x < low or high is not None and x > high:
        raise ConfigError(f"{key}: expected a number {_interval(low, high, positive, nonnegative)}, got {_fmt(shown)}")


def _interval(low, high, positive=False, nonnegative=False) -> str:
    """``in [low, high]``, ``in (0, high]`` (positive), ``<= high``, ``>= low``."""
    if low is None and (positive or nonnegative):
        low, opening = 0, "(" if positive else "["
    else:
        opening = "["
    if low is None:
        return f"<= {high}"
    if high is None:
        return f">= {low}"
    return f"in {opening}{low}, {high}]"


def as_int(key: str, value: Any, *, low: int | None = None, high: int | None = None) -> int:
    """Return ``value`` as an int in [low, high]."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{key}: expected an integer, got {_fmt(value)}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ConfigError(f"{key}: expected an integer {_interval(low, high)}, got {_fmt(value)}")
    return int(value)


def as_bool(key: str, value: Any) -> bool:
    """Return ``value`` if it is a bool (YAML true/false), else raise."""
    if not isinstance(value, bool):
        raise ConfigError(f"{key}: expected true or false, got {_fmt(value)}")
    return value


def as_str(key: str, value: Any) -> str:
    """Return ``value`` if it is a string."""
    if not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string, got {_fmt(value)}")
    return value


def as_choice(key: str, value: Any, choices: Iterable[str]) -> str:
    """Return ``value`` if it is one of ``choices``."""
    choices = list(choices)
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(f"{key}: expected one of {', '.join(choices)}, got {_fmt(value)}")
    return value


def as_vector(
    key: str,
    value: Any,
    n: int | None = None,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    nonzero: bool = False,
    low: float | None = None,
    high: float | None = None,
    allow_inf: bool = False,
    min_len: int = 1,
) -> np.ndarray:
    """Return ``value`` as a float vector of length ``n`` (any length >= min_len if None).

    A scalar is accepted only when ``n == 1``; lists must have exactly ``n`` entries.
    """
    what = _describe(n, positive, nonnegative, nonzero, low, high)
    if isinstance(value, (str, bytes, bool)) or not isinstance(value, (list, tuple, np.ndarray, array.array)):
        raise ConfigError(f"{key}: expected {what}, got {_fmt(value)}")
    size = len(value)  # before any conversion: a huge list is refused at once
    if (n is not None and size != n) or size < min_len:
        raise ConfigError(f"{key}: expected {what}, got {size} value(s): {_fmt(value)}")
    items = list(value)
    out = np.empty(len(items))
    for i, item in enumerate(items):
        if isinstance(item, bool) or not isinstance(item, (int, float, np.floating, np.integer)):
            raise ConfigError(f"{key}: expected {what}, got {_fmt(value)}")
        x = float(item)
        if math.isnan(x) or (math.isinf(x) and not allow_inf):
            raise ConfigError(f"{key}: expected {what}, got non-finite entry in {_fmt(value)}")
        try:
            _check_range(f"{key}[{i}]", x, item, positive, nonnegative, nonzero, low, high)
        except ConfigError as exc:
            raise ConfigError(f"{key}: expected {what}, got {_fmt(value)}") from exc
        out[i] = x
    return out


def describe_numbers(n, positive=False, nonnegative=False, nonzero=False, low=None, high=None) -> str:
    """What :func:`as_vector` accepts, in words: ``2 positive finite numbers``."""
    return _describe(n, positive, nonnegative, nonzero, low, high)


def _describe(n, positive, nonnegative, nonzero, low, high) -> str:
    count = f"{n} " if n is not None else "a list of "
    adj = "positive " if positive else "non-negative " if nonnegative else "nonzero " if nonzero else ""
    rng = f" in [{low}, {high}]" if low is not None or high is not None else ""
    return f"{count}{adj}finite numbers{rng}"


def _path_limit(name: str, fallback: int) -> int:
    try:
        return os.pathconf("/", name)
    except (OSError, ValueError):  # pragma: no cover - not POSIX
        return fallback


#: Longest path the OS takes, in bytes with its terminating NUL (Linux: 4096), and the longest
#: component of one (Linux: 255).
PATH_MAX = _path_limit("PC_PATH_MAX", 4096)
NAME_MAX = _path_limit("PC_NAME_MAX", 255)


def checked_path(key: str, value: Any) -> Path:
    """``value`` as a :class:`~pathlib.Path` that the OS can take, or :class:`ConfigError`
    naming ``key`` and the limit: a non-empty string without NUL byte, under
    :data:`PATH_MAX` bytes once made absolute, no component over :data:`NAME_MAX` bytes.
    Nothing on disk is touched (where it must exist or be writable, the caller checks)."""
    if not isinstance(value, (str, os.PathLike)) or not os.fspath(value):
        raise ConfigError(f"{key}: expected a path, got {short_repr(value)}")
    text = os.fspath(value)
    raw = os.fsencode(text)
    if b"\0" in raw:
        raise ConfigError(f"{key}: expected a path without NUL byte, got {short_repr(text)}")
    full = len(os.fsencode(os.path.abspath(text)))
    if full >= PATH_MAX:
        raise ConfigError(f"{key}: the path is {full} bytes long once absolute; expected fewer than {PATH_MAX} "
                          f"(PATH_MAX), got {short_repr(text)}")
    longest = max(raw.split(b"/"), key=len)
    if len(longest) > NAME_MAX:
        raise ConfigError(f"{key}: a component of the path is {len(longest)} bytes long; expected at most "
                          f"{NAME_MAX} (NAME_MAX), got {short_repr(text)}")
    return Path(text)
