"""heli_bag: write and read rosbag2 bags (MCAP storage, metadata version 9).

See docs/design.md section 7.  Typical use::

    from heli_bag import BagWriter, BagReader, QOS_SENSOR

    with BagWriter("out/run1") as bag:
        bag.add_topic("/heli/joint_states", "sensor_msgs/msg/JointState", qos=QOS_SENSOR)
        bag.write("/heli/joint_states", msg, log_time_ns)   # ns from the run's clock

    with BagReader("out/run1") as bag:
        for topic, t_ns, msg in bag.messages():
            ...

Every bad input (missing or truncated bag, unknown type, ...) raises
:class:`heli_bag.errors.BagError`.
"""

from heli_bag.errors import BagError
from heli_bag.qos import QOS_RELIABLE, QOS_SENSOR, QOS_TRANSIENT_LOCAL, qos_profile
from heli_bag.reader import BagReader
from heli_bag.writer import BagWriter

__all__ = [
    "QOS_RELIABLE",
    "QOS_SENSOR",
    "QOS_TRANSIENT_LOCAL",
    "BagError",
    "BagReader",
    "BagWriter",
    "qos_profile",
]
