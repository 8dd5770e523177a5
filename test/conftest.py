"""Test session settings: loopback-only DDS and a private ROS domain per xdist worker.

DESIGN.md section 8: every process that starts DDS runs with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, and each test session / pytest-xdist worker uses
its own ROS_DOMAIN_ID so parallel runs never see each other's nodes.
"""

from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("MPLBACKEND", "Agg")
_worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
_index = int(_worker[2:]) if _worker.startswith("gw") and _worker[2:].isdigit() else 0
# Domains 0-101 are valid for Fast DDS on Linux; start at 60 + (pid-derived offset) to keep
# concurrent sessions on one machine apart, one domain per worker.
os.environ["ROS_DOMAIN_ID"] = str(60 + (os.getppid() % 8) * 4 + _index % 4)
