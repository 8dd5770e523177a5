"""ROS 2 message definitions for MCAP schemas, and message classes for decoding.

An MCAP file with the ``ros2`` profile stores, per message type, a schema with encoding
``ros2msg`` named ``pkg/msg/Type`` whose data is the *full* definition: the type's own
``.msg`` text, then for every type it depends on (recursively, each once) a separator
line of 80 ``=``, a line ``MSG: pkg/Type`` and that type's ``.msg`` text.  This is what
rosbag2's ``LocalMessageDefinitionSource`` writes and what ``mcap_ros2`` and ``rosbags``
parse, so a bag can be decoded without the ROS packages that produced it.

``.msg`` files are looked up as ``<prefix>/share/<pkg>/msg/<Type>.msg`` for every prefix in
``AMENT_PREFIX_PATH`` (a sourced ROS or colcon install) and then ``sys.prefix`` (where the
``ros-jazzy-*`` wheels put them).  This module never imports rclpy.
"""

from __future__ import annotations

import functools
import importlib
import os
import re
import sys
from pathlib import Path

from heli_bag.errors import BagError

__all__ = [
    "DEFINITION_SEPARATOR",
    "MESSAGE_PACKAGES",
    "PRIMITIVE_TYPES",
    "find_msg_file",
    "message_class",
    "message_definition",
    "message_fields",
    "msg_search_prefixes",
    "parse_fields",
    "split_type_name",
]

#: Line between the sections of a full definition (exactly 80 ``=``).
DEFINITION_SEPARATOR = "=" * 80

#: Field types of the ROS 2 IDL that are not messages (so have no ``.msg`` file).
PRIMITIVE_TYPES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string", "wstring",
    }
)

#: The message packages whose generated Python classes :func:`message_class` may import: the
#: ones of the project's topics (heli_2dof.contract.topics), their dependencies, and std_msgs.  A
#: bag's type name is data: it must never choose which Python module is imported (a type
#: ``this/msg/Zen`` would import ``this``, which prints the Zen of Python; any other module
#: on the path would run its import-time code).  Other types are refused with a BagError;
#: ``heli bag recover`` keeps their messages with the schema stored in the file.
MESSAGE_PACKAGES = frozenset({
    "builtin_interfaces", "diagnostic_msgs", "geometry_msgs", "rosgraph_msgs", "sensor_msgs",
    "std_msgs", "trajectory_msgs",
})

#: Longest type name quoted in an error message (a bag may hold any bytes there).
_SHOWN = 80

_NAME = r"[A-Za-z][A-Za-z0-9_]{0,99}"  # at most 100 characters
_FULL_TYPE = re.compile(rf"^({_NAME})/msg/({_NAME})$")
_SHORT_TYPE = re.compile(rf"^({_NAME})/({_NAME})$")


def split_type_name(type_name: str) -> tuple[str, str]:
    """Split ``pkg/msg/Type`` (or ``pkg/Type``) into ``(pkg, Type)``.

    Raises :class:`BagError` for anything else, e.g. ``sensor_msgs.msg.JointState``.
    """
    if isinstance(type_name, str):
        match = _FULL_TYPE.fullmatch(type_name) or _SHORT_TYPE.fullmatch(type_name)
        if match:
            return match.group(1), match.group(2)
    raise BagError(
        f"message type {_shown(type_name)}: expected a name of the form 'pkg/msg/Type', "
        "e.g. 'sensor_msgs/msg/JointState'"
    )


def _shown(value: object) -> str:
    """``repr`` of a name from a file, cut to :data:`_SHOWN` characters."""
    return cut_name(repr(value[: _SHOWN + 1] if isinstance(value, (str, bytes)) else value))


def cut_name(text: object) -> str:
    """``str(text)`` cut to :data:`_SHOWN` characters (names from a file in error messages)."""
    text = str(text[: _SHOWN + 1] if isinstance(text, str) else text)
    return text if len(text) <= _SHOWN else text[: _SHOWN - 3] + "..."


def msg_search_prefixes() -> list[Path]:
    """Install prefixes searched for ``share/<pkg>/msg/*.msg``: AMENT_PREFIX_PATH, sys.prefix."""
    prefixes: list[Path] = []
    for entry in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if entry:
            prefixes.append(Path(entry))
    prefixes.append(Path(sys.prefix))
    unique: list[Path] = []
    for prefix in prefixes:
        if prefix not in unique:
            unique.append(prefix)
    return unique


def find_msg_file(type_name: str) -> Path:
    """Return the ``.msg`` file defining ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``).

    Raises :class:`BagError` naming the type and the prefixes searched if there is none.
    """
    pkg, name = split_type_name(type_name)
    prefixes = msg_search_prefixes()
    for prefix in prefixes:
        candidate = prefix / "share" / pkg / "msg" / f"{name}.msg"
        if candidate.is_file():
            return candidate
    searched = ", ".join(str(p) for p in prefixes)
    raise BagError(
        f"message type '{pkg}/msg/{name}': no {pkg}/msg/{name}.msg under share/ of "
        f"{searched} (is the package installed, or AMENT_PREFIX_PATH set?)"
    )


