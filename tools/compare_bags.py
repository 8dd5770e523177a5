"""Compare two bags message by message, decoded: topics, log and publish times, every field
(floats by their bits).

    .venv/bin/python tools/compare_bags.py A.mcap B.mcap     # exit 0 if equal, 1 if not

Why not ``cmp``: two runs of the same ``heli sim`` command give .mcap files whose bytes
differ, because the CDR serializer leaves the alignment padding between fields (e.g. after
an empty ``header.frame_id``) uninitialised.  The padding carries no data, so "the same bag"
means the same decoded messages, which is what this compares.
"""

from __future__ import annotations

import argparse
import struct
import sys

from mcap.reader import make_reader
from rclpy.serialization import deserialize_message

from heli_bag.schema import message_class


def canonical(x):
    """A message as nested tuples; floats as their 8 bytes, so -0.0 != 0.0 and NaNs compare."""
    if hasattr(x, "get_fields_and_field_types"):
        return tuple((k, canonical(getattr(x, k))) for k in x.get_fields_and_field_types())
    if isinstance(x, float):
        return struct.pack("<d", x)
    if hasattr(x, "tolist"):
        x = x.tolist()
    if isinstance(x, (list, tuple)):
        return tuple(canonical(v) for v in x)
    return x


def messages(path: str) -> list[tuple]:
    out = []
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            value = deserialize_message(msg.data, message_class(schema.name))
            out.append((channel.topic, msg.log_time, msg.publish_time, canonical(value)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    args = ap.parse_args(argv)
    a, b = messages(args.a), messages(args.b)
    diff = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
    same = len(a) == len(b) and not diff
    print(f"{len(a)} vs {len(b)} messages; {'identical' if same else 'different'} when decoded"
          + (f" (first difference: message {diff[0]}, {a[diff[0]][0]} at {a[diff[0]][1]} ns)" if diff else ""))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
