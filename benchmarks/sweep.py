#!/usr/bin/env python3
"""Campaign throughput of ``heli sweep``: one scenario at a time against the batched engine.

    .venv/bin/python benchmarks/sweep.py [--quick] [--json PATH|-]

Throughput is scenario-seconds simulated per wall second (a 20 s scenario at 1 kHz is
20 scenario-seconds), for the acceptance campaign's scenarios (config/realtime.yaml, or
config/paper.yaml with lambda = 0.1 and a 1 kHz physics rate when it is missing; the paper's
bias, loss of effectiveness and bias step; the paper's sine and multisines; 1 kHz):

1. one at a time: ``build_scenario`` + ``heli_2dof.sim.loop.run_sampled`` per scenario;
2. batched in one process: ``heli_2dof.campaign.engine.run_chunk`` (build + ``run_batch``) for
   B = 1, 10, 100, 500, 1000 scenarios;
3. the local process pool on 2 workers: ``run_campaign(workers=2)``, what ``heli sweep`` runs;
4. the projected wall time of the goal campaign, 1000 scenarios x 20 s at 1 kHz, per
   controller (goal: <= 30 s on this 2-core machine); the full run measures it directly.

Machines are shared and noisy: figures are medians over repeats, and the configurations of one
table are run interleaved in each repeat.
"""

from __future__ import annotations

import os

import _machine  # benchmarks/ is sys.path[0] when a benchmark runs as a script

# Single-threaded numerics in this process ("one core"); the pool's workers set it themselves.
_machine.single_threaded_numerics()

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from _machine import cpu_model, usable_cpus, write_json  # noqa: E402
from heli_2dof.campaign.engine import CampaignSpec, draw_scenario, run_campaign, run_chunk, scenario_config  # noqa: E402
from heli_2dof.sim.config import apply_overrides, load_config  # noqa: E402
from heli_2dof.sim.loop import run_sampled  # noqa: E402
from heli_2dof.sim.scenario import build_scenario  # noqa: E402

REALTIME = REPO / "config" / "realtime.yaml"
PAPER = REPO / "config" / "paper.yaml"
FALLBACK = ["adaptive_controller.lambda=0.1", "plant_sim.physics_rate_hz=1000.0"]
FAULTS = ("paper_bias", "loe", "bias_step")
REFERENCES = ("sine", "multisine")
CONTROLLERS = ("adaptive", "lqr_i")
RATE_HZ = 1000.0
SEED = 2026
GOAL = {"scenarios": 1000, "duration_s": 20.0, "wall_s": 30.0}
BATCH_SIZES = (1, 10, 100, 500, 1000)


def median(xs):
    return statistics.median(xs)


def machine() -> dict:
    import dask
    import scipy

    return {
        "nproc": os.cpu_count(), "usable_cpus": usable_cpus(), "cpu": cpu_model() or platform.processor(),
        "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
        "dask": dask.__version__, "platform": platform.platform(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"), "loadavg_start": list(os.getloadavg()),
    }


def base_config() -> tuple[dict, str]:
    if REALTIME.is_file():
        return load_config(REALTIME), "config/realtime.yaml"
    return apply_overrides(load_config(PAPER), FALLBACK), "config/paper.yaml --set " + " ".join(FALLBACK)


def spec(n: int, duration_s: float) -> CampaignSpec:
    onset = (min(3.0, duration_s * 0.3), min(8.0, duration_s * 0.6))
    return CampaignSpec(n, SEED, RATE_HZ, duration_s, FAULTS, REFERENCES, onset).validated()


def diverged(arrays: dict) -> int:
    return int(np.count_nonzero(arrays["status"] != 0))


# ----------------------------------------------------------------------------- 1.-3.
def bench_single(base, ctrl, n, duration_s):
    """One at a time: build + run_sampled for scenarios 0..n-1."""
    sp = spec(n, duration_s)
    t0 = time.perf_counter()
    bad = 0
    for i in range(n):
        scn = build_scenario(scenario_config(base, sp, draw_scenario(sp, i)), ctrl, mode="sampled")
        bad += not run_sampled(scn, RATE_HZ).ok
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "throughput": n * duration_s / wall, "diverged": bad}


def bench_batch(base, ctrl, b, duration_s):
    sp = spec(b, duration_s)
    t0 = time.perf_counter()
    out = run_chunk(base, sp, list(range(b)), ctrl)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "throughput": b * duration_s / wall, "diverged": diverged(out)}


def bench_pool(base, ctrl, n, duration_s, workers=2):
    sp = spec(n, duration_s)
    t0 = time.perf_counter()
    res = run_campaign(base, sp, (ctrl,), workers=workers)
    wall = time.perf_counter() - t0  # includes starting the pool and the scenario checks
    return {"wall_s": wall, "throughput": n * duration_s / wall, "diverged": diverged(res.metrics[ctrl]),
            "chunk": res.chunk, "executor": res.executor}


