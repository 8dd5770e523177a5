"""heli_bag's own errors.

Both are members of the project's hierarchy (:mod:`heli_common.errors`), so the ``heli``
command maps them to its exit statuses without knowing heli_bag: a :class:`BagError` is bad
input (exit status 2), a :class:`NothingToRecoverError` a request that was valid but could
not be carried out (exit status 1).
"""

from __future__ import annotations

from heli_common.errors import HeliInputError, HeliRunError


class BagError(HeliInputError):
    """A bag that is missing, truncated, corrupted or not a bag at all."""


class NothingToRecoverError(HeliRunError):
    """``recover`` found no complete message in a bag file; the file is left as it was."""