@functools.lru_cache(maxsize=None)
def _msg_text(pkg: str, name: str) -> str:
    path = find_msg_file(f"{pkg}/msg/{name}")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BagError(f"message type '{pkg}/msg/{name}': cannot read {path}: {exc}") from None


def parse_fields(pkg: str, text: str) -> list[tuple[str, str, int | None]]:
    """Fields of a ``.msg`` text as ``(name, base_type, array)``, constants left out.

    ``base_type`` is a primitive name (bounds such as ``string<=8`` dropped) or a message
    ``pkg/Type`` (unqualified names resolved in ``pkg``, ``Header`` to ``std_msgs/Header``);
    ``array`` is ``None`` for a scalar, ``-1`` for a (bounded or unbounded) sequence and
    ``N`` for a fixed array ``[N]``.
    """
    fields: list[tuple[str, str, int | None]] = []
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split() if not line.lstrip().startswith("#") else []
        if len(tokens) < 2:
            continue
        if "=" in tokens[1] or (len(tokens) > 2 and tokens[2].startswith("=")):
            continue  # a constant: NAME=value
        type_token = tokens[0]
        array: int | None = None
        if "[" in type_token:
            type_token, _, dims = type_token.partition("[")
            dims = dims.rstrip("]")
            array = int(dims) if dims.isdigit() else -1
        base = type_token.split("<=", 1)[0]
        if base not in PRIMITIVE_TYPES:
            if base == "Header":  # legacy spelling, always std_msgs/Header
                base = "std_msgs/Header"
            elif "/" in base:
                base = "/".join(split_type_name(base))
            else:  # unqualified: same package
                base = f"{pkg}/{base}"
        fields.append((tokens[1], base, array))
    return fields


def _field_dependencies(pkg: str, text: str) -> list[tuple[str, str]]:
    """Message types used by the fields of a ``.msg`` text, in order, as ``(pkg, Type)``."""
    deps: list[tuple[str, str]] = []
    for _name, base, _array in parse_fields(pkg, text):
        if base in PRIMITIVE_TYPES:
            continue
        dep = split_type_name(base)
        if dep not in deps:
            deps.append(dep)
    return deps


@functools.lru_cache(maxsize=None)
def message_fields(type_name: str) -> list[tuple[str, str, int | None]]:
    """:func:`parse_fields` of the ``.msg`` file of ``type_name`` (``pkg/msg/Type``)."""
    pkg, name = split_type_name(type_name)
    return parse_fields(pkg, _msg_text(pkg, name))


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` definition of ``type_name`` (``pkg/msg/Type``), as rosbag2 writes it.

    The type's own text comes first, then every dependency (depth first, in field order,
    each once) as ``'=' * 80``, ``MSG: pkg/Type`` and its text.  Raises :class:`BagError`
    naming the type when it or one of its dependencies has no ``.msg`` file.
    """
    pkg, name = split_type_name(type_name)
    root = (pkg, name)
    sections = [_msg_text(pkg, name).rstrip("\n")]
    seen = {root}
    stack = list(reversed(_field_dependencies(pkg, _msg_text(pkg, name))))
    while stack:
        dep = stack.pop()
        if dep in seen:
            continue
        seen.add(dep)
        try:
            text = _msg_text(*dep)
        except BagError as exc:
            raise BagError(f"message type {type_name!r} depends on: {exc}") from None
        sections.append(f"{DEFINITION_SEPARATOR}\nMSG: {dep[0]}/{dep[1]}\n{text.rstrip(chr(10))}")
        stack.extend(reversed(_field_dependencies(dep[0], text)))
    return "\n".join(sections) + "\n"


@functools.lru_cache(maxsize=None)
def message_class(type_name: str) -> type:
    """The generated Python class of ``pkg/msg/Type``, e.g. ``sensor_msgs.msg.JointState``.

    Only packages of :data:`MESSAGE_PACKAGES` are imported.  Raises :class:`BagError` for a
    type of another package, or if the package or the type cannot be imported.
    """
    pkg, name = split_type_name(type_name)
    if pkg not in MESSAGE_PACKAGES:
        raise BagError(
            f"unknown message type '{pkg}/msg/{name}': only types of the packages "
            f"{', '.join(sorted(MESSAGE_PACKAGES))} are decoded"
        )
    try:
        module = importlib.import_module(f"{pkg}.msg")
    except ImportError as exc:
        raise BagError(
            f"unknown message type '{pkg}/msg/{name}': cannot import {pkg}.msg ({exc})"
        ) from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise BagError(f"unknown message type '{pkg}/msg/{name}': {pkg}.msg has no {name}")
    return cls
