"""Passage files: MCAP reading, writing and crash-safe appending of estimates.

Layout of a passage file (see ``schemas/README.md``):

- one channel ``/sensors/<id>`` per sensor, schema ``railrec.v1.SampleBlock``
  (protobuf), dense samples in blocks of ``block_samples``;
- metadata records ``railrec.passage`` (format version, start time, source,
  railrec version), ``railrec.station`` (the station as JSON and TOML) and,
  for simulated passages, ``railrec.truth``;
- estimates as channels ``/estimates/<analyzer>/<name>`` (schema
  ``railrec.v1.Estimate``), each analyzer's in chunks of their own, plus a
  metadata record ``railrec.provenance.<analyzer>``.

All writes go to a hidden temporary file in the same directory, are fsynced
and renamed into place (``os.replace``), so a file is never half-written.
Appending copies the compressed raw chunks verbatim (no decode/re-encode):
raw channels stay byte-identical and a rewrite costs milliseconds.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import json
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import zstandard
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
from mcap.data_stream import ReadDataStream

from railrec.errors import LockedError, PassageFormatError, RailrecError, SchemaVersionError
from railrec.files import (check_same_file, keep_identity, open_regular, read_regular,
                           rewrite_target, same_file)
from railrec.log import logger
from railrec.passage import Passage, Signal
from railrec.schema import (
    ESTIMATE,
    SAMPLE_BLOCK,
    check_schema_name,
    decode_estimate,
    decode_sample_block,
    descriptor_set_bytes,
    encode_estimate,
    encode_estimate_parts as estimate_parts,
    encode_sample_block,
)
from railrec.station import Station

FORMAT_NAME = "railrec.passage"
FORMAT_VERSION = "1.0"
FORMAT_MAJOR = 1
META_PASSAGE = "railrec.passage"
META_STATION = "railrec.station"
META_TRUTH = "railrec.truth"
META_PROVENANCE = "railrec.provenance."  # + analyzer name
SENSOR_TOPIC = "/sensors/"
ESTIMATE_TOPIC = "/estimates/"
PROFILE = ""  # no MCAP well-known profile applies; the encoding is protobuf
MAGIC = b"\x89MCAP0\r\n"
TMP_PREFIX = ".railrec-tmp-"
MAX_TIME_NS = 2**64 - 1  # MCAP log times are unsigned 64-bit ns: 2554-07-21T23:34:33Z


def _railrec_version() -> str:
    from railrec import __version__

    return __version__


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


def _schema_record_bytes(s: Schema) -> bytes:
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


class _Writer:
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
            import lz4.frame  # noqa: F401  (optional dependency)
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
        rec = _schema_record_bytes(schema)
        self.schemas[schema.id] = rec
        self._add_to_chunk(rec)

    def add_channel(self, channel: Channel) -> None:
        self.add_channel_record(channel.id, _channel_record_bytes(channel))

    def add_channel_record(self, channel_id: int, record: bytes) -> None:
        self.channels[channel_id] = record
        self._add_to_chunk(record)

    def add_message(self, channel_id: int, log_time: int, data: bytes) -> None:
        idx = self.cb_index.get(channel_id)
        if idx is None:
            idx = self.cb_index[channel_id] = []
        idx.append((log_time, self.cb_len))
        self.cb.append(_MSG_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, 0, log_time,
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
            import lz4.frame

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
                self.schemas[sid] = _schema_record_bytes(sch)
        for cid, ch in channels.items():
            if cid not in self.channels:
                rec = channel_records.get(cid) if channel_records else None
                self.channels[cid] = rec if rec is not None else _channel_record_bytes(ch)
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


# ================================================================ atomic files
@contextlib.contextmanager
def atomic_output(path: str | Path, *, defer: list | None = None,
                  expect: os.stat_result | None = None) -> Iterator[io.BufferedWriter]:
    """Write to a hidden temp file next to ``path``; fsync and rename into place on success.

    On any exception the temp file is removed and an existing ``path`` is untouched.
    With ``defer`` (a list), the flushed temp file is appended as ``(tmp, path, expect)``
    instead of being synced and renamed; :func:`commit_deferred` then makes a whole group
    durable with one filesystem sync before renaming (the old file stays in place until then).

    The rules of :mod:`railrec.files` apply: a symlink is followed (its target is
    rewritten), a read-only or non-regular existing file is refused, the new file keeps the
    old one's mode (and owner/group where allowed). ``expect`` (the ``os.fstat`` of the
    locked file, see :func:`file_lock`): if ``path`` no longer names that file just before
    the rename (deleted or replaced meanwhile), nothing is renamed and
    :class:`~railrec.files.FileGoneError` is raised.
    """
    path, old = rewrite_target(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise RailrecError("output directory does not exist", directory)
    tmp = directory / f"{TMP_PREFIX}{path.name}.{os.getpid()}.{time.monotonic_ns()}"
    try:
        if old is None:
            f = open(tmp, "xb")
        else:  # private until it gets the old file's mode
            f = os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC,
                                  0o600), "wb")
    except OSError as err:
        raise RailrecError(f"cannot write: {err.strerror}", path) from None
    try:
        yield f
        f.flush()
        keep_identity(f.fileno(), old)
        if defer is not None:
            f.close()
            defer.append((tmp, path, expect))
            return
        os.fsync(f.fileno())
        f.close()
        check_same_file(path, expect)
        os.replace(tmp, path)
        _remove_dead_temps(directory, path.name)
    except OSError as err:
        _close_quietly(f)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if err.errno == errno.ENOSPC:
            raise RailrecError("cannot write: the disk is full (no space left on device); "
                               "nothing was written", path) from None
        raise RailrecError(f"cannot write: {err.strerror or err}", path) from None
    except BaseException:
        _close_quietly(f)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(directory)


def _close_quietly(f: io.BufferedWriter) -> None:
    """Close a temp file that is being discarded (its buffered bytes may not fit: ENOSPC;
    the descriptor is closed all the same)."""
    with contextlib.suppress(OSError):
        f.close()


def _remove_dead_temps(directory: Path, name: str) -> None:
    """Remove temp files of earlier writes of ``name`` whose writer process is gone.

    A killed writer (SIGKILL, power loss) leaves ``.railrec-tmp-<name>.<pid>.<ns>``; the
    next successful write of the same file removes it. A live pid (or a reused one) keeps
    its file: this never touches a write in progress. Batch runs clean whole archives.
    """
    prefix = f"{TMP_PREFIX}{name}."
    try:
        entries = [e.name for e in os.scandir(directory) if e.name.startswith(prefix)]
    except OSError:
        return
    for entry in entries:
        pid_text, _, ns = entry[len(prefix):].partition(".")
        if not (pid_text.isdigit() and ns.isdigit()) or int(pid_text) == os.getpid():
            continue
        try:
            os.kill(int(pid_text), 0)
            continue  # alive (or not ours to judge)
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError, ValueError):
            continue
        with contextlib.suppress(OSError):
            os.unlink(directory / entry)
            logger.info("removed the temporary file %s of an interrupted write", directory / entry)


def _syncfs(path: Path) -> bool:
    """Flush the whole filesystem holding ``path`` (Linux ``syncfs``); False if unavailable."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(path, os.O_RDONLY)
        try:
            return libc.syncfs(fd) == 0
        finally:
            os.close(fd)
    except (OSError, AttributeError):
        return False


