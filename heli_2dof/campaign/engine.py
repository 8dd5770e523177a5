"""Monte Carlo campaigns: seeded random scenarios, run in chunks, locally or on a Dask cluster.

A campaign (:class:`CampaignSpec`) is N scenarios drawn from a seed.  Scenario ``i`` is a
pure function of ``(seed, i)`` (:func:`draw_scenario`), and becomes a complete config by
overriding the base config (:func:`scenario_config`), so any scenario can be re-run alone
through :func:`heli_2dof.sim.runs.simulate_to_bag` and gives the numbers of the batch.

What a scenario varies (module constants give the ranges):

* the plant's uncertainty, eq. (4): ``plant_sim.omega`` per axis with magnitude in
  :data:`OMEGA_MAGNITUDE` and an independent random sign per axis (the control direction is
  unknown), ``plant_sim.delta_f`` (per axis) and ``plant_sim.delta_g`` in :data:`DELTA_RANGE`;
* one fault (``fault_injector.faults.<kind>``), with its onset uniform in ``onset_s``:

  ``paper_bias``  the paper's eq. (9) bias ``[5 cos t, -5 cos t]`` V (``sinusoidal_bias``);
  ``loe``         loss of effectiveness ``u_f = rho u`` with ``rho`` in :data:`LOE_RHO` per
                  actuator (30-70 % of the effectiveness lost);
  ``bias_step``   ``u_f = u + bias_v`` with ``bias_v`` uniform in +-:data:`BIAS_STEP_V` per
                  actuator;
  ``stuck``       one actuator (drawn) holds its command of the onset;
  ``reversal``    ``direction_reversal`` of one actuator or of both (drawn, 1/3 each of
                  pitch, yaw, both).  Both: u_f = -u, the control direction flips
                  (omega -> -omega, inside eq. 4).  One: u_f = S u with S = diag(-1, 1) or
                  diag(1, -1), so the input matrix becomes G S G^-1, outside eq. (4);

* the reference: ``sine`` (the paper's yd = [10 sin t, 15 sin t] deg) or ``multisine``
  (:data:`MULTISINE_COMPONENTS` components with frequencies in :data:`MULTISINE_FREQ_RAD_S`
  and per-component amplitudes in :data:`MULTISINE_AMPLITUDE_DEG`, Schroeder phases, and the
  offset that starts it at yd(0) = 0 = X1(0), as the paper's sine);
* ``plant_sim.seed``, the measurement noise seed (matters only with noise on).

Each of the four groups is drawn from its own child of ``SeedSequence([seed, i])``, so a
campaign with other fault kinds keeps the same plants and references.

Execution: the unit of work is a chunk of scenario indices for one controller,
:func:`run_chunk`, a pure function of (base config, spec, indices, controller) that builds
every scenario with :func:`heli_2dof.sim.scenario.build_scenario` and runs them as one
:func:`heli_2dof.sim.batch.run_batch`.  :func:`run_campaign` maps it over a local process pool
(default) or a ``dask.distributed`` cluster (``scheduler``), and all controllers see the same
scenarios.  Chunks are made lazily and at most two per worker are in flight, scenarios are
drawn where and when they run (:class:`Draws` in the result), and the result arrays grow
with the finished scenarios: memory does not grow with the number of scenarios.  This module never imports rclpy; it imports the simulation modules (numpy,
scipy) only when it runs something, so ``heli --help`` stays fast.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from heli_2dof.sim.config import Config, node_keys
from heli_common import interrupts
from heli_common.errors import HeliError, HeliInputError, HeliRunError
from heli_common.validate import as_float, as_int
from heli_faults.faults import ACTUATORS
from heli_reference.references import schroeder_phases

__all__ = [
    "FAULT_KINDS", "REFERENCE_KINDS", "REQUIRED_FAULTS", "CampaignResult", "CampaignSpec",
    "ScenarioDraw", "draw_scenario", "error_text", "run_campaign", "run_chunk", "run_draws", "scenario_config",
]

#: Fault kinds of a campaign, and the fault type each one configures.
FAULT_TYPES = {
    "paper_bias": "sinusoidal_bias",
    "loe": "loss_of_effectiveness",
    "bias_step": "bias_step",
    "stuck": "stuck",
    "reversal": "direction_reversal",
}
FAULT_KINDS = tuple(FAULT_TYPES)
#: The fault kinds the acceptance checks cover; stuck actuators and reversals are reported
#: but not required to pass.
REQUIRED_FAULTS = ("paper_bias", "loe", "bias_step")
REFERENCE_KINDS = ("sine", "multisine")
#: Campaign profiles: ``default`` (the sampled-data design's scenarios, above) and ``rig``
#: (:mod:`heli_2dof.campaign.rig`: initial states away from the reference, steps, square
#: waves, faults sized for the amplifiers, a feasibility check per draw).
PROFILES = ("default", "rig")

OMEGA_MAGNITUDE = (0.5, 1.5)
DELTA_RANGE = (-0.3, 0.3)
LOE_RHO = (0.3, 0.7)
BIAS_STEP_V = 5.0
ONSET_S = (3.0, 8.0)
PAPER_BIAS = {"actuators": ["pitch", "yaw"], "amplitude_v": [5.0, -5.0], "frequency_rad_s": 1.0, "phase_rad": 0.0}
PAPER_SINE = {"type": "sine", "amplitude_deg": [10.0, 15.0], "frequency_rad_s": [1.0, 1.0],
              "phase_rad": [0.0, 0.0], "offset_deg": [0.0, 0.0]}
MULTISINE_COMPONENTS = 3
MULTISINE_FREQ_RAD_S = (0.3, 1.5)
MULTISINE_AMPLITUDE_DEG = ((2.0, 4.0), (3.0, 6.0))  # (pitch range, yaw range), per component

MAX_SCENARIOS = 10_000_000
#: Largest default chunk: the batch's throughput hardly grows beyond it.
DEFAULT_MAX_CHUNK = 500


@dataclass(frozen=True)
class CampaignSpec:
    """What a campaign runs: ``scenarios`` draws from ``seed``, at ``rate_hz`` for ``duration_s``."""

    scenarios: int
    seed: int
    rate_hz: float
    duration_s: float
    faults: tuple[str, ...] = FAULT_KINDS
    references: tuple[str, ...] = REFERENCE_KINDS
    onset_s: tuple[float, float] = ONSET_S
    profile: str = "default"

    def reference_kinds(self) -> tuple[str, ...]:
        """The reference kinds this spec's profile can draw."""
        from heli_2dof.campaign.rig import RIG_REFERENCE_KINDS

        return RIG_REFERENCE_KINDS if self.profile == "rig" else REFERENCE_KINDS

    def validated(self) -> CampaignSpec:
        """This spec with checked, normalised values; raises HeliInputError naming the flag."""
        n = as_int("--scenarios", self.scenarios, low=1, high=MAX_SCENARIOS)
        seed = as_int("--seed", self.seed, low=0, high=2**63 - 1)
        rate = as_float("--rate", self.rate_hz, positive=True, high=1e6)
        dur = as_float("--duration", self.duration_s, positive=True, high=1e5)
        if self.profile not in PROFILES:
            raise HeliInputError(f"--profile: expected one of {', '.join(PROFILES)}, got {self.profile!r}")
        faults = _choices("--faults", self.faults, FAULT_KINDS)
        refs = _choices("--references", self.references, self.reference_kinds())
        if len(self.onset_s) != 2:
            raise HeliInputError(f"--onset: expected LO,HI, got {self.onset_s!r}")
        lo = as_float("--onset", self.onset_s[0], nonnegative=True)
        hi = as_float("--onset", self.onset_s[1], nonnegative=True)
        if not lo <= hi < dur:
            raise HeliInputError(f"--onset: expected 0 <= LO <= HI < duration = {dur:g} s, got {lo:g},{hi:g}")
        return CampaignSpec(n, seed, rate, dur, faults, refs, (lo, hi), self.profile)


