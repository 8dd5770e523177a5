#!/usr/bin/env python3
"""A storm of parameter requests on ``plant_sim`` during a real-time run, with and without
``parameter_requests_per_s`` (docs/nodes.md, "Parameter services").

    .venv/bin/python benchmarks/param_storm.py                  # 3 pairs x 10 s at 500 Hz
    .venv/bin/python benchmarks/param_storm.py --pairs 1 --calls 9000 --duration 10

Each pair runs ``heli run --realtime --rate R --duration D`` (config/realtime.yaml, adaptive,
the loop composed) twice, alternated: once with the default limit and once with
``--set plant_sim.parameter_requests_per_s=0`` (no limit), and a baseline without a storm
first.  Once the plant reports ``running``, a client process on the run's domain sends
``--calls`` requests to ``/plant_sim`` (describe, list and set of ``command_timeout_s`` to its
own value, in turn), ``--inflight`` at a time, as fast as they are answered.  The figures
come from the bag's last ``heli/plant_sim`` and ``heli/run`` statuses: skipped and late
periods, command timeouts, the step timer's late p99, the requests the plant served and
refused, and the run's status (and warnings); the client reports how long the storm took.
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


def client(calls: int, inflight: int) -> int:
    """The storm: ``calls`` requests to /plant_sim once its status says running; prints JSON."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.msg import Parameter, ParameterType
    from rcl_interfaces.srv import DescribeParameters, ListParameters, SetParameters

    from heli_2dof.ros.nodes.common import QOS_STATUS

    rclpy.init(args=[])
    node = rclpy.create_node("param_storm")
    running = []
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda msg: running.extend(
        1 for st in msg.status if st.name == "heli/plant_sim"
        and {kv.key: kv.value for kv in st.values}.get("state") == "running"), QOS_STATUS)
    clients = [node.create_client(DescribeParameters, "/plant_sim/describe_parameters"),
               node.create_client(ListParameters, "/plant_sim/list_parameters"),
               node.create_client(SetParameters, "/plant_sim/set_parameters")]
    p = Parameter(name="command_timeout_s")
    p.value.type, p.value.double_value = ParameterType.PARAMETER_DOUBLE, 0.5
    requests = [DescribeParameters.Request(names=["command_timeout_s", "mode"]), ListParameters.Request(),
                SetParameters.Request(parameters=[p])]
    deadline = time.monotonic() + 120
    while not running and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    for c in clients:
        c.wait_for_service(timeout_sec=30)
    t0 = time.monotonic()
    sent = answered = refused_sets = 0
    pending = []
    while answered < calls and time.monotonic() - t0 < 300:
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
                      "refused_sets": refused_sets}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def one_run(label: str, rate: float, duration: float, storm: dict | None, extra: list[str], tmp: Path,
            i: int) -> dict:
    from heli_2dof.ros.launcher import reserve_domain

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
          "| requests served / refused | storm s |")
    print("|---|---:|---:|---|---|---|---|---|---|")
    for label in ("no storm", "storm, limited", "storm, no limit"):
        rs = [r for r in results if r["label"] == label]

        def span(key):
            vals = [r[key] for r in rs if r.get(key) is not None]
            return f"{min(vals):g} to {max(vals):g}" if vals else "n/a"

        served = [f"{r['parameter_requests_served']:g}/{r['parameter_requests_refused']:g}" for r in rs
                  if r.get("parameter_requests_served") is not None]
        print(f"| {label} | {len(rs)} | {sum(r['exit'] == 0 for r in rs)} | {span('skipped_periods')} | "
              f"{span('late_periods')} | {span('command_timeouts')} | {span('tick_late_p99_ms')} | "
              f"{', '.join(served) or 'n/a'} | {span('storm_s')} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
