"""Measured data formats: CSV, TDMS, MDF4 and HDF5 import, channel mapping and scaling, export.

Readers use the field's own libraries (npTDMS, asammdf, h5py) and read channel
by channel in chunks, never a whole file at once (SPEC.md "Measured data
formats"; user documentation in docs/formats.md).

- :func:`import_file` — a data file plus a station -> a passage file
- :func:`iter_blocks` — a data file as :class:`railrec.stream.source.Block` s (the recorder's
  ``file:`` source)
- :func:`export_passage` — a passage -> CSV, Parquet, TDMS or MDF4
- :func:`detect_format`, :func:`open_reader`, :func:`plan` — the parts they are made of
"""

from railrec.formats.base import (
    EXTENSIONS,
    FORMATS,
    ChannelInfo,
    FormatReader,
    detect_format,
    open_reader,
)
from railrec.formats.importer import Plan, import_file, iter_blocks, plan


def export_passage(*args, **kwargs):
    """See :func:`railrec.formats.export.export_passage`."""
    # lazy: import cycle (railrec.formats.export imports this module)
    from railrec.formats.export import export_passage as _export

    return _export(*args, **kwargs)


def write_passage_chunks(*args, **kwargs):
    """See :func:`railrec.formats._writer.write_passage_chunks` (the bounded-memory writer)."""
    from railrec.formats._writer import write_passage_chunks as _write  # lazy: mcap on demand

    return _write(*args, **kwargs)


EXPORT_FORMATS = ("csv", "parquet", "tdms", "mf4")

__all__ = ["EXPORT_FORMATS", "EXTENSIONS", "FORMATS", "ChannelInfo", "FormatReader", "Plan",
           "detect_format", "export_passage", "import_file", "iter_blocks", "open_reader", "plan",
           "write_passage_chunks"]
