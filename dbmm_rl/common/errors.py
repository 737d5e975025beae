"""The error a user can fix: bad input, a bad key, a file that is not what was expected.

Every app prints a :class:`UserError` as one line and exits with status 2; any other exception
is a bug and keeps its traceback. Messages name the offending key, value, file, row, trial, t or
column and what was expected.

>>> try:
...     raise UserError("config key 'loop.trials' = -1: expected a positive integer")
... except ValueError as error:
...     print(error)
config key 'loop.trials' = -1: expected a positive integer
"""
from __future__ import annotations

__all__ = ["UserError", "plain"]


class UserError(ValueError):
    """A mistake in the user's input, reported as one line (exit status 2)."""


def plain(value: object) -> str:
    """``value`` as a message shows it: a NumPy or torch scalar as the plain number (``2.5``, not
    ``np.float64(2.5)``), a string quoted, anything else as ``repr``.

    >>> import numpy as np
    >>> f"{plain(np.float64(2.5))} is not an integer category"
    '2.5 is not an integer category'
    >>> plain(np.int64(3)), plain("high"), plain(np.str_("high")), plain(float("inf"))
    ('3', "'high'", "'high'", 'inf')
    """
    item = getattr(value, "item", None)
    if callable(item) and getattr(value, "ndim", None) == 0 or type(value).__module__ == "numpy":
        try:
            value = item()
        except (TypeError, ValueError):
            pass
    return repr(value)
