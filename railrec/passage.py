"""Core objects: a ``Passage`` holding ``Signal``s of a ``Station``.

The same objects come from the MCAP reader, the CSV importer and the
simulator, and are what analyzers consume.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from railrec.station import Sensor, Station

SOURCES = ("measured", "simulated", "imported")


@dataclass
class Signal:
    """The samples of one sensor.

    Parameters
    ----------
    sensor : Sensor — the sensor description
    fs : float — sampling rate in Hz
    t0_ns : int — absolute time of the first sample in ns since the Unix epoch
    samples : numpy.ndarray — float64 samples in SI units (N, strain, m of wavelength shift)
    """

    sensor: Sensor
    fs: float
    t0_ns: int
    samples: np.ndarray

    def __post_init__(self) -> None:
        self.samples = np.asarray(self.samples, dtype=np.float64)
        if self.samples.ndim != 1:
            raise ValueError(f"samples of {self.sensor.id!r} must be 1-D, got shape {self.samples.shape}")
        if not (self.fs > 0):
            raise ValueError(f"fs={self.fs!r} must be > 0")
        self.t0_ns = int(self.t0_ns)

    @property
    def id(self) -> str:
        return self.sensor.id

    @property
    def unit(self) -> str:
        """SI unit of ``samples``."""
        return self.sensor.si_unit

    @property
    def duration_s(self) -> float:
        return len(self.samples) / self.fs

    def times(self) -> np.ndarray:
        """Times of the samples in s from the first sample of this signal."""
        return np.arange(len(self.samples)) / self.fs

    def __repr__(self) -> str:
        return (f"Signal({self.sensor.id!r}, kind={self.sensor.kind}, rail={self.sensor.rail}, "
                f"x={round(self.sensor.position_m, 9):g} m, fs={self.fs:.9g} Hz, n={len(self.samples)})")


@dataclass
class Passage:
    """One train passage over a station.

    Parameters
    ----------
    station : Station — the site
    signals : list[Signal] — one per sensor, in station order
    info : dict — passage info (``start_time_ns``, ``source``, ``railrec_version``, ...)
    truth : dict or None — ground truth of simulated passages (SI units), else None
    estimates : dict — analyzer name -> {estimate name -> numpy array or JSON-able value}
    provenance : dict — analyzer name -> provenance record (version, config, input digest, ...)
    """

    station: Station
    signals: list[Signal]
    info: dict[str, Any] = field(default_factory=dict)
    truth: dict[str, Any] | None = None
    estimates: dict[str, dict[str, Any]] = field(default_factory=dict)
    provenance: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.signals = list(self.signals)
        ids = [s.sensor.id for s in self.signals]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate signals for sensors {ids}")
        self.info = dict(self.info)
        self.info.setdefault("start_time_ns", self.signals[0].t0_ns if self.signals else time.time_ns())
        self.info.setdefault("source", "measured")

    # -- container behaviour -------------------------------------------------
    def __iter__(self) -> Iterator[Signal]:
        return iter(self.signals)

    def __len__(self) -> int:
        return len(self.signals)

    def __getitem__(self, key: int | str) -> Signal:
        if isinstance(key, str):
            for s in self.signals:
                if s.sensor.id == key:
                    return s
            raise KeyError(key)
        return self.signals[key]

    def select(self, kind: str | None = None, rail: str | None = None,
               id: str | list[str] | None = None) -> list[Signal]:
        """Signals matching all given criteria (kind, rail, sensor id or ids), in station order."""
        ids = [id] if isinstance(id, str) else id
        return [s for s in self.signals
                if (kind is None or s.sensor.kind == kind)
                and (rail is None or s.sensor.rail == rail)
                and (ids is None or s.sensor.id in ids)]

    # -- derived facts ---------------------------------------------------------
    @property
    def start_time_ns(self) -> int:
        return int(self.info["start_time_ns"])

    @property
    def fs(self) -> float:
        """Common sampling rate in Hz (raises if signals differ)."""
        rates = {s.fs for s in self.signals}
        if len(rates) != 1:
            raise ValueError(f"signals have different sampling rates: {sorted(rates)}")
        return rates.pop()

    @property
    def duration_s(self) -> float:
        """Duration in s from the first sample of the passage to the end of the longest signal."""
        if not self.signals or all(len(s.samples) == 0 for s in self.signals):
            return float(self.info.get("duration_s", 0.0))
        t0 = min(s.t0_ns for s in self.signals)
        return max((s.t0_ns - t0) / 1e9 + s.duration_s for s in self.signals)

    def __repr__(self) -> str:
        return (f"Passage(station={self.station.name!r}, {len(self.signals)} signals, "
                f"{self.duration_s:.3f} s, source={self.info.get('source')}, "
                f"estimates={sorted(self.estimates)})")
