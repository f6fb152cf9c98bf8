"""A passage as plain data in one ``.npz`` file (campaign simulation cache): no code on load.

The campaign cache used to be pickled, so anyone who could write into a campaign's output
directory ran code as the next user who resumed it. This format holds only numpy arrays
(loaded with ``allow_pickle=False``) and one JSON document describing the passage; every
field is checked on load, and anything unexpected is a :class:`PassageFormatError`.

The round trip is exact: float64 samples, numpy arrays and scalars keep their dtype, tuples
stay tuples (JSON nodes tagged ``{"$a": key}`` array, ``{"$s": key}`` numpy scalar,
``{"$t": [...]}`` tuple, ``{"$d": {...}}`` dict).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from railrec.errors import PassageFormatError
from railrec.files import atomic_output
from railrec.passage import Passage, Signal
from railrec.station import Sensor, Station

FORMAT = "railrec-passage-npz"
VERSION = 1
#: array dtype kinds allowed in the file (bool, int, uint, float, complex, str, bytes)
_KINDS = "biufcUS"
_SENSOR_FIELDS = tuple(f.name for f in dataclasses.fields(Sensor))


def _enc(v: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(v, np.ndarray) or isinstance(v, np.generic):
        a = np.asarray(v)
        if a.dtype.kind not in _KINDS:
            raise TypeError(f"array of dtype {a.dtype} cannot be stored")
        key = f"a{len(arrays)}"
        arrays[key] = a
        return {"$a" if isinstance(v, np.ndarray) else "$s": key}
    if v is None or isinstance(v, (bool, str)):
        return v
    if type(v) is int or type(v) is float:
        return v
    if isinstance(v, list):
        return [_enc(x, arrays) for x in v]
    if isinstance(v, tuple):
        return {"$t": [_enc(x, arrays) for x in v]}
    if isinstance(v, dict):
        if not all(isinstance(k, str) for k in v):
            raise TypeError("dict keys must be strings")
        return {"$d": {k: _enc(x, arrays) for k, x in v.items()}}
    raise TypeError(f"{type(v).__name__} cannot be stored")


def _dec(v: Any, arrays: Any, path: Path) -> Any:
    if v is None or isinstance(v, (bool, str, int, float)):
        return v
    if isinstance(v, list):
        return [_dec(x, arrays, path) for x in v]
    if isinstance(v, dict) and len(v) == 1:
        (tag, x), = v.items()
        if tag in ("$a", "$s") and isinstance(x, str) and x in arrays.files:
            a = arrays[x]
            if a.dtype.kind not in _KINDS:
                raise PassageFormatError(f"array {x!r} has dtype {a.dtype}", path)
            if tag == "$a":
                return a
            if a.ndim != 0:
                raise PassageFormatError(f"scalar {x!r} has shape {a.shape}", path)
            return a[()]
        if tag == "$t" and isinstance(x, list):
            return tuple(_dec(y, arrays, path) for y in x)
        if tag == "$d" and isinstance(x, dict):
            return {str(k): _dec(y, arrays, path) for k, y in x.items()}
    raise PassageFormatError(f"unexpected node {str(v)[:60]!r}", path)


def save_npz(passage: Passage, path: str | Path) -> None:
    """Write ``passage`` to ``path`` (atomic: temp file, fsync, rename)."""
    arrays: dict[str, np.ndarray] = {}
    st = passage.station
    doc = {
        "format": FORMAT, "version": VERSION,
        "station": {"name": st.name, "sleeper_pitch_m": st.sleeper_pitch_m,
                    "sleeper_origin_m": st.sleeper_origin_m,
                    "track": _enc(dict(st.track), arrays),
                    "sensors": [_enc({f: getattr(s, f) for f in _SENSOR_FIELDS}, arrays)
                                for s in st.sensors]},
        "signals": [{"sensor": _enc({f: getattr(s.sensor, f) for f in _SENSOR_FIELDS}, arrays),
                     "fs": _enc(s.fs, arrays), "t0_ns": int(s.t0_ns),
                     "samples": _enc(s.samples, arrays)} for s in passage.signals],
        "info": _enc(passage.info, arrays),
        "truth": _enc(passage.truth, arrays),
        "estimates": _enc(passage.estimates, arrays),
        "provenance": _enc(passage.provenance, arrays),
    }
    arrays["passage_json"] = np.frombuffer(json.dumps(doc).encode("utf-8"), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with atomic_output(path) as f:
        f.write(buf.getvalue())


def load_npz(path: str | Path) -> Passage:
    """Read a passage written by :func:`save_npz`, validating every field.

    Raises
    ------
    PassageFormatError — not such a file, or any field missing or of the wrong type
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as err:
        raise PassageFormatError(f"not a passage cache file: {err}".splitlines()[0],
                                 path) from None
    except Exception as err:  # zipfile.BadZipFile and friends
        raise PassageFormatError(f"not a passage cache file: {type(err).__name__}: {err}"
                                 .splitlines()[0], path) from None

    class _Z:  # the decoded arrays, as np.load's NpzFile exposes them
        files = [k for k in arrays if k != "passage_json"]

        def __getitem__(self, k: str) -> np.ndarray:
            return arrays[k]

    z = _Z()
    try:
        raw = arrays["passage_json"]
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise ValueError("bad passage_json")
        doc = json.loads(raw.tobytes().decode("utf-8"))
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or \
                doc.get("version") != VERSION:
            raise ValueError("not a railrec passage cache (format/version)")
        sd = doc["station"]

        def sensor(node: Any) -> Sensor:
            d = _dec(node, z, path)
            if not isinstance(d, dict) or set(d) != set(_SENSOR_FIELDS):
                raise ValueError(f"bad sensor record {str(d)[:60]!r}")
            return Sensor(**d)

        track = _dec(sd["track"], z, path)
        if not isinstance(track, dict):
            raise ValueError("station track is not a table")
        station = Station(name=_typed(sd["name"], str, "station name"),
                          sensors=tuple(sensor(s) for s in sd["sensors"]),
                          sleeper_pitch_m=_number(sd["sleeper_pitch_m"]),
                          sleeper_origin_m=_number(sd["sleeper_origin_m"]), track=track)
        by_id = {s.id: s for s in station.sensors}
        signals = []
        for sg in doc["signals"]:
            sen = sensor(sg["sensor"])
            samples = _dec(sg["samples"], z, path)
            fs = _dec(sg["fs"], z, path)
            if not isinstance(samples, np.ndarray) or samples.dtype != np.float64 or \
                    samples.ndim != 1:
                raise ValueError(f"samples of {sen.id!r} are not a 1-D float64 array")
            if not (isinstance(fs, (int, float, np.floating)) and math.isfinite(fs) and fs > 0):
                raise ValueError(f"fs of {sen.id!r} is not a positive number")
            signals.append(Signal(by_id.get(sen.id) if by_id.get(sen.id) == sen else sen, fs,
                                  _typed(sg["t0_ns"], int, "t0_ns"), samples))
        fields = {k: _dec(doc[k], z, path) for k in ("info", "truth", "estimates", "provenance")}
        for k in ("info", "estimates", "provenance"):
            if not isinstance(fields[k], dict):
                raise ValueError(f"{k} is not a table")
        if fields["truth"] is not None and not isinstance(fields["truth"], dict):
            raise ValueError("truth is not a table")
        return Passage(station, signals, **fields)
    except PassageFormatError:
        raise
    except (KeyError, TypeError, ValueError, UnicodeDecodeError, AttributeError) as err:
        msg = f"missing field {err}" if isinstance(err, KeyError) else str(err)
        raise PassageFormatError(f"invalid passage cache: {msg}".splitlines()[0], path) from None
    except Exception as err:  # StationError and other validation errors of the core objects
        raise PassageFormatError(f"invalid passage cache: {err}".splitlines()[0], path) from None


def _typed(v: Any, t: type, what: str) -> Any:
    if not isinstance(v, t) or isinstance(v, bool):
        raise ValueError(f"{what} is not a {t.__name__}")
    return v


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{v!r} is not a number")
    return v


__all__ = ["load_npz", "save_npz"]
