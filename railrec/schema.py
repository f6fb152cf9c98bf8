"""Message schemas (protobuf, ``railrec.v1``) and fast codecs for them.

The schemas are defined in ``schemas/railrec_v1.proto``; the same definition
is built here with ``descriptor_pb2`` (no protoc needed at install time) and
embedded in every file as a serialized ``FileDescriptorSet``.

Sample blocks are encoded/decoded by hand on the protobuf wire format: the
packed ``repeated float`` payload *is* little-endian float32, so decoding is
``numpy.frombuffer`` on the payload (zero parsing per sample). The generic
protobuf runtime is the reference implementation (tests compare both).
"""

from __future__ import annotations

import json
import struct
from functools import lru_cache
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from railrec.errors import PassageFormatError, SchemaVersionError
from railrec.jsonutil import compact_json, to_jsonable

PROTO_PACKAGE = "railrec.v1"
SCHEMA_MAJOR = 1
SAMPLE_BLOCK = f"{PROTO_PACKAGE}.SampleBlock"
ESTIMATE = f"{PROTO_PACKAGE}.Estimate"

_F = descriptor_pb2.FieldDescriptorProto


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="railrec_v1.proto", package=PROTO_PACKAGE,
                                            syntax="proto3")

    def add(msg, name, number, ftype, repeated=False):
        msg.field.add(name=name, number=number, type=ftype,
                      label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)

    sb = fd.message_type.add(name="SampleBlock")
    add(sb, "t0_ns", 1, _F.TYPE_UINT64)
    add(sb, "fs_hz", 2, _F.TYPE_DOUBLE)
    add(sb, "first_index", 3, _F.TYPE_UINT64)
    add(sb, "unit", 4, _F.TYPE_STRING)
    add(sb, "samples", 5, _F.TYPE_FLOAT, repeated=True)
    add(sb, "samples_f64", 6, _F.TYPE_DOUBLE, repeated=True)
    est = fd.message_type.add(name="Estimate")
    add(est, "name", 1, _F.TYPE_STRING)
    add(est, "unit", 2, _F.TYPE_STRING)
    add(est, "dtype", 3, _F.TYPE_STRING)
    add(est, "shape", 4, _F.TYPE_UINT32, repeated=True)
    add(est, "values", 5, _F.TYPE_DOUBLE, repeated=True)
    add(est, "json", 6, _F.TYPE_STRING)
    return fd


@lru_cache(maxsize=1)
def descriptor_set_bytes() -> bytes:
    """Serialized FileDescriptorSet embedded as MCAP schema data (encoding "protobuf")."""
    return descriptor_pb2.FileDescriptorSet(file=[_file_descriptor()]).SerializeToString()


