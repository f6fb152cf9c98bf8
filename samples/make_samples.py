#!/usr/bin/env python3
"""Generate the small sample files in samples/ (fixed seed) and their manifest.

    python samples/make_samples.py

site-a.toml : a station with load cells on both rails of sleepers 64 and 65
site-a.csv  : a Manchester-wagon passage at 20 m/s, 1 kHz, in kN, SNR 20 dB,
              from the quasi-static beam-on-elastic-foundation influence line
              (for a physical simulation use `railrec simulate`)
site-a.tdms : the same passage as TDMS (npTDMS): group "site-a", waveform properties,
              unit_string kN (import: `railrec import samples/site-a.tdms -s samples/site-a.toml`)
site-a.mf4  : the same passage as ASAM MDF 4.10 (asammdf): int32 raw values with a linear
              conversion rule to kN and a master time channel
site-a.h5   : the same passage as HDF5 (h5py): datasets /site-a/<id> with a unit attribute,
              group attributes fs and t0
MANIFEST.sha256 : sha256 of every sample file (checked by the tests)
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SEED = 20261214
E, I_RAIL, PITCH, K_PAD = 2.1e11, 3.055e-5, 0.6, 2.5e8
BETA = (K_PAD / PITCH / (4 * E * I_RAIL)) ** 0.25
AXLES = np.array([0.0, 2.56, 19.0, 21.56])  # Manchester wagon, m behind axle 1
WHEEL_LOAD_KN = 53.5  # kN per wheel


def station_toml() -> str:
    lines = ['name = "site-a"', "sleeper_pitch_m = 0.6", "sleeper_origin_m = 0.0", ""]
    for p in (64, 65):
        for rail in ("left", "right"):
            lines += ["[[sensor]]", f'id = "s{p}{rail[0]}"', 'kind = "load_cell"',
                      f"position_m = {(p - 1) * PITCH:.1f}", f'rail = "{rail}"', 'unit = "kN"', ""]
    return "\n".join(lines)


def passage_csv(speed=20.0, fs=1000.0, snr_db=20.0) -> str:
    rng = np.random.default_rng(SEED)
    xs = [(64 - 1) * PITCH, (65 - 1) * PITCH]
    start = xs[0] - 10.0
    travel = xs[1] - xs[0] + 20.0 + AXLES[-1]
    t = np.arange(int(travel / speed * fs) + 1) / fs
    cols = []
    for x in xs:
        for _rail in ("left", "right"):
            d = start + speed * t[None, :] - AXLES[:, None] - x
            a = np.abs(d)
            f = (WHEEL_LOAD_KN * PITCH * BETA / 2 * np.exp(-BETA * a)
                 * (np.cos(BETA * a) + np.sin(BETA * a))).sum(axis=0)
            noise = rng.normal(0, np.sqrt(np.mean(f**2) / 10 ** (snr_db / 10)), f.shape)
            cols.append(f + noise)
    rows = ["time_s,s64l,s64r,s65l,s65r"]
    for i in range(len(t)):
        rows.append(f"{t[i]:.3f}," + ",".join(f"{c[i]:.4f}" for c in cols))
    return "\n".join(rows) + "\n"


FORMAT_START = "2026-12-14T08:00:00+00:00"  # start time of the TDMS/MDF4/HDF5 samples
FORMAT_SUFFIXES = (".tdms", ".mf4", ".h5")


def _csv_columns(text: str):
    arr = np.loadtxt(text.splitlines()[1:], delimiter=",")
    ids = text.split("\n", 1)[0].split(",")[1:]
    t = arr[:, 0]
    return ids, (len(t) - 1) / (t[-1] - t[0]), arr[:, 1:].T.copy()


def write_format_samples(directory: Path, csv_text: str) -> None:
    """site-a.tdms, site-a.mf4 and site-a.h5: the CSV passage written by each format's library."""
    from datetime import datetime, timezone

    import h5py
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import FileHistory
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter
    from nptdms.timestamp import TdmsTimestamp

    ids, fs, cols = _csv_columns(csv_text)
    start = datetime.fromisoformat(FORMAT_START)
    start_s = int(start.timestamp())
    with TdmsWriter(directory / "site-a.tdms") as w:
        objs = [RootObject(properties={"name": "site-a sample passage"}),
                GroupObject("site-a", properties={"description": "load cells, sleepers 64/65"})]
        for sid, c in zip(ids, cols):
            objs.append(ChannelObject("site-a", sid, c, properties={
                "unit_string": "kN", "wf_start_time": TdmsTimestamp(start_s + 2_082_844_800, 0),
                "wf_increment": 1.0 / fs, "wf_start_offset": 0.0, "wf_samples": c.size}))
        w.write_segment(objs)
    mdf = MDF(version="4.10")
    mdf.header.start_time = start
    t = np.arange(cols.shape[1]) / fs
    mdf.append([Signal(np.round(c * 1e4).astype(np.int32), t, name=sid, unit="kN",
                       conversion={"a": 1e-4, "b": 0.0}) for sid, c in zip(ids, cols)],
               comment="site-a sample passage")
    fh = FileHistory()
    fh.time_stamp = start  # asammdf stamps the current time otherwise
    fh.comment = ("<FHcomment><TX>created</TX><tool_id>railrec make_samples</tool_id>"
                  "<tool_vendor>railrec</tool_vendor><tool_version>1</tool_version></FHcomment>")
    mdf.file_history = [fh]  # one history entry with a fixed time: reproducible bytes
    mdf.save(directory / "site-a.mf4", overwrite=True, add_history_block=False)
    mdf.close()
    with h5py.File(directory / "site-a.h5", "w") as f:
        g = f.create_group("site-a")
        g.attrs["fs"] = fs
        g.attrs["t0"] = FORMAT_START
        for sid, c in zip(ids, cols):
            ds = g.create_dataset(sid, data=c, track_times=False)
            ds.attrs["unit"] = "kN"


def main() -> None:
    (HERE / "site-a.toml").write_text(station_toml())
    (HERE / "site-a.csv").write_text(passage_csv())
    write_format_samples(HERE, (HERE / "site-a.csv").read_text())
    write_manifest()


def write_manifest() -> None:
    files = sorted(p for p in HERE.rglob("*") if p.is_file() and p.name != "MANIFEST.sha256"
                   and p.suffix in (".toml", ".csv", ".mcap") + FORMAT_SUFFIXES)
    lines = [f"{hashlib.sha256(p.read_bytes()).hexdigest()}  {p.relative_to(HERE).as_posix()}"
             for p in files]
    (HERE / "MANIFEST.sha256").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    import sys

    if sys.argv[1:] == ["--manifest"]:
        write_manifest()
    else:
        main()
