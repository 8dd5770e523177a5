#!/usr/bin/env python3
"""What a reversal of one actuator leaves after a perfect detector: the post-fault RMS
against the delay of the accommodation, beside the bias faults' and the supervisor's.

    .venv/bin/python tools/reversal_oracle.py                                  # realtime.yaml, 1 kHz
    .venv/bin/python tools/reversal_oracle.py --config config/quanser.yaml --profile rig --rate 500

The draws are ``heli sweep``'s (``heli_2dof.campaign.engine.draw_scenario``) for the fault kinds
paper_bias, bias_step and reversal, with ``--seed`` and ``--scenarios``; on the rig profile only
the draws its feasibility check keeps.  Three sets of runs on them, each the adaptive law:

* the bias faults (paper_bias and bias_step), with the config as given;
* the reversals of one actuator, with the config as given (the supervisor as it sets it);
* the same reversals with the supervisor off and the fault ending at onset + d: the oracle that
  restores the actuator's sign d after the onset, with no error in its isolation: the fault
  acts on the first round(d x rate) samples (at least one) and no more.  The law goes on with
  whatever its state became meanwhile (the supervisor sets it back; the oracle does not).

Printed: the median post-fault RMS per axis (onset to end, as ``heli sweep``'s), its ratio to
the bias faults' median (both kinds together; each kind's own median is shown too), and the
runs that did not complete.  The delay at which the oracle's
ratio passes 3 is the longest any detector may take for the reversal's RMS to stay within 3
times the bias faults'.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from heli_2dof.campaign import engine, rig  # noqa: E402
from heli_2dof.sim.config import apply_overrides, load_config  # noqa: E402
from heli_common.errors import HeliInputError  # noqa: E402

BIAS_FAULTS = ("paper_bias", "bias_step")
DELAYS_MS = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0)


def _run(args: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Post-fault RMS (deg, per axis) and status codes of ``draws`` under ``base``."""
    base, spec, draws = args
    out = engine.run_draws(base, spec, draws, "adaptive")
    return out["rms_post_deg"], out["status"]


def _runs(pool, workers: int, base, spec, draws) -> tuple[np.ndarray, np.ndarray]:
    chunks = [draws[i::workers] for i in range(workers)]
    rms, status = np.zeros((len(draws), 2)), np.zeros(len(draws), dtype=int)
    for i, (r, s) in enumerate(pool.map(_run, [(base, spec, c) for c in chunks])):
        rms[i::workers], status[i::workers] = r, s
    return rms, status


def _end_s(onset_s: float, n: int, period: float) -> float:
    """The end of a fault that acts on the ``n`` samples from its first, ``period`` apart (the
    samples at ``k * period``): half a period past the n-th."""
    first = math.ceil(onset_s / period - 1e-9) * period
    return first + (n - 0.5) * period


def _row(label: str, rms: np.ndarray, status: np.ndarray, bias: np.ndarray) -> str:
    m = np.median(rms, axis=0)
    return (f"| {label} | {len(rms)} | {m[0]:.3g}, {m[1]:.3g} | {m[0] / bias[0]:.2f}, {m[1] / bias[1]:.2f} "
            f"| {int(np.count_nonzero(status != 0))} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(REPO / "config" / "realtime.yaml"))
    p.add_argument("--profile", choices=("default", "rig"), default="default")
    p.add_argument("--rate", type=float, default=1000.0, help="control rate [Hz] (default 1000)")
    p.add_argument("--seed", type=int, default=107)
    p.add_argument("--scenarios", type=int, default=600, help="draws (default 600; about 3/10 are reversals)")
    p.add_argument("--delays-ms", default=",".join(f"{d:g}" for d in DELAYS_MS),
                   help="the oracle's delays [ms], comma-separated")
    p.add_argument("--workers", type=int, default=None, help="processes (default: the usable CPUs)")
    p.add_argument("--set", action="append", default=[], metavar="NODE.KEY=VALUE", help="a config override")
    a = p.parse_args(argv)
    try:
        delays = [float(x) for x in a.delays_ms.split(",")]
    except ValueError:
        p.error(f"--delays-ms: expected comma-separated numbers, got {a.delays_ms!r}")
    if not all(np.isfinite(d) and d >= 0.0 for d in delays):
        p.error(f"--delays-ms: expected numbers >= 0, got {a.delays_ms!r}")
    if a.scenarios < 1:
        p.error(f"--scenarios: expected an integer >= 1, got {a.scenarios}")
    try:
        workers = engine.check_local_workers(a.workers)
        base = apply_overrides(load_config(a.config), a.set)
        off = apply_overrides(base, ["adaptive_controller.supervisor=false"])
        kw = dict(references=rig.RIG_REFERENCE_KINDS, onset_s=rig.ONSET_S, profile="rig") if a.profile == "rig" else {}
        spec = engine.CampaignSpec(a.scenarios, a.seed, a.rate, float(base["plant_sim"].get("duration_s", 20.0)),
                                   faults=(*BIAS_FAULTS, "reversal"), **kw).validated()
        engine.check_campaign(base, spec, ["adaptive"])
    except HeliInputError as exc:
        p.error(str(exc))
    draws = [d for d in (engine.draw_scenario(spec, i) for i in range(a.scenarios)) if d.feasible]
    bias = [d for d in draws if d.fault in BIAS_FAULTS]
    rev = [d for d in draws if d.fault == "reversal" and len(d.fault_params["actuators"]) == 1]
    if not bias or not rev:
        p.error(f"--scenarios {a.scenarios}: too few draws (bias faults {len(bias)}, single reversals {len(rev)})")
    period = 1.0 / a.rate
    t0 = time.perf_counter()
    print(f"{a.config}, profile {a.profile}, {a.rate:g} Hz, seed {a.seed}, {a.scenarios} draws, {workers} workers")
    print("\n| runs | n | median post-fault RMS pitch, yaw [deg] | ratio to the bias faults' | not completed |")
    print("|---|---|---|---|---|")
    with ProcessPoolExecutor(workers) as pool:
        rb, sb = _runs(pool, workers, base, spec, bias)
        mb = np.median(rb, axis=0)
        print(_row("bias faults", rb, sb, mb), flush=True)
        for kind in BIAS_FAULTS:
            sel = np.array([d.fault == kind for d in bias])
            print(_row(f"of which {kind}", rb[sel], sb[sel], mb))
        print(_row("reversal, the config's supervisor", *_runs(pool, workers, base, spec, rev), mb), flush=True)
        for d_ms in delays:
            n = max(1, round(d_ms * 1e-3 / period))
            healed = [dataclasses.replace(x, fault_params={**x.fault_params, "end_s": _end_s(x.onset_s, n, period)})
                      for x in rev]
            print(_row(f"reversal, oracle after {n} sample{'s' if n > 1 else ''} ({n * period * 1e3:g} ms)",
                       *_runs(pool, workers, off, spec, healed), mb), flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