def _choices(flag: str, values: Sequence[str], allowed: Sequence[str]) -> tuple[str, ...]:
    values = tuple(values)
    if not values:
        raise HeliInputError(f"{flag}: expected a comma-separated list of {', '.join(allowed)}, got nothing")
    for v in values:
        if v not in allowed:
            raise HeliInputError(f"{flag}: expected a comma-separated list of {', '.join(allowed)}, got {v!r}")
    if len(set(values)) != len(values):
        raise HeliInputError(f"{flag}: each entry at most once, got {','.join(values)}")
    return values


def parse_list(flag: str, text: str, allowed: Sequence[str]) -> tuple[str, ...]:
    """``a,b,c`` -> ``("a", "b", "c")``, each checked against ``allowed``."""
    return _choices(flag, [p.strip() for p in text.split(",") if p.strip()], allowed)


# ----------------------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class ScenarioDraw:
    """Scenario ``index`` of a campaign: the values that override the base config."""

    index: int
    omega: tuple[float, float]
    delta_f: tuple[float, float]
    delta_g: float
    fault: str  # one of FAULT_KINDS
    onset_s: float
    fault_params: dict[str, Any]  # the fault's type-specific config keys (and actuators)
    reference: str  # one of REFERENCE_KINDS
    reference_params: dict[str, Any]  # the reference section
    plant_seed: int
    initial_state: tuple[float, ...] | None = None  # rig profile: x(0); else the base config's
    feasible: bool = True  # rig profile: the feasibility check (heli_2dof.campaign.rig.feasibility)
    infeasible_reason: str = ""

    def fault_section(self) -> dict[str, Any]:
        """``fault_injector.faults``: the one fault of this scenario, named by its kind."""
        return {self.fault: {"type": FAULT_TYPES[self.fault], "start_s": self.onset_s, **self.fault_params}}

    def fault_text(self) -> str:
        """The fault's drawn parameters, e.g. ``rho=[0.412, 0.655]`` (for tables)."""
        return _params_text({k: v for k, v in self.fault_params.items()
                             if self.fault in ("stuck", "reversal") or k != "actuators"})

    def reference_text(self) -> str:
        return _params_text({k: v for k, v in self.reference_params.items() if k != "type"})


