"""A passage writer that takes the samples chunk by chunk (bounded memory).

It writes exactly the bytes :func:`railrec.mcapio.write_passage` writes for a
passage whose signals share one rate, start time and length (the test suite
compares the two), but never holds more than one chunk of rows: a 2 GB
acquisition file becomes a passage without being loaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from mcap.records import Channel, Schema

from railrec.errors import RailrecError
from railrec.mcapio import (
    MAX_TIME_NS,
    META_PASSAGE,
    META_STATION,
    SENSOR_TOPIC,
    passage_metadata,
    railrec_version,
    station_metadata,
    McapWriter,
    atomic_output,
)
from railrec.passage import Passage, Signal
from railrec.schema import SAMPLE_BLOCK, descriptor_set_bytes, encode_sample_block
from railrec.station import Station


def write_passage_chunks(path: str | Path, station: Station, info: Mapping[str, Any], fs: float,
                         t0_ns: int, n: int, read_rows: Callable[[int, int], np.ndarray], *,
                         compression: str = "zstd", block_samples: int = 1000,
                         chunk_blocks: int = 64) -> None:
    """Write a passage of ``n`` samples per sensor read with ``read_rows(start, stop)``.

    Parameters
    ----------
    path : str or Path — output file (atomic: temp file, fsync, rename)
    station : Station — the sensors, in channel order
    info : mapping — passage info (``start_time_ns``, ``source``, ...)
    fs : float — sampling rate in Hz of every signal
    t0_ns : int — UTC ns of the first sample of every signal
    n : int — samples per signal
    read_rows : callable — ``(start, stop) -> float64 array (n_sensors, stop - start)`` in SI
        units; it may raise a RailrecError (the temp file is then removed)
    compression : str — "zstd", "lz4" or "" (none)
    block_samples : int — samples per SampleBlock message (write_passage's default)
    chunk_blocks : int — blocks of every sensor read per ``read_rows`` call
    """
    path = Path(path)
    if not 0 <= t0_ns <= MAX_TIME_NS:
        raise RailrecError(f"start time {t0_ns} ns is outside 1970..9999 (MCAP times are "
                           "unsigned ns since the Unix epoch)", path)
    # the metadata write_passage derives from a Passage: build one without samples
    shell = Passage(station=station, signals=[Signal(s, fs, t0_ns, np.empty(0))
                                              for s in station.sensors], info=dict(info))
    shell.info.setdefault("duration_s", n / fs)
    with atomic_output(path) as f:
        w = McapWriter(f, compression=compression)
        w.start(f"railrec {railrec_version()}")
        w.add_metadata(META_PASSAGE, passage_metadata(shell))
        w.add_metadata(META_STATION, station_metadata(station))
        w.add_schema(Schema(id=1, name=SAMPLE_BLOCK, encoding="protobuf",
                            data=descriptor_set_bytes()))
        units = []
        for i, s in enumerate(station.sensors):
            w.add_channel(Channel(id=i + 1, topic=f"{SENSOR_TOPIC}{s.id}",
                                  message_encoding="protobuf", schema_id=1, metadata={
                                      "sensor_id": s.id, "kind": s.kind, "rail": s.rail,
                                      "position_m": repr(s.position_m), "unit": s.si_unit,
                                      "fs_hz": repr(float(fs)), "n_samples": str(n)}))
            units.append(s.si_unit)
        step = block_samples * max(1, chunk_blocks)
        for a in range(0, max(n, 1), step):
            b = min(n, a + step)
            rows = read_rows(a, b) if b > a else np.empty((len(units), 0))
            for first in range(a, max(b, a + 1), block_samples):
                t = t0_ns + round(first * 1e9 / fs)
                lo = first - a
                for i, unit in enumerate(units):
                    w.add_message(i + 1, t, encode_sample_block(
                        t, fs, first, unit, rows[i, lo:lo + block_samples], False))
        w.end_chunk()
        w.finish()
