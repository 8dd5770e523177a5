"""The live view (``heli run --live``, the ``live_view`` node) and the shipped Foxglove layout.

A client of the Foxglove WebSocket protocol (``websockets``; the subprotocol is negotiated,
the frames are read as the protocol defines them) connects to a lockstep run, checks the
advertised channels against the bag's schemas, decodes every subscribed topic with rosbags
(an independent CDR decoder) and compares the joint states with the bag's.  A second client
subscribes and never reads: the run's bag is that of a run without ``--live``.
"""

from __future__ import annotations

import base64
import json
import os
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from heli_2dof.contract import topics as tp
from heli_2dof.ros.launcher import PER_STEP_TOPICS
from heli_2dof.contract.live import check_bind, is_loopback
from heli_2dof.contract.params import LIVE_TOPICS
from heli_common.errors import ConfigError
from test.helpers import ROOT

pytestmark = pytest.mark.graph  # starts node processes that talk over DDS: `make test-graph`

LAYOUT = ROOT / "config" / "foxglove" / "heli_2dof.json"
#: The subprotocols a client offers: the Foxglove WebSocket protocol's names, the SDK's first.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01
CONNECT_TIMEOUT_S = 300.0  # the graph's start-up on a loaded machine; a safety net only
RUN_TIMEOUT_S = 600.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def domain() -> list[str]:
    return ["--domain-id", os.environ["ROS_DOMAIN_ID"]]


def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def bag_messages(bag: Path) -> tuple[dict[str, tuple[str, str]], list[tuple[str, int, bytes]]]:
    """``({topic: (schema name, schema text)}, [(topic, log time, CDR)])`` of a bag, in order."""
    from mcap.reader import make_reader

    schemas: dict[str, tuple[str, str]] = {}
    out = []
    (path,) = sorted(bag.glob("*.mcap"))
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            schemas[channel.topic] = (schema.name, schema.data.decode())
            out.append((channel.topic, message.log_time, bytes(message.data)))
    return schemas, out


def joint_states(store, items) -> list[tuple[int, tuple[float, ...], tuple[float, ...]]]:
    """``(stamp ns, position, velocity)`` of each ``(topic, log time, CDR)`` of /heli/joint_states."""
    out = []
    for topic, _t, data in items:
        if topic == tp.JOINT_STATES:
            msg = store.deserialize_cdr(data, tp.TYPES[tp.JOINT_STATES])
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            out.append((stamp, tuple(msg.position), tuple(msg.velocity)))
    return out


def connect(port: int, proc: subprocess.Popen, log: Path):
    """A websockets client connected to the live view, retried until it listens."""
    from websockets.exceptions import InvalidHandshake, InvalidMessage
    from websockets.sync.client import connect as ws_connect

    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while True:
        try:
            return ws_connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, proxy=None, max_size=None,
                              open_timeout=10)
        except (OSError, InvalidHandshake, InvalidMessage) as exc:  # not listening yet, or a connection cut
            last = exc
        assert proc.poll() is None, f"{last!r}: " + log.read_text(errors="replace")[-3000:]
        assert time.monotonic() < deadline, f"the live view never listened: {last!r}"
        time.sleep(0.2)


def raw_subscriber(port: int, proc: subprocess.Popen, log: Path) -> tuple[socket.socket, int]:
    """A client that completes the handshake, subscribes to every advertised channel and then
    never reads again (its receive buffer as small as the kernel allows): ``(socket, channels)``."""
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while True:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            s.connect(("127.0.0.1", port))
            break
        except OSError:
            s.close()
        assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
        assert time.monotonic() < deadline, "the live view never listened"
        time.sleep(0.2)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n").encode())
    buf = b""
    channels: list[int] = []
    s.settimeout(60)
    while not channels:  # the response, serverInfo, advertise (unmasked server frames)
        buf += s.recv(65536)
        if b"\r\n\r\n" in buf and buf.startswith(b"HTTP/1.1 101"):
            body = buf.split(b"\r\n\r\n", 1)[1]
            for text in _text_frames(body):
                msg = json.loads(text)
                if msg.get("op") == "advertise":
                    channels = [c["id"] for c in msg["channels"]]
        else:
            assert not buf.startswith(b"HTTP/1.1 4"), buf[:200]
    s.sendall(_masked_text(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": c} for i, c in enumerate(channels)]})))
    return s, len(channels)


def _text_frames(data: bytes):
    """The complete text frames at the start of ``data`` (server frames are not masked)."""
    i = 0
    while i + 2 <= len(data):
        opcode, n = data[i] & 0x0F, data[i + 1] & 0x7F
        head = 2
        if n == 126:
            n, head = struct.unpack_from(">H", data, i + 2)[0], 4
        elif n == 127:
            n, head = struct.unpack_from(">Q", data, i + 2)[0], 10
        if i + head + n > len(data):
            return
        if opcode == 0x1:
            yield data[i + head:i + head + n].decode()
        i += head + n


def _masked_text(text: str) -> bytes:
    data, mask = text.encode(), os.urandom(4)
    n = len(data)
    head = bytes([0x81, 0x80 | n]) if n < 126 else bytes([0x81, 0x80 | 126]) + struct.pack(">H", n)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data))


