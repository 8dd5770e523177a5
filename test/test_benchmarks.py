"""The benchmarks run and measure what they say (benchmarks/floor.py, benchmarks/wakeup.py, benchmarks/bagread.py).

Their figures are not asserted (speed belongs to the benchmarks, not to timed tests); what is
checked is that a short run completes, counts every lap or wake-up, and refuses bad options
with a message naming the option.  A short run starts DDS graphs and sleeps to a wall-clock
grid, so whether every lap reaches the bare recorder depends on the machine's load: those runs
are marked ``bench`` and run by `make bench`, not `make test`.  The option checks exit before
any of that and stay in `make test`, as does bagread.py's short run (no DDS, nothing timed
asserted), and the statistics that live.py and revisions.py base their verdicts on.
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


def in_benchmarks(code: str) -> dict:
    """``code`` run with benchmarks/ on sys.path, in a process of its own (a benchmark module
    sets its numerics' threads when imported); its last stdout line, as JSON."""
    r = subprocess.run([sys.executable, "-c", f"import sys, json; sys.path.insert(0, {str(BENCH)!r}); {code}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.splitlines()[-1])


def test_the_pooled_counts_interval_and_verdicts_of_live_py():
    """live.py's rate ratio of two Poisson counts: the point estimate is the ratio of the rates,
    the exact interval of equal counts is symmetric in the log (Clopper-Pearson at p = 1/2), it
    narrows with more events, and the verdict follows where the interval lies."""
    got = in_benchmarks(
        "import live; f = live.rate_ratio; p = lambda a, b: [v[-1] for v in live.pooled("
        "[{'misses': 0, 'late': a, 'steps': 50000}], [{'misses': 0, 'late': b, 'steps': 50000}], 0.1)]; "
        "print(json.dumps({'equal': f(100, 1000, 100, 1000), 'scaled': f(10, 1000, 20, 2000), "
        "'more': f(1000, 10000, 1000, 10000), 'none': f(0, 1000, 0, 1000), 'same': p(5000, 5000), "
        "'triple': p(100, 300), 'few': p(4, 7)}))")
    point, lo, hi = got["equal"]
    assert point == 1.0 and lo < 1.0 < hi and abs(lo * hi - 1.0) < 1e-9, got["equal"]
    assert got["scaled"][0] == 1.0, got["scaled"]  # the rates, not the counts
    assert lo < got["more"][1] < 1.0 < got["more"][2] < hi, got["more"]
    assert got["none"] is None
    assert got["same"] == ["yes (no events on either side)", "yes"], got["same"]
    assert got["triple"][1] == "NO" and got["few"][1] == "unresolved", got


def test_the_median_interval_of_revisions_py_takes_the_binomial_ranks():
    """The 95 % interval of a median of n ratios: ranks 4 and 12 of 15, 6 and 15 of 20 (P(X <= 3)
    = 1.8 % and P(X <= 5) = 2.1 % for X ~ Binomial(n, 1/2)), the extremes of 6 and of 8 (P(X <= 1)
    = 3.5 % for 8), and the extremes again where no ranks reach 95 % (5)."""
    got = in_benchmarks(
        "import revisions as r; print(json.dumps({n: r.median_interval([float(i) for i in range(n, 0, -1)]) "
        "for n in (5, 6, 8, 15, 20)}))")
    assert got == {"5": [1.0, 5.0], "6": [1.0, 6.0], "8": [1.0, 8.0], "15": [4.0, 12.0], "20": [6.0, 15.0]}, got
