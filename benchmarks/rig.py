#!/usr/bin/env python3
"""The rig driver in real time beside plant_sim: deadline misses, latency and tracking.

    .venv/bin/python benchmarks/rig.py                     # 3 rounds x 20 s at 500 Hz
    .venv/bin/python benchmarks/rig.py --rounds 5 --duration 10 --rate 1000

Each round runs, one after another, the real command lines

* ``sim``:  ``heli run --realtime --config config/quanser.yaml``
* ``rig``:  the same with ``--rig --arm`` (the driver on its emulated card, composed with the
  loop as plant_sim is: heli run's default composition)
* ``rig, compose none``: the same with ``--compose none`` (every node a process of its own:
  each sample's answer crosses two DDS hops between processes)

so that the variants see the same machine.  The figures come from the plant's final
``heli/plant_sim`` status in each bag (``deadline_misses``, ``latency_p99_ms``,
``skipped_periods``) and from :func:`heli_2dof.analysis.metrics.metrics` (RMS tracking error
before the fault); the medians over each variant's completed runs are printed, with the
load average at the start and the end.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import _machine  # noqa: E402 - benchmarks/ is sys.path[0] when a benchmark runs as a script
from realtime import num, statuses  # noqa: E402
from heli_2dof.analysis.metrics import load_run, metrics  # noqa: E402

VARIANTS = {"sim": [], "rig": ["--rig", "--arm"], "rig, compose none": ["--rig", "--arm", "--compose", "none"]}


def one_run(extra: list[str], rate: float, duration: float, bag: Path) -> dict:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "run", "--realtime", "--rate", f"{rate:g}",
                        "--duration", f"{duration:g}", "--config", "config/quanser.yaml", "--bag", str(bag), *extra],
                       capture_output=True, text=True, env=env, cwd=REPO)
    out = {"exit": r.returncode, "status": "no bag"}
    try:
        plant, run = statuses(bag)
        m = metrics(load_run(bag))
    except Exception as exc:  # noqa: BLE001 - the run failed before recording
        out["message"] = f"{exc.__class__.__name__}: {r.stderr.strip()[-200:]}"
        return out
    out.update(status=run.get("status", "?"), steps=num(plant, "steps"), misses=num(plant, "deadline_misses"),
               p99_ms=num(plant, "latency_p99_ms"), skipped=num(plant, "skipped_periods"),
               pitch_rmse=m["axes"]["pitch"]["pre"]["rmse_deg"], yaw_rmse=m["axes"]["yaw"]["pre"]["rmse_deg"])
    shutil.rmtree(bag, ignore_errors=True)
    return out


def median(runs: list[dict], key: str) -> float | None:
    """The median over the completed runs (a failed run's figures are not a real-time run's)."""
    values = [r[key] for r in runs if r.get("status") == "completed" and r.get(key) is not None]
    return statistics.median(values) if values else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--json", metavar="PATH", help="also write every run's figures as JSON")
    args = ap.parse_args(argv)
    print(f"machine: {_machine.cpu_model()}, {_machine.usable_cpus()} usable cores; load average at start "
          f"{os.getloadavg()[0]:.2f}")
    results: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="heli_rig_bench") as tmp:
        for i in range(args.rounds):
            for name, extra in VARIANTS.items():
                r = one_run(extra, args.rate, args.duration, Path(tmp) / f"{i}_{len(results[name])}_{name[:3]}")
                results[name].append(r)
                print(f"  round {i + 1} {name:<18} {r['status']}; misses {r.get('misses')} of {r.get('steps')}, "
                      f"p99 {r.get('p99_ms')} ms, skipped {r.get('skipped')}, RMSE pitch {r.get('pitch_rmse')} "
                      f"yaw {r.get('yaw_rmse')} deg", file=sys.stderr, flush=True)
    n = round(args.rate * args.duration)
    print(f"\nheli run --realtime --rate {args.rate:g} --duration {args.duration:g}, config/quanser.yaml, "
          f"{args.rounds} rounds (medians; {n} samples per run)")
    print(f"{'variant':<20}{'completed':>10}{'misses':>9}{'p99 ms':>9}{'skipped':>9}{'pitch deg':>11}{'yaw deg':>9}")
    for name, runs in results.items():
        done = sum(r["status"] == "completed" for r in runs)
        cells = [median(runs, k) for k in ("misses", "p99_ms", "skipped", "pitch_rmse", "yaw_rmse")]
        text = ["-" if c is None else f"{c:g}" if i != 3 and i != 4 else f"{c:.3f}" for i, c in enumerate(cells)]
        print(f"{name:<20}{f'{done}/{len(runs)}':>10}{text[0]:>9}{text[1]:>9}{text[2]:>9}{text[3]:>11}{text[4]:>9}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        _machine.write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
