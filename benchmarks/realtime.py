#!/usr/bin/env python3
"""Real-time acceptance figures: ``heli run --realtime``, default config (adaptive).

    .venv/bin/python benchmarks/realtime.py                      # 10 runs x 20 s at 500 Hz and 1 kHz
    .venv/bin/python benchmarks/realtime.py --hog                # the same with a CPU hog on one core
    .venv/bin/python benchmarks/realtime.py --runs 3 --duration 5 --rates 500 -- --rt-priority 50

Each run is the real command line, ``heli run --realtime --rate R --duration D --bag B``
(config/realtime.yaml, adaptive controller, heli run's default composition unless
``--compose``), run one after another.  The figures come from the plant's final
``heli/plant_sim`` status in each bag (keys ``steps``, ``deadline_misses``,
``latency_p99_ms``) and the run's ``heli/run`` status:

* diverged: runs whose ``heli/run`` status is not ``completed`` (state bounds, arming timeout,
  a failed node);
* misses: sum of deadline_misses / sum of steps over the runs, and the worst run;
* p99: the median and the worst of the runs' latency_p99_ms;
* late % and skipped %: periods whose step ran more than a period late (rcl's timer skipped
  them), stepped at once to keep to the wall clock (``late_periods``), and those beyond the
  plant's catch-up limit, by which the plant fell behind (``skipped_periods``), over the
  steps; late p99: the median of the runs' ``tick_late_p99_ms``, how late the step ran after
  its due time.  With
  heli run's default composition the loop closes within the plant's step callback
  (intra-process delivery, docs/nodes.md, "Composition and real-time settings"), so a
  deadline miss needs a chain that did not finish; these two columns show how well the step
  itself keeps time.

``HELI_INTRA_PROCESS=off .venv/bin/python benchmarks/realtime.py`` measures the same with the
messages between the composed nodes through DDS.

``--hog`` starts a busy-looping process at normal priority pinned to CPU 0 for the whole
benchmark (the acceptance's "CPU hog on one core").  The machine's load average is printed
at the start and the end (``os.getloadavg``, as ``uptime`` shows it): figures measured on a
loaded machine say so.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import _machine  # noqa: E402 - benchmarks/ is sys.path[0] when a benchmark runs as a script
from heli_2dof.analysis.bagdata import last_statuses  # noqa: E402

GOALS = {500.0: (0.001, 1.0), 1000.0: (0.01, 1.0)}  # rate: (miss rate, p99 ms); 1 kHz goal 0.1 %
GOAL_HOG_MISS = 0.01


def statuses(bag: Path) -> tuple[dict, dict]:
    found = last_statuses(bag, ["heli/plant_sim", "heli/run"])
    plant = found.get("heli/plant_sim", ({}, ""))[0]
    run_values, message = found.get("heli/run", ({}, ""))
    return plant, (run_values | {"message": message} if "heli/run" in found else {})


def num(d: dict, key: str) -> float | None:
    try:
        return float(d[key])
    except (KeyError, ValueError):
        return None


def one_run(rate: float, duration: float, extra: list[str], tmp: Path, i: int) -> dict:
    bag = tmp / f"r{rate:g}_{i}"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "run", "--realtime", "--rate", f"{rate:g}",
                        "--duration", f"{duration:g}", "--bag", str(bag), *extra],
                       capture_output=True, text=True, env=env, cwd=REPO)
    out = {"rate_hz": rate, "exit": r.returncode, "wall_s": time.monotonic() - t0}
    try:
        plant, run = statuses(bag)
    except Exception as exc:  # noqa: BLE001 - no bag: the run failed before recording
        plant, run = {}, {"status": f"no bag ({exc.__class__.__name__})"}
    out.update(status=run.get("status", "?"), message=run.get("message", "") or r.stderr.strip()[-200:],
               steps=num(plant, "steps"), misses=num(plant, "deadline_misses"), p99_ms=num(plant, "latency_p99_ms"),
               median_ms=num(plant, "latency_median_ms"), arm_s=num(plant, "arm_s"),
               skipped=num(plant, "skipped_periods"), late=num(plant, "late_periods"),
               late_p99_ms=num(plant, "tick_late_p99_ms"))
    shutil.rmtree(bag, ignore_errors=True)
    tag = "ok" if out["status"] == "completed" else f"DIVERGED/FAILED ({out['status']}: {out['message'][:120]})"
    print(f"  [{time.strftime('%H:%M:%S')}] {rate:>5g} Hz run {i + 1}: {tag}; steps {out['steps']}, misses "
          f"{out['misses']}, p99 {out['p99_ms']} ms, median {out['median_ms']} ms, armed in {out['arm_s']} s, "
          f"late periods {out['late']}, skipped {out['skipped']}, step timer late p99 {out['late_p99_ms']} ms",
          file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rates", default="500,1000")
    ap.add_argument("--hog", action="store_true", help="a busy loop at normal priority on CPU 0 meanwhile")
    ap.add_argument("--json", metavar="PATH", help="also write every run's figures as JSON")
    ap.add_argument("heli_run_args", nargs="*", help="more heli run options after --, e.g. -- --rt-priority 50")
    args = ap.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    load0 = os.getloadavg()
    print(f"machine: {os.cpu_count()} CPUs; load average {load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f} at start",
          file=sys.stderr, flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="heli_rt_bench_"))
    hog_proc = _machine.hog() if args.hog else None
    results: dict[float, list[dict]] = {rate: [] for rate in rates}
    try:
        for rate in rates:
            for i in range(args.runs):
                results[rate].append(one_run(rate, args.duration, args.heli_run_args, tmp, i))
    finally:
        if hog_proc is not None:
            hog_proc.kill()
            hog_proc.wait()
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    print(f"\nheli run --realtime, config/realtime.yaml (adaptive){' ' + ' '.join(args.heli_run_args) if args.heli_run_args else ''}"
          f"{', CPU hog on CPU 0' if args.hog else ''}")
    print(f"load average {load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f} at start, "
          f"{load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f} at end ({os.cpu_count()} CPUs)\n")
    print(f"{'rate':>7} {'runs x s':>10} {'diverged':>9} {'misses %':>9} {'worst %':>8} {'p99 ms':>8} "
          f"{'worst p99':>10} {'median ms':>10} {'late %':>7} {'skipped %':>10} {'late p99':>9}  goal")
    for rate in rates:
        rs = results[rate]
        steps = sum(r["steps"] or 0 for r in rs)
        misses = sum(r["misses"] or 0 for r in rs)
        bad = sum(r["status"] != "completed" for r in rs)
        worst = max(((r["misses"] or 0) / r["steps"] for r in rs if r["steps"]), default=None)
        p99s = [r["p99_ms"] for r in rs if r["p99_ms"] is not None]
        meds = [r["median_ms"] for r in rs if r["median_ms"] is not None]
        skipped = sum(r.get("skipped") or 0 for r in rs)
        late = sum(r.get("late") or 0 for r in rs)
        lates = [r["late_p99_ms"] for r in rs if r.get("late_p99_ms") is not None]
        miss_rate = misses / steps if steps else None
        goal_miss, goal_p99 = (GOAL_HOG_MISS, None) if args.hog else GOALS.get(rate, (None, None))
        met = (bad == 0 and miss_rate is not None and (goal_miss is None or miss_rate <= goal_miss)
               and (goal_p99 is None or (p99s and max(p99s) <= goal_p99)))
        goal = f"0 diverged, misses <= {goal_miss * 100:g} %" + (f", p99 <= {goal_p99:g} ms" if goal_p99 else "")
        print(f"{rate:>5g}Hz {len(rs):>4} x {args.duration:<4g} {bad:>9} "
              f"{'n/a' if miss_rate is None else f'{miss_rate * 100:.3f}':>9} "
              f"{'n/a' if worst is None else f'{worst * 100:.2f}':>8} "
              f"{statistics.median(p99s) if p99s else float('nan'):>8.3f} {max(p99s) if p99s else float('nan'):>10.3f} "
              f"{statistics.median(meds) if meds else float('nan'):>10.3f} "
              f"{f'{late / steps * 100:.2f}' if steps else 'n/a':>7} "
              f"{f'{skipped / steps * 100:.3f}' if steps else 'n/a':>10} "
              f"{statistics.median(lates) if lates else float('nan'):>9.3f}  {goal}: {'MET' if met else 'NOT MET'}")
    if args.json:
        Path(args.json).write_text(json.dumps({"load_start": load0, "load_end": load1, "hog": args.hog,
                                               "runs": {f"{k:g}": v for k, v in results.items()}}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
