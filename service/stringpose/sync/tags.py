"""Reading the scanner's tag times: a text/CSV file with a ``t_ms`` column (list-mode ms), or one number a line.

Export them from list mode with the scanner vendor's tools; lines starting with ``#`` are comments.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .match import SyncError


def read_tags_ms(path: str | Path) -> np.ndarray:
    """The tag times (ms, float64, in file order); SyncError for a file that holds none or a bad value."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as e:
        raise SyncError(f"cannot read the scanner's tags from {path}: {e}") from None
    if not lines:
        raise SyncError(f"{path} holds no tag times")
    rows = list(csv.reader(lines))
    col = 0
    if rows and "t_ms" in [c.strip() for c in rows[0]]:
        col = [c.strip() for c in rows[0]].index("t_ms")
        rows = rows[1:]
    try:
        out = np.array([float(r[col]) for r in rows], dtype=np.float64)
    except (ValueError, IndexError) as e:
        raise SyncError(f"{path}: a tag time is not a number ({e}); expected a t_ms column of list-mode ms") from None
    if not np.isfinite(out).all():
        raise SyncError(f"{path}: non-finite tag times")
    return out
