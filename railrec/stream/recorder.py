"""``railrec record``: segment a live stream into passage files and analyze them as they close.

Data path (one thread, never waits for analysis)::

    source.blocks() -> Segmenter.feed() -> events -> _PassageWriter (partial file, 0.5 s chunks)
                                                   -> write_passage(final) -> analysis pool
                                                                           -> catalog

- Passages go to ``ARCHIVE/<station>/<YYYY-MM-DD>/<station>_<YYYYMMDDTHHMMSS.fff>Z.mcap``
  (UTC of the first sample), written by :func:`railrec.mcapio.write_passage` (the same bytes
  as an import of the same Passage) with the ``stream`` and ``recording`` info entries.
- The passage in progress is streamed to ``<final name>.partial`` (never matched by
  ``batch``/``catalog``, which take ``*.mcap``): an MCAP file without summary whose chunks each
  hold <= ``chunk_s`` (0.5 s) of data, written to the OS as soon as complete and fsynced at most
  once per ``fsync_s`` of wall time. A SIGKILL therefore loses at most the last second; on
  restart :func:`recover` repairs each partial file (:func:`railrec.repair.repair`) into a
  normal passage flagged ``incomplete`` and removes it.
- Analyzers run in worker processes (the batch machinery: forkserver pool, one ``Pipeline``
  per worker); closed passages queue there while acquisition goes on; the catalog is updated
  with each result.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import signal
import sys
import threading
import time
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence
import dataclasses

import numpy as np

from railrec.errors import RailrecError
from railrec.log import logger
from railrec.passage import Passage, Signal
from railrec.station import Station
from railrec.stream.segmenter import Close, Data, Gap, Idle, Open, Segmenter, SegmenterConfig, StreamStart
from railrec.stream.source import Block, Source, open_source
from railrec.station import load_station

PARTIAL_SUFFIX = ".partial"
STATE_NAME = ".railrec-record.json"
LOG_NAME = "record.log"
RECORDER_VERSION = "1"
STATE_EVERY_S = 5.0  # wall seconds between saves of the resume point
IDLE_FILE_MAX_S = 600.0  # longest idle file (--keep-idle)


class RecordError(RailrecError):
    """Recording cannot go on (disk full, unwritable archive, ...)."""


@dataclass
class RecordSummary:
    """What a :func:`record` run did."""

    archive: str
    source: str
    passages: list[str] = field(default_factory=list)
    recovered: list[str] = field(default_factory=list)
    incomplete: int = 0
    rejected: int = 0
    gaps: list[list[int]] = field(default_factory=list)
    samples: int = 0
    idle_samples: int = 0
    passage_samples: int = 0
    skipped_samples: int = 0
    idle_files: list[str] = field(default_factory=list)
    analyzed: int = 0
    analysis_failed: int = 0
    seconds: float = 0.0
    stream_seconds: float = 0.0
    stopped_by: str | None = None

    @property
    def speed(self) -> float:
        """Stream seconds recorded per wall second."""
        return self.stream_seconds / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["speed"] = self.speed
        return d


# ---------------------------------------------------------------- names and paths
def passage_name(station: str, start_ns: int) -> tuple[str, str]:
    """(``YYYY-MM-DD``, ``<station>_<YYYYMMDDTHHMMSS.fff>Z.mcap``) of a passage start."""
    dt = datetime.fromtimestamp(start_ns // 1_000_000 / 1e3, tz=timezone.utc)
    ms = (start_ns // 1_000_000) % 1000
    return dt.strftime("%Y-%m-%d"), f"{station}_{dt.strftime('%Y%m%dT%H%M%S')}.{ms:03d}Z.mcap"


def _unique(path: Path) -> Path:
    """``path`` or, if taken (two passages in the same ms), ``..._2.mcap`` etc."""
    if not path.exists() and not Path(str(path) + PARTIAL_SUFFIX).exists():
        return path
    k = 2
    while True:
        p = path.with_name(f"{path.stem}_{k}{path.suffix}")
        if not p.exists() and not Path(str(p) + PARTIAL_SUFFIX).exists():
            return p
        k += 1


def _is_enospc(err: BaseException) -> bool:
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return "No space left" in str(err) or "Disk quota" in str(err)


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# ---------------------------------------------------------------- the passage in progress
class _PassageWriter:
    """Collects one passage's samples and streams them to a partial MCAP file."""

    def __init__(self, station: Station, channels: tuple[str, ...], fs: float, t0_ns: int,
                 start_index: int, path: Path, source: str, extra: dict[str, Any],
                 chunk_s: float, fsync_s: float, compression: str):
        # lazy: start-up (mcap.records)
        from railrec.mcapio import SENSOR_TOPIC, McapWriter, railrec_version, station_metadata
        from mcap.records import Channel, Schema
        from railrec.mcapio import META_PASSAGE, META_STATION, passage_metadata
        from railrec.schema import SAMPLE_BLOCK, descriptor_set_bytes

        if len(channels) < len(station.sensors):  # a stream of some of the sensors

            keep = set(channels)
            station = dataclasses.replace(
                station, sensors=tuple(x for x in station.sensors if x.id in keep))
        self.station = station
        self.channels = channels
        self.fs = fs
        self.t0_ns = t0_ns
        # the partial file starts at ``start_index``; the passage at ``first`` (>= it: a partial
        # opened at the trigger, before the entry speed fixes the start, holds the longest
        # pre-margin; see fix())
        self.start_index = start_index
        self.first = start_index
        self.fixed = True
        self.trigger = -1
        self.tap_end = start_index  # stream index up to which the partial file holds samples
        self.path = path
        self.partial = Path(str(path) + PARTIAL_SUFFIX)
        self.source = source
        self.extra = extra
        self.chunk_n = max(1, int(chunk_s * fs))
        self.fsync_s = fsync_s
        self.parts: list[np.ndarray] = []  # float32 (C, n) pieces
        self.n = 0  # samples (incl. NaN-filled gaps)
        self.written = 0  # samples in the partial file
        self.gaps: list[list[int]] = []
        self.pending: list[np.ndarray] = []
        self.pending_n = 0
        self.last_sync = time.monotonic()
        by_id = {s.id: s for s in station.sensors}
        self.sensors = [by_id[c] for c in channels]
        self.start_ns = t0_ns + int(round(start_index * 1e9 / fs))
        self._f = open(self.partial, "xb")
        self._w = McapWriter(self._f, compression=compression, chunk_size=1 << 62)
        self._w.start(f"railrec {railrec_version()}")
        probe = Passage(station=station, signals=[], info=self._info(incomplete=True))
        probe.info["start_time_ns"] = self.start_ns
        self._w.add_metadata(META_PASSAGE, passage_metadata(probe))
        self._w.add_metadata(META_STATION, station_metadata(station))
        self._w.add_schema(Schema(id=1, name=SAMPLE_BLOCK, encoding="protobuf",
                                  data=descriptor_set_bytes()))
        order = {s.id: i for i, s in enumerate(station.sensors)}
        self.rows = sorted(range(len(channels)), key=lambda r: order[channels[r]])
        for cid, r in enumerate(self.rows, start=1):
            s = self.sensors[r]
            self._w.add_channel(Channel(id=cid, topic=f"{SENSOR_TOPIC}{s.id}",
                                        message_encoding="protobuf", schema_id=1, metadata={
                                            "sensor_id": s.id, "kind": s.kind, "rail": s.rail,
                                            "position_m": repr(s.position_m), "unit": s.si_unit,
                                            "fs_hz": repr(float(fs)), "n_samples": "0"}))
        self._w.end_chunk()
        self._f.flush()
        os.fsync(self._f.fileno())
        _fsync_dir(self.partial.parent)

    def _info(self, incomplete: bool) -> dict[str, Any]:
        return {"source": "measured",
                "stream": {"source": self.source, "first_index": int(self.start_index),
                           "n_samples": int(self.n), "gaps": [list(g) for g in self.gaps],
                           "incomplete": bool(incomplete)},
                "recording": dict(self.extra, recorder_version=RECORDER_VERSION)}

    def add(self, first: int, data: np.ndarray) -> None:
        """Samples of the passage (the segmenter's ``Data``), from stream index ``first``."""
        d = data.astype(np.float32)
        self.parts.append(d)
        self.n += d.shape[1]
        self.tap(first, d)

    def tap(self, first: int, data: np.ndarray) -> None:
        """Samples received from index ``first`` on, written to the partial file beyond what it
        holds (the open passage is streamed to disk before the segmenter has decided them)."""
        end = first + data.shape[1]
        if end <= self.tap_end:
            return
        if first > self.tap_end:  # not expected (gaps come as add_gap): keep the times true
            self._stream(np.full((len(self.channels), first - self.tap_end), np.nan, np.float32))
        self._stream(data[:, max(0, self.tap_end - first):].astype(np.float32, copy=False))

    def _stream(self, d: np.ndarray) -> None:
        self.pending.append(d)
        self.pending_n += d.shape[1]
        self.tap_end += d.shape[1]
        while self.pending_n >= self.chunk_n:
            self._write_chunk(self.chunk_n)

    def add_gap(self, index: int, missing: int) -> None:
        self.gaps.append([int(index), int(missing)])
        self.add(index, np.full((len(self.channels), missing), np.nan, dtype=np.float32))

    def fix(self, first: int, path: Path, extra: dict[str, Any]) -> None:
        """The segmenter fixed the passage start: the final file is ``path`` from ``first``; the
        partial file is renamed to ``path.partial`` (it keeps its earlier first samples: a
        passage recovered from it starts there and is named after its first sample)."""
        self.first = first
        self.fixed = True
        self.extra = extra
        partial = Path(str(path) + PARTIAL_SUFFIX)
        if partial != self.partial:
            os.rename(self.partial, partial)
            _fsync_dir(partial.parent)
            if partial.parent != self.partial.parent:
                _fsync_dir(self.partial.parent)
            self.partial = partial
        self.path = path
    def _write_chunk(self, n: int) -> None:
        # lazy: start-up (railrec.schema, railrec.jsonutil, binascii and 3 more)
        from railrec.schema import encode_sample_block

        buf = np.concatenate(self.pending, axis=1) if len(self.pending) > 1 else self.pending[0]
        take, rest = buf[:, :n], buf[:, n:]
        self.pending = [rest] if rest.shape[1] else []
        self.pending_n = rest.shape[1]
        first = self.written
        t = self.start_ns + round(first * 1e9 / self.fs)
        for cid, r in enumerate(self.rows, start=1):
            s = self.sensors[r]
            self._w.add_message(cid, t, encode_sample_block(t, self.fs, first, s.si_unit,
                                                             take[r].astype(np.float64), False))
        self._w.end_chunk()
        self._f.flush()
        self.written += take.shape[1]
        now = time.monotonic()
        if now - self.last_sync >= self.fsync_s:
            os.fsync(self._f.fileno())
            self.last_sync = now

    def passage(self, incomplete: bool = False) -> Passage:
        data = np.concatenate(self.parts, axis=1) if self.parts else np.zeros((len(self.channels), 0), np.float32)
        start_ns = self.t0_ns + int(round(self.first * 1e9 / self.fs))
        sigs = [Signal(sensor=self.sensors[r], fs=self.fs, t0_ns=start_ns,
                       samples=data[r].astype(np.float64)) for r in self.rows]
        info = self._info(incomplete)
        info["stream"]["first_index"] = int(self.first)
        info["start_time_ns"] = start_ns
        return Passage(station=self.station, signals=sigs, info=info)

    def finish(self, extra: dict[str, Any], incomplete: bool, compression: str) -> Path:
        """Write the final passage file (atomically) and remove the partial file."""
        # lazy: start-up (mcap.records)
        from railrec.mcapio import write_passage

        self.extra.update(extra)
        p = self.passage(incomplete)
        write_passage(p, self.path, compression=compression)
        self.discard()
        return self.path

    def discard(self) -> None:
        with contextlib.suppress(OSError):
            self._f.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.partial)
        _fsync_dir(self.partial.parent)