def commit_deferred(staged: list[tuple[Path, Path, "os.stat_result | None"]]) -> list[Path]:
    """Make deferred temp files durable (one ``syncfs`` per filesystem), then rename them.

    A crash before the rename leaves the old files intact (and stale temp files that
    ``railrec batch`` removes); after it, every renamed file is complete on disk. A target
    that no longer names the file locked when it was staged (deleted or replaced meanwhile)
    is not renamed onto: its temp file is removed and its path is returned (``gone``).
    """
    if not staged:
        return []
    by_dev: dict[int, list[Path]] = {}
    for tmp, *_ in staged:
        by_dev.setdefault(os.stat(tmp).st_dev, []).append(tmp)
    for tmps in by_dev.values():
        if not _syncfs(tmps[0]):
            for t in tmps:
                fd = os.open(t, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
    gone: list[Path] = []
    for tmp, path, *rest in staged:
        expect = rest[0] if rest else None
        if expect is not None and not same_file(path, expect):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            gone.append(path)
            continue
        os.replace(tmp, path)
    for d in {path.parent for _, path, *_ in staged}:
        _fsync_dir(d)
    staged.clear()
    return gone


def discard_deferred(staged: list[tuple[Path, Path, "os.stat_result | None"]]) -> None:
    """Remove deferred temp files that will not be committed."""
    for tmp, *_ in staged:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    staged.clear()


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def file_lock(path: str | Path, timeout_s: float = 60.0) -> Iterator[os.stat_result]:
    """Exclusive advisory lock on a passage file (``flock`` on the file itself).

    Because rewrites replace the file's inode, the lock is re-taken if the
    path was replaced while waiting. Raises ``LockedError`` after ``timeout_s``.
    Yields the ``os.fstat`` of the locked file: pass it as ``expect`` to a rewrite so a
    file deleted meanwhile stays deleted. Regular files only (see :mod:`railrec.files`).
    """
    path = Path(path)
    deadline = time.monotonic() + timeout_s
    while True:
        fd = open_regular(path, PassageFormatError)
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as err:
                    if err.errno not in (errno.EAGAIN, errno.EACCES):
                        raise
                    if time.monotonic() > deadline:
                        raise LockedError(f"locked by another process for {timeout_s:g} s",
                                          path) from None
                    time.sleep(0.01)
            held = os.fstat(fd)
            if same_file(path, held):
                yield held
                return
        finally:
            os.close(fd)  # releases the lock


def read_file(path: str | Path) -> bytes:
    """The bytes of a passage file: a regular file only, one-line errors otherwise."""
    return read_regular(path, PassageFormatError)


# ===================================================================== reading
@dataclass
class _Scan:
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
_MSG_HEAD = struct.Struct("<BQHIQQ")  # record header + Message fields before the data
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


def _channel_record_bytes(ch: Channel) -> bytes:
    """Serialized Channel record (opcode, length, content), as ``Channel.write`` produces.

    Memoised: a batch writes the same estimate channels into every file.
    """
    key = (ch.id, ch.schema_id, ch.topic, ch.message_encoding, tuple(ch.metadata.items()))
    out = _CHANNEL_BYTES.get(key)
    if out is None:
        if len(_CHANNEL_BYTES) > 65536:
            _CHANNEL_BYTES.clear()
        out = _CHANNEL_BYTES[key] = _channel_record_bytes_uncached(ch)
    return out


def _channel_record_bytes_uncached(ch: Channel) -> bytes:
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


def _scan(path: Path, data: bytes) -> _Scan:
    """Scan the whole file: chunks (compressed), metadata, summary schemas/channels.

    Validates magic, record framing, the data-section CRC, the summary CRC and the
    closing magic. Chunk contents are not decompressed here.
    """
    if len(data) < 8 or data[:8] != MAGIC:
        raise PassageFormatError("not an MCAP file (bad magic)", path)
    out = _Scan()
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


def _decompress(path: Path, chunk: Chunk) -> bytes:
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
            import lz4.frame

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


def _chunk_records(path: Path, chunk: Chunk, definitions: bool = True) -> list:
    """Records inside a chunk (Schema, Channel, Message), parsed without per-field stream calls.

    ``definitions=False`` skips the Schema/Channel records (the summary has them).
    """
    raw = _decompress(path, chunk)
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


def _meta_json(path: Path, md: Metadata, key: str = "json") -> Any:
    try:
        return json.loads(md.metadata[key])
    except (KeyError, json.JSONDecodeError) as err:
        raise PassageFormatError(f"metadata {md.name!r}: invalid or missing {key!r}: {err}",
                                 path) from None


def _check_version(path: Path, md: Metadata, key: str) -> None:
    v = md.metadata.get(key, "")
    try:
        major = int(v.split(".")[0])
    except ValueError:
        raise PassageFormatError(f"metadata {md.name!r}: invalid {key}={v!r}", path) from None
    if major > FORMAT_MAJOR:
        raise SchemaVersionError(
            f"{md.name} {key} {v} is newer than this railrec supports ({FORMAT_MAJOR}.x); "
            "upgrade railrec", path)


def read_passage(path: str | Path, *, signals: bool = True, estimates: bool = True) -> Passage:
    """Read a passage file.

    Parameters
    ----------
    path : str or Path — the MCAP passage file
    signals : bool — decode the raw sensor channels (False: metadata + estimates only, fast)
    estimates : bool — decode the estimate channels

    Raises
    ------
    PassageFormatError — not MCAP, truncated, corrupt (CRC), missing station metadata, ...
    SchemaVersionError — written by a railrec with a newer major format/schema version.
    """
    path = Path(path)
    scan = _scan(path, read_file(path))
    return _passage_from_scan(path, scan, signals=signals, estimates=estimates)


_STATIONS: dict[str, Station] = {}


def _station_from_json(path: Path, md: Metadata) -> Station:
    """The station of a ``railrec.station`` record, memoised on its JSON text (an archive
    repeats one station in every file; Station and Sensor are frozen)."""
    text = md.metadata.get("json")
    station = _STATIONS.get(text) if isinstance(text, str) else None
    if station is None:
        try:
            station = Station.from_dict(_meta_json(path, md), strict_ids=False)
        except RailrecError as err:
            raise PassageFormatError(f"invalid station metadata: {err.message}", path) from None
        if isinstance(text, str):
            if len(_STATIONS) > 256:
                _STATIONS.clear()
            _STATIONS[text] = station
    return station


def _scan_meta(path: Path, scan: _Scan) -> tuple:
    """Station, info, truth, provenance and channel kinds of a scan (parsed once per scan)."""
    if scan.parsed is not None:
        return scan.parsed
    meta = {md.name: md for md in scan.metadata}
    if META_STATION not in meta:
        raise PassageFormatError("not a railrec passage: no 'railrec.station' metadata", path)
    if META_PASSAGE not in meta:
        raise PassageFormatError("not a railrec passage: no 'railrec.passage' metadata", path)
    _check_version(path, meta[META_PASSAGE], "format_version")
    _check_version(path, meta[META_STATION], "schema_version")
    station = _station_from_json(path, meta[META_STATION])
    pmd = meta[META_PASSAGE].metadata
    info: dict[str, Any] = _meta_json(path, meta[META_PASSAGE], "info_json") \
        if "info_json" in pmd else {}
    if not isinstance(info, dict):
        raise PassageFormatError("metadata 'railrec.passage': info_json must be a JSON object, "
                                 f"got {type(info).__name__}", path)
    try:
        info["start_time_ns"] = int(pmd["start_time_ns"])
    except (KeyError, ValueError):
        raise PassageFormatError("metadata 'railrec.passage': invalid start_time_ns", path) from None
    for k in ("source", "railrec_version", "format_version"):
        if k in pmd:
            info[k] = pmd[k]
    truth = None
    if META_TRUTH in meta:
        _check_version(path, meta[META_TRUTH], "schema_version")
        truth = _meta_json(path, meta[META_TRUTH])
        if not isinstance(truth, dict):
            raise PassageFormatError("metadata 'railrec.truth': json must be a JSON object, "
                                     f"got {type(truth).__name__}", path)
    provenance: dict[str, dict[str, Any]] = {}
    for md in scan.metadata:
        if md.name.startswith(META_PROVENANCE):
            rec = dict(md.metadata)
            if "config" in rec:
                with contextlib.suppress(json.JSONDecodeError):
                    rec["config"] = json.loads(rec["config"])
            provenance[md.name[len(META_PROVENANCE):]] = rec

    # which schema each channel uses, validated
    kinds: dict[int, str] = {}
    for sch in scan.schemas.values():
        if sch.name.startswith("railrec."):
            check_schema_name(sch.name, str(path))
    for cid, ch in scan.channels.items():
        sch = scan.schemas.get(ch.schema_id)
        if ch.topic.startswith(SENSOR_TOPIC) and sch is not None and sch.name == SAMPLE_BLOCK:
            kinds[cid] = "sensor"
        elif ch.topic.startswith(ESTIMATE_TOPIC) and sch is not None and sch.name == ESTIMATE:
            kinds[cid] = "estimate"
    scan.parsed = (station, info, truth, provenance, kinds)
    return scan.parsed


def _passage_from_scan(path: Path, scan: _Scan, *, signals: bool, estimates: bool) -> Passage:
    """Build a Passage from a scan. The metadata are parsed once per scan: passages built
    from the same scan share ``truth`` and the provenance records (``info`` is copied)."""
    station, info, truth, provenance, kinds = _scan_meta(path, scan)
    info = dict(info)
    provenance = dict(provenance)

    blocks: dict[int, list[tuple[int, int, float, np.ndarray]]] = {}
    est: dict[str, dict[str, Any]] = {}
    for chunk, indexes in scan.chunks:
        ids = {i.channel_id for i in indexes}
        want = any((kinds.get(c) == "sensor" and signals) or (kinds.get(c) == "estimate" and estimates)
                   for c in ids) or not indexes
        if not want:
            continue
        for rec in _chunk_records(path, chunk, definitions=False):
            _take_message(path, rec, kinds, scan.channels, blocks, est, signals, estimates)
    for rec in scan.loose_messages:
        _take_message(path, rec, kinds, scan.channels, blocks, est, signals, estimates)

    sigs: list[Signal] = []
    if signals:
        by_id = {scan.channels[cid].topic[len(SENSOR_TOPIC):]: cid for cid in blocks}
        for sensor in station.sensors:
            cid = by_id.get(sensor.id)
            if cid is None:
                raise PassageFormatError(f"no channel for sensor {sensor.id!r}", path)
            parts = sorted(blocks[cid], key=lambda b: b[0])
            fs = parts[0][2]
            expected = 0
            for first, _, bfs, arr in parts:
                if first != expected or bfs != fs:
                    raise PassageFormatError(
                        f"channel {SENSOR_TOPIC}{sensor.id}: sample blocks are not contiguous "
                        f"(expected index {expected}, got {first})", path)
                expected += len(arr)
            samples = np.concatenate([b[3] for b in parts])
            sigs.append(Signal(sensor=sensor, fs=fs, t0_ns=parts[0][1], samples=samples))
    if "duration_s" not in info:
        info["duration_s"] = max((s.duration_s for s in sigs), default=0.0)
    return Passage(station=station, signals=sigs, info=info, truth=truth, estimates=est,
                   provenance=provenance)


def _take_message(path, rec, kinds, channels, blocks, est, signals, estimates) -> None:
    kind = kinds.get(rec.channel_id)
    if kind == "sensor" and signals:
        try:
            t0, fs, first, _unit, arr = decode_sample_block(rec.data)
        except ValueError as err:
            raise PassageFormatError(f"corrupt sample block on {channels[rec.channel_id].topic}: "
                                     f"{err}", path) from None
        blocks.setdefault(rec.channel_id, []).append((first, t0, fs, arr))
    elif kind == "estimate" and estimates:
        topic = channels[rec.channel_id].topic[len(ESTIMATE_TOPIC):]
        analyzer, _, name = topic.partition("/")
        try:
            _name, value, _unit = decode_estimate(rec.data)
        except Exception as err:  # protobuf DecodeError, JSON errors
            raise PassageFormatError(f"corrupt estimate on {topic}: {err}", path) from None
        est.setdefault(analyzer, {})[name] = value


# ===================================================================== writing
def _station_metadata(station: Station) -> dict[str, str]:
    return {"schema_version": FORMAT_VERSION,
            "json": json.dumps(station.to_dict(), separators=(",", ":")),
            "toml": station.to_toml()}


def _passage_metadata(passage: Passage) -> dict[str, str]:
    info = dict(passage.info)
    start = int(info.pop("start_time_ns", passage.start_time_ns))
    source = str(info.pop("source", "measured"))
    info.pop("railrec_version", None)
    info.pop("format_version", None)
    info.setdefault("duration_s", passage.duration_s)
    from datetime import datetime, timezone

    iso = datetime.fromtimestamp(start / 1e9, tz=timezone.utc).isoformat()
    return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
            "start_time_ns": str(start), "start_time": iso, "source": source,
            "railrec_version": _railrec_version(),
            "info_json": json.dumps(_jsonable(info), separators=(",", ":"))}


