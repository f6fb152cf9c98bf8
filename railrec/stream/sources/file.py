"""``file:PATH``: a continuous recording (CSV, TDMS, MDF4 or HDF5) read as a stream.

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
from datetime import datetime, timezone


from railrec.errors import SourceError
from railrec.station import Station
from railrec.stream.source import Block, Source


def _stream_rate(fs: float) -> float:
    """The rate of a file's time base, with printing noise removed: a ``time_s`` column printed
    to microseconds gives (n-1)/(t_n - t_0) a hair off 1000 Hz."""
    fs = float(fs)
    return float(round(fs)) if abs(fs - round(fs)) < 1e-6 * fs else fs


def read_continuous(path: str | Path, station: Station, start_time_ns: int | None = None
                    ) -> tuple[tuple[str, ...], float, int, "np.ndarray"]:
    """(channels, fs, t0_ns, data C x N in SI units) of a whole continuous recording, exactly as
    :class:`FileSource` yields it (for tests and small files: this holds it all in memory)."""
    src = FileSource(f"file:{path}", station, start_time_ns=start_time_ns)
    blocks = list(src.blocks())
    if not blocks:
        return tuple(station.ids), 0.0, 0, np.zeros((len(station.ids), 0))
    b0 = blocks[0]
    return b0.channels, b0.fs, b0.t0_ns, np.concatenate([b.data for b in blocks], axis=1)


class FileSource(Source):
    """A continuous file (any format of ``railrec import``) played as a stream."""

    scheme = "file"
    description = ("a continuous recording file (CSV, TDMS, MDF4, HDF5 as for `railrec import`), "
                   "as fast as possible or --realtime")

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
        """The file in blocks of ``block_s``, read chunk by chunk by the format readers of
        :mod:`railrec.formats` (CSV, TDMS, MDF4, HDF5; the same channel mapping, units and
        scaling as ``railrec import``): memory ~ one block, whatever the file's length."""
        # lazy: start-up (railrec.formats)
        from railrec.formats import open_reader, plan

        if not self.path.exists():
            raise SourceError("no such file", self.path)
        with open_reader(self.path) as reader:
            pl = plan(reader, self.station, start_time_ns=self.start_time_ns)
            fs = _stream_rate(pl.fs)
            ids = tuple(self.station.ids)
            n = max(1, int(round(self.block_s * fs)))
            t_start = time.monotonic()
            for i, rows in pl.blocks(n):
                if self._stop.is_set():
                    return
                if self.realtime:
                    due = t_start + (i + rows.shape[1]) / fs
                    while not self._stop.is_set():
                        wait = due - time.monotonic()
                        if wait <= 0:
                            break
                        self._stop.wait(min(wait, 0.1))
                    if self._stop.is_set():
                        return
                yield Block(ids, fs, int(pl.t0_ns), i, rows)

    def close(self) -> None:
        self._stop.set()

    def describe(self) -> str:
        return f"file:{self.path.resolve()}"
