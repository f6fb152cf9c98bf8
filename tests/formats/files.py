"""Acquisition files written by the format libraries themselves, with realistic metadata.

Every writer takes the same recording (``Recording``: time in s from the start, columns in
the station unit, absolute start) so a test can compare each format's import with the CSV
import of the same data.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from railrec.station import load_station
from tests.conftest import SAMPLES

START = datetime(2026, 3, 14, 9, 26, 53, 589793, tzinfo=timezone.utc)
START_NS = int((START - datetime(1970, 1, 1, tzinfo=timezone.utc)) / timedelta(microseconds=1)) * 1000
START_ISO = START.isoformat()


@dataclass
class Recording:
    ids: list[str]
    t: np.ndarray            # s from the first sample
    cols: np.ndarray         # (n_sensors, n) in the station unit (kN)
    unit: str = "kN"

    @property
    def fs(self) -> float:
        return (len(self.t) - 1) / (self.t[-1] - self.t[0])


def site_a() -> Recording:
    """The committed sample passage (4 load cells, 1 kHz, kN) as numbers."""
    arr = np.loadtxt(SAMPLES / "site-a.csv", delimiter=",", skiprows=1)
    ids = (SAMPLES / "site-a.csv").read_text().split("\n", 1)[0].split(",")[1:]
    return Recording(ids, arr[:, 0] - arr[0, 0], arr[:, 1:].T.copy())


def station_text(mapping: dict[str, dict] | None = None) -> str:
    """site-a.toml with extra sensor keys (channel, scale, offset) per sensor id."""
    st = load_station(SAMPLES / "site-a.toml")
    lines = [f'name = "{st.name}"']
    for s in st.sensors:
        lines += ["", "[[sensor]]", f'id = "{s.id}"', f'kind = "{s.kind}"',
                  f"position_m = {s.position_m!r}", f'rail = "{s.rail}"', f'unit = "{s.unit}"']
        for k, v in (mapping or {}).get(s.id, {}).items():
            lines.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v!r}")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rec: Recording, names: list[str] | None = None) -> None:
    names = names or rec.ids
    rows = ["time_s," + ",".join(names)]
    for i in range(len(rec.t)):
        rows.append(f"{rec.t[i]:.6f}," + ",".join(f"{c[i]:.4f}" for c in rec.cols))
    path.write_text("\n".join(rows) + "\n")


# --------------------------------------------------------------------- TDMS
def write_tdms(path: Path, rec: Recording, *, group: str = "Bridge", names: list[str] | None = None,
               dtype=np.float64, units: list[str] | None = None, values=None, fs=None,
               time_channel: bool = False, segments: int = 3) -> None:
    """npTDMS TdmsWriter: root and group properties, waveform properties (or a time channel),
    unit_string, data written in several segments as a DAQ streams it."""
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    from railrec.formats.export import tdms_timestamp

    names = names or rec.ids
    values = rec.cols if values is None else values
    units = units or [rec.unit] * len(names)
    n = values.shape[1]
    fs = fs or [rec.fs] * len(names)
    root = RootObject(properties={"name": "site-a run 7", "author": "DAQ", "title": "passage"})
    grp = GroupObject(group, properties={"description": "load cells on sleepers 64/65"})
    bounds = np.linspace(0, n, segments + 1).astype(int)
    with TdmsWriter(path) as w:
        for k in range(segments):
            a, b = bounds[k], bounds[k + 1]
            objs = [root, grp] if k == 0 else []
            if time_channel:
                objs.append(ChannelObject(group, "time_s", rec.t[a:b], properties={
                    "unit_string": "s", "wf_start_time": tdms_timestamp(START_NS)}
                    if k == 0 else {}))
            for j, name in enumerate(names):
                props = {}
                if k == 0:
                    props = {"unit_string": units[j], "NI_ChannelName": name}
                    if not time_channel:
                        props.update({"wf_start_time": tdms_timestamp(START_NS),
                                      "wf_increment": 1.0 / fs[j], "wf_start_offset": 0.0,
                                      "wf_samples": n})
                objs.append(ChannelObject(group, name, values[j, a:b].astype(dtype),
                                          properties=props))
            w.write_segment(objs)


# --------------------------------------------------------------------- MDF4
def write_mf4(path: Path, rec: Recording, *, names: list[str] | None = None, t=None,
              raw_int: bool = True, units: list[str] | None = None, values=None) -> None:
    """asammdf MDF.append: one channel group with its master (time) channel; with ``raw_int``
    int32 raw values and a linear conversion rule (phys = 1e-4 * raw) to kN."""
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import FileHistory

    names = names or rec.ids
    values = rec.cols if values is None else values
    units = units or [rec.unit] * len(names)
    t = rec.t if t is None else t
    mdf = MDF(version="4.10")
    mdf.header.start_time = START
    sigs = []
    for j, name in enumerate(names):
        if raw_int:
            raw = np.round(values[j] * 1e4).astype(np.int32)
            sigs.append(Signal(raw, t, name=name, unit=units[j], comment="bridge amplifier",
                               conversion={"a": 1e-4, "b": 0.0}))
        else:
            sigs.append(Signal(values[j].astype(np.float32), t, name=name, unit=units[j]))
    mdf.append(sigs, comment="site-a passage, acquisition group 1")
    fh = FileHistory()
    fh.time_stamp = START  # asammdf stamps the current time otherwise
    fh.comment = ("<FHcomment><TX>created</TX><tool_id>railrec tests</tool_id>"
                  "<tool_vendor>railrec</tool_vendor><tool_version>1</tool_version></FHcomment>")
    mdf.file_history = [fh]  # one history entry with a fixed time: reproducible bytes
    mdf.save(path, overwrite=True, add_history_block=False)
    mdf.close()


# --------------------------------------------------------------------- HDF5
def write_h5(path: Path, rec: Recording, *, group: str = "bridge", names: list[str] | None = None,
             dtype=np.float64, time_dataset: bool = False, values=None, fs=None,
             units: list[str] | None = None) -> None:
    """h5py: a group with ``fs``/``t0`` attributes (or a ``time_s`` dataset), chunked
    compressed datasets with a ``unit`` attribute."""
    import h5py

    names = names or rec.ids
    values = rec.cols if values is None else values
    units = units or [rec.unit] * len(names)
    with h5py.File(path, "w", track_order=True) as f:
        f.attrs["site"] = "site-a"
        g = f.create_group(group, track_order=True)
        g.attrs["description"] = "load cells on sleepers 64/65"
        if time_dataset:
            ds = g.create_dataset("time_s", data=rec.t, track_times=False)
            ds.attrs["t0"] = START_ISO
        else:
            g.attrs["fs"] = rec.fs
            g.attrs["t0"] = START_ISO
        for j, name in enumerate(names):
            ds = g.create_dataset(name, data=values[j].astype(dtype), chunks=True,
                                  compression="gzip", track_times=False)
            ds.attrs["unit"] = units[j]
            if fs is not None:
                ds.attrs["fs"] = fs[j]