def _jsonable(v: Any) -> Any:
    from railrec.jsonutil import to_jsonable

    return to_jsonable(v)


_EST_CHANNELS: dict[tuple, list[tuple[int, bytes]]] = {}


def _estimate_channel_records(analyzer: str, names: tuple[str, ...], schema_id: int,
                              first_channel: int, version: str) -> list[tuple[int, bytes]]:
    """[(channel id, serialized Channel record)] of an analyzer's estimate channels, memoised:
    a batch writes the same estimate names with the same ids into every file."""
    key = (analyzer, names, schema_id, first_channel, version)
    out = _EST_CHANNELS.get(key)
    if out is None:
        out = []
        for i, name in enumerate(names):
            if not name or name.startswith("/") or "//" in name:
                raise ValueError(f"invalid estimate name {name!r} of analyzer {analyzer!r}")
            ch = Channel(id=first_channel + i, topic=f"{ESTIMATE_TOPIC}{analyzer}/{name}",
                         message_encoding="protobuf", schema_id=schema_id,
                         metadata={"analyzer": analyzer, "version": version})
            out.append((ch.id, _channel_record_bytes_uncached(ch)))
        if len(_EST_CHANNELS) > 4096:
            _EST_CHANNELS.clear()
        _EST_CHANNELS[key] = out
    return out


