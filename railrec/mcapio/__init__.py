"""Passage files in MCAP: reading, writing and crash-safe appending of estimates.

The package has three layers (each importable on its own):

- :mod:`railrec.mcapio.records` — the MCAP record layer: :class:`McapWriter` (records,
  chunks, summary; verbatim chunk copies), :func:`scan_mcap` (one validating linear pass
  into a :class:`Scan`), :func:`chunk_records` (bounded decompression of one chunk);
- :mod:`railrec.mcapio.passages` — the passage mapping: a Passage as channels
  ``/sensors/<id>`` and ``/estimates/<analyzer>/<name>`` plus ``railrec.*`` metadata
  (:func:`read_passage`, :func:`write_passage`, :func:`append_estimates`,
  :func:`replace_many`, ...);
- :mod:`railrec.files` — crash-safe file handling (:func:`atomic_output`,
  :func:`commit_deferred`, :func:`file_lock`), shared with every other writer.

This module re-exports the public names of the three, so ``from railrec.mcapio import X``
keeps working for every X it offered before the split.
"""

from __future__ import annotations

from railrec.digest import raw_digest
from railrec.files import TMP_PREFIX, atomic_output, commit_deferred, discard_deferred, file_lock
from railrec.mcapio.passages import (
    ESTIMATE_TOPIC,
    FORMAT_MAJOR,
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_TIME_NS,
    META_PASSAGE,
    META_PROVENANCE,
    META_STATION,
    META_TRUTH,
    SENSOR_TOPIC,
    append_estimates,
    channel_topics,
    passage_from_scan,
    passage_metadata,
    railrec_version,
    raw_message_bytes,
    read_passage,
    replace_many,
    station_metadata,
    write_passage,
    write_signals,
)
from railrec.mcapio.records import (
    MAGIC,
    MAX_CHUNK_BYTES,
    PROFILE,
    McapWriter,
    Scan,
    chunk_records,
    read_file,
    scan_mcap,
)


__all__ = [
    "ESTIMATE_TOPIC", "FORMAT_MAJOR", "FORMAT_NAME", "FORMAT_VERSION", "MAGIC", "MAX_CHUNK_BYTES",
    "MAX_TIME_NS", "META_PASSAGE", "META_PROVENANCE", "META_STATION", "META_TRUTH", "PROFILE",
    "SENSOR_TOPIC", "TMP_PREFIX", "McapWriter", "Scan", "append_estimates", "atomic_output",
    "channel_topics", "chunk_records", "commit_deferred", "discard_deferred", "file_lock",
    "passage_from_scan", "passage_metadata", "railrec_version", "raw_digest",
    "raw_message_bytes", "read_file", "read_passage", "replace_many", "scan_mcap",
    "station_metadata", "write_passage", "write_signals",
]
