"""Passages out to the formats other tools read: CSV, Parquet, TDMS, MDF4.

Samples are written in the station's units (kN, ustrain, ...) as float64 with
the unit in the format's metadata, under the sensor's channel name (the
``channel`` key, default the id), and with the passage's time base: an import
of the export with the same station gives the same samples back (SPEC.md
"Measured data formats"; the tests check every format).

- ``csv``: the CSV import contract (``time_s`` from 0; give ``--start-time`` on re-import),
  columns named by the channel names
- ``parquet``: table of ``time_s`` + one column per sensor id (field metadata ``unit``,
  schema metadata station TOML, start time, rate) and a second file
  ``<name>.estimates.parquet``: one row per estimate value
  (analyzer, estimate, index, value, json)
- ``tdms``: group/channel from the channel name (group = station name when the name has no
  ``/``), waveform properties ``wf_start_time``, ``wf_increment``, ``unit_string``
- ``mf4``: one channel group with a master time channel (s from the header start time)
"""

from __future__ import annotations

import io
import json
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from railrec.errors import RailrecError
from railrec.mcapio import atomic_output, read_passage
from railrec.passage import Passage

EXPORT_FORMATS = ("csv", "parquet", "tdms", "mf4")
SUFFIX = {"csv": ".csv", "parquet": ".parquet", "tdms": ".tdms", "mf4": ".mf4"}
ESTIMATES_SUFFIX = ".estimates.parquet"
_TDMS_EPOCH_S = 2_082_844_800


def _check_passage(p: Passage, path: Path) -> int:
    rates = {s.fs for s in p.signals}
    starts = {s.t0_ns for s in p.signals}
    lengths = {len(s.samples) for s in p.signals}
    if len(rates) > 1 or len(starts) > 1 or len(lengths) > 1:
        raise RailrecError("signals differ in rate, start or length; the export formats hold "
                           "one time base", path)
    return lengths.pop() if lengths else 0


def _values(p: Passage) -> list[np.ndarray]:
    """Samples in the station's units (float64)."""
    return [s.samples / s.sensor.to_si for s in p.signals]