def summarise(runs):
    return {"throughput": median([r["throughput"] for r in runs]), "wall_s": median([r["wall_s"] for r in runs]),
            "all": [r["throughput"] for r in runs], "diverged": runs[-1]["diverged"],
            **{k: runs[-1][k] for k in ("chunk", "executor") if k in runs[-1]}}


# ----------------------------------------------------------------------------- report
def report(w, m, cfg_name, settings, single, batch, pool, goal):
    w(f"heli sweep throughput benchmark ({'--quick' if settings['quick'] else 'full'})\n")
    w("=" * 92 + "\n")
    w(f"machine : nproc={m['nproc']} (usable {m['usable_cpus']}), {m['cpu']}\n")
    w(f"          python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, dask {m['dask']}, "
      f"BLAS threads={m['blas_threads']}\n          {m['platform']}\n")
    w(f"load    : {m['loadavg_start'][0]:.2f} at start, {m['loadavg_end'][0]:.2f} at end (1-min load average; shared machine)\n")
    w(f"config  : {cfg_name}; {RATE_HZ:g} Hz; faults {','.join(FAULTS)}; references {','.join(REFERENCES)}; seed {SEED}\n")
    w(f"figures : scenario-seconds simulated per wall second, median of {settings['repeats']} repeats\n\n")
    d = settings
    w(f"   {'configuration':<46}" + "".join(f"{c:>16}" for c in CONTROLLERS) + "\n")
    w("   " + "-" * (46 + 16 * len(CONTROLLERS)) + "\n")

    def line(label, entries, extra=""):
        cells = "".join(f"{e['throughput']:>11.0f} ({e['diverged']:>2}d)" for e in entries)
        w(f"   {label:<46}{cells}{extra}\n")

    line(f"one at a time (run_sampled), {d['single_n']} x {d['single_s']:g} s", [single[c] for c in CONTROLLERS])
    for b in BATCH_SIZES:
        line(f"batched, 1 process, B = {b:<4} x {d['batch_s']:g} s", [batch[c][b] for c in CONTROLLERS])
    p0 = pool[CONTROLLERS[0]]
    line(f"pool, 2 workers, {d['pool_n']} x {d['pool_s']:g} s (chunk {p0['chunk']})", [pool[c] for c in CONTROLLERS])
    w("   (Nd: scenarios of the measurement that diverged; their rows stop early and cost less)\n")
    b1 = {c: batch[c][1000]["throughput"] / single[c]["throughput"] for c in CONTROLLERS}
    w("   batched B=1000 / one at a time: " + ", ".join(f"{c} {v:.1f}x" for c, v in b1.items()) + "\n\n")

    w(f"goal: {GOAL['scenarios']} scenarios x {GOAL['duration_s']:g} s at {RATE_HZ:g} Hz in <= {GOAL['wall_s']:g} s"
      " per controller, 2 workers\n")
    for c in CONTROLLERS:
        g = goal[c]
        how = "measured" if g["measured"] else f"projected from the pool's {pool[c]['throughput']:.0f} scenario-s/s"
        met = "MET" if g["wall_s"] <= GOAL["wall_s"] else "NOT MET"
        w(f"   {c:<9} {g['wall_s']:7.1f} s ({how}) -> {met}\n")
    both = sum(goal[c]["wall_s"] for c in CONTROLLERS)
    w(f"   both controllers (a `heli sweep` of the goal campaign, no bags): {both:.1f} s\n\n")

    w(f"\ntotal benchmark wall time: {settings['total_wall_s']:.1f} s\n")


#: The measurement of :func:`against`, run in each tree with only the APIs both have.
_CHILD = (
    "import time\n"
    "try:\n"
    "    from heli_2dof.campaign.engine import CampaignSpec, run_chunk\n"
    "    from heli_2dof.sim.config import load_config\n"
    "except ImportError:  # the flat layout of heli_2dof before its split into packages\n"
    "    from heli_2dof.campaign import CampaignSpec, run_chunk\n"
    "    from heli_2dof.config import load_config\n"
    f"FAULTS, REFERENCES, SEED, RATE = {FAULTS!r}, {REFERENCES!r}, {SEED!r}, {RATE_HZ!r}\n"
    "base = load_config('config/realtime.yaml')\n"
    "def spec(n, d):\n"
    "    return CampaignSpec(n, SEED, RATE, d, FAULTS, REFERENCES, (min(3.0, d * 0.3), min(8.0, d * 0.6))).validated()\n"
    "run_chunk(base, spec(10, 0.1), list(range(10)), '{ctrl}')\n"
    "t0 = time.perf_counter()\n"
    "run_chunk(base, spec({b}, {dur}), list(range({b})), '{ctrl}')\n"
    "print({b} * {dur} / (time.perf_counter() - t0))\n"
)


