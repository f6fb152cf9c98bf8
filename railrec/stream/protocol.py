"""railrec stream protocol v1 (TCP): encode and decode headers and frames.

The wire format is fixed by SPEC.md ("Recording and replay"); integers are
little-endian:

- header, once per connection: ``b"RRS1"``, u32 length N, N bytes of UTF-8
  JSON ``{"station", "channels", "fs", "t0_ns", "units"?}``;
- frame: u32 n (samples per channel, 1..65536), u64 index (stream sample
  index of the frame's first sample), n × channels float32 values,
  sample-major; a frame with n = 0 (and its u64 index) ends the stream.

The functions here are pure (bytes in, objects out). :class:`Decoder` is the
incremental, validating decoder a receiver feeds with whatever ``recv``
returned; it raises :class:`ProtocolError` (one line: what is wrong and where
in the stream) on the first violation. Checks that need the station (known
channels, station name, units) belong to the receiver.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Union

import numpy as np

from railrec.errors import SourceError
from railrec.stream.source import StreamHeader

MAGIC = b"RRS1"
MAX_SAMPLES = 65536
#: largest header JSON accepted (a station with thousands of channels fits easily).
MAX_HEADER_BYTES = 1 << 20

_U32 = struct.Struct("<I")
_FRAME_HEAD = struct.Struct("<IQ")  # n, index
_HEADER_KEYS = {"station", "channels", "fs", "t0_ns", "units"}


class ProtocolError(SourceError):
    """A header or frame that violates the stream protocol (the message says what and where)."""


@dataclass(frozen=True)
class Frame:
    """One decoded frame.

    index : int — stream sample index of the first sample
    values : numpy.ndarray — float32, shape (channels, n), in the header's units
    """

    index: int
    values: np.ndarray

    @property
    def n(self) -> int:
        return int(self.values.shape[1])


@dataclass(frozen=True)
class End:
    """The end-of-stream frame (n = 0); ``index`` is the index it carried."""

    index: int


Event = Union[StreamHeader, Frame, End]


# ----------------------------------------------------------------- encoding
def header_to_json(header: StreamHeader) -> dict[str, Any]:
    d: dict[str, Any] = {"station": header.station, "channels": list(header.channels),
                         "fs": float(header.fs), "t0_ns": int(header.t0_ns)}
    if header.units:
        d["units"] = dict(header.units)
    return d


def encode_header(header: StreamHeader) -> bytes:
    """``RRS1`` + u32 length + JSON of ``header``."""
    payload = json.dumps(header_to_json(header), separators=(",", ":"),
                         allow_nan=False).encode("utf-8")
    return MAGIC + _U32.pack(len(payload)) + payload


def encode_frame(index: int, values: np.ndarray) -> bytes:
    """One frame of ``values`` (shape (channels, n), any float dtype, sent as float32).

    ``n`` must be 1..65536; split longer blocks with :func:`encode_frames`.
    """
    values = np.asarray(values)
    if values.ndim != 2:
        raise ValueError(f"values must have shape (channels, n), got {values.shape}")
    n = values.shape[1]
    if not 1 <= n <= MAX_SAMPLES:
        raise ValueError(f"frame n={n} must be in 1..{MAX_SAMPLES}")
    if index < 0:
        raise ValueError(f"frame index={index} must be >= 0")
    body = np.ascontiguousarray(values.T, dtype="<f4").tobytes()
    return _FRAME_HEAD.pack(n, index) + body


def encode_frames(index: int, values: np.ndarray, max_n: int = MAX_SAMPLES) -> Iterable[bytes]:
    """Frames of at most ``max_n`` samples covering ``values`` from stream index ``index``."""
    n = values.shape[1]
    for a in range(0, n, max_n):
        yield encode_frame(index + a, values[:, a:a + max_n])


def encode_end(index: int = 0) -> bytes:
    """The end-of-stream frame (n = 0)."""
    return _FRAME_HEAD.pack(0, index)


# ----------------------------------------------------------------- decoding
def parse_header_json(payload: bytes) -> StreamHeader:
    """Validate the header JSON and build a :class:`StreamHeader` (raises ProtocolError)."""
    try:
        d = json.loads(payload.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise ProtocolError(f"header is not UTF-8 ({err.reason} at byte {err.start})") from None
    except json.JSONDecodeError as err:
        raise ProtocolError(f"header is not valid JSON ({err.msg} at char {err.pos})") from None
    if not isinstance(d, dict):
        raise ProtocolError(f"header JSON must be an object, got {type(d).__name__}")
    unknown = sorted(set(d) - _HEADER_KEYS)
    if unknown:
        raise ProtocolError(f"header has unknown key(s) {unknown}; expected {sorted(_HEADER_KEYS)}")
    missing = [k for k in ("station", "channels", "fs", "t0_ns") if k not in d]
    if missing:
        raise ProtocolError(f"header lacks key(s) {missing}")
    station = d["station"]
    if not isinstance(station, str) or not station:
        raise ProtocolError(f"header station={station!r} must be a non-empty string")
    channels = d["channels"]
    if (not isinstance(channels, list) or not channels
            or not all(isinstance(c, str) and c for c in channels)):
        raise ProtocolError(f"header channels={channels!r} must be a non-empty list of sensor ids")
    if len(set(channels)) != len(channels):
        dup = sorted({c for c in channels if channels.count(c) > 1})
        raise ProtocolError(f"header channels repeat {dup}")
    fs = d["fs"]
    if isinstance(fs, bool) or not isinstance(fs, (int, float)) or not math.isfinite(fs) or fs <= 0:
        raise ProtocolError(f"header fs={fs!r} must be a finite number > 0")
    t0 = d["t0_ns"]
    if isinstance(t0, bool) or not isinstance(t0, int):
        raise ProtocolError(f"header t0_ns={t0!r} must be an integer (UTC ns)")
    units = d.get("units", {})
    if not isinstance(units, dict) or not all(isinstance(v, str) for v in units.values()):
        raise ProtocolError(f"header units={units!r} must map sensor ids to unit strings")
    extra = sorted(set(units) - set(channels))
    if extra:
        raise ProtocolError(f"header units name channels not in the header: {extra}")
    return StreamHeader(station=station, channels=tuple(channels), fs=float(fs), t0_ns=t0,
                        units=dict(units))


class Decoder:
    """Incremental decoder of one connection: ``feed(data)`` -> list of events.

    Events are a :class:`StreamHeader` (first), then :class:`Frame` s, then
    possibly an :class:`End`. Validates the magic, the header length and JSON,
    n in 1..65536 and that indices never go back (a larger index than the
    previous frame's end is a gap and allowed). After an error or the end
    frame the decoder accepts no more data.

    Parameters
    ----------
    min_index : int — smallest acceptable index of the first frame (a reconnecting
        sender must continue where the previous connection ended); default 0
    on_header : callable or None — called with the decoded header before any frame
        is decoded; may return the smallest acceptable index of the first frame
        (int) or None; an exception it raises fails the decoder and propagates
    """

    def __init__(self, min_index: int = 0,
                 on_header: Callable[[StreamHeader], int | None] | None = None):
        self._on_header = on_header
        self._pending_error: Exception | None = None
        self._buf = bytearray()
        self._offset = 0  # bytes of the stream consumed so far (for messages)
        self.header: StreamHeader | None = None
        self.next_index = int(min_index)
        self.frames = 0
        self.ended = False
        self.failed: str | None = None

    @property
    def pending(self) -> int:
        """Bytes received but not yet decoded (a partial header or frame)."""
        return len(self._buf)

    def _fail(self, msg: str) -> ProtocolError:
        self.failed = msg
        return ProtocolError(msg)

    def feed(self, data: bytes) -> list[Event]:
        """Decode what ``data`` completes; raise ProtocolError on the first violation.

        Events decoded before a violation in the same call are returned, and the
        error is raised by the next call (check :attr:`failed` after using them).
        """
        if self._pending_error is not None:
            err, self._pending_error = self._pending_error, None
            raise err
        if self.failed is not None:
            raise ProtocolError(f"decoder already failed: {self.failed}")
        if self.ended and data:
            raise self._fail(f"{len(data)} byte(s) after the end-of-stream frame at byte "
                             f"{self._offset}")
        self._buf += data
        out: list[Event] = []
        try:
            pos = self._decode(out)
        except Exception as err:
            self._buf.clear()
            if out:
                self._pending_error = err
                return out
            raise
        del self._buf[:pos]
        return out

    def _decode(self, out: list[Event]) -> int:
        buf = self._buf
        pos = 0
        while True:
            avail = len(buf) - pos
            if self.header is None:
                if avail < 4:
                    if bytes(buf[pos:pos + avail]) != MAGIC[:avail]:
                        raise self._fail(f"bad magic {bytes(buf[pos:pos + avail])!r}, expected "
                                         f"{MAGIC!r}")
                    break
                if bytes(buf[pos:pos + 4]) != MAGIC:
                    raise self._fail(f"bad magic {bytes(buf[pos:pos + 4])!r}, expected {MAGIC!r}")
                if avail < 8:
                    break
                (length,) = _U32.unpack_from(buf, pos + 4)
                if length == 0 or length > MAX_HEADER_BYTES:
                    raise self._fail(f"header length {length} must be 1..{MAX_HEADER_BYTES}")
                if avail < 8 + length:
                    break
                try:
                    self.header = parse_header_json(bytes(buf[pos + 8:pos + 8 + length]))
                except ProtocolError as err:
                    raise self._fail(str(err)) from None
                out.append(self.header)
                if self._on_header is not None:
                    try:
                        first = self._on_header(self.header)
                    except Exception as err:
                        self.failed = str(err)
                        raise
                    if first is not None:
                        self.next_index = int(first)
                pos += 8 + length
                self._offset += 8 + length
                continue
            if self.ended:
                if avail:
                    raise self._fail(f"{avail} byte(s) after the end-of-stream frame at byte "
                                     f"{self._offset}")
                break
            if avail < _FRAME_HEAD.size:
                break
            n, index = _FRAME_HEAD.unpack_from(buf, pos)
            where = f"frame {self.frames + 1} (byte {self._offset})"
            if n == 0:
                self.ended = True
                out.append(End(index))
                pos += _FRAME_HEAD.size
                self._offset += _FRAME_HEAD.size
                continue
            if n > MAX_SAMPLES:
                raise self._fail(f"{where}: n={n} samples per channel, must be 1..{MAX_SAMPLES}")
            if index < self.next_index:
                raise self._fail(f"{where}: index {index} goes back (expected >= {self.next_index})")
            nch = len(self.header.channels)
            size = _FRAME_HEAD.size + 4 * n * nch
            if avail < size:
                break
            vals = np.frombuffer(bytes(buf[pos + _FRAME_HEAD.size:pos + size]), dtype="<f4")
            out.append(Frame(index, vals.reshape(n, nch).T))
            self.next_index = index + n
            self.frames += 1
            pos += size
            self._offset += size
        return pos


def decode(data: bytes, min_index: int = 0) -> list[Event]:
    """Decode a complete byte string (header, frames, optional end) in one go.

    Raises ProtocolError on a violation or when ``data`` ends inside a header or frame.
    """
    dec = Decoder(min_index)
    events = dec.feed(data)
    if dec.failed is not None:
        dec.feed(b"")  # raises the violation that followed the events
    if dec.pending:
        raise ProtocolError(f"stream ends inside a {'header' if dec.header is None else 'frame'} "
                            f"({dec.pending} byte(s) left)")
    return events
