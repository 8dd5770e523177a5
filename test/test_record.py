"""Bags written by the closed loop are readable by independent readers (docs/design.md section 7)."""

import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from heli_2dof.contract import topics as tp
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.record import write_trajectory
from heli_2dof.sim.runs import simulate
from test.helpers import PAPER


@pytest.fixture(scope="module", params=["adaptive", "conventional", "lqr", "lqr_i"])
def bag(request, tmp_path_factory):
    # A short run across the fault onset, with a stuck fault too, so every topic is busy.
    cfg = apply_overrides(load_config(PAPER), [
        "fault_injector.faults.paper_bias.start_s=0.2",
        "fault_injector.faults.hold={type: stuck, actuators: [yaw], start_s: 0.3, end_s: 0.35}",
    ])
    scn, traj = simulate(cfg, request.param, mode="sampled", rate_hz=10000.0 if request.param in ("adaptive", "conventional") else 1000.0, duration_s=0.4)
    path = tmp_path_factory.mktemp("rec") / request.param
    write_trajectory(traj, scn, path)
    return path, len(traj.t)


@pytest.mark.slow
def test_rosbags_reads_every_message(bag):
    path, n = bag
    store = get_typestore(Stores.ROS2_JAZZY)
    counts = {}
    with Reader(path) as reader:
        assert {c.topic for c in reader.connections} == set(tp.TYPES)
        for conn, t_ns, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.msgtype == "sensor_msgs/msg/JointState":
                assert all(math.isfinite(v) for v in list(msg.position) + list(msg.velocity) + list(msg.effort))
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t_ns
    for topic in (tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED, tp.CONTROLLER_STATE, tp.CLOCK):
        assert counts[topic] == n
    assert counts[tp.FAULT_STATE] >= 4 and counts[tp.DIAGNOSTICS] == 1


def test_mcap_ros2_decodes_every_message(bag):
    path, n = bag
    with open(path / f"{path.name}_0.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        seen = 0
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            seen += 1
    assert seen >= 6 * n


def test_fault_state_rows_are_the_samples_of_the_per_sample_rule():
    """write_trajectory picks the /heli/fault_state samples in bulk (it called
    FaultSet.active 60 000 times for a 60 s run): the first sample, every period after the
    last one written, and each change of the set of active faults."""
    from heli_2dof.sim.record import fault_state_rows
    from heli_faults.faults import FaultSet, LossOfEffectiveness

    rng = np.random.default_rng(3)
    for trial in range(200):
        h = float(rng.choice([1e-3, 2e-3, 1e-4]))
        n = int(rng.integers(1, 3000))
        t = np.arange(n) * h
        t_ns = np.round(t * 1e9).astype(np.int64)
        faults = []
        for i in range(int(rng.integers(1, 4))):
            start = float(t[rng.integers(0, n)]) if rng.random() < 0.5 else float(rng.uniform(-0.1, n * h))
            end = None if rng.random() < 0.5 else start + float(rng.uniform(0.0, n * h))
            faults.append(LossOfEffectiveness(f"f{i}", rho=[0.5, 1.0], start_s=start, end_s=end))
        fs = FaultSet(faults)
        period = int(rng.choice([100_000_000, 1_000_000, 3_000_000]))
        want, due, last = [], 0, None
        for k in range(n):
            active = tuple(fs.active(t[k]))
            if int(t_ns[k]) >= due or active != last:
                want.append(k)
                due, last = int(t_ns[k]) + period, active
        assert fault_state_rows(fs, t, t_ns, period) == want, trial
