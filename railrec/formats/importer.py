"""From an acquisition file and a station to samples in SI units: mapping, units, time checks.

:func:`plan` maps every sensor of the station to a channel of the file (its
``channel`` key, default its id), checks the file's unit against the
station's, and establishes one time base (rate, start, length) for the whole
sensor set. :meth:`Plan.rows` then reads any range of samples of all sensors,
checking on the way that times are uniform and values finite. Import
(:func:`import_file`) and the recorder's file source (:func:`iter_blocks`)
both read through a plan, chunk by chunk.

With ``resample=True`` every channel is instead interpolated linearly
(``numpy.interp``) onto one uniform grid at the highest rate of the set, over
the time span all channels cover; NaN samples are dropped before the
interpolation (NaN runs are bridged linearly). This holds the whole result in
memory and is stated in the passage info (``resample``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from railrec.errors import ImportDataError, RailrecError
from railrec.formats.base import ChannelInfo, FormatReader, open_reader
from railrec.station import Sensor, Station
from railrec.formats.base import detect_format

UNIFORM_TOLERANCE = 0.01      # a step may differ from 1/fs by 1 % (as the CSV contract)
MAX_TIME_NS = 253_402_300_799 * 10**9
RESAMPLE_METHOD = "linear"
#: float32 bytes of all sensors read per step of an import (the chunked writer's read size):
#: large steps spend less per-call time in the readers, small ones less memory
STEP_BYTES = 16 << 20


def read_step(n_sensors: int) -> int:
    """Samples per sensor read per step of an import: ~STEP_BYTES of float32 rows, a whole
    number of 1000-sample blocks, 64 000 .. 1 000 000."""
    k = STEP_BYTES // (4 * max(1, n_sensors)) // 1000
    return 1000 * min(1000, max(64, k))


_LIST_MAX = 30


def _norm_unit(u: str | None) -> str | None:
    if u is None:
        return None
    u = u.strip().replace("µ", "u").replace("μ", "u")
    return u or None


def _channel_list(names: list[str]) -> str:
    shown = ", ".join(names[:_LIST_MAX])
    if len(names) > _LIST_MAX:
        shown += f", ... ({len(names) - _LIST_MAX} more)"
    return shown or "none"


@dataclass
class SensorMap:
    """Where one sensor's samples come from and how they become SI values.

    sensor : Sensor — the station's sensor
    info : ChannelInfo — the file's channel
    file_unit : str or None — the unit the file states for the channel
    scale, offset : float or None — applied as ``scale * raw + offset`` (None: not applied)
    fs : float — the channel's rate in Hz; t0_ns : int — UTC ns of its first sample
    """

    sensor: Sensor
    info: ChannelInfo
    file_unit: str | None
    scale: float | None
    offset: float | None
    fs: float = 0.0
    t0_ns: int = 0

    @property
    def where(self) -> str:
        return f"channel {self.info.name!r} (sensor {self.sensor.id!r})"


@dataclass
class Plan:
    """One time base for a station's sensors read from one open file."""

    reader: FormatReader
    station: Station
    maps: list[SensorMap]
    fs: float
    t0_ns: int
    n: int
    resample: dict[str, Any] | None = None
    _last_time: dict[str, tuple[int, float]] = field(default_factory=dict)
    _resampled: np.ndarray | None = None

    @property
    def format(self) -> str:
        return self.reader.format

    def passage_info(self) -> dict[str, Any]:
        """The passage info of an import: source format, file, channel mapping, scaling."""
        info: dict[str, Any] = {"start_time_ns": self.t0_ns, "source": "imported",
                                "imported_from": self.reader.path.name,
                                "source_format": self.format,
                                "channel_map": {m.sensor.id: m.info.name for m in self.maps}}
        units = {m.sensor.id: m.file_unit for m in self.maps if m.file_unit is not None}
        if units:
            info["file_units"] = units
        scaling = {m.sensor.id: {"scale": 1.0 if m.scale is None else m.scale,
                                 "offset": 0.0 if m.offset is None else m.offset}
                   for m in self.maps if m.scale is not None or m.offset is not None}
        if scaling:
            info["scaling"] = scaling
        if self.resample is not None:
            info["resample"] = self.resample
        return info

    # -- reading
    def rows(self, start: int, stop: int, dtype=np.float64,
             out: np.ndarray | None = None) -> np.ndarray:
        """Samples ``[start, stop)`` of every sensor in SI units, shape (n_sensors, stop - start).

        ``dtype`` float64 (default) or float32: the values the passage file stores, exactly
        ``float32(float64 SI value)`` (what the passage writer makes of the float64 rows).
        A float32 channel whose factor to SI is a float32 number (1, 1000) and that has no
        scale/offset is converted in one float32 multiply: the float64 product of two
        float32 numbers is exact, so rounding it to float32 gives the float32 product.

        ``out``: an array of that dtype with room for the rows (at least ``stop - start``
        columns) to fill instead of a new one (no page faults of fresh memory per call).

        Raises ImportDataError on non-uniform time, NaN/inf samples or, for float32, values
        beyond the float32 range (naming the channel).
        """
        dtype = np.dtype(dtype)
        if dtype not in (np.float64, np.float32):
            raise ValueError(f"{dtype=} must be float64 or float32")
        if self._resampled is not None:
            return self._resampled[:, start:stop].astype(dtype, copy=False)
        if out is None:
            out = np.empty((len(self.maps), stop - start), dtype)
        else:
            out = out[:, :stop - start]
            if out.dtype != dtype or out.shape != (len(self.maps), stop - start):
                raise ValueError(f"out {out.dtype} {out.shape} does not fit ({dtype}, "
                                 f"({len(self.maps)}, {stop - start}))")
        checked: set[str] = set()
        for m in self.maps:
            key = m.info.time_key
            if key is not None and key not in checked:
                checked.add(key)
                self._check_times(m, start, stop)
        tmp = np.empty(0)
        total = 0.0  # max - min of every piece, summed: NaN/inf if a value is (while in cache)
        direct: set[int] = set()  # rows read straight into ``out`` (float32 x float32 factor)
        with np.errstate(over="ignore", invalid="ignore"):  # reported below, by sample
            if dtype == np.float32:
                for i, m in enumerate(self.maps):
                    f = m.sensor.to_si
                    if (m.scale is None and m.offset is None and float(np.float32(f)) == f
                            and self.reader.read_into(m.info.name, start, stop, out[i])):
                        direct.add(i)  # converted in place while in cache (as _convert)
                        np.multiply(out[i], np.float32(f), out=out[i], dtype=np.float32)
                        if stop > start:
                            total += (float(np.maximum.reduce(out[i]))
                                      - float(np.minimum.reduce(out[i])))
            rest = [m.info.name for i, m in enumerate(self.maps) if i not in direct]
            got = iter(self.reader.read_many(rest, start, stop) if rest else [])
            raws = [None if i in direct else next(got) for i in range(len(self.maps))]
            for i, (m, raw) in enumerate(zip(self.maps, raws)):
                if raw is None:
                    continue
                k = 0
                for piece in raw if isinstance(raw, list) else [raw]:  # a reader's segments
                    dst = out[i, k:k + len(piece)]
                    k += len(piece)
                    if dtype == np.float64 or self._f32_exact(m, piece):
                        self._convert(m, piece, out=dst)
                    else:  # float64 SI values, then rounded to float32 as the writer does
                        if tmp.size < len(piece):
                            tmp = np.empty(len(piece))
                        np.copyto(dst, self._convert(m, piece, out=tmp[:len(piece)]),
                                  casting="same_kind")
                    if len(dst):  # maximum/minimum propagate NaN; half np.add.reduce's cost
                        total += float(np.maximum.reduce(dst)) - float(np.minimum.reduce(dst))
        # a NaN/inf makes the total non-finite (a finite total can only overflow for float64
        # values near the dtype's maximum, which the exact check clears)
        if not np.isfinite(total) and not np.isfinite(out).all():
            self._raise_bad(out, start, stop, raws)
        return out

    @staticmethod
    def _f32_exact(m: SensorMap, raw: np.ndarray) -> bool:
        """True when the float32 SI value of ``raw`` is one float32 multiply (see rows)."""
        f = m.sensor.to_si
        return (raw.dtype == np.float32 and m.scale is None and m.offset is None
                and float(np.float32(f)) == f)

    def _raise_bad(self, out: np.ndarray, start: int, stop: int, raws: list) -> None:
        for i, m in enumerate(self.maps):
            bad = ~np.isfinite(out[i])
            if not bad.any():
                continue
            j = int(np.argmax(bad))
            run = int(np.argmax(~bad[j:])) if not bad[j:].all() else bad.size - j
            if out.dtype == np.float32:  # the float64 SI value may be finite: out of range
                raw = raws[i] if not isinstance(raws[i], list) else np.concatenate(raws[i])
                if raw is None:  # read into ``out`` and converted there: read it again
                    raw = self.reader.read(m.info.name, start, stop)
                with np.errstate(over="ignore", invalid="ignore"):
                    v = float(self._convert(m, raw[j:j + 1])[0])
                if np.isfinite(v):
                    raise ImportDataError(
                        f"{m.where}: sample {start + j} (t = {(start + j) / self.fs:.6f} s) is "
                        f"{v:.6g} {m.sensor.si_unit}, beyond the float32 range of passage "
                        f"files (|value| <= {float(np.finfo(np.float32).max):.4g})",
                        self.reader.path)
            raise ImportDataError(
                f"{m.where}: {run} NaN/inf sample{'s' if run > 1 else ''} from sample "
                f"{start + j} (t = {(start + j) / self.fs:.6f} s); "
                "--resample interpolates over them", self.reader.path)

    @staticmethod
    def _convert(m: SensorMap, raw: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """SI values = ((scale * raw) + offset) * to_si, in this order of float64 operations
        (no scale/offset: raw * to_si, as the CSV importer computes); into ``out`` (float64,
        or float32 when :meth:`_f32_exact`)."""
        v = raw
        if m.scale is not None or m.offset is not None:
            v = np.asarray(raw, dtype=np.float64)
            if m.scale is not None:
                v = v * m.scale
            if m.offset is not None:
                v = v + m.offset
        if out is not None and out.dtype == np.float32:
            return np.multiply(v, np.float32(m.sensor.to_si), out=out, dtype=np.float32)
        return np.multiply(v, m.sensor.to_si, out=out, dtype=np.float64)

    def _check_times(self, m: SensorMap, start: int, stop: int) -> None:
        key = m.info.time_key
        t = self.reader.read_times(key, start, stop)
        prev = self._last_time.get(key)
        if prev is not None and prev[0] == start - 1:
            t_ext, base = np.concatenate(([prev[1]], t)), start - 1
        else:
            t_ext, base = t, start
        if t.size:
            self._last_time[key] = (stop - 1, float(t[-1]))
        if t_ext.size < 2:
            return
        d = np.diff(t_ext)
        step = 1.0 / m.fs
        bad = np.flatnonzero(~(d > 0) | (np.abs(d - step) > UNIFORM_TOLERANCE * step))
        if not bad.size:
            return
        k = int(bad[0])
        i = base + k + 1  # the sample whose step from the previous one is wrong
        what = "not strictly increasing" if not d[k] > 0 else "not uniform within 1 %"
        where = (f"line {i + 2}, column 'time_s'" if self.format == "csv"
                 else f"{m.where}, time {key!r}")
        raise ImportDataError(f"{where}: time is {what} at sample {i} (step {d[k]:.6g} s, "
                              f"expected {step:.6g} s); --resample interpolates onto a uniform "
                              "grid", self.reader.path)

    def blocks(self, block_samples: int) -> Iterator[tuple[int, np.ndarray]]:
        for a in range(0, self.n, block_samples):
            b = min(self.n, a + block_samples)
            yield a, self.rows(a, b)


def plan(reader: FormatReader, station: Station, *, start_time_ns: int | None = None,
         resample: bool = False) -> Plan:
    """Map the station's sensors to the file's channels and fix one time base.

    Raises ImportDataError (one line, naming the file) for a missing channel (listing the
    file's channels), a unit mismatch (naming sensor and both units), channels of the set
    at different rates, start times or lengths (unless ``resample``).
    """
    path = reader.path
    names = reader.names()
    maps: list[SensorMap] = []
    for s in station.sensors:
        try:
            info = reader.info(s.channel_name)
        except KeyError:
            raise ImportDataError(f"sensor {s.id!r}: no channel {s.channel_name!r} in the "
                                  f"{reader.format.upper()} file; it has: {_channel_list(names)}",
                                  path) from None
        maps.append(_unit_map(reader, s, info))
    if reader.format == "csv":
        used = {m.info.name for m in maps}
        extra = [c for c in names if c not in used]
        if extra:
            raise ImportDataError(f"line 1: column {extra[0]!r} is not a channel of a sensor "
                                  f"of station {station.name!r}", path)
    reader.prepare([m.info.name for m in maps])
    for m in maps:
        _time_base(reader, m)
    if resample:
        return _resample_plan(reader, station, maps, start_time_ns)
    ref = maps[0]
    for m in maps[1:]:
        if m.info.n != ref.info.n:
            raise ImportDataError(f"{m.where} has {m.info.n} samples, {ref.where} has "
                                  f"{ref.info.n}; --resample takes the span they share", path)
        drift = abs(1.0 / m.fs - 1.0 / ref.fs) * max(ref.info.n - 1, 1)
        if drift > UNIFORM_TOLERANCE / ref.fs:
            raise ImportDataError(f"{m.where} is sampled at {m.fs:.9g} Hz, {ref.where} at "
                                  f"{ref.fs:.9g} Hz; --resample brings them to one rate", path)
        if abs(m.t0_ns - ref.t0_ns) > UNIFORM_TOLERANCE / ref.fs * 1e9:
            raise ImportDataError(f"{m.where} starts {(m.t0_ns - ref.t0_ns) / 1e9:+.9f} s after "
                                  f"{ref.where}; --resample aligns them", path)
    t0 = ref.t0_ns if start_time_ns is None else int(start_time_ns)
    _check_start(reader, t0, start_time_ns is None)
    return Plan(reader, station, maps, ref.fs, t0, ref.info.n)


def _unit_map(reader: FormatReader, s: Sensor, info: ChannelInfo) -> SensorMap:
    u = _norm_unit(info.unit)
    scaling = s.scale is not None or s.offset is not None
    where = f"sensor {s.id!r}: channel {info.name!r}"
    if u is not None and u == s.unit:
        # already in the sensor's unit: scale/offset turn raw values into it, nothing to do
        return SensorMap(s, info, info.unit, None, None)
    if u is not None and not scaling:
        raise ImportDataError(f"{where} is in {info.unit!r} but the station's unit is {s.unit!r} "
                              "(give 'scale'/'offset' to convert raw values)", reader.path)
    return SensorMap(s, info, info.unit, s.scale, s.offset)


def _time_base(reader: FormatReader, m: SensorMap) -> None:
    info = m.info
    if info.n < 2:
        raise ImportDataError(f"{m.where}: needs at least 2 samples, got {info.n}", reader.path)
    if info.fs is not None:
        m.fs, m.t0_ns = float(info.fs), int(info.t0_ns or 0)
        return
    first, last = reader.time_bounds(info.time_key, info.n)
    if not (math.isfinite(first) and math.isfinite(last)) or not last > first:
        raise ImportDataError(f"{m.where}, time {info.time_key!r}: time is not increasing "
                              f"({first!r} s first, {last!r} s last); --resample cannot fix that",
                              reader.path)
    m.fs = (info.n - 1) / (last - first)
    if not 0 <= info.time_ref_ns + first * 1e9 <= MAX_TIME_NS:
        m.t0_ns = -1
    else:
        m.t0_ns = info.time_ref_ns + int(round(first * 1e9))


def _check_start(reader: FormatReader, t0: int, from_file: bool) -> None:
    if not 0 <= t0 <= MAX_TIME_NS:
        if from_file:
            raise ImportDataError("the first sample's time cannot be read as seconds since 1970 "
                                  "(the default start time); give the record start with "
                                  "--start-time", reader.path)
        raise ImportDataError(f"start time {t0} ns is outside 1970..9999", reader.path)


def _resample_plan(reader: FormatReader, station: Station, maps: list[SensorMap],
                   start_time_ns: int | None) -> Plan:
    fs = max(m.fs for m in maps)
    ref_ns = min(m.t0_ns for m in maps)
    begin = max((m.t0_ns - ref_ns) / 1e9 for m in maps)
    end = min((m.t0_ns - ref_ns) / 1e9 + (m.info.n - 1) / m.fs for m in maps)
    if not end > begin:
        raise ImportDataError("the channels of the station share no time span", reader.path)
    n = int(math.floor((end - begin) * fs * (1 + 1e-12))) + 1
    grid = begin + np.arange(n) / fs
    out = np.empty((len(maps), n))
    report: dict[str, Any] = {}
    for i, m in enumerate(maps):
        raw = np.concatenate([reader.read(m.info.name, a, min(m.info.n, a + (1 << 20)))
                              for a in range(0, m.info.n, 1 << 20)])
        if m.info.time_key is None:
            t = (m.t0_ns - ref_ns) / 1e9 + np.arange(m.info.n) / m.fs
        else:
            t = np.concatenate([reader.read_times(m.info.time_key, a,
                                                  min(m.info.n, a + (1 << 20)))
                                for a in range(0, m.info.n, 1 << 20)])
            t = t + (m.info.time_ref_ns - ref_ns) / 1e9
        ok = np.isfinite(raw) & np.isfinite(t)
        if ok.sum() < 2:
            raise ImportDataError(f"{m.where}: fewer than 2 finite samples", reader.path)
        tt, vv = t[ok], raw[ok]
        if not np.all(np.diff(tt) > 0):
            k = int(np.argmax(~(np.diff(tt) > 0))) + 1
            raise ImportDataError(f"{m.where}: time is not strictly increasing at sample {k}; "
                                  "cannot resample", reader.path)
        out[i] = Plan._convert(m, np.interp(grid, tt, vv))
        report[m.sensor.id] = {"fs_hz": m.fs, "nan_samples": int(raw.size - ok.sum())}
    t0 = ref_ns + int(round(begin * 1e9)) if start_time_ns is None else int(start_time_ns)
    _check_start(reader, t0, start_time_ns is None)
    p = Plan(reader, station, maps, fs, t0, n)
    p.resample = {"method": RESAMPLE_METHOD,
                  "description": "numpy.interp onto a uniform grid at the highest channel rate "
                                 "over the span all channels cover; NaN samples dropped first",
                  "fs_hz": fs, "channels": report}
    p._resampled = out
    return p


def _uses_import_keys(station: Station) -> bool:
    return any(s.channel is not None or s.scale is not None or s.offset is not None
               for s in station.sensors)


def import_file(path: str | Path, station: Station, output: str | Path, *,
                start_time_ns: int | None = None, resample: bool = False,
                compression: str = "zstd", force: bool = False) -> dict[str, Any]:
    """Import an acquisition file (CSV, TDMS, MDF4, HDF5) into a passage file.

    Parameters
    ----------
    path : str or Path — the data file (format sniffed from its content)
    station : Station — the site; each sensor reads the channel of its ``channel`` key
    output : str or Path — the passage file to write (atomic)
    start_time_ns : int or None — UTC ns of the first sample (default: from the file)
    resample : bool — interpolate channels onto one uniform grid instead of refusing them
    compression : str — chunk compression "zstd", "lz4" or "" (none)
    force : bool — replace an existing ``output``

    Returns a summary: format, sensors, fs_hz, n_samples, duration_s, channel_map.
    """
    path, output = Path(path), Path(output)
    if output.is_dir():
        raise RailrecError("output path is a directory", output)
    if output.exists() and not force:
        raise RailrecError("output exists; use --force to replace it", output)
    if output.exists() and path.exists() and output.resolve() == path.resolve():
        raise RailrecError("output is the input file", output)
    fmt = detect_format(path)
    if fmt == "csv" and not resample and not _uses_import_keys(station):
        # the CSV contract's own importer, streaming: the bytes of write_passage(read_csv())
        # lazy: start-up (railrec.csvimport, railrec.passage, csv)
        from railrec.csvimport import import_csv

        r = import_csv(path, station, output, start_time_ns=start_time_ns,
                       compression=compression)
        return {"format": "csv", "sensors": len(station.sensors), "fs_hz": r["fs_hz"],
                "n_samples": r["n_samples"], "duration_s": r["duration_s"],
                "channel_map": {s.id: s.id for s in station.sensors}}
    # lazy: import cycle (railrec.formats._writer imports this module)
    from railrec.formats._writer import write_passage_chunks

    with open_reader(path, fmt) as reader:
        pl = plan(reader, station, start_time_ns=start_time_ns, resample=resample)
        step = read_step(len(pl.maps))
        buf = np.empty((len(pl.maps), step), np.float32)  # one buffer: no fresh pages a step
        write_passage_chunks(output, station, pl.passage_info(), pl.fs, pl.t0_ns, pl.n,
                             lambda a, b: pl.rows(a, b, np.float32, out=buf),
                             compression=compression, block_samples=1000,
                             chunk_blocks=step // 1000)
    return {"format": fmt, "sensors": len(pl.maps), "fs_hz": pl.fs, "n_samples": pl.n,
            "duration_s": pl.n / pl.fs, "channel_map": {m.sensor.id: m.info.name
                                                       for m in pl.maps}}


def iter_blocks(path: str | Path, station: Station, *, block_samples: int = 65536,
                start_time_ns: int | None = None) -> Iterator["Block"]:  # noqa: F821
    """Yield the samples of an acquisition file of any format as stream Blocks.

    Parameters
    ----------
    path : str or Path — CSV, TDMS, MDF4 or HDF5 file
    station : Station — sensor -> channel mapping (``channel`` key), units, scaling
    block_samples : int — samples per block (the last block may be shorter)
    start_time_ns : int or None — UTC ns of sample 0 (default: from the file)

    Yields :class:`railrec.stream.source.Block` with ``channels`` the sensor ids in station
    order, float64 SI data of shape (n_sensors, <= block_samples), consecutive
    ``first_index``. The file is read chunk by chunk (memory ~ one block); errors (missing
    channel, unit mismatch, different rates, non-uniform time, NaN) are ImportDataError,
    raised before the first block or at the block where they occur.
    """
    # lazy: start-up (railrec.stream.source)
    from railrec.stream.source import Block

    if block_samples < 1:
        raise ValueError(f"{block_samples=} must be >= 1")
    with open_reader(path) as reader:
        pl = plan(reader, station, start_time_ns=start_time_ns)
        ids = tuple(station.ids)
        for a, rows in pl.blocks(block_samples):
            yield Block(channels=ids, fs=pl.fs, t0_ns=pl.t0_ns, first_index=a, data=rows)
