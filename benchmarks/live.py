#!/usr/bin/env python3
"""The live view's cost to the real-time loop: ``heli run --realtime`` with and without
``--live`` and a connected client, side by side.

    .venv/bin/python benchmarks/live.py                            # 5 pairs x 20 s at 500 Hz
    .venv/bin/python benchmarks/live.py --pairs 3 --duration 10 --rate 1000
    .venv/bin/python benchmarks/live.py --no-client                # the live view alone, no client

Each pair is two runs of the real command line (benchmarks/realtime.py's ``one_run``: config/
realtime.yaml, adaptive controller), one after the other, the order alternating from pair to
pair: ``heli run --realtime --rate R --duration D`` alone, and the same with ``--live PORT``
and a Foxglove WebSocket client that connects as soon as the live view listens, subscribes to
every channel and reads every message, as the Foxglove app does.  The figures are
realtime.py's, from the plant's final status in each bag (deadline misses, latency p99 and
median, late periods, the step timer's lateness p99); the table has the median over the runs
of each side, the live side's against the plain side's, and whether it is within
``--tolerance`` (10 %) of it.  A figure whose plain median is 0 is compared in absolute
terms (the live side must be 0 too).  The load average at start and end is printed: figures
measured on a loaded machine say so.

The deadline misses and the late periods are counts of rare events (a few in 10 000 steps), and
a median of per-run counts that small moves by tens of per cent from run to run.  They are
also pooled: each side's total over its total steps, the ratio of the two rates and its exact
95 % interval (the conditional binomial test of two Poisson counts).  Such a figure is within
the tolerance when the whole interval is, beyond it when the whole interval is, and otherwise
unresolved: more pairs or longer runs are needed to tell.

``--client-scheduling idle`` puts the client's thread in SCHED_IDLE, as a viewer started with
``chrt --idle 0`` is: it then reads only when the loop's processes leave a CPU free, the way a
viewer on another machine costs this one nothing but the live view's sends.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from scipy.stats import binomtest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _machine  # noqa: E402 - benchmarks/_machine.py: what every benchmark shares
import realtime  # noqa: E402 - benchmarks/realtime.py: one run and its figures

#: The figures compared: (key of realtime.one_run's result, column title).
FIGURES = (("miss_pct", "misses %"), ("p99_ms", "p99 ms"), ("median_ms", "median ms"), ("late_pct", "late %"),
           ("late_p99_ms", "late p99 ms"))
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
#: The counted figures pooled over each side's runs: (key of realtime.one_run's result, title).
COUNTS = (("misses", "misses"), ("late", "late periods"))
#: The confidence of the pooled figures' interval.
CONFIDENCE = 0.95


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Client(threading.Thread):
    """Connects to ``port`` until the run ends, subscribes to every channel and reads all."""

    def __init__(self, port: int, idle: bool = False) -> None:
        super().__init__(daemon=True)
        self.port, self.done, self.messages, self.connected = port, threading.Event(), 0, False
        self.idle = idle

    def run(self) -> None:
        from websockets.sync.client import connect

        if self.idle:  # this thread only (0: the calling thread)
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))

        while not self.done.is_set():
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=SUBPROTOCOLS, proxy=None, max_size=None,
                             open_timeout=5)
            except OSError:
                time.sleep(0.2)
                continue
            break
        else:
            return
        with ws:
            self.connected = True
            try:
                while True:
                    frame = ws.recv()
                    if isinstance(frame, bytes):
                        self.messages += 1
                        continue
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in msg["channels"]]}))
            except Exception:  # noqa: BLE001 - the live view stops with the run
                return


def figures(run: dict) -> dict:
    steps = run.get("steps") or 0
    return {"miss_pct": (run["misses"] or 0) / steps * 100 if steps else None, "p99_ms": run["p99_ms"],
            "median_ms": run["median_ms"], "late_pct": (run.get("late") or 0) / steps * 100 if steps else None,
            "late_p99_ms": run.get("late_p99_ms"), "status": run["status"]}


def rate_ratio(a: int, na: int, b: int, nb: int) -> tuple[float, float, float] | None:
    """The ratio of the rates ``b / nb`` to ``a / na`` of two Poisson counts, and its exact
    :data:`CONFIDENCE` interval: given ``a + b`` events, ``b`` is binomial with the proportion
    ``p = r nb / (r nb + na)`` of the ratio ``r``; Clopper-Pearson on ``p``.  None without events."""
    if a + b == 0 or na <= 0 or nb <= 0:
        return None
    ci = binomtest(b, a + b).proportion_ci(CONFIDENCE, method="exact")

    def ratio(p: float) -> float:
        return float("inf") if p >= 1.0 else p / (1.0 - p) * na / nb
    return (b / nb) / (a / na) if a else float("inf"), ratio(ci.low), ratio(ci.high)


def pooled(plain: list[dict], live: list[dict], tolerance: float) -> list[tuple]:
    """Per counted figure: the totals and steps of each side, the rate ratio, its interval and
    the verdict (``yes``: the interval within ``1 + tolerance``; ``NO``: beyond it; else
    ``unresolved``)."""
    rows = []
    for key, title in COUNTS:
        a = int(sum(r.get(key) or 0 for r in plain))
        b = int(sum(r.get(key) or 0 for r in live))
        na = int(sum(r.get("steps") or 0 for r in plain))
        nb = int(sum(r.get("steps") or 0 for r in live))
        rr = rate_ratio(a, na, b, nb)
        if rr is None:
            verdict = "yes (no events on either side)" if na and nb else "n/a"
        else:
            verdict = _machine.verdict(rr[1], rr[2], tolerance)
        rows.append((title, a, na, b, nb, rr, verdict))
    return rows


def live_run(rate: float, duration: float, extra: list[str], tmp: Path, i: int, with_client: bool = True,
             client_idle: bool = False) -> dict:
    port = free_port()
    client = Client(port, client_idle)
    if not with_client:
        client.done.set()  # the thread returns at once: no client connects
    client.start()
    try:
        out = realtime.one_run(rate, duration, [*extra, "--live", str(port)], tmp, 1000 + i)
    finally:
        client.done.set()
        client.join(timeout=30)
    out.update(client_connected=client.connected, client_messages=client.messages)
    if with_client:
        print(f"    client: {'connected' if client.connected else 'NEVER CONNECTED'}, {client.messages} messages read",
              file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--tolerance", type=float, default=0.10, help="allowed relative change (default 0.10)")
    ap.add_argument("--no-client", action="store_true",
                    help="the live side without a client: what the live view itself costs the loop")
    ap.add_argument("--client-scheduling", choices=("normal", "idle"), default="normal",
                    help="the client thread's scheduling class (idle: SCHED_IDLE; default normal)")
    ap.add_argument("--json", metavar="PATH", help="also write every run's figures as JSON")
    ap.add_argument("heli_run_args", nargs="*", help="more heli run options after --")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.duration <= 0 or args.rate <= 0 or args.tolerance < 0:
        ap.error("--pairs >= 1, --duration > 0, --rate > 0 and --tolerance >= 0 are required")
    load0 = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="heli_live_bench_"))
    plain: list[dict] = []
    live: list[dict] = []
    try:
        for i in range(args.pairs):
            order = ("plain", "live") if i % 2 == 0 else ("live", "plain")
            for side in order:
                if side == "plain":
                    plain.append(realtime.one_run(args.rate, args.duration, args.heli_run_args, tmp, i))
                else:
                    live.append(live_run(args.rate, args.duration, args.heli_run_args, tmp, i, not args.no_client,
                                         args.client_scheduling == "idle"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()
    print(f"\nheli run --realtime --rate {args.rate:g} --duration {args.duration:g}, config/realtime.yaml (adaptive), "
          f"{args.pairs} pairs, alternated: without --live, and with --live and "
          f"{'no client' if args.no_client else 'a client reading every channel'}"
          f"{' (client thread SCHED_IDLE)' if args.client_scheduling == 'idle' and not args.no_client else ''}"
          f"{'; heli run ' + ' '.join(args.heli_run_args) if args.heli_run_args else ''}")
    print(f"load average {load0[0]:.2f}/{load0[1]:.2f}/{load0[2]:.2f} at start, "
          f"{load1[0]:.2f}/{load1[1]:.2f}/{load1[2]:.2f} at end ({os.cpu_count()} CPUs)")
    connected = sum(bool(r.get("client_connected")) for r in live)
    print(f"completed: {sum(r['status'] == 'completed' for r in plain)}/{len(plain)} without, "
          f"{sum(r['status'] == 'completed' for r in live)}/{len(live)} with --live; client connected in "
          f"{connected}/{len(live)}, messages read per run: {[r.get('client_messages') for r in live]}\n")
    print(f"{'figure':>12} {'without':>10} {'with --live':>12} {'change':>9}  within {args.tolerance * 100:g} %")
    fp, fl = [figures(r) for r in plain], [figures(r) for r in live]
    ok_all = True
    for key, title in FIGURES:
        a = [f[key] for f in fp if f[key] is not None]
        b = [f[key] for f in fl if f[key] is not None]
        if not a or not b:
            print(f"{title:>12} {'n/a':>10} {'n/a':>12}")
            ok_all = False
            continue
        ma, mb = statistics.median(a), statistics.median(b)
        change = (mb - ma) / ma if ma else None
        ok = mb <= ma * (1 + args.tolerance) if ma else mb == 0
        ok_all &= ok
        shown = f"{change * 100:+.1f} %" if change is not None else "n/a"
        print(f"{title:>12} {ma:>10.4f} {mb:>12.4f} {shown:>9}  {'yes' if ok else 'NO'}")
    print(f"\npooled over each side's runs: events / steps, the rate ratio with --live and its exact "
          f"{CONFIDENCE * 100:g} % interval")
    resolved = True
    for title, a, na, b, nb, rr, verdict in pooled(plain, live, args.tolerance):
        shown = "n/a" if rr is None else f"{rr[0]:.2f} [{rr[1]:.2f}, {rr[2]:.2f}]"
        print(f"{title:>14} {a:>6d} / {na:<7d} {b:>6d} / {nb:<7d} {shown:>20}  within {args.tolerance * 100:g} %: "
              f"{verdict}")
        resolved &= not verdict.startswith("unresolved")
    print(f"\nwithin {args.tolerance * 100:g} % on every median: {'yes' if ok_all else 'no'}"
          + ("" if resolved else "; a pooled count is unresolved at these pairs and durations"))
    if args.json:
        Path(args.json).write_text(json.dumps({"load_start": load0, "load_end": load1, "plain": plain, "live": live},
                                              indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
