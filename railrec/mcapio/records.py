"""The MCAP record layer of passage files: records, chunks and the summary, nothing railrec-specific.

- :class:`McapWriter` writes an MCAP file record by record (the bytes of the ``mcap``
  library's records, serialized with precompiled struct formats) and can copy compressed
  chunks and attachments verbatim (a rewrite never decodes raw data);
- :func:`scan_mcap` reads a whole file in one linear pass into a :class:`Scan` (chunks still
  compressed, metadata, schemas, channels, attachments, loose messages), checking magic,
  framing and the CRCs, and skipping the records the MCAP specification tells readers to skip;
- :func:`chunk_records` decompresses one chunk (bounded: :data:`MAX_CHUNK_BYTES`) and parses
  its Schema, Channel and Message records.

What a passage is in terms of channels and metadata is :mod:`railrec.mcapio.passages`;
crash-safe file handling is :mod:`railrec.files`.
"""

from __future__ import annotations

import io
import struct
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)

from railrec.errors import PassageFormatError
from railrec.files import read_regular

PROFILE = ""  # no MCAP well-known profile applies; the encoding is protobuf
MAGIC = b"\x89MCAP0\r\n"


# =========================================================== low-level writer
_REC_HEAD = struct.Struct("<BQ")
_CHUNK_FIELDS = struct.Struct("<QQQI")
_CHUNK_INDEX_FIELDS = struct.Struct("<QQQQ")
_STATS_FIELDS = struct.Struct("<QHIIIIQQ")
_HQ = struct.Struct("<HQ")
_QQ = struct.Struct("<QQ")
_BQQ = struct.Struct("<BQQ")
_MI_HEAD = struct.Struct("<BQHI")  # MessageIndex record header + channel id + records length
_MI_ONE = struct.Struct("<BQHIQQ")  # ... with one (log_time, offset) entry
_FOOTER = struct.Struct("<BQQQI")
_DATA_END = struct.Struct("<BQI")


def _pstr(s: str) -> bytes:
    b = s.encode()
    return _U32.pack(len(b)) + b


def _record(opcode: int, content: bytes) -> bytes:
    return _REC_HEAD.pack(opcode, len(content)) + content


def _string_map(d: Mapping[str, str]) -> bytes:
    body = b"".join([_pstr(k) + _pstr(v) for k, v in d.items()])
    return _U32.pack(len(body)) + body


_SCHEMA_BYTES: dict[tuple, bytes] = {}


def schema_record_bytes(s: Schema) -> bytes:
    """Serialized Schema record, as ``Schema.write`` produces (memoised)."""
    key = (s.id, s.name, s.encoding, bytes(s.data))
    out = _SCHEMA_BYTES.get(key)
    if out is None:
        if len(_SCHEMA_BYTES) > 1024:
            _SCHEMA_BYTES.clear()
        out = _SCHEMA_BYTES[key] = _record(Opcode.SCHEMA, b"".join((
            struct.pack("<H", s.id), _pstr(s.name), _pstr(s.encoding),
            _U32.pack(len(key[3])), key[3])))
    return out


def _message_index_bytes(channel_id: int, records: list) -> bytes:
    """Serialized MessageIndex record, as ``MessageIndex.write`` produces."""
    n = len(records)
    if n == 1:
        t, o = records[0]
        return _MI_ONE.pack(Opcode.MESSAGE_INDEX, 22, channel_id, 16, t, o)
    flat = [v for r in records for v in r]
    return _MI_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 16 * n, channel_id, 16 * n) + \
        struct.pack(f"<{2 * n}Q", *flat)


def _chunk_record_head(chunk: Chunk) -> bytes:
    """Chunk record up to (excluding) its compressed data, as ``Chunk.write`` produces."""
    comp = chunk.compression.encode()
    n = len(chunk.data)
    return b"".join((_REC_HEAD.pack(Opcode.CHUNK, 40 + len(comp) + n),
                     _CHUNK_FIELDS.pack(chunk.message_start_time, chunk.message_end_time,
                                        chunk.uncompressed_size, chunk.uncompressed_crc),
                     _U32.pack(len(comp)), comp, _Q.pack(n)))


_Q = struct.Struct("<Q")
_ZSTD = threading.local()


def _zstd_compress(raw: bytes) -> bytes:
    """zstd level 3 with one compressor per thread (compressor objects are not thread-safe)."""
    c = getattr(_ZSTD, "c", None)
    if c is None:
        c = _ZSTD.c = zstandard.ZstdCompressor(level=3)
    return c.compress(raw)


