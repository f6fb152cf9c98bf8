"""Import of TDMS, MDF4 and HDF5 files written by npTDMS, asammdf and h5py: samples and
analyzer estimates equal the CSV import of the same data; info shows format and mapping."""

from __future__ import annotations

import numpy as np
import pytest

import railrec
from railrec.analysis import Pipeline
from railrec.formats import detect_format, import_file
from railrec.mcapio import write_passage
from railrec.station import Station, load_station
from tests.conftest import SAMPLES, mcap_check
from tests.formats import files

F32 = 2.0 ** -23  # relative float32 rounding


@pytest.fixture(scope="module")
def rec():
    return files.site_a()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The CSV import of the sample passage (the contract's importer), analyzed."""
    d = tmp_path_factory.mktemp("ref")
    out = d / "ref.mcap"
    import_file(SAMPLES / "site-a.csv", load_station(SAMPLES / "site-a.toml"), out,
                start_time_ns=files.START_NS)
    p = railrec.read(out)
    Pipeline(["tda", "fda"]).run_passage(p)
    return p


def _station(tmp_path, mapping=None) -> Station:
    path = tmp_path / "station.toml"
    path.write_text(files.station_text(mapping))
    return load_station(path)


def _close(a, b, rel):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _close(a[k], b[k], rel)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _close(x, y, rel)
    elif isinstance(a, float) and isinstance(b, float):
        assert b == pytest.approx(a, rel=rel, abs=1e-9)
    else:
        assert a == b


CASES = {
    # name: (writer, kwargs, station channel mapping, exact samples?)
    "tdms-waveform": (files.write_tdms, {}, {"s64l": {"channel": "Bridge/s64l"}}, True),
    "tdms-time-channel": (files.write_tdms, {"time_channel": True, "group": "Daq"}, None, True),
    "tdms-float32": (files.write_tdms, {"dtype": np.float32}, None, False),
    "mf4-int-conversion": (files.write_mf4, {}, None, False),
    "mf4-float32": (files.write_mf4, {"raw_int": False}, None, False),
    "h5-attrs": (files.write_h5, {}, {"s65r": {"channel": "/bridge/s65r"}}, True),
    "h5-time-dataset": (files.write_h5, {"time_dataset": True, "dtype": np.float32}, None, False),
}
SUFFIX = {files.write_tdms: ".tdms", files.write_mf4: ".mf4", files.write_h5: ".h5"}


@pytest.mark.parametrize("case", sorted(CASES))
def test_format_import_equals_csv_import(case, rec, reference, tmp_path):
    writer, kwargs, mapping, exact = CASES[case]
    src = tmp_path / f"rec{SUFFIX[writer]}"
    writer(src, rec, **kwargs)
    out = tmp_path / "p.mcap"
    summary = import_file(src, _station(tmp_path, mapping), out)
    p = railrec.read(out)
    assert p.start_time_ns == reference.start_time_ns
    assert p.fs == pytest.approx(reference.fs, rel=1e-9)
    for s, r in zip(p.signals, reference.signals):
        assert s.t0_ns == r.t0_ns and len(s.samples) == len(r.samples)
        if exact:
            assert np.array_equal(s.samples, r.samples), s.id
        else:  # a float32 (or converted integer) source: within float32 rounding
            np.testing.assert_allclose(s.samples, r.samples, rtol=2 * F32, atol=0)
    # estimates equal those of the CSV import
    Pipeline(["tda", "fda"]).run_passage(p)
    for name in ("tda", "fda"):
        _close(reference.estimates[name]["summary"], p.estimates[name]["summary"],
               rel=1e-9 if exact else 1e-5)
    # the passage records where its samples came from
    fmt = {".tdms": "tdms", ".mf4": "mdf", ".h5": "hdf5"}[src.suffix]
    assert p.info["source_format"] == fmt and summary["format"] == fmt
    assert p.info["imported_from"] == src.name
    assert set(p.info["channel_map"]) == set(p.station.ids)
    if mapping:
        for sid, keys in mapping.items():
            assert p.info["channel_map"][sid] == keys["channel"]
    assert p.info["file_units"] == {sid: "kN" for sid in p.station.ids}


def test_info_shows_format_and_mapping(rec, tmp_path, cli):
    src = tmp_path / "rec.tdms"
    files.write_tdms(src, rec)
    st = tmp_path / "station.toml"
    st.write_text(files.station_text({"s64l": {"channel": "Bridge/s64l"}}))
    out = tmp_path / "p.mcap"
    cli("import", src, "-s", st, "-o", out, check=True)
    mcap_check(out)
    text = cli("info", out, check=True).stdout
    assert "imported:  tdms file rec.tdms" in text
    assert "s64l <- Bridge/s64l  file unit kN" in text
    import json

    d = json.loads(cli("info", out, "--json", check=True).stdout)
    assert d["source_format"] == "tdms"
    assert d["channel_map"] == {"s64l": "Bridge/s64l", "s64r": "Bridge/s64r",
                                "s65l": "Bridge/s65l", "s65r": "Bridge/s65r"}


def test_csv_info_without_format_keys_is_unchanged(tmp_path, cli):
    """A plain CSV import keeps its passage info (no new keys); info derives the format."""
    out = tmp_path / "p.mcap"
    cli("import", SAMPLES / "site-a.csv", "-s", SAMPLES / "site-a.toml", "-o", out, check=True)
    p = railrec.read(out)
    assert set(p.info) == {"start_time_ns", "source", "imported_from", "duration_s",
                           "railrec_version", "format_version"}
    assert "imported:  csv file site-a.csv" in cli("info", out, check=True).stdout


def test_csv_with_channel_keys(rec, reference, tmp_path):
    src = tmp_path / "daq.csv"
    names = ["LC64L", "LC64R", "LC65L", "LC65R"]
    files.write_csv(src, rec, names)
    mapping = {sid: {"channel": n} for sid, n in zip(rec.ids, names)}
    out = tmp_path / "p.mcap"
    import_file(src, _station(tmp_path, mapping), out, start_time_ns=files.START_NS)
    p = railrec.read(out)
    for s, r in zip(p.signals, reference.signals):
        assert np.array_equal(s.samples, r.samples)
    assert p.info["channel_map"]["s64r"] == "LC64R" and p.info["source_format"] == "csv"


def test_raw_volts_with_scale_and_offset(rec, reference, tmp_path):
    """Bridge output in mV/V (float64) -> kN with the station's scale and offset."""
    scale, offset = 25.0, -0.75  # kN per mV/V, kN
    volts = (rec.cols - offset) / scale
    src = tmp_path / "raw.tdms"
    files.write_tdms(src, rec, values=volts, units=["mV/V"] * 4)
    mapping = {sid: {"scale": scale, "offset": offset} for sid in rec.ids}
    out = tmp_path / "p.mcap"
    import_file(src, _station(tmp_path, mapping), out)
    p = railrec.read(out)
    for s, r in zip(p.signals, reference.signals):
        np.testing.assert_allclose(s.samples, r.samples, rtol=2 * F32, atol=1e-6)
    assert p.info["scaling"]["s64l"] == {"scale": scale, "offset": offset}
    assert p.info["file_units"]["s64l"] == "mV/V"


def test_scale_is_not_applied_to_values_already_in_the_sensor_unit(rec, reference, tmp_path):
    src = tmp_path / "kn.h5"
    files.write_h5(src, rec)
    out = tmp_path / "p.mcap"
    import_file(src, _station(tmp_path, {"s64l": {"scale": 25.0}}), out)
    p = railrec.read(out)
    assert np.array_equal(p.signals[0].samples, reference.signals[0].samples)
    assert "scaling" not in p.info


def test_extension_that_lies_is_read_by_content(rec, reference, tmp_path):
    src = tmp_path / "really-tdms.csv"
    files.write_tdms(src, rec)
    assert detect_format(src) == "tdms"
    src2 = tmp_path / "really-mdf.h5"
    files.write_mf4(tmp_path / "m.mf4", rec)  # asammdf insists on the .mf4 suffix
    (tmp_path / "m.mf4").rename(src2)
    assert detect_format(src2) == "mdf"
    out = tmp_path / "p.mcap"
    import_file(src, load_station(SAMPLES / "site-a.toml"), out)
    assert np.array_equal(railrec.read(out).signals[2].samples, reference.signals[2].samples)


def test_resample_different_rates(rec, tmp_path):
    """Two sensors at half the rate: refused without --resample, interpolated with it."""
    half = rec.cols.copy()
    src = tmp_path / "rates.h5"
    files.write_h5(src, rec, fs=[rec.fs, rec.fs, rec.fs / 2, rec.fs / 2])
    st = load_station(SAMPLES / "site-a.toml")
    with pytest.raises(railrec.errors.ImportDataError, match="'/bridge/s65l'.*sampled at 500 Hz"):
        import_file(src, st, tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()
    out = tmp_path / "p.mcap"
    import_file(src, st, out, resample=True)
    p = railrec.read(out)
    assert p.fs == pytest.approx(rec.fs)
    assert p.info["resample"]["method"] == "linear"
    n = len(p.signals[0].samples)
    assert n == len(rec.t)  # the span all channels cover: that of the 1 kHz channels
    # the full-rate channels are unchanged (interpolation at their own sample times)
    np.testing.assert_allclose(p.signals[0].samples, rec.cols[0, :n] * 1e3, rtol=2 * F32)
    # the half-rate channels are the linear interpolation of what was written
    t_half = np.arange(len(rec.t)) / (rec.fs / 2)
    want = np.interp(np.arange(n) / rec.fs, t_half, half[2]) * 1e3
    np.testing.assert_allclose(p.signals[2].samples, want, rtol=2 * F32, atol=1e-3)


def test_resample_bridges_nan_runs(rec, tmp_path):
    vals = rec.cols.copy()
    vals[1, 500:520] = np.nan
    src = tmp_path / "nan.h5"
    files.write_h5(src, rec, values=vals)
    st = load_station(SAMPLES / "site-a.toml")
    with pytest.raises(railrec.errors.ImportDataError,
                       match=r"channel '/bridge/s64r' \(sensor 's64r'\): 20 NaN/inf samples from "
                             r"sample 500"):
        import_file(src, st, tmp_path / "x.mcap")
    out = tmp_path / "p.mcap"
    import_file(src, st, out, resample=True)
    p = railrec.read(out)
    assert p.info["resample"]["channels"]["s64r"]["nan_samples"] == 20
    s = p.signals[1].samples
    assert np.isfinite(s).all()
    line = np.interp(np.arange(500, 520), [499, 520], [vals[1, 499], vals[1, 520]]) * 1e3
    np.testing.assert_allclose(s[500:520], line, rtol=1e-6)
    np.testing.assert_allclose(s[:500], vals[1, :500] * 1e3, rtol=2 * F32)


def test_chunked_writer_writes_write_passage_bytes(rec, tmp_path):
    """The bounded-memory writer produces exactly write_passage's bytes."""
    src = tmp_path / "rec.tdms"
    files.write_tdms(src, rec)
    out = tmp_path / "chunked.mcap"
    import_file(src, load_station(SAMPLES / "site-a.toml"), out)
    p = railrec.read(out)
    again = tmp_path / "whole.mcap"
    write_passage(p, again)
    assert out.read_bytes() == again.read_bytes()


def test_long_file_crosses_read_chunks(tmp_path, monkeypatch):
    """More samples than one read chunk (64 blocks x 1000): chunk boundaries are seamless,
    and a time glitch right after a chunk boundary is found."""
    from railrec.formats import importer

    monkeypatch.setattr(importer, "STEP_BYTES", 4 * 4 * 64_000)  # 64 000 samples x 4 sensors
    assert importer.read_step(4) == 64_000
    n = 150_001
    rng = np.random.default_rng(5)
    t = np.arange(n) / 2000.0
    cols = rng.normal(0, 10, (4, n)).round(4)
    rec = files.Recording(["s64l", "s64r", "s65l", "s65r"], t, cols)
    src = tmp_path / "long.mf4"
    files.write_mf4(src, rec)
    out = tmp_path / "p.mcap"
    import_file(src, load_station(SAMPLES / "site-a.toml"), out)
    p = railrec.read(out)
    np.testing.assert_allclose(p.signals[3].samples, cols[3] * 1e3, rtol=2 * F32)
    t_bad = t.copy()
    t_bad[64_000:] += 0.0002  # the first sample of the second read chunk comes late
    files.write_mf4(src, rec, t=t_bad)
    with pytest.raises(railrec.errors.ImportDataError,
                       match=r"time is not uniform within 1 % at sample 64000"):
        import_file(src, load_station(SAMPLES / "site-a.toml"), tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()
    assert [f.name for f in tmp_path.iterdir() if f.name.startswith(".railrec-tmp")] == []


def test_tdms_one_huge_segment_is_sliced(rec, reference, tmp_path, monkeypatch):
    """A file written as one raw data chunk larger than the sequential limit is read by
    slices (bounded memory), with the same samples."""
    from railrec.formats import tdms

    src = tmp_path / "one.tdms"
    files.write_tdms(src, rec, segments=1)
    monkeypatch.setattr(tdms, "SEQUENTIAL_MAX_CHUNK", 1000)
    with tdms.TdmsReader(src) as r:
        assert not r._sequential
    out = tmp_path / "p.mcap"
    import_file(src, load_station(SAMPLES / "site-a.toml"), out)
    for s, t in zip(railrec.read(out).signals, reference.signals):
        assert np.array_equal(s.samples, t.samples)
