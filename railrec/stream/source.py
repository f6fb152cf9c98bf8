"""Stream sources: the plugin contract of ``railrec record SOURCE``.

A source yields :class:`Block` s: consecutive samples of every channel of one
station's stream, in SI units, with the stream sample index of the first
sample. Sources are plugins in the entry-point group ``railrec.sources``; the
entry point's name is the scheme of the source spec (``tcp://127.0.0.1:9000``
-> ``tcp``, ``file:day.tdms`` -> ``file``, ``sim:`` -> ``sim``) and its value a
:class:`Source` subclass.

Contract
--------
- ``Source(spec, station, **options)`` parses and validates the spec (raise
  :class:`railrec.errors.SourceError` with a one-line message on bad input)
  but does not block or open network ports yet.
- ``attach(archive)`` is called once by the recorder before :meth:`blocks`,
  with the archive directory (sources that write beside the archive, like the
  simulated site's ground truth, use it); the default does nothing.
- ``blocks()`` yields :class:`Block` s in increasing ``first_index`` order.
  A block whose ``first_index`` is larger than the previous block's end is a
  gap of that many samples (the recorder records it, never stitches it).
  A block with a different ``fs`` or channel set is a new stream (the
  recorder closes the passage in progress). The iterator ends when the
  stream ends; :meth:`close` (from another thread or a signal handler) makes
  it end soon, after the data already received.
- Samples are float64 in SI units (N, strain, m), converted from the
  source's units with the station's factors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterator, Mapping

import numpy as np

from railrec.errors import SourceError
from railrec.station import Station

ENTRY_POINT_GROUP = "railrec.sources"


@dataclass(frozen=True)
class StreamHeader:
    """What a stream is: station name, channel order, rate, time of index 0 and units.

    station : str — station name
    channels : tuple[str, ...] — sensor ids in data-row order
    fs : float — sampling rate in Hz
    t0_ns : int — UTC ns since the Unix epoch of stream sample index 0
    units : dict — sensor id -> unit of the values as sent (station units by default)
    """

    station: str
    channels: tuple[str, ...]
    fs: float
    t0_ns: int
    units: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Block:
    """Consecutive samples of all channels of a stream.

    channels : tuple[str, ...] — sensor ids in row order
    fs : float — sampling rate in Hz
    t0_ns : int — UTC ns of stream sample index 0 (not of this block)
    first_index : int — stream sample index of ``data[:, 0]``
    data : numpy.ndarray — float64, shape (len(channels), n), SI units
    """

    channels: tuple[str, ...]
    fs: float
    t0_ns: int
    first_index: int
    data: np.ndarray

    @property
    def n(self) -> int:
        return int(self.data.shape[1])

    @property
    def end_index(self) -> int:
        """Stream index one past the block's last sample."""
        return self.first_index + self.n

    def time_ns(self, index: int) -> int:
        """UTC ns of stream sample ``index``."""
        return self.t0_ns + int(round(index * 1e9 / self.fs))


class Source:
    """Base class of stream sources (see the module docstring for the contract)."""

    scheme: ClassVar[str] = ""
    description: ClassVar[str] = ""

    def __init__(self, spec: str, station: Station, **options: Any):
        self.spec = spec
        self.station = station
        self.options = dict(options)

    def attach(self, archive: Path) -> None:
        """Called once before :meth:`blocks` with the archive directory."""

    def blocks(self) -> Iterator[Block]:
        raise NotImplementedError

    def close(self) -> None:
        """Ask :meth:`blocks` to end soon (safe from another thread or a signal handler)."""

    def describe(self) -> str:
        """Short text for logs and the passage's ``stream.source`` metadata."""
        return self.spec


def available() -> dict[str, Any]:
    """Installed sources: {scheme: entry point} (not loaded)."""
    # lazy: start-up (importlib.metadata)
    from importlib.metadata import entry_points

    eps = entry_points(group=ENTRY_POINT_GROUP)
    return {ep.name: ep for ep in sorted(eps, key=lambda e: e.name)}


def scheme_of(spec: str) -> str:
    """``tcp://h:p`` -> ``tcp``; ``file:x`` -> ``file``; ``sim:`` -> ``sim``."""
    head, sep, _ = spec.partition(":")
    if not sep or not head:
        raise SourceError(f"source {spec!r} has no scheme; expected one of "
                          f"{', '.join(s + ':' for s in available()) or 'none installed'}")
    return head.lower()


def open_source(spec: str, station: Station, **options: Any) -> Source:
    """Build the source plugin for ``spec`` (not yet started)."""
    scheme = scheme_of(spec)
    eps = available()
    if scheme not in eps:
        raise SourceError(f"unknown source scheme {scheme!r} in {spec!r}; installed: "
                          f"{', '.join(eps) or 'none'}")
    try:
        cls = eps[scheme].load()
    except Exception as err:  # a broken plugin must not take the tool down silently
        raise SourceError(f"source plugin {scheme!r} failed to load: {type(err).__name__}: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, Source)):
        raise SourceError(f"entry point {scheme!r} is not a railrec Source class")
    return cls(spec, station, **options)
