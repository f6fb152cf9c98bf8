"""Exception hierarchy: every error a user can cause is a ``RailrecError``.

Each error carries the path it concerns and formats a one-line message, so the
CLI can print ``str(err)`` to stderr and exit non-zero without a traceback.
"""

from __future__ import annotations

from pathlib import Path


class RailrecError(Exception):
    """Root of all railrec errors. ``str(err)`` is a one-line message."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class StationError(RailrecError):
    """Invalid station file (unknown key, duplicate id, bad kind/rail/unit, ...)."""


class ImportDataError(RailrecError):
    """Invalid CSV data for import (names row/column where it applies)."""


class PassageFormatError(RailrecError):
    """A file that is not a valid railrec passage (not MCAP, truncated, corrupt, ...)."""


class SchemaVersionError(PassageFormatError):
    """A file written with a newer, unsupported major schema version."""


class AnalyzerError(RailrecError):
    """Unknown analyzer, bad analyzer configuration or a failed analysis."""


class ConfigError(RailrecError):
    """Invalid configuration value (``--set`` option, campaign file, ...)."""


class SimulationError(RailrecError):
    """Invalid simulation input (vehicle/train file, layout, parameters)."""


class LockedError(RailrecError):
    """Another process holds the lock of this passage file."""


class SourceError(RailrecError):
    """Bad stream source spec, or a source that cannot start (port in use, file missing, ...)."""