def _write_estimate_chunk(w: _Writer, analyzer: str, values: Mapping[str, Any],
                          schema_id: int, next_channel: int, log_time: int,
                          version: str = "") -> int:
    """Write one analyzer's estimates as a self-contained chunk; return the next free channel id.

    The chunk content (schema, then channel + message per estimate) is assembled in one list
    of parts; array values enter it without an intermediate copy.
    """
    names = tuple(values)
    records = _estimate_channel_records(analyzer, names, schema_id, next_channel, version)
    schema = Schema(id=schema_id, name=ESTIMATE, encoding="protobuf", data=descriptor_set_bytes())
    schema_rec = _schema_record_bytes(schema)
    parts: list = [schema_rec]
    length = len(schema_rec)
    index: list[tuple[int, int]] = []
    pack = _MSG_HEAD.pack
    for (cid, ch_rec), value in zip(records, values.values()):
        parts.append(ch_rec)
        length += len(ch_rec)
        mparts, mlen = estimate_parts(names[len(index)], value)
        index.append((cid, length))
        parts.append(pack(Opcode.MESSAGE, 22 + mlen, cid, 0, log_time, log_time))
        parts.extend(mparts)
        length += 31 + mlen
        if length >= w.chunk_size and len(index) < len(names):
            # the writer would split this chunk: take the record-by-record path
            _write_estimate_chunk_records(w, values, schema, records, log_time)
            return next_channel + len(names)
    w.end_chunk()
    w.schemas[schema_id] = schema_rec
    w.channels.update(records)
    w.add_estimate_chunk(parts, length, index, log_time)
    return next_channel + len(names)


