"""How long ``heli analyze`` takes, and how much memory it holds, on a bag with many tiny
/diagnostics messages (docs/bags.md, "Reading is bounded").

The bag is a short ``heli sim`` run (sampled, 1 kHz) with ``--messages`` extra /diagnostics
messages interleaved through it: each one a ``heli/plant_sim`` status of two key/value pairs
(about 120 bytes).  ``heli analyze`` is run on it in a child process ``--repeat`` times; printed
are the median wall time and the median peak RSS of the child (``ru_maxrss``), and the same
for the run without the extra messages, whose cost is the interpreter, the imports and the
run itself.  ``--before DIR`` runs the same with the source tree at DIR (e.g. an export of
an earlier commit: ``git archive main | tar -x -C DIR``) for a before/after pair.  The
machine load (``os.getloadavg``) is printed first and last.

    .venv/bin/python benchmarks/bagread.py [--messages 1000000] [--repeat 3] [--before DIR] [--json -]
    .venv/bin/python benchmarks/bagread.py --make BAG --messages N   # only write the bag
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import cpu_model, usable_cpus, write_json

ROOT = Path(__file__).resolve().parents[1]
RUN_S = 2.0  # seconds of the run the diagnostics are added to
BLOCKS = 200  # the extra messages are written in this many blocks between the run's messages

_CHILD = ("import resource, sys\n"
          "from heli_2dof.cli.main import main\n"
          "rc = main(sys.argv[1:])\n"
          "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
          "sys.exit(rc)\n")


def make_bag(path: Path, messages: int) -> Path:
    """A ``heli sim`` run of RUN_S s with ``messages`` extra /diagnostics messages interleaved."""
    import numpy as np
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from heli_2dof.contract import topics as T
    from heli_2dof.sim.config import load_config
    from heli_2dof.sim.runs import simulate_to_bag
    from heli_bag import BagReader, BagWriter

    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        simulate_to_bag(load_config(ROOT / "config" / "realtime.yaml"), "adaptive", mode="sampled",
                        bag=run, duration_s=RUN_S)
        shutil.rmtree(path, ignore_errors=True)
        with BagReader(run) as src, BagWriter(path, custom_data=src.metadata["rosbag2_bagfile_information"].get(
                "custom_data") or {}) as dst:
            for topic, type_name in src.topics.items():
                dst.add_topic(topic, type_name)
            records = list(src.raw_messages())
            t0, t1 = src.start_time_ns, src.end_time_ns

            def make(ns: int, _values) -> DiagnosticArray:
                msg = DiagnosticArray()
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
                msg.status = [DiagnosticStatus(level=b"\x00", name="heli/plant_sim", message="ok",
                                               values=[KeyValue(key="steps", value="1"),
                                                       KeyValue(key="late", value="0")])]
                return msg

            template = dst.template(T.DIAGNOSTICS, make, 0)
            stamps = np.linspace(t0, t1, messages, dtype=np.int64) if messages else np.zeros(0, np.int64)
            blocks = np.array_split(stamps, BLOCKS)
            per_block = max(1, len(records) // BLOCKS)
            for i in range(0, len(records), per_block):
                for topic, t, data in records[i:i + per_block]:
                    dst.write_serialized(topic, data, t)
                block = blocks[i // per_block] if i // per_block < len(blocks) else stamps[:0]
                dst.write_rows([T.DIAGNOSTICS], [template], block, [None])
            for block in blocks[len(range(0, len(records), per_block)):]:
                dst.write_rows([T.DIAGNOSTICS], [template], block, [None])
    return path


def run(bag: Path, src: Path | None) -> tuple[float, float, int]:
    """``heli analyze BAG`` in a child: wall time (s), peak RSS (MiB) and exit status."""
    env = dict(os.environ, MPLBACKEND="Agg")
    if src is not None:
        env["PYTHONPATH"] = str(src)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _CHILD, "analyze", str(bag)], capture_output=True, text=True,
                       env=env, cwd=src or ROOT)
    wall = time.perf_counter() - t0
    kb = [int(ln.split()[1]) for ln in r.stderr.splitlines() if ln.startswith("PEAK_RSS_KB")]
    return wall, (kb[-1] / 1024 if kb else float("nan")), r.returncode


def measure(bag: Path, repeat: int, src: Path | None) -> dict[str, float]:
    walls, peaks = [], []
    for _ in range(repeat):
        wall, peak, code = run(bag, src)
        if code != 0:
            raise SystemExit(f"bagread: heli analyze {bag} exited {code}")
        walls.append(wall)
        peaks.append(peak)
    return {"wall_s": statistics.median(walls), "peak_rss_mib": statistics.median(peaks)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--messages", type=int, default=1_000_000, help="extra /diagnostics messages (default 1e6)")
    p.add_argument("--repeat", type=int, default=3, help="runs per case; the median is printed (default 3)")
    p.add_argument("--before", type=Path, default=None, metavar="DIR", help="also run the source tree at DIR")
    p.add_argument("--make", type=Path, default=None, metavar="BAG", help="only write the bag to BAG")
    p.add_argument("--json", default=None, metavar="DEST", help="write the figures as JSON to DEST (- = stdout)")
    a = p.parse_args(argv)
    if not 0 <= a.messages <= 10_000_000:
        p.error(f"--messages: expected an integer in [0, 10000000], got {a.messages}")
    if not 1 <= a.repeat <= 100:
        p.error(f"--repeat: expected an integer in [1, 100], got {a.repeat}")
    if a.before is not None and not (a.before / "heli_2dof" / "cli" / "main.py").is_file():
        p.error(f"--before: {a.before} is not a heli_2dof source tree (no heli_2dof/cli/main.py)")
    if a.make is not None:
        make_bag(a.make, a.messages)
        return 0
    print(f"# {cpu_model()}, {usable_cpus()} usable CPUs, load {os.getloadavg()[0]:.2f}")
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        plain, many = make_bag(Path(tmp) / "plain", 0), make_bag(Path(tmp) / "many", a.messages)
        size = sum(f.stat().st_size for f in many.iterdir()) / 2**20
        print(f"# bag: {RUN_S:g} s run + {a.messages} /diagnostics messages, {size:.1f} MiB")
        trees = ([("before", a.before)] if a.before is not None else []) + [("this", None)]
        for label, src in trees:
            for case, bag in (("run", plain), ("run+diagnostics", many)):
                r = results[f"{label} {case}"] = measure(bag, a.repeat, src)
                print(f"{label:>6}  {case:<16} wall {r['wall_s']:7.2f} s   peak RSS {r['peak_rss_mib']:7.1f} MiB")
    print(f"# load {os.getloadavg()[0]:.2f}")
    if a.json:
        write_json(a.json, {"messages": a.messages, "repeat": a.repeat, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