def wait_run(proc: subprocess.Popen, log: Path) -> str:
    proc.wait(timeout=RUN_TIMEOUT_S)
    text = log.read_text(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    return text


# --------------------------------------------------------------------------- the layout
def layout_topics(layout: dict) -> tuple[set[str], set[str]]:
    """(topics the panels and scripts read, topics the layout's user scripts publish)."""
    read: set[str] = set()
    for config in layout["configById"].values():
        values = [p["value"] for p in config.get("paths", [])]
        values += [config[k] for k in ("topicPath", "topicToRender") if config.get(k)]
        for value in values:
            read.add(re.match(r"^(/[A-Za-z0-9_/]+)", value).group(1))
    published: set[str] = set()
    for script in layout.get("userNodes", {}).values():
        source = script["sourceCode"]
        read.update(json.loads(re.search(r"export const inputs = (\[.*?\]);", source).group(1)))
        published.add(re.search(r'export const output = "([^"]+)";', source).group(1))
    return read, published


def _leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert set(node) >= {"first", "second", "direction"}, node
    assert node["direction"] in ("row", "column")
    return _leaves(node["first"]) + _leaves(node["second"])


def test_the_layout_is_foxglove_layout_json_naming_only_served_topics():
    """The shipped layout: the keys of a layout exported by Foxglove's "Export layout", every
    panel of the tree configured (and every configured panel in the tree), panel types the app
    has, and every topic a panel reads is one the live view serves and the bag records, or the
    output of one of the layout's own user scripts (which read served topics only)."""
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    assert set(layout) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}
    leaves = _leaves(layout["layout"])
    assert sorted(leaves) == sorted(layout["configById"])
    known = {"Plot", "StateTransitions", "RawMessages", "DiagnosticSummary", "DiagnosticStatusPanel", "Parameters"}
    assert {panel.split("!", 1)[0] for panel in leaves} <= known
    read, published = layout_topics(layout)
    assert all(t.startswith("/studio_script/") for t in published), published
    assert read - published <= set(LIVE_TOPICS), read - published - set(LIVE_TOPICS)
    assert set(LIVE_TOPICS) - {tp.DIAGNOSTICS} <= read | {tp.DIAGNOSTICS}
    for script in layout["userNodes"].values():
        inputs = json.loads(re.search(r"export const inputs = (\[.*?\]);", script["sourceCode"]).group(1))
        assert set(inputs) <= set(LIVE_TOPICS), inputs
    for t in read - published:  # recorded by the recorder as well (the layout opens a bag)
        assert t in tp.TYPES


def test_layout_topic_check_fails_on_an_unknown_topic():
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    layout["configById"]["Plot!pitch"]["paths"][0]["value"] = "/heli/joint_state.position[0]"
    read, published = layout_topics(layout)
    assert "/heli/joint_state" in read - published - set(LIVE_TOPICS)


# --------------------------------------------------------------------------- binding
@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost", " 127.0.0.1 "])
def test_loopback_addresses_are_accepted(host):
    assert is_loopback(host)
    assert check_bind(host, False) == host.strip()


@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.1", "::", "2001:db8::1"])
def test_other_addresses_need_allow_remote(host):
    assert not is_loopback(host)
    with pytest.raises(ConfigError, match="not a loopback address.*allow_remote"):
        check_bind(host, False)
    assert check_bind(host, True) == host


def test_a_name_that_is_no_address_is_refused():
    with pytest.raises(ConfigError, match="expected an IP address or localhost, got 'example.com'"):
        check_bind("example.com", True)


