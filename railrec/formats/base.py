"""What every format reader provides: channel descriptions and chunked reads.

A reader opens one acquisition file with the format's own library (npTDMS,
asammdf, h5py, or the CSV contract) and answers three questions without
loading whole channels: which channels the file has (:meth:`FormatReader.names`),
what one channel is (:class:`ChannelInfo`: length, unit, time base) and what
its samples ``[start, stop)`` are (:meth:`FormatReader.read`). Times that are
not implied by a rate come from a *time source* (a TDMS time channel, an MDF4
master channel, an HDF5 ``time_s`` dataset, the CSV ``time_s`` column), read in
chunks with :meth:`FormatReader.read_times`.
"""

from __future__ import annotations

from dataclasses import dataclass
import os
from pathlib import Path

import numpy as np

from railrec.errors import ImportDataError
from railrec.files import open_regular

#: sniffed format names, in the order ``railrec import`` documents them
FORMATS = ("csv", "tdms", "mdf", "hdf5")
EXTENSIONS = {".csv": "csv", ".tdms": "tdms", ".mf4": "mdf", ".mdf": "mdf", ".h5": "hdf5",
              ".hdf5": "hdf5"}
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of an acquisition file.

    name : str — the channel's name as a station's ``channel`` key spells it
    n : int — number of samples
    unit : str or None — the file's unit of the (converted) values, None if it states none
    fs : float or None — sampling rate in Hz when the file states it (waveform properties,
        ``fs`` attribute); None when the times come from ``time_key``
    t0_ns : int or None — UTC ns of the first sample when the file states it with ``fs``
    time_key : str or None — the time source of the channel (see :meth:`FormatReader.read_times`)
    time_ref_ns : int — UTC ns that the time source's values count from
    """

    name: str
    n: int
    unit: str | None = None
    fs: float | None = None
    t0_ns: int | None = None
    time_key: str | None = None
    time_ref_ns: int = 0


class FormatReader:
    """Base class of the format readers (one open file)."""

    format: str = ""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    # -- what the file holds
    def names(self) -> list[str]:
        """All channel names of the file (for error messages and the mapping)."""
        raise NotImplementedError

    def info(self, name: str) -> ChannelInfo:
        """Description of channel ``name`` (a KeyError if there is none)."""
        raise NotImplementedError

    # -- data
    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        """Samples ``[start, stop)`` of channel ``name``, numeric, in the file's dtype (file
        conversions applied); the plan converts them to float64 SI in one pass."""
        raise NotImplementedError

    def prepare(self, names: list[str]) -> None:
        """Told once which channels will be read (readers with a sequential pass use it)."""

    def read_many(self, names: list[str], start: int, stop: int) -> list[np.ndarray]:
        """:meth:`read` of several channels (readers that can read them in one pass do).

        An entry may also be a list of consecutive arrays (pieces of the range, e.g. the
        file's segments) to spare a concatenation."""
        return [self.read(n, start, stop) for n in names]

    def read_into(self, name: str, start: int, stop: int, out: np.ndarray) -> bool:
        """Samples ``[start, stop)`` of channel ``name`` straight into ``out`` (a contiguous
        1-D array of ``stop - start`` values) when the file holds them in ``out``'s dtype and
        the reader can read into memory it is given; False (nothing read) otherwise, and the
        caller uses :meth:`read_many`."""
        return False

    def read_times(self, key: str, start: int, stop: int) -> np.ndarray:
        """Times of samples ``[start, stop)`` of time source ``key``: float64 seconds from the
        ``time_ref_ns`` of the channels that use it."""
        raise NotImplementedError

    def time_bounds(self, key: str, n: int) -> tuple[float, float]:
        """Times of the first and the last sample of time source ``key`` (``n`` samples)."""
        return float(self.read_times(key, 0, 1)[0]), float(self.read_times(key, n - 1, n)[0])

    def close(self) -> None:
        pass

    def __enter__(self) -> "FormatReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def error(self, message: str) -> ImportDataError:
        return ImportDataError(message, self.path)


def detect_format(path: str | Path) -> str:
    """The format of ``path`` from its first bytes (magic numbers), else from its extension.

    Returns one of :data:`FORMATS`. A file whose content contradicts its extension is read
    as what its content is (a ``.csv`` that is really TDMS is read as TDMS).
    """
    path = Path(path)
    fd = open_regular(path, ImportDataError, what="file")  # regular files only: no FIFO hangs
    try:
        with os.fdopen(fd, "rb") as f:
            head = f.read(1024)
    except OSError as err:
        raise ImportDataError(f"cannot read: {err.strerror}", path) from None
    if head.startswith(b"TDSm"):
        return "tdms"
    if head.startswith((b"MDF     ", b"UnFinMF ")):
        return "mdf"
    if head.startswith(_HDF5_MAGIC) or _HDF5_MAGIC in head[512:520]:
        return "hdf5"
    if head.startswith(b"\x89MCAP"):
        raise ImportDataError("is an MCAP file (a passage already?); import reads CSV, TDMS, "
                              "MDF4 or HDF5", path)
    if not head:
        raise ImportDataError("empty file", path)
    ext = EXTENSIONS.get(path.suffix.lower())
    if ext not in (None, "csv"):
        raise ImportDataError(f"does not start like a {ext.upper()} file (magic bytes "
                              f"{head[:8]!r}); truncated or not that format", path)
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as err:
        if err.start < len(head) - 4:  # not just a multi-byte character cut by the 1 kB window
            raise ImportDataError(f"unknown format: not CSV text, TDMS, MDF4 or HDF5 (first bytes "
                                  f"{head[:8]!r})", path) from None
    return "csv"


def open_reader(path: str | Path, fmt: str | None = None) -> FormatReader:
    """Open ``path`` with the reader of its format (sniffed with :func:`detect_format`)."""
    fmt = fmt or detect_format(path)
    if fmt == "tdms":
        # lazy: import cycle (railrec.formats.tdms imports this module)
        from railrec.formats.tdms import TdmsReader as cls
    elif fmt == "mdf":
        # lazy: import cycle (railrec.formats.mdf imports this module)
        from railrec.formats.mdf import MdfReader as cls
    elif fmt == "hdf5":
        # lazy: import cycle (railrec.formats.hdf5 imports this module)
        from railrec.formats.hdf5 import Hdf5Reader as cls
    elif fmt == "csv":
        # lazy: import cycle (railrec.formats.csvfile imports this module)
        from railrec.formats.csvfile import CsvReader as cls
    else:
        raise ValueError(f"{fmt=} is not one of {FORMATS}")
    return cls(path)


def split_pieces(pieces: list, need: int) -> tuple[list, list]:
    """The first ``need`` samples of a queue of array pieces, and the rest of the queue.

    Streaming readers keep what a library handed them in pieces; a read of ``need`` samples
    takes whole pieces while they fit and cuts the one that straddles the boundary."""
    take, k, rest = [], 0, []
    for piece in pieces:
        if k >= need:
            rest.append(piece)
        elif k + len(piece) <= need:
            take.append(piece)
            k += len(piece)
        else:
            take.append(piece[:need - k])
            rest.append(piece[need - k:])
            k = need
    return take, rest


def library_message(err: BaseException) -> str:
    """One line of what a format library said."""
    text = " ".join(str(err).split()) or type(err).__name__
    if len(text) > 200:
        text = text[:197] + "..."
    return f"{type(err).__name__}: {text}"


def seconds_to_ns(t: float) -> int:
    return int(round(float(t) * 1e9))
