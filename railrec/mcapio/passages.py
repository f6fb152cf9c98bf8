"""The passage mapping: a :class:`~railrec.passage.Passage` as MCAP channels, messages and metadata.

Layout of a passage file (see ``schemas/README.md``):

- one channel ``/sensors/<id>`` per sensor, schema ``railrec.v1.SampleBlock``
  (protobuf), dense samples in blocks of ``block_samples``;
- metadata records ``railrec.passage`` (format version, start time, source,
  railrec version), ``railrec.station`` (the station as JSON and TOML) and,
  for simulated passages, ``railrec.truth``;
- estimates as channels ``/estimates/<analyzer>/<name>`` (schema
  ``railrec.v1.Estimate``), each analyzer's in chunks of their own, plus a
  metadata record ``railrec.provenance.<analyzer>``.

All writes go through :func:`railrec.files.atomic_output` (temp file, fsync, rename), so a
file is never half-written. Appending copies the compressed raw chunks verbatim (no
decode/re-encode): raw channels stay byte-identical and a rewrite costs milliseconds.
The records themselves are :mod:`railrec.mcapio.records`.
"""

from __future__ import annotations

import contextlib
import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema

from railrec._version import __version__
from railrec.errors import PassageFormatError, RailrecError, SchemaVersionError
from railrec.files import atomic_output, file_lock
from railrec.jsonutil import compact_json, to_jsonable
from railrec.mcapio.records import (
    MESSAGE_HEAD,
    McapWriter,
    Scan,
    channel_record_bytes_uncached,
    chunk_records,
    read_file,
    scan_mcap,
    schema_record_bytes,
)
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
MAX_TIME_NS = 2**64 - 1  # MCAP log times are unsigned 64-bit ns: 2554-07-21T23:34:33Z


def railrec_version() -> str:
    """The railrec version written into a file's header and metadata."""
    return __version__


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
    scan = scan_mcap(path, read_file(path))
    return passage_from_scan(path, scan, signals=signals, estimates=estimates)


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


def _scan_meta(path: Path, scan: Scan) -> tuple:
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


def passage_from_scan(path: Path, scan: Scan, *, signals: bool, estimates: bool) -> Passage:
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
        for rec in chunk_records(path, chunk, definitions=False):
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
def station_json(station: Station) -> str:
    """The station as stored in the ``railrec.station`` record (compact JSON)."""
    return json.dumps(station.to_dict(), separators=(",", ":"))


def station_metadata(station: Station) -> dict[str, str]:
    """The ``railrec.station`` metadata record of a passage file."""
    return {"schema_version": FORMAT_VERSION, "json": station_json(station),
            "toml": station.to_toml()}


def passage_metadata(passage: Passage) -> dict[str, str]:
    """The ``railrec.passage`` metadata record of a passage file (format, start time, source,
    railrec version, the passage info as JSON)."""
    info = dict(passage.info)
    start = int(info.pop("start_time_ns", passage.start_time_ns))
    source = str(info.pop("source", "measured"))
    info.pop("railrec_version", None)
    info.pop("format_version", None)
    info.setdefault("duration_s", passage.duration_s)
    iso = datetime.fromtimestamp(start / 1e9, tz=timezone.utc).isoformat()
    return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
            "start_time_ns": str(start), "start_time": iso, "source": source,
            "railrec_version": railrec_version(),
            "info_json": json.dumps(_jsonable(info), separators=(",", ":"))}


def _jsonable(v: Any) -> Any:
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
            out.append((ch.id, channel_record_bytes_uncached(ch)))
        if len(_EST_CHANNELS) > 4096:
            _EST_CHANNELS.clear()
        _EST_CHANNELS[key] = out
    return out


def _write_estimate_chunk(w: McapWriter, analyzer: str, values: Mapping[str, Any],
                          schema_id: int, next_channel: int, log_time: int,
                          version: str = "") -> int:
    """Write one analyzer's estimates as a self-contained chunk; return the next free channel id.

    The chunk content (schema, then channel + message per estimate) is assembled in one list
    of parts; array values enter it without an intermediate copy.
    """
    names = tuple(values)
    records = _estimate_channel_records(analyzer, names, schema_id, next_channel, version)
    schema = Schema(id=schema_id, name=ESTIMATE, encoding="protobuf", data=descriptor_set_bytes())
    schema_rec = schema_record_bytes(schema)
    parts: list = [schema_rec]
    length = len(schema_rec)
    index: list[tuple[int, int]] = []
    pack = MESSAGE_HEAD.pack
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


def _write_estimate_chunk_records(w: McapWriter, values: Mapping[str, Any], schema: Schema,
                                  records: list[tuple[int, bytes]], log_time: int) -> None:
    """Record-by-record variant (a chunk that outgrows ``chunk_size`` is split like that)."""
    w.end_chunk()
    w.add_schema(schema)
    for (cid, ch_rec), (name, value) in zip(records, values.items()):
        w.add_channel_record(cid, ch_rec)
        w.add_message(cid, log_time, encode_estimate(name, value))
    w.end_chunk()


