"""The benchmarks run and measure what they say (benchmarks/floor.py, benchmarks/wakeup.py, benchmarks/bagread.py).

Their figures are not asserted (speed belongs to the benchmarks, not to timed tests); what is
checked is that a short run completes, counts every lap or wake-up, and refuses bad options
with a message naming the option.  A short run starts DDS graphs and sleeps to a wall-clock
grid, so whether every lap reaches the bare recorder depends on the machine's load: those runs
are marked ``bench`` and run by `make bench`, not `make test`.  The option checks exit before
any of that and stay in `make test`, as does bagread.py's short run (no DDS, nothing timed
asserted).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"


def bench(script: str, *args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.bench
def test_floor_passes_every_lap_to_the_bare_recorder(tmp_path):
    out = tmp_path / "floor.json"
    r = bench("floor.py", "--topologies", "ring,full", "--seconds", "1", "--repeats", "1", "--cpu-dma-latency",
              "-1", "--domain-id", os.environ["ROS_DOMAIN_ID"], "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    variants = json.loads(out.read_text())["variants"]
    assert set(variants) == {"ring", "full"}
    for name, v in variants.items():
        assert v["rate_median"] > 0, name
        assert v["cpu_ms_per_lap"]["all"] > 0 and min(v["cpu_ms_per_lap"].values()) >= 0, (name, v)
    assert set(variants["ring"]["cpu_ms_per_lap"]) == {"plant", "controller", "fault", "all"}
    # Every endpoint matched before the first lap, so the bare recorder read every lap, the
    # warm-up's too, on each per-sample topic.
    (received,) = variants["full"]["recorder_received"]
    assert set(received) == {"state", "clock", "ref", "cmd", "cstate", "applied"}
    assert variants["full"]["recorder_missed"] == [0], received
    assert min(received.values()) >= variants["full"]["rates"][0] * 1.0 * 0.99, received


@pytest.mark.parametrize("args, names", [
    (["--topologies", "full+plant"], "role 'plant' is not one of full's"),
    (["--topologies", "graph+controller"], "expected one of ring, loop, full, graph"),
    (["--topologies", "mesh"], "'mesh'"),
    (["--cpu-dma-latency", "-2"], "--cpu-dma-latency: expected an integer in [-1, "),
    (["--repeats", "0"], "--repeats"),
])
def test_floor_refuses_bad_options(args, names):
    r = bench("floor.py", *args, timeout=60)
    assert r.returncode == 2
    assert names in r.stderr, r.stderr


@pytest.mark.bench
def test_wakeup_counts_every_period(tmp_path):
    out = tmp_path / "wakeup.json"
    r = bench("wakeup.py", "--seconds", "0.4", "--rates", "500", "--cpu-dma-latency", "-1", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert [(row["kind"], row["rate_hz"]) for row in rows] == [("sleep", 500.0), ("rclpy", 500.0)]
    for row in rows:
        assert row["wakes"] == 200
        assert 0.0 <= row["p99_ms"] <= row["max_ms"]
        assert 0.0 <= row["skipped_pct"] < 100.0


@pytest.mark.parametrize("args, names", [
    (["--rates", "500,abc"], "--rates: expected comma-separated numbers"),
    (["--rates", "0"], "--rates: each must be in [1, 10000] Hz"),
    (["--seconds", "-1"], "--seconds must be > 0"),
])
def test_wakeup_refuses_bad_options(args, names):
    r = bench("wakeup.py", *args, timeout=60)
    assert r.returncode == 2
    assert names in r.stderr, r.stderr


def test_make_test_leaves_the_load_dependent_runs_to_make_bench():
    """The runs above are marked ``bench``: `make test` and `make test-graph` deselect that mark,
    `make bench` selects it; the graph tests are `make test-graph`'s, the others `make test`'s,
    so that `make check` (both) runs every test that is not a benchmark."""
    makefile = (BENCH.parent / "Makefile").read_text()

    def recipe(target: str) -> str:
        return re.search(rf"^{target}:.*\n((?:\t.*\n)+)", makefile, re.M).group(1)

    assert '-m "not bench and not graph"' in recipe("test"), recipe("test")
    assert '-m "graph and not bench"' in recipe("test-graph"), recipe("test-graph")
    assert re.search(r"^check: test test-graph$", makefile, re.M)
    assert "-m bench" in recipe("bench"), recipe("bench")
    for fn in (test_floor_passes_every_lap_to_the_bare_recorder, test_wakeup_counts_every_period):
        assert any(m.name == "bench" for m in getattr(fn, "pytestmark", [])), fn.__name__


def test_bagread_measures_analyze_and_refuses_bad_options(tmp_path):
    out = tmp_path / "bagread.json"
    r = bench("bagread.py", "--messages", "2000", "--repeat", "1", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    results = json.loads(out.read_text())["results"]
    assert set(results) == {"this run", "this run+diagnostics"}
    assert all(v["wall_s"] > 0 and v["peak_rss_mib"] > 0 for v in results.values()), results
    for args, needle in ((["--messages", "-1"], "--messages"), (["--repeat", "0"], "--repeat"),
                         (["--before", str(tmp_path)], "--before")):
        r = bench("bagread.py", *args)
        assert r.returncode == 2 and needle in r.stderr, r.stderr
