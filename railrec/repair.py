"""Recover what a truncated or crashed MCAP recording still holds.

A recorder that crashes (power loss, SIGKILL, full disk) leaves an MCAP file
without its summary section and usually with a half-written last chunk.
:func:`repair` scans the file linearly from the start with mcap's
:class:`~mcap.stream_reader.StreamReader`, keeps every record that is complete
and whose CRC checks out (schemas, channels, messages inside intact chunks,
metadata, attachments), stops at the first broken or incomplete record, and
writes the survivors into a new, valid, indexed MCAP file.

The output is written crash-safely (temporary file in the same directory,
``fsync``, ``os.replace``) and the input is never overwritten unless asked.
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.records import (Attachment, Channel, Chunk, DataEnd, Footer, Header, Message,
                          Metadata, Schema, Statistics)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from railrec.errors import RailrecError
from railrec.files import atomic_output, open_regular
from railrec.log import logger
from railrec.mcapio import read_passage
from railrec.mcapio.records import MAGIC  # MCAP magic bytes at the start and the end of every file


class RepairError(RailrecError):
    """The file cannot be repaired (not an MCAP file, output would overwrite the input, ...)."""


@dataclass
class RepairReport:
    """What :func:`repair` saved and lost.

    Parameters
    ----------
    input : str — path of the damaged file
    output : str — path of the new file
    intact : bool — the input was already complete (footer reached, nothing broken)
    messages_saved, chunks_saved, metadata_saved, attachments_saved : int — records copied
    channels_saved, schemas_saved : int — channel and schema records copied
    messages_lost, chunks_lost, metadata_lost : int or None — records known to be lost;
        ``None`` when unknown (a truncated file has no summary section to count against)
    bytes_total : int — size of the input in bytes
    bytes_recovered : int — offset in bytes of the end of the last intact record
    reason : str or None — why the scan stopped early (None when the file was intact)
    topics : dict — messages saved per channel topic
    passage_ok : bool or None — the output reads back as a railrec passage
    passage_error : str or None — why it does not (e.g. the station metadata was lost)
    """

    input: str
    output: str
    intact: bool = False
    messages_saved: int = 0
    chunks_saved: int = 0
    metadata_saved: int = 0
    attachments_saved: int = 0
    channels_saved: int = 0
    schemas_saved: int = 0
    messages_lost: int | None = None
    chunks_lost: int | None = None
    metadata_lost: int | None = None
    bytes_total: int = 0
    bytes_recovered: int = 0
    reason: str | None = None
    topics: dict[str, int] = field(default_factory=dict)
    passage_ok: bool | None = None
    passage_error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The report as a JSON-able dict."""
        return asdict(self)

    def summary(self) -> str:
        """A short human-readable account (a few lines)."""

        def lost(n: int | None) -> str:
            return "unknown" if n is None else str(n)

        state = "intact" if self.intact else f"damaged ({self.reason})"
        lines = [
            f"{self.input}: {state}",
            f"  saved: {self.messages_saved} messages in {self.chunks_saved} chunks, "
            f"{self.metadata_saved} metadata, {self.attachments_saved} attachments, "
            f"{self.channels_saved} channels",
            f"  lost: {lost(self.messages_lost)} messages, {lost(self.chunks_lost)} chunks, "
            f"{lost(self.metadata_lost)} metadata; "
            f"{self.bytes_total - self.bytes_recovered} of {self.bytes_total} bytes unreadable",
            f"  written: {self.output}"
            + ("" if self.passage_ok is None else
               (" (valid passage)" if self.passage_ok else f" (not a complete passage: "
                                                           f"{self.passage_error})")),
        ]
        return "\n".join(lines)


class _StrictStream:
    """File wrapper whose ``read(n)`` raises ``EndOfFile`` instead of returning fewer bytes.

    mcap's ``ReadDataStream`` only detects the end of the file on an empty read; a
    record cut in the middle would otherwise be parsed from a short buffer.
    """

    def __init__(self, f: IO[bytes]):
        self._f = f

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n >= 0 and len(data) != n:
            raise EndOfFile()
        return data

    def tell(self) -> int:
        return self._f.tell()


