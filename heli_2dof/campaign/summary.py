"""The summary of a Monte Carlo campaign (:mod:`heli_2dof.campaign.engine`): tables, checks, figures.

Definitions (stated again in every ``summary.md``):

* errors are ``e = y - yd`` in degrees on the windows of :func:`heli_2dof.analysis.metrics.metrics`:
  ``pre`` is ``[1 s, onset)``, ``post`` is ``[onset, end]`` with ``onset`` the first sample
  at which the fault is active;
* a scenario *diverged* when its run did not complete (it left the plant's state bounds or
  its command became non-finite); in every statistic its post-fault RMS counts as infinite,
  so one divergence makes the worst case infinite;
* *adaptive below lqr_i* is counted per axis: the fraction of scenarios whose adaptive
  post-fault RMS on that axis is strictly below lqr_i's (a diverged lqr_i run loses to any
  completed adaptive run; two diverged runs count as not below).  The table also gives the
  fraction below on both axes and the fraction with the max over the axes below;
* acceptance, default profile: over the scenarios whose fault is one of
  :data:`~heli_2dof.campaign.engine.REQUIRED_FAULTS`, the adaptive controller has no divergence,
  per-axis median post-fault RMS <= 0.02 deg x s and worst <= 0.1 deg x s, and is below
  lqr_i in >= 95 % of the scenarios on each axis, with ``s = max(1, 1000 Hz / rate)`` (1 at
  1 kHz, 2 at 500 Hz: "errors <= 2x the 1 kHz figures").  Stuck actuators and direction
  reversals get the same lines, marked "not required";
* acceptance, rig profile (``--profile rig``): the checks of
  :func:`heli_2dof.campaign.rig.rig_stats` on the feasible draws of the required faults, and
  those only.  Each profile has one verdict, from its own checks.

This module never imports rclpy; matplotlib is imported only by :func:`plot_distributions`.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from heli_2dof.sim.conventions import AXES, TRANSIENT_S
from heli_common.errors import HeliRunError
from heli_controller import supervisor as sup
from heli_common.fileio import write_text_atomic
from heli_common.formats import jsonable, markdown_table
from heli_2dof.sim.batch import STATUSES
from heli_2dof.campaign.engine import (
    BIAS_STEP_V,
    DELTA_RANGE,
    FAULT_TYPES,
    LOE_RHO,
    MULTISINE_AMPLITUDE_DEG,
    MULTISINE_COMPONENTS,
    MULTISINE_FREQ_RAD_S,
    OMEGA_MAGNITUDE,
    REQUIRED_FAULTS,
    CampaignResult,
)

SUBJECT = "adaptive"
BASELINE = "lqr_i"
MEDIAN_LIMIT_DEG = 0.02
WORST_LIMIT_DEG = 0.1
BELOW_FRACTION = 0.95
#: Scope of the pooled required-fault statistics in tables.
REQUIRED = "required"
_BIG = 1e300

CSV_COLUMNS = (
    "index", "seed", "plant_seed", "controller", "omega_pitch", "omega_yaw", "delta_f_pitch",
    "delta_f_yaw", "delta_g", "fault", "fault_type", "fault_onset_s", "fault_params", "reference",
    "reference_params", "status", "diverged_at_s", "samples", "rms_pre_pitch_deg", "rms_pre_yaw_deg",
    "rms_post_pitch_deg", "rms_post_yaw_deg", "max_pre_pitch_deg", "max_pre_yaw_deg",
    "max_post_pitch_deg", "max_post_yaw_deg", "peak_u_pitch_v", "peak_u_yaw_v",
)

#: The columns summary.csv has after :data:`CSV_COLUMNS` when a controller ran with the
#: supervisor (docs/fault_tolerance.md); empty cells on the rows of the others.
SUPERVISOR_CSV_COLUMNS = (
    "sup_reconfigurations", "sup_first_detection_s", "sup_detection_delay_s", "sup_first_hypothesis",
    "sup_first_actuator", "sup_mode", "sup_lost_axis",
)


def threshold_scale(rate_hz: float) -> float:
    """``s`` of the acceptance limits: 1 at >= 1 kHz, 1000 / rate below (2 at 500 Hz)."""
    return max(1.0, 1000.0 / rate_hz)


# ----------------------------------------------------------------------------- per scenario
def rows(result: CampaignResult) -> list[dict[str, Any]]:
    """One dict per finished (scenario, controller), with the :data:`CSV_COLUMNS`."""
    out = []
    for ctrl in result.controllers:
        m = result.metrics.get(ctrl)
        if m is None:
            continue
        for i in np.flatnonzero(result.done[ctrl]):
            d = result.draws[i]
            r: dict[str, Any] = {
                "index": d.index, "seed": result.spec.seed, "plant_seed": d.plant_seed, "controller": ctrl,
                "omega_pitch": d.omega[0], "omega_yaw": d.omega[1],
                "delta_f_pitch": d.delta_f[0], "delta_f_yaw": d.delta_f[1], "delta_g": d.delta_g,
                "fault": d.fault, "fault_type": FAULT_TYPES[d.fault], "fault_onset_s": d.onset_s,
                "fault_params": d.fault_text(), "reference": d.reference, "reference_params": d.reference_text(),
                "status": STATUSES[int(m["status"][i])], "diverged_at_s": float(m["stopped_at_s"][i]),
                "samples": int(m["samples"][i]),
            }
            for name in ("rms_pre", "rms_post", "max_pre", "max_post"):
                for j, axis in enumerate(AXES):
                    r[f"{name}_{axis}_deg"] = float(m[f"{name}_deg"][i, j])
            for j, axis in enumerate(AXES):
                r[f"peak_u_{axis}_v"] = float(m["peak_u_v"][i, j])
            if "sup_reconfigurations" in m:
                r.update(_supervisor_row(m, i, d.onset_s))
            out.append(r)
    return out


def _supervisor_row(m: dict[str, np.ndarray], i: int, onset_s: float) -> dict[str, Any]:
    """The :data:`SUPERVISOR_CSV_COLUMNS` of row ``i``."""
    first = float(m["sup_first_s"][i])
    return {
        "sup_reconfigurations": int(m["sup_reconfigurations"][i]), "sup_first_detection_s": first,
        "sup_detection_delay_s": first - onset_s,
        "sup_first_hypothesis": sup.code_name(sup.HYPOTHESIS_NAMES, m["sup_first_hypothesis"][i]),
        "sup_first_actuator": sup.code_name(sup.AXES, m["sup_first_actuator"][i]),
        "sup_mode": sup.code_name(sup.MODE_NAMES, m["sup_mode"][i]),
        "sup_lost_axis": sup.code_name(sup.AXES, m["sup_lost_axis"][i]),
    }


def post_rms(result: CampaignResult, ctrl: str) -> np.ndarray:
    """(rows, 2) post-fault RMS in deg, +inf for diverged runs, NaN for runs not finished."""
    m = result.metrics.get(ctrl)
    n = result.rows
    if m is None:
        return np.full((n, 2), np.nan)
    diverged = (m["status"] != 0)[:, None]
    v = np.where(diverged, np.inf, m["rms_post_deg"])
    return np.where(result.done[ctrl][:, None], v, np.nan)


def _quantile(v: np.ndarray, q: float) -> float:
    """Quantile of ``v`` ignoring NaN, with +inf entries ranking above every finite one."""
    v = v[~np.isnan(v)]
    if v.size == 0:
        return math.nan
    r = float(np.quantile(np.where(np.isinf(v), _BIG, v), q))
    return math.inf if r >= _BIG / 10 else r


def _scopes(result: CampaignResult) -> list[tuple[str, np.ndarray]]:
    kinds = result.fault_kinds()
    scopes = [(f, kinds == f) for f in result.spec.faults]
    req = np.isin(kinds, REQUIRED_FAULTS)
    if req.any():
        scopes.append((REQUIRED, req))
    return scopes


def group_stats(result: CampaignResult) -> list[dict[str, Any]]:
    """Per controller and fault kind (and the pooled required faults): n, diverged, and the
    median, 95th percentile and worst post-fault RMS per axis."""
    out = []
    for ctrl in result.controllers:
        v = post_rms(result, ctrl)
        for scope, sel in _scopes(result):
            sel = sel & result.done[ctrl]
            g: dict[str, Any] = {"controller": ctrl, "fault": scope, "n": int(sel.sum()),
                                 "diverged": int(np.isinf(v[sel]).any(axis=-1).sum())}
            for j, axis in enumerate(AXES):
                g[f"median_{axis}_deg"] = _quantile(v[sel, j], 0.5)
                g[f"p95_{axis}_deg"] = _quantile(v[sel, j], 0.95)
                g[f"worst_{axis}_deg"] = _quantile(v[sel, j], 1.0)
            out.append(g)
    return out


def comparison(result: CampaignResult) -> list[dict[str, Any]]:
    """Per fault kind (and pooled required faults): how often adaptive is below lqr_i."""
    if SUBJECT not in result.controllers or BASELINE not in result.controllers:
        return []
    a, b = post_rms(result, SUBJECT), post_rms(result, BASELINE)
    both_done = result.done[SUBJECT] & result.done[BASELINE]
    out = []
    for scope, sel in _scopes(result):
        sel = sel & both_done
        below = a[sel] < b[sel]  # inf < inf is False
        n = int(sel.sum())
        frac = (lambda x: float(np.mean(x)) if n else math.nan)
        out.append({
            "fault": scope, "n": n,
            **{f"below_{axis}": frac(below[:, j]) for j, axis in enumerate(AXES)},
            "below_both": frac(below.all(axis=-1)),
            "below_max_axes": frac(a[sel].max(axis=-1) < b[sel].max(axis=-1)),
        })
    return out


def acceptance(result: CampaignResult) -> list[dict[str, Any]]:
    """The acceptance lines of the campaign's profile (see the module docstring): dicts with
    ``scope``, ``required``, ``check``, ``value``, ``limit`` and ``passed``."""
    if SUBJECT not in result.controllers or result.interrupted:
        return []
    if getattr(result.spec, "profile", "default") == "rig":
        return [{"scope": "rig", "required": True, **a} for a in _rig_stats(result)["acceptance"]]
    s = threshold_scale(result.spec.rate_hz)
    stats = {g["fault"]: g for g in group_stats(result) if g["controller"] == SUBJECT}
    comp = {c["fault"]: c for c in comparison(result)}
    scopes = [(REQUIRED, True)] if REQUIRED in stats else []
    scopes += [(f, False) for f in ("stuck", "reversal") if f in stats]
    out = []

    def line(scope: str, required: bool, check: str, value: float, limit: float, ok: bool) -> None:
        out.append({"scope": scope, "required": required, "check": check, "value": value,
                    "limit": limit, "passed": bool(ok)})

    for scope, required in scopes:
        g = stats[scope]
        line(scope, required, f"{SUBJECT}: diverged scenarios", g["diverged"], 0, g["diverged"] == 0)
        for axis in AXES:
            med, worst = g[f"median_{axis}_deg"], g[f"worst_{axis}_deg"]
            line(scope, required, f"{SUBJECT}: median post-fault RMS {axis} [deg]", med,
                 MEDIAN_LIMIT_DEG * s, med <= MEDIAN_LIMIT_DEG * s)
            line(scope, required, f"{SUBJECT}: worst post-fault RMS {axis} [deg]", worst,
                 WORST_LIMIT_DEG * s, worst <= WORST_LIMIT_DEG * s)
        if scope in comp:
            for axis in AXES:
                f = comp[scope][f"below_{axis}"]
                line(scope, required, f"{SUBJECT} below {BASELINE}, post-fault RMS {axis} [fraction]", f,
                     BELOW_FRACTION, f >= BELOW_FRACTION)
    return out


def verdict(checks: Sequence[dict[str, Any]], result: CampaignResult) -> str:
    if result.interrupted:
        return "NOT EVALUATED (campaign interrupted)"
    req = [c for c in checks if c["required"]]
    if not req:
        return "NOT EVALUATED (needs the adaptive controller and a required fault kind)"
    return "PASS" if all(c["passed"] for c in req) else "FAIL"


def _expected(fault: str, actuators: Sequence[str]) -> tuple[int, int]:
    """``(hypothesis, actuator)`` that isolates a single-actuator fault of ``fault`` on
    ``actuators``; ``(NONE, -1)`` for a fault the supervisor leaves to the law (the required
    faults, both actuators reversed: the control directions of eq. 4 flipped)."""
    if len(actuators) == 1 and fault in ("stuck", "reversal"):
        return (sup.LOST if fault == "stuck" else sup.REVERSED), sup.AXES.index(actuators[0])
    return sup.NONE, -1


def supervisor_stats(result: CampaignResult) -> list[dict[str, Any]]:
    """What the supervisor did, per fault kind (and the pooled required faults), when the
    adaptive controller ran with it; [] otherwise.

    Per scope: ``n`` runs; ``reconfigured`` (at least one reconfiguration); ``false_alarms``
    (a reconfiguration on a required fault, or before the fault's onset); ``single``, the
    single-actuator stuck or reversed runs, and ``isolated``, those whose first reconfiguration
    names the fault and its actuator; the first detection's delay after the onset (median, p90,
    max, over the reconfigured runs of a fault the supervisor is for); the last mode of each run.
    The rig profile counts the runs :func:`heli_2dof.campaign.rig.feasible_runs` keeps."""
    m = result.metrics.get(SUBJECT)
    if m is None or "sup_reconfigurations" not in m:
        return []
    draws = [result.draws[i] for i in range(result.rows)]
    done = result.done[SUBJECT].copy()
    if getattr(result.spec, "profile", "default") == "rig":
        from heli_2dof.campaign.rig import feasible_runs

        done &= feasible_runs(result, SUBJECT)[0]
    onset = np.array([d.onset_s for d in draws], float)
    expected = np.array([_expected(d.fault, d.fault_params.get("actuators", ())) for d in draws], int).reshape(-1, 2)
    n_reconf = np.nan_to_num(m["sup_reconfigurations"], nan=0.0)
    first = m["sup_first_s"]
    fired = n_reconf > 0
    early = fired & (first < onset)
    isolated = fired & (m["sup_first_hypothesis"] == expected[:, 0]) & (m["sup_first_actuator"] == expected[:, 1])
    out = []
    for scope, sel in _scopes(result):
        sel = sel & done
        for_it = scope in ("stuck", "reversal")
        delays = (first - onset)[sel & fired & ~early] if for_it else np.zeros(0)
        single = sel & (expected[:, 1] >= 0)
        modes = [sup.MODE_NAMES[int(c)] for c in m["sup_mode"][sel]]
        out.append({
            "fault": scope, "n": int(sel.sum()), "reconfigured": int((sel & fired).sum()),
            "false_alarms": int((sel & fired & (early | (not for_it))).sum()),
            "single": int(single.sum()), "isolated": int((single & isolated).sum()),
            "delay_median_s": _quantile(delays, 0.5), "delay_p90_s": _quantile(delays, 0.9),
            "delay_max_s": _quantile(delays, 1.0),
            "modes": {name: modes.count(name) for name in sup.MODE_NAMES if name in modes},
        })
    return out


def worst_cases(result: CampaignResult) -> list[tuple[str, str, int]]:
    """Per controller and fault kind, the worst scenario: ``(controller, fault, index)``.

    Diverged runs rank first (earliest divergence first), then the largest post-fault RMS
    over the axes.
    """
    out = []
    kinds = result.fault_kinds()
    for ctrl in result.controllers:
        m = result.metrics.get(ctrl)
        if m is None:
            continue
        for fault in result.spec.faults:
            idx = np.flatnonzero((kinds == fault) & result.done[ctrl])
            if idx.size == 0:
                continue
            diverged = m["status"][idx] != 0
            stop = np.where(diverged, m["stopped_at_s"][idx], np.inf)
            rms = np.nan_to_num(m["rms_post_deg"][idx].max(axis=-1), nan=np.inf)
            order = np.lexsort((-rms, stop, ~diverged))
            out.append((ctrl, fault, int(idx[order[0]])))
    return out


# ----------------------------------------------------------------------------- files
def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, (float, np.floating)):
        if math.isnan(x):
            return "-"
        if math.isinf(x):
            return "inf (diverged)" if x > 0 else "-inf"
        return f"{x:.{digits}g}"
    return str(x)


def csv_text(table: Sequence[dict[str, Any]]) -> str:
    """The rows as CSV; floats in full precision (``repr``), NaN as an empty cell."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    columns = CSV_COLUMNS + (SUPERVISOR_CSV_COLUMNS if any("sup_mode" in r for r in table) else ())
    w.writerow(columns)
    for r in table:
        w.writerow(["" if isinstance(v, float) and math.isnan(v) else repr(v) if isinstance(v, float) else v
                    for v in (r.get(c, "") for c in columns)])
    return buf.getvalue()