def _params_text(params: dict[str, Any]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return str(v)

    return " ".join(f"{k}={fmt(v)}" for k, v in params.items())


def _floats(a: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(a).ravel()]


def draw_scenario(spec: CampaignSpec, index: int) -> ScenarioDraw:
    """Scenario ``index`` of ``spec``: reproducible from ``(spec.seed, index)`` alone."""
    plant_rng, fault_rng, ref_rng, seed_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence([spec.seed, index]).spawn(4))
    magnitude = plant_rng.uniform(*OMEGA_MAGNITUDE, size=2)
    sign = np.where(plant_rng.random(2) < 0.5, -1.0, 1.0)
    delta_f = plant_rng.uniform(*DELTA_RANGE, size=2)
    delta_g = float(plant_rng.uniform(*DELTA_RANGE))

    fault = spec.faults[int(fault_rng.integers(len(spec.faults)))]
    onset = float(fault_rng.uniform(*spec.onset_s)) if spec.onset_s[1] > spec.onset_s[0] else float(spec.onset_s[0])
    if spec.profile == "rig":
        return _draw_rig(spec, index, magnitude * sign, delta_f, delta_g, fault, onset, fault_rng, ref_rng, seed_rng)
    params: dict[str, Any]
    if fault == "paper_bias":
        params = dict(PAPER_BIAS)
    elif fault == "loe":
        params = {"actuators": ["pitch", "yaw"], "rho": _floats(fault_rng.uniform(*LOE_RHO, size=2))}
    elif fault == "bias_step":
        params = {"actuators": ["pitch", "yaw"], "bias_v": _floats(fault_rng.uniform(-BIAS_STEP_V, BIAS_STEP_V, size=2))}
    elif fault == "reversal":  # one actuator, or both (the direction of eq. 4 flips)
        pick = int(fault_rng.integers(3))
        params = {"actuators": list(ACTUATORS) if pick == 2 else [ACTUATORS[pick]]}
    else:  # stuck: one actuator
        params = {"actuators": [ACTUATORS[int(fault_rng.integers(2))]]}

    reference = spec.references[int(ref_rng.integers(len(spec.references)))]
    if reference == "sine":
        ref = dict(PAPER_SINE)
    else:
        amp = [float(ref_rng.uniform(*MULTISINE_AMPLITUDE_DEG[j])) for j in range(2)]
        freqs = np.sort(ref_rng.uniform(*MULTISINE_FREQ_RAD_S, size=MULTISINE_COMPONENTS))
        # offset: yd(0) = 0 = X1(0), as the paper's sine (Schroeder phases give sum sin(phi_k) != 0)
        start = float(np.sum(np.sin(schroeder_phases(MULTISINE_COMPONENTS))))
        ref = {"type": "multisine", "amplitude_deg": amp, "frequencies_rad_s": _floats(freqs),
               "offset_deg": [-a * start + 0.0 for a in amp]}
    return ScenarioDraw(
        index=int(index), omega=tuple(_floats(magnitude * sign)), delta_f=tuple(_floats(delta_f)),
        delta_g=delta_g, fault=fault, onset_s=onset, fault_params=params, reference=reference,
        reference_params=ref, plant_seed=int(seed_rng.integers(2**31 - 1)),
    )


def _draw_rig(spec, index, omega, delta_f, delta_g, fault, onset, fault_rng, ref_rng, seed_rng) -> ScenarioDraw:
    """The rig profile's draw (heli_2dof.campaign.rig); the plant groups as the default profile's."""
    from heli_2dof.campaign import rig

    params = rig.draw_fault(fault, fault_rng)
    reference = spec.references[int(ref_rng.integers(len(spec.references)))]
    ref = rig.draw_reference(reference, ref_rng)
    x0 = (float(np.deg2rad(ref_rng.uniform(*rig.INITIAL_PITCH_DEG))),
          float(np.deg2rad(ref_rng.uniform(*rig.INITIAL_YAW_DEG))), 0.0, 0.0)
    draw = ScenarioDraw(
        index=int(index), omega=tuple(_floats(omega)), delta_f=tuple(_floats(delta_f)), delta_g=delta_g,
        fault=fault, onset_s=onset, fault_params=params, reference=reference, reference_params=ref,
        plant_seed=int(seed_rng.integers(2**31 - 1)), initial_state=x0)
    ok, why = rig.feasibility(draw, spec.duration_s)
    return draw if ok else replace(draw, feasible=False, infeasible_reason=why)


class Draws(Sequence):
    """The scenarios of a campaign as a read-only sequence, drawn when asked for.

    ``draws[i] == draw_scenario(spec, i)``.  Nothing is stored up front, so a campaign's
    memory does not grow with ``--scenarios`` (a draw is about 1.2 kB); the most recent
    draws are cached, for the summary, which asks for each finished one a few times."""

    def __init__(self, spec: CampaignSpec):
        self.spec = spec
        self._cache: dict[int, ScenarioDraw] = {}

    def __len__(self) -> int:
        return self.spec.scenarios

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"scenario {i} of a campaign of {len(self)}")
        d = self._cache.get(i)
        if d is None:
            if len(self._cache) >= DRAW_CACHE:
                self._cache.clear()
            d = self._cache[i] = draw_scenario(self.spec, i)
        return d


