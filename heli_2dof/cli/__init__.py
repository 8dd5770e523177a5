"""The ``heli`` command and its sub-commands."""
