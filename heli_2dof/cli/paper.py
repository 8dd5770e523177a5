"""``heli paper``: the paper's experiment (section 4) in continuous time.

Runs the proposed controller and the LQR baseline (Fig. 2), each for omega = +I and
omega = -I, with the fault of section 4 and the uncertainty stated in config/paper.yaml.
Writes ``bags/``, ``figures/`` and ``results.md`` under ``--out`` and prints the table.
With omega = -I the LQR, which assumes the nominal control direction, is expected to go
unstable: its run stops at the plant's state bounds and the table says so.
"""

from __future__ import annotations

import sys
from pathlib import Path

from heli_2dof.sim.config import apply_overrides, default_config_dir, load_config
from heli_common.errors import HeliInputError

RUNS = (
    ("adaptive_omega_+I", "adaptive", [1.0, 1.0]),
    ("adaptive_omega_-I", "adaptive", [-1.0, -1.0]),
    ("lqr_omega_+I", "lqr", [1.0, 1.0]),
    ("lqr_omega_-I", "lqr", [-1.0, -1.0]),
)


def run_paper(out: str | Path, *, config: str | None = None, overrides=None, duration_s=None,
              graph: bool = False, rate_hz: float = 10000.0) -> int:
    """Run the four runs; in-process continuous time, or (``graph``) the node graph in lockstep.

    The lockstep graph is a sampled-data loop, so it runs at ``rate_hz``: the paper's gains
    need 10 kHz to reproduce the continuous result (they diverge at 1 kHz).
    """
    from heli_2dof.analysis.metrics import format_table, load_run
    from heli_2dof.analysis.plots import plot_overlay, plot_run

    out = Path(out)
    cfg = apply_overrides(load_config(config or default_config_dir() / "paper.yaml"), overrides)
    bags, table, failed = out / "bags", [], []
    try:
        bags.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file on the way, no permission, a name too long, ...
        raise HeliInputError(f"--out {str(out)[:200]!r}: cannot create the folder {str(bags)[-80:]!r}: "
                             f"{exc.strerror or exc.__class__.__name__}") from None
    for name, controller, omega in RUNS:
        run_cfg = apply_overrides(cfg, [f"plant_sim.omega={omega}"])
        if graph:
            from heli_2dof.ros.launcher import run_graph, verdict

            status, m, _ = run_graph(run_cfg, controller, mode="lockstep", rate_hz=rate_hz, duration_s=duration_s,
                                     bag=bags / name, overwrite=True)
            ok, message = verdict(status)
            if ok and message != "completed":  # its parameters were changed while it ran
                print(f"heli paper: {name}: {message}", file=sys.stderr)
        else:
            from heli_2dof.sim.runs import simulate_to_bag

            traj, m = simulate_to_bag(run_cfg, controller, mode="continuous", bag=bags / name,
                                      overwrite=True, duration_s=duration_s, label=name)
            ok, message = traj.ok, traj.message
        m["run"] = name
        table.append(m)
        if controller == "adaptive" and not ok:
            failed.append(f"{name}: {message}")
    runs = [load_run(bags / name) for name, _, _ in RUNS]
    figures = out / "figures"
    files = [f for r in runs for f in plot_run(r, figures)] + plot_overlay(runs, figures)
    uncertainty = cfg["plant_sim"]
    how = (f"through the node graph in lockstep at {rate_hz:g} Hz" if graph else "in continuous time")
    header = (
        f"# Paper reproduction (Wu et al. 2022, section 4), {how}\n\n"
        f"Uncertainty: delta_f = {uncertainty.get('delta_f')}, delta_g = {uncertainty.get('delta_g')}; "
        "fault f_u = [5 cos t, -5 cos t] V from t = 5 s. Errors in degrees; windows [1 s, onset) "
        "and [onset, end].\n\n"
    )
    md = header + format_table(table, markdown=True) + "\n\nFigures:\n\n" + "\n".join(
        f"![{f.stem}](figures/{f.name})" for f in files) + "\n"
    (out / "results.md").write_text(md)
    print(f"\nPaper reproduction, {how}:")
    print(format_table(table))
    print(f"\nwrote {out / 'results.md'}, {len(files)} figures in {figures}, bags in {bags}")
    for msg in failed:
        print(f"heli paper: {msg}")
    return 1 if failed else 0
