#!/usr/bin/env python3
"""Offline benchmark: closed-loop real-time factor and controller step cost.

    .venv/bin/python benchmarks/offline.py [--quick] [--json PATH|-]

1. Real-time factor (RTF = simulated s / wall s) of the paper scenario (config/paper.yaml)
   through ``heli_2dof.sim.runs.simulate`` -- the loop only -- in sampled mode at 1 kHz (physics
   substeps 10 and 1) and in continuous mode, plus the LQR controller; and, separately, the
   time to write the trajectory as a bag (``heli_2dof.sim.record.write_trajectory``).
2. The cost of one ``ctrl.step(t, x, ref, c, h)`` call of the proposed one-parameter law
   (AdaptiveNNFTC) and of the conventional law (ConventionalRBF) for 7, 49 and 343 RBF nodes.
3. The time to plot a 20 s run at 1 kHz (20001 samples) as ``heli analyze --plots`` does
   (``plot_run`` and ``plot_overlay`` of it with a second run), from its bag.

Machines are shared and noisy: every figure is the MEDIAN over repeats, the configurations
of one table are run interleaved (round robin) in each repeat, and ratios are medians of the
per-repeat ratios of measurements taken side by side.

The paper's gains (lambda = 0.01) diverge when the adaptive law is sampled at 1 kHz with
omega = +I (the run stops at the state bounds after ~14 ms; checked and shown below), so
the sampled adaptive runs use ``adaptive_controller.lambda=0.1`` (everything else as in
paper.yaml).  The loop cost does not depend on the gain values.
"""

from __future__ import annotations

import os

import _machine  # benchmarks/ is sys.path[0] when a benchmark runs as a script

# Single-threaded numerics ("one core"); must be set before numpy is imported.
_machine.single_threaded_numerics()

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from _machine import cpu_model, usable_cpus, write_json  # noqa: E402
from heli_2dof.analysis.metrics import load_run  # noqa: E402
from heli_2dof.analysis.plots import plot_overlay, plot_run  # noqa: E402
from heli_2dof.sim.config import apply_overrides, load_config  # noqa: E402
from heli_2dof.sim.record import write_trajectory  # noqa: E402
from heli_2dof.sim.runs import simulate  # noqa: E402
from heli_controller.adaptive import AdaptiveNNFTC, ConventionalRBF  # noqa: E402
from heli_controller.rbf import RBFNetwork  # noqa: E402
from heli_sim.params import PAPER  # noqa: E402

PAPER_YAML = REPO / "config" / "paper.yaml"
GOAL_RTF = 50.0
#: Gain change that makes the sampled (1 kHz) adaptive loop complete the 20 s scenario.
STABLE_SAMPLED = ["adaptive_controller.lambda=0.1"]
ONE_SUBSTEP = ["plant_sim.physics_rate_hz=1000.0"]
#: Time of the trajectory sample used as the "realistic state" of the step-cost benchmark.
STATE_T = 5.5  # s: after the fault onset at 5 s, so eta_hat and theta_hat are non-trivial


def median(xs):
    return statistics.median(xs)


