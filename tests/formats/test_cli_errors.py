"""Every import error case through the real CLI in a subprocess: one line on stderr naming
the file, exit code 1, nothing written (no output, no temp file)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from tests.conftest import SAMPLES
from tests.formats import files


@pytest.fixture(scope="module")
def rec():
    return files.site_a()


def _fails(cli, tmp_path, src, station, *extra, match):
    out = tmp_path / "out.mcap"
    before = set(os.listdir(tmp_path))
    r = cli("import", src, "-s", station, "-o", out, *extra)
    assert r.returncode == 1, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("railrec: error: "), r.stderr
    assert match in lines[0], lines[0]
    assert not out.exists()
    assert set(os.listdir(tmp_path)) == before  # no temp file left
    return lines[0]


def _station(tmp_path, mapping=None):
    p = tmp_path / "station.toml"
    p.write_text(files.station_text(mapping))
    return p


def test_missing_channel_lists_the_file_channels(cli, rec, tmp_path):
    src = tmp_path / "rec.tdms"
    files.write_tdms(src, rec)
    st = _station(tmp_path, {"s65l": {"channel": "Bridge/LC65L"}})
    line = _fails(cli, tmp_path, src, st, match="sensor 's65l': no channel 'Bridge/LC65L'")
    assert f"{src}:" in line
    assert "it has: Bridge/s64l, Bridge/s64r, Bridge/s65l, Bridge/s65r" in line


def test_missing_dataset_hdf5(cli, rec, tmp_path):
    src = tmp_path / "rec.h5"
    files.write_h5(src, rec, names=["a", "b", "c", "d"])
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml",
           match="sensor 's64l': no channel 's64l' in the HDF5 file; it has: /bridge/a, /bridge/b")


def test_unit_mismatch_names_sensor_and_both_units(cli, rec, tmp_path):
    src = tmp_path / "rec.mf4"
    files.write_mf4(src, rec, units=["kN", "N", "kN", "kN"])
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml",
           match="sensor 's64r': channel 's64r' is in 'N' but the station's unit is 'kN'")


def test_raw_volts_without_scale(cli, rec, tmp_path):
    src = tmp_path / "rec.tdms"
    files.write_tdms(src, rec, units=["V"] * 4)
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml",
           match="sensor 's64l': channel 'Bridge/s64l' is in 'V' but the station's unit is 'kN' "
                 "(give 'scale'/'offset'")


def test_different_rates_name_the_channel_and_resample_fixes(cli, rec, tmp_path):
    src = tmp_path / "rec.tdms"
    files.write_tdms(src, rec, fs=[rec.fs, rec.fs, rec.fs, 2 * rec.fs])
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml",
           match="channel 'Bridge/s65r' (sensor 's65r') is sampled at 2000 Hz")
    out = tmp_path / "ok.mcap"
    cli("import", src, "-s", SAMPLES / "site-a.toml", "-o", out, "--resample", check=True)
    text = cli("info", out, check=True).stdout
    assert "resampled: linear at 2000.0 Hz" in text


def test_non_uniform_time(cli, rec, tmp_path):
    t = rec.t.copy()
    t[1000:] += 0.0004  # a 0.4 ms jump in the master channel
    src = tmp_path / "rec.mf4"
    files.write_mf4(src, rec, t=t)
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml",
           match="channel 's64l' (sensor 's64l'), time '0': time is not uniform within 1 % at "
                 "sample 1000")
    cli("import", src, "-s", SAMPLES / "site-a.toml", "-o", tmp_path / "ok.mcap", "--resample",
        check=True)


def test_non_monotonic_time_channel_tdms(cli, rec, tmp_path):
    rec2 = files.Recording(rec.ids, rec.t.copy(), rec.cols)
    rec2.t[700] = rec2.t[698]
    src = tmp_path / "rec.tdms"
    files.write_tdms(src, rec2, time_channel=True)
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml",
           match="time 'Bridge/time_s': time is not strictly increasing at sample 700")


def test_nan_run(cli, rec, tmp_path):
    vals = rec.cols.copy()
    vals[2, 300:305] = np.nan
    src = tmp_path / "rec.h5"
    files.write_h5(src, rec, values=vals)
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml",
           match="channel '/bridge/s65l' (sensor 's65l'): 5 NaN/inf samples from sample 300")


@pytest.mark.parametrize("fmt", ["tdms", "mf4", "h5"])
def test_truncated_file(cli, rec, tmp_path, fmt):
    src = tmp_path / f"rec.{fmt}"
    {"tdms": files.write_tdms, "mf4": files.write_mf4, "h5": files.write_h5}[fmt](src, rec)
    data = src.read_bytes()
    src.write_bytes(data[: len(data) // 2])
    line = _fails(cli, tmp_path, src, SAMPLES / "site-a.toml", match=f"{src}: ")
    lib = {"tdms": "npTDMS", "mf4": "not a readable MDF file", "h5": "not a readable HDF5 file"}
    assert lib[fmt] in line


def test_corrupt_file(cli, rec, tmp_path):
    src = tmp_path / "rec.tdms"
    files.write_tdms(src, rec)
    data = bytearray(src.read_bytes())
    data[12:28] = b"\xff" * 16  # the lead-in's offsets
    src.write_bytes(bytes(data))
    line = _fails(cli, tmp_path, src, SAMPLES / "site-a.toml", match=f"{src}: ")
    assert "TDMS" in line


def test_unknown_format(cli, tmp_path):
    src = tmp_path / "rec.dat"
    src.write_bytes(bytes(range(256)) * 4)
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml", match="unknown format")


def test_extension_says_tdms_content_does_not(cli, tmp_path):
    src = tmp_path / "rec.tdms"
    src.write_text("time_s,s64l\n0,1\n")
    _fails(cli, tmp_path, src, SAMPLES / "site-a.toml", match="does not start like a TDMS file")


def test_refuses_to_overwrite_without_force(cli, rec, tmp_path):
    src = tmp_path / "rec.h5"
    files.write_h5(src, rec)
    out = tmp_path / "out.mcap"
    out.write_bytes(b"old")
    _fails_existing = cli("import", src, "-s", SAMPLES / "site-a.toml", "-o", out)
    assert _fails_existing.returncode == 1
    assert _fails_existing.stderr.strip() == \
        f"railrec: error: {out}: output exists; use --force to replace it"
    assert out.read_bytes() == b"old"
    cli("import", src, "-s", SAMPLES / "site-a.toml", "-o", out, "--force", check=True)
    assert out.read_bytes()[:5] == b"\x89MCAP"
    # CSV imports too (issue #17)
    r = cli("import", SAMPLES / "site-a.csv", "-s", SAMPLES / "site-a.toml", "-o", out)
    assert r.returncode == 1 and "output exists" in r.stderr
