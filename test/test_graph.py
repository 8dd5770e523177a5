"""The node graph over real DDS (loopback, private domain): `heli run` end to end."""

import subprocess
import sys

import numpy as np
import pytest

from heli_2dof.analysis.metrics import load_run
from test.helpers import PAPER, ROOT, lockstep_and_sim

#: Every test here simulates long runs or starts ROS 2 processes (`pytest -m "not slow"` leaves them out).
pytestmark = [pytest.mark.slow, pytest.mark.graph]


def heli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def _positions(bag):
    r = load_run(bag)
    return r.t, np.column_stack([r.theta, r.psi])


@pytest.mark.parametrize(("controller", "rate", "duration"), [("lqr", "1000", "2.0"), ("adaptive", "10000", "0.1")])
def test_lockstep_equals_sampled_sim(tmp_path, controller, rate, duration):
    common = ["--config", PAPER, "--controller", controller, "--rate", rate, "--duration", duration]
    r = heli("run", *common, "--lockstep", "--bag", str(tmp_path / "graph"))
    assert r.returncode == 0, r.stdout + r.stderr
    s = heli("sim", *common, "--mode", "sampled", "--bag", str(tmp_path / "sim"))
    assert s.returncode == 0, s.stdout + s.stderr
    tg, pg = _positions(tmp_path / "graph")
    ts, ps = _positions(tmp_path / "sim")
    assert len(tg) == len(ts) == round(float(duration) * float(rate))
    assert np.array_equal(tg, ts)
    assert np.max(np.abs(pg - ps)) <= 1e-12


def test_lockstep_with_the_recorder_composed_in_the_loop_records_each_sample_once(tmp_path):
    """``--compose all``: the recorder shares the loop's process and thread.  The lockstep
    chain runs at thousands of samples per second there, and each sample must reach the bag
    exactly once (through DDS, the recorder's readers overflowed and the run failed with
    hundreds of samples missing; its DDS copies drained at close would be duplicates)."""
    from heli_bag.info import bag_info

    common = ["--config", PAPER, "--controller", "lqr", "--rate", "1000", "--duration", "5.0"]
    r = heli("run", *common, "--lockstep", "--compose", "all", "--bag", str(tmp_path / "graph"))
    assert r.returncode == 0, r.stdout + r.stderr
    counts = {t["name"]: int(t["count"]) for t in bag_info(tmp_path / "graph", verify=True)["topics"]}
    for topic in ("/clock", "/heli/joint_states", "/heli/voltage_cmd", "/heli/voltage_applied",
                  "/heli/controller_state"):
        assert counts[topic] == 5000, (topic, counts)
    # and the reference node's preview of the sample after the last step (docs/nodes.md)
    assert counts["/heli/reference"] == 5001, counts
    s = heli("sim", *common, "--mode", "sampled", "--bag", str(tmp_path / "sim"))
    assert s.returncode == 0, s.stdout + s.stderr
    tg, pg = _positions(tmp_path / "graph")
    ts, ps = _positions(tmp_path / "sim")
    assert np.array_equal(tg, ts) and np.max(np.abs(pg - ps)) <= 1e-12


def test_realtime_500hz_tracks_within_2x_of_lockstep(tmp_path):
    """The lockstep run is `heli sim --mode sampled`'s to the last bit (the tests above), so the
    reference tracking is that of heli sim: only the real-time run goes through the graph."""
    common = ["--config", PAPER, "--controller", "lqr", "--rate", "500", "--duration", "6.0"]
    lock = heli("sim", *common, "--mode", "sampled", "--bag", str(tmp_path / "lock"))
    real = heli("run", *common, "--realtime", "--bag", str(tmp_path / "real"))
    assert lock.returncode == 0 and real.returncode == 0, lock.stderr + real.stderr
    def rms(bag):
        r = load_run(bag)
        e = np.rad2deg(r.error[r.t >= 1.0])
        return np.sqrt(np.nanmean(e**2, axis=0))
    rl, rr = rms(tmp_path / "lock"), rms(tmp_path / "real")
    assert np.all(rr <= 2.0 * rl), (rl, rr)