class McapWriter:
    """Minimal MCAP writer that can also copy compressed chunks verbatim.

    Writes data-section and summary CRCs, chunk/message/metadata indexes,
    statistics and summary offsets, like the reference writer (records are
    serialized here with precompiled struct formats; the bytes are those of the
    ``mcap`` records' ``write``).
    """

    def __init__(self, stream: io.BufferedIOBase, compression: str = "zstd",
                 chunk_size: int = 1 << 20):
        if compression not in ("zstd", "lz4", ""):
            raise ValueError(f"{compression=} must be 'zstd', 'lz4' or ''")
        if compression == "lz4":
            import lz4.frame  # noqa: F401  # lazy: optional dependency, checked up front
        self.stream = stream
        self.compression = compression
        self.chunk_size = chunk_size
        self.crc = 0
        self.pos = 0
        self.schemas: dict[int, bytes] = {}   # id -> serialized Schema record
        self.channels: dict[int, bytes] = {}  # id -> serialized Channel record
        self.chunk_indexes: list[bytes] = []
        self.metadata_indexes: list[bytes] = []
        self.attachment_indexes: list[bytes] = []
        self.counts: dict[int, int] = {}
        self.n_messages = 0
        self.t_start: int | None = None
        self.t_end = 0
        self.n_metadata = 0
        self._reset_chunk()

    # -- plumbing
    def _emit(self, data) -> None:
        self.stream.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)

    def _reset_chunk(self) -> None:
        self.cb: list = []
        self.cb_len = 0
        self.cb_index: dict[int, list] = {}
        self.cb_start: int | None = None
        self.cb_end = 0
        self.cb_messages = 0

    def start(self, library: str) -> None:
        self._emit(MAGIC + _record(Opcode.HEADER, _pstr(PROFILE) + _pstr(library)))

    # -- chunk content
    def _add_to_chunk(self, data: bytes) -> None:
        self.cb.append(data)
        self.cb_len += len(data)

    def add_schema(self, schema: Schema) -> None:
        rec = schema_record_bytes(schema)
        self.schemas[schema.id] = rec
        self._add_to_chunk(rec)

    def add_channel(self, channel: Channel) -> None:
        self.add_channel_record(channel.id, channel_record_bytes(channel))

    def add_channel_record(self, channel_id: int, record: bytes) -> None:
        self.channels[channel_id] = record
        self._add_to_chunk(record)

    def add_message(self, channel_id: int, log_time: int, data: bytes) -> None:
        idx = self.cb_index.get(channel_id)
        if idx is None:
            idx = self.cb_index[channel_id] = []
        idx.append((log_time, self.cb_len))
        self.cb.append(MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, 0, log_time,
                                      log_time))
        self.cb.append(data)
        self.cb_len += 31 + len(data)
        self.cb_messages += 1
        self.cb_start = log_time if self.cb_start is None else min(self.cb_start, log_time)
        if log_time > self.cb_end:
            self.cb_end = log_time
        self._count(channel_id, 1, log_time, log_time)
        if self.cb_len >= self.chunk_size:
            self.end_chunk()

    def add_estimate_chunk(self, parts: list, length: int, index: list[tuple[int, int]],
                           log_time: int) -> None:
        """Write a prepared chunk: ``parts`` (record bytes, ``length`` in total) holding one
        message per channel of ``index`` [(channel_id, offset)], all at ``log_time``."""
        self.end_chunk()
        self.cb = parts
        self.cb_len = length
        self.cb_index = {cid: [(log_time, off)] for cid, off in index}
        self.cb_messages = len(index)
        if index:
            self.cb_start, self.cb_end = log_time, max(self.cb_end, log_time)
            for cid, _ in index:
                self.counts[cid] = self.counts.get(cid, 0) + 1
            self._count_span(len(index), log_time, log_time)
        self.end_chunk()

    def _count(self, channel_id: int, n: int, t0: int, t1: int) -> None:
        self.counts[channel_id] = self.counts.get(channel_id, 0) + n
        self._count_span(n, t0, t1)

    def _count_span(self, n: int, t0: int, t1: int) -> None:
        self.n_messages += n
        self.t_start = t0 if self.t_start is None else min(self.t_start, t0)
        if t1 > self.t_end:
            self.t_end = t1

    def end_chunk(self) -> None:
        """Finish the chunk in progress (if it holds any record)."""
        if self.cb_len == 0:
            return
        raw = b"".join(self.cb)
        if self.compression == "zstd":
            data = _zstd_compress(raw)
        elif self.compression == "lz4":
            import lz4.frame  # lazy: optional dependency

            data = lz4.frame.compress(raw)
        else:
            data = raw
        chunk = Chunk(compression=self.compression, data=data,
                      message_start_time=self.cb_start or 0, message_end_time=self.cb_end,
                      uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw))
        self._write_chunk(chunk, [_message_index_bytes(cid, recs)
                                  for cid, recs in self.cb_index.items()],
                          list(self.cb_index))
        self._reset_chunk()

    def _write_chunk(self, chunk: Chunk, index_records: list[bytes], index_ids: list[int]) -> None:
        start = self.pos
        head = _chunk_record_head(chunk)
        length = len(head) + len(chunk.data)
        self._emit(head)
        self._emit(chunk.data)
        mi_start = self.pos
        offsets: dict[int, int] = {}
        mi_len = 0
        for cid, rec in zip(index_ids, index_records):
            offsets[cid] = mi_start + mi_len
            mi_len += len(rec)
        if index_records:
            self._emit(b"".join(index_records))
        comp = chunk.compression.encode()
        content = b"".join((
            _CHUNK_INDEX_FIELDS.pack(chunk.message_start_time, chunk.message_end_time, start,
                                     length),
            _U32.pack(10 * len(offsets)), *[_HQ.pack(c, o) for c, o in offsets.items()],
            _Q.pack(mi_len),
            _U32.pack(len(comp)), comp, _QQ.pack(len(chunk.data), chunk.uncompressed_size)))
        self.chunk_indexes.append(_record(Opcode.CHUNK_INDEX, content))

    def copy_chunk(self, chunk: Chunk, indexes: list[MessageIndex],
                   schemas: Mapping[int, Schema], channels: Mapping[int, Channel],
                   channel_records: Mapping[int, bytes] | None = None) -> None:
        """Copy a compressed chunk and its message indexes verbatim."""
        self.end_chunk()
        for sid, sch in schemas.items():
            if sid not in self.schemas:
                self.schemas[sid] = schema_record_bytes(sch)
        for cid, ch in channels.items():
            if cid not in self.channels:
                rec = channel_records.get(cid) if channel_records else None
                self.channels[cid] = rec if rec is not None else channel_record_bytes(ch)
        for idx in indexes:
            if idx.records:
                times = [t for t, _ in idx.records]
                self._count(idx.channel_id, len(idx.records), min(times), max(times))
        self._write_chunk(chunk, [_message_index_bytes(i.channel_id, i.records) for i in indexes],
                          [i.channel_id for i in indexes])

    def copy_attachment(self, att: Attachment, record: bytes) -> None:
        """Copy an Attachment record verbatim (``record``: opcode, length and content) and
        index it in the summary."""
        self.end_chunk()
        offset = self.pos
        self._emit(record)
        self.attachment_indexes.append(_record(Opcode.ATTACHMENT_INDEX, b"".join((
            struct.pack("<QQQQQ", offset, len(record), att.log_time, att.create_time,
                        len(att.data)),
            _pstr(att.name), _pstr(att.media_type)))))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self.end_chunk()
        offset = self.pos
        rec = _record(Opcode.METADATA, _pstr(name) + _string_map(data))
        self._emit(rec)
        self.metadata_indexes.append(_record(Opcode.METADATA_INDEX,
                                             _QQ.pack(offset, len(rec)) + _pstr(name)))
        self.n_metadata += 1

    def finish(self) -> None:
        self.end_chunk()
        self._emit(_DATA_END.pack(Opcode.DATA_END, 4, self.crc))
        summary_start = self.pos
        parts: list[bytes] = []
        offsets: list[bytes] = []
        size = 0

        def group(opcode: int, records: list[bytes]) -> None:
            nonlocal size
            if not records:
                return
            blob = b"".join(records)
            parts.append(blob)
            offsets.append(_record(Opcode.SUMMARY_OFFSET,
                                   _BQQ.pack(opcode, summary_start + size, len(blob))))
            size += len(blob)

        group(Opcode.SCHEMA, [self.schemas[k] for k in sorted(self.schemas)])
        group(Opcode.CHANNEL, [self.channels[k] for k in sorted(self.channels)])
        counts = sorted(self.counts.items())
        group(Opcode.STATISTICS, [_record(Opcode.STATISTICS, b"".join((
            _STATS_FIELDS.pack(self.n_messages, len(self.schemas), len(self.channels),
                               len(self.attachment_indexes), self.n_metadata, len(self.chunk_indexes), self.t_start or 0,
                               self.t_end),
            _U32.pack(10 * len(counts)), *[_HQ.pack(c, n) for c, n in counts])))])
        group(Opcode.CHUNK_INDEX, self.chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self.attachment_indexes)
        group(Opcode.METADATA_INDEX, self.metadata_indexes)
        summary_offset_start = summary_start + size
        summary = b"".join(parts + offsets)
        footer_head = _FOOTER.pack(Opcode.FOOTER, 20, summary_start, summary_offset_start, 0)[:-4]
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self.stream.write(summary + footer_head + _U32.pack(crc) + MAGIC)


