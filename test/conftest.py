"""Test session settings: loopback-only DDS and a private ROS domain per xdist worker.

docs/design.md section 8: every process that starts DDS runs with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, and each test session / pytest-xdist worker uses
its own ROS_DOMAIN_ID so parallel runs never see each other's nodes.
"""

from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("MPLBACKEND", "Agg")
# One domain per test process (each xdist worker), reserved with the same machine-wide lock
# that `heli run` uses, so parallel workers, sessions and graphs never share a domain.
from heli_2dof.ros.launcher import reserve_domain  # noqa: E402

os.environ["ROS_DOMAIN_ID"] = str(reserve_domain())

#: The longest test files, longest first (pytest --durations, 2026-12: about half of the
#: suite's time).  `make test` hands whole files to its two workers in collection order
#: (--dist loadfile --no-loadscope-reorder), so these start first and the short files fill
#: in around them, instead of a long file starting last on one worker.
LONGEST_FIRST = ("test_reproduction.py", "test_sweep.py", "test_sampled_vs_continuous.py", "test_graph.py",
                 "test_regression_replay.py", "test_cli.py", "test_replay.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order otherwise kept


def pytest_configure(config):
    """Compile the numerical kernels once, in the main process, before the xdist workers start:
    they (and the node processes the graph tests start) then load them from numba's cache."""
    if not hasattr(config, "workerinput"):
        from heli_2dof.sim.closed_loop import warm_up

        warm_up()
