"""One validated run, start to finish: config -> scenario -> closed loop -> bag -> metrics."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from heli_2dof.sim.config import Config
from heli_bag.errors import BagError
from heli_common.errors import ConfigError, HeliRunError
from heli_2dof.sim.loop import Trajectory, run_continuous, run_sampled
from heli_common import interrupts, memory
from heli_common.progress import Progress
from heli_2dof.sim.record import write_trajectory
from heli_2dof.sim.scenario import build_scenario, check_run_length
from heli_sim.grid import SampleGrid
from heli_common.validate import as_float, checked_path

MODES = ("continuous", "sampled")


def check_bag_target(bag: str | Path, overwrite: bool) -> Path:
    """Check, before running, that a bag can be written at ``bag``.

    Parameters
    ----------
    bag : str or Path
        ``--bag``: the bag directory.
    overwrite : bool
        An existing bag may be replaced.

    Returns
    -------
    Path
        The checked path.

    Raises
    ------
    BagError
        An existing bag without ``overwrite``; a symbolic link (the bag would be written,
        and with ``overwrite`` replaced, wherever it points); a place that cannot be
        inspected or written (a read-only folder or file system).
    ConfigError
        A path the OS cannot take (:func:`heli_common.validate.checked_path`).
    """
    p = checked_path("--bag", bag)
    try:
        if p.is_symlink():
            raise BagError(f"--bag {str(p)!r}: is a symbolic link (to {os.readlink(p)!r}); name the bag "
                           "directory itself")
        if p.exists() and not overwrite and (not p.is_dir() or any(p.iterdir())):
            raise BagError(f"--bag {str(p)!r}: already exists; pass --overwrite to replace it")
        _check_writable(p)
    except OSError as exc:  # e.g. a parent that cannot be searched
        raise BagError(f"--bag {str(p)!r}: cannot inspect it: {exc.strerror or exc.__class__.__name__}") from None
    return p


def _check_writable(p: Path) -> None:
    """Create and remove a probe where the bag will go: in the bag's folder if it exists,
    else in its nearest existing ancestor (which the bag writer will create folders in).
    Leaves nothing behind."""
    where = p if p.is_dir() else p.absolute().parent
    while not where.exists() and where != where.parent:
        where = where.parent
    if not where.is_dir():
        return  # a file in the way: the bag writer names it (BagError, "not a directory")
    try:
        probe = tempfile.mkdtemp(prefix=".heli-bag-", suffix=".probe", dir=where)
        os.rmdir(probe)
    except OSError as exc:
        raise BagError(f"--bag {str(p)!r}: cannot write there ({exc.strerror or exc.__class__.__name__}: "
                       f"{str(where)!r})") from None


#: Memory of a run besides its samples: the compiled kernels, the bag writer's blocks and chunk.
RUN_BASE_BYTES = 64 * 2**20
#: Memory per sample of a run (:func:`run_memory_bytes`): the trajectory's rows (time, state,
#: measurement, reference, command, applied voltage: 19 doubles), the bag's stamps and
#: reference rows, the metrics' copies, with room to spare.
SAMPLE_BYTES = 512
#: ... and per controller-state diagnostic column (``Controller.diagnostics_rows``): the
#: column, and its stamps and values as the run's signals keep them.
DIAGNOSTIC_BYTES = 96


def run_memory_bytes(scn, n: int) -> int:
    """The memory that a run of ``n`` samples of ``scn`` needs, from start to metrics (an
    upper bound; test_sim_inputs measures it): :data:`RUN_BASE_BYTES` and, per sample,
    :data:`SAMPLE_BYTES`, 8 bytes per controller state, 32 for the measurement noise's draws
    and :data:`DIAGNOSTIC_BYTES` per controller-state diagnostic column (the supervisor's
    recorded columns among them, and 8 bytes for each as recorded)."""
    import numpy as np

    from heli_controller import supervisor

    from heli_controller.base import RefSample

    ctrl = scn.controller
    z2 = np.zeros((1, 2))
    names, _ = ctrl.diagnostics_rows(np.zeros(1), np.zeros((1, 4)), RefSample(z2, z2, z2),
                                     np.zeros((1, ctrl.n_states)))
    n_sup = 0 if getattr(ctrl, "supervisor", None) is None else supervisor.N_RECORD  # its recorded columns
    per_sample = (SAMPLE_BYTES + 8 * ctrl.n_states + (32 if scn.plant.noise_std is not None else 0)
                  + DIAGNOSTIC_BYTES * (len(names) + n_sup) + 8 * n_sup)
    return RUN_BASE_BYTES + n * per_sample


def check_memory(scn, n: int, duration_key: str, rate: str) -> None:
    """Refuse up front (ConfigError, exit 2) a run whose :func:`run_memory_bytes` exceed the
    memory this process may still allocate (:func:`heli_common.memory.available`), naming both."""
    need = run_memory_bytes(scn, n)
    free, what = memory.available()
    if free is not None and need > free:
        raise ConfigError(f"{duration_key}: a run of {scn.duration_s:g} s needs about {memory.gib(need)} of memory "
                          f"({n} samples at {rate}, {(need - RUN_BASE_BYTES) / max(n, 1) / 1e3:.1f} kB each); "
                          f"{memory.gib(free)} are available ({what}); shorten the run or lower the rate")


def simulate(cfg: Config, controller: str, *, mode: str, rate_hz=None, duration_s=None,
             record_rate_hz: float = 1000.0, label: str | None = None):
    """Build and run the closed loop, with a progress line on stderr.

    Parameters
    ----------
    cfg : Config
        ``{node: parameters}`` (:func:`heli_2dof.sim.config.load_config`).
    controller : str
        A controller name (:data:`heli_2dof.sim.scenario.CONTROLLERS`).
    mode : {"sampled", "continuous"}
    rate_hz, duration_s : float, optional
        ``--rate`` [Hz] and ``--duration`` [s] (:func:`~heli_2dof.sim.scenario.build_scenario`).
    record_rate_hz : float
        ``--record-rate`` of a continuous run [Hz], in (0, 1e6].
    label : str, optional
        The progress line's label.

    Returns
    -------
    tuple of (Scenario, Trajectory)

    Raises
    ------
    ConfigError
        A bad ``mode``, as :func:`~heli_2dof.sim.scenario.build_scenario`, a bad
        ``record_rate_hz``, a run shorter than one recording period, or a run that would
        not fit in memory (:func:`check_memory`), refused before it starts.
    """
    if mode not in MODES:
        raise ConfigError(f"--mode: expected one of {', '.join(MODES)}, got {mode!r}")
    scn = build_scenario(cfg, controller, mode=mode, rate_hz=rate_hz, duration_s=duration_s)
    duration_key = "--duration" if duration_s is not None else "plant_sim.duration_s"
    if mode == "sampled":
        rate = scn.plant.control_rate_hz
        n = SampleGrid.for_run(rate, scn.duration_s, scn.plant.physics_rate_hz).n
        check_memory(scn, n, duration_key, f"{rate:g} Hz")
    else:
        rec = as_float("--record-rate", record_rate_hz, positive=True, high=1e6)
        check_run_length(duration_key, scn.duration_s, "--record-rate", rec, 1.0 / rec, "recording period")
        check_memory(scn, int(round(scn.duration_s * rec)), duration_key, f"--record-rate {rec:g} Hz")
    progress = Progress(label or f"{controller} {mode}", scn.duration_s)
    traj = None
    try:
        if mode == "sampled":
            traj = run_sampled(scn, scn.plant.control_rate_hz, progress=progress)
        else:
            traj = run_continuous(scn, rec, progress=progress)
    finally:
        progress.close("done" if traj is not None and traj.ok else
                       f"stopped ({traj.status})" if traj is not None else "failed")
    return scn, traj


def simulate_to_bag(cfg: Config, controller: str, *, mode: str, bag, rate_hz=None, duration_s=None,
                    overwrite: bool = False, record_rate_hz: float = 1000.0, label: str | None = None,
                    extra: dict | None = None) -> tuple[Trajectory, dict]:
    """Run, write the bag (also after Ctrl-C or a failed run), and return its metrics.

    Parameters
    ----------
    cfg, controller, mode, rate_hz, duration_s, record_rate_hz, label
        As :func:`simulate`.
    bag : str or Path
        ``--bag``: the bag directory (:func:`check_bag_target`, checked before the run).
    overwrite : bool
        Replace an existing bag.
    extra : dict, optional
        More key/values for the bag's ``heli/run`` status.

    Returns
    -------
    tuple of (Trajectory, dict)
        The run and the metrics of what was written, as reading the bag back gives them
        (:func:`heli_2dof.analysis.metrics.metrics`).

    Raises
    ------
    ConfigError, BagError
        As :func:`simulate` and :func:`check_bag_target`.
    HeliRunError
        Out of memory, the bag cannot be written (disk full, I/O error), or the run
        stopped before its first sample (the bag holds the status only).
    heli_common.interrupts.Interrupted
        A Ctrl-C; the bag holds the samples simulated.
    """
    from heli_2dof.analysis.metrics import metrics, run_from_signals

    target = check_bag_target(bag, overwrite)
    try:
        scn, traj = simulate(cfg, controller, mode=mode, rate_hz=rate_hz, duration_s=duration_s,
                             record_rate_hz=record_rate_hz, label=label)
    except MemoryError:  # others took the memory that check_memory found available
        raise HeliRunError(f"out of memory while simulating (available now: {memory.gib(memory.available()[0] or 0)});"
                           " no bag was written") from None
    if traj.status == "interrupted":
        interrupts.taken()  # the loop stopped on it; a Ctrl-C from here on stops the writing
    try:
        written: list = []
        writing = Progress(f"{label or f'{controller} {mode}'}: writing the bag", traj.t[-1] if len(traj.t) else 0.0)
        try:
            write_trajectory(traj, scn, target, overwrite=overwrite, extra=extra, keep=written, progress=writing)
        finally:
            writing.close("written" if written or not len(traj.t) else "stopped")
    except OSError as exc:  # disk full, file size limit, I/O error: the run is lost, not the input
        raise HeliRunError(f"cannot write the bag {str(target)!r}: {exc.strerror or exc.__class__.__name__}"
                           f"{f' ({exc.filename})' if exc.filename else ''}; what was written is incomplete "
                           "(heli bag recover can rebuild its complete chunks)") from None
    except MemoryError:
        raise HeliRunError(f"out of memory while writing the bag {str(target)!r}; what was written is incomplete "
                           "(heli bag recover can rebuild its complete chunks)") from None
    if traj.status == "interrupted":
        raise interrupts.Interrupted(f"while simulating: the bag {str(target)!r} holds the {len(traj.t)} samples "
                                     f"simulated ({traj.message})")
    if not written:  # stopped before its first sample (e.g. a non-finite command at t = 0)
        raise HeliRunError(f"{traj.message or traj.status}; no samples: the bag {str(target)!r} holds the run's "
                           "status only")
    # the metrics of what was written, as reading the bag back gives them (test_bag_columns)
    try:
        return traj, metrics(run_from_signals(written[0]))
    except MemoryError:
        raise HeliRunError(f"out of memory computing the metrics; the bag {str(target)!r} is complete "
                           "(heli analyze reads it)") from None
