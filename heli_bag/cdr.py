"""Exact length of a CDR-encoded ROS 2 message, to drop the junk rclpy appends.

``rclpy.serialization.serialize_message`` (rmw_fastrtps, Jazzy) returns a buffer whose
length is Fast-CDR's *estimated* size, not the number of bytes written.  The estimate
counts alignment padding for empty sequences (4 bytes for each empty ``float64[]``), so
e.g. a JointState without efforts carries 4 trailing bytes of uninitialised memory.
Subscribers over DDS never see them, but in a bag they leak process memory, make runs
non-reproducible and make the ``rosbags`` reader reject the message ("CDR message size
mismatch": it allows at most 3 bytes of final padding).

:func:`cdr_length_function` builds, from the ``.msg`` definitions, a small generated
function that walks the CDR bytes (XCDR1, the ROS 2 default: each primitive aligned to its
size relative to the payload after the 4-byte encapsulation header; strings and sequences
prefixed by a ``uint32`` length) and returns where the message really ends.  It reads only
length prefixes, so it costs a few microseconds per message.  Types the walker does not
handle (``wstring``) get ``None``: their bytes are stored untouched.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable

from heli_bag.schema import message_fields

__all__ = ["cdr_length_function", "cdr_padding_function", "trim_cdr"]

_SIZES = {
    "bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
    "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8,
}
_U32 = {1: struct.Struct("<I").unpack_from, 0: struct.Struct(">I").unpack_from}


class _Unsupported(Exception):
    pass


def _align(size: int) -> str:
    return f"pos = (pos + {size - 1}) & -{size}" if size > 1 else ""


class _Emitter:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.counter = 0

    def emit(self, depth: int, line: str) -> None:
        if line:
            self.lines.append("    " * depth + line)

    def var(self) -> str:
        self.counter += 1
        return f"n{self.counter}"

    def message(self, type_name: str, depth: int, stack: tuple[str, ...]) -> None:
        if type_name in stack:
            raise _Unsupported(f"recursive type {type_name}")
        fields = message_fields(type_name)
        if not fields:  # ROS adds 'uint8 structure_needs_at_least_one_member'
            self.emit(depth, "pos += 1")
            return
        for _name, base, array in fields:
            self.field(base, array, depth, (*stack, type_name))

    def element(self, base: str, depth: int, stack: tuple[str, ...]) -> None:
        if base == "wstring":
            raise _Unsupported("wstring")
        if base == "string":
            n = self.var()
            self.emit(depth, _align(4))
            self.emit(depth, f"{n} = u32(buf, pos + 4)[0]")
            self.emit(depth, f"pos += 4 + {n}")
        elif base in _SIZES:
            self.emit(depth, _align(_SIZES[base]))
            self.emit(depth, f"pos += {_SIZES[base]}")
        else:
            self.message(_full(base), depth, stack)

    def field(self, base: str, array: int | None, depth: int, stack: tuple[str, ...]) -> None:
        if array is None:
            self.element(base, depth, stack)
            return
        if array == -1:  # sequence: uint32 count, then the elements
            n = self.var()
            self.emit(depth, _align(4))
            self.emit(depth, f"{n} = u32(buf, pos + 4)[0]")
            self.emit(depth, "pos += 4")
            count = n
        else:
            count = str(array)
        if base in _SIZES:
            size = _SIZES[base]
            self.emit(depth, f"if {count}:")
            self.emit(depth + 1, _align(size) or "pass")
            self.emit(depth + 1, f"pos += {size} * {count}")
        else:
            self.emit(depth, f"for _ in range({count}):")
            before = len(self.lines)
            self.element(base, depth + 1, stack)
            if len(self.lines) == before:
                self.emit(depth + 1, "pass")


def _full(base: str) -> str:
    pkg, _, name = base.partition("/")
    return f"{pkg}/msg/{name}"


@functools.lru_cache(maxsize=None)
def cdr_length_function(type_name: str) -> Callable[[bytes], int] | None:
    """A function ``f(data) -> int``: the true length of CDR ``data`` of ``type_name``.

    Returns ``None`` for types it cannot walk.  ``f`` raises ``struct.error`` if ``data``
    is shorter than its length prefixes claim.
    """
    emitter = _Emitter()
    try:
        emitter.message(type_name, 1, ())
    except _Unsupported:
        return None
    body = "\n".join(emitter.lines) or "    pass"
    # pos counts from the start of the payload (alignment origin); the payload starts at 4.
    source = f"def length(buf, u32):\n    pos = 0\n{body}\n    return pos + 4\n"
    namespace: dict[str, object] = {}
    exec(compile(source, f"<cdr length of {type_name}>", "exec"), namespace)  # noqa: S102
    walker = namespace["length"]

    def length(data: bytes) -> int:
        return walker(data, _U32[data[1] & 1])  # type: ignore[operator]

    length.source = source  # type: ignore[attr-defined]
    return length


@functools.lru_cache(maxsize=None)
def cdr_padding_function(type_name: str) -> Callable[[bytes], list[tuple[int, int]]] | None:
    """A function ``f(data) -> [(start, end), ...]``: the alignment padding of CDR ``data``.

    Offsets are into ``data`` (the 4-byte encapsulation header included).  rclpy leaves
    padding bytes uninitialised; :class:`heli_bag.template.CdrTemplate` zeroes them so that
    bags are reproducible.  ``None`` for types :func:`cdr_length_function` cannot walk.
    """
    length = cdr_length_function(type_name)
    if length is None:
        return None
    lines = []
    for line in length.source.splitlines():  # type: ignore[attr-defined]
        body = line.lstrip()
        if body.startswith("pos = (pos + "):
            indent = line[: len(line) - len(body)]
            line = f"{indent}_p = pos; {body}; pads.append((_p + 4, pos + 4))"
        lines.append(line)
    source = "\n".join(lines).replace("def length(buf, u32):", "def padding(buf, u32, pads):")
    namespace: dict[str, object] = {}
    exec(compile(source, f"<cdr padding of {type_name}>", "exec"), namespace)  # noqa: S102
    walker = namespace["padding"]

    def padding(data: bytes) -> list[tuple[int, int]]:
        pads: list[tuple[int, int]] = []
        walker(data, _U32[data[1] & 1], pads)  # type: ignore[operator]
        return [(a, b) for a, b in pads if b > a]

    return padding


def trim_cdr(length: Callable[[bytes], int] | None, data: bytes) -> bytes:
    """``data`` without bytes after the end of the message (unchanged if it cannot tell)."""
    if length is None:
        return data
    try:
        end = length(data)
    except (struct.error, IndexError):
        return data
    return data[:end] if end < len(data) else data
