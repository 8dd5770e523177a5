"""``heli sweep``: a seeded Monte Carlo campaign over random scenarios (docs/sweep.md).

    heli sweep --config FILE [--set NODE.PARAM=YAML ...] --scenarios N --seed S [--rate HZ]
               [--duration S] [--controllers adaptive,lqr_i] [--faults paper_bias,loe,bias_step,stuck,reversal]
               [--references sine,multisine] [--onset LO,HI] --out DIR [--workers N] [--chunk N]
               [--scheduler ADDR [--connect-timeout S] [--worker-timeout S]] [--no-bags] [--overwrite] [--check]

Scenarios come from :mod:`heli_2dof.campaign.engine`, run in batches (:mod:`heli_2dof.sim.batch`) on a
local process pool or, with ``--scheduler``, a dask.distributed cluster.  Writes to DIR:
summary.csv, summary.json, summary.md, distributions.png (:mod:`heli_2dof.campaign.summary`)
and, unless ``--no-bags``, ``worst/<controller>/<fault>_<index>/``: the worst scenario of each
controller and fault kind, re-run alone through :func:`heli_2dof.sim.runs.simulate_to_bag`, whose
metrics are checked against the batch's.

The output folder is created (and checked writable) before the first chunk runs.  summary.*
is written as soon as the campaign is done, before the worst cases are re-run, and again
after the re-runs; a re-run that fails is reported (one line on stderr, and in the summary)
and the others go on.

The verdict is the profile's own (``--profile rig``: the rig's checks only); the printed line,
summary.md's "Acceptance" heading and summary.json's ``verdict`` are the same verdict.

Exit status: 0 when the campaign ran (whatever the acceptance verdict, unless ``--check``:
then 1 on FAIL), 2 for bad input, 1 for a failed run (also when a worst-case re-run failed;
the summary is written all the same), 130 after Ctrl-C (a partial summary, marked
INTERRUPTED, is written).
"""

from __future__ import annotations

import math
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from heli_2dof.cli.args import path_arg
from heli_common import interrupts
from heli_common.errors import HeliInputError

#: Files and folders that ``heli sweep`` writes in --out (``--overwrite`` replaces only these).
OUTPUTS = ("summary.csv", "summary.json", "summary.md", "distributions.png", "worst")
#: A re-run whose metrics differ from the batch's by more than this (deg) is flagged.
RERUN_TOLERANCE_DEG = 1e-9