def _write_estimate_chunk_records(w: _Writer, values: Mapping[str, Any], schema: Schema,
                                  records: list[tuple[int, bytes]], log_time: int) -> None:
    """Record-by-record variant (a chunk that outgrows ``chunk_size`` is split like that)."""
    w.end_chunk()
    w.add_schema(schema)
    for (cid, ch_rec), (name, value) in zip(records, values.items()):
        w.add_channel_record(cid, ch_rec)
        w.add_message(cid, log_time, encode_estimate(name, value))
    w.end_chunk()


def _provenance_metadata(analyzer: str, prov: Mapping[str, Any]) -> dict[str, str]:
    from railrec.jsonutil import compact_json

    out = {"schema_version": FORMAT_VERSION, "analyzer": analyzer}
    for k, v in prov.items():
        out[k] = v if isinstance(v, str) else compact_json(v, sort_keys=True)
    out.setdefault("railrec_version", _railrec_version())
    return out


def write_passage(passage: Passage, path: str | Path, *, compression: str = "zstd",
                  block_samples: int = 1000, float64: bool = False,
                  chunk_size: int = 1 << 20) -> None:
    """Write a passage (signals, metadata, truth, estimates) to ``path`` atomically.

    Parameters
    ----------
    passage : Passage — what to write
    path : str or Path — output file (replaced atomically; never half-written)
    compression : str — chunk compression: "zstd" (default), "lz4" or "" (none)
    block_samples : int — samples per SampleBlock message
    float64 : bool — store samples as float64 instead of float32
    chunk_size : int — uncompressed chunk size target in bytes
    """
    if block_samples < 1:
        raise ValueError(f"{block_samples=} must be >= 1")
    path = Path(path)
    for t, what in [(passage.start_time_ns, "start time")] + [
            (s.t0_ns, f"start of signal {s.sensor.id!r}") for s in passage.signals] + [
            (s.t0_ns + max(len(s.samples) - 1, 0) * 1e9 / s.fs, f"end of signal {s.sensor.id!r}")
            for s in passage.signals]:
        if not 0 <= t <= MAX_TIME_NS:
            raise RailrecError(f"{what} {t:.0f} ns is outside 1970..2554-07-21 (MCAP times are "
                               "unsigned 64-bit ns since the Unix epoch)", path)
    with atomic_output(path) as f:
        w = _Writer(f, compression=compression, chunk_size=chunk_size)
        w.start(f"railrec {_railrec_version()}")
        w.add_metadata(META_PASSAGE, _passage_metadata(passage))
        w.add_metadata(META_STATION, _station_metadata(passage.station))
        if passage.truth is not None:
            w.add_metadata(META_TRUTH, {"schema_version": FORMAT_VERSION,
                                        "json": json.dumps(_jsonable(passage.truth),
                                                           separators=(",", ":"))})
        w.add_schema(Schema(id=1, name=SAMPLE_BLOCK, encoding="protobuf",
                            data=descriptor_set_bytes()))
        order = {s.id: i for i, s in enumerate(passage.station.sensors)}
        sigs = sorted(passage.signals, key=lambda s: order.get(s.sensor.id, len(order)))
        cids = []
        for i, s in enumerate(sigs):
            ch = Channel(id=i + 1, topic=f"{SENSOR_TOPIC}{s.sensor.id}", message_encoding="protobuf",
                         schema_id=1, metadata={
                             "sensor_id": s.sensor.id, "kind": s.sensor.kind,
                             "rail": s.sensor.rail, "position_m": repr(s.sensor.position_m),
                             "unit": s.sensor.si_unit, "fs_hz": repr(float(s.fs)),
                             "n_samples": str(len(s.samples))})
            w.add_channel(ch)
            cids.append(ch.id)
        # interleave blocks of all channels in time order
        events = []
        for s, cid in zip(sigs, cids):
            n = len(s.samples)
            for first in range(0, max(n, 1), block_samples):
                t = s.t0_ns + round(first * 1e9 / s.fs)
                events.append((t, cid, first, s))
        events.sort(key=lambda e: (e[0], e[1]))
        unit = {cid: s.sensor.si_unit for s, cid in zip(sigs, cids)}
        for t, cid, first, s in events:
            block = s.samples[first:first + block_samples]
            w.add_message(cid, t, encode_sample_block(t, s.fs, first, unit[cid], block, float64))
        w.end_chunk()
        next_cid = len(cids) + 1
        for analyzer, values in passage.estimates.items():
            prov = passage.provenance.get(analyzer, {})
            next_cid = _write_estimate_chunk(w, analyzer, values, 2, next_cid, passage.start_time_ns,
                                             str(prov.get("version", "")))
            if analyzer in passage.provenance:
                w.add_metadata(META_PROVENANCE + analyzer,
                               _provenance_metadata(analyzer, passage.provenance[analyzer]))
        w.finish()


