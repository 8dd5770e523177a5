"""Argument types and options shared by the ``heli`` subcommands.

* :func:`path_arg`, the ``type=`` of a path argument: a path the operating system cannot
  take (longer than ``PATH_MAX``, a component longer than ``NAME_MAX``, a NUL byte, empty)
  is a usage error, one line and exit status 2, before the command starts
  (:func:`heli_common.validate.checked_path`);
* :func:`add_chunk_limit` and :func:`chunk_limit`: ``--max-chunk-mb`` of the commands that
  read bags (:class:`heli_bag.reader.ChunkLimit`).
"""

from __future__ import annotations

import argparse
from typing import Any

from heli_common.errors import ConfigError

#: The option that sets the bag readers' chunk limit (named when a chunk is refused).
MAX_CHUNK_OPTION = "--max-chunk-mb"


def path_arg(value: str) -> str:
    """argparse ``type=`` for a path argument (module docstring)."""
    from heli_common.validate import checked_path  # numpy: not at import, before main's Ctrl-C handling

    try:
        checked_path("path", value)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


def add_chunk_limit(p: Any) -> None:
    """Add ``--max-chunk-mb`` to the parser (or argument group) ``p``."""
    from heli_bag.reader import MAX_CHUNK_MB, MAX_CHUNK_MB_RANGE

    lo, hi = MAX_CHUNK_MB_RANGE
    p.add_argument(MAX_CHUNK_OPTION, dest="max_chunk_mb", type=int, default=MAX_CHUNK_MB, metavar="MB",
                   help=f"refuse a bag chunk (or record) that declares more than MB MiB, before reading it "
                        f"(default {MAX_CHUNK_MB}, {lo} to {hi})")


def chunk_limit(args: argparse.Namespace):
    """The :class:`heli_bag.reader.ChunkLimit` of ``--max-chunk-mb`` (a ``ConfigError``, exit
    status 2, outside its range)."""
    from heli_bag.reader import ChunkLimit

    return ChunkLimit(args.max_chunk_mb, MAX_CHUNK_OPTION)
