#!/usr/bin/env python3
"""Node-graph benchmark: lockstep real-time factor, real-time latency / deadline misses, CPU per node.

    .venv/bin/python benchmarks/loop.py [--quick] [--json PATH|-] [--domain-id N] [--cpu-dma-latency US]

Every figure comes from the real node graph (``heli_2dof.ros.launcher.run_graph``: one OS process
per node, Fast DDS over loopback, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, a private
``ROS_DOMAIN_ID``), config/paper.yaml, controller ``lqr``.

1. Lockstep at 1 kHz: real-time factor RTF = sim s / wall s of the stepping phase, from the
   plant's final ``heli/plant_sim`` status in the bag's /diagnostics (``steps * h / wall_s``).
   Also shown: a "steady" RTF measured in this script from the /clock messages the supervisor
   receives (sample 1 .. last), which leaves out a stall on the first sample (see below).
2. Real time at 500 Hz and 1 kHz: latency from publishing a state to the applied command
   stamped with it reaching the plant (median / p99, plant diagnostics), deadline-miss rate
   (``deadline_misses / steps``), and CPU per node.
3. 1 and 2 for each variant ``<executor>/<compose>``, side by side, with ratios to the first:
   the rclpy executor (``HELI_EXECUTOR`` = single | multi | events, read by
   ``heli_2dof.ros.nodes.spin.run_nodes``; default events) and ``heli run --compose``
   (none = one process per node, loop = the loop's four nodes in one heli_container process;
   default: both).

CPU per node: ``utime + stime`` from ``/proc/<pid>/stat`` of each child, sampled when the
plant is started, when the supervisor sees the end of the run (``heli/run``) and just before
the graph is stopped (a subclass of ``launcher.Graph`` / ``launcher.Supervisor`` defined here;
launcher.py itself is unchanged).  "run" = CPU s / wall s between the first two samples (the
stepping phase); "life" = CPU s / wall s from process start to stop (imports, discovery, run).
The supervisor (this process: the /clock and /diagnostics subscriber of ``heli run``) is
shown as ``supervisor``.

Lockstep wall-time timeouts: ``run_graph`` raises the plant's command timeout (and the
controller's state timeout) to ``launcher.LOCKSTEP_TIMEOUT_S`` = 30 s in lockstep.  Here that
constant is set to ``LOCKSTEP_TIMEOUT_S`` below (2 s, > 100x the slowest step seen), so a
lost first sample costs 2 s instead of 30 s; any timeout is counted and printed.

Wall budgets: a lockstep run still stepping after ``4 s * duration + 2 s``, or a real-time run
after ``2 * duration + 2 s``, is cut by the supervisor (the plant reports its counters when
it is stopped, so the figures up to the cut are still shown, and the run is counted as cut).

Idle wake-ups: every variant runs with ``/dev/cpu_dma_latency`` held at ``--cpu-dma-latency``
(default 0, as config/realtime.yaml, the graph's default config, holds it; config/paper.yaml
leaves it to the system).  On a virtual machine a CPU that halts between two messages wakes
late, and in lockstep every hop between processes (the recorder's too) pays for it: here the
composed lockstep loop ran 1.15 to 2 times faster with 0 than with -1, side by side.
``--cpu-dma-latency -1`` measures with the system's setting.

Machines are shared and noisy: figures are MEDIANS over repeats, executors are run
interleaved (round robin) in each repeat, ratios are medians of per-repeat ratios.
"""

from __future__ import annotations

import os

import _machine  # benchmarks/ is sys.path[0] when a benchmark runs as a script

# Single-threaded numerics; must be set before numpy is imported (inherited by the nodes).
_machine.single_threaded_numerics()

import argparse  # noqa: E402
import contextlib  # noqa: E402
import importlib.metadata  # noqa: E402
import io  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from _machine import cpu_model, usable_cpus, write_json  # noqa: E402
from heli_2dof.ros import launcher  # noqa: E402
from heli_common.domains import reserve_domain  # noqa: E402
from heli_2dof.sim.config import load_config  # noqa: E402
from heli_2dof.ros.nodes import spin  # noqa: E402
from heli_2dof.analysis.bagdata import last_statuses  # noqa: E402

