"""Rig campaigns (``heli sweep --profile rig``): the scenarios of a real 2-DOF helicopter.

Meant for config/quanser.yaml (amplifiers, encoders, stops).  Scenario ``i`` of seed ``S`` is
drawn from ``SeedSequence([S, i])`` as in the default profile, and varies:

* the initial state: pitch uniform in :data:`INITIAL_PITCH_DEG` (the rig at rest somewhere
  between its lower stop and level), yaw uniform in :data:`INITIAL_YAW_DEG`, at rest;
* ``omega`` per axis, magnitude in +-[0.5, 1.5] with independent signs, ``delta_f`` and
  ``delta_g`` in [-0.3, 0.3] (as the default profile);
* the reference (:data:`RIG_REFERENCE_KINDS`): a smoothed ``step`` (quintic, rise in
  :data:`RISE_S`, up to +-:data:`STEP_DEG` = 20 / 60 deg), a smoothed ``square`` wave, a
  ``sine`` or a ``multisine``, each starting at 0, wherever the rig is;
* one fault sized for the amplifiers: a sinusoidal or a step bias up to +-:data:`BIAS_V` V
  per actuator, or a loss of effectiveness of up to 30 % (:data:`LOE_RHO`); stuck actuators
  and reversals as in the default profile (reported, not required).

Each draw is checked for feasibility (:func:`feasibility`): the voltage that makes the drawn
plant follow the reference exactly (eq. (4) solved for the input along it: the pitch held
against gravity, the yaw motor's share, and the reference's own acceleration and rate), with
the drawn omega, delta_f, delta_g and fault, plus :data:`MARGIN_V`, must be inside the
amplifier's range on both motors.  Infeasible draws are run but reported apart, not counted
in the statistics.

This module never imports rclpy.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from heli_faults.faults import ACTUATORS

RIG_REFERENCE_KINDS = ("step", "square", "sine", "multisine")
INITIAL_PITCH_DEG = (-40.0, 0.0)
INITIAL_YAW_DEG = (-5.0, 5.0)
STEP_DEG = (20.0, 60.0)  # largest |step| [pitch, yaw]
SQUARE_DEG = ((5.0, 20.0), (10.0, 60.0))  # amplitude range [pitch, yaw]
SQUARE_PERIOD_S = (8.0, 16.0)
RISE_S = (0.5, 2.0)
STEP_TIME_S = (0.5, 4.0)
SINE_DEG = ((2.0, 15.0), (5.0, 45.0))
SINE_RAD_S = (0.3, 1.0)
MULTISINE_AMPLITUDE_DEG = ((2.0, 4.0), (3.0, 10.0))
MULTISINE_FREQ_RAD_S = (0.3, 1.5)
BIAS_V = 3.0
LOE_RHO = (0.7, 1.0)
ONSET_S = (8.0, 12.0)
#: Voltage the controller must keep for feedback, beyond following the reference, on each motor [V].
MARGIN_V = (3.0, 2.0)
#: The amplifier's range the feasibility check is for [V] (config/quanser.yaml).
VOLTAGE_LIMIT_V = (24.0, 15.0)
#: The run's length the feasibility check follows the reference over, unless told [s].
DURATION_S = 30.0
#: Time step of the feasibility check along the reference [s] (a quintic edge of the
#: shortest rise, RISE_S, spans 100 of them).
FOLLOW_DT_S = 0.005


def _floats(a) -> list[float]:
    return [float(v) for v in np.asarray(a).ravel()]


def draw_reference(kind: str, rng: np.random.Generator) -> dict[str, Any]:
    """The reference section of one rig draw (every reference starts at yd(0) = 0)."""
    sign = np.where(rng.random(2) < 0.5, -1.0, 1.0)
    if kind == "step":
        amp = rng.uniform(0.0, 1.0, size=2) * np.array(STEP_DEG) * sign
        return {"type": "step", "amplitude_deg": _floats(amp), "offset_deg": [0.0, 0.0],
                "step_time_s": float(rng.uniform(*STEP_TIME_S)), "rise_time_s": float(rng.uniform(*RISE_S))}
    if kind == "square":
        amp = np.array([rng.uniform(*SQUARE_DEG[j]) for j in range(2)]) * sign
        return {"type": "square", "amplitude_deg": _floats(amp), "offset_deg": [0.0, 0.0],
                "period_s": float(rng.uniform(*SQUARE_PERIOD_S)), "rise_time_s": float(rng.uniform(*RISE_S))}
    if kind == "sine":
        amp = np.array([rng.uniform(*SINE_DEG[j]) for j in range(2)]) * sign
        return {"type": "sine", "amplitude_deg": _floats(amp), "frequency_rad_s": _floats(rng.uniform(*SINE_RAD_S, 2)),
                "phase_rad": [0.0, 0.0], "offset_deg": [0.0, 0.0]}
    from heli_reference.references import schroeder_phases

    amp = [float(rng.uniform(*MULTISINE_AMPLITUDE_DEG[j])) for j in range(2)]
    freqs = np.sort(rng.uniform(*MULTISINE_FREQ_RAD_S, size=3))
    start = float(np.sum(np.sin(schroeder_phases(3))))
    return {"type": "multisine", "amplitude_deg": amp, "frequencies_rad_s": _floats(freqs),
            "offset_deg": [-a * start + 0.0 for a in amp]}


def draw_fault(fault: str, rng: np.random.Generator) -> dict[str, Any]:
    """The type-specific keys of one rig fault (the engine adds type and onset)."""
    if fault == "paper_bias":  # a sinusoidal bias, amplitude up to BIAS_V
        return {"actuators": list(ACTUATORS), "amplitude_v": _floats(rng.uniform(-BIAS_V, BIAS_V, 2)),
                "frequency_rad_s": 1.0, "phase_rad": 0.0}
    if fault == "loe":
        return {"actuators": list(ACTUATORS), "rho": _floats(rng.uniform(*LOE_RHO, size=2))}
    if fault == "bias_step":
        return {"actuators": list(ACTUATORS), "bias_v": _floats(rng.uniform(-BIAS_V, BIAS_V, 2))}
    if fault == "reversal":
        pick = int(rng.integers(3))
        return {"actuators": list(ACTUATORS) if pick == 2 else [ACTUATORS[pick]]}
    return {"actuators": [ACTUATORS[int(rng.integers(2))]]}


def follow_voltage(draw, duration_s: float = DURATION_S, params=None) -> tuple[np.ndarray, np.ndarray]:
    """The voltage ``u_f(t)`` that makes the drawn plant follow the draw's reference exactly, on a
    grid of :data:`FOLLOW_DT_S` over ``[0, duration_s]``: ``(t, u_f)``, shapes ``(n,)`` and
    ``(n, 2)``.

    Eq. (4) solved for the input along ``X1 = yd``, ``X2 = yd'``: ``u_f = (omega (1 + delta_g)
    G(yd))^-1 (yd'' - (1 + delta_f) F(yd, yd'))`` with the plant's model (the hover voltage,
    the yaw motor's share that cancels the pitch motor's torque, the inertia and the friction
    of the reference's own motion).  Any controller needs it to follow the reference; feedback
    needs more.
    """
    from heli_reference.references import reference_from_config
    from heli_sim.dynamics import F, G
    from heli_sim.params import QUANSER

    p = params or QUANSER
    t = np.arange(0.0, duration_s + 0.5 * FOLLOW_DT_S, FOLLOW_DT_S)
    yd, yd_dot, yd_ddot = reference_from_config(draw.reference_params)(t)
    x = np.concatenate([yd, yd_dot], axis=1)
    drift = F(x, p) * (1.0 + np.asarray(draw.delta_f, dtype=float))
    gain = G(x, p) * (np.asarray(draw.omega, dtype=float) * (1.0 + draw.delta_g))[None, :, None]
    return t, np.linalg.solve(gain, (yd_ddot - drift)[..., None])[..., 0]


def feasibility(draw, duration_s: float = DURATION_S, params=None) -> tuple[bool, str]:
    """``(feasible, why not)`` of a rig draw: the voltage that follows its reference
    (:func:`follow_voltage`), with the draw's uncertainty and fault, plus :data:`MARGIN_V`,
    inside :data:`VOLTAGE_LIMIT_V` on both motors at every instant of the run.

    The command ``u`` reaches the plant as ``u_f = rho u + b``: ``max_t |u_f,j(t)| + |b_j| <=
    rho_j (limit_j - margin_j)``, the bias counted at its amplitude, with either sign, over
    the whole run (a bound on the safe side).  At rest ``u_f`` holds the pitch against
    gravity, with the yaw motor's share that cancels the pitch motor's yaw torque (eq. (4)
    with ``X2 = X2' = 0``); a step or a square wave's edge adds the voltage of its
    acceleration and rate.  A stuck actuator or a reversal is checked with ``rho = 1`` and
    ``b = 0`` (a stuck run is checked again on the value it held: :func:`stuck_feasibility`).
    """
    t, u = follow_voltage(draw, duration_s, params)
    rho, b = np.ones(2), np.zeros(2)
    if draw.fault not in ("stuck", "reversal"):
        rho = np.asarray(draw.fault_params.get("rho", [1.0, 1.0]), dtype=float)
        b = np.abs(np.asarray(draw.fault_params.get("bias_v", draw.fault_params.get("amplitude_v", [0.0, 0.0])),
                              dtype=float))
    at = np.argmax(np.abs(u), axis=0)
    need = np.abs(u[at, [0, 1]]) + b
    room = rho * (np.array(VOLTAGE_LIMIT_V) - np.array(MARGIN_V))
    bad = [f"{axis} needs {n:.1f} V of {r:.1f} V (t = {t[k]:.2f} s)"
           for axis, n, r, k in zip(ACTUATORS, need, room, at) if n > r]
    return (not bad), "; ".join(bad)


def stuck_feasibility(draw, held_v, params=None) -> tuple[bool, str]:
    """``(feasible, why not)`` of a rig run with a stuck actuator, from the value it held
    (``held_v``, the run's applied voltages at its end, as the amplifier passes them): can the healthy actuator, within its
    amplifier less :data:`MARGIN_V`, hold the axis left to it against the stuck one's torque?

    A stuck pitch rotor at ``V_s``: the yaw rotor holds the yaw, ``|Kyp V_s / Kyy|`` within
    its room.  A stuck yaw rotor: the pitch rotor lands the pitch and holds the yaw at rest
    (the supervisor's yaw brake), ``V_p = -Kyy V_s / Kyp`` within its room, and if it lifts the
    pitch, with at least ``KEEP_DOWN`` of gravity's pull at level left:
    ``|omega_p| (1 + delta_g) (Kpp |V_p| + sign Kpy V_s) <= (1 - KEEP_DOWN) (1 + delta_f_p) M g L``.
    Any other fault: feasible (its check is :func:`feasibility`, on the draw)."""
    from heli_controller.supervisor import KEEP_DOWN
    from heli_sim.params import QUANSER

    if draw.fault != "stuck":
        return True, ""
    p = params or QUANSER
    j = ACTUATORS.index(draw.fault_params["actuators"][0])
    if not np.isfinite(held_v[j]):
        return False, f"{ACTUATORS[j]} rotor stuck: no sample after the onset"
    v_s = float(np.clip(held_v[j], -VOLTAGE_LIMIT_V[j], VOLTAGE_LIMIT_V[j]))  # what the amplifier passes
    room = np.array(VOLTAGE_LIMIT_V) - np.array(MARGIN_V)
    if j == 0:
        v_y = abs(p.Kyp * v_s / p.Kyy)
        ok = bool(v_y <= room[1])
        return ok, "" if ok else f"pitch rotor stuck at {v_s:.1f} V: the yaw rotor needs {v_y:.1f} V of {room[1]:.1f} V"
    v_p = -p.Kyy * v_s / p.Kyp
    if abs(v_p) > room[0]:
        return False, f"yaw rotor stuck at {v_s:.1f} V: the pitch rotor needs {abs(v_p):.1f} V of {room[0]:.1f} V"
    lift = draw.omega[0] * (1.0 + draw.delta_g) * (p.Kpp * v_p + p.Kpy * v_s)
    pull = (1.0 - KEEP_DOWN) * (1.0 + draw.delta_f[0]) * p.M * p.g * p.L
    if lift > pull:
        return False, (f"yaw rotor stuck at {v_s:.1f} V: the pitch rotor's {v_p:.1f} V to hold the yaw would lift the "
                       f"pitch above level")
    return True, ""


def feasible_runs(result, ctrl: str) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """The rows of ``result`` whose draw is feasible (:func:`feasibility`) and, with a stuck
    actuator, whose run with ``ctrl`` held a value the healthy actuator can hold against
    (:func:`stuck_feasibility`); and the runs of feasible draws left out by the latter,
    ``{"index", "why"}``."""
    n = result.rows
    m = result.metrics.get(ctrl, {})
    held = m.get("held_v")
    ok = np.ones(n, bool)
    why: list[dict[str, Any]] = []
    for i in range(n):
        d = result.draws[i]
        ok[i] = d.feasible
        if d.feasible and d.fault == "stuck" and held is not None and result.done[ctrl][i]:
            ok[i], reason = stuck_feasibility(d, held[i])
            if not ok[i]:
                why.append({"index": d.index, "why": reason})
    return ok, why


# ----------------------------------------------------------------------------- the rig's report
#: The rig profile's acceptance (the adaptive controller, feasible draws of the required faults).
MEDIAN_TAIL_RMS_DEG = 0.5
BELOW_BASELINE_FRACTION = 0.9
REQUIRED = ("paper_bias", "loe", "bias_step")


def rig_stats(result) -> dict[str, Any]:
    """Per controller, over the feasible draws of the required fault kinds: divergences, the
    fraction of time saturated, the peak command, the RMS over the last 15 s
    (``rms_tail_deg``) and the excursion during the direction search; the infeasible draws
    apart; the adaptive controller against FF+LQR+I on the scenarios with omega > 0 on both
    axes; and the rig profile's acceptance checks (``acceptance``: the only checks of a rig
    campaign's verdict, :func:`heli_2dof.campaign.summary.acceptance`)."""
    n = result.rows
    draws = [result.draws[i] for i in range(n)]
    feasible = np.array([d.feasible for d in draws], bool)
    required = np.array([d.fault in REQUIRED for d in draws], bool)
    pos = np.array([d.omega[0] > 0 and d.omega[1] > 0 for d in draws], bool)
    scope = feasible & required
    out: dict[str, Any] = {
        "draws": n, "infeasible": int((~feasible).sum()),
        "infeasible_examples": [{"index": d.index, "why": d.infeasible_reason} for d in draws if not d.feasible][:10],
        "counted": int(scope.sum()), "omega_positive": int((scope & pos).sum()), "controllers": {},
        "stuck_infeasible": {},
    }
    runs = {ctrl: feasible_runs(result, ctrl) for ctrl in result.controllers}
    for ctrl, (_, stuck) in runs.items():  # out of reach by the value the run held
        out["stuck_infeasible"][ctrl] = {"n": len(stuck), "examples": stuck[:10]}
    for ctrl in result.controllers:
        m = result.metrics.get(ctrl)
        done = result.done[ctrl][:n] if ctrl in result.done else np.zeros(n, bool)
        if m is None:
            continue
        out["controllers"][ctrl] = _controller_stats(m, scope & done, n)
    if "adaptive" in result.metrics and "lqr_i" in result.metrics:
        out["below_lqr_i"] = _below_lqr_i(result, scope & pos, n)
    # every fault kind, required or not (stuck actuators and reversals: reported); a stuck run
    # counts where the healthy actuator can hold against the value it held
    out["by_fault"] = _by_fault(result, draws, {ctrl: ok for ctrl, (ok, _) in runs.items()}, n)
    out["acceptance"] = _rig_checks(out)
    return out


def _controller_stats(m: dict[str, np.ndarray], sel: np.ndarray, n: int) -> dict[str, Any]:
    """One controller's statistics over the rows ``sel`` (of the first ``n``)."""
    div = sel & (m["status"][:n] != 0)
    ok = sel & ~div
    tail = np.where(div[:, None], np.inf, m["rms_tail_deg"][:n])
    peak = m["peak_u_v"][:n]
    stats: dict[str, Any] = {"n": int(sel.sum()), "diverged": int(div.sum()),
                             "diverged_indices": [int(i) for i in np.flatnonzero(div)][:20]}
    for j, axis in enumerate(ACTUATORS):
        v = tail[sel, j]
        stats[f"rms_tail_median_{axis}_deg"] = float(np.median(v)) if v.size else float("nan")
        for q in (90, 95):
            stats[f"rms_tail_p{q}_{axis}_deg"] = float(np.quantile(v, q / 100, method="higher")) if v.size else float("nan")
        stats[f"rms_tail_worst_{axis}_deg"] = float(np.max(v)) if v.size else float("nan")
        stats[f"peak_u_{axis}_v"] = float(np.nanmax(peak[sel, j])) if sel.any() else float("nan")
        sf = m["sat_frac"][:n][ok, j]
        stats[f"sat_frac_median_{axis}"] = float(np.nanmedian(sf)) if sf.size and np.isfinite(sf).any() else float("nan")
        stats[f"sat_frac_max_{axis}"] = float(np.nanmax(sf)) if sf.size and np.isfinite(sf).any() else float("nan")
        ex = m["excursion_deg"][:n][ok, j]
        stats[f"excursion_median_{axis}_deg"] = float(np.median(ex)) if ex.size else float("nan")
        stats[f"excursion_worst_{axis}_deg"] = float(np.max(ex)) if ex.size else float("nan")
    return stats


def _below_lqr_i(result, scope: np.ndarray, n: int) -> dict[str, Any]:
    """The fraction of the rows ``scope`` (both done) where the adaptive controller's tail
    RMS is below FF+LQR+I's, per axis (a diverged run counts as infinite)."""
    a, b = result.metrics["adaptive"], result.metrics["lqr_i"]
    sel = scope & result.done["adaptive"][:n] & result.done["lqr_i"][:n]
    ta = np.where((a["status"][:n] != 0)[:, None], np.inf, a["rms_tail_deg"][:n])
    tb = np.where((b["status"][:n] != 0)[:, None], np.inf, b["rms_tail_deg"][:n])
    below = ta[sel] < tb[sel]
    return {"n": int(sel.sum()), **{axis: float(below[:, j].mean()) if sel.any() else float("nan")
                                    for j, axis in enumerate(ACTUATORS)}}


def _by_fault(result, draws, feasible: dict[str, np.ndarray], n: int) -> list[dict[str, Any]]:
    """Divergences and the median tail RMS per fault kind and controller, over each controller's
    feasible runs (:func:`feasible_runs`)."""
    kinds = np.array([d.fault for d in draws])
    rows = []
    for kind in dict.fromkeys(kinds.tolist()):
        for ctrl in result.controllers:
            m = result.metrics.get(ctrl)
            if m is None:
                continue
            sel = feasible[ctrl] & (kinds == kind) & result.done[ctrl][:n]
            div = sel & (m["status"][:n] != 0)
            tail = np.where(div[:, None], np.inf, m["rms_tail_deg"][:n])[sel]
            rows.append({
                "fault": kind, "controller": ctrl, "n": int(sel.sum()), "diverged": int(div.sum()),
                **{f"rms_tail_median_{axis}_deg": float(np.median(tail[:, j])) if tail.size else float("nan")
                   for j, axis in enumerate(ACTUATORS)}})
    return rows


def _rig_checks(out: dict[str, Any]) -> list[dict[str, Any]]:
    """The rig profile's acceptance checks from the statistics ``out``."""
    checks = []
    s = out["controllers"].get("adaptive")
    if s:
        checks.append(("divergences (adaptive)", s["diverged"], 0, s["diverged"] == 0))
        for j, (axis, lim) in enumerate(zip(ACTUATORS, VOLTAGE_LIMIT_V)):
            checks.append((f"peak command {axis} [V]", s[f"peak_u_{axis}_v"], lim, s[f"peak_u_{axis}_v"] <= lim))
            med = s[f"rms_tail_median_{axis}_deg"]
            checks.append((f"median RMS last 15 s {axis} [deg]", med, MEDIAN_TAIL_RMS_DEG, med <= MEDIAN_TAIL_RMS_DEG))
    if "below_lqr_i" in out:
        for axis in ACTUATORS:
            f = out["below_lqr_i"][axis]
            checks.append((f"below FF+LQR+I, omega > 0, {axis} (fraction)", f, BELOW_BASELINE_FRACTION,
                           bool(f >= BELOW_BASELINE_FRACTION)))
    return [{"check": c, "value": v, "limit": lim, "passed": bool(ok)} for c, v, lim, ok in checks]


def rig_markdown(stats: dict[str, Any], fmt) -> str:
    """The rig section of summary.md (``fmt`` formats one cell)."""
    w = [f"\n## Rig campaign\n\n{stats['draws']} draws; {stats['infeasible']} infeasible (reported, not "
         f"counted); {stats['counted']} feasible with a required fault (bias, bias step, LOE) counted, of which "
         f"{stats['omega_positive']} with omega > 0 on both axes. The acceptance checks above are computed on "
         "these counted draws.\n\n"]
    w.append("| controller | n | diverged | RMS last 15 s median pitch / yaw [deg] | p90 | p95 | worst | peak "
             "command pitch / yaw [V] | time saturated median / max pitch | yaw | search excursion median / worst "
             "pitch | yaw [deg] |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    for ctrl, s in stats["controllers"].items():
        def pair(key: str, s=s) -> str:  # "pitch / yaw" of one statistic
            return f"{fmt(s[key.format('pitch')])} / {fmt(s[key.format('yaw')])}"

        cells = [pair("rms_tail_median_{}_deg"), pair("rms_tail_p90_{}_deg"), pair("rms_tail_p95_{}_deg"),
                 pair("rms_tail_worst_{}_deg"), pair("peak_u_{}_v"),
                 f"{fmt(s['sat_frac_median_pitch'])} / {fmt(s['sat_frac_max_pitch'])}",
                 f"{fmt(s['sat_frac_median_yaw'])} / {fmt(s['sat_frac_max_yaw'])}",
                 f"{fmt(s['excursion_median_pitch_deg'])} / {fmt(s['excursion_worst_pitch_deg'])}",
                 f"{fmt(s['excursion_median_yaw_deg'])} / {fmt(s['excursion_worst_yaw_deg'])}"]
        w.append(f"| {ctrl} | {s['n']} | {s['diverged']} | " + " | ".join(cells) + " |\n")
    if stats.get("by_fault"):
        w.append("\nBy fault kind (feasible draws; stuck actuators and reversals are reported, not required):\n\n"
                 "| fault | controller | n | diverged | RMS last 15 s median pitch / yaw [deg] |\n|---|---|---|---|---|\n")
        for x in stats["by_fault"]:
            w.append(f"| {x['fault']} | {x['controller']} | {x['n']} | {x['diverged']} | "
                     f"{fmt(x['rms_tail_median_pitch_deg'])} / {fmt(x['rms_tail_median_yaw_deg'])} |\n")
    if "below_lqr_i" in stats:
        b = stats["below_lqr_i"]
        w.append(f"\nAdaptive below FF+LQR+I (RMS over the last 15 s) on the {b['n']} scenarios with omega > 0: "
                 f"pitch {fmt(b['pitch'])}, yaw {fmt(b['yaw'])}.\n")
    for ctrl, x in stats.get("stuck_infeasible", {}).items():
        if x["n"]:
            w.append(f"\nStuck actuators out of reach ({ctrl}: the healthy actuator cannot hold against the value the "
                     f"run held), {x['n']} run(s), left out of the stuck rows: "
                     + "; ".join(f"#{e['index']}: {e['why']}" for e in x["examples"]) + "\n")
    if stats["infeasible_examples"]:
        w.append("\nInfeasible draws (first ones): " + "; ".join(f"#{x['index']}: {x['why']}"
                                                                 for x in stats["infeasible_examples"]) + "\n")
    w.append("\nDefinitions: RMS of e = y - yd over the last 15 s; time saturated: samples with |u| at the "
             "amplifier's limit; search excursion: max over the first 5 s of |e| - |e(0)|.\n")
    return "".join(w)