#: Draws kept by :class:`Draws` (about 1.2 kB each).
DRAW_CACHE = 8192


def scenario_config(base: Config, spec: CampaignSpec, draw: ScenarioDraw) -> Config:
    """The complete config of one scenario: ``base`` with the draw's values.

    Replaced: ``plant_sim.omega``, ``delta_f``, ``delta_g``, ``seed``, ``duration_s`` and
    ``control_rate_hz``; the core keys of ``reference`` and ``fault_injector.faults``
    (node-only keys such as ``use_sim_time`` are kept).  Everything else comes from ``base``.
    """
    cfg = copy.deepcopy(base)
    plant = cfg.setdefault("plant_sim", {})
    plant.update({"omega": list(draw.omega), "delta_f": list(draw.delta_f), "delta_g": draw.delta_g,
                  "seed": draw.plant_seed, "duration_s": spec.duration_s, "control_rate_hz": spec.rate_hz})
    if draw.initial_state is not None:
        plant["initial_state"] = list(draw.initial_state)
    keep = {k: v for k, v in cfg.get("reference", {}).items() if k in node_keys("reference")}
    cfg["reference"] = {**keep, **copy.deepcopy(draw.reference_params)}
    fi = {k: v for k, v in cfg.get("fault_injector", {}).items() if k in node_keys("fault_injector")}
    cfg["fault_injector"] = {**fi, "faults": copy.deepcopy(draw.fault_section())}
    return cfg


def check_campaign(base: Config, spec: CampaignSpec, controllers: Sequence[str]) -> None:
    """Validate before running: every controller with the first scenario, and one scenario of
    every fault kind and reference kind the campaign can draw (raises ConfigError)."""
    from heli_2dof.sim.scenario import CONTROLLERS, build_scenario

    for name in controllers:
        if name not in CONTROLLERS:
            raise HeliInputError(f"--controllers: expected a comma-separated list of {', '.join(CONTROLLERS)}, got {name!r}")
    first = draw_scenario(spec, 0)
    for name in controllers:
        build_scenario(scenario_config(base, spec, first), name, mode="sampled")
    for fault in spec.faults:
        for ref in spec.references:
            one = CampaignSpec(1, spec.seed, spec.rate_hz, spec.duration_s, (fault,), (ref,), spec.onset_s,
                               spec.profile)
            build_scenario(scenario_config(base, one, draw_scenario(one, 0)), controllers[0], mode="sampled")


# ----------------------------------------------------------------------------- chunks
def run_chunk(base: Config, spec: CampaignSpec, indices: Sequence[int], controller: str) -> dict[str, np.ndarray]:
    """Run scenarios ``indices`` of ``spec`` with ``controller`` as one batch.

    A pure function of its arguments (what the process pool and Dask workers run).  Returns
    the per-scenario arrays of :meth:`heli_2dof.sim.batch.BatchResult.arrays`, plus ``index``
    and ``wall_s`` (the chunk's wall time).
    """
    t0 = time.perf_counter()
    out = run_draws(base, spec, [draw_scenario(spec, i) for i in indices], controller)
    out["index"] = np.asarray(indices, dtype=np.int64)
    out["wall_s"] = np.asarray(time.perf_counter() - t0)
    return out


def run_draws(base: Config, spec: CampaignSpec, draws: Sequence[ScenarioDraw], controller: str) -> dict[str, np.ndarray]:
    """Run ``draws`` (of ``spec``, or changed from its draws) with ``controller`` as one batch:
    the per-scenario arrays of :meth:`heli_2dof.sim.batch.BatchResult.arrays`."""
    from heli_2dof.sim.batch import run_batch
    from heli_2dof.sim.scenario import build_scenario

    scenarios = [build_scenario(scenario_config(base, spec, d), controller, mode="sampled") for d in draws]
    return run_batch(scenarios, spec.rate_hz).arrays()


def _task(args: tuple) -> tuple[tuple, dict[str, np.ndarray]]:
    base, spec, indices, controller = args
    return (controller, indices[0]), run_chunk(base, spec, indices, controller)


def error_text(exc: BaseException) -> str:
    """``Type: message`` of an exception, on one line (the first line of its message)."""
    lines = str(exc).strip().splitlines()
    return f"{exc.__class__.__name__}: {lines[0]}" if lines else exc.__class__.__name__


def _chunk_failed(task: tuple, exc: BaseException, where: str = "") -> HeliRunError:
    """A chunk's unexpected exception as a one-line HeliRunError naming the chunk (a
    HeliInputError, bad input that the checks before the run did not catch, passes as it is)."""
    _, _, indices, controller = task
    return HeliRunError(f"the chunk of scenarios {indices[0]}-{indices[-1]} ({controller}) failed{where}: "
                        f"{error_text(exc)}")


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: the parent stops the pool, workers keep quiet.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