def append_estimates(path: str | Path, analyzer: str, estimates: Mapping[str, Any],
                     provenance: Mapping[str, Any], *, lock_timeout_s: float = 60.0) -> None:
    """Add (or replace) one analyzer's estimates in a passage file, crash-safely.

    Compressed raw chunks are copied verbatim (raw channels byte-identical);
    the analyzer's previous estimate chunks and provenance are dropped; the
    new estimates go into a chunk of their own. The file is locked meanwhile.
    """
    replace_many(path, {analyzer: (estimates, provenance)}, lock_timeout_s=lock_timeout_s)


def raw_digest(scan: _Scan) -> str:
    """Digest of a file's raw inputs: station metadata and the raw chunks' CRCs and sizes.

    Cheap (no decompression): chunk CRCs cover the uncompressed content.
    """
    import hashlib

    h = hashlib.sha256()
    for md in scan.metadata:
        if md.name == META_STATION:
            h.update(md.metadata.get("json", "").encode())
    sensor_ids = {cid for cid, ch in scan.channels.items() if ch.topic.startswith(SENSOR_TOPIC)}
    for chunk, indexes in scan.chunks:
        if {i.channel_id for i in indexes} & sensor_ids:
            h.update(struct.pack("<IQQQ", chunk.uncompressed_crc, chunk.uncompressed_size,
                                 chunk.message_start_time, chunk.message_end_time))
    return h.hexdigest()[:32]