def test_default_config_is_the_sampled_data_design_and_runs_in_lockstep(tmp_path):
    """`heli run` without --config loads config/realtime.yaml: the adaptive controller with
    per-axis Nussbaum gains at 1 kHz, bit-identical to `heli sim --mode sampled` on that file."""
    common = ["--controller", "adaptive", "--duration", "0.3"]
    r = heli("run", *common, "--lockstep", "--bag", str(tmp_path / "graph"))
    assert r.returncode == 0, r.stdout + r.stderr
    realtime = str(ROOT / "config" / "realtime.yaml")
    s = heli("sim", "--config", realtime, *common, "--mode", "sampled", "--bag", str(tmp_path / "sim"))
    assert s.returncode == 0, s.stdout + s.stderr
    graph, sim = load_run(tmp_path / "graph"), load_run(tmp_path / "sim")
    assert len(graph.t) == len(sim.t) == 300  # 1 kHz: control_rate_hz of realtime.yaml
    assert np.max(np.abs(np.column_stack([graph.theta, graph.psi]) - np.column_stack([sim.theta, sim.psi]))) <= 1e-12
    assert {"kappa_pitch", "kappa_yaw"} <= set(graph.controller_state)
    assert np.array_equal(graph.controller_state["kappa_yaw"], sim.controller_state["kappa_yaw"])


def test_rig_config_lockstep_equals_sampled_sim(tmp_path):
    """config/quanser.yaml through the node graph: the plant node's rate estimator and stops
    and the controller node's bounded-input design give `heli sim`'s run bit for bit."""
    quanser = str(ROOT / "config" / "quanser.yaml")
    common = ["--config", quanser, "--controller", "adaptive", "--rate", "1000", "--duration", "0.5"]
    graph, sim, _, _ = lockstep_and_sim(tmp_path, common)
    assert len(graph.t) == len(sim.t) == 500
    for f in ("theta", "psi", "theta_dot", "psi_dot", "u"):
        assert np.array_equal(getattr(graph, f), getattr(sim, f)), f
    assert np.any(sim.theta_dot != 0.0) and np.all(np.abs(sim.u) <= [24.0, 15.0])


def _loop_messages(bag) -> dict[str, list]:
    """Every per-sample message of the loop's topics, decoded (floats by their bits), by topic."""
    from heli_2dof.contract import topics as tp
    from heli_2dof.ros.launcher import PER_STEP_TOPICS
    from heli_bag import BagReader
    from tools.compare_bags import canonical

    with BagReader(bag) as reader:
        topics = sorted(reader.topics)
        out = {t: [(stamp, canonical(msg)) for _t, stamp, msg in reader.messages(t)] for t in PER_STEP_TOPICS["lockstep"]}
    assert set(PER_STEP_TOPICS["lockstep"]) | {tp.DIAGNOSTICS, tp.FAULT_STATE} <= set(topics), topics
    return out


def test_two_namespaced_graphs_on_one_domain_give_the_bags_of_one_graph_alone(tmp_path):
    """Two lockstep runs at once on the same domain, under /rig1 and /rig2, and one alone in
    the root namespace: every loop topic of the three bags holds the same messages, under the
    contract's names (absolute topics made two graphs on one domain see each other's samples)."""
    import os

    common = ["run", "--lockstep", "--config", PAPER, "--controller", "lqr", "--rate", "500", "--duration", "1.0",
              "--domain-id", os.environ["ROS_DOMAIN_ID"]]
    alone = heli(*common, "--bag", str(tmp_path / "alone"))
    assert alone.returncode == 0, alone.stdout + alone.stderr
    procs = {ns: subprocess.Popen([sys.executable, "-m", "heli_2dof.cli.main", *common, "--namespace", ns,
                                   "--bag", str(tmp_path / ns)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, cwd=ROOT) for ns in ("rig1", "rig2")}
    outs = {ns: p.communicate(timeout=600)[0] for ns, p in procs.items()}
    assert all(p.returncode == 0 for p in procs.values()), outs
    reference = _loop_messages(tmp_path / "alone")
    assert all(len(v) >= 500 for v in reference.values()), {k: len(v) for k, v in reference.items()}
    for ns in ("rig1", "rig2"):
        got = _loop_messages(tmp_path / ns)
        for topic, msgs in reference.items():
            assert got[topic] == msgs, (ns, topic, len(got[topic]), len(msgs))
        run, base = load_run(tmp_path / ns), load_run(tmp_path / "alone")  # heli analyze reads it as a plain run
        assert np.array_equal(run.t, base.t) and np.array_equal(run.theta, base.theta) and run.status == base.status
    from heli_bag.info import bag_info

    assert bag_info(tmp_path / "rig1", verify=False)["custom_data"]["namespace"] == "/rig1"
