"""heli_bag.columns: reading a bag's messages as numpy columns equals decoding every one.

Checked on a bag of ``heli sim`` (written in bulk by write_rows), on a hand-written bag with
every layout the fast path must split or hand back (other name lists, missing and extra
fields, references without or with two points, foreign stamps, messages written one at a
time between bulk rows, several chunks), and on bags it must refuse (lz4 chunks, a damaged
message index), where ``read_signals`` falls back to decoding message by message.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.analysis import bagdata
from heli_2dof.analysis.metrics import load_run, metrics
from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as T
from heli_bag import BagReader, BagWriter
from heli_bag.columns import layout

ROOT = Path(__file__).resolve().parent.parent
TOPICS = (T.JOINT_STATES, T.REFERENCE, T.VOLTAGE_CMD, T.VOLTAGE_APPLIED, T.CONTROLLER_STATE, T.FAULT_STATE,
          T.DIAGNOSTICS)


def _slow(path) -> bagdata.BagSignals:
    """read_signals with the column path switched off: every message decoded with rclpy."""
    original = BagReader.columns
    BagReader.columns = lambda self, topics, whole=(), progress=None: None
    try:
        return bagdata.read_signals(path, TOPICS)
    finally:
        BagReader.columns = original


def _assert_same(a: bagdata.BagSignals, b: bagdata.BagSignals) -> None:
    for name in ("states", "references", "commands", "applied"):
        sa, sb = getattr(a, name), getattr(b, name)
        assert sa.rows.shape == sb.rows.shape, name
        assert np.array_equal(sa.stamps, sb.stamps), name
        assert np.array_equal(sa.rows, sb.rows, equal_nan=True), name
        assert np.array_equal(sa.exact, sb.exact), name
    assert list(a.controller_state) == list(b.controller_state)
    for key in a.controller_state:
        assert a.controller_state[key] == b.controller_state[key], key
    assert a.fault_events == b.fault_events
    assert (a.run_status is None) == (b.run_status is None)
    if a.run_status is not None:
        assert a.run_status_values() == b.run_status_values()


def _columns_used(path) -> dict:
    with BagReader(path) as bag:
        cols = bag.columns([t for t in TOPICS if t in bag.topics])
    assert cols is not None, "the column path refused the bag"
    return cols


def test_a_sampled_run_reads_the_same_through_columns(tmp_path):
    from heli_2dof.sim.config import load_config
    from heli_2dof.sim.runs import simulate_to_bag

    cfg = load_config(ROOT / "config" / "realtime.yaml")
    _, am = simulate_to_bag(cfg, "adaptive", mode="sampled", bag=tmp_path / "run", duration_s=1.5)
    cols = _columns_used(tmp_path / "run")
    assert all(len(c.groups) == 1 and not c.others for t, c in cols.items()
               if t in bagdata.COLUMN_TOPICS), "one layout per per-sample topic"
    fast, slow = bagdata.read_signals(tmp_path / "run", TOPICS), _slow(tmp_path / "run")
    _assert_same(fast, slow)
    assert fast.states.rows.shape == (1500, 4)  # 1.5 s at 1 kHz
    assert metrics(load_run(tmp_path / "run")) == am


def _odd_bag(path: Path, chunk_size: int = 1 << 12, compression: str = "zstd") -> Path:
    """Per-sample topics with every kind of layout, some written one message at a time."""
    js = m.joint_state
    with BagWriter(path, compression=compression, chunk_size=chunk_size) as w:
        for topic in TOPICS:
            w.add_topic(topic, T.TYPES[topic])
        ns = np.arange(200, dtype=np.int64) * 1_000_000
        rows = np.column_stack([np.sin(ns * 1e-9), np.cos(ns * 1e-9), ns * 1e-12, -ns * 1e-12])
        tpl = w.template(T.JOINT_STATES, lambda t, v: js(t, v[:2], v[2:]), 4)
        w.write_rows([T.JOINT_STATES], [tpl], ns[:100], [rows[:100]])
        odd = [js(5, [1.0], [2.0, 3.0]),  # one position
               js(6, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]),  # three joints
               js(7, [], []),  # empty
               m.joint_state(-3_000_000_000, [np.nan, np.inf], [-0.0, 1e300]),  # foreign stamp and values
               ]
        odd[1].name = ["pitch", "yaw", "roll"]
        for i, msg in enumerate(odd):
            w.write(T.JOINT_STATES, msg, 150_000_000 + i)
        for k in range(100, 200):  # one at a time, between bulk chunks: the same layout as the bulk rows
            w.write(T.JOINT_STATES, js(int(ns[k]), rows[k, :2], rows[k, 2:]), int(ns[k]))
        for k in range(60):
            ref = m.reference(int(ns[k]), [0.1 * k, 0.2], [0.0, 0.1], [0.0, -0.1])
            if k == 10:
                ref.points = []
            if k == 11:
                ref.points = [ref.points[0], ref.points[0]]
            if k == 12:
                ref.points[0].accelerations = [1.0]
            w.write(T.REFERENCE, ref, int(ns[k]))
            w.write(T.VOLTAGE_CMD, m.voltage(int(ns[k]), [k, -k] if k != 20 else [1.0, 2.0, 3.0]), int(ns[k]))
            named = {"theta_hat": 0.5 * k, "kappa_p": -k} if k % 7 else {"theta_hat": 1.0 * k, "other": 2.0}
            w.write(T.CONTROLLER_STATE, m.named_values(int(ns[k]), named), int(ns[k]))
        for k in range(9):  # more layouts than groups: the rest decoded one by one
            names = {f"x{j}": float(j) for j in range(k + 1)}
            w.write(T.CONTROLLER_STATE, m.named_values(int(ns[100 + k]), names), int(ns[100 + k]))
        w.write(T.FAULT_STATE, m.fault_state(int(ns[50]), []), int(ns[50]))
    return path


def test_odd_layouts_read_the_same_through_columns(tmp_path):
    path = _odd_bag(tmp_path / "odd")
    cols = _columns_used(path)
    assert len(cols[T.JOINT_STATES].groups) > 1  # the odd messages are groups of their own
    assert cols[T.CONTROLLER_STATE].others  # past MAX_GROUPS: decoded message by message
    _assert_same(bagdata.read_signals(path, TOPICS), _slow(path))


def test_one_chunk_and_uncompressed_bags_read_the_same(tmp_path):
    for name, kwargs in (("one", {"chunk_size": 1 << 24}), ("raw", {"compression": "none"})):
        path = _odd_bag(tmp_path / name, **kwargs)
        _columns_used(path)
        _assert_same(bagdata.read_signals(path, TOPICS), _slow(path))


def test_lz4_bags_fall_back_to_decoding_each_message(tmp_path):
    path = _odd_bag(tmp_path / "lz4", compression="lz4")
    with BagReader(path) as bag:
        assert bag.columns(list(bag.topics)) is None
    _assert_same(bagdata.read_signals(path, TOPICS), _slow(path))


def test_a_damaged_message_index_is_not_trusted(tmp_path):
    """An index that points at the wrong bytes (or claims the wrong log times) is refused:
    the reader decodes message by message, which reads the records themselves."""
    path = _odd_bag(tmp_path / "bad")
    mcap = next(path.glob("*.mcap"))
    with BagReader(path) as bag:
        ci = bag._summary.chunk_indexes[0]  # noqa: SLF001
        start = min(ci.message_index_offsets.values())
    data = bytearray(mcap.read_bytes())
    # the first entry of the first message index: its log time (opcode u8, length u64, channel u16, size u32)
    at = start + 9 + 2 + 4
    data[at:at + 8] = struct.pack("<Q", struct.unpack_from("<Q", data, at)[0] + 1)
    mcap.write_bytes(bytes(data))
    with BagReader(path) as bag:
        assert bag.columns(list(bag.topics)) is None
    _assert_same(bagdata.read_signals(path, TOPICS), _slow(path))


def test_layout_of_a_joint_state():
    from rclpy.serialization import serialize_message

    from heli_bag.cdr import cdr_length_function

    msg = m.joint_state(1_500_000_007, [1.0, 2.0], [3.0, 4.0])
    data = serialize_message(msg)
    data = data[:cdr_length_function(T.TYPES[T.JOINT_STATES])(data)]
    lay = layout(T.TYPES[T.JOINT_STATES], data)
    sec, nsec = struct.unpack_from("<iI", data, lay.stamp[0])
    assert (sec, nsec) == (1, 500_000_007)
    off, n = lay.floats["velocity"]
    assert n == 2 and struct.unpack_from("<2d", data, off) == (3.0, 4.0)
    assert "effort" not in lay.floats  # an empty sequence has no column
    with pytest.raises(ValueError, match="not a complete"):
        layout(T.TYPES[T.JOINT_STATES], data[:-4])


@pytest.mark.parametrize(("config", "controller", "mode", "sets"), [
    ("realtime.yaml", "adaptive", "sampled", ["plant_sim.duration_s=6.0"]),  # the paper's bias from 5 s
    ("realtime.yaml", "lqr", "sampled", ["plant_sim.duration_s=0.5"]),
    ("paper.yaml", "adaptive", "sampled", ["plant_sim.control_rate_hz=1000.0"]),  # diverges after ~14 ms
    ("paper.yaml", "adaptive", "continuous", ["plant_sim.duration_s=0.3"]),
    ("quanser.yaml", "adaptive", "sampled", ["plant_sim.duration_s=1.0"]),
])
def test_what_the_writer_keeps_equals_reading_the_bag(tmp_path, config, controller, mode, sets):
    """heli sim's metrics come from what write_trajectory kept, not from reading the bag again:
    the two must be the same signals, Run and metrics."""
    from heli_2dof.analysis.metrics import RUN_TOPICS, run_from_signals
    from heli_2dof.sim.config import apply_overrides, load_config
    from heli_2dof.sim.record import write_trajectory
    from heli_2dof.sim.runs import simulate

    cfg = apply_overrides(load_config(ROOT / "config" / config), sets)
    scn, traj = simulate(cfg, controller, mode=mode)
    kept: list = []
    write_trajectory(traj, scn, tmp_path / "b", keep=kept)
    read = bagdata.read_signals(tmp_path / "b", RUN_TOPICS)
    _assert_same(kept[0], read)
    assert kept[0].topics == read.topics
    a, b = run_from_signals(kept[0]), load_run(tmp_path / "b")
    for name in ("stamp_ns", "t", "theta", "psi", "theta_dot", "psi_dot", "yd", "yd_dot", "u", "u_f"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert a.controller_state.keys() == b.controller_state.keys()
    for key in a.controller_state:
        assert np.array_equal(a.controller_state[key], b.controller_state[key], equal_nan=True), key
    assert (a.fault_onset_s, a.fault_end_s, a.fault_names, a.status) == (b.fault_onset_s, b.fault_end_s,
                                                                         b.fault_names, b.status)
    assert repr(metrics(a)) == repr(metrics(b))
