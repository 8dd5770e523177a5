"""``heli replay``: republish a bag, or replay it through a controller (``--through``).

    heli replay BAG [--rate R] [--start-offset S] [--topics T ...] [--loop] [--clock [--clock-rate HZ]]
                    [--remap FROM:=TO ...] [--wait-for-subscribers S] [--max-chunk-mb MB]
    heli replay BAG --through adaptive|conventional|lqr|lqr_i --config FILE [--set NODE.PARAM=YAML ...]
                    [--tolerance V] [--max-chunk-mb MB]

Without ``--through`` the ``replay`` node (:mod:`heli_2dof.ros.nodes.replay`) runs in this
process: it is a DDS participant on the caller's ``ROS_DOMAIN_ID``, with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the caller set a range.  Every option is
checked against the bag before DDS starts (:func:`heli_2dof.ros.playback.plan`, the node's own
check), so bad input exits 2 naming the option; so are the bag's chunks, against
``--max-chunk-mb`` (:meth:`heli_bag.BagReader.check_chunks`).  Exit status 0 at the end of the bag, 130
when stopped with Ctrl-C (or SIGTERM), which says once where, in bag time from the bag's
start: ``stopped at 3.210 s into the bag (use --start-offset 3.210 to resume)``.  Errors,
also the node's (a damaged chunk found while replaying), are one ``heli replay: error:``
line and exit status 2.

With ``--through`` nothing touches DDS: :func:`heli_2dof.analysis.regression.replay_through` steps the
controller on the recorded states and references and prints the per-channel differences of
its commands from the recorded ones.  Exit status 0 when every difference is within
``--tolerance`` (default 1e-9 V), 1 when one exceeds it, 2 for bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import TYPE_CHECKING, Any

from heli_2dof.cli.args import add_chunk_limit, chunk_limit, path_arg
from heli_common.errors import ConfigError

if TYPE_CHECKING:
    from heli_2dof.ros.playback import Plan

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
#: Options of the two forms; one form's options are refused in the other.  Playback: argparse
#: dest -> (field of :class:`heli_2dof.ros.playback.Options`, flag).
_PLAYBACK_OPTIONS = {"rate": ("rate", "--rate"), "start_offset": ("start_offset_s", "--start-offset"),
                     "topics": ("topics", "--topics"), "loop": ("loop", "--loop"), "clock": ("clock", "--clock"),
                     "clock_rate": ("clock_rate_hz", "--clock-rate"), "remap": ("remap", "--remap"),
                     "wait_for_subscribers": ("wait_for_subscribers_s", "--wait-for-subscribers")}
_PLAYBACK_FLAGS = {dest: flag for dest, (_, flag) in _PLAYBACK_OPTIONS.items()}
_THROUGH_OPTIONS = {"config": "--config", "set": "--set", "tolerance": "--tolerance"}
#: How ``heli replay`` says where a stopped replay resumes (:func:`heli_2dof.ros.playback.stopped_text`).
_RESUME = "--start-offset {}"


def register(sub: Any) -> None:
    """Add ``heli replay`` to the ``heli`` subcommands (``heli_2dof.cli.main.SUBCOMMAND_MODULES``)."""
    from heli_2dof.sim.scenario import CONTROLLERS

    p = sub.add_parser("replay", help="republish a bag with its recorded timing (as ros2 bag play), or replay it "
                                      "through a controller and compare the commands (--through)",
                       description=__doc__.split("\n\n")[1] if __doc__ else None,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", metavar="BAG", type=path_arg, help="bag directory (or its .mcap file)")
    add_chunk_limit(p)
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
    g.add_argument("--config", default=None, type=path_arg,
                   help="parameter YAML file of the controller (required with --through)")
    g.add_argument("--set", action="append", default=None, metavar="NODE.PARAM=YAML", help="override one parameter")
    g.add_argument("--tolerance", type=float, default=None, metavar="V",
                   help="largest accepted |u_new - u_recorded| in V (default 1e-9); exceeded: exit status 1")
    p.set_defaults(handler=cmd_replay)


def _given(args: argparse.Namespace, options: dict[str, str]) -> list[str]:
    return [flag for attr, flag in options.items() if getattr(args, attr) is not None]


def cmd_replay(args: argparse.Namespace) -> int:
    """The ``heli replay`` handler: one of the two forms (module docstring)."""
    if args.through is not None:
        wrong = _given(args, _PLAYBACK_FLAGS)
        if wrong:
            raise ConfigError(f"{wrong[0]}: not an option of a regression replay (--through); it replays no messages")
        return _through(args)
    wrong = _given(args, _THROUGH_OPTIONS)
    if wrong:
        raise ConfigError(f"{wrong[0]}: only with --through NAME (a regression replay)")
    return _playback(args)


def _through(args: argparse.Namespace) -> int:
    from heli_2dof.sim.config import apply_overrides, load_config
    from heli_2dof.analysis.regression import DEFAULT_TOLERANCE_V, format_report, replay_through

    if args.config is None:
        raise ConfigError("--through: needs --config FILE, the config of the controller to replay through")
    cfg = apply_overrides(load_config(args.config), args.set or [])
    tolerance = DEFAULT_TOLERANCE_V if args.tolerance is None else args.tolerance
    report = replay_through(args.bag, cfg, args.through, tolerance, limit=chunk_limit(args))
    print(format_report(report), end="")
    return EXIT_OK if report.passed else EXIT_FAILED


def _playback(args: argparse.Namespace) -> int:
    from heli_2dof.ros import playback as pb
    from heli_bag import BagReader

    given = {name: getattr(args, dest) for dest, (name, _) in _PLAYBACK_OPTIONS.items()
             if getattr(args, dest) is not None}
    options = pb.Options(**given, names=dict(_PLAYBACK_OPTIONS.values()))
    limit = chunk_limit(args)
    with BagReader(args.bag, limit=limit) as bag:  # everything checked against the bag before DDS starts
        plan = pb.plan(bag, options)
        bag.check_chunks()
    return _run_node(str(args.bag), plan, limit.mb)


class _NotBuilt(Exception):
    """The node could not be built: carries the input error out of ``run_node``, which would
    print it with the standalone node's ``error:`` prefix."""


