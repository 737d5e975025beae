"""The one writer of the apps' ``metrics.csv`` files (trainer, fit, RL).

:func:`write_metrics` writes a header and one line per row through one ``csv.writer``, so the
header and the values are quoted by the same rule (RFC 4180, minimal: a cell is quoted only
when it holds a comma, a quote or a line break, and a quote inside is doubled). Lines end with
``\\r\\n`` (the CSV standard, and what the files have always had). Cells:

* a float (also a NumPy or torch scalar) as its shortest round-trip text (``repr``: ``0.1``,
  ``nan``, ``inf``), so a reader gets the exact value back;
* ``None`` as an empty cell (a missing value, as pandas reads it);
* anything else as ``str``.

The file is replaced atomically (:func:`~dbmm_rl.common.checkpoint.atomic_write_text`): a reader
sees the previous version or the new one.

>>> import tempfile, pathlib
>>> path = pathlib.Path(tempfile.mkdtemp()) / "metrics.csv"
>>> write_metrics(path, [{"loop": 0, "elbo": -1.25, "note": "a, b"}, {"loop": 1, "elbo": float("nan")}])
>>> path.read_bytes()
b'loop,elbo,note\\r\\n0,-1.25,"a, b"\\r\\n1,nan,\\r\\n'
"""
from __future__ import annotations

import csv as _csv  # the standard library module
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from dbmm_rl.common.checkpoint import atomic_write_text

__all__ = ["write_metrics", "format_cell"]


def format_cell(value: Any) -> str:
    """One cell's text (module docstring).

    >>> import numpy as np
    >>> [format_cell(v) for v in (0.1, np.float32(0.5), np.int64(3), None, True, "x")]
    ['0.1', '0.5', '3', '', 'True', 'x']
    """
    if value is None:
        return ""
    item = getattr(value, "item", None)
    if callable(item) and getattr(value, "ndim", None) == 0:  # a NumPy or torch scalar
        value = item()
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_metrics(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]],
                  columns: Sequence[str] | None = None) -> None:
    """Write ``rows`` to ``path`` as CSV, atomically (module docstring).

    Args:
        path: the file (replaced whole).
        rows: one mapping per line; a column a row lacks is an empty cell.
        columns: the header, in order; default the keys of the first row.
    """
    rows = list(rows)
    if columns is None:
        columns = list(rows[0]) if rows else []
    text = io.StringIO(newline="")
    writer = _csv.writer(text)
    writer.writerow([str(c) for c in columns])
    for row in rows:
        writer.writerow([format_cell(row.get(c)) for c in columns])
    atomic_write_text(path, text.getvalue())