#: Local worker processes per usable CPU at most: more only share the CPUs and add memory.
WORKERS_PER_CPU = 4
#: The memory budgeted for one local worker process: an interpreter with numpy and the
#: compiled kernels, and the chunk it runs.
WORKER_BYTES = 100 * 2**20


def check_local_workers(workers: int | None) -> int:
    """``--workers`` of a local campaign (default: the usable CPUs), at most
    :data:`WORKERS_PER_CPU` per usable CPU and as many as :data:`WORKER_BYTES` each fit in the
    available memory (:func:`heli_common.memory.available`); HeliInputError otherwise."""
    from heli_common import memory

    cpus = usable_cpus()
    free, what = memory.available(this_process=False)
    by_memory = None if free is None else max(1, int(free // WORKER_BYTES))
    high = min(WORKERS_PER_CPU * cpus, by_memory or WORKERS_PER_CPU * cpus)
    if workers is None:
        return min(cpus, high)
    workers = as_int("--workers", workers)
    if not 1 <= workers <= high:
        why = (f"{WORKERS_PER_CPU} per usable CPU, {cpus} CPUs" if high == WORKERS_PER_CPU * cpus else
               f"{WORKER_BYTES >> 20} MiB each in {memory.gib(free)}, {what}")
        raise HeliInputError(f"--workers: expected an integer in [1, {high}] ({why}), got {workers!r}")
    return int(workers)


_ADDRESS = re.compile(r"(?:tcp://)?(\[[^\]]*\]|[^:/\[\]]*)(?::([0-9]{1,5}))?")
_HOST_LABEL = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?")


def check_scheduler(address: str) -> str:
    """``tcp://HOST:PORT`` of a dask.distributed scheduler (``HOST:PORT`` means tcp).

    HOST is an IPv4 address, a bracketed IPv6 address or a host name (labels of letters,
    digits and inner hyphens, at most 253 characters); PORT is 1-65535.  Other transports
    (``inproc://`` reaches only a scheduler in the same process, tls/ucx/ws need settings
    this command does not take) are refused.  Raises a one-line HeliInputError."""
    import ipaddress

    usage = "expected a scheduler address tcp://HOST:PORT (port 1-65535)"
    text = address if isinstance(address, str) else ""
    shown = text if len(text) <= 80 else text[:77] + "..."
    m = _ADDRESS.fullmatch(text)
    if m is None:
        scheme = text.split("://", 1)[0] if "://" in text else ""
        why = f"the transport {scheme}:// is not supported, " if scheme and len(scheme) <= 10 else ""
        raise HeliInputError(f"--scheduler: {why}{usage}, got {shown!r}")
    host, port = m.group(1), m.group(2)
    if port is None or not 0 < int(port) < 65536:
        raise HeliInputError(f"--scheduler: {usage}, got {shown!r}")
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise HeliInputError(f"--scheduler: {host[:60]!r} is not an IPv6 address; {usage}") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise HeliInputError(f"--scheduler: {host[:60]!r} is not an IPv4 address; {usage}") from None
    elif not (0 < len(host) <= 253 and all(_HOST_LABEL.fullmatch(label) for label in host.split("."))):
        raise HeliInputError(f"--scheduler: {host[:60]!r} is not a host name; {usage}")
    return f"tcp://{host}:{int(port)}"


@contextlib.contextmanager
def _env(**values: str) -> Iterator[None]:
    """Set environment variables that are not set yet, for the processes started inside."""
    added = [k for k in values if k not in os.environ]
    os.environ.update({k: values[k] for k in added})
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _run_inline(tasks: Iterable[tuple]) -> Iterator[tuple[tuple, dict]]:
    for t in tasks:
        try:
            res = _task(t)
        except HeliInputError:
            raise
        except Exception as exc:  # noqa: BLE001 - KeyboardInterrupt is not an Exception: it passes
            raise _chunk_failed(t, exc) from exc
        yield res


def _run_pool(tasks: Iterable[tuple], workers: int) -> Iterator[tuple[tuple, dict]]:
    """Run ``tasks`` on a local pool of ``workers`` spawned processes; at most ``2 * workers``
    tasks are submitted at a time, so ``tasks`` may be a lazy, very long iterator."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    tasks = iter(tasks)
    window = 2 * workers
    futures: dict = {}
    pool = None

    def fill() -> None:
        # Submits spawn the workers.  They get one BLAS thread each (the workers already fill
        # the cores) and are started with SIGINT blocked in this thread, which they inherit
        # through fork and exec: a Ctrl-C (it reaches the whole process group) cannot end a
        # worker while it starts, and _worker_init then ignores SIGINT for good.  Ctrl-C
        # reaches only this process, which then stops them.  A Ctrl-C meanwhile is held, not
        # lost: any thread of this process may take the signal (the BLAS threads do not
        # block it), so it is recorded by a handler, never ignored, and raised here as soon
        # as the submits are done.
        held: list[int] = []
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        previous = signal.signal(signal.SIGINT, lambda signum, _frame: held.append(signum))
        try:
            with _env(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1"):
                for t in itertools.islice(tasks, window - len(futures)):
                    futures[pool.submit(_task, t)] = t
        finally:
            signal.signal(signal.SIGINT, previous)
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        if held:
            interrupts.interrupt()

    finished = False
    try:
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init)
        fill()
        while futures:
            done, _ = wait(list(futures), return_when=FIRST_COMPLETED)
            for fut in done:
                task = futures.pop(fut)
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    raise HeliRunError("a worker process died (killed, or out of memory?); try a smaller --chunk") from None
                except HeliInputError:
                    raise
                except Exception as exc:  # noqa: BLE001 - raised in the worker (or by unpickling its result)
                    raise _chunk_failed(task, exc, " in a worker process") from None
                yield res
            fill()
        finished = True
    finally:
        procs = []
        if pool is not None:
            if not finished:
                for fut in futures:
                    fut.cancel()
                # Python 3.11 has no public call that stops a running worker: end ours by PID,
                # so that Ctrl-C does not wait for the chunks in progress.
                procs = list((getattr(pool, "_processes", None) or {}).values())
                for proc in procs:
                    proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
        for proc in procs:
            proc.join()


def _probe_scheduler(address: str, timeout_s: float) -> None:
    """Check, within ``timeout_s`` in all, that a dask scheduler answers at ``address``: dask's
    handshake, then its ``identity`` call, which must say ``Scheduler``.

    The handshake of :func:`distributed.comm.connect` is not bounded by its timeout, and a
    service that is not dask (e.g. a web server) answers with bytes that dask reads as a frame
    header, which can ask for exabytes (a MemoryError) or fail in any other way.  Raises
    TimeoutError or OSError when nothing answers in time, another exception otherwise."""
    import asyncio

    from distributed.comm import connect

    async def probe() -> Any:
        comm = await connect(address, timeout=timeout_s)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    identity = asyncio.run(asyncio.wait_for(probe(), timeout_s))
    if not isinstance(identity, dict) or identity.get("type") != "Scheduler":
        kind = identity.get("type") if isinstance(identity, dict) else None
        raise ValueError(f"it answers as {str(kind)[:40]!r}" if kind else "it does not answer as a scheduler")


def _connect(address: str, timeout_s: float):
    """A dask.distributed Client of the scheduler at ``address``; a HeliInputError (one line)
    if nothing answers within ``timeout_s`` or what answers is not a dask scheduler
    (:func:`_probe_scheduler`).  dask's log of a failed handshake is held back: the refusal
    is the one line."""
    import logging

    from distributed import Client

    quiet = [logging.getLogger(name) for name in ("distributed", "tornado", "asyncio")]
    levels = [log.level for log in quiet]
    for log in quiet:
        log.setLevel(logging.CRITICAL + 1)
    try:
        _probe_scheduler(address, timeout_s)
        return Client(address, timeout=f"{timeout_s}s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise HeliInputError(f"--scheduler {address}: cannot connect to a dask scheduler within {timeout_s:g} s "
                             f"(--connect-timeout): {exc.__class__.__name__}") from None
    except Exception as exc:  # noqa: BLE001 - e.g. a MemoryError from a non-dask reply
        raise HeliInputError(f"--scheduler {address}: what answers is not a dask scheduler "
                             f"({error_text(exc)[:160]})") from None
    finally:
        for log, level in zip(quiet, levels):
            log.setLevel(level)


#: How often a dask run checks, while no chunk finishes, that the cluster still has a worker.
WORKER_POLL_S = 0.5


class _WorkerWatch:
    """While chunks wait on a cluster with no worker: one line on stderr when the wait
    starts, a HeliRunError once it has lasted ``timeout_s`` (``--worker-timeout``), and one
    line when a worker is back.  ``workers()`` returns the cluster's worker count."""

    def __init__(self, workers: Callable[[], int], address: str, timeout_s: float,
                 say: Callable[[str], None], clock: Callable[[], float] = time.monotonic) -> None:
        self.workers, self.address, self.timeout_s, self.say, self.clock = workers, address, timeout_s, say, clock
        self.since: float | None = None
        self.next_check = -math.inf

    def check(self) -> None:
        now = self.clock()
        if now < self.next_check:
            return
        self.next_check = now + WORKER_POLL_S
        if self.workers() > 0:
            self.progressed()
            return
        if self.since is None:
            self.since = now
            self.say(f"heli sweep: waiting: the scheduler at {self.address} has no worker; giving up after "
                     f"{self.timeout_s:g} s (--worker-timeout)")
        elif now - self.since >= self.timeout_s:
            raise HeliRunError(f"--scheduler {self.address}: no worker for {self.timeout_s:g} s (--worker-timeout); "
                               "the chunks that did not finish were not run")


    def progressed(self) -> None:
        """A worker is there (or a chunk finished): the line that the campaign goes on, once
        after a wait."""
        if self.since is not None:
            self.say(f"heli sweep: a worker joined the scheduler at {self.address}; the campaign goes on")
        self.since = None


def _run_dask(tasks: Iterable[tuple], client, window: int, watch: _WorkerWatch | None = None) -> Iterator[tuple[tuple, dict]]:
    """Run ``tasks`` on the cluster of ``client``, at most ``window`` at a time; ``watch``
    is checked while no chunk has finished (a cluster without workers)."""
    from distributed import as_completed

    tasks = iter(tasks)
    futures: dict = {}
    try:
        for t in itertools.islice(tasks, window):
            futures[client.submit(_task, t, pure=False)] = t
        pending = as_completed(list(futures), loop=client.loop)
        while not pending.is_empty():
            ready = pending.next_batch(block=False)
            if not ready:
                if watch is not None:
                    watch.check()
                time.sleep(0.05)
                continue
            if watch is not None:  # a chunk finished before the next check saw the worker
                watch.progressed()
            for fut in ready:
                task = futures.pop(fut)
                try:
                    res = fut.result()
                except HeliInputError:
                    raise
                except Exception as exc:  # noqa: BLE001 - a remote failure (KilledWorker, a lost connection, ...)
                    raise _chunk_failed(task, exc, " on the cluster") from None
                for t in itertools.islice(tasks, 1):
                    nxt = client.submit(_task, t, pure=False)
                    futures[nxt] = t
                    pending.add(nxt)
                yield res
    finally:
        if futures:
            client.cancel(list(futures))
        client.close()


# ----------------------------------------------------------------------------- campaign
@dataclass
class CampaignResult:
    """Everything a campaign produced; ``metrics[controller][name]`` has one row per scenario
    of the first :attr:`rows` (NaN / -1 status for rows whose chunk did not finish, see
    ``done``).  ``rows`` is ``spec.scenarios`` for a complete campaign; an interrupted one
    keeps only the rows up to its last finished scenario, so that its memory is bounded by
    what ran, not by ``--scenarios``.  ``draws`` draws scenarios when asked (:class:`Draws`)."""

    spec: CampaignSpec
    controllers: tuple[str, ...]
    draws: Sequence[ScenarioDraw]
    metrics: dict[str, dict[str, np.ndarray]]
    done: dict[str, np.ndarray]  # controller -> (rows,) bool
    interrupted: bool = False
    wall_s: float = 0.0
    executor: str = "inline"
    workers: int = 1
    chunk: int = 1
    chunk_wall_s: list[float] = field(default_factory=list)

    #: Fault kind of each row (an index into ``spec.faults``; -1 where no chunk finished).
    fault_codes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))

    @property
    def rows(self) -> int:
        return int(self.fault_codes.size)

    @property
    def complete(self) -> bool:
        return self.rows == self.spec.scenarios and all(d.all() for d in self.done.values())

    def fault_kinds(self) -> np.ndarray:
        """(rows,) fault kind names ('' where no chunk finished)."""
        names = np.array([*self.spec.faults, ""], dtype=object)
        return names[np.where(self.fault_codes >= 0, self.fault_codes, len(self.spec.faults))].astype(str)

    def _grow(self, rows: int) -> None:
        """Make room for ``rows`` rows (doubling, at most spec.scenarios): new rows not done."""
        if rows <= self.rows:
            return
        new = min(self.spec.scenarios, max(rows, 2 * self.rows, 1024))

        def grown(a: np.ndarray, fill) -> np.ndarray:
            out = np.full((new,) + a.shape[1:], fill, dtype=a.dtype)
            out[: a.shape[0]] = a
            return out

        self.fault_codes = grown(self.fault_codes, -1)
        for c in self.done:
            self.done[c] = grown(self.done[c], False)
        for table in self.metrics.values():
            for key, arr in table.items():
                table[key] = grown(arr, -1 if arr.dtype.kind in "iu" else np.nan)

    def _trim(self) -> None:
        """Drop the rows after the last finished scenario (an interrupted campaign)."""
        finished = np.flatnonzero(self.fault_codes >= 0)
        rows = int(finished[-1]) + 1 if finished.size else 0
        if rows == self.rows:
            return
        self.fault_codes = self.fault_codes[:rows].copy()
        for c in self.done:
            self.done[c] = self.done[c][:rows].copy()
        for table in self.metrics.values():
            for key in table:
                table[key] = table[key][:rows].copy()


