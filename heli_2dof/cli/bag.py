"""``heli bag``: inspect and repair bags (docs/bags.md).

    heli bag info BAG [--json] [--no-verify] [--max-chunk-mb MB]
    heli bag recover PATH [--out DIR] [--max-chunk-mb MB]

``info`` prints what the bag holds, in the form of ``ros2 bag info`` (:mod:`heli_bag.info`);
``recover`` turns an unfinished or damaged recording into a finished bag, keeping every
complete chunk (:mod:`heli_bag.recover`).  Exit status: 0 on success (also for a bag that
needs no recovery), 2 for a path that is not a bag (or that the system cannot take), a corrupt
file ``info`` cannot read, a chunk over ``--max-chunk-mb``, or a bad ``--out``, 1 when ``recover`` finds nothing to recover.  Errors are one line on
stderr, from :func:`heli_2dof.cli.main.main`.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from heli_2dof.cli.args import add_chunk_limit, chunk_limit, path_arg


def register(sub: Any) -> None:
    """Add ``bag`` with its ``info`` and ``recover`` subcommands to the subparsers ``sub``."""
    p = sub.add_parser("bag", help="inspect and repair bags: info, recover")
    bag_sub = p.add_subparsers(dest="bag_command", required=True, parser_class=type(p),
                               metavar="{info,recover}")

    q = bag_sub.add_parser("info", help="topics, types, counts, duration and start of a bag")
    q.add_argument("bag", metavar="BAG", type=path_arg, help="bag directory or its .mcap file")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.add_argument("--no-verify", dest="verify", action="store_false",
                   help="skip reading every chunk (only the metadata, summary and footer are checked)")
    add_chunk_limit(q)
    q.set_defaults(handler=cmd_info)

    q = bag_sub.add_parser(
        "recover", help="make a finished bag of an unfinished or damaged recording",
        description="Keep every complete, valid chunk of the recording at PATH (damaged chunks "
                    "are skipped, a truncated tail is dropped) and write a finished bag: in place "
                    "for a bag directory or its own <dir>_0.mcap (the damaged file is kept as "
                    "<file>.damaged), or as a new bag at --out DIR; other .mcap files need --out.")
    q.add_argument("path", metavar="PATH", type=path_arg, help="bag directory or .mcap file")
    q.add_argument("--out", metavar="DIR", type=path_arg, default=None,
                   help="write the recovered bag to DIR (new or empty) and leave PATH untouched")
    add_chunk_limit(q)
    q.set_defaults(handler=cmd_recover)


def cmd_info(args: argparse.Namespace) -> int:
    from heli_bag.info import bag_info, format_info

    info = bag_info(args.bag, verify=args.verify, limit=chunk_limit(args))
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from heli_bag.recover import recover

    report = recover(args.path, args.out, limit=chunk_limit(args))
    print("\n".join(report.lines()))
    return 0