def default_output(path: str | Path) -> Path:
    """``<dir>/<stem>.repaired.mcap`` for ``<dir>/<stem>.mcap``."""
    p = Path(path)
    stem = p.name[:-5] if p.name.endswith(".mcap") else p.name
    return p.with_name(f"{stem}.repaired.mcap")


def _tail_statistics(f: IO[bytes], size: int) -> Any | None:
    """The Statistics record of an intact summary section at the end of the file, else None."""
    footer_len = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
    if size < len(MAGIC) * 2 + footer_len:
        return None
    try:
        f.seek(size - len(MAGIC))
        if f.read(len(MAGIC)) != MAGIC:
            return None
        f.seek(size - len(MAGIC) - footer_len)
        raw = f.read(footer_len)
        if raw[0] != Opcode.FOOTER:
            return None
        footer = Footer.read(ReadDataStream(io.BytesIO(raw[9:])))
        if not (0 < footer.summary_start < size):
            return None
        f.seek(footer.summary_start)
        summary = f.read(size - len(MAGIC) - footer_len - footer.summary_start)
        pos = 0
        while pos + 9 <= len(summary):
            opcode = summary[pos]
            (length,) = struct.unpack_from("<Q", summary, pos + 1)
            body = summary[pos + 9: pos + 9 + length]
            if len(body) != length:
                return None
            if opcode == Opcode.STATISTICS:
                return Statistics.read(ReadDataStream(io.BytesIO(body)))
            pos += 9 + length
    except Exception:  # noqa: BLE001 - a damaged tail simply means "no statistics"
        return None
    return None


