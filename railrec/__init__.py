"""railrec: railway wayside measurement passages in MCAP — record, analyze, review, simulate."""

from __future__ import annotations

from railrec._version import __version__  # static: importlib.metadata costs ~20 ms of start-up

from railrec.errors import (  # noqa: E402
    AnalyzerError,
    ImportDataError,
    PassageFormatError,
    RailrecError,
    SchemaVersionError,
    StationError,
)
from railrec.station import Sensor, Station, load_station  # noqa: E402

_LAZY = {"Passage": "railrec.passage", "Signal": "railrec.passage"}


def __getattr__(name: str):
    """Import numpy-backed objects on first use (keeps `railrec --help` and re-runs fast)."""
    if name in _LAZY:
        import importlib  # lazy: only the numpy-backed names need it

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'railrec' has no attribute {name!r}")


def read(path, *, estimates: bool = True) -> "Passage":
    """Read a passage file (MCAP). See :func:`railrec.mcapio.read_passage`."""
    from railrec.mcapio import read_passage  # lazy: numpy/MCAP; `import railrec` stays light

    return read_passage(path, estimates=estimates)


def write(passage: "Passage", path, **kwargs) -> None:
    """Write a passage to an MCAP file atomically. See :func:`railrec.mcapio.write_passage`."""
    from railrec.mcapio import write_passage  # lazy: numpy/MCAP; `import railrec` stays light

    write_passage(passage, path, **kwargs)


__all__ = [
    "AnalyzerError", "ImportDataError", "Passage", "PassageFormatError", "RailrecError",
    "SchemaVersionError", "Sensor", "Signal", "Station", "StationError", "load_station",
    "read", "write", "__version__",
]
