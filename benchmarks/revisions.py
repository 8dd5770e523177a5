#!/usr/bin/env python3
"""offline.py's figures for two revisions, measured side by side in one run.

    .venv/bin/python benchmarks/revisions.py --against REV              # REV against this tree
    .venv/bin/python benchmarks/revisions.py --against REV --rounds 15 --process-rounds 3 --json out.json

On a shared machine, figures taken in separate invocations move by tens of per cent: the
machine goes through slower and faster spells some minutes long, and an invocation of
offline.py takes minutes.  Here both revisions are measured in the same spells:

* **In-process figures** (the loop, the bag writer, the controller step, the plots): one
  worker process per revision (``git archive REV`` into a temporary directory, run with this
  venv and ``PYTHONPATH`` set to that tree; this tree as it is on disk), both alive for the
  whole run.  Each round asks both workers for each figure in turn, one after the other, the
  order alternating from round to round; a worker times ``--repeats`` calls and answers with
  their median.  The workers compile (or load) their kernels and run each case once first.
* **Per-process figures** (a cold compile with an empty numba cache, the cached load, the
  import, ``heli paper`` end to end): a new process per revision and round, alternated.

The table has, per figure, each revision's median over the rounds, the median of the
per-round ratios (this tree over REV) and the order-statistic 95 % interval of that median.
A figure is within ``--tolerance`` (5 %) when its interval is, beyond it when the whole
interval lies above, and otherwise unresolved.  The workers call the product's own API
(``simulate``, ``write_trajectory``, ``AdaptiveNNFTC.step``, ``plot_run``) as offline.py does,
so REV must have it too.  Single-threaded numerics, as offline.py.  The load average at start
and end is printed.
"""

from __future__ import annotations

import _machine  # benchmarks/ is sys.path[0] when a benchmark runs as a script

_machine.single_threaded_numerics()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from scipy.stats import binom  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
#: offline.py's loop cases: (figure, controller, mode, overrides), 20 s of the paper scenario.
LOOPS = (
    ("loop adaptive sampled, 10 substeps", "adaptive", "sampled", ["adaptive_controller.lambda=0.1"]),
    ("loop adaptive sampled, 1 substep", "adaptive", "sampled",
     ["adaptive_controller.lambda=0.1", "plant_sim.physics_rate_hz=1000.0"]),
    ("loop lqr sampled, 10 substeps", "lqr", "sampled", []),
    ("loop lqr sampled, 1 substep", "lqr", "sampled", ["plant_sim.physics_rate_hz=1000.0"]),
    ("loop adaptive continuous", "adaptive", "continuous", []),
)
IN_PROCESS = (*(name for name, *_ in LOOPS), "bag write, sampled run", "bag write, continuous run",
              "controller step (proposed, 7 nodes)", "plots (plot_run)")
PER_PROCESS = ("kernels, cold compile", "kernels, cached load", "import", "heli paper, end to end")