def register(sub) -> None:
    """Add ``heli sweep`` to the ``heli`` subcommands."""
    from heli_2dof.campaign.engine import FAULT_KINDS, ONSET_S, REFERENCE_KINDS

    p = sub.add_parser("sweep", help="Monte Carlo campaign over seeded random scenarios (batched; local or Dask)",
                       description="Run N seeded random scenarios (plant uncertainty, fault, reference) with each "
                                   "controller, batched; write summary.csv/.md/.json, distributions.png and the "
                                   "bags of the worst cases.")
    p.add_argument("--config", required=True, type=path_arg, help="base parameter YAML file")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=YAML",
                   help="override one base parameter (scenario values override these in turn)")
    p.add_argument("--scenarios", required=True, type=int, metavar="N", help="number of scenarios")
    p.add_argument("--seed", required=True, type=int, metavar="S", help="campaign seed (scenario i is drawn from (S, i))")
    p.add_argument("--rate", type=float, default=None, help="control rate in Hz (default: plant_sim.control_rate_hz)")
    p.add_argument("--duration", type=float, default=None, help="run length in s (default: plant_sim.duration_s)")
    p.add_argument("--controllers", default="adaptive,lqr_i", metavar="LIST",
                   help="comma-separated: adaptive, conventional, lqr, lqr_i (default adaptive,lqr_i)")
    p.add_argument("--faults", default=",".join(FAULT_KINDS), metavar="LIST",
                   help=f"comma-separated fault kinds (default {','.join(FAULT_KINDS)})")
    p.add_argument("--references", default=None, metavar="LIST",
                   help=f"comma-separated reference kinds (default {','.join(REFERENCE_KINDS)}; with --profile rig: "
                        "step,square,sine,multisine)")
    p.add_argument("--onset", default=None, metavar="LO,HI",
                   help=f"fault onset range in s (default {ONSET_S[0]:g},{ONSET_S[1]:g}; with --profile rig 8,12; "
                        "HI < duration)")
    p.add_argument("--profile", default="default", metavar="NAME",
                   help="default, or rig: initial states away from the reference, steps and square waves, faults "
                        "sized for the amplifiers, a feasibility check per draw (docs/sweep.md; for config/quanser.yaml)")
    p.add_argument("--out", required=True, metavar="DIR", type=path_arg, help="output folder")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: the usable CPUs)")
    p.add_argument("--chunk", type=int, default=None, help="scenarios per batch (default: N / workers, at most 500)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="run the chunks on the dask.distributed scheduler at ADDR (tcp://HOST:PORT)")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="with --scheduler: how long to try to reach the scheduler (default 10 s)")
    p.add_argument("--worker-timeout", type=float, default=60.0, metavar="S",
                   help="with --scheduler: how long chunks may wait on a cluster with no worker before the "
                        "campaign fails (default 60 s)")
    p.add_argument("--no-bags", action="store_true", help="do not re-run the worst cases into bags")
    p.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier campaign in --out")
    p.add_argument("--check", action="store_true", help="exit 1 when a required acceptance check fails")
    p.set_defaults(handler=cmd_sweep)


def _onset(text: str) -> tuple[float, float]:
    parts = [p.strip() for p in str(text).split(",")]
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise HeliInputError(f"--onset: expected LO,HI in s (two numbers), got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise HeliInputError(f"--onset: expected finite numbers, got {text!r}")
    return lo, hi


def _check_out(out: Path, overwrite: bool) -> None:
    """Refuse, before anything runs, an --out that is not a folder, cannot become one, or
    holds files of others (or of an earlier campaign, without ``overwrite``)."""
    if out.exists() and not out.is_dir():
        raise HeliInputError(f"--out {str(out)!r}: exists and is not a folder")
    parent = out.absolute().parent
    while not parent.exists() and parent != parent.parent:  # the nearest existing ancestor
        parent = parent.parent
    if not out.exists() and not parent.is_dir():
        raise HeliInputError(f"--out {str(out)!r}: cannot create the folder: {str(parent)!r} is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise HeliInputError(f"--out {str(out)!r}: not empty; pass --overwrite to replace an earlier campaign's outputs")
        others = sorted(p.name for p in out.iterdir() if p.name not in OUTPUTS and not p.name.startswith("."))
        worst = out / "worst"
        if worst.is_symlink() or (worst.exists() and not worst.is_dir()):
            others.insert(0, "worst")  # heli sweep writes a folder there
        if others:
            raise HeliInputError(f"--out {str(out)!r}: holds files that heli sweep did not write ({others[0]!r}); "
                                 "choose another folder")


def _create_out(out: Path) -> None:
    """Create --out (and its parents) and check that a file can be written in it; called
    when the campaign is checked and about to start (HeliInputError, one line)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".heli-sweep-", suffix=".probe"):
            pass
    except OSError as exc:
        raise HeliInputError(f"--out {str(out)!r}: cannot create the folder or write in it: "
                             f"{exc.strerror or exc.__class__.__name__}") from None


def _rerun_worst(base, result, out: Path) -> tuple[list[dict[str, Any]], bool]:
    """Re-run each worst case alone into a bag; compare its metrics with the batch's.

    Returns the records (one per worst case; a failed re-run has ``error``, the exception on
    one line, and no bag) and whether Ctrl-C stopped the re-runs.
    """
    from heli_2dof.campaign.engine import error_text, scenario_config
    from heli_2dof.campaign.summary import worst_cases
    from heli_2dof.analysis.metrics import AXES
    from heli_2dof.sim.batch import STATUSES
    from heli_2dof.sim.runs import simulate_to_bag

    records = []
    for ctrl, fault, i in worst_cases(result):
        m = result.metrics[ctrl]
        rec: dict[str, Any] = {"controller": ctrl, "fault": fault, "index": i,
                               "status": STATUSES[int(m["status"][i])],
                               "diverged_at_s": float(m["stopped_at_s"][i])}
        for j, axis in enumerate(AXES):
            rec[f"rms_post_{axis}_deg"] = float(m["rms_post_deg"][i, j])
        bag = out / "worst" / ctrl / f"{fault}_{i:06d}"
        cfg = scenario_config(base, result.spec, result.draws[i])
        try:
            interrupts.check()
            traj, am = simulate_to_bag(cfg, ctrl, mode="sampled", bag=bag, overwrite=True,
                                       label=f"worst {ctrl} {fault} #{i}",
                                       extra={"sweep_seed": str(result.spec.seed), "sweep_index": str(i)})
        except KeyboardInterrupt:
            interrupts.taken()
            shutil.rmtree(bag, ignore_errors=True)  # the half-done re-run
            return records, True
        except Exception as exc:  # noqa: BLE001 - one failed re-run must not lose the others (or the summary)
            shutil.rmtree(bag, ignore_errors=True)  # whatever it left is not a complete bag
            rec.update({"bag": None, "rerun_status": None, "rerun_max_diff_deg": None, "rerun_matches": False,
                        "error": error_text(exc)})
            records.append(rec)
            print(f"heli sweep: error: re-run of {ctrl} {fault} #{i} failed, no bag: {rec['error']}", file=sys.stderr)
            continue
        diff = 0.0
        for j, axis in enumerate(AXES):
            for w in ("pre", "post"):
                win = am["axes"][axis][w]
                for key, name in (("rmse_deg", "rms"), ("max_abs_deg", "max")):
                    a = math.nan if win is None else win[key]
                    b = float(m[f"{name}_{w}_deg"][i, j])
                    if not (math.isnan(a) and math.isnan(b)):
                        diff = max(diff, abs(a - b) if not (math.isnan(a) or math.isnan(b)) else math.inf)
        rec.update({"bag": str(bag.relative_to(out)), "rerun_status": traj.status, "rerun_max_diff_deg": diff,
                    "rerun_matches": traj.status == rec["status"] and diff <= RERUN_TOLERANCE_DEG})
        records.append(rec)
    return records, False


def cmd_sweep(args) -> int:
    """The ``heli sweep`` handler (see the module docstring)."""
    import signal

    from heli_common.validate import as_float

    def _terminate(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    base, controllers, spec = _sweep_spec(args)
    connect_timeout = as_float("--connect-timeout", args.connect_timeout, positive=True, high=3600.0)
    worker_timeout = as_float("--worker-timeout", args.worker_timeout, positive=True, high=86400.0)
    if args.scheduler is not None and args.workers is not None:
        raise HeliInputError("--workers: applies to local runs only; with --scheduler the cluster's workers run the chunks")
    out = Path(args.out)
    try:
        _check_out(out, args.overwrite)
    except OSError as exc:  # e.g. a parent that cannot be searched
        raise HeliInputError(f"--out {str(out)!r}: cannot inspect the folder: {exc.strerror or exc}") from None
    result = _run_sweep(args, base, spec, controllers, out, connect_timeout, worker_timeout)
    meta, worst, files, interrupted = _write_sweep(args, base, result, out)
    return _report_sweep(args, spec, controllers, result, meta, worst, files, interrupted, out)


def _sweep_spec(args) -> tuple[dict, list[str], Any]:
    """The config with ``--set`` applied, the controllers and the checked campaign spec."""
    from heli_2dof.campaign import rig
    from heli_2dof.campaign.engine import ONSET_S, PROFILES, CampaignSpec, parse_list
    from heli_2dof.sim.config import apply_overrides, load_config
    from heli_2dof.sim.scenario import CONTROLLERS
    from heli_common.validate import as_float

    controllers = parse_list("--controllers", args.controllers, CONTROLLERS)
    base = apply_overrides(load_config(args.config), args.set)
    plant = base.get("plant_sim", {})
    # defaults from the config, checked under the config's key names
    rate = args.rate if args.rate is not None else as_float(
        "plant_sim.control_rate_hz", plant.get("control_rate_hz", 1000.0), positive=True, high=1e6)
    duration = args.duration if args.duration is not None else as_float(
        "plant_sim.duration_s", plant.get("duration_s", 20.0), positive=True, high=1e5)
    if args.profile not in PROFILES:
        raise HeliInputError(f"--profile: expected one of {', '.join(PROFILES)}, got {args.profile!r}")
    is_rig = args.profile == "rig"
    kinds = rig.RIG_REFERENCE_KINDS if is_rig else _kinds("references")
    onset = rig.ONSET_S if is_rig else ONSET_S
    spec = CampaignSpec(
        scenarios=args.scenarios, seed=args.seed, rate_hz=rate, duration_s=duration,
        faults=parse_list("--faults", args.faults, _kinds("faults")),
        references=parse_list("--references", args.references if args.references is not None else ",".join(kinds),
                              kinds),
        onset_s=_onset(args.onset if args.onset is not None else f"{onset[0]:g},{onset[1]:g}"),
        profile=args.profile,
    ).validated()
    return base, controllers, spec


def _run_sweep(args, base: dict, spec, controllers: list[str], out: Path, connect_timeout: float,
               worker_timeout: float):
    """Run the campaign with a progress line; the output folder is created once it starts."""
    from heli_2dof.campaign.engine import run_campaign
    from heli_common.progress import Progress

    progress = Progress("heli sweep (scenario-seconds)", spec.scenarios * spec.duration_s * len(controllers))
    outcome = "failed"
    try:
        result = run_campaign(base, spec, controllers, workers=args.workers, chunk=args.chunk,
                              scheduler=args.scheduler, connect_timeout_s=connect_timeout,
                              worker_timeout_s=worker_timeout, progress=progress,
                              on_start=lambda: _create_out(out))
        outcome = "interrupted" if result.interrupted else "done"
    except KeyboardInterrupt:  # before the chunks started (the campaign catches it later)
        outcome = "interrupted"
        raise
    finally:
        progress.close(outcome)
    return result


def _write_sweep(args, base: dict, result, out: Path) -> tuple[dict, list[dict[str, Any]], list, bool]:
    """Write the summary, then re-run the worst cases to bags and write it again with them;
    ``(meta, worst-case records, files written, interrupted)``."""
    from heli_2dof.campaign.summary import write_outputs
    from heli_sim.plant import DEFAULT_PHYSICS_RATE_HZ

    # physics_rate_hz was validated by run_campaign's checks (plant_from_config)
    meta = {"config": _text(str(args.config)), "overrides": [_text(o) for o in args.set],
            "physics_rate_hz": base.get("plant_sim", {}).get("physics_rate_hz", DEFAULT_PHYSICS_RATE_HZ),
            "command": _text("heli " + " ".join(sys.argv[1:]))}
    if args.overwrite:
        shutil.rmtree(out / "worst", ignore_errors=True)  # a folder (_check_out)
    worst: list[dict[str, Any]] = []
    interrupted = result.interrupted
    rerun = not interrupted and not args.no_bags
    # the campaign's summary first: a failure (or a kill) during the re-runs cannot lose it
    files = write_outputs(out, result, {**meta, "worst_bags_pending": True} if rerun else meta)
    if rerun:
        worst, interrupted = _rerun_worst(base, result, out)
        if interrupted:  # the campaign is complete, only some worst-case bags are missing
            meta["worst_bags_interrupted"] = True
        files = write_outputs(out, result, meta, worst, plot=False)
    return meta, worst, files, interrupted


def _report_sweep(args, spec, controllers: list[str], result, meta: dict, worst: list[dict[str, Any]], files: list,
                  interrupted: bool, out: Path) -> int:
    """Print the acceptance checks and what was written; the exit status."""
    from heli_2dof.campaign.summary import acceptance, supervisor_stats, verdict

    failed = [w for w in worst if w.get("error")]
    checks = acceptance(result)
    text = verdict(checks, result)
    print(f"heli sweep: {spec.scenarios} scenarios x {len(controllers)} controllers, {spec.rate_hz:g} Hz, "
          f"{spec.duration_s:g} s, {result.executor}: {result.wall_s:.1f} s wall")
    for c in checks:
        mark = ("PASS" if c["passed"] else "FAIL") if c["required"] else ("ok" if c["passed"] else "exceeds (not required)")
        print(f"  [{c['scope']}] {c['check']}: {c['value']:.4g} (limit {c['limit']:g}) {mark}")
    print(f"acceptance ({args.profile} profile): {text}" + (" (reported; --check makes it the exit status)"
                                                           if text == "FAIL" and not args.check else ""))
    for g in supervisor_stats(result):
        print(f"  supervisor [{g['fault']}]: {g['reconfigured']} of {g['n']} runs reconfigured, {g['false_alarms']} "
              "false alarm(s)" + (f", {g['isolated']} of {g['single']} isolated" if g["single"] else "")
              + (f", first detection {g['delay_median_s']:.3f} s after the onset (median)"
                 if not math.isnan(g["delay_median_s"]) else ""))
    for rec in worst:
        if not rec["rerun_matches"] and not rec.get("error"):
            print(f"heli sweep: warning: re-run of {rec['controller']} #{rec['index']} differs from the batch by "
                  f"{rec['rerun_max_diff_deg']:.3g} deg (status {rec['rerun_status']} vs {rec['status']})", file=sys.stderr)
    bags = len(worst) - len(failed)
    print("wrote " + ", ".join(str(f) for f in files) + (f", {bags} worst-case bags in {out / 'worst'}" if bags else ""))
    if interrupted:
        what = ("some worst-case bags were not written" if meta.get("worst_bags_interrupted")
                else "the summary is partial and marked INTERRUPTED")
        print(f"heli sweep: interrupted; {what}", file=sys.stderr)
        return 130
    if failed:
        print(f"heli sweep: run failed: {len(failed)} of {len(worst)} worst-case re-runs failed (listed in "
              f"{out / 'summary.md'}); the campaign's summary is complete", file=sys.stderr)
        return 1
    if args.check and text != "PASS":
        return 1
    return 0


def _text(arg: str) -> str:
    """A command-line string as text for the summary: in an ASCII locale Python keeps the
    bytes it cannot decode as lone surrogates; they are decoded as UTF-8 here (U+FFFD where
    they are not UTF-8), so that the UTF-8 summary files can hold them."""
    return arg.encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def _kinds(what: str) -> tuple[str, ...]:
    from heli_2dof.campaign.engine import FAULT_KINDS, REFERENCE_KINDS

    return FAULT_KINDS if what == "faults" else REFERENCE_KINDS