@pytest.mark.slow
def test_heli_run_refuses_a_live_host_off_loopback_before_any_process_starts(tmp_path):
    bag = tmp_path / "bag"
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "run", "--lockstep", "--duration", "1", "--bag",
                        str(bag), "--live", "0", "--live-host", "0.0.0.0", *domain()],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        "heli run: error: --live-host: '0.0.0.0' is not a loopback address (127.0.0.0/8, ::1, localhost); serving "
        "the live view there exposes the run to anyone who reaches the port (docs/security.md, \"The live view\"): "
        "it needs --live-allow-remote"]
    assert not bag.exists()


@pytest.mark.slow
def test_the_node_refuses_a_host_off_loopback_with_one_line():
    r = subprocess.run([sys.executable, "-c", "from heli_2dof.ros.entry import live_view; live_view()",
                        "--ros-args", "-p", "host:=192.0.2.1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "live_view.host: '192.0.2.1' is not a loopback address" in r.stderr
    assert "Traceback" not in r.stderr


def test_thinning_forwards_the_first_sample_of_each_interval_of_the_grid_and_no_substitute():
    """1 kHz samples, forward_hz 200 (5 ms): samples 0, 5, 10, ... are forwarded; where sample 5
    never arrives (a live view behind under load), sample 6 is not forwarded in its place, so
    every topic forwards the same stamps.  Without the grid the first received is."""
    from heli_2dof.ros.nodes.live_view import first_of_interval

    ms = 1_000_000
    arrived = [t * ms for t in (0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11)]

    def forwarded(period_ns: int) -> list[int]:
        out, last = [], None
        for t in arrived:
            if first_of_interval(t, last, 5 * ms, period_ns):
                out.append(t // ms)
            last = t
        return out

    assert forwarded(1 * ms) == [0, 10]
    assert forwarded(0) == [0, 6, 10]


def test_idle_threads_puts_every_thread_in_the_idle_class_and_new_threads_inherit_it():
    code = """
import os, threading
from heli_2dof.ros.nodes.live_view import idle_threads
before = threading.Thread(target=threading.Event().wait, daemon=True)
before.start()
idle_threads()
after = threading.Thread(target=threading.Event().wait, daemon=True)
after.start()
tids = [int(t) for t in os.listdir("/proc/self/task")]
print(len(tids), sorted({os.sched_getscheduler(t) for t in tids}))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    count, policies = r.stdout.split(maxsplit=1)
    assert int(count) >= 3 and policies.strip() == f"[{os.SCHED_IDLE}]"


@pytest.mark.slow
def test_the_node_with_scheduling_idle_runs_every_thread_in_the_idle_class(tmp_path):
    """The node's own threads, the DDS middleware's and the Foxglove SDK's: all SCHED_IDLE
    once it serves; it stops on SIGINT as always."""
    import signal

    log = tmp_path / "live_view.log"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-c", "from heli_2dof.ros.entry import live_view; live_view()",
                                 "--ros-args", "-p", "scheduling:=idle", "-p", "port:=0"],
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        while "serving" not in log.read_text():
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)  # polls for the line, no budget: the node starts when it starts
        tids = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task")]
        assert len(tids) > 3
        assert {os.sched_getscheduler(t) for t in tids} == {os.SCHED_IDLE}
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=300) == 0, log.read_text()


def test_the_live_view_is_one_of_the_graphs_nodes_only_under_live():
    """A node named live_view beside a run without --live is a participant outside the graph
    (its /diagnostics writer could forge any status); under --live it is the graph's."""
    from heli_2dof.ros.trust import foreign, graph_nodes

    class Info:
        node_name, node_namespace = "live_view", "/"

    assert "live_view" not in graph_nodes("adaptive_controller")
    assert foreign([Info()], graph_nodes("adaptive_controller"), "/") == ["/live_view"]
    assert foreign([Info()], graph_nodes("adaptive_controller", live=True), "/") == []


# --------------------------------------------------------------------------- live runs
@pytest.mark.slow
@pytest.mark.parametrize("forward_hz", [0.0, 200.0], ids=["every sample", "thinned"])
def test_a_foxglove_client_gets_the_runs_topics_as_the_bag_has_them(heli_run, tmp_path, forward_hz):
    """Channels with the bag's schemas, every subscribed topic decoded by rosbags, and the
    joint states the client received are the bag's, in the bag's order, to the run's last
    sample: every one, or with ``forward_hz`` the first of each 1/forward_hz interval of the
    stamps.  No loss is silent: a live view that reports no sample missed and no client queue
    overflow delivered every such sample from the client's first on (the client subscribes
    while the graph starts).  A lockstep loop does not wait for the live view: one starved past
    the writers' queues misses samples, and says how many."""
    port, bag = free_port(), tmp_path / "bag"
    thin = ("--set", f"live_view.forward_hz={forward_hz}") if forward_hz else ()
    proc, log = heli_run("--lockstep", "--duration", "2", "--bag", str(bag), "--live", str(port), *thin, *domain())
    with connect(port, proc, log) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        channels: dict[int, dict] = {}
        while not channels:
            msg = json.loads(ws.recv(timeout=60))
            if msg["op"] == "serverInfo":  # watch, not steer: no parameters without --live-params
                assert not {"parameters", "parametersSubscribe", "clientPublish", "services"} & set(
                    msg["capabilities"]), msg
            if msg["op"] == "advertise":
                channels = {c["id"]: c for c in msg["channels"]}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": cid, "channelId": cid} for cid in channels]}))
        received: list[tuple[str, int, bytes]] = []
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                frame = ws.recv(timeout=RUN_TIMEOUT_S)
                if isinstance(frame, bytes):
                    assert frame[0] == OP_MESSAGE_DATA
                    sub, t = struct.unpack_from("<IQ", frame, 1)
                    received.append((channels[sub]["topic"], t, frame[13:]))
        except ConnectionClosed:
            pass  # the live view stops with the graph
    wait_run(proc, log)
    text = log.read_text()
    line = re.search(r"^live view: \d+ messages forwarded; (\d+) client queue overflow.*; (\d+) samples missed", text,
                     re.M)
    assert line, text[-2000:]
    reported = int(line[1]) + int(line[2])

    schemas, recorded = bag_messages(bag)
    assert sorted(c["topic"] for c in channels.values()) == sorted(LIVE_TOPICS)
    for c in channels.values():
        assert (c["encoding"], c["schemaEncoding"]) == ("cdr", "ros2msg")
        assert (c["schemaName"], c["schema"]) == schemas[c["topic"]], c["topic"]
    store = typestore()
    for topic in LIVE_TOPICS:
        mine = [(t, data) for name, t, data in received if name == topic]
        assert mine, f"nothing received on {topic}"
        for t, data in mine:
            msg = store.deserialize_cdr(data, tp.TYPES[topic])
            assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t  # log time = sample time
    live, recorded_states = joint_states(store, received), joint_states(store, recorded)
    assert live, "no joint state reached the client"
    index = {state: i for i, state in enumerate(recorded_states)}
    assert all(state in index for state in live), "a state that is not the bag's"
    at = [index[state] for state in live]  # every state is the bag's ...
    assert at == sorted(set(at)), "out of order or twice"  # ... once each, in the bag's order
    interval = int(round(1e9 / forward_hz)) if forward_hz else 1
    served = [i for i, (t, _, _) in enumerate(recorded_states)
              if i == 0 or t // interval != recorded_states[i - 1][0] // interval]
    assert at[-1] == served[-1]  # to the end of the run
    missing = len([i for i in served if i >= at[0]]) - len(live)
    assert missing == 0 or reported > 0, f"{missing} samples lost without a report: {line[0]}"
    if forward_hz:
        assert len(served) < len(recorded_states) / 2 and set(at) <= set(served)
        assert re.search(rf"; \d+ thinned out \(forward_hz {forward_hz:g}\)", line.string[line.start():]), text[-2000:]


@pytest.mark.slow
def test_a_client_that_never_reads_leaves_the_bag_as_without_live_and_its_drops_are_reported(heli_run, tmp_path):
    """Lockstep is deterministic: every per-sample topic of the bag (CDR and log times) of a run with
    a subscribed client that never reads equals that of the same run without ``--live``; the
    live view reports that the client's queue overflowed (its oldest messages were dropped).
    The run is long enough that what the live view forwards (some 7 MB) exceeds what the
    kernel's socket buffers can hold (tcp_wmem's 4 MB and the client's 4 kB), and the
    client's queue is the smallest allowed: the overflow does not depend on the machine's
    speed."""
    args = ("--lockstep", "--duration", "15", *domain())
    proc, log = heli_run(*args, "--bag", str(tmp_path / "plain"))
    wait_run(proc, log)
    port = free_port()
    proc, log = heli_run(*args, "--bag", str(tmp_path / "live"), "--live", str(port),
                         "--set", "live_view.message_backlog=16")
    s, n = raw_subscriber(port, proc, log)
    try:
        assert n == len(LIVE_TOPICS)
        text = wait_run(proc, log)
    finally:
        s.close()
    m = re.search(r"^live view: (\d+) messages forwarded; (\d+) client queue overflow\(s\) in (\d+) client\(s\)",
                  text, re.M)
    assert m, text[-2000:]
    assert int(m.group(2)) >= 1 and int(m.group(3)) == 1, m.group(0)
    _, plain = bag_messages(tmp_path / "plain")
    _, live = bag_messages(tmp_path / "live")

    def loop(items):  # each per-sample topic's messages in order (the statuses, /heli/fault_state
        # and /diagnostics, come at wall-time periods; messages of two topics with one stamp
        # may reach the recorder in either order)
        return {topic: [(t, data) for tpc, t, data in items if tpc == topic] for topic in PER_STEP_TOPICS["lockstep"]}

    assert sum(map(len, loop(live).values())) == sum(map(len, loop(plain).values())) > 5000
    assert loop(live) == loop(plain)


# --------------------------------------------------------------------------- the parameter panel
def _running(ws) -> dict:
    """The live view's serverInfo, once the loop runs: the client subscribes to the joint states
    and reads until the first one comes (the run's supervisor and recorder are listening then)."""
    info = None
    while True:
        frame = ws.recv(timeout=RUN_TIMEOUT_S)
        if isinstance(frame, bytes):
            assert info is not None and frame[0] == OP_MESSAGE_DATA
            return info
        msg = json.loads(frame)
        if msg["op"] == "serverInfo":
            info = msg
        elif msg["op"] == "advertise":
            (cid,) = [c["id"] for c in msg["channels"] if c["topic"] == tp.JOINT_STATES]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 0, "channelId": cid}]}))


