"""The Fast DDS settings of heli_2dof's processes (docs/nodes.md, "Middleware settings").

Every heli_2dof process that starts DDS (each node, ``heli_container``, ``heli run``'s
supervisor) calls :func:`use_profile` before ``rclpy.init``.  It points Fast DDS at the
packaged profile ``fastdds.xml`` (``FASTRTPS_DEFAULT_PROFILES_FILE``), unless

* the caller set ``FASTRTPS_DEFAULT_PROFILES_FILE`` or ``FASTDDS_DEFAULT_PROFILES_FILE``
  (their own profile wins, whole: Fast DDS reads one such file),
* ``RMW_IMPLEMENTATION`` names another middleware, or
* ``HELI_DDS_PROFILE=off`` (benchmarks/loop.py compares the two).

rclpy reads no such setting itself; rmw_fastrtps applies each publisher's and
subscription's ROS QoS over the profile's defaults, so the topic contract is unchanged.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The packaged profile (a file next to this module).
PROFILE = Path(__file__).with_name("fastdds.xml")
#: Fast DDS 2.x reads this one; the 3.x name is also honoured as the caller's choice.
PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
PROFILE_ENVS = (PROFILE_ENV, "FASTDDS_DEFAULT_PROFILES_FILE")
#: ``off`` leaves Fast DDS at its own defaults.
SWITCH_ENV = "HELI_DDS_PROFILE"
FASTRTPS = "rmw_fastrtps_cpp"


def profile_wanted(env: os._Environ | dict) -> bool:
    """Whether :func:`use_profile` sets the profile in ``env``; ValueError for a bad switch."""
    switch = env.get(SWITCH_ENV, "").strip().lower()
    if switch not in ("", "on", "off"):
        raise ValueError(f"{SWITCH_ENV}={env.get(SWITCH_ENV)!r}: expected on or off")
    if switch == "off" or any(k in env for k in PROFILE_ENVS):
        return False
    return env.get("RMW_IMPLEMENTATION", "").strip() in ("", FASTRTPS)


def use_profile(env: os._Environ | dict | None = None) -> str | None:
    """Set the packaged profile in ``env`` (default: this process's environment, so
    ``rclpy.init`` and the processes started from here read it); returns its path, or None
    when it was left alone (module docstring)."""
    env = os.environ if env is None else env
    if not profile_wanted(env):
        return None
    env[PROFILE_ENV] = str(PROFILE)
    return env[PROFILE_ENV]