def default_chunk(n: int, workers: int) -> int:
    """Chunk size: the scenarios spread over the workers, at most DEFAULT_MAX_CHUNK per chunk."""
    return max(1, min(DEFAULT_MAX_CHUNK, math.ceil(n / max(1, workers))))


def _place(n: int, workers: int | None, chunk: int | None, scheduler: str | None, connect_timeout_s: float):
    """Where the chunks run: ``(dask client or None, its address, workers, chunk size)``."""
    client, address = None, None
    if chunk is not None:
        as_int("--chunk", chunk, low=1, high=MAX_SCENARIOS)
    if scheduler is not None:
        address = check_scheduler(scheduler)
        client = _connect(address, connect_timeout_s)
        # the default chunk spreads the scenarios over the cluster's worker threads
        workers = max(1, sum(client.nthreads().values())) if workers is None else workers
    if client is None:
        workers = check_local_workers(workers)
    workers = as_int("--workers", workers, low=1, high=1024)
    chunk = default_chunk(n, workers) if chunk is None else chunk
    return client, address, workers, chunk


def _chunk_results(base: Config, spec: CampaignSpec, controllers: tuple[str, ...], client, address, workers: int,
                   chunk: int, worker_timeout_s: float, say):
    """``(executor's name, iterator of ((controller, chunk), results))`` on the cluster, a
    process pool or inline.  Chunks are drawn lazily, each controller's chunk of the same
    scenarios one after the other, and at most a window of them is in flight: memory does
    not grow with N."""
    n = spec.scenarios
    n_tasks = math.ceil(n / chunk) * len(controllers)
    tasks = ((base, spec, range(a, min(n, a + chunk)), ctrl) for a in range(0, n, chunk) for ctrl in controllers)
    if client is not None:
        watch = _WorkerWatch(lambda: len(client.nthreads()), address, worker_timeout_s,
                             say or (lambda line: print(line, file=sys.stderr, flush=True)))
        return f"dask {address} ({workers} worker threads)", _run_dask(tasks, client, 2 * workers, watch)
    if workers > 1 and n_tasks > 1:
        return f"process pool ({workers} workers)", _run_pool(tasks, workers)
    return "inline (1 process)", _run_inline(tasks)