def _provenance_metadata(analyzer: str, prov: Mapping[str, Any]) -> dict[str, str]:
    out = {"schema_version": FORMAT_VERSION, "analyzer": analyzer}
    for k, v in prov.items():
        out[k] = v if isinstance(v, str) else compact_json(v, sort_keys=True)
    out.setdefault("railrec_version", railrec_version())
    return out


def write_signals(w: McapWriter, passage: Passage, *, block_samples: int = 1000,
                  float64: bool = False) -> int:
    """Write the raw part of a passage (schema, sensor channels, sample blocks in time order)
    and end its chunk; return the next free channel id.

    The one serialization of a passage's samples: :func:`write_passage` uses it, and so does
    :func:`railrec.digest.passage_digest` (the in-memory input identity is computed from the
    very chunks a file holds).
    """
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
    return len(cids) + 1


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
        w = McapWriter(f, compression=compression, chunk_size=chunk_size)
        w.start(f"railrec {railrec_version()}")
        w.add_metadata(META_PASSAGE, passage_metadata(passage))
        w.add_metadata(META_STATION, station_metadata(passage.station))
        if passage.truth is not None:
            w.add_metadata(META_TRUTH, {"schema_version": FORMAT_VERSION,
                                        "json": json.dumps(_jsonable(passage.truth),
                                                           separators=(",", ":"))})
        next_cid = write_signals(w, passage, block_samples=block_samples, float64=float64)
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


def raw_chunk_fields(scan: Scan) -> tuple[str, list[tuple[int, int, int, int]]]:
    """A file's raw inputs as stored: the station metadata's JSON text and, for every chunk
    holding a sensor channel, ``(uncompressed CRC, uncompressed size, first, last log time)``.

    Cheap (no decompression): chunk CRCs cover the uncompressed content. The input of
    :func:`railrec.digest.raw_digest`.
    """
    station = ""
    for md in scan.metadata:
        if md.name == META_STATION:
            station += md.metadata.get("json", "")
    sensor_ids = {cid for cid, ch in scan.channels.items() if ch.topic.startswith(SENSOR_TOPIC)}
    return station, [(chunk.uncompressed_crc, chunk.uncompressed_size, chunk.message_start_time,
                      chunk.message_end_time)
                     for chunk, indexes in scan.chunks
                     if {i.channel_id for i in indexes} & sensor_ids]


class _NullStream:
    def write(self, data) -> int:
        return len(data)


class _ChunkFieldWriter(McapWriter):
    """A writer that writes nothing: it keeps each chunk's fields as :func:`raw_chunk_fields`
    reads them back from a file (uncompressed: the CRC and size do not depend on it)."""

    def __init__(self) -> None:
        super().__init__(_NullStream(), compression="")  # type: ignore[arg-type]
        self.fields: list[tuple[int, int, int, int]] = []

    def _write_chunk(self, chunk, index_records, index_ids) -> None:
        if index_ids:  # a chunk without messages has no index: raw_chunk_fields skips it too
            self.fields.append((chunk.uncompressed_crc, chunk.uncompressed_size,
                                chunk.message_start_time, chunk.message_end_time))


def passage_chunk_fields(passage: Passage) -> tuple[str, list[tuple[int, int, int, int]]]:
    """:func:`raw_chunk_fields` of the file :func:`write_passage` (default parameters) would
    write for ``passage``, without writing or compressing anything."""
    w = _ChunkFieldWriter()
    write_signals(w, passage)
    return station_json(passage.station), w.fields


def replace_many(path: str | Path, updates: Mapping[str, tuple[Mapping[str, Any], Mapping[str, Any]]],
                 *, lock_timeout_s: float = 60.0, lock: bool = True,
                 scan: "Scan | None" = None, defer: list | None = None,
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
            scan = scan_mcap(path, read_file(path))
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
            w = McapWriter(f)
            w.start(scan.header.library if scan.header else f"railrec {railrec_version()}")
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
                for rec in chunk_records(path, chunk):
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


def _add_loose_message(w: McapWriter, scan: Scan, msg: Message, done: set[tuple[str, int]]) -> None:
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
    scan = scan_mcap(path, read_file(path))
    out: dict[str, list[tuple[int, bytes]]] = {}
    for chunk, _ in scan.chunks:
        for rec in chunk_records(path, chunk):
            if isinstance(rec, Message):
                topic = scan.channels[rec.channel_id].topic
                if topic.startswith(SENSOR_TOPIC):
                    out.setdefault(topic, []).append((rec.log_time, bytes(rec.data)))
    return out


def channel_topics(path: str | Path) -> dict[str, dict[str, Any]]:
    """Channels of a file from its summary: {topic: {"schema", "encoding", "messages", "metadata"}}."""
    path = Path(path)
    scan = scan_mcap(path, read_file(path))
    counts: dict[int, int] = {}
    for _, indexes in scan.chunks:
        for idx in indexes:
            counts[idx.channel_id] = counts.get(idx.channel_id, 0) + len(idx.records)
    return {ch.topic: {"schema": scan.schemas[ch.schema_id].name if ch.schema_id in scan.schemas
                       else "", "encoding": ch.message_encoding,
                       "messages": counts.get(cid, 0), "metadata": dict(ch.metadata)}
            for cid, ch in sorted(scan.channels.items())}
