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
import subprocess  # noqa: E402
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
from heli_controller.rbf import PAPER_CENTERS, RBFNetwork  # noqa: E402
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


# ----------------------------------------------------------------------------- section 3
REALTIME_YAML = REPO / "config" / "realtime.yaml"
GOALS_RTF = {"adaptive_sampled_sub10": 50.0, "adaptive_sampled_sub1": 200.0}
GOAL_CONT_RTF, GOAL_PAPER_S, GOAL_RMS_DEG, GOAL_BAG_US, GOAL_STEP_US, GOAL_E2E = 3.0, 30.0, 1e-4, 15.0, 10.0, 0.5


def numpy_loop(duration_s: float, rate_hz: float = 1000.0) -> tuple[float, np.ndarray]:
    """A plain numpy loop of config/realtime.yaml's closed loop (adaptive law with its options,
    RK4 one step per period, the paper's bias from 5 s, the paper's sine), for comparison with
    ``heli sim``.  Returns (wall s, final state)."""
    p = PAPER
    k1, k2, lam, sig, gam, gam1, sig1 = 25.0, 45.0, 0.1, 1e-4, 2.0, 500.0, 1e-4
    mu = np.array(PAPER_CENTERS)[:, None] * np.ones((1, 10))
    ML2, kc = p.M * p.L * p.L, p.M * p.L
    df, dg, om = 0.1, 0.1, np.ones(2)
    a_ref, h = np.deg2rad([10.0, 15.0]), 1.0 / rate_hz

    def F_jp_jy(x):
        s, c = np.sin(x[0]), np.cos(x[0])
        jp, jy = p.Jp + ML2, p.Jy + ML2 * c * c
        fp = (-p.M * p.g * p.L * c - p.mu_p * x[2] - kc * x[3] ** 2 * s * c) / jp
        fy = (-p.mu_y * x[3] + 2 * ML2 * x[3] * x[2] * s * c) / jy
        return np.array([fp, fy]), jp, jy

    def plant(x, u):
        f, jp, jy = F_jp_jy(x)
        gu = np.array([(p.Kpp * u[0] + p.Kpy * u[1]) / jp, (p.Kyp * u[0] + p.Kyy * u[1]) / jy])
        return np.concatenate([x[2:], (1 + df) * f + om * (1 + dg) * gu])

    t0 = time.perf_counter()
    x, c = np.zeros(4), np.zeros(5)  # theta_hat, eta_hat (2), kappa (2)
    for k in range(int(round(duration_s * rate_hz))):
        t = k * h
        yd, yd1, yd2 = a_ref * np.sin(t), a_ref * np.cos(t), -a_ref * np.sin(t)
        z1 = x[:2] - yd
        z2 = x[2:] - (yd1 - k1 * z1)
        phi = np.concatenate([x, yd, yd1, yd2])
        psi = np.exp(-np.sum((phi - mu) ** 2, axis=1) / 0.25)
        s = psi @ psi
        f, jp, jy = F_jp_jy(x)
        hl = 0.5 / lam ** 2
        xi = z1 + k2 * z2 + f + hl * c[0] * s * z2 + c[1:3]
        n = 3.0 * np.tanh(4.0 * c[3:5] ** 2 * np.cos(c[3:5]) / 3.0)
        det = p.Kpp * p.Kyy - p.Kpy * p.Kyp
        ginv = np.array([[p.Kyy * jp, -p.Kpy * jy], [-p.Kyp * jp, p.Kpp * jy]]) / det
        u = ginv @ (n * xi)
        kd = np.where(np.abs(z2) < 0.01, 0.0, z2 * xi)
        dc = h * np.concatenate([[gam * (hl * (z2 @ z2) * s - sig * c[0])], gam1 * (z2 - sig1 * c[1:3]), kd])
        dc[3:5] = np.clip(dc[3:5], -200.0 * h, 200.0 * h)
        uf = u + (np.array([5.0, -5.0]) * np.cos(t) if t >= 5.0 else 0.0)
        q1 = plant(x, uf)
        q2 = plant(x + 0.5 * h * q1, uf)
        q3 = plant(x + 0.5 * h * q2, uf)
        q4 = plant(x + h * q3, uf)
        x = x + h / 6.0 * (q1 + 2 * (q2 + q3) + q4)
        c = c + dc
    return time.perf_counter() - t0, x


def _run(cmd, env=None) -> tuple[float, subprocess.CompletedProcess]:
    """Wall time of a child process; its CPU time (user + system) in ``r.cpu_s``."""
    import resource

    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env)
    wall = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    r.cpu_s = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    return wall, r