def _store_chunk(result: CampaignResult, ctrl: str, out: dict[str, np.ndarray]) -> int:
    """Store one chunk's results of controller ``ctrl`` in ``result``; the number of scenarios."""
    idx = out.pop("index")
    result.chunk_wall_s.append(float(out.pop("wall_s")))
    result._grow(int(idx.max()) + 1)
    table = result.metrics.setdefault(ctrl, {})
    for key, arr in out.items():
        if key not in table:
            fill = -1 if arr.dtype.kind in "iu" else np.nan
            table[key] = np.full((result.rows,) + arr.shape[1:], fill, dtype=arr.dtype)
        table[key][idx] = arr
    result.done[ctrl][idx] = True
    new = idx[result.fault_codes[idx] < 0]
    result.fault_codes[new] = [result.spec.faults.index(result.draws[int(i)].fault) for i in new]
    return idx.size


def run_campaign(
    base: Config,
    spec: CampaignSpec,
    controllers: Sequence[str],
    *,
    workers: int | None = None,
    chunk: int | None = None,
    scheduler: str | None = None,
    connect_timeout_s: float = 10.0,
    worker_timeout_s: float = 60.0,
    progress: Callable[[float], None] | None = None,
    on_start: Callable[[], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> CampaignResult:
    """Run every scenario of ``spec`` with every controller (see the module docstring).

    ``workers`` processes locally (default: the usable CPUs; 1 runs in this process), or the
    cluster at ``scheduler``; a cluster with no worker for ``worker_timeout_s`` while chunks
    wait fails the campaign (HeliRunError), and ``say(line)`` (default: stderr) tells when
    such a wait starts and ends.  ``progress(done)`` is called with the scenario-seconds
    simulated so far.  ``on_start()`` is called once everything is checked (and the
    scheduler reached), before the first chunk runs; what it raises stops the campaign
    (e.g. ``heli sweep`` creates its output folder there, so bad input leaves nothing
    behind).  Ctrl-C stops the campaign: the result is returned with ``interrupted=True``
    and the finished chunks only.  A chunk that fails raises a one-line HeliRunError naming
    its scenarios and the exception (HeliInputError passes unchanged).
    """
    spec = spec.validated()
    controllers = tuple(controllers)
    check_campaign(base, spec, controllers)
    client, address, workers, chunk = _place(spec.scenarios, workers, chunk, scheduler, connect_timeout_s)
    executor, it = _chunk_results(base, spec, controllers, client, address, workers, chunk, worker_timeout_s, say)
    result = CampaignResult(spec, controllers, Draws(spec), {}, {c: np.zeros(0, bool) for c in controllers},
                            executor=executor, workers=workers, chunk=chunk)
    t0 = time.perf_counter()
    simulated = 0.0
    try:
        if on_start is not None:
            on_start()
        with contextlib.closing(it):
            for (ctrl, _), out in it:
                interrupts.check()  # a Ctrl-C lost where Python could not raise it, once per chunk
                simulated += _store_chunk(result, ctrl, out) * spec.duration_s
                if progress is not None:
                    progress(simulated)
        interrupts.check()  # and one lost during the last chunk
    except KeyboardInterrupt:
        interrupts.taken()
        result.interrupted = True
    except HeliError:  # bad input, or a chunk's failure, already one line naming the chunk
        raise
    except Exception as exc:  # noqa: BLE001 - collecting the results failed
        raise HeliRunError(f"the campaign failed while collecting the chunks' results: {error_text(exc)}") from exc
    finally:
        if client is not None:
            client.close()  # also when the chunks never started
    result._trim()
    result.wall_s = time.perf_counter() - t0
    return result
