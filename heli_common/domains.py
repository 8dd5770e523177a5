"""Machine-wide reservation of ROS 2 domains (docs/design.md section 8).

``heli run`` and the test sessions take their ``ROS_DOMAIN_ID`` through :func:`reserve_domain`,
so that concurrent runs and test workers on one machine never share a domain.  A leaf module
(standard library only): a test session reserves its domain before anything imports rclpy.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from heli_common.errors import HeliRunError

#: One lock file per domain id: ``<id>.lock``, flock'ed exclusively while a process holds it.
DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / "heli_2dof_domains"
_DOMAIN_LOCKS: dict[int, object] = {}


def reserve_domain(low: int = 1, high: int = 101) -> int:
    """A ``ROS_DOMAIN_ID`` in [low, high] that no other heli_2dof process on this machine holds.

    Parameters
    ----------
    low, high : int
        The inclusive range to take the id from.

    Returns
    -------
    int
        The id, held (an exclusive ``flock`` on its lock file) until this process exits;
        the same id again on a second call.

    Raises
    ------
    HeliRunError
        Every id in the range is held.
    """
    import fcntl

    DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
    ids = list(range(low, high + 1))
    start = os.getpid() % len(ids)
    for d in ids[start:] + ids[:start]:
        if d in _DOMAIN_LOCKS:
            return d
        fh = open(DOMAIN_LOCK_DIR / f"{d}.lock", "w")  # noqa: SIM115 - held for the process's life
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _DOMAIN_LOCKS[d] = fh
        return d
    raise HeliRunError(f"no free ROS_DOMAIN_ID in [{low}, {high}]: every one is held by a heli_2dof process")
