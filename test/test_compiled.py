"""The compiled paths pinned to the Python ones they replace, bit for bit."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.sim import compiled_loop
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.loop import run_sampled
from heli_2dof.sim.scenario import build_scenario
from heli_controller.base import BoundStep, RefSample, guarded_step
from heli_faults import kernels as fk
from heli_faults.faults import faultset_from_config
from test.helpers import ROOT

REALTIME = ROOT / "config" / "realtime.yaml"
MIX = {"loe": {"type": "loss_of_effectiveness", "rho": [0.5, 0.7], "start_s": 0.1, "end_s": 0.3},
       "st": {"type": "stuck", "actuators": ["yaw"], "start_s": 0.35, "end_s": 0.4},
       "sv": {"type": "stuck", "actuators": ["pitch"], "value_v": [1.5, 0.0], "start_s": 0.42, "end_s": 0.43},
       "bs": {"type": "bias_step", "bias_v": [1.0, -2.0], "start_s": 0.2, "order": 1},
       "sb": {"type": "sinusoidal_bias", "amplitude_v": [2.0, -1.0], "start_s": 0.05, "phase_rad": 0.3},
       "dr": {"type": "direction_reversal", "actuators": ["pitch"], "start_s": 0.45, "end_s": 0.46},
       "do": {"type": "dropout", "actuators": ["yaw"], "start_s": 0.47, "end_s": 0.48}}


def _scenario(controller, extra=()):
    """config/realtime.yaml with every fault type; ``controller`` as ``heli sim --controller``
    takes it (``lqr_i`` is Quanser's FF+LQR+I)."""
    cfg = apply_overrides(load_config(REALTIME), ["plant_sim.duration_s=0.6", *extra])
    cfg["fault_injector"] = {"faults": MIX}
    return build_scenario(cfg, controller, mode="sampled")


@pytest.mark.parametrize("controller", ["adaptive", "conventional", "lqr", "lqr_i"])
@pytest.mark.parametrize("realism", [(), ("plant_sim.noise_std=[1.0e-4,1.0e-4,1.0e-3,1.0e-3]",
                                          "plant_sim.quantization=true", "plant_sim.saturation=true",
                                          "plant_sim.physics_rate_hz=4000.0")])
def test_compiled_loop_equals_python_loop(monkeypatch, controller, realism):
    extra = list(realism)
    if controller == "conventional":
        extra += ["adaptive_controller.command_limit_v=40.0", "adaptive_controller.anti_windup=true",
                  "adaptive_controller.eta_hat_limit=2.0", "adaptive_controller.nussbaum_per_axis=false"]
    scn = _scenario(controller, extra)
    assert compiled_loop.supports(scn)
    fast = run_sampled(scn, scn.plant.control_rate_hz)
    draws_fast = scn.plant.rng.standard_normal(3)
    scn = _scenario(controller, extra)
    monkeypatch.setattr(compiled_loop, "supports", lambda s: False)
    slow = run_sampled(scn, scn.plant.control_rate_hz)
    assert (fast.status, fast.message) == (slow.status, slow.message)
    for f in ("t", "x", "y", "yd", "yd_dot", "yd_ddot", "u", "u_f", "c"):
        assert np.array_equal(getattr(fast, f), getattr(slow, f)), f
    assert np.array_equal(draws_fast, scn.plant.rng.standard_normal(3))  # the generator is left alike


def test_fault_kernel_equals_faultset():
    fs = faultset_from_config({"faults": MIX})
    table = fk.pack(fs)
    latch = np.zeros((table.shape[0], 3))
    rng = np.random.default_rng(1)
    out = np.empty(2)
    fs.reset()
    for t in np.arange(0.0, 0.6, 1e-3):
        u = rng.normal(0.0, 10.0, 2)
        fk.apply_into(table, latch, float(t), u[0], u[1], out)
        assert np.array_equal(out, fs.apply(float(t), u)), t


@pytest.mark.parametrize("controller", ["adaptive", "conventional", "lqr", "lqr_i"])
def test_non_finite_input_gives_zero_command(controller):
    ctrl = _scenario(controller).controller
    ref = RefSample(np.zeros(2), np.zeros(2), np.zeros(2))
    c = ctrl.initial_state()
    for bad in (np.nan, np.inf):
        x = np.array([bad, 0.0, 0.0, 0.0])
        u, c_next = ctrl.step(0.0, x, ref, c, 1e-3)
        assert not np.all(np.isfinite(np.concatenate([u, c_next])))
        u, c_next, ok = guarded_step(ctrl, 0.0, x, ref, c, 1e-3)
        assert not ok and np.array_equal(u, np.zeros(2)) and c_next is c


@pytest.mark.parametrize("controller", ["adaptive", "conventional", "lqr", "lqr_i"])
def test_guarded_step_equals_the_step_with_numpy_checks(controller):
    """guarded_step's compiled path (the check inside the kernel) gives what Controller.step
    and the numpy finiteness checks give, bit for bit, over a run's worth of samples."""
    ctrl = _scenario(controller).controller
    assert ctrl.compiled_step
    rng = np.random.default_rng(3)
    c = ctrl.initial_state()
    for k in range(300):
        x = rng.normal(0.0, 0.3, 4)
        ref = RefSample(*(rng.normal(0.0, 0.2, 2) for _ in range(3)))
        u_ref, c_ref = ctrl.step(k * 1e-3, x, ref, c, 1e-3)
        u, c_next, ok = guarded_step(ctrl, k * 1e-3, x, ref, c, 1e-3)
        assert ok == bool(np.all(np.isfinite(u_ref)) and np.all(np.isfinite(c_ref)))
        assert np.array_equal(u, u_ref) and np.array_equal(c_next, c_ref), k
        c = c_next


#: A gain change per controller, as the node's set_parameters applies it.
NEW_GAINS = {"adaptive": {"k1": [3.0, 2.5]}, "conventional": {"k2": [4.0, 3.0]}, "lqr": {"r": [0.5, 0.5]},
             "lqr_i": {"r": [0.5, 0.5], "integrator_limit_v": 2.0}}


@pytest.mark.parametrize("controller", ["adaptive", "conventional", "lqr", "lqr_i"])
def test_the_nodes_bound_step_equals_guarded_step(controller):
    """BoundStep (the controller node's step: kernel arguments looked up once, results in its
    own buffers) gives what guarded_step gives, bit for bit, before and after a gain change
    and its rebind; without the rebind it would still step with the old gains."""
    ctrl = _scenario(controller).controller
    step = BoundStep(ctrl, 1e-3)
    rng = np.random.default_rng(4)
    c = ctrl.initial_state()
    x0 = np.array([0.1, -0.2, 0.05, 0.3])
    ref0 = RefSample(np.array([0.2, 0.1]), np.array([0.05, -0.1]), np.zeros(2))
    for k in range(200):
        if k == 100:
            before = step(0.1, x0, ref0, c)[0].copy()
            ctrl.set_gains(**NEW_GAINS[controller])
            assert np.array_equal(step(0.1, x0, ref0, c)[0], before)  # still bound to the old gains
            step.rebind()
            after = step(0.1, x0, ref0, c)[0]
            assert not np.array_equal(after, before)
            assert np.array_equal(after, guarded_step(ctrl, 0.1, x0, ref0, c, 1e-3)[0])
        x = rng.normal(0.0, 0.3, 4)
        ref = RefSample(*(rng.normal(0.0, 0.2, 2) for _ in range(3)))
        u, c_next, ok = step(k * 1e-3, x, ref, c)
        u_ref, c_ref, ok_ref = guarded_step(ctrl, k * 1e-3, x, ref, c, 1e-3)
        assert ok == ok_ref and np.array_equal(u, u_ref) and np.array_equal(c_next, c_ref), k
        c = c_next.copy()
    with pytest.raises(ValueError, match="copy of the previous c_next"):
        step(0.0, x0, ref0, step(0.0, x0, ref0, c)[1])
    u, c_next, ok = step(0.0, np.array([np.nan, 0.0, 0.0, 0.0]), ref0, c)
    assert not ok and np.array_equal(u, np.zeros(2)) and c_next is c


@pytest.mark.parametrize(("controller", "omega", "duration"), [("adaptive", "[-1.0,-1.0]", 1.5), ("lqr", "[-1.0,-1.0]", 1.0),
                                                               ("lqr", "[1.0,1.0]", 1.0)])
def test_compiled_rk45_equals_scipy(monkeypatch, controller, omega, duration):
    """heli_2dof.sim.closed_loop.rk45_segment against scipy's RK45 on the same ODE: the same steps,
    so the trajectories agree to rounding (scipy's BLAS dot products sum in another order)."""
    from heli_2dof.sim.loop import run_continuous

    paper = load_config(ROOT / "config" / "paper.yaml")
    cfg = apply_overrides(paper, [f"plant_sim.omega={omega}", f"plant_sim.duration_s={duration}",
                                  "fault_injector.faults.paper_bias.start_s=0.5"])
    fast = run_continuous(build_scenario(cfg, controller, mode="continuous"))
    monkeypatch.setattr(compiled_loop, "supports_continuous", lambda s: False)
    slow = run_continuous(build_scenario(cfg, controller, mode="continuous"))
    assert (fast.status, fast.message) == (slow.status, slow.message)
    assert np.array_equal(fast.t, slow.t)
    assert np.max(np.abs(fast.x - slow.x)) <= 1e-9
    assert np.max(np.abs(fast.c - slow.c)) <= 1e-9 if fast.c.size else True


def test_the_kernel_cache_is_keyed_by_the_core_sources(tmp_path):
    """numba checks a cache entry against the defining file's mtime only, not against kernels
    inlined from other files: the cache directory is per version of the core's sources."""
    import shutil

    from heli_common import jit

    root = Path(jit.__file__).resolve().parents[1]
    for pkg in jit.CORE_PACKAGES:
        shutil.copytree(root / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    first = jit.source_digest(tmp_path)
    assert jit.source_digest(tmp_path) == first == jit.source_digest(root)
    kernels = tmp_path / "heli_controller" / "kernels.py"
    kernels.write_text(kernels.read_text() + "\n# an edit\n")
    assert jit.source_digest(tmp_path) != first
    if not os.environ.get("NUMBA_CACHE_DIR"):
        import numba

        assert numba.config.CACHE_DIR == str(jit.cache_dir()) and jit.cache_dir().name == first


@pytest.mark.parametrize("controller", ["adaptive", "conventional", "lqr", "lqr_i"])
@pytest.mark.parametrize("shared_kappa", [False, True])
def test_one_sample_diagnostics_equal_the_rows(controller, shared_kappa):
    """diagnostic_values (the controller node's /heli/controller_state, one sample) equals a
    row of diagnostics_rows (heli sim's record of the same signals), bit for bit."""
    from heli_controller.base import diagnostic_names, diagnostic_values

    if shared_kappa and controller not in ("adaptive", "conventional"):
        pytest.skip("the Nussbaum option is the adaptive laws'")
    ctrl = _scenario(controller, ["adaptive_controller.nussbaum_per_axis=false"] if shared_kappa else []).controller
    rng = np.random.default_rng(5)
    n = 50
    x = rng.normal(0.0, 0.3, (n, 4))
    ref = RefSample(*(rng.normal(0.0, 0.2, (n, 2)) for _ in range(3)))
    c = rng.normal(0.0, 0.5, (n, ctrl.n_states))
    names, rows = ctrl.diagnostics_rows(0.0, x, ref, c)
    assert tuple(names) == diagnostic_names(ctrl) and rows.shape == (n, len(names))
    assert ("kappa" in names) == shared_kappa or controller not in ("adaptive", "conventional")
    for k in range(n):
        one = diagnostic_values(ctrl, x[k], RefSample(ref.yd[k], ref.yd_dot[k], ref.yd_ddot[k]), c[k])
        assert np.array_equal(one, rows[k]), k
        assert list(ctrl.diagnostics(0.0, x[k], RefSample(ref.yd[k], ref.yd_dot[k], ref.yd_ddot[k]), c[k]).values()) \
            == rows[k].tolist()


def test_a_record_is_read_in_place_by_name_and_a_short_vector_is_refused():
    """``record_of`` reads what numpy's view of the same entries holds, writes go to the vector,
    and a record that would reach past the vector's end raises instead of reading beyond it."""
    import numba

    from heli_common.jit import record_of
    from heli_reference.kernels import HEADER, N_HEADER, SINE_PARAMS

    @numba.njit
    def read(R):
        head, q = record_of(R, 0, HEADER), record_of(R, N_HEADER, SINE_PARAMS)
        return head.kind, head.amplitude[1], head.offset[0], q.w[0], q.phase[1]

    @numba.njit
    def write(R, value):
        record_of(R, N_HEADER, SINE_PARAMS).phase[1] = value

    R = np.arange(1.0, N_HEADER + 5.0)
    head, q = R[:N_HEADER].view(HEADER)[0], R[N_HEADER:].view(SINE_PARAMS)[0]
    assert read(R) == (head["kind"], head["amplitude"][1], head["offset"][0], q["w"][0], q["phase"][1])
    write(R, -7.5)
    assert R[-1] == -7.5
    with pytest.raises(IndexError, match="shorter than its record"):
        read(R[:-1].copy())


def test_the_plant_and_the_rbf_compile_each_kernel_once(tmp_path):
    """Each inner kernel gets one signature: an argument of another numba type (a read-only
    view such as ``np.broadcast_to``'s, a literal) would compile it, and all it calls, once
    more at every cold start.  A kernel loaded from the cache registers no inner signatures,
    so this compiles into an empty cache, in a process of its own."""
    import subprocess
    import sys

    probe = (
        "import numpy as np\n"
        "from heli_controller import kernels as ck\n"
        "from heli_sim import kernels as pk\n"
        "from heli_sim.dynamics import Uncertainty\n"
        "from heli_sim.params import PAPER\n"
        "from heli_sim.plant import Plant\n"
        "plant = Plant(PAPER, Uncertainty())\n"
        "plant.advance(np.zeros(4), np.zeros(2), 0.0, 1e-3, 1)\n"
        "plant.advance(np.zeros((3, 4)), np.zeros(2), 0.0, 1e-3, 1)\n"
        "n = 3\n"
        "ck._rbf(n, np.ones((n, 10)), np.ones((n, 2)), np.zeros(4), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,\n"
        "        np.empty(n), np.empty(20), np.empty(n))\n"
        "from heli_sim import dynamics\n"
        "fixed = np.zeros(4)\n"
        "fixed.flags.writeable = False\n"
        "for x in (fixed, np.zeros((2, 4))):\n"
        "    dynamics.derivative(x, np.zeros(2), PAPER)\n"
        "    dynamics.F(x, PAPER)\n"
        "    dynamics.inertias(x[..., 0], PAPER)\n"
        "print(*(len(k.signatures) for k in (pk.advance_into, ck._sum, pk.derivative_rows, pk.drift_rows,\n"
        "                                   pk.inertias_rows)))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1"] * 5
