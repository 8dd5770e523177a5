#!/usr/bin/env python3
"""Middleware floor of the lockstep loop: the graph's processes and topics with bare rclpy nodes.

    .venv/bin/python benchmarks/floor.py [--seconds 5] [--repeats 3] [--topologies ring,loop,full,graph]
                                         [--cpu-dma-latency US] [--json PATH|-]

How fast can one process per node go at all, here, with rclpy and Fast DDS?  Each variant is a
set of OS processes on a private ``ROS_DOMAIN_ID`` (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``)
that pass one token around the lockstep loop: the plant publishes a sample, the controller
answers the state with a command, the fault injector answers the command with the applied
voltage, and the plant answers that with the next sample, as ``heli run --lockstep`` does.
The bare nodes do nothing else: every message is the contract's own type and size
(``heli_2dof.contract.messages``), published as CDR bytes built once (only the stamp, which
carries the lap number, is patched), read raw (``raw=True``), on the nodes' QoS
(``nodes.qos.QOS_OUT`` / ``QOS_LOOP`` / ``QOS_RECORD``) and executor (``make_executor``:
rclpy's EventsExecutor by default).  No numerics, no checks, no bag.

* ``ring``: plant -> controller -> fault_injector -> plant (3 topics, 3 deliveries a lap);
* ``loop``: ``ring`` plus /clock -> reference -> /heli/reference -> controller, the four
  loop nodes of ``heli run --compose none`` (5 topics, 6 deliveries); the reference answers
  clock k with the reference of sample k + 1, as the reference node's preview does;
* ``full``: ``loop`` plus the recorder's reader on every per-sample topic and the
  controller's /heli/controller_state (6 topics, 11 deliveries), the lockstep graph's
  message traffic;
* ``graph``: the real thing for comparison, ``heli run --lockstep --compose none``
  (config/paper.yaml, LQR, 1 kHz), its rate from the plant's ``steps_per_wall_s``.

A variant ``<topology>+<role>[+<role>...]`` (e.g. ``full+fault``, ``full+controller+recorder``)
runs the project's own node in place of each bare ``<role>`` (reference, controller = the
``lqr_controller``, fault, recorder; with the parameters ``heli run --lockstep`` gives them
for config/paper.yaml at 1 kHz), so each node's CPU per lap and its cost to the loop's rate
are set against the bare traffic side by side.  The bare plant stamps lap k with k ms, so
the real nodes see a 1 kHz lockstep stream.

The first lap goes out once every bare node has reported its own writers and readers matched
(a project node is covered by its bare neighbours' checks, and given 1 s more), so no reader
joins late: the bare recorder's counts are checked against the laps, and a variant in which
it missed any is flagged.

Figures: laps (steps) per wall second over ``--seconds`` after a warm-up, and the CPU of the
variant's processes per lap (``utime + stime`` from ``/proc``), medians over ``--repeats``
with the variants run round robin in each repeat.  1000 laps/s is the ``>= 1x`` lockstep goal
at 1 kHz: a bare ``full`` below it means that goal is out of reach of one process per node
on this machine whatever the nodes compute.
"""

from __future__ import annotations

import os

import _machine  # benchmarks/ is sys.path[0] when a benchmark runs as a script

_machine.single_threaded_numerics()

import argparse  # noqa: E402
import json  # noqa: E402
import select  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
TOPOLOGIES = ("ring", "loop", "full", "graph")
WARMUP_LAPS = 300
#: The stamp step from one lap to the next: 1 ms, a 1 kHz loop.
LAP_NS = 1_000_000
#: Wall time after which the plant sends a lap again (a first message sent before its reader
#: was matched is lost; the stamp check lets only the newest lap's answer count).
RESEND_S = 0.5
CLK_TCK = os.sysconf("SC_CLK_TCK")

#: role -> the topics it publishes, per topology (subscriptions follow from these).
PUBLISHES = {
    "ring": {"plant": ("state",), "controller": ("cmd",), "fault": ("applied",)},
    "loop": {"plant": ("state", "clock"), "reference": ("ref",), "controller": ("cmd",), "fault": ("applied",)},
    "full": {"plant": ("state", "clock"), "reference": ("ref",), "controller": ("cmd", "cstate"),
             "fault": ("applied",), "recorder": ()},
}
#: role -> the project's executable that a variant <topology>+<role> runs in its place.
REAL = {"reference": "reference", "controller": "lqr_controller", "fault": "fault_injector", "recorder": "recorder"}
#: role -> (topic it answers, topics it only reads).
READS = {"plant": ("applied", ()), "reference": ("clock", ()), "controller": ("state", ("ref",)),
         "fault": ("cmd", ()), "recorder": (None, ("state", "clock", "ref", "cmd", "cstate", "applied"))}