@lru_cache(maxsize=None)
def message_class(full_name: str):
    """Generated protobuf class for a railrec message (reference codec, used in tests)."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor())
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(full_name))


def check_schema_name(name: str, path: str | None = None) -> str:
    """Validate a schema name ``railrec.vN.X``; refuse a newer major version."""
    parts = name.split(".")
    if len(parts) == 3 and parts[0] == "railrec" and parts[1].startswith("v"):
        try:
            major = int(parts[1][1:])
        except ValueError:
            raise PassageFormatError(f"unrecognised schema name {name!r}", path) from None
        if major > SCHEMA_MAJOR:
            raise SchemaVersionError(
                f"schema {name!r} has major version {major}; this railrec reads up to "
                f"v{SCHEMA_MAJOR} — upgrade railrec", path)
        return parts[2]
    raise PassageFormatError(f"unrecognised schema name {name!r}", path)


# ---------------------------------------------------------------- wire format
def _varint(v: int) -> bytes:
    if v < 0:
        raise ValueError(f"varint of a negative value {v}")
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _read_varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 70:
            raise ValueError("varint too long")


def encode_sample_block(t0_ns: int, fs_hz: float, first_index: int, unit: str,
                        samples: np.ndarray, float64: bool = False) -> bytes:
    """Encode a SampleBlock on the protobuf wire (packed samples)."""
    u = unit.encode()
    if float64:
        payload = np.ascontiguousarray(samples, dtype="<f8").tobytes()
        tag = b"\x32"  # field 6, wire type 2
    else:
        payload = np.ascontiguousarray(samples, dtype="<f4").tobytes()
        tag = b"\x2a"  # field 5, wire type 2
    return b"".join((
        b"\x08", _varint(int(t0_ns)),
        b"\x11", struct.pack("<d", float(fs_hz)),
        b"\x18", _varint(int(first_index)),
        b"\x22", _varint(len(u)), u,
        tag, _varint(len(payload)), payload,
    ))


def decode_sample_block(data: bytes) -> tuple[int, float, int, str, np.ndarray]:
    """Decode a SampleBlock: (t0_ns, fs_hz, first_index, unit, samples float64).

    Handles any valid encoding of the message (fields in any order, packed or
    unpacked repeated values); the fast path is the packed payload.
    """
    buf = memoryview(data)
    fast = _decode_block_fast(buf)
    if fast is not None:
        return fast
    pos, n = 0, len(buf)
    t0 = first = 0
    fs = 0.0
    unit = ""
    parts: list[np.ndarray] = []
    while pos < n:
        key, pos = _read_varint(buf, pos)
        field, wt = key >> 3, key & 7
        if wt == 0:
            val, pos = _read_varint(buf, pos)
            if field == 1:
                t0 = val
            elif field == 3:
                first = val
        elif wt == 1:
            if pos + 8 > n:
                raise ValueError("truncated fixed64")
            if field == 2:
                fs = struct.unpack_from("<d", buf, pos)[0]
            elif field == 6:
                parts.append(np.frombuffer(buf, "<f8", 1, pos))
            pos += 8
        elif wt == 2:
            ln, pos = _read_varint(buf, pos)
            if pos + ln > n:
                raise ValueError("truncated length-delimited field")
            if field == 4:
                unit = bytes(buf[pos:pos + ln]).decode()
            elif field == 5:
                parts.append(np.frombuffer(buf, "<f4", ln // 4, pos))
            elif field == 6:
                parts.append(np.frombuffer(buf, "<f8", ln // 8, pos))
            pos += ln
        elif wt == 5:
            if pos + 4 > n:
                raise ValueError("truncated fixed32")
            if field == 5:
                parts.append(np.frombuffer(buf, "<f4", 1, pos))
            pos += 4
        else:
            raise ValueError(f"unsupported wire type {wt}")
    if not parts:
        samples = np.empty(0)
    elif len(parts) == 1:
        samples = parts[0].astype(np.float64)
    else:
        samples = np.concatenate(parts).astype(np.float64)
    return t0, fs, first, unit, samples


_D = struct.Struct("<d")


def _decode_block_fast(buf: memoryview):
    """Fast path for the canonical field order written by :func:`encode_sample_block`."""
    n = len(buf)
    if n < 12 or buf[0] != 0x08:
        return None
    t0, pos = _read_varint(buf, 1)
    if buf[pos] != 0x11:
        return None
    (fs,) = _D.unpack_from(buf, pos + 1)
    pos += 9
    if buf[pos] != 0x18:
        return None
    first, pos = _read_varint(buf, pos + 1)
    if buf[pos] != 0x22:
        return None
    ln, pos = _read_varint(buf, pos + 1)
    unit = bytes(buf[pos:pos + ln]).decode()
    pos += ln
    if pos >= n or buf[pos] not in (0x2A, 0x32):
        return None
    tag = buf[pos]
    ln, pos = _read_varint(buf, pos + 1)
    if pos + ln != n:
        return None
    if tag == 0x2A:
        samples = np.frombuffer(buf, "<f4", ln // 4, pos).astype(np.float64)
    else:
        samples = np.frombuffer(buf, "<f8", ln // 8, pos).astype(np.float64)
    return t0, fs, first, unit, samples


def _len_field(tag: bytes, payload: bytes) -> bytes:
    return tag + _varint(len(payload)) + payload if payload else b""


_VARINT_SMALL = [bytes((i,)) for i in range(128)]


def _varint_fast(v: int) -> bytes:
    return _VARINT_SMALL[v] if 0 <= v < 128 else _varint(v)


_DTYPE_KINDS = {"f": "float64", "i": "int64", "u": "int64", "b": "bool"}
_KIND_FIELDS = {k: _len_field(b"\x1a", k.encode()) for k in ("float64", "int64", "bool", "json")}
_LE_F8 = np.dtype("<f8")
_HEADS: dict[tuple[str, str], bytes] = {}
_SHAPES: dict[tuple, bytes] = {}


def _estimate_head(name: str, unit: str) -> bytes:
    """Fields 1 (name) and 2 (unit) of an Estimate, memoised (a batch repeats the names)."""
    key = (name, unit)
    head = _HEADS.get(key)
    if head is None:
        if len(_HEADS) > 65536:
            _HEADS.clear()
        head = _HEADS[key] = _len_field(b"\x0a", name.encode()) + _len_field(b"\x12", unit.encode())
    return head


def _shape_field(shape: tuple) -> bytes:
    out = _SHAPES.get(shape)
    if out is None:
        if len(_SHAPES) > 65536:
            _SHAPES.clear()
        out = _SHAPES[shape] = _len_field(b"\x22", b"".join(_varint(int(d)) for d in shape))
    return out


def json_text(value: Any) -> str:
    """Compact JSON of a value as :func:`encode_estimate` stores it (NaN allowed)."""
    return compact_json(value)


def encode_estimate_parts(name: str, value: Any, unit: str = "") -> tuple[list, int]:
    """:func:`encode_estimate` as a list of bytes-like parts (no copy of array values) and
    the total length. Arrays appear as C-contiguous float64 arrays (buffer protocol)."""
    head = _estimate_head(name, unit)
    if isinstance(value, np.ndarray):
        kind = _DTYPE_KINDS.get(value.dtype.kind)
        if kind is not None:
            if value.dtype == _LE_F8 and value.flags.c_contiguous and type(value) is np.ndarray:
                arr = value
            else:
                arr = np.ascontiguousarray(value, dtype="<f8")
            fixed = head + _KIND_FIELDS[kind] + _shape_field(value.shape)
            nbytes = arr.size * 8
            if not nbytes:
                return [fixed], len(fixed)
            fixed += b"\x2a" + _varint_fast(nbytes)
            return [fixed, arr], len(fixed) + nbytes
    text = json_text(value).encode()
    out = b"".join((head, _KIND_FIELDS["json"], b"\x32", _varint_fast(len(text)), text)) \
        if text else head + _KIND_FIELDS["json"]
    return [out], len(out)


def encode_estimate(name: str, value: Any, unit: str = "") -> bytes:
    """Encode one estimate: numpy arrays as numeric values + shape, the rest as JSON.

    Written on the protobuf wire directly (proto3: default fields omitted, repeated
    scalars packed, fields in number order), byte-identical to ``SerializeToString`` of
    the generated class (tested).
    """
    parts, _ = encode_estimate_parts(name, value, unit)
    return parts[0] if len(parts) == 1 else b"".join(parts)


def encode_estimate_reference(name: str, value: Any, unit: str = "") -> bytes:
    """:func:`encode_estimate` through the protobuf runtime (reference for tests)."""
    cls = message_class(ESTIMATE)
    msg = cls(name=name, unit=unit)
    if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
        kind = {"f": "float64", "i": "int64", "u": "int64", "b": "bool"}[value.dtype.kind]
        msg.dtype = kind
        msg.shape.extend(value.shape)
        msg.values.extend(value.astype(np.float64).ravel().tolist())
    else:
        msg.dtype = "json"
        msg.json = json.dumps(_jsonable(value), allow_nan=True, separators=(",", ":"))
    return msg.SerializeToString()


def decode_estimate(data: bytes) -> tuple[str, Any, str]:
    """Decode an estimate message: (name, value, unit)."""
    fast = _decode_estimate_fast(data)
    if fast is not None:
        return fast
    return _decode_estimate_reference(data)


def _decode_estimate_reference(data: bytes) -> tuple[str, Any, str]:
    msg = message_class(ESTIMATE)()
    msg.ParseFromString(data)
    if msg.dtype == "json":
        return msg.name, json.loads(msg.json), msg.unit
    arr = np.array(msg.values, dtype=np.float64).reshape(tuple(msg.shape))
    if msg.dtype == "int64":
        arr = arr.astype(np.int64)
    elif msg.dtype == "bool":
        arr = arr.astype(bool)
    return msg.name, arr, msg.unit


def _decode_estimate_fast(data: bytes):
    """Hand-written decoder for what :func:`encode_estimate` writes: each field at most once,
    length-delimited, fields in number order. Anything else (or anything odd) returns None
    and goes through the protobuf runtime."""
    buf = memoryview(data)
    n = len(buf)
    pos = 0
    last = 0
    fields: dict[int, tuple[int, int]] = {}
    while pos < n:
        key = buf[pos]
        field, wt = key >> 3, key & 7
        if key >= 0x80 or wt != 2 or not 1 <= field <= 6 or field <= last:
            return None
        last = field
        ln = buf[pos + 1] if pos + 1 < n else 0x80
        if ln < 0x80:
            pos += 2
        else:
            try:
                ln, pos = _read_varint(buf, pos + 1)
            except ValueError:
                return None
        if pos + ln > n:
            return None
        fields[field] = (pos, ln)
        pos += ln
    try:
        def text(f: int) -> str:
            if f not in fields:
                return ""
            p, ln = fields[f]
            return str(buf[p:p + ln], "utf-8")

        name, unit, dtype, jtext = text(1), text(2), text(3), text(6)  # all UTF-8 checked
        if dtype == "json":
            return name, json.loads(jtext), unit
        shape: list[int] = []
        if 4 in fields:
            p, ln = fields[4]
            end = p + ln
            while p < end:
                v, p = _read_varint(buf, p)
                if v >= 1 << 32:
                    return None
                shape.append(v)
            if p != end:
                return None
        if 5 in fields:
            p, ln = fields[5]
            if ln % 8:
                return None
            values = np.frombuffer(buf, "<f8", ln // 8, p).astype(np.float64)
        else:
            values = np.empty(0, dtype=np.float64)
    except (UnicodeDecodeError, ValueError):
        return None
    arr = values.reshape(tuple(shape))
    if dtype == "int64":
        arr = arr.astype(np.int64)
    elif dtype == "bool":
        arr = arr.astype(bool)
    return name, arr, unit


def _jsonable(v: Any) -> Any:
    return to_jsonable(v)