# ---------------------------------------------------------------- recovery
def find_partials(archive: Path, station: str | None = None) -> list[Path]:
    root = archive / station if station else archive
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob(f"*.mcap{PARTIAL_SUFFIX}") if p.is_file())


def recover(archive: str | Path, station: str | None = None, *,
            compression: str = "zstd") -> list[tuple[Path, dict[str, Any]]]:
    """Turn every partial passage under ``archive`` into a passage flagged incomplete.

    Returns ``[(final path, stream info)]``. A partial file whose final file exists (the
    recorder died between the rename and the removal) is just removed; one that holds no
    sample is removed.
    """
    # lazy: start-up (mcap.records)
    from railrec.mcapio import read_passage, write_passage
    from railrec.repair import repair

    out = []
    for part in find_partials(Path(archive), station):
        final = Path(str(part)[:-len(PARTIAL_SUFFIX)])
        if final.exists():  # killed after the final file was written: it is complete
            os.unlink(part)
            with contextlib.suppress(RailrecError):
                out.append((final, dict(read_passage(final, signals=False).info.get("stream") or {},
                                        already_final=True)))
            continue
        tmp = part.with_name(f".railrec-tmp-recover-{part.name}.{os.getpid()}.mcap")
        try:
            repair(part, tmp, overwrite=True)
            p = read_passage(tmp)
        except RailrecError as err:
            logger.warning("%s: cannot recover (%s); left in place", part, err)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            continue
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        n = min((len(s.samples) for s in p.signals), default=0)
        if n == 0:
            logger.info("%s: no complete chunk; removed", part)
            os.unlink(part)
            continue
        for s in p.signals:
            s.samples = s.samples[:n]
        st = dict(p.info.get("stream") or {})
        st["n_samples"] = n
        st["incomplete"] = True
        p.info["stream"] = st
        rec = dict(p.info.get("recording") or {})
        rec["end_reason"] = "recovered"
        p.info["recording"] = rec
        p.info.pop("duration_s", None)
        p.info.pop("railrec_version", None)
        p.info.pop("format_version", None)
        # named after its first sample (a partial opened at the trigger holds the longest
        # pre-margin, so it may start before the name the passage would have had)
        start_ns = p.signals[0].t0_ns if p.signals else None
        if start_ns is not None:
            day, name = passage_name(p.station.name, int(start_ns))
            if name != final.name:
                d = part.parent.parent / day
                d.mkdir(parents=True, exist_ok=True)
                final = _unique(d / name)
        write_passage(p, final, compression=compression)
        os.unlink(part)
        _fsync_dir(part.parent)
        logger.info("recovered %s: %d samples (incomplete)", final, n)
        out.append((final, st))
    return out


