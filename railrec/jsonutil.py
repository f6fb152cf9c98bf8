"""One conversion of railrec values to JSON-able Python values."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np


def to_jsonable(obj: Any, *, nonfinite_to_none: bool = False, fallback_repr: bool = False) -> Any:
    """Convert dataclasses, mappings, sequences, numpy arrays/scalars and Paths recursively.

    Parameters
    ----------
    obj : any — the value
    nonfinite_to_none : bool — map NaN/inf floats to None (strict JSON, e.g. reports)
    fallback_repr : bool — represent unknown objects by ``repr`` instead of passing them through
    """
    def conv(v: Any) -> Any:
        tv = type(v)  # exact built-in types first: the ABC checks below are slow
        if tv is str or tv is int or tv is bool or v is None:
            return v
        if tv is float:
            return None if nonfinite_to_none and not math.isfinite(v) else v
        if tv is list or tv is tuple:
            return [conv(x) for x in v]
        if tv is dict:
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, Mapping):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, np.ndarray):
            return conv(v.tolist()) if nonfinite_to_none or v.dtype == object else v.tolist()
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float):
            return None if nonfinite_to_none and not math.isfinite(v) else v
        if v is None or isinstance(v, (bool, int, str)):
            return v
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, Path):
            return str(v)
        return repr(v) if fallback_repr else v

    return conv(obj)
