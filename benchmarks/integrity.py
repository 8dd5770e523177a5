"""How fast and how lean hostile input is refused (docs/security.md).

For each input, ``heli sim`` is run in a child process ``--repeat`` times; printed are the
median wall time and the median peak RSS of the child (``ru_maxrss``), beside the same for
a plain bad value (``--set plant_sim.omega=[1.0]``), whose cost is the interpreter and the
imports: the ratio says what the hostile input adds.  The machine load (``uptime``) is
printed first and last; figures from a loaded machine are slower, not leaner.

    .venv/bin/python benchmarks/integrity.py [--repeat 5] [--json -]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from _machine import cpu_model, usable_cpus, write_json

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"

_CHILD = ("import resource, sys\n"
          "from heli_2dof.cli.main import main\n"
          "rc = main(sys.argv[1:])\n"
          "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
          "sys.exit(rc)\n")


def alias_bomb(levels: int = 9, width: int = 9) -> str:
    parts = [f"&a0 [{', '.join(['1.0'] * width)}]"]
    for k in range(1, levels):
        parts.append(f"&a{k} [{', '.join([f'*a{k - 1}'] * width)}]")
    return "[" + ", ".join(parts) + "]"


def run(args: list[str]) -> tuple[float, float, int]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    kb = [int(ln.split()[1]) for ln in r.stderr.splitlines() if ln.startswith("PEAK_RSS_KB")]
    return wall, (kb[-1] / 1024 if kb else float("nan")), r.returncode


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", metavar="DEST", help="also write the figures as JSON (- for stdout)")
    opts = ap.parse_args()
    load_before = uptime()
    print(f"machine: {cpu_model()}, {usable_cpus()} usable cores; {load_before}")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = yaml.safe_load(PAPER.read_text())
        cfg["/**/plant_sim"]["ros__parameters"]["omega"] = [1.0] * 10**6
        big = Path(tmp) / "big.yaml"
        big.write_text(yaml.safe_dump(cfg, default_flow_style=None, width=10**9))
        common = ["sim", "--config", str(PAPER), "--mode", "sampled", "--duration", "0.01", "--bag", f"{tmp}/b"]
        cases = {
            "baseline: --set plant_sim.omega=[1.0]": common + ["--set", "plant_sim.omega=[1.0]"],
            "alias bomb in --set (423 chars, 9^9 leaves)": common + ["--set", f"plant_sim.omega={alias_bomb()}"],
            "config file with a 10^6-element omega (5 MB)": ["sim", "--config", str(big), "--mode", "sampled",
                                                             "--bag", f"{tmp}/b"],
        }
        rows = {}
        for name, args in cases.items():
            samples = [run(args) for _ in range(opts.repeat)]
            rows[name] = {"median_wall_s": statistics.median(s[0] for s in samples),
                          "median_peak_rss_mb": statistics.median(s[1] for s in samples),
                          "exit_status": sorted({s[2] for s in samples})}
    base = rows["baseline: --set plant_sim.omega=[1.0]"]
    print(f"{'input':48s} {'wall [s]':>9s} {'x base':>7s} {'peak RSS [MB]':>14s} {'x base':>7s}  exit")
    for name, r in rows.items():
        print(f"{name:48s} {r['median_wall_s']:9.3f} {r['median_wall_s'] / base['median_wall_s']:7.2f} "
              f"{r['median_peak_rss_mb']:14.1f} {r['median_peak_rss_mb'] / base['median_peak_rss_mb']:7.2f}  "
              f"{r['exit_status']}")
    load_after = uptime()
    print(f"medians of {opts.repeat} runs each; {load_after}")
    if opts.json:
        write_json(opts.json, {"rows": rows, "repeat": opts.repeat, "uptime_before": load_before,
                               "uptime_after": load_after})
    return 0


if __name__ == "__main__":
    sys.exit(main())