PAPER_YAML = REPO / "config" / "paper.yaml"
CONTROLLER = "lqr"
CTRL_NODE = launcher.CONTROLLER_NODE[CONTROLLER]
NODES = ("plant_sim", "reference", CTRL_NODE, "fault_injector", "recorder")
#: Processes whose CPU is shown: one per node (compose none), the loop's container and the
#: recorder (loop), or the one container of every node (all; heli run's process name).
NAMES = ["plant_sim", "reference", CTRL_NODE, "fault_injector", "loop", "recorder", "container"]
LOCKSTEP_TIMEOUT_S = 2.0
LOCKSTEP_BUDGET_PER_SIM_S = 4.0
REALTIME_BUDGET_PER_SIM_S = 2.0
GOAL_LOCKSTEP_RTF = 1.0  # one process per node: the lockstep goal
GOAL_LOCKSTEP_RTF_COMPOSED = 3.0  # the loop composed in one process
GOAL_RT_P99_MS = 1.0
GOAL_RT_MISS = 0.001  # 0.1 %
EXECUTOR_CLASSES = {"single": "rclpy.executors.SingleThreadedExecutor",
                    "multi": "rclpy.executors.MultiThreadedExecutor",
                    "events": "rclpy.experimental.EventsExecutor"}
CLK_TCK = os.sysconf("SC_CLK_TCK")


def median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