# ---------------------------------------------------------------- analysis
def _init_analysis_worker(*args: Any) -> None:
    """Worker set-up: a Ctrl-C at the terminal reaches the whole process group; the recorder
    decides (it finishes the queued analyses), so workers ignore SIGINT."""
    # lazy: start-up (railrec.batch, railrec.executor)
    from railrec.batch import init_worker as _init_worker

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_worker(*args)


class _Analysis:
    """Worker pool running the analyzers on closed passages; results update the catalog."""

    def __init__(self, names: list[str] | None, settings: Mapping[str, Any] | None,
                 calibration: str | None, catalog: str | None, jobs: int, live: Any = None):
        self.names, self.settings, self.calibration = names, dict(settings or {}), calibration
        self.live = live
        self.catalog = catalog
        self.jobs = jobs
        self.ex = None
        self.futures: set[Future] = set()
        self.done: list[tuple[str, Any]] = []
        self.lock = threading.Lock()
        self.analyzed = 0
        self.failed = 0

    def start(self) -> None:
        if self.names is None:
            return
        # lazy: start-up (concurrent.futures: multiprocessing, subprocess and 15 more)
        from concurrent.futures import ProcessPoolExecutor

        from railrec.analysis import Pipeline
        from railrec.batch import pool_context

        Pipeline(self.names, self.settings, self.calibration)  # validate now, fail early
        ctx = pool_context(self.names)
        self.ex = ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx,
                                      initializer=_init_analysis_worker,
                                      initargs=(self.names, self.settings, self.calibration,
                                                os.getpid()))

    def submit(self, path: Path) -> None:
        if self.ex is None:
            self._catalog(path)
            return
        # lazy: start-up (railrec.batch, railrec.executor)
        from railrec.batch import worker_process

        fut = self.ex.submit(worker_process, [str(path)], False)
        fut.path = str(path)  # type: ignore[attr-defined]
        self.futures.add(fut)
        fut.add_done_callback(self._done)

    def _done(self, fut: Future) -> None:
        with self.lock:
            self.done.append((fut.path, fut))  # type: ignore[attr-defined]

    @property
    def queued(self) -> int:
        return sum(1 for f in self.futures if not f.done())

    def poll(self) -> None:
        with self.lock:
            done, self.done = self.done, []
        for path, fut in done:
            self.futures.discard(fut)
            try:
                outs = fut.result()
                o = outs[0][0]
                ok = o.status != "failed"
                msg = o.error if not ok else ", ".join(o.ran or [])
            except Exception as err:  # noqa: BLE001 - a dead worker must not stop recording
                ok, msg = False, f"{type(err).__name__}: {err}"
            if ok:
                self.analyzed += 1
                logger.info("analyzed %s (%s)", path, msg)
            else:
                self.failed += 1
                logger.warning("analysis of %s failed: %s", path, msg)
            self._catalog(Path(path))

    def _catalog(self, path: Path) -> None:
        if self.live is not None:
            self.live.passage(path)
        if self.catalog is None:
            return
        # lazy: start-up (railrec.catalog, railrec.digest, csv and 2 more)
        from railrec.catalog import build

        try:
            build(str(path), self.catalog, prune=False)
        except RailrecError as err:
            logger.warning("catalog %s: %s", self.catalog, err)

    def close(self, wait: bool = True) -> None:
        if self.ex is not None:
            self.ex.shutdown(wait=wait, cancel_futures=not wait)
            self.poll()


