"""Plain-text output shared by the tables and reports of every layer: Markdown tables and
JSON-ready values."""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def markdown_table(columns: Sequence[str], rows: Sequence[Sequence[Any]], numeric: Collection[str] = (),
                   cell: Callable[[Any], str] = str) -> str:
    """A Markdown (GFM) table: a header row, the alignment row (``---:`` for the columns in
    ``numeric``, else ``---``) and one row per entry of ``rows``.

    Each cell is ``cell(value)`` with its ``|`` escaped; the header is written as given.
    """
    lines = ["| " + " | ".join(columns) + " |",
             "|" + "|".join("---:" if c in numeric else "---" for c in columns) + "|"]
    lines += ["| " + " | ".join(cell(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON values: mappings, sequences and numpy arrays recursively, numpy
    scalars as Python numbers, paths as strings, and non-finite floats as None."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [jsonable(v) for v in x.tolist()]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x