def replace_many(path: str | Path, updates: Mapping[str, tuple[Mapping[str, Any], Mapping[str, Any]]],
                 *, lock_timeout_s: float = 60.0, lock: bool = True,
                 scan: "_Scan | None" = None, defer: list | None = None,
                 expect: os.stat_result | None = None) -> None:
    """Replace the estimates of several analyzers in one rewrite (see :func:`append_estimates`).

    ``lock=False`` when the caller already holds :func:`file_lock` (then ``scan`` may be the
    caller's scan of the current file content); ``defer`` as in :func:`atomic_output`
    (only with ``lock=False``: the caller holds the lock until :func:`commit_deferred`).
    ``expect``: with ``lock=False``, what the caller's :func:`file_lock` yielded; the file
    is not written back if it was deleted or replaced meanwhile (``FileGoneError``).
    """
    if defer is not None and lock:
        raise ValueError("defer requires lock=False (hold the lock until the commit)")
    path = Path(path)
    if not updates:
        return
    for name in updates:
        if not name or "/" in name:
            raise ValueError(f"invalid analyzer name {name!r}")
    ctx = file_lock(path, timeout_s=lock_timeout_s) if lock else contextlib.nullcontext()
    with ctx as held:
        if lock:
            expect = held
        if scan is None or lock:
            scan = _scan(path, read_file(path))
        if not scan.complete:
            raise PassageFormatError("incomplete MCAP file", path)
        meta_names = {m.name for m in scan.metadata}
        if META_STATION not in meta_names or META_PASSAGE not in meta_names:
            raise PassageFormatError("not a railrec passage: missing railrec metadata", path)
        passage_md = next(m for m in scan.metadata if m.name == META_PASSAGE)
        _check_version(path, passage_md, "format_version")
        _scan_meta(path, scan)  # a passage that does not read back is not rewritten
        try:
            start_ns = int(passage_md.metadata.get("start_time_ns", "0"))
        except ValueError:
            raise PassageFormatError("metadata 'railrec.passage': invalid start_time_ns",
                                     path) from None
        dropped_prefixes = tuple(f"{ESTIMATE_TOPIC}{a}/" for a in updates)
        drop_ids = {cid for cid, ch in scan.channels.items() if ch.topic.startswith(dropped_prefixes)}
        with atomic_output(path, defer=defer, expect=expect) as f:
            w = _Writer(f)
            w.start(scan.header.library if scan.header else f"railrec {_railrec_version()}")
            loose_defs: set[tuple[str, int]] = set()
            for kind, i in scan.order:
                if kind == "attach":
                    w.copy_attachment(*scan.attachments[i])
                    continue
                if kind == "msg":  # an unchunked message of another writer: kept, chunked
                    _add_loose_message(w, scan, scan.loose_messages[i], loose_defs)
                    continue
                if kind == "meta":
                    md = scan.metadata[i]
                    if md.name.startswith(META_PROVENANCE) and \
                            md.name[len(META_PROVENANCE):] in updates:
                        continue
                    w.add_metadata(md.name, md.metadata)
                    continue
                chunk, indexes = scan.chunks[i]
                ids = {idx.channel_id for idx in indexes}
                if ids and ids <= drop_ids:
                    continue  # an old estimate chunk of a replaced analyzer
                if not (ids & drop_ids):
                    used_ch = {c: scan.channels[c] for c in ids if c in scan.channels}
                    used_sc = {ch.schema_id: scan.schemas[ch.schema_id] for ch in used_ch.values()
                               if ch.schema_id in scan.schemas}
                    w.copy_chunk(chunk, indexes, used_sc, used_ch)
                    continue
                # mixed chunk (not written by railrec): re-add the messages we keep
                for rec in _chunk_records(path, chunk):
                    if isinstance(rec, Schema):
                        w.add_schema(rec)
                    elif isinstance(rec, Channel) and rec.id not in drop_ids:
                        w.add_channel(rec)
                    elif isinstance(rec, Message) and rec.channel_id not in drop_ids:
                        w.add_message(rec.channel_id, rec.log_time, rec.data)
                w.end_chunk()
            est_schema = next((s.id for s in scan.schemas.values() if s.name == ESTIMATE),
                              max(scan.schemas, default=0) + 1)
            next_cid = max(scan.channels, default=0) + 1
            for analyzer, (values, prov) in updates.items():
                next_cid = _write_estimate_chunk(w, analyzer, values, est_schema, next_cid,
                                                 start_ns, str(prov.get("version", "")))
                w.add_metadata(META_PROVENANCE + analyzer, _provenance_metadata(analyzer, prov))
            w.finish()


