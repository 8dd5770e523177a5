"""The project's small error hierarchy.

Every error that a user can cause by bad input (a config key, a value, a file, a CLI
argument) is a :class:`HeliInputError`; the CLI turns it into a one-line message and exit
status 2.  Failures of a run that was correctly configured are :class:`HeliRunError`
(exit status 1).
"""

from __future__ import annotations


class HeliError(Exception):
    """Base class of all errors raised by the heli_2dof project (heli_bag adds its own, :mod:`heli_bag.errors`)."""


class HeliInputError(HeliError, ValueError):
    """Bad input: the message names the offending key or value and what was expected."""


class ConfigError(HeliInputError):
    """An invalid configuration key or value."""


class HeliRunError(HeliError, RuntimeError):
    """A run that was configured correctly but failed while running."""
