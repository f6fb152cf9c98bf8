"""Small helpers the built-in analyzers' viewer panels share (no rerun import)."""

from __future__ import annotations

from typing import Any

import numpy as np


def arr(v: Any) -> np.ndarray:
    """An estimate as a flat float64 array."""
    return np.asarray(v, dtype=float).ravel()


def finite(v: Any) -> float | None:
    """First value of a scalar/array estimate as float, or None if missing, empty or not finite."""
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    return float(a[0]) if a.size and np.isfinite(a[0]) else None
