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

__all__ = ["UserError"]


class UserError(ValueError):
    """A mistake in the user's input, reported as one line (exit status 2)."""
