"""One conversion of railrec values to JSON-able Python values."""

from __future__ import annotations

import dataclasses
import json
import math
from json.encoder import encode_basestring_ascii
from pathlib import Path
from typing import Any, Mapping

import numpy as np

_SCALARS = frozenset((str, int, float, bool, type(None)))
_CONTAINERS = frozenset((list, tuple, dict))
_PLAIN = _SCALARS | _CONTAINERS
_STR_KEYS = {str}


def is_plain(obj: Any) -> bool:
    """True if ``obj`` is made of exact ``str``/``int``/``float``/``bool``/``None`` values in
    ``list``/``tuple``/``dict`` containers with ``str`` keys only.

    For such a value ``json.dumps(obj, ...) == json.dumps(to_jsonable(obj), ...)`` (tuples
    serialize as lists), so the conversion can be skipped. Checks whole containers with
    C-level ``set(map(type, ...))`` instead of a Python call per element.
    """
    t = type(obj)
    if t in _SCALARS:
        return True
    if t is dict:
        if obj and set(map(type, obj)) != _STR_KEYS:
            return False
        items = obj.values()
    elif t is list or t is tuple:
        items = obj
    else:
        return False
    types = set(map(type, items))
    if types <= _SCALARS:
        return True
    if not types <= _PLAIN:
        return False
    return all(is_plain(x) for x in items if type(x) in _CONTAINERS)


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


_ENCODERS: dict[tuple[bool, Any], Any] = {}
_FLOAT_SPECIAL = {float("inf"): "Infinity", float("-inf"): "-Infinity"}


def compact_json(obj: Any, *, sort_keys: bool = False, default: Any = None) -> str:
    """``json.dumps(to_jsonable(obj), separators=(",", ":"), sort_keys=sort_keys,
    default=default)`` (NaN/Infinity allowed), the same text, faster.

    Scalars are written directly (as the C encoder writes them), plain values
    (:func:`is_plain`) skip the conversion and the encoder object is reused.
    """
    t = type(obj)
    if t is float:
        if obj != obj:
            return "NaN"
        return _FLOAT_SPECIAL.get(obj) or float.__repr__(obj)
    if t is int:
        return int.__repr__(obj)
    if t is str:
        return _encode_str(obj)
    if t is bool:
        return "true" if obj else "false"
    if obj is None:
        return "null"
    enc = _ENCODERS.get((sort_keys, default))
    if enc is None:
        enc = _ENCODERS[(sort_keys, default)] = json.JSONEncoder(
            sort_keys=sort_keys, separators=(",", ":"), default=default)
    return enc.encode(obj if is_plain(obj) else to_jsonable(obj))


def _encode_str(s: str) -> str:
    return encode_basestring_ascii(s)
