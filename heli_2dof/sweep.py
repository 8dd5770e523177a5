"""Placeholder: `heli sweep` (replaced by the real implementation)."""


def register(sub) -> None:
    p = sub.add_parser("sweep", help="(not yet implemented)")
    p.set_defaults(handler=lambda args: 1)