#: Compile or load every kernel: warm_up, where the revision has it.
WARM = """
try:
    from heli_2dof.sim.closed_loop import warm_up
except ImportError:
    from heli_sim.closed_loop import warm_up
warm_up()
"""
#: The worker: answers one JSON line per request line (a figure's name) with the median wall
#: time in s of ``repeats`` calls.
WORKER = r'''
import contextlib, io, json, statistics, sys, tempfile, time, warnings
from pathlib import Path
import numpy as np
from heli_2dof.analysis.metrics import load_run
from heli_2dof.analysis.plots import plot_run
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.record import write_trajectory
from heli_2dof.sim.runs import simulate
from heli_controller.adaptive import AdaptiveNNFTC
from heli_sim.params import PAPER
LOOPS, REPEATS, tmp = json.loads(sys.argv[1]), int(sys.argv[2]), Path(tempfile.mkdtemp(dir=sys.argv[4]))
reply, sys.stdout = sys.stdout, sys.stderr  # the replies alone on stdout
exec(sys.argv[3])
cfgs = {name: apply_overrides(load_config("config/paper.yaml"), ov) for name, _, _, ov in LOOPS}
def run(name, ctrl, mode):
    with contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return simulate(cfgs[name], ctrl, mode=mode, duration_s=20.0)
runs = {name: run(name, c, m) for name, c, m, _ in LOOPS}
scn_s, traj_s = runs[LOOPS[0][0]]
scn_c, traj_c = runs[LOOPS[-1][0]]
write_trajectory(traj_c, scn_c, tmp / "plotted")
plotted = load_run(tmp / "plotted")
k = int(np.argmin(np.abs(traj_s.t - 5.5)))
law, args = AdaptiveNNFTC(PAPER), (float(traj_s.t[k]), traj_s.y[k].copy(), traj_s.ref(k), traj_s.c[k].copy(), 1e-3)
def bag(traj, scn):
    write_trajectory(traj, scn, tmp / "bag", overwrite=True)
def steps():
    for _ in range(5000):
        law.step(*args)
def plots():
    plot_run(plotted, tmp / "figs")
calls = {name: (lambda name=name, c=c, m=m: run(name, c, m)) for name, c, m, _ in LOOPS}
calls.update({"bag write, sampled run": lambda: bag(traj_s, scn_s),
              "bag write, continuous run": lambda: bag(traj_c, scn_c),
              "controller step (proposed, 7 nodes)": steps, "plots (plot_run)": plots})
for fn in calls.values():
    fn()
print(json.dumps({"ready": True}), file=reply, flush=True)
for line in sys.stdin:
    walls = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        calls[line.strip()]()
        walls.append(time.perf_counter() - t0)
    print(json.dumps({"wall": statistics.median(walls)}), file=reply, flush=True)
'''


def env_for(tree: Path, **extra: str) -> dict:
    return {**os.environ, "PYTHONPATH": str(tree), "MPLBACKEND": "Agg", **extra}


def start_worker(tree: Path, repeats: int, scratch: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", WORKER, json.dumps(LOOPS), str(repeats), WARM, str(scratch)],
                            cwd=tree, env=env_for(tree), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    if not json.loads(proc.stdout.readline() or '{"ready": false}').get("ready"):
        raise SystemExit(f"the worker of {tree} did not start (its error is above)")
    return proc


def ask(proc: subprocess.Popen, figure: str) -> float:
    proc.stdin.write(figure + "\n")
    proc.stdin.flush()
    line = proc.stdout.readline()
    if not line:
        raise SystemExit(f"a worker ended while measuring {figure!r} (its error is above)")
    return json.loads(line)["wall"]


def timed(cmd: list[str], tree: Path, **extra: str) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=tree, env=env_for(tree, **extra), capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} in {tree} failed: {r.stderr.strip()[-300:]}")
    return time.perf_counter() - t0


def per_process(tree: Path, scratch: Path) -> dict:
    """The per-process figures of one revision, in s."""
    warm = [sys.executable, "-c", WARM]
    cache = Path(tempfile.mkdtemp(dir=scratch))
    out = {"kernels, cold compile": timed(warm, tree, NUMBA_CACHE_DIR=str(cache)),
           "kernels, cached load": timed(warm, tree, NUMBA_CACHE_DIR=str(cache)),
           "import": timed([sys.executable, "-c", "import heli_2dof.cli.main, heli_2dof.sim.runs"], tree),
           "heli paper, end to end": timed([sys.executable, "-m", "heli_2dof.cli.main", "paper", "--out",
                                            str(Path(tempfile.mkdtemp(dir=scratch)) / "paper")], tree)}
    shutil.rmtree(cache, ignore_errors=True)
    return out


def median_interval(ratios: list[float]) -> tuple[float, float]:
    """The distribution-free 95 % interval of the median: the order statistics of ranks j and
    n + 1 - j, j the largest rank with P(Binomial(n, 1/2) < j) <= 2.5 %."""
    r, n = sorted(ratios), len(ratios)
    j = 0
    while binom.cdf(j, n, 0.5) <= 0.025:
        j += 1
    return (r[j - 1], r[n - j]) if j >= 1 else (r[0], r[-1])


