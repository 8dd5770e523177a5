"""Test session settings: loopback-only DDS and a private ROS domain per xdist worker.

DESIGN.md section 8: every process that starts DDS runs with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, and each test session / pytest-xdist worker uses
its own ROS_DOMAIN_ID so parallel runs never see each other's nodes.
"""

from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("MPLBACKEND", "Agg")
# One domain per test process (each xdist worker), reserved with the same machine-wide lock
# that `heli run` uses, so parallel workers, sessions and graphs never share a domain.
from heli_2dof.launcher import reserve_domain  # noqa: E402

os.environ["ROS_DOMAIN_ID"] = str(reserve_domain())


def pytest_configure(config):
    """Compile the numerical kernels once, in the main process, before the xdist workers start:
    they (and the node processes the graph tests start) then load them from numba's cache."""
    if not hasattr(config, "workerinput"):
        from heli_sim.closed_loop import warm_up

        warm_up()