def _request(ws, op: str, request_id: str, statuses: list[dict], **fields) -> list[dict]:
    """Send ``op`` and return the parameterValues that answers it (the statuses that came
    before it are appended to ``statuses``)."""
    ws.send(json.dumps({"op": op, "id": request_id, **fields}))
    while True:
        frame = ws.recv(timeout=RUN_TIMEOUT_S)
        if isinstance(frame, bytes):
            continue
        msg = json.loads(frame)
        if msg["op"] == "status":
            statuses.append(msg)
        elif msg["op"] == "parameterValues" and msg.get("id") == request_id:
            return msg["parameters"]


def _by_name(params: list[dict]) -> dict:
    return {p["name"]: p["value"] for p in params}


def _set_elsewhere(node: str, name: str, value) -> None:
    """``ros2 param set node name value``, with rclpy's parameter client in a context of its own."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        peer = rclpy.create_node("param_peer", context=context)
        client = AsyncParameterClient(peer, node)
        assert client.wait_for_services(timeout_sec=CONNECT_TIMEOUT_S)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(peer)
        for _ in range(3):  # a first call can be lost while the response path is still being matched
            future = client.set_parameters([Parameter(name, value=value)])
            executor.spin_until_future_complete(future, timeout_sec=30)
            if future.done():
                break
        assert future.done() and future.result().results[0].successful, future.result()
        peer.destroy_node()
    finally:
        rclpy.shutdown(context=context)


@pytest.mark.slow
def test_the_parameter_panel_gets_and_sets_the_graphs_parameters_through_the_nodes_validation(heli_run, tmp_path):
    """Over the Foxglove protocol: getParameters lists the controller's parameters with their
    values; setting k1 = [5, 5] changes it on the node (read back through the node's parameter
    service) and is the run's runtime parameter change; k1 = [-5, 5] is refused with the node's
    own reason (a status message), and k1 keeps its value."""
    port, bag = free_port(), tmp_path / "bag"
    # The run must outlast the requests, which a loaded machine slows more than the loop (the
    # live view runs at a lower priority): 90 s of samples.
    proc, log = heli_run("--lockstep", "--duration", "90", "--bag", str(bag), "--live", str(port), "--live-params",
                         *domain())
    statuses: list[dict] = []
    with connect(port, proc, log) as ws:
        info = _running(ws)
        assert "parameters" in info["capabilities"], info
        every = _by_name(_request(ws, "getParameters", "all", statuses, parameterNames=[]))
        assert every["/adaptive_controller.k1"] == [25.0, 25.0], sorted(every)
        assert every["/adaptive_controller.lambda"] == 0.1 and every["/adaptive_controller.law"] == "proposed"
        assert every["/plant_sim.mode"] == "lockstep" and every["/recorder.bag"] == str(bag)
        assert {name.split(".", 1)[0] for name in every} == {"/plant_sim", "/reference", "/fault_injector",
                                                              "/adaptive_controller", "/recorder"}
        got = _request(ws, "getParameters", "one", statuses, parameterNames=["/adaptive_controller.k1", "/nobody.x"])
        assert _by_name(got) == {"/adaptive_controller.k1": [25.0, 25.0]}

        ws.send(json.dumps({"op": "subscribeParameterUpdates", "parameterNames": ["/adaptive_controller.k2"]}))
        answer = _request(ws, "setParameters", "set", statuses,
                          parameters=[{"name": "/adaptive_controller.k1", "value": [5.0, 5.0]}])
        assert _by_name(answer) == {"/adaptive_controller.k1": [5.0, 5.0]}
        assert not statuses, statuses
        got = _request(ws, "getParameters", "after", statuses, parameterNames=["/adaptive_controller.k1"])
        assert _by_name(got) == {"/adaptive_controller.k1": [5.0, 5.0]}
        # a change from elsewhere (ros2 param set: here rclpy's parameter client) reaches a subscriber
        _set_elsewhere("adaptive_controller", "k2", [40.0, 40.0])
        while True:
            frame = ws.recv(timeout=RUN_TIMEOUT_S)
            if isinstance(frame, str) and json.loads(frame)["op"] == "parameterValues":
                assert _by_name(json.loads(frame)["parameters"]) == {"/adaptive_controller.k2": [40.0, 40.0]}
                assert "id" not in json.loads(frame)
                break

        answer = _request(ws, "setParameters", "bad", statuses,
                          parameters=[{"name": "/adaptive_controller.k1", "value": [-5.0, 5.0]}])
        assert _by_name(answer) == {"/adaptive_controller.k1": [5.0, 5.0]}
        (status,) = statuses
        assert status["level"] == 2, status  # error
        assert status["message"].startswith("/adaptive_controller.k1 not set: adaptive_controller.k1: expected"), status
        assert status["message"].endswith("got [-5.0, 5.0]"), status
        got = _request(ws, "getParameters", "kept", statuses, parameterNames=["/adaptive_controller.k1"])
        assert _by_name(got) == {"/adaptive_controller.k1": [5.0, 5.0]}

        # the live view's own parameters are not served, nor a node outside the run
        answer = _request(ws, "setParameters", "outside", statuses,
                          parameters=[{"name": "/live_view.port", "value": 1}, {"name": "/lqr_controller.k", "value": 1}])
        assert answer == [] and len(statuses) == 3, statuses
        assert all("not a parameter of the graph's nodes" in st["message"] for st in statuses[1:]), statuses
    proc.wait(timeout=RUN_TIMEOUT_S)
    out = log.read_text(errors="replace")
    assert "Traceback" not in out, out[-3000:]
    line = [ln for ln in out.splitlines() if ln.startswith("runtime parameter change: t=")]
    assert len(line) == 2 and line[0].endswith("adaptive_controller.k1 [25.0, 25.0] -> [5.0, 5.0]"), out[-3000:]
    assert line[1].endswith("adaptive_controller.k2 [45.0, 45.0] -> [40.0, 40.0]"), out[-3000:]
    assert "heli run: completed with 2 runtime parameter change(s): t=" in out, out[-3000:]
    assert re.search(r"live view: .*; 1 parameter change\(s\) set, 3 refused", out), out[-3000:]


@pytest.mark.slow
def test_under_frozen_params_a_set_from_the_parameter_panel_is_refused_and_the_run_names_it(heli_run, tmp_path):
    """``--frozen-params``: the node refuses the panel's set with its reason, the value stays,
    and the run fails naming the refused attempt, as for ``ros2 param set``."""
    port = free_port()
    proc, log = heli_run("--lockstep", "--duration", "30", "--bag", str(tmp_path / "bag"), "--live", str(port),
                         "--live-params", "--frozen-params", *domain())
    statuses: list[dict] = []
    with connect(port, proc, log) as ws:
        _running(ws)
        answer = _request(ws, "setParameters", "set", statuses,
                          parameters=[{"name": "/adaptive_controller.k1", "value": [5.0, 5.0]}])
        assert _by_name(answer) == {"/adaptive_controller.k1": [25.0, 25.0]}
        (status,) = statuses
        assert "/adaptive_controller.k1 not set: adaptive_controller: parameters are frozen for this run" in \
            status["message"], status
    proc.wait(timeout=RUN_TIMEOUT_S)
    out = log.read_text(errors="replace")
    assert proc.returncode == 1, out[-3000:]
    assert "1 runtime parameter change(s) refused: t=" in out, out[-3000:]
    assert "adaptive_controller.k1 [25.0, 25.0] -> [5.0, 5.0] (refused: parameters frozen)" in out, out[-3000:]


# --------------------------------------------------------------------------- parameter conversions
def test_parameter_names_are_node_dot_parameter():
    from heli_2dof.ros.nodes.live_params import split_name

    assert split_name("/adaptive_controller.k1") == ("/adaptive_controller", "k1")
    assert split_name("/ns/fault_injector.faults.paper_bias.start_s") == ("/ns/fault_injector",
                                                                          "faults.paper_bias.start_s")
    for bad in ("k1", "adaptive_controller.k1", "/adaptive_controller", "/adaptive_controller.", "/.k1"):
        assert split_name(bad) is None, bad


def test_values_keep_the_nodes_types_both_ways():
    """A whole number the client sends for a double (the wire cannot tell 5.0 from 5) is set as
    a double; a value no ROS parameter has is refused naming it; the protocol's unset is
    passed on as not set (the node refuses it)."""
    from rcl_interfaces.msg import ParameterType as T
    from rclpy.parameter import Parameter as P

    from heli_2dof.ros.nodes.live_params import to_foxglove, to_ros

    assert to_ros("k1", [5, 5], T.PARAMETER_DOUBLE_ARRAY).type_ == P.Type.DOUBLE_ARRAY
    assert to_ros("lambda", 1, T.PARAMETER_DOUBLE).value == 1.0
    assert to_ros("lambda", 1, T.PARAMETER_DOUBLE).type_ == P.Type.DOUBLE
    assert to_ros("seed", 3, T.PARAMETER_INTEGER).type_ == P.Type.INTEGER
    assert to_ros("lambda", "x", T.PARAMETER_DOUBLE).type_ == P.Type.STRING  # the node refuses the type
    assert to_ros("k1", None, T.PARAMETER_DOUBLE_ARRAY).type_ == P.Type.NOT_SET
    with pytest.raises(ValueError, match=r"expected a ROS 2 parameter value .*got \{'a': 1\}"):
        to_ros("k1", {"a": 1}, T.PARAMETER_DOUBLE_ARRAY)
    for value in (True, 7, 0.5, "paper", [1.0, 2.0], [1, 2], ["a", "b"], [True, False]):
        msg = P("x", value=value).to_parameter_msg().value
        assert to_foxglove("/n.x", msg).get_value() == value, value
    assert to_foxglove("/n.x", P("x", value=2.0).to_parameter_msg().value).get_value() == 2.0
    assert to_foxglove("/n.x", P("x", P.Type.NOT_SET).to_parameter_msg().value) is None


def test_heli_run_serves_the_parameters_of_its_own_nodes_only_with_live_params(tmp_path):
    """The live view's section: off unless --live-params, and then the run's own nodes (the
    controller chosen, not the other), every one of which, the live view too, takes
    --frozen-params."""
    from heli_2dof.contract.params import schema
    from heli_2dof.ros.launcher import check_live, node_params
    from heli_2dof.sim.config import load_config
    from test.helpers import PAPER

    def section(live, **kw):
        return node_params(load_config(PAPER), "lqr", mode="lockstep", rate_hz=1000.0, duration_s=1.0,
                           bag=tmp_path / "b", overwrite=False, live=check_live(live), **kw)["live_view"]["ros__parameters"]

    assert section({"port": 0})["parameters"] is False
    on = section({"port": 0, "parameters": True})
    assert on["parameters"] is True
    assert sorted(on["parameter_nodes"]) == sorted(["plant_sim", "reference", "fault_injector", "lqr_controller",
                                                    "recorder"])
    frozen = section({"port": 0, "parameters": True}, frozen_params=True)
    assert frozen["frozen_params"] is True
    assert {p.name for p in schema("live_view").flat()} >= set(frozen) - {"use_sim_time"}


def test_heli_run_thins_the_live_view_in_real_time_unless_the_configuration_says_otherwise(tmp_path):
    """Real time: a display's rate (LIVE_REALTIME_FORWARD_HZ) and the idle class unless the
    configuration gives ``live_view.forward_hz`` and ``live_view.scheduling``; lockstep: every
    sample, at nice 10."""
    from heli_2dof.ros.launcher import LIVE_REALTIME_FORWARD_HZ, LIVE_REALTIME_SCHEDULING, check_live, node_params
    from heli_2dof.sim.config import apply_overrides, load_config
    from test.helpers import PAPER

    def live(mode, cfg, key="forward_hz"):
        section = node_params(cfg, "lqr", mode=mode, rate_hz=500.0, duration_s=1.0, bag=tmp_path / "b",
                              overwrite=False, live=check_live({"port": 0}))["live_view"]["ros__parameters"]
        return section.get(key)

    assert live("realtime", load_config(PAPER)) == LIVE_REALTIME_FORWARD_HZ
    assert live("lockstep", load_config(PAPER)) is None  # the node's default: every sample
    given = apply_overrides(load_config(PAPER), ["live_view.forward_hz=0", "live_view.scheduling=nice"])
    assert live("realtime", given) == 0.0
    assert live("realtime", load_config(PAPER), "scheduling") == LIVE_REALTIME_SCHEDULING == "idle"
    assert live("lockstep", load_config(PAPER), "scheduling") is None  # the node's default: nice
    assert live("realtime", given, "scheduling") == "nice"


def test_the_served_nodes_are_the_graphs_own():
    from heli_2dof.contract.params import PARAMETER_NODES
    from heli_2dof.ros.trust import GRAPH_NODES

    assert set(PARAMETER_NODES) == GRAPH_NODES - {"replay", "live_view"}


def test_a_change_a_node_counts_but_whose_report_was_lost_is_still_the_runs():
    """A change set before heli run's reader matched the node's /diagnostics writer (the panel
    connects before the loop starts) has no status of its own at heli run; the node's status
    counts it, and the run's result says so instead of a plain 'completed'."""
    from heli_2dof.ros.launcher import unreported_changes, verdict

    statuses = {"adaptive_controller": (0.0, {"parameter_changes": "2", "parameter_changes_frozen": "0"}),
                "plant_sim": (0.0, {"parameter_changes": "0", "parameter_changes_frozen": "1"}),
                "recorder": (0.0, {"steps": "5"})}
    seen = [{"node": "adaptive_controller", "parameter": "k1", "old": "[25.0, 25.0]", "new": "[5.0, 5.0]",
             "t_s": "1.0", "accepted": "true", "seq": "1"}]
    lost = unreported_changes(statuses, seen)
    assert [(c["node"], c["accepted"], c["parameter"].split(" ", 1)[0]) for c in lost] == [
        ("adaptive_controller", "true", "(1"), ("plant_sim", "false", "(1")]
    assert unreported_changes(statuses, seen + [dict(seen[0], seq="2")])[0]["node"] == "plant_sim"
    ok, line = verdict({"status": "completed", "parameter_changes": lost[:1]})
    assert ok and line.startswith("completed with 1 runtime parameter change(s): t=n/a: adaptive_controller.(1 "
                                  "change(s) not reported to heli run"), line
    ok, line = verdict({"status": "completed", "parameter_changes": lost[1:]})
    assert not ok and "parameters were frozen" in line, line


def test_the_sdk_accepts_a_connection_from_any_web_page():
    """Why the parameters are off by default on loopback too (docs/security.md, "The live
    view"): a connection whose Origin is a foreign web page is served like any other."""
    import foxglove
    from websockets.sync.client import connect as ws_connect

    server = foxglove.start_server(host="127.0.0.1", port=0)
    try:
        with ws_connect(f"ws://127.0.0.1:{server.port}", subprotocols=SUBPROTOCOLS, proxy=None,
                        origin="http://page.example", open_timeout=30) as ws:
            assert json.loads(ws.recv(timeout=30))["op"] == "serverInfo"
    finally:
        server.stop()