def topic_table():
    """topic key -> (ROS name, message class, one sample's CDR bytes), in the contract's own
    layout (``messages.RawSample``, what the nodes publish and read in place)."""
    from heli_2dof.contract import messages as m
    from heli_2dof.contract import topics as tp

    names = {"state": tp.JOINT_STATES, "clock": tp.CLOCK, "ref": tp.REFERENCE, "cmd": tp.VOLTAGE_CMD,
             "cstate": tp.CONTROLLER_STATE, "applied": tp.VOLTAGE_APPLIED}
    out = {}
    for k, topic in names.items():
        signals = [f"signal_{i}" for i in range(12)] if k == "cstate" else ()
        make, n = m.sample_layout(topic, signals)
        values = [0.25] * n
        out[k] = (topic, type(make(0, values)), m.RawSample.of(topic, signals).fill(1_000_000, values))
    return out


def readers(topology: str, topic: str) -> int:
    """How many of the topology's roles read ``topic``."""
    roles = PUBLISHES[topology]
    return sum(r in roles and (READS[r][0] == topic or topic in READS[r][1]) for r in READS)


# ----------------------------------------------------------------------------- one bare node
def run_role(role: str, topology: str, seconds: float) -> int:
    """The body of one bare node process; the plant prints its figures as one JSON line."""
    import rclpy
    from rclpy.task import Future
    from rclpy.signals import SignalHandlerOptions

    from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_OUT, QOS_RECORD
    from heli_2dof.ros.nodes.spin import make_executor

    table = topic_table()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f"floor_{role}")
    pubs = {k: node.create_publisher(table[k][1], table[k][0], QOS_OUT) for k in PUBLISHES[topology][role]}
    body = {k: table[k][2][12:] for k in pubs}  # the bytes after the encapsulation and the stamp
    head = {k: table[k][2][:4] for k in pubs}
    counts: dict[str, int] = {}

    def send(stamp: bytes) -> None:  # stamp: the 8 bytes of sec, nanosec
        for k, pub in pubs.items():
            pub.publish(head[k] + stamp + body[k])

    answer, also = READS[role]
    published = {k for ks in PUBLISHES[topology].values() for k in ks}  # the topology's topics
    done = []
    finish = Future()  # the spin ends when it completes (as run_nodes' slices: no spin_once per event)
    if role == "plant":
        lap = [0, 0.0, None]  # lap number, wall time of its send, wall time timing began

        def stamp(k: int) -> bytes:  # lap k at t = k ms
            sec, ns = divmod(k * LAP_NS, 1_000_000_000)
            return sec.to_bytes(4, "little") + ns.to_bytes(4, "little")

        def send_lap() -> None:
            lap[1] = time.perf_counter()
            send(stamp(lap[0]))

        def on_applied(data: bytes) -> None:
            if data[4:12] != stamp(lap[0]) or done:
                return  # the answer to a resent lap
            lap[0] += 1
            if lap[0] == WARMUP_LAPS:
                lap[2] = time.perf_counter()
                print("timing", flush=True)
            elif lap[2] is not None and time.perf_counter() - lap[2] >= seconds:
                wall = time.perf_counter() - lap[2]
                print(json.dumps({"laps": lap[0] - WARMUP_LAPS, "wall_s": wall}), flush=True)
                done.append(True)
                finish.set_result(True)
                return
            send_lap()

        node.create_subscription(table["applied"][1], table["applied"][0], on_applied, QOS_LOOP, raw=True)

        go = []

        def kick() -> None:  # the first lap once the driver says go; a lap again when it was lost
            if not go and select.select([sys.stdin], [], [], 0)[0] and sys.stdin.readline().strip() == "go":
                go.append(True)
            if go and not done and time.perf_counter() - lap[1] > RESEND_S:
                send_lap()

        node.create_timer(0.1, kick)
    else:
        if role == "reference":  # the preview of the reference node: with clock k, the reference of k + 1
            first = [True]

            def on_clock(data: bytes) -> None:
                sec, ns = int.from_bytes(data[4:8], "little"), int.from_bytes(data[8:12], "little")
                if first:
                    send(data[4:12])
                    first.clear()
                sec, ns = divmod(sec * 1_000_000_000 + ns + LAP_NS, 1_000_000_000)
                send(sec.to_bytes(4, "little") + ns.to_bytes(4, "little"))

            node.create_subscription(table[answer][1], table[answer][0], on_clock, QOS_LOOP, raw=True)
        elif answer is not None:
            node.create_subscription(table[answer][1], table[answer][0], lambda data: send(data[4:12]), QOS_LOOP,
                                     raw=True)
        for k in (k for k in also if k in published):
            if role == "recorder":
                counts[k] = 0

                def count(data: bytes, k=k) -> None:
                    counts[k] += 1

                node.create_subscription(table[k][1], table[k][0], count, QOS_RECORD, raw=True)
            else:
                node.create_subscription(table[k][1], table[k][0], lambda data: None, QOS_LOOP, raw=True)
    subs = [sub for sub in node.subscriptions]
    announced = []

    def announce() -> None:  # "ready" once this node's own writers and readers have all matched
        if not announced and all(p.get_subscription_count() >= readers(topology, k) for k, p in pubs.items()) \
                and all(sub.get_publisher_count() >= 1 for sub in subs):
            announced.append(True)
            print("ready", flush=True)

    node.create_timer(0.05, announce)
    executor = make_executor()
    executor.add_node(node)

    def on_signal(*_) -> None:
        if not finish.done():
            finish.set_result(False)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    while not finish.done():
        executor.spin_until_future_complete(finish, timeout_sec=0.5)
    if counts:  # the bare recorder: drain what is still queued, then report what it read
        while True:
            before = sum(counts.values())
            executor.spin_once(timeout_sec=0.2)
            if sum(counts.values()) == before:
                break
        print(json.dumps({"received": counts}), flush=True)
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# ----------------------------------------------------------------------------- the driver
def cpu_s(pid: int) -> float:
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def real_params(log_dir: Path) -> Path:
    """The params file ``heli run --lockstep`` writes for config/paper.yaml, LQR, 1 kHz."""
    import yaml

    from heli_2dof.ros import launcher
    from heli_2dof.sim.config import load_config

    cfg = load_config(REPO / "config" / "paper.yaml")
    params = launcher.node_params(cfg, "lqr", mode="lockstep", rate_hz=1000.0, duration_s=3600.0,
                                  bag=log_dir / "real_bag", overwrite=True)
    path = log_dir / "real_params.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def variant(spec: str) -> tuple[str, frozenset]:
    """``<topology>[+<role>...]`` -> (topology, the roles run by the project's nodes); ValueError
    naming what is wrong."""
    base, *real = spec.split("+")
    if base not in TOPOLOGIES or (real and base == "graph"):
        raise ValueError(f"{spec!r}: expected one of {', '.join(TOPOLOGIES)}, or <topology>+<role>... with a "
                         f"topology of {', '.join(PUBLISHES)}")
    for role in real:
        if role not in REAL or role not in PUBLISHES[base]:
            raise ValueError(f"{spec!r}: role {role!r} is not one of {base}'s "
                             f"({', '.join(r for r in PUBLISHES[base] if r in REAL)})")
    return base, frozenset(real)


