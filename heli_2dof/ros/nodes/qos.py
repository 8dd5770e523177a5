"""The QoS profiles of the nodes' topics, and the recorder's progress topic (docs/nodes.md)."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Closed-loop topics (states, references, commands).  Reliable, because lockstep must not
#: lose a sample; depth 10 (lockstep has one sample in flight, real time keeps the newest).
QOS_LOOP = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: What the loop's nodes publish per sample (states, references, commands, controller
#: state): reliable, with a history of 1000 samples on the writer's side, so that a reader
#: starved of CPU for up to a second (the recorder on a loaded machine) still receives every
#: sample by retransmission.  KEEP_LAST never blocks the writer; the loop's readers keep
#: their own depth of 10.
QOS_OUT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
#: The recorder: reliable with a deep queue so that bursts are not dropped.
QOS_RECORD = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
#: Status topics (/diagnostics, /heli/fault_state, /heli/controller_state).
QOS_STATUS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)

#: The recorder's progress (rosgraph_msgs/Clock): the newest sample time that it holds on
#: every recorded per-sample topic, published on its ``~/recorded`` every
#: ``RECORDED_EVERY`` samples; a lockstep plant with ``recorder_window`` paces itself by it.
#: Relative to the graph's namespace, as the recorder's ``~/recorded`` resolves.
RECORDED_TOPIC = "recorder/recorded"
QOS_PROGRESS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