def _check_executor() -> None:
    """``HELI_EXECUTOR``, checked before DDS (``run_node`` would report it as the node does)."""
    from heli_2dof.ros.nodes.spin import EXECUTORS, EXECUTOR_ENV

    kind = os.environ.get(EXECUTOR_ENV, "").strip().lower()
    if kind and kind not in EXECUTORS:
        raise ConfigError(f"{EXECUTOR_ENV}={kind!r}: expected one of {'|'.join(EXECUTORS)}")


def _run_node(bag: str, plan: Plan, max_chunk_mb: int | None = None) -> int:
    """Run the ``replay`` node of ``plan`` in this process until the end of the bag or Ctrl-C,
    and report how it ended, once; ``max_chunk_mb``: the node's chunk limit (default: the
    readers' default)."""
    from rclpy.exceptions import ParameterException
    from rclpy.parameter import Parameter

    from heli_2dof.ros import playback as pb
    from heli_bag.errors import BagError
    from heli_common.errors import HeliInputError
    from heli_2dof.ros.nodes.spin import RCLError, run_node
    from heli_2dof.ros.nodes.replay import Replay
    from heli_common.progress import Progress

    _check_executor()
    if max_chunk_mb is None:
        from heli_bag.reader import MAX_CHUNK_MB as max_chunk_mb
    # A DDS participant: the caller's domain, loopback-only discovery unless the caller chose.
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    overrides = [Parameter("bag", value=bag), Parameter("rate", value=plan.rate),
                 Parameter("start_offset_s", value=plan.start_offset_s), Parameter("loop", value=plan.loop),
                 Parameter("clock", value=plan.clock), Parameter("clock_rate_hz", value=plan.clock_rate_hz),
                 Parameter("wait_for_subscribers_s", value=plan.wait_s),
                 Parameter("max_chunk_mb", value=max_chunk_mb)]
    if plan.selected:
        overrides.append(Parameter("topics", value=list(plan.selected)))
    rules = plan.remaps
    cli_args = ["--ros-args"] + [a for src, dst in rules.items() for a in ("-r", f"{src}:={dst}")] if rules else None
    # Progress of one pass; a looped replay runs until Ctrl-C and shows none.
    progress = None if plan.loop else Progress(f"replay {os.path.basename(bag.rstrip('/'))}",
                                               plan.timeline.span_ns * 1e-9)
    made: list[Replay] = []

    def factory() -> Replay:
        try:
            made.append(Replay(progress=progress, standalone=False, parameter_overrides=overrides,
                               cli_args=cli_args))
        except HeliInputError as exc:
            raise _NotBuilt(exc) from None
        except (ParameterException, RCLError) as exc:
            text = str(exc).strip().splitlines()
            raise _NotBuilt(ConfigError(text[0] if text else exc.__class__.__name__)) from None
        return made[0]

    outcome = "failed"
    try:
        code = run_node(factory, args=[])
        if code == EXIT_OK and made:
            outcome = "done" if made[0].finished else "interrupted"
    except _NotBuilt as exc:
        raise exc.args[0] from None
    except KeyboardInterrupt:  # a second Ctrl-C while closing
        outcome = "interrupted"
        raise
    finally:
        if progress is not None:
            progress.close(outcome)
    if not made:
        return code
    node = made[0]
    published = sum(node.published.values())
    if node.error is not None:  # a damaged chunk: the node stopped there
        raise BagError(f"{node.error}; the replay stopped at {node.resume_offset_s:.3f} s into the bag, after "
                       f"{published} messages")
    if code != EXIT_OK:
        return code
    if not node.finished:
        print(f"heli replay: interrupted: {pb.stopped_text(node.resume_offset_s, _RESUME)}; {published} messages "
              "replayed", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"replayed {published} messages on {len(node.published)} topics from {bag}")
    return EXIT_OK
