"""``file:PATH``: a continuous recording read as a stream.

Options: ``block_s`` (seconds per block, default 1.0), ``realtime`` (pace blocks at the
recording's own rate, ``--realtime``), ``start_time`` (ISO 8601) or ``start_time_ns`` (UTC of
the first row; default: ``time_s`` as seconds since the epoch, as for ``railrec import``). The stream's index 0 is the file's first row; ``t0_ns``
is the time of the first row.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from railrec.errors import SourceError
from railrec.station import Station
from railrec.stream.source import Block, Source


def read_continuous(path: Path, station: Station,
                    start_time_ns: int | None = None) -> tuple[tuple[str, ...], float, int, np.ndarray]:
    """(channels, fs, t0_ns, data C x N in SI units) of a continuous recording.

    THE single place that decides how a file becomes a stream: CSV through
    :func:`railrec.csvimport.read_csv` today. When ``railrec.formats.iter_blocks`` lands, switch
    :meth:`FileSource.blocks` to it for every format it reads (it yields the blocks itself,
    without holding the whole file in memory).
    """
    from railrec.csvimport import read_csv

    if path.suffix.lower() != ".csv":
        raise SourceError(f"file source: unsupported format {path.suffix or '(none)'!r} "
                          "(CSV for now)", path)
    p = read_csv(path, station, start_time_ns=start_time_ns)
    channels = tuple(s.sensor.id for s in p.signals)
    data = np.stack([s.samples for s in p.signals]) if p.signals else np.zeros((0, 0))
    fs = float(p.fs)
    if abs(fs - round(fs)) < 1e-6 * fs:  # printed time_s: (n-1)/(t_n - t_0) is a hair off
        fs = float(round(fs))
    return channels, fs, int(p.signals[0].t0_ns), data


class FileSource(Source):
    """A continuous file (CSV in the import format) played as a stream."""

    scheme = "file"
    description = "a continuous recording file (CSV in the import format), as fast as possible or --realtime"

    def __init__(self, spec: str, station: Station, **options: Any):
        super().__init__(spec, station, **options)
        _, _, rest = spec.partition(":")
        if rest.startswith("//"):
            rest = rest[2:]
        if not rest:
            raise SourceError(f"source {spec!r}: expected file:PATH")
        self.path = Path(rest)
        if not self.path.is_file():
            raise SourceError("no such file", self.path)
        self.block_s = float(options.get("block_s", 1.0))
        if not self.block_s > 0:
            raise SourceError(f"file source: block_s={self.block_s!r} must be > 0")
        self.realtime = bool(options.get("realtime", False))
        self.start_time_ns = options.get("start_time_ns")
        if options.get("start_time") is not None:
            from datetime import datetime, timezone

            try:
                dt = datetime.fromisoformat(str(options["start_time"]))
            except ValueError:
                raise SourceError(f"file source: start_time {options['start_time']!r} is not an "
                                  "ISO 8601 time") from None
            if dt.tzinfo is None:
                dt = dt.replace(tzinfo=timezone.utc)
            self.start_time_ns = int(round(dt.timestamp() * 1e9))
        self._stop = threading.Event()

    def blocks(self) -> Iterator[Block]:
        if not self.path.is_file():
            raise SourceError("no such file", self.path)
        channels, fs, t0_ns, data = read_continuous(self.path, self.station, self.start_time_ns)
        n = max(1, int(round(self.block_s * fs)))
        t_start = time.monotonic()
        for i in range(0, data.shape[1], n):
            if self._stop.is_set():
                return
            if self.realtime:
                due = t_start + min(i + n, data.shape[1]) / fs
                while not self._stop.is_set():
                    wait = due - time.monotonic()
                    if wait <= 0:
                        break
                    self._stop.wait(min(wait, 0.1))
                if self._stop.is_set():
                    return
            yield Block(channels, fs, t0_ns, i, data[:, i:i + n])

    def close(self) -> None:
        self._stop.set()

    def describe(self) -> str:
        return f"file:{self.path.resolve()}"