# ---------------------------------------------------------------- status
class _Status:
    def __init__(self, status: Any):
        self.mode = status  # None (auto), "tty", "log", "off", or a callable(dict)
        if self.mode is None:
            self.mode = "tty" if sys.stderr.isatty() else "log"
        self.live = None
        self.last = 0.0
        self.interval = 0.25 if self.mode == "tty" else 60.0
        self.last_key: tuple | None = None

    def __enter__(self):
        if self.mode == "tty":
            # lazy: start-up (rich.console)
            from rich.console import Console
            from rich.live import Live

            self.live = Live("", console=Console(stderr=True), refresh_per_second=4,
                             transient=False)
            self.live.__enter__()
        return self

    def __exit__(self, *exc):
        if self.live is not None:
            self.live.__exit__(*exc)

    def update(self, d: dict[str, Any], force: bool = False) -> None:
        now = time.monotonic()
        # log lines: every 60 s, or when the trains, passages or passage state change (a
        # terminal's status line is redrawn every 0.25 s)
        key = (d.get("trains"), d.get("passages"), d.get("in_passage"))
        changed = self.mode == "log" and key != self.last_key
        if not force and not changed and now - self.last < self.interval:
            return
        self.last = now
        self.last_key = key
        text = (f"trains {d['trains']}  passages {d['passages']}  queue {d['queue']}  "
                f"lag {d['lag_s']:.1f} s  {d['speed']:.1f}x real time  "
                f"{'IN PASSAGE' if d['in_passage'] else 'idle'}")
        if callable(self.mode):
            self.mode(d)
        elif self.mode == "tty" and self.live is not None:
            self.live.update(text)
        elif self.mode == "log":
            logger.info("status: %s", text)