def bench_acceptance(quick: bool) -> dict:
    """The acceptance figures that the sections above do not give."""
    out: dict = {}
    py = sys.executable
    # heli sim, end to end (process start, run, bag), against the plain numpy loop, side by side.
    dur = 20.0 if quick else 60.0
    e2e, npl, e2e_cpu, npl_cpu = [], [], [], []
    with tempfile.TemporaryDirectory() as d:
        for i in range(2 if quick else 3):
            w, r = _run([py, "-m", "heli_2dof.cli.main", "sim", "--config", str(REALTIME_YAML), "--mode", "sampled",
                         "--duration", f"{dur:g}", "--bag", f"{d}/b{i}"])
            if r.returncode != 0:
                raise RuntimeError(r.stderr)
            e2e.append(w)
            e2e_cpu.append(r.cpu_s)
            c0 = time.process_time()
            npl.append(numpy_loop(dur)[0])
            npl_cpu.append(time.process_time() - c0)
        from heli_2dof.analysis.metrics import load_run
        run = load_run(Path(d) / "b0")
        x_end = np.array([run.theta[-1], run.psi[-1]])
    _, x_np = numpy_loop(2.0)
    out["e2e"] = {"duration_s": dur, "heli_sim_s": e2e, "numpy_loop_s": npl, "heli_sim_cpu_s": e2e_cpu,
                  "numpy_loop_cpu_s": npl_cpu, "ratio": median([a / b for a, b in zip(e2e, npl)]),
                  "cpu_ratio": median([a / b for a, b in zip(e2e_cpu, npl_cpu)]), "final_angles_rad": x_end.tolist()}
    # The controller step as the controller node measures it (its /diagnostics status: median and
    # max of guarded_step over its last 1000 steps), in a lockstep graph run.
    with tempfile.TemporaryDirectory() as d:
        _, r = _run([py, "-m", "heli_2dof.cli.main", "run", "--config", str(REALTIME_YAML), "--controller", "adaptive",
                     "--lockstep", "--duration", "2.0", "--bag", f"{d}/g"])
        node = {"rc": r.returncode}
        if r.returncode == 0:
            from heli_bag import BagReader
            with BagReader(Path(d) / "g") as bag:
                for _, _, msg in bag.messages(["/diagnostics"]):
                    for st in msg.status:
                        if st.name == "heli/adaptive_controller":
                            vals = {kv.key: kv.value for kv in st.values}
                            if "step_us_median" in vals:
                                node = {"rc": 0, "median_us": float(vals["step_us_median"]),
                                        "max_us": float(vals["step_us_max"])}
        out["node_step"] = node
    # heli paper (four continuous runs, bags, figures, table), end to end.
    with tempfile.TemporaryDirectory() as d:
        w, r = _run([py, "-m", "heli_2dof.cli.main", "paper", "--out", d])
        out["paper"] = {"wall_s": w, "cpu_s": r.cpu_s, "rc": r.returncode}
    # Continuous RMS errors: the compiled RK45 against scipy's solve_ivp on the same ODE.
    from heli_2dof.sim import compiled_loop

    def rms_errors(traj):
        """RMS tracking errors in deg on [1 s, 5 s) and [5 s, end] (the table's windows)."""
        e = np.rad2deg(traj.y[:, :2] - traj.yd)
        out = {}
        for w, sel in (("pre", (traj.t >= 1.0) & (traj.t < 5.0)), ("post", traj.t >= 5.0)):
            for j, axis in enumerate(("pitch", "yaw")):
                out[f"rms_{w}_{axis}_deg"] = float(np.sqrt(np.mean(e[sel, j] ** 2))) if sel.any() else float("nan")
        return out
    cdur = 5.0 if quick else 20.0
    cfg = load_config(PAPER_YAML)
    rms = {}
    for label, force in (("compiled", None), ("scipy", False)):
        saved = compiled_loop.supports_continuous
        if force is False:
            compiled_loop.supports_continuous = lambda scn: False
        try:
            t0 = time.perf_counter()
            scn, traj, wall, _ = timed_simulate(cfg, "adaptive", "continuous", cdur)
        finally:
            compiled_loop.supports_continuous = saved
        rms[label] = {"wall_s": wall, **rms_errors(traj)}
    out["continuous_rms"] = {"duration_s": cdur, **rms,
                             "max_abs_diff_deg": max(abs(rms["compiled"][k] - rms["scipy"][k])
                                                     for k in rms["compiled"] if k.endswith("_deg")
                                                     and np.isfinite(rms["compiled"][k]))}
    # Compile time: no cache (an empty NUMBA_CACHE_DIR) and with the cache; start-up of heli.
    code = "from heli_2dof.sim.closed_loop import warm_up; warm_up()"
    with tempfile.TemporaryDirectory() as d:
        cold, rc_ = _run([py, "-c", code], env={**os.environ, "NUMBA_CACHE_DIR": d})
        cached, rw_ = _run([py, "-c", code], env={**os.environ, "NUMBA_CACHE_DIR": d})
    probe = ("import sys, time; t0 = time.perf_counter(); import heli_2dof.cli.main, heli_2dof.sim.runs; "
             "print(time.perf_counter() - t0, *sorted(m for m in ('matplotlib', 'dask', 'rclpy', 'scipy.linalg', 'numba') if m in sys.modules))")
    w, r = _run([py, "-c", probe])
    words = r.stdout.split()
    out["startup"] = {"compile_cold_s": cold, "compile_cached_s": cached, "compile_cold_cpu_s": rc_.cpu_s,
                      "compile_cached_cpu_s": rw_.cpu_s, "import_s": float(words[0]), "imported": words[1:],
                      "process_s": w, "process_cpu_s": r.cpu_s}
    return out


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
    acc = settings.get("acceptance")
    if acc:
        def verdict(ok):
            return "MET" if ok else "NOT MET"
        w("\n4. Acceptance figures\n")
        for key, goal in GOALS_RTF.items():
            e = res[key]
            w(f"   {key:<26} {e['rtf_median']:9.1f}x real time   goal >= {goal:g}x  -> {verdict(e['rtf_median'] >= goal)}\n")
        ec = res["adaptive_continuous"]
        w(f"   continuous paper run      {ec['rtf_median']:9.2f}x real time   goal >= {GOAL_CONT_RTF:g}x  -> "
          f"{verdict(ec['rtf_median'] >= GOAL_CONT_RTF)}\n")
        pp = acc["paper"]
        w(f"   heli paper (4 runs, bags, figures) {pp['wall_s']:6.1f} s wall, {pp['cpu_s']:.1f} s CPU (rc {pp['rc']})"
          f"   goal <= {GOAL_PAPER_S:g} s  -> "
          f"{verdict(pp['wall_s'] <= GOAL_PAPER_S and pp['rc'] == 0)}\n")
        cr = acc["continuous_rms"]
        w(f"   continuous RMS errors, compiled RK45 vs scipy's ({cr['duration_s']:g} s, adaptive +I): max |diff| "
          f"{cr['max_abs_diff_deg']:.2e} deg   goal <= {GOAL_RMS_DEG:g}  -> {verdict(cr['max_abs_diff_deg'] <= GOAL_RMS_DEG)}"
          f"; walls {cr['compiled']['wall_s']:.2f} s vs {cr['scipy']['wall_s']:.2f} s\n")
        bus = bags["adaptive_sampled_sub10"]["wall_median"] / max(bags["adaptive_sampled_sub10"]["rows"], 1) * 1e6
        w(f"   bag writing               {bus:9.1f} us/row       goal <= {GOAL_BAG_US:g}  -> {verdict(bus <= GOAL_BAG_US)}\n")
        st = step["rows"][0]["proposed_us"]
        w(f"   controller step (7 nodes) {st:9.2f} us           goal <= {GOAL_STEP_US:g}  -> {verdict(st <= GOAL_STEP_US)}\n")
        ns = acc["node_step"]
        if "median_us" in ns:
            w(f"   controller step in the node {ns['median_us']:7.2f} us median ({ns['max_us']:.1f} max, lockstep 2 s)"
              f"   goal <= {GOAL_STEP_US:g}  -> {verdict(ns['median_us'] <= GOAL_STEP_US)}\n")
        else:
            w(f"   controller step in the node: not measured (heli run rc {ns['rc']})\n")
        ee = acc["e2e"]
        w(f"   heli sim {ee['duration_s']:g} s realtime.yaml end to end: {median(ee['heli_sim_s']):.2f} s; plain numpy loop "
          f"{median(ee['numpy_loop_s']):.2f} s; ratio {ee['ratio']:.3f} (CPU time: {median(ee['heli_sim_cpu_s']):.2f} s vs "
          f"{median(ee['numpy_loop_cpu_s']):.2f} s, ratio {ee['cpu_ratio']:.3f})   goal <= {GOAL_E2E:g}  -> "
          f"{verdict(ee['ratio'] <= GOAL_E2E)}\n")
        su = acc["startup"]
        w(f"   kernels: first compile {su['compile_cold_s']:.1f} s wall ({su['compile_cold_cpu_s']:.1f} s CPU) without the"
          f" cache, {su['compile_cached_s']:.2f} s ({su['compile_cached_cpu_s']:.2f} s CPU) with it (process start included)\n")
        w(f"   start-up: import of heli_2dof.cli.main + runs {su['import_s']:.2f} s ({su['process_s']:.2f} s wall, "
          f"{su['process_cpu_s']:.2f} s CPU with the interpreter);"
          f" imported: {', '.join(su['imported']) or 'none of matplotlib, dask, rclpy'}\n")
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

    from heli_2dof.sim.closed_loop import warm_up

    warm_up()  # compiled kernels loaded (or compiled) before anything is timed
    base = load_config(PAPER_YAML)
    cases, res, ratios, bags, paper_check, traj, (plot_scn, plot_traj) = bench_loop(base, durations, repeats, bag_repeats)
    step = bench_step(traj, calls, step_repeats)
    plots = bench_plots(plot_scn, plot_traj, plot_repeats)
    acceptance = bench_acceptance(args.quick)
    m["loadavg_end"] = list(os.getloadavg())
    settings = {
        "quick": args.quick, "durations": durations, "repeats": repeats, "bag_repeats": bag_repeats,
        "calls": calls, "step_repeats": step_repeats, "plot_repeats": plot_repeats, "stable_sampled_overrides": STABLE_SAMPLED,
        "one_substep_overrides": ONE_SUBSTEP, "goal_rtf": GOAL_RTF,
        "total_wall_s": time.perf_counter() - t_start, "acceptance": acceptance,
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
