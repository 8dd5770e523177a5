"""What a closed-loop run takes and gives: :class:`Scenario` and :class:`Trajectory`.

Below both runners (:mod:`heli_2dof.sim.loop`, :mod:`heli_2dof.sim.compiled_loop`), so that
neither imports the other to build its result.  This module never imports rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from heli_controller.base import Controller, RefSample
from heli_sim.plant import Plant


@dataclass
class Scenario:
    """Everything one closed-loop run needs."""

    plant: Plant
    controller: Controller
    reference: object  # heli_reference.Reference: t -> (yd, yd', yd'')
    faults: object  # heli_faults.FaultSet
    duration_s: float = 20.0


@dataclass
class Trajectory:
    """Samples of a run, one row per control (or recording) instant."""

    t: np.ndarray  # (N,) s
    x: np.ndarray  # (N, 4) true state
    y: np.ndarray  # (N, 4) measured state (what the controller saw)
    yd: np.ndarray  # (N, 2)
    yd_dot: np.ndarray
    yd_ddot: np.ndarray
    u: np.ndarray  # (N, 2) command
    u_f: np.ndarray  # (N, 2) after faults
    c: np.ndarray  # (N, n_c) controller state
    status: str = "completed"  # or "state_bounds", "non_finite", "interrupted", "solver_failed"
    message: str = ""
    mode: str = "sampled"
    rate_hz: float = 0.0
    state_names: tuple[str, ...] = field(default_factory=tuple)
    #: ``(N, heli_controller.supervisor.N_RECORD)``: the supervisor's recorded columns, None without one.
    supervisor: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status == "completed"

    def ref(self, k: int) -> RefSample:
        return RefSample(self.yd[k], self.yd_dot[k], self.yd_ddot[k])


def continuous_trajectory(scn: Scenario, ts: list[np.ndarray], zs: list[np.ndarray], status: str, message: str,
                          record_rate_hz: float) -> Trajectory:
    """The :class:`Trajectory` of a continuous run from its recorded segments (times ``ts``,
    states ``zs`` = [x, c]): the command is reconstructed at the recorded instants from
    (t, x, c), of which it is a function, and the faults are applied to it in time order."""
    ctrl, faults = scn.controller, scn.faults
    t = np.concatenate(ts) if ts else np.zeros(0)
    Z = np.concatenate(zs) if zs else np.zeros((0, 4 + ctrl.n_states))
    yd, yd_dot, yd_ddot = (np.asarray(a).reshape(-1, 2) for a in scn.reference(t))
    X, C = Z[:, :4], Z[:, 4:]
    U, _ = ctrl.rhs(t, X, RefSample(yd, yd_dot, yd_ddot), C) if len(t) else (np.zeros((0, 2)), None)
    faults.reset()
    UF = np.array([faults.apply(tk, uk) for tk, uk in zip(t, U)]).reshape(-1, 2)
    return Trajectory(t, X, X.copy(), yd, yd_dot, yd_ddot, U, UF, C, status, message,
                      "continuous", record_rate_hz, ctrl.state_names)