# ---------------------------------------------------------------- idle files
class _IdleWriter:
    """``--keep-idle``: idle samples as passage-layout files in ``ARCHIVE/<station>/idle/<date>/``
    (not passages: ``batch ARCHIVE/<station>/<date>`` does not see them): one file per
    contiguous idle run, never across a full UTC hour and at most ``IDLE_FILE_MAX_S`` long
    (the file is built in memory: 10 min of 12 channels at 2 kHz is 58 MB of float32)."""

    def __init__(self, root: Path, station: Station, compression: str, source: str = ""):
        self.root, self.station, self.compression = root, station, compression
        self.source = source
        self.buf: list[np.ndarray] = []
        self.first = -1
        self.n = 0
        self.limit = 0
        self.hdr: tuple | None = None
        self.files: list[str] = []

    def add(self, hdr: tuple, first: int, data: np.ndarray) -> None:
        channels, fs, t0 = hdr
        if self.hdr != hdr or first != self.first + self.n:
            self.flush()
            self.hdr, self.first, self.n = hdr, first, 0
        hour_ns = 3600 * 10**9
        while data.shape[1]:
            if self.n == 0:  # a new file: it ends at the next full UTC hour
                self.first = first
                start_ns = t0 + int(round(first * 1e9 / fs))
                to_hour = (start_ns // hour_ns + 1) * hour_ns - start_ns
                self.limit = first + max(1, min(int(np.ceil(to_hour * fs / 1e9)),
                                                int(IDLE_FILE_MAX_S * fs)))
            k = min(self.limit - (self.first + self.n), data.shape[1])
            self.buf.append(data[:, :k].astype(np.float32))
            self.n += k
            first += k
            data = data[:, k:]
            if self.first + self.n >= self.limit:
                self.flush()

    def flush(self) -> None:
        if not self.buf or self.hdr is None:
            self.buf = []
            return
        n = self.n
        self.n = 0
        first = self.first
        self.first += n
        # lazy: start-up (mcap.records)
        from railrec.mcapio import write_passage

        channels, fs, t0 = self.hdr
        data = np.concatenate(self.buf, axis=1)
        self.buf = []
        start_ns = t0 + int(round(first * 1e9 / fs))
        day, name = passage_name(self.station.name, start_ns)
        d = self.root / self.station.name / "idle" / day
        d.mkdir(parents=True, exist_ok=True)
        by_id = {s.id: s for s in self.station.sensors}
        order = {s.id: i for i, s in enumerate(self.station.sensors)}
        rows = sorted(range(len(channels)), key=lambda r: order[channels[r]])
        sigs = [Signal(sensor=by_id[channels[r]], fs=fs, t0_ns=start_ns,
                       samples=data[r].astype(np.float64)) for r in rows]
        p = Passage(station=self.station, signals=sigs, info={
            "start_time_ns": start_ns, "source": "measured",
            "stream": {"source": self.source, "first_index": int(first),
                       "n_samples": int(data.shape[1]), "gaps": [], "incomplete": False},
            "recording": {"idle": True, "recorder_version": RECORDER_VERSION}})
        path = _unique(d / name.replace(".mcap", "_idle.mcap"))
        write_passage(p, path, compression=self.compression)
        self.files.append(str(path))


# ---------------------------------------------------------------- state (resume point)
def _read_state(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _write_state(path: Path, state: dict[str, Any]) -> None:
    # lazy: start-up (mcap.records)
    from railrec.mcapio import atomic_output

    with atomic_output(path) as f:
        f.write(json.dumps(state, sort_keys=True).encode())


class _QuietFileHandler(logging.FileHandler):
    """The archive's log file; a full disk must not add tracebacks to the one-line error."""

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: ARG002
        pass


# ---------------------------------------------------------------- record()
def record(source: Source | str, station: Station | str | Path, archive: str | Path, *,
           analyzers: Sequence[str] | None = None, settings: Mapping[str, Any] | None = None,
           calibration: str | Path | None = None, catalog: str | Path | None = None,
           duration_s: float | None = None, keep_idle: bool = False,
           trigger: SegmenterConfig | Mapping[str, Any] | None = None,
           status: Any = None, jobs: int = 1, chunk_s: float = 0.5, fsync_s: float = 1.0,
           compression: str = "zstd", handle_signals: bool = True, resume: bool = True,
           log_file: bool = True, source_options: Mapping[str, Any] | None = None,
           on_passage: Callable[[Path, dict], None] | None = None,
           view: str | bool | None = None) -> RecordSummary:
    """Record a stream into an archive of passage files (see the module docstring).

    Parameters
    ----------
    source : Source or str — a source plugin instance or a spec (``file:day.csv``, ``tcp://...``)
    station : Station or path — the site
    archive : path — archive root (created)
    analyzers : list of str or None — analyzers to run on each closed passage (None: none)
    settings, calibration : as for ``railrec analyze``
    catalog : path or None — catalog updated with every passage and its estimates
    duration_s : float or None — stop after this much stream time (then finish the passage)
    keep_idle : bool — also write the idle stream (``ARCHIVE/<station>/idle/``)
    trigger : SegmenterConfig or mapping — segmenter parameters
    status : None (TTY: rich line, else log lines), "tty", "log", "off" or callable(dict)
    jobs : int — analysis worker processes
    chunk_s : float — data per chunk of the partial file (0.5 s; with the segmenter's 0.5 s
        step, a SIGKILL loses <= 1 s)
    fsync_s : float — wall seconds between fsyncs of the partial file
    handle_signals : bool — SIGINT/SIGTERM finish the passage in progress and return
    resume : bool — skip stream samples already recorded (same source and stream, state file)
    on_passage : callable(path, info) — called after each passage file is written
    view : None, True (spawn a rerun viewer) or a port/URL to connect to — live view of each
        passage once written and analyzed
    """
    t_wall = time.perf_counter()
    st = station if isinstance(station, Station) else load_station(station)
    archive = Path(archive)
    # bad input fails before anything is created
    src = source if isinstance(source, Source) else open_source(source, st, **dict(source_options or {}))
    desc = src.describe()
    cfg = trigger if isinstance(trigger, SegmenterConfig) else SegmenterConfig.from_mapping(
        dict(trigger or {}))
    try:
        archive.mkdir(parents=True, exist_ok=True)
        (archive / st.name).mkdir(exist_ok=True)
    except OSError as err:
        raise RecordError(f"cannot create the archive: {err.strerror}", archive) from None
    summary = RecordSummary(archive=str(archive), source=desc)
    handler = None
    if log_file:
        handler = _QuietFileHandler(archive / LOG_NAME)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        handler.setLevel(logging.INFO)
        handler_level_restore = None
        quieted = []
        if logger.level == logging.NOTSET or logger.level > logging.INFO:
            # the log file gets INFO; the other handlers stay as quiet as they were
            handler_level_restore = logger.level
            for h in logger.handlers:
                if h.level == logging.NOTSET:
                    h.setLevel(logger.getEffectiveLevel())
                    quieted.append(h)
            logger.setLevel(logging.INFO)
        logger.addHandler(handler)
    try:
        return _record(src, st, archive, desc, cfg, summary, analyzers, settings, calibration,
                       catalog, duration_s, keep_idle, status, jobs, chunk_s, fsync_s,
                       compression, handle_signals, resume, on_passage, t_wall, view)
    finally:
        if handler is not None:
            logger.removeHandler(handler)
            handler.close()
            if handler_level_restore is not None:
                logger.setLevel(handler_level_restore)
                for h in quieted:
                    h.setLevel(logging.NOTSET)


def _record(src, st, archive, desc, cfg, summary, analyzers, settings, calibration, catalog,
            duration_s, keep_idle, status, jobs, chunk_s, fsync_s, compression,
            handle_signals, resume, on_passage, t_wall, view=None) -> RecordSummary:
    state_path = archive / st.name / STATE_NAME
    touched = []
    for final, info in recover(archive, st.name, compression=compression):
        touched.append(str(final))
        if not info.get("already_final"):
            summary.recovered.append(str(final))
    state = _read_state(state_path) if resume else {}
    resume_at: dict[str, Any] = dict(state) if state.get("source") == desc else {}
    cut_part: tuple | None = None  # (end, part, name, first part name) of the latest recovered
    if resume:
        # a recovered partial passage of this stream moves the resume point to its end
        # lazy: start-up (mcap.records)
        from railrec.mcapio import read_passage

        for f in touched:
            try:
                p = read_passage(f, signals=False)
            except RailrecError:
                continue
            s = p.info.get("stream") or {}
            r = p.info.get("recording") or {}
            if s.get("source") != desc or "stream_t0_ns" not in r:
                continue
            ident = {"channels": list(r.get("channels", [])), "fs": float(r["fs"]),
                     "t0_ns": int(r["stream_t0_ns"])}
            end = int(s["first_index"]) + int(s["n_samples"])
            if str(f) in summary.recovered and (cut_part is None or end > cut_part[0]):
                cut_part = (end, int(r.get("part") or 1), Path(f).name,
                            r.get("first_part") or Path(f).name)
            if resume_at and all(resume_at.get(k) == v for k, v in ident.items()):
                resume_at["index"] = max(int(resume_at.get("index", 0)), end)
            elif not resume_at or end > int(resume_at.get("index", 0)):
                resume_at = dict(ident, source=desc, index=end)
    if resume_at.get("index"):
        logger.info("resuming %s at stream index %d (recorded before)", desc, resume_at["index"])
        if resume_at != state:  # persist now: the recovered partial files are gone
            with contextlib.suppress(RailrecError, OSError):
                _write_state(state_path, resume_at)
    seg = Segmenter(st, cfg)
    resumed_parts: dict[str, str] = {}
    if cut_part is not None and int(resume_at.get("index", -1)) == cut_part[0]:
        # the stream goes on where a passage was cut by the crash: its next part opens at once
        seg.continue_passage(cut_part[0], cut_part[1] + 1)
        resumed_parts = {"first": cut_part[3], "last": cut_part[2]}
    saved_det: dict[str, Any] = {}
    if resume and isinstance(state.get("detector"), dict) and state.get("source") == desc:
        det = state["detector"]
        with contextlib.suppress(Exception):
            seg.set_prior(det["channels"], det["baseline"], det["noise"], det.get("index"))
            saved_det["detector"] = det
    live = None
    if view:
        # lazy: start-up (railrec.stream.live, uuid)
        from railrec.stream.live import LiveView

        live = LiveView(None if view is True else str(view))
    ana = _Analysis(list(analyzers) if analyzers is not None else None, settings,
                    None if calibration is None else str(calibration),
                    None if catalog is None else str(catalog), jobs, live)
    ana.start()
    for f in summary.recovered:  # recovered passages get their estimates too
        ana.submit(Path(f))
    idle = _IdleWriter(archive, st, compression, desc) if keep_idle else None
    stop = {"why": None}
    old_handlers = {}

    def _on_signal(signum, frame):  # noqa: ARG001
        stop["why"] = signal.Signals(signum).name
        src.close()

    if handle_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(sig, _on_signal)
    src.attach(archive)
    writer: _PassageWriter | None = None
    hdr: tuple | None = None
    trains = 0
    first_index: int | None = None
    last_index = 0
    stream_t0_wall = None
    disp = _Status(status)

    def save_state(index: int) -> None:
        if hdr is None:
            return
        d = {"source": desc, "channels": list(hdr[0]), "fs": hdr[1], "t0_ns": hdr[2],
             "index": int(index)}
        if resume_at and all(resume_at.get(k) == d[k] for k in ("channels", "fs", "t0_ns")):
            d["index"] = max(d["index"], int(resume_at.get("index", 0)))  # never backwards
        det = seg.detector_state()
        if det is not None and not seg.in_passage:
            d["detector"] = det
        elif "detector" in saved_det:
            d["detector"] = saved_det["detector"]
        if "detector" in d:
            saved_det["detector"] = d["detector"]
        with contextlib.suppress(RailrecError, OSError):
            _write_state(state_path, d)

    def handle(events: list) -> None:
        nonlocal writer, hdr, trains
        for e in events:
            if isinstance(e, Data):
                writer.add(e.first_index, e.data)
            elif isinstance(e, Idle):
                if idle is not None:
                    idle.add(hdr, e.first_index, e.data)
            elif isinstance(e, Open):
                if e.part == 1:
                    trains += 1
                start_ns = hdr[2] + int(round(e.start_index * 1e9 / hdr[1]))
                day, name = passage_name(st.name, start_ns)
                d = archive / st.name / day
                d.mkdir(parents=True, exist_ok=True)
                early = writer is not None and not writer.fixed
                if early and (e.part != 1 or writer.trigger != e.trigger_index):
                    writer.discard()  # not expected: the early partial was of another trigger
                    writer, early = None, False
                path = d / name if early and writer.path == d / name else _unique(d / name)
                extra = {"trigger_index": int(e.trigger_index),
                         "trigger_time_ns": hdr[2] + int(round(e.trigger_index * 1e9 / hdr[1])),
                         "part": e.part, "stream_t0_ns": int(hdr[2]), "fs": float(hdr[1]),
                         "channels": list(hdr[0])}
                if e.part > 1:
                    links = prev_parts.get(e.passage) or dict(resumed_parts)
                    resumed_parts.clear()  # the crash-cut passage's next part is the first
                    extra["first_part"] = links.get("first")
                    extra["previous_part"] = links.get("last")
                if e.part == 1:  # the baseline before the train, for a restart inside it
                    det = seg.detector_state()
                    if det is not None:
                        saved_det["detector"] = det
                if early:  # the partial file opened at the trigger becomes this passage's
                    writer.fix(e.start_index, path, extra)
                else:
                    writer = _PassageWriter(st, hdr[0], hdr[1], hdr[2], e.start_index, path,
                                            desc, extra, chunk_s, fsync_s, compression)
                save_state(e.start_index)
            elif isinstance(e, Gap):
                summary.gaps.append([e.index, e.missing])
                logger.warning("gap in the stream: %d samples missing at index %d%s", e.missing,
                               e.index, " (inside a passage: NaN-filled)" if e.in_passage else "")
                if e.in_passage and writer is not None:
                    writer.add_gap(e.index, e.missing)
            elif isinstance(e, Close):
                # cut before its quiet end (stream end, signal, long gap, stream change): the
                # passage may miss the end of its standard record (not if it holds the
                # pre-margin's distance after its last activity: a --skip-idle replay's
                # passages end with an index gap right after their quiet end)
                inc = e.reason not in ("quiet", "max_duration") and \
                    not e.info.get("post_margin_held", False)
                extra = {"end_reason": e.reason, "end_index": e.end_index,
                         "speed_estimate_mps": e.info.get("speed_in_mps"),
                         "speed_out_mps": e.info.get("speed_out_mps"),
                         "direction_estimate": e.info.get("direction"),
                         "last_activity_index": e.info.get("last_activity_index"),
                         "pre_margin_short": bool(e.info.get("pre_margin_short", False))}
                path = writer.finish(extra, inc, compression)
                if e.reason == "max_duration":  # the next part links to this one
                    info_rec = prev_parts.setdefault(e.passage, {"first": path.name})
                    info_rec["last"] = path.name
                else:
                    prev_parts.pop(e.passage, None)
                writer = None
                summary.passages.append(str(path))
                summary.incomplete += int(inc)
                logger.info("passage %s: %.2f s, %s, speed ~%s m/s", path.name,
                            (e.end_index - e.info["start_index"]) / hdr[1], e.reason,
                            e.info.get("speed_in_mps"))
                save_state(e.end_index)
                ana.submit(path)
                if on_passage is not None:
                    on_passage(path, e.info)
            elif isinstance(e, StreamStart):
                hdr = (e.channels, e.fs, e.t0_ns)
                logger.info("stream: %d channels at %g Hz from index %d", len(e.channels), e.fs,
                            e.first_index)

    def stream_open_passage() -> None:
        """Write what the recorder holds of the open passage to its partial file now, before
        the segmenter decides it: from the trigger on, with the longest pre-margin (the entry
        speed that fixes the start is not known yet), so that a SIGKILL loses at most the last
        chunk (<= chunk_s) of it. The final file is still built from the segmenter's Data."""
        nonlocal writer
        if not seg.in_passage:
            if writer is not None and not writer.fixed:  # a trigger rejected as no train
                writer.discard()
                writer = None
            return
        if writer is not None and not writer.fixed and writer.trigger != seg.trigger_index:
            writer.discard()
            writer = None
        if writer is None:
            p0 = seg.provisional_start()
            start_ns = hdr[2] + int(round(p0 * 1e9 / hdr[1]))
            day, name = passage_name(st.name, start_ns)
            d = archive / st.name / day
            d.mkdir(parents=True, exist_ok=True)
            trig = seg.trigger_index
            extra = {"trigger_index": int(trig),
                     "trigger_time_ns": hdr[2] + int(round(trig * 1e9 / hdr[1])),
                     "part": 1, "stream_t0_ns": int(hdr[2]), "fs": float(hdr[1]),
                     "channels": list(hdr[0])}
            det = seg.detector_state()  # the baseline before the train, for a restart in it
            if det is not None:
                saved_det["detector"] = det
            writer = _PassageWriter(st, hdr[0], hdr[1], hdr[2], p0, _unique(d / name), desc,
                                    extra, chunk_s, fsync_s, compression)
            writer.fixed = False
            writer.trigger = trig
        first, data = seg.received(writer.tap_end)
        if data.shape[1]:
            writer.tap(first, data)

    prev_parts: dict[int, dict[str, str]] = {}
    last_state = [time.monotonic()]
    err_out: BaseException | None = None
    try:
        with disp:
            if True:
                for block in src.blocks():
                    if resume_at and block.first_index < int(resume_at.get("index", 0)) and \
                            (tuple(block.channels), float(block.fs), int(block.t0_ns)) == (
                                tuple(resume_at.get("channels", ())), float(resume_at.get("fs", 0)),
                                int(resume_at.get("t0_ns", -1))):
                        skip = min(block.n, int(resume_at["index"]) - block.first_index)
                        summary.skipped_samples += skip
                        if skip >= block.n:
                            continue
                        block = Block(block.channels, block.fs, block.t0_ns,
                                      block.first_index + skip, block.data[:, skip:])
                    if first_index is None:
                        first_index = block.first_index
                        stream_t0_wall = time.time()
                    if duration_s is not None and hdr is not None and \
                            (block.end_index - first_index) / block.fs > duration_s:
                        keep = max(0, int(round(duration_s * block.fs)) - (block.first_index - first_index))
                        if keep > 0:
                            handle(seg.feed(Block(block.channels, block.fs, block.t0_ns,
                                                  block.first_index, block.data[:, :keep])))
                            summary.stream_seconds += keep / block.fs
                        stop["why"] = stop["why"] or "duration"
                        break
                    handle(seg.feed(block))
                    stream_open_passage()
                    summary.stream_seconds += block.n / block.fs
                    last_index = block.end_index
                    ana.poll()
                    if time.monotonic() - last_state[0] >= STATE_EVERY_S:
                        last_state[0] = time.monotonic()
                        save_state(min(seg.emitted, writer.start_index if writer else seg.emitted))
                    elapsed = time.perf_counter() - t_wall
                    lag = 0.0
                    if hdr is not None:
                        # live data: now - time of the newest sample; a file of another day:
                        # how far processing is behind the stream's own clock since it started
                        lag = time.time() - (hdr[2] + last_index * 1e9 / hdr[1]) / 1e9
                        if not -60.0 < lag < 86400.0:
                            lag = (time.time() - stream_t0_wall) - summary.stream_seconds
                    disp.update({"trains": trains, "passages": len(summary.passages),
                                 "queue": ana.queued, "lag_s": max(0.0, lag),
                                 "speed": summary.stream_seconds / elapsed if elapsed > 0 else 0.0,
                                 "in_passage": seg.in_passage})
                    if stop["why"] is not None:
                        break
            # end of the stream, a signal or --duration: finish the passage in progress
            handle(seg.close_now("stop") if stop["why"] in ("SIGINT", "SIGTERM") else seg.finish())
            if idle is not None:
                idle.flush()
            save_state(last_index)
    except RailrecError as err:
        err_out = err
    except OSError as err:
        err_out = err
    finally:
        if old_handlers:
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        with contextlib.suppress(Exception):
            src.close()
    if err_out is not None:
        if writer is not None:
            with contextlib.suppress(Exception):
                writer._f.close()  # keep the partial file: the next run recovers it
        ana.close(wait=False)
        if live is not None:
            live.close()
        if _is_enospc(err_out):
            where = getattr(err_out, "path", None) or getattr(err_out, "filename", None) or archive
            raise RecordError(f"disk full (no space left on device) writing {where}; recording "
                              f"stopped, {len(summary.passages)} finished passages are intact",
                              archive) from None
        if isinstance(err_out, RailrecError):
            raise err_out
        raise RecordError(f"cannot write: {err_out}", archive) from None
    ana.close(wait=True)
    if live is not None:
        live.close()
    summary.analyzed, summary.analysis_failed = ana.analyzed, ana.failed
    summary.rejected = seg.stats["rejected"]
    summary.samples = seg.stats["samples"]
    summary.idle_samples = seg.stats["idle_samples"]
    summary.passage_samples = seg.stats["passage_samples"]
    summary.idle_files = idle.files if idle is not None else []
    summary.stopped_by = stop["why"]
    summary.seconds = time.perf_counter() - t_wall
    logger.info("recorded %d passages (%d incomplete, %d recovered) from %s: %.1f s of stream "
                "in %.1f s (%.0fx)", len(summary.passages), summary.incomplete,
                len(summary.recovered), desc, summary.stream_seconds, summary.seconds,
                summary.speed)
    return summary
