"""``heli replay``: republish a bag, or replay it through a controller (``--through``).

    heli replay BAG [--rate R] [--start-offset S] [--topics T ...] [--loop] [--clock [--clock-rate HZ]]
                    [--remap FROM:=TO ...] [--wait-for-subscribers S]
    heli replay BAG --through adaptive|conventional|lqr|lqr_i --config FILE [--set NODE.PARAM=YAML ...]
                    [--tolerance V]

Without ``--through`` the ``replay`` node (:mod:`heli_2dof.nodes.replay`) runs in this
process: it is a DDS participant on the caller's ``ROS_DOMAIN_ID``, with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the caller set a range.  Every option is
checked against the bag before DDS starts, so bad input exits 2 naming the option.  Exit
status 0 at the end of the bag, 130 when stopped with Ctrl-C (or SIGTERM).

With ``--through`` nothing touches DDS: :func:`heli_2dof.regression.replay_through` steps the
controller on the recorded states and references and prints the per-channel differences of
its commands from the recorded ones.  Exit status 0 when every difference is within
``--tolerance`` (default 1e-9 V), 1 when one exceeds it, 2 for bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from heli_2dof.errors import ConfigError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
#: Options of the two forms; one form's options are refused in the other.
_PLAYBACK_OPTIONS = {"rate": "--rate", "start_offset": "--start-offset", "topics": "--topics", "loop": "--loop",
                     "clock": "--clock", "clock_rate": "--clock-rate", "remap": "--remap",
                     "wait_for_subscribers": "--wait-for-subscribers"}
_THROUGH_OPTIONS = {"config": "--config", "set": "--set", "tolerance": "--tolerance"}


def register(sub: Any) -> None:
    """Add ``heli replay`` to the ``heli`` subcommands (``heli_2dof.cli.SUBCOMMAND_MODULES``)."""
    from heli_2dof.scenario import CONTROLLERS

    p = sub.add_parser("replay", help="republish a bag with its recorded timing (as ros2 bag play), or replay it "
                                      "through a controller and compare the commands (--through)",
                       description=__doc__.split("\n\n")[1] if __doc__ else None,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", metavar="BAG", help="bag directory (or its .mcap file)")
    g = p.add_argument_group("replay over DDS")
    g.add_argument("--rate", type=float, default=None, metavar="R", help="speed factor (default 1.0; 2 = twice as fast)")
    g.add_argument("--start-offset", type=float, default=None, metavar="S",
                   help="start S seconds of bag time after the bag's start (default 0)")
    g.add_argument("--topics", nargs="+", default=None, metavar="T", help="topics to replay (default: all)")
    g.add_argument("--loop", action="store_true", default=None, help="replay again and again, until Ctrl-C")
    g.add_argument("--clock", action="store_true", default=None,
                   help="publish /clock with the bag time (the bag's own /clock is then not replayed)")
    g.add_argument("--clock-rate", type=float, default=None, metavar="HZ",
                   help="with --clock: ticks per second of wall time (default: one at each log time)")
    g.add_argument("--remap", action="append", default=None, metavar="FROM:=TO",
                   help="publish topic FROM as TO (absolute names); repeatable")
    g.add_argument("--wait-for-subscribers", type=float, default=None, metavar="S",
                   help="wait up to S s for a subscriber on every topic before starting, and for their "
                        "acknowledgements at the end (default 0: no waiting, as ros2 bag play)")
    g = p.add_argument_group("regression replay (no DDS)")
    g.add_argument("--through", choices=CONTROLLERS, default=None,
                   help="step this controller on the recorded states and references; compare its commands")
    g.add_argument("--config", default=None, help="parameter YAML file of the controller (required with --through)")
    g.add_argument("--set", action="append", default=None, metavar="NODE.PARAM=YAML", help="override one parameter")
    g.add_argument("--tolerance", type=float, default=None, metavar="V",
                   help="largest accepted |u_new - u_recorded| in V (default 1e-9); exceeded: exit status 1")
    p.set_defaults(handler=cmd_replay)


def _given(args: argparse.Namespace, options: dict[str, str]) -> list[str]:
    return [flag for attr, flag in options.items() if getattr(args, attr) is not None]


def cmd_replay(args: argparse.Namespace) -> int:
    """The ``heli replay`` handler: one of the two forms (module docstring)."""
    if args.through is not None:
        wrong = _given(args, _PLAYBACK_OPTIONS)
        if wrong:
            raise ConfigError(f"{wrong[0]}: not an option of a regression replay (--through); it replays no messages")
        return _through(args)
    wrong = _given(args, _THROUGH_OPTIONS)
    if wrong:
        raise ConfigError(f"{wrong[0]}: only with --through NAME (a regression replay)")
    return _playback(args)


def _through(args: argparse.Namespace) -> int:
    from heli_2dof.config import apply_overrides, load_config
    from heli_2dof.regression import DEFAULT_TOLERANCE_V, format_report, replay_through

    if args.config is None:
        raise ConfigError("--through: needs --config FILE, the config of the controller to replay through")
    cfg = apply_overrides(load_config(args.config), args.set or [])
    tolerance = DEFAULT_TOLERANCE_V if args.tolerance is None else args.tolerance
    report = replay_through(args.bag, cfg, args.through, tolerance)
    print(format_report(report), end="")
    return EXIT_OK if report.passed else EXIT_FAILED


def _playback(args: argparse.Namespace) -> int:
    from heli_2dof import playback as pb
    from heli_2dof.validate import as_float
    from heli_bag import BagReader

    rate = pb.check_rate(1.0 if args.rate is None else args.rate, "--rate")
    offset = pb.check_start_offset(0.0 if args.start_offset is None else args.start_offset, "--start-offset")
    if args.clock_rate is not None and not args.clock:
        raise ConfigError("--clock-rate: only with --clock")
    clock_rate = as_float("--clock-rate", 0.0 if args.clock_rate is None else args.clock_rate, nonnegative=True)
    wait_s = as_float("--wait-for-subscribers", args.wait_for_subscribers or 0.0, nonnegative=True)
    with BagReader(args.bag) as bag:  # everything checked against the bag before DDS starts
        available = list(bag.topics)
        selected = pb.select_topics(available, args.topics, "--topics")
        rules = pb.parse_remaps(args.remap or [], available)
        pb.plan_outputs(selected, lambda t: rules.get(t, t), clock=bool(args.clock), clock_rate_hz=clock_rate,
                        key="--remap")
        timeline = pb.Timeline.for_bag(bag.start_time_ns, bag.end_time_ns, rate=rate, start_offset_s=offset,
                                       rate_key="--rate", offset_key="--start-offset")
    return _run_node(str(args.bag), rate=rate, offset=offset, topics=args.topics, loop=bool(args.loop),
                     clock=bool(args.clock), clock_rate=clock_rate, wait_s=wait_s, rules=rules,
                     total_s=timeline.span_ns * 1e-9)


def _run_node(bag: str, *, rate: float, offset: float, topics: list[str] | None, loop: bool, clock: bool,
              clock_rate: float, wait_s: float, rules: dict[str, str], total_s: float) -> int:
    """Run the ``replay`` node in this process until the end of the bag or Ctrl-C."""
    from rclpy.parameter import Parameter

    from heli_2dof.nodes.common import run_node
    from heli_2dof.nodes.replay import Replay
    from heli_2dof.progress import Progress

    # A DDS participant: the caller's domain, loopback-only discovery unless the caller chose.
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    overrides = [Parameter("bag", value=bag), Parameter("rate", value=rate), Parameter("start_offset_s", value=offset),
                 Parameter("loop", value=loop), Parameter("clock", value=clock),
                 Parameter("clock_rate_hz", value=clock_rate), Parameter("wait_for_subscribers_s", value=wait_s)]
    if topics:
        overrides.append(Parameter("topics", value=list(topics)))
    cli_args = ["--ros-args"] + [a for src, dst in rules.items() for a in ("-r", f"{src}:={dst}")] if rules else None
    # Progress of one pass; a looped replay runs until Ctrl-C and shows none.
    progress = None if loop else Progress(f"replay {os.path.basename(bag.rstrip('/'))}", total_s)
    made: list[Replay] = []

    def factory() -> Replay:
        made.append(Replay(progress=progress, parameter_overrides=overrides, cli_args=cli_args))
        return made[0]

    try:
        code = run_node(factory, args=[])
    finally:
        if progress is not None:
            progress.close()
    if code != EXIT_OK or not made:
        return code
    node = made[0]
    published = sum(node.published.values())
    if not node.finished:
        print(f"heli replay: interrupted at bag time {node.bag_time_ns * 1e-9:.3f} s ({published} messages replayed)",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"replayed {published} messages on {len(node.published)} topics from {bag}")
    return EXIT_OK