def against(rev: str, b: int, duration_s: float, repeats: int, ctrl: str = "adaptive") -> dict:
    """Batched throughput (B = b, one process) of this tree and of git revision ``rev`` (exported
    with ``git archive`` to a temporary directory), measured alternately in fresh processes."""
    import subprocess
    import tempfile

    out = {"rev": rev, "B": b, "duration_s": duration_s, "controller": ctrl, "this": [], "rev_tp": []}
    with tempfile.TemporaryDirectory() as d:
        rev_tree = _machine.export_revision(rev, Path(d) / "tree")
        for _ in range(repeats):
            for key, tree in (("rev_tp", rev_tree), ("this", REPO)):
                env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
                r = subprocess.run([sys.executable, "-c", _CHILD.format(b=b, dur=duration_s, ctrl=ctrl)],
                                   cwd=tree, env=env, capture_output=True, text=True)
                if r.returncode != 0:
                    raise RuntimeError(r.stderr[-2000:])
                out[key].append(float(r.stdout.split()[-1]))
    out["ratio"] = median([a / c for a, c in zip(out["this"], out["rev_tp"])])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs, fewer repeats (~1-2 min)")
    ap.add_argument("--against", metavar="REV", help="only: batched throughput (B = 1000, adaptive) of this "
                    "tree and of git revision REV side by side, alternating fresh processes")

    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON ('-': stdout; the table then goes to stderr)")
    args = ap.parse_args(argv)
    if args.against:
        la0 = os.getloadavg()[0]
        r = against(args.against, 1000, 1.0 if args.quick else 3.0, 3 if args.quick else 5)
        print(f"batched throughput, B = {r['B']}, {r['controller']}, {r['duration_s']:g} s scenarios, one process "
              f"(scenario-s per wall s, fresh processes alternating; load {la0:.1f} -> {os.getloadavg()[0]:.1f}):")
        print(f"  this tree : median {median(r['this']):8.0f}   all {[round(v) for v in r['this']]}")
        print(f"  {r['rev']:<10}: median {median(r['rev_tp']):8.0f}   all {[round(v) for v in r['rev_tp']]}")
        print(f"  ratio this / {r['rev']} (median of paired runs): {r['ratio']:.2f}   goal >= 3 -> "
              f"{'MET' if r['ratio'] >= 3 else 'NOT MET'}")
        if args.json:
            write_json(args.json, r, default=float)
        return 0
    t_start = time.perf_counter()
    m = machine()
    base, cfg_name = base_config()
    if args.quick:
        s = {"repeats": 2, "single_n": 2, "single_s": 2.0, "batch_s": 1.0, "pool_n": 200, "pool_s": 5.0,
             "goal_measured": False}
    else:
        s = {"repeats": 3, "single_n": 4, "single_s": 5.0, "batch_s": 3.0, "pool_n": GOAL["scenarios"],
             "pool_s": GOAL["duration_s"], "goal_measured": True}
    s.update(quick=args.quick)
    single = {c: [] for c in CONTROLLERS}
    batch = {c: {b: [] for b in BATCH_SIZES} for c in CONTROLLERS}
    pool = {c: [] for c in CONTROLLERS}
    quiet = contextlib.redirect_stderr(io.StringIO())
    with quiet:
        for _ in range(s["repeats"]):
            for c in CONTROLLERS:
                single[c].append(bench_single(base, c, s["single_n"], s["single_s"]))
                for b in BATCH_SIZES:
                    batch[c][b].append(bench_batch(base, c, b, s["batch_s"]))
        for _ in range(s["repeats"] if args.quick else 1):  # the full run measures the goal campaign once
            for c in CONTROLLERS:
                pool[c].append(bench_pool(base, c, s["pool_n"], s["pool_s"]))
    single = {c: summarise(v) for c, v in single.items()}
    batch = {c: {b: summarise(v) for b, v in d.items()} for c, d in batch.items()}
    pool = {c: summarise(v) for c, v in pool.items()}
    goal = {}
    for c in CONTROLLERS:
        if s["goal_measured"]:
            goal[c] = {"wall_s": pool[c]["wall_s"], "measured": True}
        else:
            goal[c] = {"wall_s": GOAL["scenarios"] * GOAL["duration_s"] / pool[c]["throughput"], "measured": False}
    m["loadavg_end"] = list(os.getloadavg())
    s["total_wall_s"] = time.perf_counter() - t_start
    out = sys.stderr if args.json == "-" else sys.stdout
    report(out.write, m, cfg_name, s, single, batch, pool, goal)
    if args.json:
        data = {"machine": m, "config": cfg_name, "settings": s, "single": single,
                "batch": {c: {str(b): v for b, v in d.items()} for c, d in batch.items()},
                "pool": pool, "goal": goal}
        write_json(args.json, data, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