def export_passage(paths: Iterable[str | Path], out: str | Path, fmt: str, *,
                   force: bool = False) -> list[Path]:
    """Export passage files to ``fmt``; returns the files written.

    Parameters
    ----------
    paths : passage files (.mcap)
    out : str or Path — output file (one passage) or existing directory (files named
        ``<passage stem><suffix>``; required for several passages)
    fmt : str — one of :data:`EXPORT_FORMATS`
    force : bool — replace existing output files
    """
    if fmt not in EXPORT_FORMATS:
        raise RailrecError(f"export format {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
    paths = [Path(p) for p in paths]
    out = Path(out)
    if len(paths) > 1 and not out.is_dir():
        raise RailrecError("several passages need an existing output directory", out)
    targets = [out / (p.stem + SUFFIX[fmt]) if out.is_dir() else out for p in paths]
    for t in targets:
        extra = [t, t.with_name(t.name.removesuffix(SUFFIX[fmt]) + ESTIMATES_SUFFIX)] \
            if fmt == "parquet" else [t]
        for x in extra:
            if x.exists() and not force:
                raise RailrecError("output exists; use --force to replace it", x)
    written: list[Path] = []
    for src, dst in zip(paths, targets):
        p = read_passage(src)
        n = _check_passage(p, src)
        if fmt == "csv":
            _write_csv(p, n, dst)
            written.append(dst)
        elif fmt == "tdms":
            _write_tdms(p, n, dst)
            written.append(dst)
        elif fmt == "mf4":
            _write_mf4(p, n, dst)
            written.append(dst)
        else:
            written.extend(_write_parquet(p, n, dst))
    return written


# ------------------------------------------------------------------ CSV
def _write_csv(p: Passage, n: int, dst: Path) -> None:
    """The CSV import contract as :func:`railrec.csvimport.write_csv` writes it, with the
    sensors' channel names as column names (the sensor ids unless ``channel`` is set)."""
    buf = io.StringIO()
    buf.write(",".join(["time_s"] + [s.sensor.channel_name for s in p.signals]) + "\n")
    np.savetxt(buf, np.column_stack([np.arange(n) / p.fs] + _values(p)), delimiter=",",
               fmt="%.9g")
    with atomic_output(dst) as f:
        f.write(buf.getvalue().encode())


# ------------------------------------------------------------------ TDMS
def tdms_timestamp(t_ns: int):
    """The npTDMS timestamp (2^-64 s fractions) of UTC ns since the Unix epoch (exact)."""
    # lazy: start-up (nptdms.timestamp)
    from nptdms.timestamp import TdmsTimestamp

    s, r = divmod(int(t_ns), 10**9)
    return TdmsTimestamp(s + _TDMS_EPOCH_S, ((r << 64) + 5 * 10**8) // 10**9)


def _split_channel(name: str, default_group: str) -> tuple[str, str]:
    group, sep, channel = name.partition("/")
    return (group, channel) if sep and group and channel else (default_group, name)


def _write_tdms(p: Passage, n: int, dst: Path) -> None:
    # lazy: start-up (nptdms)
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    fs, t0 = p.fs, p.signals[0].t0_ns
    root = RootObject(properties={"name": p.station.name, "railrec_source": p.info.get("source", ""),
                                  "railrec_station_toml": p.station.to_toml()})
    objs: list[Any] = [root]
    groups = []
    for s, v in zip(p.signals, _values(p)):
        g, c = _split_channel(s.sensor.channel_name, p.station.name)
        if g not in groups:
            groups.append(g)
            objs.append(GroupObject(g))
        objs.append(ChannelObject(g, c, v, properties={
            "unit_string": s.sensor.unit, "wf_start_time": tdms_timestamp(t0),
            "wf_start_offset": 0.0, "wf_increment": 1.0 / fs, "wf_samples": n,
            "railrec_sensor_id": s.sensor.id, "railrec_kind": s.sensor.kind}))
    with atomic_output(dst) as f:
        with TdmsWriter(f) as w:
            w.write_segment(objs)


# ------------------------------------------------------------------ MDF4
def _write_mf4(p: Passage, n: int, dst: Path) -> None:
    # lazy: start-up (asammdf)
    from asammdf import MDF, Signal

    fs, t0 = p.fs, p.signals[0].t0_ns
    us, rem_ns = divmod(t0, 1000)
    mdf = MDF(version="4.10")
    mdf.header.start_time = datetime(1970, 1, 1, tzinfo=timezone.utc) + timedelta(microseconds=us)
    t = rem_ns / 1e9 + np.arange(n) / fs
    sigs = [Signal(samples=v, timestamps=t, name=s.sensor.channel_name, unit=s.sensor.unit,
                   comment=f"railrec sensor {s.sensor.id} ({s.sensor.kind}, {s.sensor.rail} rail, "
                           f"x={s.sensor.position_m} m)")
            for s, v in zip(p.signals, _values(p))]
    mdf.append(sigs, comment=f"railrec passage of station {p.station.name}")
    buf = io.BytesIO()
    mdf.save(buf, overwrite=True)
    mdf.close()
    with atomic_output(dst) as f:
        f.write(buf.getbuffer())


# ------------------------------------------------------------------ Parquet
def _write_parquet(p: Passage, n: int, dst: Path) -> list[Path]:
    # lazy: start-up (pyarrow)
    import pyarrow as pa
    import pyarrow.parquet as pq

    fs = p.fs
    fields = [pa.field("time_s", pa.float64(), metadata={"unit": "s"})]
    cols = [pa.array(np.arange(n) / fs)]
    for s, v in zip(p.signals, _values(p)):
        fields.append(pa.field(s.sensor.id, pa.float64(), metadata={
            "unit": s.sensor.unit, "kind": s.sensor.kind, "rail": s.sensor.rail,
            "position_m": repr(s.sensor.position_m)}))
        cols.append(pa.array(v))
    meta = {"railrec.station_toml": p.station.to_toml(),
            "railrec.start_time_ns": str(p.start_time_ns), "railrec.fs_hz": repr(float(fs)),
            "railrec.source": str(p.info.get("source", ""))}
    table = pa.Table.from_arrays(cols, schema=pa.schema(fields, metadata=meta))
    est = _estimates_table(p)
    dst_est = dst.with_name(dst.name.removesuffix(SUFFIX["parquet"]) + ESTIMATES_SUFFIX)
    for tab, target in ((table, dst), (est, dst_est)):
        buf = pa.BufferOutputStream()
        pq.write_table(tab, buf, compression="zstd")
        with atomic_output(target) as f:
            f.write(buf.getvalue().to_pybytes())
    return [dst, dst_est]


def _estimates_table(p: Passage):
    """One row per value of every numeric estimate array; other estimates as one JSON row."""
    # lazy: start-up (pyarrow)
    import pyarrow as pa

    from railrec.jsonutil import to_jsonable

    an, names, idx, vals, js = [], [], [], [], []
    for analyzer in sorted(p.estimates):
        for name, value in p.estimates[analyzer].items():
            if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
                flat = value.astype(np.float64).ravel()
                an += [analyzer] * flat.size
                names += [name] * flat.size
                idx.extend(range(flat.size))
                vals.extend(flat.tolist())
                js += [None] * flat.size
            else:
                an.append(analyzer)
                names.append(name)
                idx.append(0)
                vals.append(None)
                js.append(json.dumps(to_jsonable(value, nonfinite_to_none=True)))
    return pa.table({"analyzer": pa.array(an, pa.string()), "estimate": pa.array(names, pa.string()),
                     "index": pa.array(idx, pa.int64()), "value": pa.array(vals, pa.float64()),
                     "json": pa.array(js, pa.string())})