def bare_once(topology: str, real: frozenset, seconds: float, env: dict, log_dir: Path) -> dict:
    """One run of a bare topology (``real``: roles run by the project's own nodes): its laps
    per second and CPU per lap."""
    from heli_2dof.ros import launcher

    roles = list(PUBLISHES[topology])
    procs: dict[str, subprocess.Popen] = {}
    try:
        for role in roles:
            if role in real:
                cmd = [*launcher.node_command(REAL[role]), "--ros-args", "--params-file", str(real_params(log_dir))]
            else:
                cmd = [sys.executable, __file__, "--role", role, "--topology", topology, "--seconds", str(seconds)]
            procs[role] = subprocess.Popen(
                cmd, env=env, stdout=subprocess.DEVNULL if role in real else subprocess.PIPE,
                stdin=subprocess.PIPE if role == "plant" else subprocess.DEVNULL,
                stderr=open(log_dir / f"{topology}_{role}.log", "w"), text=True)  # noqa: SIM115
        plant = procs["plant"]
        t_start = time.monotonic()
        deadline = time.monotonic() + 60 + 10 * seconds  # discovery, start-up and the timed laps
        # Every bare node says "ready" once its own endpoints have matched; a real node is
        # matched with its bare neighbours through their checks, and given 1 s more.
        waiting = {p.stdout: r for r, p in procs.items() if r not in real}
        while waiting and time.monotonic() < deadline:
            for out in select.select(list(waiting), [], [], 1.0)[0]:
                line = out.readline()
                if not line:
                    raise RuntimeError(f"{topology}: {waiting[out]} exited before its endpoints matched "
                                       f"(status {procs[waiting[out]].wait()})")
                if line.strip() == "ready":
                    waiting.pop(out)
        if waiting:
            raise RuntimeError(f"{topology}: not matched within {deadline - t_start:.0f} s: "
                               f"{', '.join(sorted(waiting.values()))}")
        if real:
            time.sleep(1.0)
        plant.stdin.write("go\n")
        plant.stdin.flush()
        cpu0 = result = None
        while result is None and time.monotonic() < deadline:  # "timing", then the JSON figures
            if not select.select([plant.stdout], [], [], 1.0)[0]:
                continue
            line = plant.stdout.readline()
            if not line:
                break  # the plant exited
            if line.strip() == "timing":
                cpu0 = {r: cpu_s(p.pid) for r, p in procs.items()}
            elif line.startswith("{"):
                cpu1 = {r: cpu_s(p.pid) for r, p in procs.items()}
                result = json.loads(line)
        if result is None or cpu0 is None:
            codes = {r: p.poll() for r, p in procs.items()}
            tail = " | ".join((log_dir / f"{topology}_plant.log").read_text(errors="replace").splitlines()[-3:])
            raise RuntimeError(f"{topology}: the plant gave no figures within {deadline - t_start:.0f} s "
                               f"(exit codes {codes}; plant log: {tail or 'empty'})")
        laps = result["laps"]
        out = {"rate": laps / result["wall_s"], "cpu_ms_per_lap": {r: 1e3 * (cpu1[r] - cpu0[r]) / laps for r in roles}}
        out["cpu_ms_per_lap"]["all"] = sum(out["cpu_ms_per_lap"].values())
        if "recorder" in procs and "recorder" not in real:
            procs["recorder"].send_signal(signal.SIGINT)
            text, _ = procs["recorder"].communicate(timeout=30)
            received = out["recorder_received"] = json.loads(text.strip().splitlines()[-1])["received"]
            # every lap from the first on, the warm-up included, reached it on every topic
            out["recorder_missed"] = max(0, WARMUP_LAPS + laps - min(received.values()))
        return out
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def graph_once(seconds: float, domain_id: int, log_dir: Path) -> dict:
    """``heli run --lockstep --compose none`` for ``seconds`` of sim time at 1 kHz."""
    from heli_2dof.analysis.bagdata import last_statuses

    bag = log_dir / "graph_bag"
    cmd = [sys.executable, "-m", "heli_2dof.cli.main", "run", "--lockstep", "--compose", "none", "--config",
           str(REPO / "config" / "paper.yaml"), "--controller", "lqr", "--rate", "1000", "--duration", str(seconds),
           "--bag", str(bag), "--overwrite", "--domain-id", str(domain_id)]
    with open(log_dir / "graph.log", "w") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO).returncode
    if rc != 0:
        raise RuntimeError(f"graph: heli run exited {rc} (log {log_dir / 'graph.log'})")
    values = last_statuses(bag, ["heli/plant_sim"])["heli/plant_sim"][0]
    return {"rate": float(values["steps_per_wall_s"])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="timed wall seconds of each bare run; sim "
                    "seconds of each graph run (default 5)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--topologies", default=",".join(TOPOLOGIES), help=f"comma-separated variants: "
                    f"{', '.join(TOPOLOGIES)}, or <topology>+<role>... with the project's node for each role "
                    f"({', '.join(REAL)})")
    ap.add_argument("--cpu-dma-latency", type=int, default=0, metavar="US",
                    help="held on /dev/cpu_dma_latency during the runs, as benchmarks/loop.py (-1: the system's)")
    ap.add_argument("--domain-id", type=int, default=None)
    ap.add_argument("--json", metavar="PATH", help="the figures as JSON (- for stdout)")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--topology", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        return run_role(args.role, args.topology, args.seconds)
    topologies = [t.strip() for t in args.topologies.split(",") if t.strip()]
    if not topologies:
        ap.error("--topologies: none given")
    for t in topologies:
        try:
            variant(t)
        except ValueError as exc:
            ap.error(f"--topologies: {exc}")
    if args.seconds <= 0 or args.repeats < 1:
        ap.error("--seconds must be > 0 and --repeats >= 1")

    from heli_2dof.ros import launcher
    from heli_common.domains import reserve_domain

    try:
        _machine.check_dma_latency(args.cpu_dma_latency)
    except ValueError as exc:
        ap.error(str(exc))
    _machine.hold_dma_latency(args.cpu_dma_latency)
    domain = args.domain_id if args.domain_id is not None else reserve_domain()
    env = launcher.graph_env(domain)
    load0 = os.getloadavg()
    print(f"machine: {_machine.cpu_model()}, {_machine.usable_cpus()} usable CPUs; load {load0[0]:.2f} at start; "
          f"ROS_DOMAIN_ID {domain}", file=sys.stderr, flush=True)
    runs: dict[str, list[dict]] = {t: [] for t in topologies}
    with tempfile.TemporaryDirectory(prefix="heli_floor_") as tmp:
        for i in range(args.repeats):
            for t in topologies:
                r = graph_once(args.seconds, domain, Path(tmp)) if t == "graph" else \
                    bare_once(*variant(t), args.seconds, env, Path(tmp))
                runs[t].append(r)
                print(f"repeat {i + 1}/{args.repeats} {t}: {r['rate']:.0f} laps/s", file=sys.stderr, flush=True)
    load1 = os.getloadavg()

    def med(xs):
        return statistics.median(xs) if xs else float("nan")

    print(f"\nlockstep floor, one process per node ({_machine.usable_cpus()} CPUs, {_machine.cpu_model()}); "
          f"load {load0[0]:.2f} -> {load1[0]:.2f}; {args.repeats} x {args.seconds:g} s; medians (min..max)\n")
    roles = ("plant", "reference", "controller", "fault", "recorder")
    width = max(8, *map(len, topologies))
    print(f"{'variant':{width}} {'laps/s':>16} {'x 1 kHz':>8}   CPU ms per lap: " + " ".join(f"{r:>10}" for r in roles)
          + f" {'all':>6}")
    summary = {}
    for t in topologies:
        rates = [r["rate"] for r in runs[t]]
        cpu = {k: med([r["cpu_ms_per_lap"][k] for r in runs[t] if "cpu_ms_per_lap" in r])
               for k in (*roles, "all") if any(k in r.get("cpu_ms_per_lap", {}) for r in runs[t])}
        summary[t] = {"rate_median": med(rates), "rates": rates, "cpu_ms_per_lap": cpu,
                      "recorder_received": [r.get("recorder_received") for r in runs[t] if "recorder_received" in r],
                      "recorder_missed": [r["recorder_missed"] for r in runs[t] if "recorder_missed" in r]}
        cells = " ".join(f"{cpu[r]:10.3f}" if r in cpu else f"{'-':>10}" for r in roles)
        line = f"{t:{width}} {med(rates):6.0f} ({min(rates):.0f}..{max(rates):.0f}) {med(rates) / 1000:7.2f}x"
        print(f"{line}   {'':15} {cells} {cpu['all']:6.2f}" if cpu else line)
    missed = {t: sum(r.get("recorder_missed", 0) for r in runs[t]) for t in topologies}
    if any(missed.values()):
        print("\nwarning: the bare recorder missed laps (" + ", ".join(f"{t} {n}" for t, n in missed.items() if n)
              + "): those variants carried less traffic than the graph")
    if "graph" in summary and "full" in summary:
        print(f"\ngraph / full (the nodes' own work against the bare traffic): "
              f"{summary['graph']['rate_median'] / summary['full']['rate_median']:.2f}")
    if args.json:
        _machine.write_json(args.json, {"load": [load0[0], load1[0]], "seconds": args.seconds, "variants": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
