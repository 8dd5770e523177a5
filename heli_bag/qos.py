"""Offered QoS profiles as rosbag2 (metadata version 9, Jazzy) serialises them.

A topic's offered profiles are a list of QoS dicts.  rosbag2 stores them twice:

* in the MCAP channel metadata ``offered_qos_profiles`` as a YAML *string* (yaml-cpp's
  ``YAML::Dump`` of the list, enum values as names such as ``reliable``);
* in ``metadata.yaml`` (version 9) as the YAML *sequence* itself.  Jazzy's reader decodes
  that key with ``decode_for_version<std::vector<rclcpp::QoS>>``, which rejects a string;
  versions <= 8 stored the string.

The public constants here are the YAML strings; :func:`parse_qos_profiles` turns one into
the list that goes into ``metadata.yaml``.  Durations use rmw's "infinite"
(``sec 9223372036, nsec 854775807``), what a default Jazzy publisher offers.
"""

from __future__ import annotations

from typing import Any

import yaml

from heli_common import yamlio
from heli_bag.errors import BagError

__all__ = ["QOS_RELIABLE", "QOS_SENSOR", "QOS_TRANSIENT_LOCAL", "parse_qos_profiles", "qos_profile"]

_INFINITE = {"sec": 9223372036, "nsec": 854775807}

_HISTORY = ("keep_last", "keep_all", "system_default")
_RELIABILITY = ("reliable", "best_effort", "system_default")
_DURABILITY = ("volatile", "transient_local", "system_default")
_LIVELINESS = ("automatic", "manual_by_topic", "system_default")
_KEYS = (
    "history", "depth", "reliability", "durability", "deadline", "lifespan", "liveliness",
    "liveliness_lease_duration", "avoid_ros_namespace_conventions",
)


def _choice(key: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise BagError(f"QoS {key}: expected one of {', '.join(allowed)}, got {value!r}")
    return value


def qos_profile(
    *,
    reliability: str = "reliable",
    durability: str = "volatile",
    depth: int = 10,
    history: str = "keep_last",
) -> str:
    """One offered profile as the YAML string rosbag2 writes into channel metadata.

    Parameters
    ----------
    reliability : {"reliable", "best_effort", "system_default"}
    durability : {"volatile", "transient_local", "system_default"}
    depth : int
        History depth, >= 0.
    history : {"keep_last", "keep_all", "system_default"}

    Returns
    -------
    str
        A YAML list of one profile; deadline, lifespan and lease duration infinite.

    Raises
    ------
    BagError
        A value outside the choices above.
    """
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
        raise BagError(f"QoS depth: expected an integer >= 0, got {depth!r}")
    profile = {
        "history": _choice("history", history, _HISTORY),
        "depth": depth,
        "reliability": _choice("reliability", reliability, _RELIABILITY),
        "durability": _choice("durability", durability, _DURABILITY),
        "deadline": dict(_INFINITE),
        "lifespan": dict(_INFINITE),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(_INFINITE),
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([profile], sort_keys=False, default_flow_style=False).rstrip("\n")


def parse_qos_profiles(text: str) -> list[dict[str, Any]]:
    """Parse and check an ``offered_qos_profiles`` YAML string.

    Parameters
    ----------
    text : str
        The YAML string (channel metadata); blank for none.

    Returns
    -------
    list of dict
        The profiles, for ``metadata.yaml``.

    Raises
    ------
    BagError
        ``text`` is not a string, not valid YAML, not a list of mappings, or a profile
        lacks a key.
    """
    if not isinstance(text, str):
        raise BagError(f"offered_qos_profiles: expected a YAML string, got {type(text).__name__}")
    if not text.strip():
        return []
    try:
        profiles = yamlio.load(text)
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BagError(f"offered_qos_profiles: not valid YAML ({first})") from None
    if not isinstance(profiles, list) or not all(isinstance(p, dict) for p in profiles):
        raise BagError("offered_qos_profiles: expected a YAML list of QoS mappings")
    for profile in profiles:
        missing = [k for k in _KEYS if k not in profile]
        if missing:
            raise BagError(
                f"offered_qos_profiles: profile lacks {', '.join(missing)}; "
                f"expected keys: {', '.join(_KEYS)}"
            )
    return profiles


#: Reliable, volatile, keep_last 10: rclpy's default publisher profile (setpoints, lockstep).
QOS_RELIABLE = qos_profile()
#: Best effort, volatile, keep_last 5: rclpy's ``qos_profile_sensor_data``.
QOS_SENSOR = qos_profile(reliability="best_effort", depth=5)
#: Reliable, transient_local, keep_last 1: latched values that late joiners need.
QOS_TRANSIENT_LOCAL = qos_profile(durability="transient_local", depth=1)
