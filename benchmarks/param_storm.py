#!/usr/bin/env python3
"""A storm of parameter requests on ``plant_sim`` during a real-time run, with and without
``parameter_requests_per_s`` (docs/nodes.md, "Parameter services").

    .venv/bin/python benchmarks/param_storm.py                  # 3 pairs x 10 s at 500 Hz
    .venv/bin/python benchmarks/param_storm.py --pairs 1 --calls 9000 --duration 10
    .venv/bin/python benchmarks/param_storm.py --thread-cost 3000 50   # CPU of the loop's thread per request

Each pair runs ``heli run --realtime --rate R --duration D`` (config/realtime.yaml, adaptive,
the loop composed) twice, alternated: once with the default limit and once with
``--set plant_sim.parameter_requests_per_s=0`` (no limit), and a baseline without a storm
first.  Once the plant reports ``running``, a client process on the run's domain sends
``--calls`` requests to ``/plant_sim`` (describe, list and set of ``command_timeout_s`` to its
own value, in turn), ``--inflight`` at a time, as fast as they are answered, until all are
answered or the run ends.  The figures
come from the bag's last ``heli/plant_sim`` and ``heli/run`` statuses: skipped and late
periods, command timeouts, the step timer's late p99, the requests the plant served and
refused, and the run's status (and warnings); the client reports how long the storm took.

``--thread-cost CALLS RATE`` measures what a request costs the loop's thread itself, apart
from the load of the machine and of the client: plant_sim in this process on an
EventsExecutor thread, ``CALLS`` requests from a second context, the thread's CPU clock
(``pthread_getcpuclockid``) before and after, less its idle CPU; microseconds per request.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from realtime import num, statuses  # noqa: E402 - benchmarks/ is sys.path[0] when run as a script


def storm_requests(node) -> tuple[list, list]:
    """Clients of /plant_sim's describe, list and set services, and one request for each (the
    set puts command_timeout_s to its own value)."""
    from rcl_interfaces.msg import Parameter, ParameterType
    from rcl_interfaces.srv import DescribeParameters, ListParameters, SetParameters

    clients = [node.create_client(DescribeParameters, "/plant_sim/describe_parameters"),
               node.create_client(ListParameters, "/plant_sim/list_parameters"),
               node.create_client(SetParameters, "/plant_sim/set_parameters")]
    p = Parameter(name="command_timeout_s")
    p.value.type, p.value.double_value = ParameterType.PARAMETER_DOUBLE, 0.5
    return clients, [DescribeParameters.Request(names=["command_timeout_s", "mode"]), ListParameters.Request(),
                     SetParameters.Request(parameters=[p])]


def client(calls: int, inflight: int) -> int:
    """The storm: ``calls`` requests to /plant_sim once its status says running; prints JSON."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from heli_2dof.ros.nodes.qos import QOS_STATUS

    rclpy.init(args=[])
    node = rclpy.create_node("param_storm")
    running, ended = [], []

    def on_diag(msg) -> None:
        for st in msg.status:
            if st.name == "heli/run":
                ended.append(1)
            elif st.name == "heli/plant_sim" and {kv.key: kv.value for kv in st.values}.get("state") == "running":
                running.append(1)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, QOS_STATUS)
    clients, requests = storm_requests(node)
    deadline = time.monotonic() + 120
    while not running and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    for c in clients:
        c.wait_for_service(timeout_sec=30)
    t0 = time.monotonic()
    sent = answered = refused_sets = 0
    pending = []
    while answered < calls and not ended:  # the storm ends with the run
        while sent < calls and len(pending) < inflight:
            i = sent % 3
            pending.append((i, clients[i].call_async(requests[i])))
            sent += 1
        rclpy.spin_once(node, timeout_sec=0.05)
        still = []
        for i, f in pending:
            if f.done():
                answered += 1
                if i == 2 and not f.result().results[0].successful:
                    refused_sets += 1
            else:
                still.append((i, f))
        pending = still
    print(json.dumps({"answered": answered, "storm_s": round(time.monotonic() - t0, 2),
                      "refused_sets": refused_sets, "run_ended_first": bool(ended)}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def thread_cost(calls: int, inflight: int, rate: float) -> dict:
    """CPU time of the thread that spins plant_sim (its executor: the loop's thread) per
    parameter request, in this process: plant_sim with ``parameter_requests_per_s = rate`` on
    an EventsExecutor in a thread, a client in a second context sending ``calls`` requests
    (describe, list, set in turn), the thread's CPU clock read before and after."""
    import threading

    import rclpy
    import yaml
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor

    from heli_2dof.ros.nodes.plant_sim import PlantSim

    tmp = Path(tempfile.mkdtemp(prefix="heli_storm_cost_"))
    params = tmp / "p.yaml"
    params.write_text(yaml.safe_dump({"plant_sim": {"ros__parameters": {
        "autostart": False, "duration_s": 1.0, "control_rate_hz": 500.0, "parameter_requests_per_s": rate}}}))
    server_ctx, client_ctx = Context(), Context()
    rclpy.init(args=["--ros-args", "--params-file", str(params)], context=server_ctx)
    rclpy.init(args=[], context=client_ctx)
    plant = PlantSim(context=server_ctx)
    ex = EventsExecutor(context=server_ctx)
    ex.add_node(plant)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.05)

    t = threading.Thread(target=spin, daemon=True)
    t.start()
    cpu = time.pthread_getcpuclockid(t.ident)
    node = rclpy.create_node("param_storm_cost", context=client_ctx)
    cex = SingleThreadedExecutor(context=client_ctx)
    cex.add_node(node)
    clients, requests = storm_requests(node)
    for c in clients:
        c.wait_for_service(timeout_sec=30)
    idle0 = time.clock_gettime(cpu)
    time.sleep(1.0)
    idle = time.clock_gettime(cpu) - idle0  # the thread's own CPU per second without requests
    c0, w0 = time.clock_gettime(cpu), time.monotonic()
    sent = answered = 0
    pending = []
    while answered < calls:
        while sent < calls and len(pending) < inflight:
            pending.append(clients[sent % 3].call_async(requests[sent % 3]))
            sent += 1
        cex.spin_once(timeout_sec=0.05)
        done = [f for f in pending if f.done()]
        answered += len(done)
        pending = [f for f in pending if not f.done()]
    used, wall = time.clock_gettime(cpu) - c0, time.monotonic() - w0
    limit = plant.parameter_limit.counters() if getattr(plant, "parameter_limit", None) else {}
    stop.set()
    t.join(timeout=5)
    for n, ctx in ((node, client_ctx), (plant, server_ctx)):
        n.destroy_node()
        rclpy.try_shutdown(context=ctx)
    shutil.rmtree(tmp, ignore_errors=True)
    return {"limit": rate, "calls": calls, "wall_s": round(wall, 2), "thread_cpu_s": round(used, 3),
            "us_per_request": round((used - idle * wall) / calls * 1e6, 1), "idle_cpu_per_s": round(idle, 4),
            **limit}


def one_run(label: str, rate: float, duration: float, storm: dict | None, extra: list[str], tmp: Path,
            i: int) -> dict:
    from heli_common.domains import reserve_domain

    bag = tmp / f"{label}_{i}"
    domain = reserve_domain()
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain))
    run = subprocess.Popen([sys.executable, "-m", "heli_2dof.cli.main", "run", "--realtime", "--rate", f"{rate:g}",
                            "--duration", f"{duration:g}", "--bag", str(bag), "--domain-id", str(domain), *extra],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    storm_out = {}
    if storm is not None:
        c = subprocess.run([sys.executable, __file__, "--client", str(storm["calls"]), str(storm["inflight"])],
                           capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
        lines = [ln for ln in c.stdout.splitlines() if ln.startswith("{")]
        storm_out = json.loads(lines[-1]) if lines else {"client_error": c.stderr.strip()[-200:]}
    stdout, stderr = run.communicate(timeout=900)
    plant, status = statuses(bag) if (bag / "metadata.yaml").is_file() else ({}, {})
    out = {"label": label, "exit": run.returncode, "status": status.get("status", "?"),
           "warnings": status.get("warnings", ""), **storm_out}
    for key in ("steps", "skipped_periods", "late_periods", "command_timeouts", "deadline_misses",
                "tick_late_p99_ms", "parameter_requests_served", "parameter_requests_refused"):
        out[key] = num(plant, key)
    shutil.rmtree(bag, ignore_errors=True)
    print(f"  [{time.strftime('%H:%M:%S')}] {label} {i + 1}: exit {out['exit']} {out['status']}"
          f"{' (warnings)' if out['warnings'] else ''}; steps {out['steps']}, skipped {out['skipped_periods']}, "
          f"late {out['late_periods']}, command timeouts {out['command_timeouts']}, deadline misses "
          f"{out['deadline_misses']}, step late p99 {out['tick_late_p99_ms']} ms; requests served "
          f"{out['parameter_requests_served']}, refused {out['parameter_requests_refused']}; storm {storm_out}",
          file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--client"]:
        return client(int(argv[1]), int(argv[2]))
    if argv[:1] == ["--thread-cost"]:  # --thread-cost CALLS RATE
        print(json.dumps(thread_cost(int(argv[1]), 16, float(argv[2]))), flush=True)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--calls", type=int, default=9000)
    ap.add_argument("--inflight", type=int, default=16)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    print(f"machine: {os.cpu_count()} CPUs; load average {load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f} at start",
          file=sys.stderr, flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="heli_storm_bench_"))
    storm = {"calls": args.calls, "inflight": args.inflight}
    results = []
    try:
        for i in range(args.pairs):
            results.append(one_run("no storm", args.rate, args.duration, None, [], tmp, i))
            results.append(one_run("storm, limited", args.rate, args.duration, storm, [], tmp, i))
            results.append(one_run("storm, no limit", args.rate, args.duration, storm,
                                   ["--set", "plant_sim.parameter_requests_per_s=0"], tmp, i))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    print(f"load average {load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f} at the end", file=sys.stderr)
    print("| variant | runs | exit 0 | skipped periods | late periods | command timeouts | step late p99 ms "
          "| requests served / refused | answered in the run | storm s |")
    print("|---|---:|---:|---|---|---|---|---|---|---|")
    for label in ("no storm", "storm, limited", "storm, no limit"):
        rs = [r for r in results if r["label"] == label]

        def span(key):
            vals = [r[key] for r in rs if r.get(key) is not None]
            return f"{min(vals):g} to {max(vals):g}" if vals else "n/a"

        served = [f"{r['parameter_requests_served']:g}/{r['parameter_requests_refused']:g}" for r in rs
                  if r.get("parameter_requests_served") is not None]
        print(f"| {label} | {len(rs)} | {sum(r['exit'] == 0 for r in rs)} | {span('skipped_periods')} | "
              f"{span('late_periods')} | {span('command_timeouts')} | {span('tick_late_p99_ms')} | "
              f"{', '.join(served) or 'n/a'} | {span('answered')} | {span('storm_s')} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