def machine() -> dict:
    cpu, affinity = cpu_model(), usable_cpus()
    return {
        "nproc": os.cpu_count(),
        "usable_cpus": affinity,
        "cpu": cpu or platform.processor(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "platform": platform.platform(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "loadavg_start": list(os.getloadavg()),
    }


def timed_simulate(cfg, controller, mode, duration_s):
    """Wall time of ``simulate`` (the loop only); progress lines are swallowed."""
    with contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # overflow in the diverging paper-gain check
        t0 = time.perf_counter()
        scn, traj = simulate(cfg, controller, mode=mode, duration_s=duration_s)
        wall = time.perf_counter() - t0
    if traj.ok:
        sim_s = duration_s
    elif len(traj.t):
        sim_s = float(traj.t[-1]) + (1.0 / traj.rate_hz if mode == "sampled" else 0.0)
    else:
        sim_s = 0.0
    return scn, traj, wall, sim_s


def timed_bag(traj, scn):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bag"
        t0 = time.perf_counter()
        write_trajectory(traj, scn, path)
        wall = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return wall, size


# ----------------------------------------------------------------------------- section 1
def loop_cases(base):
    """(key, label, controller, mode, overrides, duration class)."""
    return [
        ("adaptive_sampled_sub10", "adaptive  sampled 1 kHz, 10 substeps", "adaptive", "sampled", STABLE_SAMPLED, "sampled"),
        ("adaptive_sampled_sub1", "adaptive  sampled 1 kHz,  1 substep ", "adaptive", "sampled", STABLE_SAMPLED + ONE_SUBSTEP, "sampled"),
        ("lqr_sampled_sub10", "lqr       sampled 1 kHz, 10 substeps", "lqr", "sampled", [], "sampled"),
        ("lqr_sampled_sub1", "lqr       sampled 1 kHz,  1 substep ", "lqr", "sampled", ONE_SUBSTEP, "sampled"),
        ("adaptive_continuous", "adaptive  continuous (RK45, paper gains)", "adaptive", "continuous", [], "continuous"),
    ]


def bench_loop(base, durations, repeats, bag_repeats):
    cases = loop_cases(base)
    cfgs = {key: apply_overrides(base, ov) for key, _, _, _, ov, _ in cases}
    res = {key: {"wall": [], "rtf": [], "status": None, "t_end": None, "message": ""} for key, *_ in cases}
    keep = {}
    for r in range(max(repeats.values())):
        for key, _, ctrl, mode, _, dclass in cases:
            if r >= repeats[dclass]:
                continue
            scn, traj, wall, sim_s = timed_simulate(cfgs[key], ctrl, mode, durations[dclass])
            e = res[key]
            e["wall"].append(wall)
            e["rtf"].append(sim_s / wall)
            e["status"], e["t_end"], e["message"] = traj.status, sim_s, traj.message
            if r == 0:
                keep[key] = (scn, traj)
    # Paired ratios (same repeat, side by side).
    ratios = {}
    pairs = {
        "adaptive_sub10_over_sub1": ("adaptive_sampled_sub10", "adaptive_sampled_sub1"),
        "lqr_sub10_over_sub1": ("lqr_sampled_sub10", "lqr_sampled_sub1"),
        "adaptive_over_lqr_sub10": ("adaptive_sampled_sub10", "lqr_sampled_sub10"),
        "adaptive_over_lqr_sub1": ("adaptive_sampled_sub1", "lqr_sampled_sub1"),
    }
    for name, (a, b) in pairs.items():
        ratios[name] = median([wa / wb for wa, wb in zip(res[a]["wall"], res[b]["wall"])])
    # Bag writing, for the sampled adaptive (10 substeps) and the continuous trajectories.
    bags = {}
    for key in ("adaptive_sampled_sub10", "adaptive_continuous"):
        scn, traj = keep[key]
        walls, size = [], 0
        for _ in range(bag_repeats):
            w, size = timed_bag(traj, scn)
            walls.append(w)
        bags[key] = {"rows": len(traj.t), "sim_s": res[key]["t_end"], "wall": walls,
                     "wall_median": median(walls), "bytes": size}
    # The paper's gains sampled at 1 kHz: expected to diverge within milliseconds.
    _, traj, wall, sim_s = timed_simulate(base, "adaptive", "sampled", durations["sampled"])
    paper_check = {"status": traj.status, "t_end": sim_s, "message": traj.message}
    for e in res.values():
        e["wall_median"] = median(e["wall"])
        e["rtf_median"] = median(e["rtf"])
    return cases, res, ratios, bags, paper_check, keep["adaptive_sampled_sub1"][1], keep["adaptive_sampled_sub10"]


# ----------------------------------------------------------------------------- section 3
#: The size of the plotted run: 20 s at 1 kHz, as a full-length sampled run.
PLOT_SAMPLES = 20_001


def bench_plots(scn, traj, repeats):
    """Wall time of plot_run + plot_overlay for a PLOT_SAMPLES-sample run built from ``traj``'s bag."""
    with tempfile.TemporaryDirectory() as d:
        write_trajectory(traj, scn, Path(d) / "run")
        run = load_run(Path(d) / "run")
        idx = np.arange(PLOT_SAMPLES) % run.n  # the recorded samples, repeated to full length
        big = type(run)(**{**run.__dict__, "name": "big", "t": np.linspace(0.0, 20.0, PLOT_SAMPLES),
                           "stamp_ns": np.arange(PLOT_SAMPLES, dtype=np.int64) * 1_000_000,
                           **{k: getattr(run, k)[idx] for k in ("theta", "psi", "theta_dot", "psi_dot", "yd",
                                                                 "yd_dot", "u", "u_f")},
                           "controller_state": {k: v[idx] for k, v in run.controller_state.items()}})
        walls, files = [], 0
        for r in range(repeats):
            out = Path(d) / f"figs{r}"
            out.mkdir()
            t0 = time.perf_counter()
            files = len(plot_run(big, out) + plot_overlay([big, run], out))
            walls.append(time.perf_counter() - t0)
    return {"samples": PLOT_SAMPLES, "files": files, "wall": walls, "wall_median": median(walls)}


# ----------------------------------------------------------------------------- section 2
RBF_LAYOUTS = [
    (7, "diagonal", (0, 1)),
    (49, "grid", (0, 1)),
    (343, "grid", (0, 1, 2)),
]


def realistic_inputs(traj):
    """State, reference and proposed-law state at t = STATE_T of a completed sampled run."""
    k = int(np.argmin(np.abs(traj.t - STATE_T)))
    return float(traj.t[k]), traj.y[k].copy(), traj.ref(k), traj.c[k].copy()


def bench_step(traj, calls, repeats):
    t, x, ref, c_prop = realistic_inputs(traj)
    h = 1e-3
    rng = np.random.default_rng(0)
    ctrls = []
    for n, layout, grid in RBF_LAYOUTS:
        rbf = RBFNetwork.from_layout(layout=layout, grid_inputs=grid)
        assert rbf.n_nodes == n, (layout, grid, rbf.n_nodes)
        prop = AdaptiveNNFTC(PAPER, rbf=rbf)
        conv = ConventionalRBF(PAPER, rbf=rbf)
        # Conventional state [eta_hat, kappa, W_hat]: eta_hat and kappa from the run, W_hat small random.
        c_conv = np.concatenate([c_prop[1:3], c_prop[3:4], 0.01 * rng.standard_normal(2 * n)])
        ctrls.append((n, layout, grid, "proposed", prop, c_prop.copy()))
        ctrls.append((n, layout, grid, "conventional", conv, c_conv))
    times = {(n, law): [] for n, _, _, law, _, _ in ctrls}
    for _, _, _, _, ctrl, c in ctrls:  # warm-up
        for _ in range(50):
            ctrl.step(t, x, ref, c, h)
    for _ in range(repeats):
        for n, _, _, law, ctrl, c in ctrls:
            step = ctrl.step
            t0 = time.perf_counter()
            for _ in range(calls):
                step(t, x, ref, c, h)
            times[(n, law)].append((time.perf_counter() - t0) / calls * 1e6)
    rows = []
    for n, layout, grid in RBF_LAYOUTS:
        p, q = times[(n, "proposed")], times[(n, "conventional")]
        prop_ctrl = next(cc for nn, _, _, law, cc, _ in ctrls if nn == n and law == "proposed")
        conv_ctrl = next(cc for nn, _, _, law, cc, _ in ctrls if nn == n and law == "conventional")
        rows.append({
            "n_nodes": n,
            "layout": layout if layout == "diagonal" else f"grid{tuple(grid)}",
            "proposed_us": median(p),
            "conventional_us": median(q),
            "ratio_conv_over_prop": median([b / a for a, b in zip(p, q)]),
            "proposed_states": prop_ctrl.n_states,
            "conventional_states": conv_ctrl.n_states,
            "proposed_us_all": p,
            "conventional_us_all": q,
        })
    return {"t": t, "x": x.tolist(), "rows": rows}


# ----------------------------------------------------------------------------- report
def report(out, m, settings, cases, res, ratios, bags, paper_check, step, plots):
    w = out.write
    w("heli_2dof offline benchmark\n")
    w("=" * 78 + "\n")
    w(f"machine : nproc={m['nproc']} (usable {m['usable_cpus']}), {m['cpu']}\n")
    w(f"          python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, BLAS threads={m['blas_threads']}\n")
    w(f"          {m['platform']}\n")
    la0, la1 = m["loadavg_start"], m["loadavg_end"]
    w(f"load    : {la0[0]:.2f} at start, {la1[0]:.2f} at end (1-min load average; shared machine)\n")
    w(f"mode    : {'--quick' if settings['quick'] else 'full'}; figures are medians over repeats\n\n")

    d = settings["durations"]
    rp = settings["repeats"]
    w("1. Closed-loop real-time factor  (heli_2dof.sim.runs.simulate, loop only; config/paper.yaml)\n")
    w(f"   simulated duration: sampled {d['sampled']:g} s x {rp['sampled']} repeats, "
      f"continuous {d['continuous']:g} s x {rp['continuous']} repeats\n")
    w("   sampled adaptive runs: --set " + " ".join(STABLE_SAMPLED) + "  (rest as paper.yaml)\n")
    w("   1-substep runs add:   --set " + " ".join(ONE_SUBSTEP) + "  (paper.yaml: 10000 Hz = 10 substeps)\n\n")
    w(f"   {'configuration':<42}{'status':>11}{'sim s':>7}{'wall s':>9}{'RTF':>9}  min..max RTF\n")
    w("   " + "-" * 92 + "\n")
    for key, label, *_ in cases:
        e = res[key]
        w(f"   {label:<42}{e['status']:>11}{e['t_end']:>7.2f}{e['wall_median']:>9.3f}{e['rtf_median']:>8.2f}x"
          f"  {min(e['rtf']):.2f}..{max(e['rtf']):.2f}\n")
    pc = paper_check
    w(f"\n   check: paper gains (lambda=0.01) sampled 1 kHz -> {pc['status']} after {pc['t_end'] * 1e3:.0f} ms"
      f" (expected: diverges)\n")
    w("\n   wall-time ratios (median of paired repeats):\n")
    w(f"     adaptive 10 substeps / 1 substep : {ratios['adaptive_sub10_over_sub1']:.2f}\n")
    w(f"     lqr      10 substeps / 1 substep : {ratios['lqr_sub10_over_sub1']:.2f}\n")
    w(f"     adaptive / lqr, 10 substeps      : {ratios['adaptive_over_lqr_sub10']:.2f}\n")
    w(f"     adaptive / lqr,  1 substep       : {ratios['adaptive_over_lqr_sub1']:.2f}\n")
    w(f"\n   bag writing (write_trajectory into a TemporaryDirectory, median of {settings['bag_repeats']}), not in the RTF above:\n")
    for key, b in bags.items():
        loop = res[key]["wall_median"]
        w(f"     {key:<24} {b['rows']:>6} rows, {b['bytes'] / 1e6:6.2f} MB: {b['wall_median']:.3f} s"
          f" ({b['wall_median'] / max(b['rows'], 1) * 1e6:.0f} us/row); loop {loop:.3f} s;"
          f" RTF incl. bag {b['sim_s'] / (loop + b['wall_median']):.2f}x\n")
    w(f"\n   goal: sampled 1 kHz at >= {GOAL_RTF:g}x real time on one core\n")
    for key in ("adaptive_sampled_sub10", "adaptive_sampled_sub1"):
        e = res[key]
        met = "MET" if e["rtf_median"] >= GOAL_RTF and e["status"] == "completed" else "NOT MET"
        w(f"     {key:<24} {e['rtf_median']:8.2f}x  -> {met}"
          f" ({e['rtf_median'] / GOAL_RTF * 100:.0f}% of goal)\n")

    w("\n2. Controller step cost  (ctrl.step(t, x, ref, c, h), h = 1 ms; "
      f"{settings['calls']} calls x {settings['step_repeats']} repeats)\n")
    x = step["x"]
    w(f"   state: sampled adaptive run at t={step['t']:.3f} s, x=[{', '.join(f'{v:+.4f}' for v in x)}];"
      " conventional W_hat ~ 0.01 N(0,1)\n\n")
    w(f"   {'nodes':>5}  {'layout':<14}{'proposed us':>12}{'conv. us':>10}{'conv/prop':>11}"
      f"{'states prop':>13}{'states conv':>13}\n")
    w("   " + "-" * 78 + "\n")
    for r in step["rows"]:
        w(f"   {r['n_nodes']:>5}  {r['layout']:<14}{r['proposed_us']:>12.2f}{r['conventional_us']:>10.2f}"
          f"{r['ratio_conv_over_prop']:>11.2f}{r['proposed_states']:>13}{r['conventional_states']:>13}\n")
    w("   states: proposed 1+2+1 (theta_hat, eta_hat, kappa); conventional 2n+3 (W_hat n x 2, eta_hat, kappa)\n")
    w(f"\n3. Plotting  (plot_run + plot_overlay, as heli analyze --plots; {plots['samples']} samples, "
      f"{plots['files']} figures, median of {len(plots['wall'])})\n")
    w(f"   {plots['wall_median']:.2f} s  (min..max {min(plots['wall']):.2f}..{max(plots['wall']):.2f} s)\n")
    w(f"\ntotal benchmark wall time: {settings['total_wall_s']:.1f} s\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter runs (~40 s)")
    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON ('-': stdout; the table then goes to stderr)")
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    m = machine()
    if args.quick:
        durations = {"sampled": 6.0, "continuous": 1.5}
        repeats = {"sampled": 3, "continuous": 3}
        bag_repeats, calls, step_repeats, plot_repeats = 2, 1000, 3, 2
    else:
        durations = {"sampled": 20.0, "continuous": 20.0}
        repeats = {"sampled": 5, "continuous": 3}
        bag_repeats, calls, step_repeats, plot_repeats = 3, 2000, 5, 3

    base = load_config(PAPER_YAML)
    cases, res, ratios, bags, paper_check, traj, (plot_scn, plot_traj) = bench_loop(base, durations, repeats, bag_repeats)
    step = bench_step(traj, calls, step_repeats)
    plots = bench_plots(plot_scn, plot_traj, plot_repeats)
    m["loadavg_end"] = list(os.getloadavg())
    settings = {
        "quick": args.quick, "durations": durations, "repeats": repeats, "bag_repeats": bag_repeats,
        "calls": calls, "step_repeats": step_repeats, "plot_repeats": plot_repeats, "stable_sampled_overrides": STABLE_SAMPLED,
        "one_substep_overrides": ONE_SUBSTEP, "goal_rtf": GOAL_RTF,
        "total_wall_s": time.perf_counter() - t_start,
    }
    table = sys.stderr if args.json == "-" else sys.stdout
    report(table, m, settings, cases, res, ratios, bags, paper_check, step, plots)
    if args.json:
        data = {
            "machine": m, "settings": settings,
            "loop": {key: {"label": label, "controller": ctrl, "mode": mode, "overrides": ov, **res[key]}
                     for key, label, ctrl, mode, ov, _ in cases},
            "loop_ratios": ratios, "bag": bags, "paper_gains_sampled_check": paper_check,
            "goal_met": {k: res[k]["rtf_median"] >= GOAL_RTF and res[k]["status"] == "completed"
                         for k in ("adaptive_sampled_sub10", "adaptive_sampled_sub1")},
            "step": step, "plots": plots,
        }
        write_json(args.json, data, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
