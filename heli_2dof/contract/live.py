"""Where the live view may listen (docs/security.md, "The live view"); no rclpy.

The Foxglove WebSocket protocol has no authentication: whoever reaches the port sees every
topic the live view serves.  So it binds to loopback unless told otherwise, explicitly:
``live_view.allow_remote`` (``heli run --live-host HOST --live-allow-remote``).
"""

from __future__ import annotations

import ipaddress

from heli_common.errors import ConfigError

#: The port of ``heli run --live`` without a value, and of the node's ``port`` parameter (the
#: Foxglove WebSocket default).
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
#: The start of the live view's closing log line: what it forwarded and what was dropped
#: (heli run prints the rest of the line).
LIVE_CLOSED = "live view closed: "


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and any loopback address (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, allow_remote: bool, key: str = "live_view.host",
               option: str = "live_view.allow_remote") -> str:
    """``host`` if the live view may bind to it; :class:`ConfigError` naming it otherwise:
    an IP address or ``localhost``, and anything but loopback only with ``allow_remote``
    (``option`` names that switch in the message)."""
    host = str(host).strip()
    if is_loopback(host):
        return host
    try:
        ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        raise ConfigError(f"{key}: expected an IP address or localhost, got {host!r}") from None
    if not allow_remote:
        raise ConfigError(f"{key}: {host!r} is not a loopback address (127.0.0.0/8, ::1, localhost); serving the "
                          f"live view there exposes the run to anyone who reaches the port (docs/security.md, "
                          f"\"The live view\"): it needs {option}")
    return host
