"""One validated run, start to finish: config -> scenario -> closed loop -> bag -> metrics."""

from __future__ import annotations

from pathlib import Path

from heli_2dof.sim.config import Config
from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_2dof.sim.loop import Trajectory, run_continuous, run_sampled
from heli_common.progress import Progress
from heli_2dof.sim.record import write_trajectory
from heli_2dof.sim.scenario import build_scenario
from heli_common.validate import as_float

MODES = ("continuous", "sampled")


def check_bag_target(bag: str | Path, overwrite: bool) -> Path:
    """Refuse, before running, to write over an existing bag (unless ``overwrite``)."""
    p = Path(bag)
    if p.exists() and not overwrite and (not p.is_dir() or any(p.iterdir())):
        raise BagError(f"--bag {str(p)!r}: already exists; pass --overwrite to replace it")
    return p


def simulate(cfg: Config, controller: str, *, mode: str, rate_hz=None, duration_s=None,
             record_rate_hz: float = 1000.0, label: str | None = None):
    """Build and run the closed loop; returns ``(scenario, trajectory)``."""
    if mode not in MODES:
        raise ConfigError(f"--mode: expected one of {', '.join(MODES)}, got {mode!r}")
    scn = build_scenario(cfg, controller, mode=mode, rate_hz=rate_hz, duration_s=duration_s)
    progress = Progress(label or f"{controller} {mode}", scn.duration_s)
    traj = None
    try:
        if mode == "sampled":
            traj = run_sampled(scn, scn.plant.control_rate_hz, progress=progress)
        else:
            rec = as_float("--record-rate", record_rate_hz, positive=True, high=1e6)
            traj = run_continuous(scn, rec, progress=progress)
    finally:
        progress.close("done" if traj is not None and traj.ok else
                       f"stopped ({traj.status})" if traj is not None else "failed")
    return scn, traj


def simulate_to_bag(cfg: Config, controller: str, *, mode: str, bag, rate_hz=None, duration_s=None,
                    overwrite: bool = False, record_rate_hz: float = 1000.0, label: str | None = None,
                    extra: dict | None = None) -> tuple[Trajectory, dict]:
    """Run, write the bag (also after Ctrl-C or a failed run), and return its metrics."""
    from heli_2dof.analysis.metrics import load_run, metrics

    target = check_bag_target(bag, overwrite)
    scn, traj = simulate(cfg, controller, mode=mode, rate_hz=rate_hz, duration_s=duration_s,
                         record_rate_hz=record_rate_hz, label=label)
    write_trajectory(traj, scn, target, overwrite=overwrite, extra=extra)
    if traj.status == "interrupted":
        raise KeyboardInterrupt
    return traj, metrics(load_run(target))