# ----------------------------------------------------------------------------- machine
def machine() -> dict:
    cpu, affinity = cpu_model(), usable_cpus()

    def version(dist):
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return "?"

    return {
        "nproc": os.cpu_count(),
        "usable_cpus": affinity,
        "cpu": cpu or platform.processor(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "rclpy": version("rclpy"),
        "rmw": os.environ.get("RMW_IMPLEMENTATION", "default (rmw_fastrtps_cpp)"),
        "platform": platform.platform(),
        "loadavg_start": list(os.getloadavg()),
    }


def available_executors() -> dict[str, str]:
    """Executors the nodes can be told to use: the hook must exist and the class import."""
    out = {"single": ""}
    if not hasattr(spin, "make_executor"):
        return out
    for kind in ("multi", "events"):
        try:
            if kind == "multi":
                from rclpy.executors import MultiThreadedExecutor  # noqa: F401
            else:
                from rclpy.experimental import EventsExecutor  # noqa: F401
            out[kind] = ""
        except ImportError as exc:
            out[kind] = f"unavailable: {exc}"
    return {k: v for k, v in out.items() if not v}


# ----------------------------------------------------------------------------- CPU sampling
def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of ``pid`` in seconds (all threads), or None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # fields[0] is field 3 (state)
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15


def self_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


class Probe:
    """CPU snapshots of the current graph (one per run): start / end of run / before stop."""

    current: "Probe | None" = None

    def __init__(self):
        self.graph: "CPUGraph | None" = None
        self.started: dict[str, float] = {}  # node -> monotonic start of its process
        self.snaps: dict[str, tuple[float, dict[str, float | None]]] = {}
        self.clock_first: tuple[float, float] | None = None  # (wall, sim) of the first /clock with t > 0
        self.budget_s: float | None = None  # wall budget of the stepping phase (None: run_graph's own limit)
        self.cut = False
        self.clock_last: tuple[float, float] | None = None

    def snap(self, label: str) -> None:
        if label in self.snaps or self.graph is None:
            return
        now = time.monotonic()
        cpu = {c.name: (proc_cpu_s(c.proc.pid) if c.proc.poll() is None else None) for c in self.graph.children}
        cpu["supervisor"] = self_cpu_s()
        self.snaps[label] = (now, cpu)

    def rates(self, a: str, b: str) -> dict[str, float | None]:
        if a not in self.snaps or b not in self.snaps:
            return {}
        (ta, ca), (tb, cb) = self.snaps[a], self.snaps[b]
        wall = tb - ta
        return {k: (cb[k] - ca[k]) / wall if ca.get(k) is not None and cb.get(k) is not None and wall > 0 else None
                for k in cb}

    def lifetime(self) -> dict[str, float | None]:
        if "stop" not in self.snaps:
            return {}
        t, cpu = self.snaps["stop"]
        return {k: (v / (t - self.started[k]) if v is not None and k in self.started else None)
                for k, v in cpu.items() if k != "supervisor"}

    def steady_rtf(self) -> float | None:
        if self.clock_first is None or self.clock_last is None:
            return None
        (w0, s0), (w1, s1) = self.clock_first, self.clock_last
        return (s1 - s0) / (w1 - w0) if w1 > w0 and s1 > s0 else None


class CPUGraph(launcher.Graph):
    """``launcher.Graph`` that samples each child's CPU time just before stopping it."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.probe = Probe.current
        if self.probe is not None:
            self.probe.graph = self

    def start(self, name, params_file, env, log_dir, nodes=None):
        child = super().start(name, params_file, env, log_dir, nodes=nodes)
        if self.probe is not None:
            self.probe.started[name] = time.monotonic()
        return child

    def stop(self) -> None:
        if self.probe is not None:
            self.probe.snap("end")  # in case the run ended without heli/run (error paths)
            self.probe.snap("stop")
        super().stop()


class TimedSupervisor(launcher.Supervisor):
    """``launcher.Supervisor`` that snapshots CPU at the start / end of the run and times /clock."""

    def start_plant(self, timeout: float = 10.0) -> None:
        if Probe.current is not None:
            Probe.current.snap("start")
        super().start_plant(timeout)

    def _on_diag(self, msg) -> None:
        super()._on_diag(msg)
        if self.run_status is not None and Probe.current is not None:
            Probe.current.snap("end")

    def spin_once(self, timeout: float = 0.05) -> None:
        super().spin_once(timeout)
        p = Probe.current
        if p is not None and p.budget_s is not None and self.run_status is None and "start" in p.snaps:
            if time.monotonic() - p.snaps["start"][0] > p.budget_s:
                p.cut = True
                raise launcher.HeliRunError(f"benchmark budget: run not finished after {p.budget_s:g} s of wall "
                                            f"time (sim t={self.sim_time:.3f} s); cut")

    def _on_clock(self, msg) -> None:
        super()._on_clock(msg)
        p = Probe.current
        if p is not None and self.sim_time > 0.0:
            now = time.monotonic()
            if p.clock_first is None:
                p.clock_first = (now, self.sim_time)
            p.clock_last = (now, self.sim_time)


def install_hooks() -> None:
    launcher.Graph = CPUGraph
    launcher.Supervisor = TimedSupervisor
    launcher.LOCKSTEP_TIMEOUT_S = LOCKSTEP_TIMEOUT_S


# ----------------------------------------------------------------------------- one run
def plant_status(bag: Path) -> dict[str, str]:
    """The last ``heli/plant_sim`` status in the bag's /diagnostics."""
    return last_statuses(bag, ["heli/plant_sim"]).get("heli/plant_sim", ({}, ""))[0]


def _f(values: dict, key: str) -> float | None:
    try:
        v = float(values[key])
    except (KeyError, ValueError):
        return None
    return v if np.isfinite(v) else None


def run_once(cfg, variant: str, mode: str, rate_hz: float, duration_s: float, domain_id: int,
             budget_s: float | None, realtime: dict) -> dict:
    """One graph run; the plant's figures are read from the bag even when the run failed or was cut.

    ``variant`` = ``<executor>/<compose>``: HELI_EXECUTOR and heli run's --compose."""
    executor, compose = variant.split("/")
    os.environ[getattr(spin, "EXECUTOR_ENV", "HELI_EXECUTOR")] = executor
    # loop-dds: the loop's container with its messages through DDS (heli_container --no-intra-process)
    os.environ["HELI_INTRA_PROCESS"] = "off" if compose == "loop-dds" else "on"
    compose = "loop" if compose == "loop-dds" else compose
    tmp = Path(tempfile.mkdtemp(prefix="heli_loop_bench_"))
    probe = Probe.current = Probe()
    probe.budget_s = budget_s
    out = {"executor": variant, "mode": mode, "rate_hz": rate_hz, "duration_s": duration_s, "ok": False,
           "cut": False, "error": "", "steps": None}
    t0 = time.monotonic()
    try:
        try:
            with contextlib.redirect_stderr(io.StringIO()):
                status, _metrics, codes = launcher.run_graph(cfg, CONTROLLER, mode=mode, rate_hz=rate_hz,
                                                             duration_s=duration_s, bag=tmp / "bag",
                                                             domain_id=domain_id, compose=compose,
                                                             realtime=realtime)
            out["run_status"] = status.get("status")
            out["codes"] = codes
            out["ok"] = status.get("status") == "completed"
        except Exception as exc:  # noqa: BLE001 - a failed run is reported, the benchmark goes on
            out["error"] = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            out["cut"] = probe.cut
        try:
            ps = plant_status(tmp / "bag")
        except Exception as exc:  # noqa: BLE001 - no bag (the run never started)
            ps = {}
            out["error"] = out["error"] or f"bag: {exc}"
        steps, wall = _f(ps, "steps"), _f(ps, "wall_s")
        h = round(1e9 / rate_hz) * 1e-9
        out.update({
            "state": ps.get("state"),
            "steps": int(steps) if steps is not None else None,
            "samples": int(_f(ps, "samples") or 0),
            "wall_s": wall,
            "steps_per_wall_s": _f(ps, "steps_per_wall_s"),
            "rtf": steps * h / wall if steps and wall else None,
            "rtf_steady": probe.steady_rtf(),
            "command_timeouts": int(_f(ps, "command_timeouts") or 0),
            "deadline_misses": int(_f(ps, "deadline_misses") or 0),
            "stale_commands": int(_f(ps, "stale_commands") or 0),
            "lat_med_ms": _f(ps, "latency_median_ms"),
            "lat_p99_ms": _f(ps, "latency_p99_ms"),
        })
        out["miss_rate"] = out["deadline_misses"] / steps if steps else None
    finally:
        Probe.current = None
        shutil.rmtree(tmp, ignore_errors=True)
    out["cpu_run"] = probe.rates("start", "end")
    out["cpu_life"] = probe.lifetime()
    out["bench_wall_s"] = time.monotonic() - t0
    tag = "ok" if out["ok"] else ("CUT" if out["cut"] else f"FAILED ({out['error'] or out.get('run_status')})")
    extra = ""
    if out["steps"]:
        extra = (f"{out['steps']} steps, rtf {fmt(out['rtf'])}x, timeouts {out['command_timeouts']}" if mode == "lockstep"
                 else f"{out['steps']} steps, p99 {fmt(out['lat_p99_ms'], '.3f')} ms, misses {out['deadline_misses']}")
    print(f"  [{time.strftime('%H:%M:%S')}] {mode:<8} {rate_hz:>5g} Hz {variant:<12} {out['bench_wall_s']:5.1f} s wall"
          f"  {tag}  {extra}", file=sys.stderr, flush=True)
    return out


# ----------------------------------------------------------------------------- report
def fmt(v, spec=".2f", none="n/a"):
    return none if v is None else format(v, spec)


def has_data(r: dict) -> bool:
    return bool(r.get("steps"))


def agg(runs: list[dict], key: str):
    return median([r.get(key) for r in runs if has_data(r)])


def cpu_agg(runs: list[dict], which: str) -> dict[str, float | None]:
    names = [*NAMES, "supervisor"]
    return {n: median([r[which].get(n) for r in runs if has_data(r) and r.get(which)]) for n in names}


def paired_ratio(runs_a: list[dict], runs_b: list[dict], key: str):
    """Median over repeats of a[key] / b[key] (same repeat index)."""
    vals = [a.get(key) / b.get(key) for a, b in zip(runs_a, runs_b)
            if has_data(a) and has_data(b) and a.get(key) and b.get(key)]
    return median(vals)


def report(out, m, settings, lock, rt, execs):
    w = out.write
    w("heli_2dof node-graph benchmark (benchmarks/loop.py)\n")
    w("=" * 96 + "\n")
    w(f"machine : nproc={m['nproc']} (usable {m['usable_cpus']}), {m['cpu']}\n")
    w(f"          python {m['python']}, numpy {m['numpy']}, rclpy {m['rclpy']}, RMW {m['rmw']}\n")
    w(f"          {m['platform']}\n")
    la0, la1 = m["loadavg_start"], m["loadavg_end"]
    w(f"load    : 1/5/15-min load average {la0[0]:.2f}/{la0[1]:.2f}/{la0[2]:.2f} at start, "
      f"{la1[0]:.2f}/{la1[1]:.2f}/{la1[2]:.2f} at end (shared machine)\n")
    w(f"mode    : {'--quick' if settings['quick'] else 'full'}; config/paper.yaml, controller {CONTROLLER}, "
      f"ROS_DOMAIN_ID={settings['domain_id']}, LOCALHOST discovery, cpu_dma_latency_us "
      f"{settings['cpu_dma_latency_us']}; figures are medians over repeats\n")
    w(f"variants: <executor>/<compose>: HELI_EXECUTOR = "
      f"{', '.join(sorted({f'{k.split(chr(47))[0]} ({EXECUTOR_CLASSES[k.split(chr(47))[0]]})' for k in execs}))}; "
      f"compose none = one process per node, loop = plant_sim, reference, fault_injector and the controller in one "
      f"heli_container process (heli run's default), the recorder alone; all = every node, the recorder too, in one "
      f"container; loop-dds = the loop's container with the messages "
      f"between the composed nodes through DDS (HELI_INTRA_PROCESS=off); each process spins in "
      f"{spin.SPIN_POLL_S * 1e3:.0f} ms spin_once slices\n\n")

    # ---- 1
    d, n = settings["lockstep_duration_s"], settings["lockstep_repeats"]
    w(f"1. Lockstep real-time factor at 1 kHz  ({d:g} s sim x {n} repeats per executor; RTF = steps*h / plant wall_s)\n")
    w("   steady = /clock sample 1..last as received by the supervisor (leaves out a stall on sample 0)\n\n")
    w(f"   {'variant':<12}{'RTF':>8}{'min..max':>14}{'steady':>9}{'steps/s':>9}{'lat med':>9}{'lat p99':>9}"
      f"{'timeouts':>10}{'cut/fail':>10}\n")
    w("   " + "-" * 86 + "\n")
    for ex in execs:
        runs = lock[ex]
        good = [r for r in runs if has_data(r)]
        rtfs = [r["rtf"] for r in good if r.get("rtf")]
        w(f"   {ex:<12}{fmt(agg(runs, 'rtf')):>7}x"
          f"{(fmt(min(rtfs)) + '..' + fmt(max(rtfs))) if rtfs else 'n/a':>14}"
          f"{fmt(agg(runs, 'rtf_steady')):>8}x{fmt(agg(runs, 'steps_per_wall_s'), '.0f'):>9}"
          f"{fmt(agg(runs, 'lat_med_ms'), '.3f'):>9}{fmt(agg(runs, 'lat_p99_ms'), '.3f'):>9}"
          f"{sum(r.get('command_timeouts', 0) for r in runs):>10}{_cutfail(runs):>10}\n")
    w("   (lat = plant: state published -> applied command for it received, ms; one sample in flight)\n")
    w(f"\n   CPU s per wall s during the stepping phase (median; 1.00 = one core busy; {m['usable_cpus']} usable):\n")
    _cpu_table(w, lock, execs, "cpu_run")

    # ---- 2
    dr, nr = settings["realtime_duration_s"], settings["realtime_repeats"]
    w(f"\n2. Real time (plant wall timer), {dr:g} s x {nr} repeat(s) per executor and rate\n\n")
    w(f"   {'rate':>6} {'variant':<12}{'steps':>7}{'lat med':>9}{'lat p99':>9}{'misses':>8}{'miss %':>9}"
      f"{'timeouts':>10}{'CPU total':>11}{'cut/fail':>10}\n")
    w("   " + "-" * 87 + "\n")
    for rate in settings["realtime_rates"]:
        for ex in execs:
            runs = rt[(rate, ex)]
            tot = [sum(v for v in r["cpu_run"].values() if v is not None) for r in runs if has_data(r) and r["cpu_run"]]
            w(f"   {rate:>4g}Hz {ex:<12}{fmt(agg(runs, 'steps'), '.0f'):>7}{fmt(agg(runs, 'lat_med_ms'), '.3f'):>9}"
              f"{fmt(agg(runs, 'lat_p99_ms'), '.3f'):>9}{fmt(agg(runs, 'deadline_misses'), '.0f'):>8}"
              f"{fmt(None if agg(runs, 'miss_rate') is None else agg(runs, 'miss_rate') * 100, '.2f'):>9}"
              f"{fmt(agg(runs, 'command_timeouts'), '.0f'):>10}{fmt(median(tot)):>11}"
              f"{_cutfail(runs):>10}\n")
    w("   (lat = plant: state published -> applied command stamped with it received, ms; miss = the command\n"
      "    for sample k had not arrived when sample k+1 was due; miss % = deadline_misses / steps)\n")
    for rate in settings["realtime_rates"]:
        w(f"\n   CPU s per wall s, real time {rate:g} Hz (stepping phase; median):\n")
        _cpu_table(w, {ex: rt[(rate, ex)] for ex in execs}, execs, "cpu_run")
    w("\n   CPU s per wall s over each process's life (start .. just before stop), real time 1 kHz:\n")
    _cpu_table(w, {ex: rt[(settings['realtime_rates'][-1], ex)] for ex in execs}, execs, "cpu_life")

    # ---- 3
    base = execs[0]
    w(f"\n3. Side by side: ratios to {base} (median of per-repeat ratios; >1 = larger)\n\n")
    others = [ex for ex in execs if ex != base]
    if not others:
        w("   only one variant was run\n")
    else:
        w(f"   {'figure':<44}" + "".join(f"{ex + ' : ' + base:>26}" for ex in others) + "\n")
        w("   " + "-" * (44 + 26 * len(others)) + "\n")
        rows = [("lockstep 1 kHz RTF", lock, "rtf"), ("lockstep 1 kHz steady RTF", lock, "rtf_steady"),
                ("lockstep 1 kHz latency p99", lock, "lat_p99_ms")]
        for rate in settings["realtime_rates"]:
            rt_ex = {ex: rt[(rate, ex)] for ex in execs}
            rows += [(f"real time {rate:g} Hz latency median", rt_ex, "lat_med_ms"),
                     (f"real time {rate:g} Hz latency p99", rt_ex, "lat_p99_ms"),
                     (f"real time {rate:g} Hz CPU total (s/s)", rt_ex, "_cpu_total")]
        for label, table, key in rows:
            cells = []
            for ex in others:
                if key == "_cpu_total":
                    a = median([sum(v for v in r["cpu_run"].values() if v is not None)
                                for r in table[ex] if has_data(r) and r["cpu_run"]])
                    b = median([sum(v for v in r["cpu_run"].values() if v is not None)
                                for r in table[base] if has_data(r) and r["cpu_run"]])
                    cells.append(a / b if a and b else None)
                else:
                    cells.append(paired_ratio(table[ex], table[base], key))
            w(f"   {label:<44}" + "".join(f"{fmt(c):>26}" for c in cells) + "\n")

    # ---- goals
    w(f"\n   budgets: a lockstep run still stepping after {settings['lockstep_budget_s']:g} s of wall time, or a real-time run"
      f" after {settings['realtime_budget_s']:g} s, is cut;\n   its plant figures up to the cut (final heli/plant_sim status,"
      " state 'interrupted') are included above.\n")
    w("\n   goals:\n")
    for ex in execs:
        rtf = agg(lock[ex], "rtf")
        rt1 = rt[(settings["realtime_rates"][-1], ex)]
        p99, miss = agg(rt1, "lat_p99_ms"), agg(rt1, "miss_rate")
        goal = GOAL_LOCKSTEP_RTF_COMPOSED if not ex.endswith("/none") else GOAL_LOCKSTEP_RTF
        w(f"     {ex:<12} lockstep 1 kHz RTF >= {goal:g}x: {fmt(rtf)}x -> {_met(rtf, goal, True)}"
          f" | real time 1 kHz p99 <= {GOAL_RT_P99_MS:g} ms: {fmt(p99, '.3f')} ms -> {_met(p99, GOAL_RT_P99_MS)}"
          f" | misses <= {GOAL_RT_MISS * 100:g} %: {fmt(None if miss is None else miss * 100, '.2f')} % -> "
          f"{_met(miss, GOAL_RT_MISS)}\n")
    failures = [r for runs in list(lock.values()) + list(rt.values()) for r in runs if not r["ok"]]
    if failures:
        w("\n   failed runs:\n")
        for r in failures:
            w(f"     {r['mode']} {r['rate_hz']:g} Hz {r['executor']}: {r['error'] or r.get('run_status')}"
              f" [{r.get('steps') or 0} of {r.get('samples') or '?'} samples stepped]\n")
    w(f"\ntotal benchmark wall time: {settings['total_wall_s']:.1f} s\n")


def _cutfail(runs):
    return f"{sum(r['cut'] for r in runs)}/{sum(not r['ok'] and not r['cut'] for r in runs)}"


def _met(v, goal, higher=False):
    if v is None:
        return "n/a"
    return "MET" if (v >= goal if higher else v <= goal) else "NOT MET"


def _cpu_table(w, table, execs, which):
    names = [*NAMES, "supervisor"]
    w(f"     {'variant':<12}" + "".join(f"{n:>15}" for n in names) + f"{'total':>9}\n")
    for ex in execs:
        c = cpu_agg(table[ex], which)
        vals = [c[n] for n in names]
        total = sum(v for v in vals if v is not None) if any(v is not None for v in vals) else None
        w(f"     {ex:<12}" + "".join(f"{fmt(v):>15}" for v in vals) + f"{fmt(total):>9}\n")


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (2 s), fewer repeats")
    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON ('-': stdout; the table then goes to stderr)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID of the graphs (default: one reserved machine-wide, as heli run does)")
    ap.add_argument("--executors", default="events", help="comma-separated subset of single,multi,events (default events)")
    ap.add_argument("--compose", default="none,loop,loop-dds",
                    help="comma-separated heli run --compose modes to compare, and loop-dds: the loop's "
                         "container without intra-process delivery (default none,loop,loop-dds)")
    ap.add_argument("--cpu-dma-latency", type=int, default=0, metavar="US",
                    help="hold /dev/cpu_dma_latency at US microseconds in every run (default 0, as "
                         "config/realtime.yaml does; -1 = the system's setting)")
    args = ap.parse_args(argv)
    from heli_common.errors import ConfigError

    try:  # the range of the cpu_dma_latency_us setting
        _machine.check_dma_latency(args.cpu_dma_latency)
    except ConfigError as exc:
        ap.error(str(exc))
    realtime = {"cpu_dma_latency_us": args.cpu_dma_latency}  # the settings of every run

    t_start = time.perf_counter()
    m = machine()
    install_hooks()
    execs = list(available_executors())
    if args.executors:
        execs = [e for e in args.executors.split(",") if e in execs]
    composes = [c for c in args.compose.split(",") if c in (*launcher.COMPOSE_MODES, "loop-dds")]
    execs = [f"{e}/{c}" for e in execs for c in composes]
    domain_id = args.domain_id if args.domain_id is not None else reserve_domain()
    if args.quick:
        lock_d, lock_n, rt_d, rt_n = 2.0, 3, 2.0, 1
    else:
        lock_d, lock_n, rt_d, rt_n = 5.0, 3, 5.0, 1
    rates = [500.0, 1000.0]
    # Stepping-phase wall budgets: a lockstep run slower than ~0.25x, or a real-time run more
    # than 2x late, is cut (the plant's figures up to the cut are still reported).
    lock_budget = LOCKSTEP_BUDGET_PER_SIM_S * lock_d + LOCKSTEP_TIMEOUT_S
    rt_budget = REALTIME_BUDGET_PER_SIM_S * rt_d + 2.0
    cfg = load_config(PAPER_YAML)
    saved_exec = os.environ.get("HELI_EXECUTOR")

    print(f"running: lockstep 1 kHz {lock_d:g} s x {lock_n}, real time {rates} {rt_d:g} s x {rt_n}, "
          f"executors {execs}, domain {domain_id}", file=sys.stderr, flush=True)
    lock = {ex: [] for ex in execs}
    rt = {(rate, ex): [] for rate in rates for ex in execs}
    try:
        for _ in range(lock_n):
            for ex in execs:
                lock[ex].append(run_once(cfg, ex, "lockstep", 1000.0, lock_d, domain_id, lock_budget, realtime))
        for _ in range(rt_n):
            for rate in rates:
                for ex in execs:
                    rt[(rate, ex)].append(run_once(cfg, ex, "realtime", rate, rt_d, domain_id, rt_budget, realtime))
    finally:
        os.environ.pop("HELI_INTRA_PROCESS", None)
        if saved_exec is None:
            os.environ.pop("HELI_EXECUTOR", None)
        else:
            os.environ["HELI_EXECUTOR"] = saved_exec

    m["loadavg_end"] = list(os.getloadavg())
    settings = {"quick": args.quick, "domain_id": domain_id, "cpu_dma_latency_us": args.cpu_dma_latency,
                "lockstep_duration_s": lock_d,
                "lockstep_repeats": lock_n, "realtime_duration_s": rt_d, "realtime_repeats": rt_n,
                "realtime_rates": rates, "lockstep_timeout_s": LOCKSTEP_TIMEOUT_S, "executors": execs,
                "lockstep_budget_s": lock_budget, "realtime_budget_s": rt_budget,
                "total_wall_s": time.perf_counter() - t_start}
    table = sys.stderr if args.json == "-" else sys.stdout
    report(table, m, settings, lock, rt, execs)
    if args.json:
        data = {"machine": m, "settings": settings, "lockstep": lock,
                "realtime": {f"{rate:g}Hz/{ex}": runs for (rate, ex), runs in rt.items()}}
        write_json(args.json, data, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