def read_file(path: str | Path) -> bytes:
    """The bytes of a passage file: a regular file only, one-line errors otherwise."""
    return read_regular(path, PassageFormatError)


# ===================================================================== reading
@dataclass
class Scan:
    """Everything a linear scan of a passage file found."""

    header: Header | None = None
    chunks: list[tuple[Chunk, list[MessageIndex]]] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    order: list[tuple[str, int]] = field(default_factory=list)  # ("chunk"|"meta"|"attach"|"msg", i)
    attachments: list[tuple[Attachment, bytes]] = field(default_factory=list)  # (record, raw bytes)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    loose_messages: list[Message] = field(default_factory=list)
    complete: bool = False
    parsed: tuple | None = field(default=None, repr=False)  # _scan_meta's result


_U32 = struct.Struct("<I")
MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # record header + Message fields before the data
_HH = struct.Struct("<HH")
_HI = struct.Struct("<HI")


def _parse_str(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise EndOfFile()
    return bytes(buf[pos:pos + n]).decode(), pos + n


_CHANNEL_FIELDS: dict[bytes, tuple] = {}


def _parse_channel(buf) -> Channel:
    """Channel record content (same result as ``Channel.read``, without per-field calls).

    Memoised on the record bytes (an archive repeats the same channels in every file);
    every call returns a new Channel with its own metadata dict.
    """
    key = bytes(buf)
    hit = _CHANNEL_FIELDS.get(key)
    if hit is None:
        cid, sid = _HH.unpack_from(buf, 0)
        topic, pos = _parse_str(buf, 4)
        enc, pos = _parse_str(buf, pos)
        md, pos = _parse_string_map(buf, pos)
        hit = (cid, sid, topic, enc, md)
        if len(_CHANNEL_FIELDS) > 65536:
            _CHANNEL_FIELDS.clear()
        _CHANNEL_FIELDS[key] = hit
    cid, sid, topic, enc, md = hit
    return Channel(id=cid, topic=topic, message_encoding=enc, metadata=dict(md), schema_id=sid)


def _parse_string_map(buf, pos: int) -> tuple[dict[str, str], int]:
    """An MCAP ``Map<string, string>`` at ``pos``: the map and the position after it."""
    (mlen,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + mlen
    md: dict[str, str] = {}
    while pos < end:
        k, pos = _parse_str(buf, pos)
        md[k], pos = _parse_str(buf, pos)
    return md, pos


def _parse_message_index(buf) -> MessageIndex:
    cid, n = _HI.unpack_from(buf, 0)
    if 6 + n > len(buf):
        raise EndOfFile()
    return MessageIndex(channel_id=cid, records=list(struct.iter_unpack("<QQ", buf[6:6 + n])))


def _parse_chunk(buf) -> Chunk:
    start, end, usize, crc = _CHUNK_FIELDS.unpack_from(buf, 0)
    comp, pos = _parse_str(buf, 28)
    (n,) = _Q.unpack_from(buf, pos)
    pos += 8
    if pos + n > len(buf):
        raise EndOfFile()
    return Chunk(compression=comp, data=bytes(buf[pos:pos + n]), message_start_time=start,
                 message_end_time=end, uncompressed_crc=crc, uncompressed_size=usize)


def _parse_metadata(buf) -> Metadata:
    name, pos = _parse_str(buf, 0)
    md, _ = _parse_string_map(buf, pos)
    return Metadata(name=name, metadata=md)


def _parse_schema(buf) -> Schema:
    (sid,) = struct.unpack_from("<H", buf, 0)
    name, pos = _parse_str(buf, 2)
    enc, pos = _parse_str(buf, pos)
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > len(buf):
        raise EndOfFile()
    return Schema(id=sid, name=name, encoding=enc, data=bytes(buf[pos:pos + n]))


_FAST_READERS = {Channel: _parse_channel, MessageIndex: _parse_message_index}
# parsers that hand anything malformed to the ``mcap`` reader (and its exact result/errors)
_FAST_READERS_CHECKED = {Chunk: _parse_chunk, Metadata: _parse_metadata, Schema: _parse_schema}


def _read_record(cls, content) -> Any:
    fast = _FAST_READERS.get(cls)
    if fast is not None:
        return fast(content)
    fast = _FAST_READERS_CHECKED.get(cls)
    if fast is not None:
        try:
            return fast(content)
        except Exception:  # malformed: let the reference reader decide
            pass
    return cls.read(ReadDataStream(io.BytesIO(content)))


_CHANNEL_BYTES: dict[tuple, bytes] = {}


def channel_record_bytes(ch: Channel) -> bytes:
    """Serialized Channel record (opcode, length, content), as ``Channel.write`` produces.

    Memoised: a batch writes the same estimate channels into every file.
    """
    key = (ch.id, ch.schema_id, ch.topic, ch.message_encoding, tuple(ch.metadata.items()))
    out = _CHANNEL_BYTES.get(key)
    if out is None:
        if len(_CHANNEL_BYTES) > 65536:
            _CHANNEL_BYTES.clear()
        out = _CHANNEL_BYTES[key] = channel_record_bytes_uncached(ch)
    return out


def channel_record_bytes_uncached(ch: Channel) -> bytes:
    def s(v: str) -> bytes:
        b = v.encode()
        return _U32.pack(len(b)) + b

    meta = b"".join(s(k) + s(v) for k, v in ch.metadata.items())
    content = b"".join((_HH.pack(ch.id, ch.schema_id), s(ch.topic), s(ch.message_encoding),
                        _U32.pack(len(meta)), meta))
    return struct.pack("<BQ", Opcode.CHANNEL, len(content)) + content


_TOP_LEVEL = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
              Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex, Opcode.METADATA: Metadata,
              Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer}


def scan_mcap(path: Path, data: bytes) -> Scan:
    """Scan the whole file: chunks (compressed), metadata, summary schemas/channels.

    Validates magic, record framing, the data-section CRC, the summary CRC and the
    closing magic. Chunk contents are not decompressed here.
    """
    if len(data) < 8 or data[:8] != MAGIC:
        raise PassageFormatError("not an MCAP file (bad magic)", path)
    out = Scan()
    view = memoryview(data)
    n = len(data)
    pos = 8
    unpack_q = struct.Struct("<Q").unpack_from
    try:
        while True:
            if pos + 9 > n:
                raise EndOfFile()
            opcode = data[pos]
            (length,) = unpack_q(data, pos + 1)
            start, end = pos + 9, pos + 9 + length
            if end > n:
                raise EndOfFile()
            cls = _TOP_LEVEL.get(opcode)
            if cls is not None:
                rec = _read_record(cls, view[start:end])
                if cls is Header:
                    out.header = rec
                elif cls is Chunk:
                    out.order.append(("chunk", len(out.chunks)))
                    out.chunks.append((rec, []))
                elif cls is MessageIndex:
                    if out.chunks:
                        out.chunks[-1][1].append(rec)
                elif cls is Metadata:
                    out.order.append(("meta", len(out.metadata)))
                    out.metadata.append(rec)
                elif cls is Schema:
                    out.schemas[rec.id] = rec
                elif cls is Channel:
                    out.channels[rec.id] = rec
                elif cls is DataEnd:
                    if rec.data_section_crc and zlib.crc32(view[:pos]) != rec.data_section_crc:
                        raise PassageFormatError("corrupt MCAP file: data section CRC mismatch",
                                                 path)
                elif cls is Footer:
                    if data[end:end + 8] != MAGIC or end + 8 != n:
                        raise PassageFormatError("corrupt MCAP file (bad closing magic)", path)
                    _check_summary_crc(path, data, rec)
                    out.complete = True
                    break
            elif opcode == Opcode.MESSAGE:
                out.order.append(("msg", len(out.loose_messages)))
                out.loose_messages.append(Message.read(ReadDataStream(io.BytesIO(view[start:end])),
                                                       length))
            elif opcode == Opcode.ATTACHMENT:
                out.order.append(("attach", len(out.attachments)))
                out.attachments.append((Attachment.read(ReadDataStream(io.BytesIO(view[start:end]))),
                                        bytes(view[pos:end])))
            elif opcode == 0:  # reserved, never a record: a zeroed or shifted region
                raise PassageFormatError(f"corrupt MCAP file: invalid record opcode 0x0 "
                                         f"at offset {pos}", path)
            # other opcodes (indexes, statistics, records of a newer MCAP version, private
            # records 0x80-0xff) are skipped, as the MCAP specification asks of readers
            pos = end
    except EndOfFile:
        if n >= 16 and data[-8:] == MAGIC:  # complete to its closing magic: not truncated
            raise PassageFormatError(
                f"corrupt MCAP file: the record at offset {pos} runs past the end of the file "
                "(a damaged length field: the file ends with its closing magic)", path) from None
        raise PassageFormatError(
            "truncated MCAP file (ends before the footer); `railrec repair` can recover "
            "what it still holds", path) from None
    except (McapError, struct.error, UnicodeDecodeError, ValueError, MemoryError) as err:
        raise PassageFormatError(f"corrupt MCAP file: {err}", path) from None
    return out


def _check_summary_crc(path: Path, data: bytes, footer: Footer) -> None:
    if footer.summary_crc == 0 or footer.summary_start == 0:
        return
    # the CRC covers the summary section and the footer up to (excluding) summary_crc
    crc = zlib.crc32(data[footer.summary_start:len(data) - 8 - 4])
    if crc != footer.summary_crc:
        raise PassageFormatError("corrupt MCAP file: summary CRC mismatch", path)


#: largest uncompressed chunk read (railrec writes ~1 MiB chunks): a damaged size field
#: must not make the reader allocate gigabytes
MAX_CHUNK_BYTES = 1 << 30


def decompress_chunk(path: Path, chunk: Chunk) -> bytes:
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise PassageFormatError(f"corrupt MCAP chunk: uncompressed size "
                                 f"{chunk.uncompressed_size} > {MAX_CHUNK_BYTES} bytes", path)
    try:
        if chunk.compression == "zstd":
            declared = zstandard.frame_content_size(chunk.data)
            if declared >= 0 and declared != chunk.uncompressed_size:
                raise PassageFormatError(
                    f"corrupt MCAP chunk: its zstd frame holds {declared} bytes, the chunk "
                    f"record says {chunk.uncompressed_size}", path)
            raw = zstandard.ZstdDecompressor().decompress(chunk.data,
                                                        max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame  # lazy: optional dependency

            raw = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            raw = chunk.data
        else:
            raise PassageFormatError(f"unsupported chunk compression {chunk.compression!r}", path)
    except (zstandard.ZstdError, RuntimeError, MemoryError) as err:  # lz4: RuntimeError
        raise PassageFormatError(f"corrupt MCAP chunk: {err or type(err).__name__}",
                                 path) from None
    if len(raw) != chunk.uncompressed_size and chunk.compression:
        raise PassageFormatError(f"corrupt MCAP chunk: {len(raw)} bytes uncompressed, the "
                                 f"chunk record says {chunk.uncompressed_size}", path)
    if chunk.uncompressed_crc and zlib.crc32(raw) != chunk.uncompressed_crc:
        raise PassageFormatError("corrupt MCAP chunk: CRC mismatch", path)
    return raw


def chunk_records(path: Path, chunk: Chunk, definitions: bool = True) -> list:
    """Records inside a chunk (Schema, Channel, Message), parsed without per-field stream calls.

    ``definitions=False`` skips the Schema/Channel records (the summary has them).
    """
    raw = decompress_chunk(path, chunk)
    view = memoryview(raw)
    out: list = []
    pos, n = 0, len(raw)
    head = struct.Struct("<BQ").unpack_from
    msg = struct.Struct("<HIQQ").unpack_from
    try:
        while pos < n:
            opcode, length = head(raw, pos)
            start, end = pos + 9, pos + 9 + length
            if end > n:
                raise PassageFormatError("corrupt MCAP chunk: record overruns the chunk", path)
            if opcode == Opcode.MESSAGE:
                cid, seq, log_time, pub = msg(raw, start)
                out.append(Message(channel_id=cid, sequence=seq, log_time=log_time,
                                   publish_time=pub, data=view[start + 22:end]))
            elif definitions and opcode == Opcode.SCHEMA:
                out.append(_read_record(Schema, view[start:end]))
            elif definitions and opcode == Opcode.CHANNEL:
                out.append(_read_record(Channel, view[start:end]))
            pos = end
    except (McapError, EndOfFile, struct.error, UnicodeDecodeError) as err:
        raise PassageFormatError(f"corrupt MCAP chunk: {err}", path) from None
    return out

