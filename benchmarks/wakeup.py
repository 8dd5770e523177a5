#!/usr/bin/env python3
"""Wake-up floor of a real-time step: how late a periodic wake-up runs on this machine.

    .venv/bin/python benchmarks/wakeup.py [--seconds 10] [--rates 500,1000] [--hog]
                                          [--cpu-dma-latency US] [--json PATH|-]

The real-time plant steps from an rclpy wall timer (``plant_sim``'s ``_on_tick``): a sample's
latency can never be below how late that timer runs.  This measures it without a graph, in
one process, for each rate, side by side:

* ``sleep``: a Python loop that sleeps to each due time of the grid (``time.sleep``, i.e.
  ``clock_nanosleep``): what the kernel and the hypervisor give a woken thread;
* ``rclpy``: a steady-clock rclpy timer spun by the nodes' executor (``make_executor``:
  rclpy's EventsExecutor by default), with nothing else to do: what the plant's step timer
  gets at best.

Lateness is measured as the plant measures ``tick_late``: wake-up time minus the due time on
the grid, a wake-up more than a period late counting the whole periods as skipped
(``behind``).  Figures: median, p99, p99.9 and max lateness, and the share of periods late by
more than a quarter period or skipped.  ``--hog`` runs a busy loop at normal priority on
CPU 0 meanwhile (as benchmarks/realtime.py --hog).  ``/dev/cpu_dma_latency`` is held at
``--cpu-dma-latency`` (default 0, as config/realtime.yaml holds it).
"""

from __future__ import annotations

import os

import _machine  # benchmarks/ is sys.path[0] when a benchmark runs as a script

_machine.single_threaded_numerics()

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def lateness(wakes: np.ndarray, first_due: float, period: float) -> tuple[np.ndarray, int]:
    """Per wake-up lateness on the grid that starts at ``first_due`` (the plant's rule: a
    wake-up a period or more late moves the grid on by the skipped periods), and the number
    of periods skipped."""
    late = np.empty(len(wakes))
    due, skipped = first_due, 0
    for i, w in enumerate(wakes):
        lag = w - due
        if lag >= period:
            behind = int(lag // period)
            skipped += behind
            due += behind * period
            lag -= behind * period
        late[i] = lag
        due += period
    return late, skipped


def sleep_loop(period: float, seconds: float) -> tuple[np.ndarray, float]:
    n = int(seconds / period)
    wakes = np.empty(n)
    start = time.monotonic() + period
    due = start
    for i in range(n):
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        wakes[i] = now = time.monotonic()
        due += period
        if due <= now:  # a wake-up a period late: on to the next due time after now, as rcl's timer
            due += ((now - due) // period + 1) * period
    return wakes, start


def rclpy_timer(period: float, seconds: float) -> tuple[np.ndarray, float]:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from heli_2dof.ros.nodes.spin import make_executor
    from heli_2dof.ros.nodes.timers import wall_timer

    from heli_2dof.ros import launcher

    env = launcher.graph_env()  # a DDS participant: loopback-only discovery, a private domain
    for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID"):
        os.environ[key] = env[key]
    n = int(seconds / period)
    wakes: list[float] = []
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("wakeup_bench")
        executor = make_executor()
        executor.add_node(node)

        def tick() -> None:
            wakes.append(time.monotonic())

        start = [0.0]
        timer = None

        def begin() -> None:  # the grid starts when the timer is created, as in plant_sim
            nonlocal timer
            starter.cancel()
            timer = wall_timer(node, period, tick)
            start[0] = time.monotonic() + period

        starter = wall_timer(node, 0.2, begin)
        while len(wakes) < n:
            executor.spin_once(timeout_sec=0.1)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return np.array(wakes[:n]), start[0]


def figures(kind: str, rate: float, seconds: float) -> dict:
    period = 1.0 / rate
    wakes, first_due = (sleep_loop if kind == "sleep" else rclpy_timer)(period, seconds)
    late, skipped = lateness(wakes, first_due, period)
    ms = late * 1e3
    return {"kind": kind, "rate_hz": rate, "wakes": len(wakes), "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)), "p999_ms": float(np.percentile(ms, 99.9)),
            "max_ms": float(ms.max()), "late_pct": float(100 * np.mean(late > period / 4)),
            "skipped_pct": float(100 * skipped / (len(wakes) + skipped))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="per rate and kind (default 10)")
    ap.add_argument("--rates", default="500,1000", help="Hz, comma-separated (default 500,1000)")
    ap.add_argument("--hog", action="store_true", help="a busy loop at normal priority on CPU 0 meanwhile")
    ap.add_argument("--cpu-dma-latency", type=int, default=0, metavar="US",
                    help="held on /dev/cpu_dma_latency meanwhile (-1: the system's setting)")
    ap.add_argument("--json", metavar="PATH", help="the figures as JSON (- for stdout)")
    args = ap.parse_args(argv)
    try:
        rates = [float(r) for r in args.rates.split(",")]
    except ValueError:
        ap.error(f"--rates: expected comma-separated numbers in Hz, got {args.rates!r}")
    if not rates or any(not 1.0 <= r <= 10_000.0 for r in rates):
        ap.error(f"--rates: each must be in [1, 10000] Hz, got {args.rates!r}")
    if args.seconds <= 0:
        ap.error(f"--seconds must be > 0, got {args.seconds:g}")
    try:
        _machine.check_dma_latency(args.cpu_dma_latency)
    except ValueError as exc:
        ap.error(str(exc))
    _machine.hold_dma_latency(args.cpu_dma_latency)
    hog = _machine.hog() if args.hog else None
    load0 = os.getloadavg()
    rows = []
    try:
        for rate in rates:
            for kind in ("sleep", "rclpy"):
                rows.append(figures(kind, rate, args.seconds))
                print(f"{kind} {rate:g} Hz: p99 {rows[-1]['p99_ms']:.3f} ms", file=sys.stderr, flush=True)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    load1 = os.getloadavg()
    print(f"\nwake-up lateness ({_machine.usable_cpus()} CPUs, {_machine.cpu_model()}); load {load0[0]:.2f} -> "
          f"{load1[0]:.2f}; {args.seconds:g} s per row{'; CPU hog on CPU 0' if args.hog else ''}; "
          f"cpu_dma_latency {args.cpu_dma_latency}\n")
    print(f"{'kind':6} {'rate':>7} {'wakes':>7} {'median ms':>10} {'p99 ms':>8} {'p99.9 ms':>9} {'max ms':>8} "
          f"{'late > T/4 %':>13} {'skipped %':>10}")
    for r in rows:
        print(f"{r['kind']:6} {r['rate_hz']:7g} {r['wakes']:7d} {r['median_ms']:10.3f} {r['p99_ms']:8.3f} "
              f"{r['p999_ms']:9.3f} {r['max_ms']:8.2f} {r['late_pct']:13.2f} {r['skipped_pct']:10.3f}")
    if args.json:
        _machine.write_json(args.json, {"load": [load0[0], load1[0]], "hog": args.hog, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