def _add_loose_message(w: _Writer, scan: _Scan, msg: Message, done: set[tuple[str, int]]) -> None:
    ch = scan.channels.get(msg.channel_id)
    if ch is None:
        return  # a message of an undeclared channel cannot be kept meaningfully
    if ch.schema_id and ("s", ch.schema_id) not in done and ch.schema_id in scan.schemas:
        w.add_schema(scan.schemas[ch.schema_id])
        done.add(("s", ch.schema_id))
    if ("c", ch.id) not in done:
        w.add_channel(ch)
        done.add(("c", ch.id))
    w.add_message(msg.channel_id, msg.log_time, msg.data)


def raw_message_bytes(path: str | Path) -> dict[str, list[tuple[int, bytes]]]:
    """All raw sensor messages as {topic: [(log_time, data), ...]} (for integrity checks)."""
    path = Path(path)
    scan = _scan(path, read_file(path))
    out: dict[str, list[tuple[int, bytes]]] = {}
    for chunk, _ in scan.chunks:
        for rec in _chunk_records(path, chunk):
            if isinstance(rec, Message):
                topic = scan.channels[rec.channel_id].topic
                if topic.startswith(SENSOR_TOPIC):
                    out.setdefault(topic, []).append((rec.log_time, bytes(rec.data)))
    return out


def channel_topics(path: str | Path) -> dict[str, dict[str, Any]]:
    """Channels of a file from its summary: {topic: {"schema", "encoding", "messages", "metadata"}}."""
    path = Path(path)
    scan = _scan(path, read_file(path))
    counts: dict[int, int] = {}
    for _, indexes in scan.chunks:
        for idx in indexes:
            counts[idx.channel_id] = counts.get(idx.channel_id, 0) + len(idx.records)
    return {ch.topic: {"schema": scan.schemas[ch.schema_id].name if ch.schema_id in scan.schemas
                       else "", "encoding": ch.message_encoding,
                       "messages": counts.get(cid, 0), "metadata": dict(ch.metadata)}
            for cid, ch in sorted(scan.channels.items())}
