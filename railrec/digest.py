"""Digests: every way railrec names content by a hash, in one module.

There are few distinct definitions; each is documented with what uses it, and its values are
part of what railrec stores (provenance in passage files, catalog rows, campaign and basis
cache keys), so none may change:

- :func:`json_digest` — sha256 of ``json.dumps(obj, sort_keys=True, default=str)``: cache
  and request keys (campaign simulation keys: 16 hex, batch pipeline and request keys: 32,
  the weighing response-basis cache: all 64);
- :func:`config_digest` — sha256 of the compact sorted JSON of a configuration, 12 hex (the
  catalog's ``config_digest`` column);
- :func:`key_digest` — sha256 of NUL-separated compact sorted JSON parts, 32 hex: the
  pipeline's provenance (``input_digest`` = raw inputs + configuration + upstream outputs);
- :func:`bytes_digest` — sha256 of a file's bytes (calibration files: 32 hex);
- :func:`output_digest` — an analyzer's stored estimates (arrays by their bytes);
- :func:`raw_digest` / :func:`passage_digest` — **a passage's input identity**: the station
  metadata and the raw chunks' CRCs, sizes and time spans. ``raw_digest`` reads them from a
  file's scan (no decompression); ``passage_digest`` computes the same fields for an
  in-memory passage from the chunks :func:`railrec.mcapio.write_passage` would write (its
  default parameters), so a passage analyzed in memory and then written has the provenance
  that ``railrec analyze`` of the file finds up to date;
- :func:`stable_seed` — an integer seed from JSON parts (campaign noise seeds).

This module imports only the standard library at start-up; numpy and the MCAP layer are
imported by the functions that need them (they get objects that already need them loaded).
"""

from __future__ import annotations

import hashlib
import json
import struct
from json.encoder import encode_basestring_ascii
from typing import Any, Mapping

_DIGEST_JSON = json.JSONEncoder(sort_keys=True, separators=(",", ":"), default=str)
_CHUNK_FIELDS = struct.Struct("<IQQQ")


def json_digest(obj: Any, n: int | None = None) -> str:
    """sha256 (hex) of ``json.dumps(obj, sort_keys=True, default=str)``, first ``n`` characters
    (None: all 64)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def config_digest(config: Any) -> str:
    """Short digest (12 hex) of an analyzer configuration: compact JSON with sorted keys; a
    string is parsed as JSON first (the provenance record stores the configuration as text)."""
    if isinstance(config, str):
        try:
            config = json.loads(config)
        except json.JSONDecodeError:
            pass
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def key_digest(*parts: Any) -> str:
    """sha256 over ``json.dumps(part, sort_keys=True, separators=(",", ":"), default=str)``
    of each part, NUL-separated and NUL-terminated, 32 hex (one reused encoder, one update).
    The pipeline's configuration and input digests (provenance ``input_digest``)."""
    text = "\0".join(encode_basestring_ascii(p) if type(p) is str else _DIGEST_JSON.encode(p)
                     for p in parts)
    return hashlib.sha256(text.encode() + b"\0").hexdigest()[:32]


def bytes_digest(data: bytes, n: int | None = 32) -> str:
    """sha256 (hex) of raw bytes, first ``n`` characters: a calibration file's digest
    (provenance ``calibration_digest``, 32; the batch request key uses all 64)."""
    return hashlib.sha256(data).hexdigest()[:n]


def stable_seed(*parts: Any) -> int:
    """A reproducible 48-bit seed from JSON-able parts (``json.dumps(parts, default=str)``,
    keys in their given order): campaign noise seeds."""
    return int(hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:12], 16)


_SHAPE_TEXT: dict[tuple, bytes] = {}


def output_digest(input_digest: str, stored: Mapping[str, Any]) -> str:
    """Digest (32 hex) of an analyzer's stored estimates (provenance ``output_digest``):
    numeric arrays by their float64 bytes and shape, the rest as canonical JSON, in key order."""
    import numpy as np  # lazy: stored estimates are numpy arrays; light commands never get here

    from railrec.jsonutil import compact_json

    h = hashlib.sha256(input_digest.encode())
    update = h.update
    f8 = np.dtype(np.float64)
    for k in sorted(stored):
        v = stored[k]
        update(k.encode() + b"\0")
        if isinstance(v, np.ndarray) and v.dtype.kind in "fiub":
            key = (v.dtype.kind, v.shape)
            text = _SHAPE_TEXT.get(key)
            if text is None:
                if len(_SHAPE_TEXT) > 65536:
                    _SHAPE_TEXT.clear()
                text = _SHAPE_TEXT[key] = repr(key).encode()
            update(text)
            if not (type(v) is np.ndarray and v.dtype == f8 and v.flags.c_contiguous):
                v = np.ascontiguousarray(v, dtype=np.float64)
            update(v)  # the buffer: the bytes of tobytes() without the copy
        else:
            update(compact_json(v, sort_keys=True, default=repr).encode())
    return h.hexdigest()[:32]


def input_digest(station_json: str, chunks: list[tuple[int, int, int, int]]) -> str:
    """The passage input identity (32 hex) from its stored fields: the station metadata's JSON
    text, then ``(CRC, size, first, last log time)`` of each raw chunk in file order."""
    h = hashlib.sha256()
    h.update(station_json.encode())
    for fields in chunks:
        h.update(_CHUNK_FIELDS.pack(*fields))
    return h.hexdigest()[:32]


def raw_digest(scan: Any) -> str:
    """A passage file's input identity from its scan (:func:`railrec.mcapio.scan_mcap`):
    station metadata and the raw chunks' CRCs and sizes. Cheap: nothing is decompressed."""
    from railrec.mcapio.passages import raw_chunk_fields  # lazy: a scan means mcapio is loaded

    return input_digest(*raw_chunk_fields(scan))


def passage_digest(passage: Any) -> str:
    """An in-memory passage's input identity: :func:`raw_digest` of the file
    :func:`railrec.mcapio.write_passage` writes for it with its default parameters (float32
    samples in blocks of 1000, 1 MiB chunks), computed without writing or compressing.

    So ``passage_digest(p) == raw_digest(scan of write_passage(p))`` and, for such a file,
    ``passage_digest(read_passage(f)) == raw_digest(scan of f)``. A file written with other
    parameters (``float64=True``, other block or chunk sizes) stores other chunks and so has
    another identity: the digest names the raw inputs as stored.
    """
    from railrec.mcapio.passages import passage_chunk_fields  # lazy: numpy/MCAP, not at start-up

    return input_digest(*passage_chunk_fields(passage))


__all__ = ["bytes_digest", "config_digest", "input_digest", "json_digest", "key_digest",
           "output_digest", "passage_digest", "raw_digest", "stable_seed"]
