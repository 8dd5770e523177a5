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

    @staticmethod
    def fields_of(type_name: str, stack: tuple[str, ...]) -> list[tuple[str, str, int | None]]:
        """The fields of ``type_name``; empty: ROS adds 'uint8 structure_needs_at_least_one_member'."""
        if type_name in stack:
            raise _Unsupported(f"recursive type {type_name}")
        return message_fields(type_name)

    def message(self, type_name: str, depth: int, stack: tuple[str, ...]) -> None:
        fields = self.fields_of(type_name, stack)
        if not fields:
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


_PACK = {"bool": "?", "byte": "B", "char": "B", "int8": "b", "uint8": "B", "int16": "h", "uint16": "H",
         "int32": "i", "uint32": "I", "float32": "f", "int64": "q", "uint64": "Q", "float64": "d"}


class _Writer(_Emitter):
    """Source of a serialiser: the same walk as :class:`_Emitter`, writing instead of reading."""

    def align(self, depth: int, size: int) -> None:
        if size > 1:  # the payload after the 4-byte encapsulation header is the alignment origin
            self.emit(depth, f"out += Z[:-(len(out) - 4) % {size}]")

    def message(self, type_name: str, value: str, depth: int, stack: tuple[str, ...]) -> None:  # type: ignore[override]
        fields = self.fields_of(type_name, stack)
        if not fields:
            self.emit(depth, "out += b'\\x00'")
            return
        for name, base, array in fields:
            v = self.var()
            self.emit(depth, f"{v} = {value}.{name}")
            self.field(base, array, v, depth, (*stack, type_name))

    def element(self, base: str, value: str, depth: int, stack: tuple[str, ...]) -> None:
        if base == "wstring":
            raise _Unsupported("wstring")
        if base == "string":
            b = self.var()
            self.align(depth, 4)
            self.emit(depth, f"{b} = {value}.encode('utf-8')")
            self.emit(depth, f"out += U32(len({b}) + 1); out += {b}; out += b'\\x00'")
        elif base in ("byte", "char", "uint8"):  # rclpy: byte is bytes, char a str, uint8 an int
            self.emit(depth, f"out += {value} if {value}.__class__ is bytes else "
                             f"B(ord({value}) if {value}.__class__ is str else {value})")
        elif base in _SIZES:
            self.align(depth, _SIZES[base])
            self.emit(depth, f"out += pack('<{_PACK[base]}', {value})")
        else:
            self.message(_full(base), value, depth, stack)

    def field(self, base: str, array: int | None, value: str, depth: int, stack: tuple[str, ...]) -> None:
        if array is None:
            self.element(base, value, depth, stack)
            return
        n = self.var()
        self.emit(depth, f"{n} = len({value})")
        if array == -1:  # sequence: uint32 count, then the elements
            self.align(depth, 4)
            self.emit(depth, f"out += U32({n})")
        else:
            self.emit(depth, f"if {n} != {array}: raise ValueError('expected {array} elements, got %d' % {n})")
        if base in _SIZES:
            size = _SIZES[base]
            self.emit(depth, f"if {n}:")
            self.align(depth + 1, size)
            self.emit(depth + 1, f"out += packed({value}, {n}, '{_PACK[base]}')")
        else:
            e = self.var()
            self.emit(depth, f"for {e} in {value}:")
            self.element(base, e, depth + 1, stack)


def _packed(value, n: int, code: str) -> bytes:
    """``n`` elements of a primitive sequence or array, little-endian."""
    if code == "B" and isinstance(value, (bytes, bytearray)):
        return bytes(value)
    if isinstance(value, (list, tuple)):
        if code == "B" and value and isinstance(value[0], bytes):  # byte[]: a list of 1-byte bytes
            return b"".join(value)
        if code == "B" and value and isinstance(value[0], str):  # char[]: a list of 1-character str
            return bytes(ord(c) for c in value)
        return struct.pack(f"<{n}{code}", *value)
    import numpy as np

    return np.ascontiguousarray(value, dtype=np.dtype(code).newbyteorder("<")).tobytes()


@functools.lru_cache(maxsize=None)
def cdr_serializer(type_name: str) -> Callable[[object], bytes] | None:
    """A function ``f(msg) -> bytes``: the CDR (XCDR1, little-endian, as rmw_fastrtps) of a
    message object of ``type_name``, padding zeroed, without rclpy.

    The bytes equal ``rclpy.serialization.serialize_message`` trimmed to the message's
    length with its padding zeroed (test_bag).  ``None`` for types the walk does not handle
    (``wstring``)."""
    writer = _Writer()
    try:
        writer.message(type_name, "msg", 1, ())
    except _Unsupported:
        return None
    body = "\n".join(writer.lines)
    source = f"def serialize(msg, out, Z, U32, B, pack, packed):\n{body}\n"
    namespace: dict[str, object] = {}
    exec(compile(source, f"<cdr serializer of {type_name}>", "exec"), namespace)  # noqa: S102
    walker = namespace["serialize"]
    zeros, u32, byte = bytes(8), struct.Struct("<I").pack, struct.Struct("<B").pack

    def serialize(msg: object) -> bytes:
        out = bytearray(b"\x00\x01\x00\x00")
        walker(msg, out, zeros, u32, byte, struct.pack, _packed)  # type: ignore[operator]
        return bytes(out)

    serialize.source = source  # type: ignore[attr-defined]
    return serialize
