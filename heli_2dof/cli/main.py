"""The ``heli`` command line (docs/design.md section 9).

    heli sim      --config FILE [--set NODE.PARAM=YAML ...] --mode continuous|sampled [--rate HZ]
                  [--duration S] [--controller adaptive|conventional|lqr|lqr_i] --bag PATH
    heli run      [--config FILE] [--set ...] [--controller ...] --lockstep|--realtime [--rate HZ]
                  [--duration S] --bag PATH [--frozen-params] [--live [PORT] [--live-host ADDR]] [--rig [--arm]]
    heli analyze  BAG... [--json] [--plots DIR] [--report DIR] [--max-chunk-mb MB]
    heli paper    --out DIR [--graph [--rate HZ]] [--duration S]
    heli replay   BAG [--rate R] [--start-offset S] [--topics T ...] [--loop] [--clock [--clock-rate HZ]]
                  [--remap FROM:=TO ...] [--wait-for-subscribers S]
    heli replay   BAG --through adaptive|conventional|lqr|lqr_i --config FILE [--set ...] [--tolerance V]
    heli bag      info BAG [--json] [--no-verify] | recover PATH [--out DIR]  (both [--max-chunk-mb MB])
    heli sweep    --config FILE [--set ...] --scenarios N --seed S [--rate HZ] [--duration S]
                  [--controllers adaptive,lqr_i] [--faults paper_bias,loe,bias_step,stuck,reversal]
                  [--references sine,multisine] [--onset LO,HI] --out DIR [--workers N] [--chunk N]
                  [--scheduler ADDR [--connect-timeout S] [--worker-timeout S]] [--no-bags] [--overwrite] [--check]

Exit status: 0 on success, 2 for bad input (one-line reason on stderr), 1 for a failed run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from heli_2dof.cli.args import add_chunk_limit, chunk_limit, path_arg
from heli_2dof.registry import CONTROLLER_NAMES
from heli_2dof.contract.live import DEFAULT_PORT as DEFAULT_LIVE_PORT
from heli_common.errors import HeliInputError, HeliRunError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
#: The node graph's default config: the sampled-data design (docs/sampled_data.md).
RUN_DEFAULT_CONFIG = "realtime.yaml"
#: heli run --rig: the rig's model (the emulated card's, and the encoders, amplifiers, stops).
RIG_DEFAULT_CONFIG = "quanser.yaml"

#: Subcommands that live in their own module.  Each module has ``register(sub)``, which adds
#: its parser to the subparsers action ``sub`` and sets ``handler`` with ``set_defaults``;
#: the handler takes the parsed arguments and returns the exit status.  Heavy imports (rclpy,
#: matplotlib, dask) happen inside the handlers, so ``heli --help`` stays fast.
SUBCOMMAND_MODULES = ("heli_2dof.cli.replay", "heli_2dof.cli.bag", "heli_2dof.cli.sweep")


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit status 2."""

    def error(self, message: str):  # noqa: D401
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _add_config_args(p: argparse.ArgumentParser, *, default_config: str | None = None) -> None:
    if default_config is None:
        p.add_argument("--config", required=True, help="parameter YAML file (one ros__parameters section per node)")
    else:
        p.add_argument("--config", default=None,
                       help=f"parameter YAML file (one ros__parameters section per node); default: the packaged "
                            f"config/{default_config}")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=YAML",
                   help="override one parameter; VALUE is YAML, e.g. plant_sim.omega=[-1.0,1.0]")
    p.add_argument("--controller", default="adaptive", choices=CONTROLLER_NAMES)
    p.add_argument("--rate", type=float, default=None, help="control rate in Hz (default: plant_sim.control_rate_hz)")
    p.add_argument("--duration", type=float, default=None, help="run length in s (default: plant_sim.duration_s)")
    p.add_argument("--bag", required=True, help="bag directory to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag at --bag")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="heli", description="2-DOF helicopter adaptive NN fault-tolerant control stack")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("sim", help="in-process closed loop; writes a bag and prints metrics")
    _add_config_args(p)
    p.add_argument("--mode", required=True, choices=("continuous", "sampled"))
    p.add_argument("--record-rate", type=float, default=1000.0,
                   help="recording rate of continuous runs in Hz (default 1000)")

    p = sub.add_parser("run", help="the node graph, one process per node; records a bag and prints metrics")
    _add_config_args(p, default_config=RUN_DEFAULT_CONFIG)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep",
                   help="deterministic: the plant steps when the command for the last state arrives")
    g.add_argument("--realtime", dest="mode", action="store_const", const="realtime",
                   help="paced by the wall clock (plant_sim.real_time_factor), zero-order hold")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID for the graph (default: a private one)")
    p.add_argument("--namespace", default="/", help="ROS namespace of every node, topic and service of the graph "
                   "(default: the root); graphs in different namespaces share a domain, and the bag has the "
                   "contract's topic names whatever the namespace")
    p.add_argument("--keep-ros-env", action="store_true",
                   help="use the caller's ROS_DOMAIN_ID / ROS_AUTOMATIC_DISCOVERY_RANGE unchanged")
    p.add_argument("--compose", default="loop", choices=("loop", "none", "all"),
                   help="processes: loop (default) = plant, reference, fault injector and controller in one "
                        "container, the recorder alone; none = one process per node; all = one process")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority 1-99 of the loop's processes (default: 0, the normal scheduler); "
                        "a warning if the OS refuses")
    p.add_argument("--cpu-affinity", default=None, metavar="CPUS",
                   help="CPUs of the loop's processes, e.g. 1 or 0,1 (default: unchanged)")
    p.add_argument("--lock-memory", action="store_true", help="mlockall the loop's processes")
    p.add_argument("--cpu-dma-latency", type=int, default=None, metavar="US",
                   help="hold /dev/cpu_dma_latency at US microseconds while the loop runs: idle CPUs wake within "
                        "US (0 = they poll); -1 = the system's setting (default: the config's "
                        "cpu_dma_latency_us)")
    p.add_argument("--rt-strict", action="store_true", help="fail instead of warning when a real-time setting is refused")
    p.add_argument("--frozen-params", action="store_true",
                   help="every node refuses runtime parameter changes while it runs (the reply says why), and a "
                        "refused change fails the run; without it, changes are accepted and the summary names each")
    p.add_argument("--live", nargs="?", type=int, const=DEFAULT_LIVE_PORT, default=None, metavar="PORT",
                   help=f"serve the run's topics over the Foxglove WebSocket protocol on PORT (default "
                        f"{DEFAULT_LIVE_PORT}; 0 = any free port) for Foxglove to connect: the live_view node, its "
                        "own process off the loop (README, \"Watch it live\")")
    p.add_argument("--live-host", default=None, metavar="ADDR",
                   help="address the live view binds to (default 127.0.0.1); one that is not loopback needs "
                        "--live-allow-remote (docs/security.md)")
    p.add_argument("--live-allow-remote", action="store_true",
                   help="let --live-host be an address other than loopback: anyone who reaches it sees the run")
    p.add_argument("--live-params", action="store_true", help="let Foxglove's parameter panel also read and set the "
                   "run's nodes' parameters, each node validating (docs/security.md, \"The live view\")")
    p.add_argument("--rig", action="store_true",
                   help="the rig driver in the plant's place (docs/rig.md; default config quanser.yaml, the "
                        "config's rig_driver section for the card); disarmed, 0 V, until armed")
    p.add_argument("--arm", action="store_true",
                   help="with --rig: arm the driver once the controller's commands come in")

    p = sub.add_parser("analyze", help="metrics (and plots) of one or more bags")
    p.add_argument("bags", nargs="+", metavar="BAG", type=path_arg)
    p.add_argument("--json", action="store_true", help="print metrics as JSON")
    p.add_argument("--plots", metavar="DIR", type=path_arg, help="write PNG figures to DIR")
    p.add_argument("--report", metavar="DIR", type=path_arg,
                   help="write a side-by-side comparison report to DIR: report.md with PNG figures, "
                        "and report.html, one self-contained page")
    add_chunk_limit(p)

    p = sub.add_parser("paper", help="the paper's experiment in continuous time: bags, figures, table")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--config", default=None, help="config file (default: the packaged config/paper.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=YAML")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--graph", action="store_true",
                   help="run through the node graph in lockstep (one process per node) instead of in-process")
    p.add_argument("--rate", type=float, default=10000.0, help="control rate of --graph runs in Hz (default 10000)")

    import importlib

    for module in SUBCOMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def cmd_sim(args) -> int:
    from heli_2dof.sim.config import apply_overrides, load_config
    from heli_2dof.sim.runs import simulate_to_bag

    cfg = apply_overrides(load_config(args.config), args.set)
    traj, metrics = simulate_to_bag(
        cfg, args.controller, mode=args.mode, rate_hz=args.rate, duration_s=args.duration,
        bag=args.bag, overwrite=args.overwrite, record_rate_hz=args.record_rate,
    )
    from heli_2dof.analysis.metrics import format_table

    print(format_table([metrics]))
    print(f"bag: {args.bag}")
    if traj.supervisor is not None and len(traj.supervisor):
        from heli_controller.supervisor import status_values

        note = status_values(traj.supervisor[-1])[1]
        if note:
            print(f"heli sim: {note}", file=sys.stderr)
    if not traj.ok:
        print(f"heli sim: run did not complete: {traj.message}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_run(args) -> int:
    from heli_2dof.analysis.metrics import format_table
    from heli_2dof.sim.config import apply_overrides, default_config_dir, load_config
    from heli_2dof.ros.launcher import run_graph, stop_on_signals, verdict

    stop_on_signals()  # SIGTERM and SIGHUP stop the graph cleanly, as Ctrl-C does
    if args.domain_id is not None and not 0 <= args.domain_id <= 101:
        raise HeliInputError(f"--domain-id: expected an integer in [0, 101], got {args.domain_id}")
    from heli_2dof.contract.topics import normalize_namespace

    try:
        args.namespace = normalize_namespace(args.namespace)
    except ValueError as exc:
        raise HeliInputError(f"--{exc}") from None
    if args.arm and not args.rig:
        raise HeliInputError("--arm: only with --rig (plant_sim has nothing to arm)")
    default = RIG_DEFAULT_CONFIG if args.rig else RUN_DEFAULT_CONFIG
    cfg = apply_overrides(load_config(args.config or default_config_dir() / default, args.namespace), args.set)
    from heli_2dof.contract.realtime import DMA_LATENCY_MAX_US, parse_affinity

    realtime = {}
    if args.rt_priority is not None and not 0 <= args.rt_priority <= 99:
        raise HeliInputError(f"--rt-priority: expected an integer in [0, 99], got {args.rt_priority}")
    if args.cpu_affinity is not None:
        parse_affinity("--cpu-affinity", args.cpu_affinity)
    if args.rt_priority is not None:
        realtime["rt_priority"] = args.rt_priority
    if args.cpu_affinity is not None:
        realtime["cpu_affinity"] = args.cpu_affinity
    if args.lock_memory:
        realtime["lock_memory"] = True
    if args.cpu_dma_latency is not None:
        if not -1 <= args.cpu_dma_latency <= DMA_LATENCY_MAX_US:
            raise HeliInputError(f"--cpu-dma-latency: expected an integer in [-1, {DMA_LATENCY_MAX_US}] (us), "
                                 f"got {args.cpu_dma_latency}")
        realtime["cpu_dma_latency_us"] = args.cpu_dma_latency
    if args.rt_strict:
        realtime["rt_strict"] = True
    live = None
    if args.live is not None:
        live = {"port": args.live, "host": args.live_host, "allow_remote": args.live_allow_remote,
                "parameters": args.live_params}
    elif args.live_host is not None or args.live_allow_remote or args.live_params:
        raise HeliInputError("--live-host, --live-allow-remote and --live-params need --live [PORT]")
    status, metrics, _ = run_graph(cfg, args.controller, mode=args.mode, rate_hz=args.rate, duration_s=args.duration,
                                   bag=args.bag, overwrite=args.overwrite, domain_id=args.domain_id,
                                   keep_env=args.keep_ros_env, compose=args.compose, realtime=realtime,
                                   frozen_params=args.frozen_params, namespace=args.namespace, live=live, rig=args.rig,
                                   arm=args.arm)
    print(format_table([metrics]))
    print(f"bag: {args.bag}")
    from heli_2dof.contract import topics as tp

    for change in status.get("parameter_changes") or []:
        print(f"runtime parameter change: {tp.describe_parameter_change(change)}")
    if status.get("live_view"):
        print(f"live view: {status['live_view']}")
    ok, line = verdict(status)
    if line != "completed":
        print(f"heli run: {line}", file=sys.stdout if ok else sys.stderr)
    if ok and status.get("warnings"):
        print(f"heli run: completed with warnings: {status['warnings']}", file=sys.stderr)
    return EXIT_OK if ok else EXIT_FAILED


def cmd_analyze(args) -> int:
    from heli_2dof.analysis.metrics import format_table, load_run, metrics, to_json

    limit = chunk_limit(args)
    if args.report:
        from heli_2dof.analysis.report import check_report_dir

        check_report_dir(args.report)  # before loading: a bad target fails fast
    runs = [_load_with_progress(load_run, b, limit) for b in args.bags]
    table = [metrics(r) for r in runs]
    if args.json:
        for row, bag in zip(table, args.bags):
            row["losses"] = _bag_losses(bag)
            row["trust"] = _bag_trust(bag)
    print(to_json(table) if args.json else format_table(table))
    if not args.json:
        for bag in args.bags:
            trust = _bag_trust(bag)
            if trust:
                print(f"trust ({bag}): {trust}")
            counts = _bag_losses(bag)
            if counts:
                bad = {t: c for t, c in counts.items() if any(v not in ("0", "n/a") for v in c.values())}
                text = "none" if not bad else "; ".join(
                    f"{t}: {c.get('gaps', 'n/a')} missing, {c.get('lost', 'n/a')} lost" for t, c in bad.items())
                print(f"recorder losses ({bag}): {text}")
        from heli_2dof.contract.topics import describe_parameter_change

        from heli_2dof.analysis.metrics import event_text, supervisor_timeline

        for run, bag in zip(runs, args.bags):
            for change in run.parameter_changes:
                print(f"runtime parameter change ({bag}): {describe_parameter_change(change)}")
            for event in supervisor_timeline(run):
                print(f"supervisor ({bag}): {event_text(event)}")
    if args.plots:
        from heli_2dof.analysis.plots import plot_overlay, plot_run

        out = Path(args.plots)
        files = [f for r in runs for f in plot_run(r, out)]
        if len(runs) > 1:
            files += plot_overlay(runs, out)
        if not args.json:
            print(f"figures: {', '.join(str(f) for f in files)}")
    if args.report:
        from heli_2dof.analysis.report import write_report

        written = write_report(runs, table, args.report)
        if not args.json:
            print(f"report: {', '.join(str(f) for f in written)}")
    return EXIT_OK


def _load_with_progress(load_run, bag: str, limit):
    """``load_run(bag)`` with a progress line on stderr while it reads for long
    (:class:`heli_common.progress.Progress`: bag seconds read of the bag's duration)."""
    import os

    from heli_bag.info import bag_info
    from heli_common.progress import Progress

    duration_s = bag_info(bag, verify=False, limit=limit)["duration_ns"] * 1e-9
    progress = Progress(f"analyze {os.path.basename(bag.rstrip('/')) or bag}", duration_s)
    outcome = "failed"
    try:
        run = load_run(bag, limit=limit, progress=progress)
        outcome = "done"
    except KeyboardInterrupt:
        outcome = "interrupted"
        raise
    finally:
        progress.close(outcome)
    return run


def _bag_trust(bag) -> str:
    """What the recorder says of the bag's sources (heli_bag.info.trust_line; '' for none)."""
    from heli_bag.info import bag_info, trust_line

    return trust_line(bag_info(bag, verify=False)["custom_data"])


def _bag_losses(bag) -> dict[str, dict[str, str]]:
    """The recorder's per-topic loss counters stored in the bag's metadata (empty: none stored)."""
    from heli_bag.info import bag_info, losses

    return losses(bag_info(bag, verify=False)["custom_data"])


def cmd_paper(args) -> int:
    from heli_2dof.cli.paper import run_paper

    return run_paper(args.out, config=args.config, overrides=args.set, duration_s=args.duration,
                     graph=args.graph, rate_hz=args.rate)


def _ignore_interrupts() -> None:
    """Once an interrupted command has cleaned up, a repeated Ctrl-C (a terminal sends it to
    the whole process group, ``ros2 launch`` forwards another) must not turn the exit status
    130 into a KeyboardInterrupt traceback or a death by SIGINT during interpreter exit."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def main(argv: list[str] | None = None) -> int:
    from heli_common import interrupts

    interrupts.install()  # a Ctrl-C that Python could not raise where it came is not lost
    try:
        args = build_parser().parse_args(argv)  # imports the subcommands' modules
    except KeyboardInterrupt:
        print("heli: interrupted", file=sys.stderr)
        return 130
    handler = getattr(args, "handler", None) or {
        "sim": cmd_sim, "run": cmd_run, "analyze": cmd_analyze, "paper": cmd_paper,
    }[args.command]
    try:
        code = handler(args)
        if interrupts.pending():  # interrupted, and the interrupt was lost on the way
            raise KeyboardInterrupt
        return code
    except HeliInputError as exc:
        print(f"heli {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except HeliRunError as exc:
        print(f"heli {args.command}: run failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt as exc:
        _ignore_interrupts()
        interrupts.taken()
        print(f"heli {args.command}: interrupted{f': {exc}' if str(exc) else ''}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `heli bag info BAG | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return EXIT_OK


def console_main() -> None:
    """The ``heli`` console script: :func:`main`, then exit with its status.

    Every command ends with ``os._exit`` once stdout and stderr are flushed: everything it
    must leave behind (bags, summaries, figures, stopped workers and nodes) is closed by the
    time :func:`main` returns.  Interpreter finalisation is skipped because it is slow and
    could change the status:

    * it tears down numba's compiled code and the run's arrays, a sizeable share of a short
      ``heli sim``, for nothing;
    * an interrupted command could end with a death by SIGINT (status -2) instead of the 130
      that :func:`main` returned (a SIGINT during finalisation).
    """
    from heli_common.exiting import exit_flushed

    exit_flushed(main())


if __name__ == "__main__":
    console_main()