def repair(path: str | Path, out: str | Path | None = None, *, overwrite: bool = False,
           check_passage: bool = True) -> RepairReport:
    """Copy every intact record of a damaged MCAP file into a new valid file.

    Parameters
    ----------
    path : str or Path — the damaged (truncated, crashed, corrupted) MCAP file
    out : str or Path, optional — output file; default ``<name>.repaired.mcap`` next to it
    overwrite : bool — allow ``out`` to be the input file itself (replaced atomically)
    check_passage : bool — try to read the output as a railrec passage and report the result

    Returns
    -------
    RepairReport — counts of saved and lost records, where and why the scan stopped

    Raises
    ------
    RepairError — the input does not exist, is not a regular file or not an MCAP file, no
        channel record survives (nothing is written then), or ``out`` is the input and
        ``overwrite`` is False
    """
    src = Path(path)
    dst = default_output(src) if out is None else Path(out)
    fd = open_regular(src, RepairError, missing="no such file")
    try:
        same = dst.resolve() == src.resolve()
    except (OSError, RuntimeError):
        same = False
    if same and not overwrite:
        os.close(fd)
        raise RepairError(f"output {str(dst)!r} is the input; pass overwrite=True (CLI: "
                          f"--in-place) to replace it", src)
    size = os.fstat(fd).st_size
    report = RepairReport(input=str(src), output=str(dst), bytes_total=size)

    with os.fdopen(fd, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise RepairError("not an MCAP file (bad magic bytes)", src)
        f.seek(0)
        stats = _tail_statistics(f, size)
        f.seek(0)

        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        new_schema: dict[int, int] = {}
        new_channel: dict[int, int] = {}
        compression = CompressionType.ZSTD
        profile, library = "", ""
        reached_end = False

        def commit(writer: Writer, records: list[Any]) -> None:
            for rec in records:
                if isinstance(rec, Schema):
                    if rec.id not in schemas:
                        schemas[rec.id] = rec
                        new_schema[rec.id] = writer.register_schema(rec.name, rec.encoding,
                                                                    rec.data)
                        report.schemas_saved += 1
                elif isinstance(rec, Channel):
                    if rec.id not in channels:
                        channels[rec.id] = rec
                        sid = new_schema.get(rec.schema_id, 0)
                        new_channel[rec.id] = writer.register_channel(
                            rec.topic, rec.message_encoding, sid, dict(rec.metadata))
                        report.channels_saved += 1
                elif isinstance(rec, Message):
                    cid = new_channel.get(rec.channel_id)
                    if cid is None:  # its channel record was lost: the message is unusable
                        continue
                    writer.add_message(cid, rec.log_time, rec.data, rec.publish_time,
                                       rec.sequence)
                    report.messages_saved += 1
                    topic = channels[rec.channel_id].topic
                    report.topics[topic] = report.topics.get(topic, 0) + 1
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
                    report.metadata_saved += 1
                elif isinstance(rec, Attachment):
                    writer.add_attachment(rec.create_time, rec.log_time, rec.name,
                                          rec.media_type, rec.data)
                    report.attachments_saved += 1

        strict = _StrictStream(f)
        reader = StreamReader(strict, emit_chunks=True,  # type: ignore[arg-type]
                              validate_crcs=True, record_size_limit=max(size, 1))
        records = reader.records
        first: list[Any] = []
        # the header comes first; read it before opening the writer to keep the profile
        try:
            rec = next(records)
            if isinstance(rec, Header):
                profile, library = rec.profile, rec.library
                report.bytes_recovered = strict.tell()
            else:
                first.append(rec)
        except StopIteration:
            pass
        except (EndOfFile, McapError, struct.error, ValueError, OverflowError, MemoryError) as err:
            report.reason = f"broken header: {str(err) or type(err).__name__}"

        with atomic_output(dst) as fo:
            writer = Writer(fo, compression=compression)
            writer.start(profile=profile,
                         library=f"{library} (repaired by railrec)".strip())
            if report.reason is None:
                try:
                    for rec in _chain(first, records):
                        if isinstance(rec, Chunk):
                            try:
                                inner = breakup_chunk(rec, validate_crc=True)
                            except Exception as err:  # noqa: BLE001 - zstd/lz4/CRC errors
                                report.reason = (f"broken chunk at byte "
                                                 f"{report.bytes_recovered}: {err}")
                                break
                            commit(writer, inner)
                            report.chunks_saved += 1
                            writer.flush()  # keep the original chunk boundaries
                        elif isinstance(rec, (DataEnd, Footer)):
                            reached_end = True
                            report.bytes_recovered = strict.tell()
                            break
                        elif isinstance(rec, (Schema, Channel, Message, Metadata,
                                              Attachment)):
                            commit(writer, [rec])
                        # message indexes, chunk indexes, statistics: rebuilt by the writer
                        report.bytes_recovered = strict.tell()
                except (EndOfFile, RecordLengthLimitExceeded):
                    report.reason = (f"truncated: the record at byte {report.bytes_recovered} "
                                     f"runs past the end of the file ({size} bytes)")
                except CRCValidationError as err:
                    report.reason = f"CRC mismatch at byte {report.bytes_recovered}: {err}"
                except (McapError, struct.error, ValueError, OverflowError, MemoryError,
                        KeyError, IndexError) as err:
                    report.reason = (f"unreadable record at byte {report.bytes_recovered}: "
                                     f"{str(err) or type(err).__name__}")
                if not reached_end and report.reason is None:
                    report.reason = "no data-end record (recording did not finish)"
            if report.channels_saved == 0:  # an empty file would only hide the damage
                raise RepairError("nothing to recover: no channel record survives"
                                  + (f" ({report.reason})" if report.reason else "")
                                  + "; nothing written", src)
            writer.finish()

    report.intact = reached_end and report.reason is None
    if report.intact:  # the summary section after data-end only holds derived indexes
        report.bytes_recovered = size
    if stats is not None:
        report.messages_lost = max(0, stats.message_count - report.messages_saved)
        report.chunks_lost = max(0, stats.chunk_count - report.chunks_saved)
        report.metadata_lost = max(0, stats.metadata_count - report.metadata_saved)
    elif report.intact:
        report.messages_lost = report.chunks_lost = report.metadata_lost = 0
    if check_passage:
        try:
            read_passage(dst)
            report.passage_ok = True
        except ImportError:  # pragma: no cover - reader not available
            report.passage_ok = None
        except Exception as err:  # noqa: BLE001 - any reason the passage is incomplete
            report.passage_ok = False
            report.passage_error = str(err).splitlines()[0] if str(err) else type(err).__name__
    logger.info("repair %s: saved %d messages, %d chunks, %d metadata -> %s", src,
                report.messages_saved, report.chunks_saved, report.metadata_saved, dst)
    return report


def _chain(first: list[Any], rest: Any) -> Any:
    yield from first
    yield from rest


__all__ = ["RepairError", "RepairReport", "default_output", "repair"]