def table(samples: dict, tolerance: float, against: str) -> bool:
    print(f"\n{'figure (time: lower is better)':42} {against[:12]:>12} {'this tree':>12} {'ratio':>7} "
          f"{'95 % interval':>15}  within {tolerance * 100:g} %")
    every = True
    for figure, pairs in samples.items():
        if not pairs:
            continue
        ratios = [b / a for a, b in pairs]
        lo, hi = median_interval(ratios)
        verdict = _machine.verdict(lo, hi, tolerance)
        every &= verdict == "yes"
        print(f"{figure:42} {statistics.median(a for a, _ in pairs):>12.4g} "
              f"{statistics.median(b for _, b in pairs):>12.4g} {statistics.median(ratios):>7.3f} "
              f"{f'{lo:.3f}-{hi:.3f}':>15}  {verdict} ({len(pairs)} rounds)")
    return every


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", required=True, metavar="REV", help="the revision compared with this tree")
    ap.add_argument("--rounds", type=int, default=15, help="rounds of the in-process figures (default 15)")
    ap.add_argument("--repeats", type=int, default=3, help="calls per figure and round, their median (default 3)")
    ap.add_argument("--process-rounds", type=int, default=3,
                    help="rounds of the per-process figures (default 3; 0: none)")
    ap.add_argument("--tolerance", type=float, default=0.05, help="allowed relative change (default 0.05)")
    ap.add_argument("--json", metavar="PATH", help="also write every sample as JSON")
    args = ap.parse_args(argv)
    if args.rounds < 6 or args.repeats < 1 or args.process_rounds < 0 or args.tolerance < 0:
        ap.error("--rounds >= 6 (a 95 % interval needs them), --repeats >= 1, --process-rounds >= 0 "
                 "and --tolerance >= 0 are required")
    load0 = os.getloadavg()
    scratch = Path(tempfile.mkdtemp(prefix="heli_revisions_"))
    samples: dict[str, list[tuple[float, float]]] = {f: [] for f in (*IN_PROCESS, *PER_PROCESS)}
    workers: list[subprocess.Popen] = []
    try:
        trees = (_machine.export_revision(args.against, scratch / "against"), REPO)
        print(f"starting a worker for {args.against} and for this tree (compile or load, one run of each case)",
              file=sys.stderr, flush=True)
        for tree in trees:
            workers.append(start_worker(tree, args.repeats, scratch))
        for r in range(args.rounds):
            for figure in IN_PROCESS:
                order = (0, 1) if r % 2 == 0 else (1, 0)
                got = {i: ask(workers[i], figure) for i in order}
                samples[figure].append((got[0], got[1]))
            print(f"  round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)
        for w in workers:
            w.stdin.close()
            w.wait()
        for r in range(args.process_rounds):
            order = (0, 1) if r % 2 == 0 else (1, 0)
            got = {i: per_process(trees[i], scratch) for i in order}
            for figure in PER_PROCESS:
                samples[figure].append((got[0][figure], got[1][figure]))
            print(f"  process round {r + 1}/{args.process_rounds} done", file=sys.stderr, flush=True)
    finally:
        for w in workers:  # a worker left by an error or Ctrl-C
            if w.poll() is None:
                w.kill()
                w.wait()
        shutil.rmtree(scratch, ignore_errors=True)
    load1 = os.getloadavg()
    print(f"this tree against {args.against}: {args.rounds} rounds x {args.repeats} calls in process, "
          f"{args.process_rounds} process rounds; {_machine.usable_cpus()} CPUs, load average "
          f"{load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f} at start, {load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f} at end")
    every = table(samples, args.tolerance, args.against)
    print(f"\nwithin {args.tolerance * 100:g} % on every figure: {'yes' if every else 'no'}")
    if args.json:
        _machine.write_json(args.json, {"against": args.against, "load_start": load0, "load_end": load1,
                                        "samples": samples})
    return 0


if __name__ == "__main__":
    sys.exit(main())