def summary_dict(result: CampaignResult, meta: dict[str, Any], worst: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """Everything of the campaign as one dict (summary.json through :func:`json_text`)."""
    spec = result.spec
    checks = acceptance(result)
    runs = sum(int(d.sum()) for d in result.done.values())
    return {
        "campaign": {
            **meta, "scenarios": spec.scenarios, "seed": spec.seed, "rate_hz": spec.rate_hz,
            "duration_s": spec.duration_s, "controllers": list(result.controllers), "faults": list(spec.faults),
            "references": list(spec.references), "onset_s": list(spec.onset_s),
            "ranges": {"omega_magnitude": OMEGA_MAGNITUDE, "omega_sign": "independent per axis",
                       "delta_f": DELTA_RANGE, "delta_g": DELTA_RANGE, "loe_rho": LOE_RHO,
                       "bias_step_v": [-BIAS_STEP_V, BIAS_STEP_V],
                       "multisine_components": MULTISINE_COMPONENTS,
                       "multisine_frequency_rad_s": MULTISINE_FREQ_RAD_S,
                       "multisine_amplitude_deg": {"pitch": MULTISINE_AMPLITUDE_DEG[0], "yaw": MULTISINE_AMPLITUDE_DEG[1]}},
            "transient_s": TRANSIENT_S, "executor": result.executor, "workers": result.workers,
            "chunk": result.chunk, "wall_s": result.wall_s, "runs_finished": runs,
            "runs_total": spec.scenarios * len(result.controllers),
            "throughput_scenario_s_per_s": runs * spec.duration_s / result.wall_s if result.wall_s > 0 else None,
            "interrupted": result.interrupted,
        },
        "threshold_scale": threshold_scale(spec.rate_hz),
        "verdict": verdict(checks, result),
        "acceptance": checks,
        "groups": group_stats(result),
        "comparison": comparison(result),
        "worst": list(worst),
        "rows": rows(result),
        **({"rig": _rig_stats(result)} if getattr(spec, "profile", "default") == "rig" else {}),
        **({"supervisor": stats} if (stats := supervisor_stats(result)) else {}),
    }


def _rig_stats(result: CampaignResult) -> dict[str, Any]:
    from heli_2dof.campaign.rig import rig_stats

    return rig_stats(result)


def _inf_as_text(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _inf_as_text(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_inf_as_text(v) for v in x]
    if isinstance(x, (float, np.floating)) and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def json_text(summary: dict[str, Any]) -> str:
    """summary.json: NaN (no sample, not run) becomes null, an infinite statistic (a diverged
    run counted) the string "inf"."""
    return json.dumps(jsonable(_inf_as_text(summary)), indent=2, allow_nan=False) + "\n"


def _md_table(header: Sequence[str], body: Sequence[Sequence[Any]]) -> str:
    return markdown_table(header, body, cell=_fmt)


def markdown(summary: dict[str, Any]) -> str:
    """summary.md from :func:`summary_dict`'s output."""
    c = summary["campaign"]
    w: list[str] = []
    w.append(f"# heli sweep: {c['scenarios']} scenarios, seed {c['seed']}, {c['rate_hz']:g} Hz, {c['duration_s']:g} s\n")
    if c["interrupted"]:
        w.append(f"**INTERRUPTED: partial campaign, {c['runs_finished']} of {c['runs_total']} scenario runs "
                 "finished. The statistics below cover the finished runs only; the acceptance checks are not "
                 "evaluated.**\n")
    r = c["ranges"]
    w.append("## Campaign\n")
    w.append(f"- config: `{c.get('config')}`" + (f", overrides: `{' '.join(c['overrides'])}`" if c.get("overrides") else "") + "\n"
             f"- controllers: {', '.join(c['controllers'])}; all see the same scenarios\n"
             f"- faults: {', '.join(c['faults'])} (one per scenario, drawn uniformly), onset uniform in "
             f"[{c['onset_s'][0]:g}, {c['onset_s'][1]:g}] s; references: {', '.join(c['references'])}\n"
             f"- omega: magnitude in [{r['omega_magnitude'][0]:g}, {r['omega_magnitude'][1]:g}] per axis, sign "
             f"independent per axis; delta_f (per axis), delta_g in [{r['delta_f'][0]:g}, {r['delta_f'][1]:g}]; "
             f"LOE rho in [{r['loe_rho'][0]:g}, {r['loe_rho'][1]:g}]; bias step in +-{r['bias_step_v'][1]:g} V; "
             f"multisine: {r['multisine_components']} components, frequencies in "
             f"[{r['multisine_frequency_rad_s'][0]:g}, {r['multisine_frequency_rad_s'][1]:g}] rad/s\n"
             f"- physics rate {c.get('physics_rate_hz', '-')} Hz; executor: {c['executor']}, chunk {c['chunk']}; "
             f"wall {c['wall_s']:.1f} s, {_fmt(c['throughput_scenario_s_per_s'])} scenario-s simulated per wall s\n")
    w.append(f"\n## Acceptance: {summary['verdict']}\n")
    if "rig" in summary:
        w.append("The rig profile's checks (adaptive controller, feasible draws with a required fault; see "
                 "\"Rig campaign\" below).\n\n")
    else:
        s = summary["threshold_scale"]
        w.append(f"Limits scaled by s = {s:g} (1 at 1 kHz, 2 at 500 Hz). Stuck actuators and direction reversals "
                 "are reported, not required.\n\n")
    if summary["acceptance"]:
        body = [[a["scope"] + ("" if a["required"] else " (not required)"), a["check"], a["value"], a["limit"],
                 ("PASS" if a["passed"] else "FAIL") if a["required"] else ("ok" if a["passed"] else "exceeds")]
                for a in summary["acceptance"]]
        w.append(_md_table(["scope", "check", "value", "limit", "result"], body))
    if "rig" in summary:
        from heli_2dof.campaign.rig import rig_markdown

        w.append(rig_markdown(summary["rig"], _fmt))
    w.append("\n## Post-fault RMS tracking error [deg]\n\n")
    body = [[g["controller"], g["fault"], g["n"], g["diverged"],
             *(g[f"{q}_{axis}_deg"] for axis in AXES for q in ("median", "p95", "worst"))]
            for g in summary["groups"]]
    w.append(_md_table(["controller", "fault", "n", "diverged", "median pitch", "p95 pitch", "worst pitch",
                        "median yaw", "p95 yaw", "worst yaw"], body))
    if summary["comparison"]:
        w.append(f"\n## {SUBJECT} below {BASELINE} (fraction of scenarios, post-fault RMS)\n\n")
        body = [[x["fault"], x["n"], x["below_pitch"], x["below_yaw"], x["below_both"], x["below_max_axes"]]
                for x in summary["comparison"]]
        w.append(_md_table(["fault", "n", "pitch", "yaw", "both axes", "max over axes"], body))
    if summary.get("supervisor"):
        w.append(supervisor_markdown(summary["supervisor"], "rig" in summary))
    if c.get("worst_bags_pending"):
        w.append("\n**Worst-case bags: being written (the worst cases are re-run now); this file is written "
                 "again when they are done.**\n")
    if c.get("worst_bags_interrupted"):
        w.append("\n**Interrupted while writing the worst-case bags: the table below lists those written.**\n")
    if summary["worst"]:
        w.append("\n## Worst cases (re-run alone, bag written)\n\n")
        body = [[x["controller"], x["fault"], x["index"], x["status"], x.get("diverged_at_s", math.nan),
                 x["rms_post_pitch_deg"], x["rms_post_yaw_deg"], x.get("bag") or "-",
                 x.get("rerun_max_diff_deg"),
                 "FAILED" if x.get("error") else "yes" if x.get("rerun_matches") else "NO"]
                for x in summary["worst"]]
        w.append(_md_table(["controller", "fault", "index", "status", "diverged at [s]", "post RMS pitch [deg]",
                            "post RMS yaw [deg]", "bag", "re-run max diff [deg]", "re-run matches"], body))
        failed = [x for x in summary["worst"] if x.get("error")]
        if failed:
            w.append("\n**Re-runs that failed (no bag):**\n\n")
            w.append("".join(f"- {x['controller']} {x['fault']} #{x['index']}: {x['error']}\n" for x in failed))
    w.append(
        "\n## Definitions\n\n"
        f"- e = y - yd in deg; pre window [{c['transient_s']:g} s, onset), post window [onset, end], onset = first "
        "sample with the fault active (as `heli analyze`).\n"
        "- diverged: the run left the plant's state bounds or its command became non-finite; its post-fault RMS "
        "counts as infinite in every statistic.\n"
        f"- {SUBJECT} below {BASELINE}: per axis, strictly smaller post-fault RMS in the same scenario.\n"
        "- One row per scenario and controller in summary.csv; everything in summary.json; distributions.png.\n")
    return "".join(w)


def supervisor_markdown(stats: Sequence[dict[str, Any]], rig: bool) -> str:
    """The "Supervisor" section of summary.md (:func:`supervisor_stats`)."""
    body = [[g["fault"], g["n"], g["reconfigured"], g["false_alarms"],
             f"{g['isolated']} of {g['single']}" if g["single"] else "-", g["delay_median_s"], g["delay_p90_s"],
             g["delay_max_s"], ", ".join(f"{k} {v}" for k, v in g["modes"].items()) or "-"] for g in stats]
    return (f"\n## Supervisor ({SUBJECT})\n\n"
            + ("Feasible draws only, as the rig campaign's statistics. " if rig else "")
            + "False alarm: a reconfiguration on a required fault, or before the fault's onset. Isolated: the "
            "first reconfiguration names the fault (stuck: lost; reversal: reversed) and its actuator, over the "
            "single-actuator faults. Delay: from the onset to the first reconfiguration [s]. Mode: the last one "
            "of each run.\n\n"
            + _md_table(["fault", "n", "reconfigured", "false alarms", "isolated", "delay median", "delay p90",
                         "delay max", "mode reached"], body))


def plot_distributions(result: CampaignResult, path: Path) -> Path:
    """distributions.png: post-fault RMS per controller and fault kind, per axis, log scale."""
    from heli_2dof.analysis.plots import new_figure, save_figure

    kinds = result.fault_kinds()
    faults = list(result.spec.faults)
    ctrls = list(result.controllers)
    fig = new_figure(1, 2, 4.8, width=max(11.0, 1.6 * len(faults) * len(ctrls)))
    axes = fig.subplots(1, 2, sharey=True)
    s = threshold_scale(result.spec.rate_hz)
    width = 0.8 / max(1, len(ctrls))
    for j, (ax, axis) in enumerate(zip(axes, AXES)):
        for k, ctrl in enumerate(ctrls):
            v = post_rms(result, ctrl)[:, j]
            data, pos, notes = [], [], []
            for f_i, f in enumerate(faults):
                sel = (kinds == f) & ~np.isnan(v)
                finite = v[sel & np.isfinite(v)]
                data.append(finite if finite.size else np.array([np.nan]))
                pos.append(f_i + (k - (len(ctrls) - 1) / 2) * width)
                notes.append(int((sel & np.isinf(v)).sum()))
            bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, showfliers=True,
                            flierprops={"markersize": 3})
            color = f"C{k}"
            for box in bp["boxes"]:
                box.set_facecolor(color)
                box.set_alpha(0.5)
            ax.plot([], [], color=color, lw=6, alpha=0.5, label=ctrl)
            for x, nd in zip(pos, notes):
                if nd:
                    ax.annotate(f"{nd}\ndiv.", (x, 0.99), xycoords=("data", "axes fraction"), ha="center",
                                va="top", fontsize="x-small", color=color)
        ax.axhline(MEDIAN_LIMIT_DEG * s, color="k", ls=":", lw=0.8, label=f"median limit {MEDIAN_LIMIT_DEG * s:g} deg")
        ax.axhline(WORST_LIMIT_DEG * s, color="k", ls="--", lw=0.8, label=f"worst limit {WORST_LIMIT_DEG * s:g} deg")
        ax.set_yscale("log")
        ax.set_xticks(range(len(faults)), faults)
        ax.set_title(f"{axis}: post-fault RMS error")
        ax.set_ylabel("RMS e [deg]")
        ax.grid(True, which="both", axis="y", alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=len(ctrls) + 2,
               fontsize="small")
    fig.suptitle(f"{result.spec.scenarios} scenarios, seed {result.spec.seed}, {result.spec.rate_hz:g} Hz "
                 "(boxes: completed runs; diverged runs counted at the top)")
    return save_figure(fig, path)


def write_outputs(out: Path, result: CampaignResult, meta: dict[str, Any],
                  worst: Sequence[dict[str, Any]] = (), *, plot: bool = True) -> list[Path]:
    """summary.csv, summary.json, summary.md and (``plot``) distributions.png in ``out``.

    Each file is replaced atomically, so this can be called again with more ``worst``
    records (``plot=False`` keeps the figure, which does not depend on them).  Raises
    HeliRunError (one line) when a file cannot be written.
    """
    try:
        out.mkdir(parents=True, exist_ok=True)
        summary = summary_dict(result, meta, worst)
        files = [
            write_text_atomic(out / "summary.csv", csv_text(rows(result))),
            write_text_atomic(out / "summary.json", json_text(summary)),
            write_text_atomic(out / "summary.md", markdown(summary)),
        ]
        if any(d.any() for d in result.done.values()):
            if plot:
                tmp = out / ".distributions.tmp.png"
                plot_distributions(result, tmp)
                os.replace(tmp, out / "distributions.png")
            files.append(out / "distributions.png")
    except OSError as exc:
        raise HeliRunError(f"cannot write the campaign summary in {str(out)!r}: "
                           f"{exc.strerror or exc.__class__.__name__} ({exc.filename or out})") from None
    return files
