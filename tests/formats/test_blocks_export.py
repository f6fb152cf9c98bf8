"""iter_blocks for every format (the recorder's file: source), export round trips, and the
station keys channel/scale/offset."""

from __future__ import annotations

import numpy as np
import pytest

import railrec
from railrec.errors import ImportDataError, RailrecError, StationError
from railrec.formats import export_passage, import_file, iter_blocks
from railrec.station import Station, load_station
from railrec.stream.source import Block
from tests.conftest import SAMPLES
from tests.formats import files


@pytest.fixture(scope="module")
def rec():
    return files.site_a()


@pytest.fixture(scope="module")
def sources(rec, tmp_path_factory):
    d = tmp_path_factory.mktemp("src")
    out = {"csv": d / "rec.csv", "tdms": d / "rec.tdms", "mf4": d / "rec.mf4", "h5": d / "rec.h5"}
    files.write_csv(out["csv"], rec)
    files.write_tdms(out["tdms"], rec)
    files.write_mf4(out["mf4"], rec)
    files.write_h5(out["h5"], rec)
    return out


@pytest.mark.parametrize("fmt", ["csv", "tdms", "mf4", "h5"])
@pytest.mark.parametrize("block_samples", [1, 333, 5000])
def test_iter_blocks_every_format(fmt, block_samples, rec, sources, tmp_path):
    st = load_station(SAMPLES / "site-a.toml")
    if block_samples == 1 and fmt != "csv":
        pytest.skip("one-sample blocks: run for CSV only (slow path of every reader alike)")
    blocks = list(iter_blocks(sources[fmt], st, block_samples=block_samples,
                              start_time_ns=files.START_NS))
    assert all(isinstance(b, Block) for b in blocks)
    assert [b.first_index for b in blocks] == list(range(0, len(rec.t), block_samples))
    assert all(b.n == block_samples for b in blocks[:-1]) and 0 < blocks[-1].n <= block_samples
    assert {b.channels for b in blocks} == {tuple(st.ids)}
    assert {b.t0_ns for b in blocks} == {files.START_NS}
    assert blocks[0].fs == pytest.approx(rec.fs, rel=1e-9)
    data = np.concatenate([b.data for b in blocks], axis=1)
    assert data.dtype == np.float64 and data.shape == rec.cols.shape
    # the same samples as the import writes (before the passage's float32 storage)
    out = tmp_path / "p.mcap"
    import_file(sources[fmt], st, out, start_time_ns=files.START_NS)
    p = railrec.read(out)
    for i, s in enumerate(p.signals):
        assert np.array_equal(data[i].astype(np.float32).astype(np.float64), s.samples)
    np.testing.assert_allclose(data, rec.cols * 1e3, rtol=1e-6)


def test_iter_blocks_errors_before_and_during(rec, tmp_path):
    st = load_station(SAMPLES / "site-a.toml")
    src = tmp_path / "rec.h5"
    files.write_h5(src, rec, names=["s64l", "s64r", "s65l", "x"])
    with pytest.raises(ImportDataError, match="no channel 's65r'"):
        next(iter_blocks(src, st))
    vals = rec.cols.copy()
    vals[0, 1500] = np.inf
    files.write_h5(src, rec, values=vals)
    it = iter_blocks(src, st, block_samples=1000)
    assert next(it).first_index == 0  # the problem is in the second block
    with pytest.raises(ImportDataError, match="1 NaN/inf sample from sample 1500"):
        next(it)


def test_iter_blocks_csv_errors_name_the_line(rec, tmp_path):
    st = load_station(SAMPLES / "site-a.toml")
    src = tmp_path / "rec.csv"
    files.write_csv(src, rec)
    lines = src.read_text().splitlines()
    lines[1201] = lines[1201].replace(",", ",abc", 1)  # line 1202, column s64l
    src.write_text("\n".join(lines) + "\n")
    it = iter_blocks(src, st, block_samples=1000, start_time_ns=files.START_NS)
    next(it)
    with pytest.raises(ImportDataError, match=r"line 1202, column 's64l': not a number"):
        next(it)


# ------------------------------------------------------------------ export
@pytest.fixture(scope="module")
def imported(sources, tmp_path_factory):
    d = tmp_path_factory.mktemp("imp")
    out = d / "p.mcap"
    st = d / "station.toml"
    st.write_text(files.station_text({"s64l": {"channel": "Bridge/LC64L"},
                                      "s65r": {"channel": "LC65R"}}))
    src = d / "daq.tdms"
    files.write_tdms(src, files.site_a(), names=["LC64L", "s64r", "s65l", "LC65R"])
    import_file(src, load_station(st), out)
    from railrec.analysis import Pipeline

    from railrec.mcapio import write_passage

    p = railrec.read(out)
    Pipeline(["tda"]).run_passage(p)
    write_passage(p, out)
    return out, st


@pytest.mark.parametrize("fmt", ["csv", "tdms", "mf4"])
def test_round_trip_import_export_import(fmt, imported, tmp_path, cli):
    passage, station = imported
    out = tmp_path / f"export.{fmt}"
    r = cli("export", passage, "--format", fmt, "-o", out, check=True)
    assert f"wrote {out}" in r.stdout
    back = tmp_path / "back.mcap"
    extra = ["--start-time", "1970-01-01T00:00:00"] if fmt == "csv" else []
    cli("import", out, "-s", station, "-o", back, *extra, check=True)
    a, b = railrec.read(passage), railrec.read(back)
    for s, t in zip(a.signals, b.signals):
        assert np.array_equal(s.samples, t.samples), (fmt, s.id)
    assert b.fs == pytest.approx(a.fs, rel=1e-9)
    if fmt != "csv":  # CSV time starts at 0 (the contract); TDMS and MDF4 keep the start
        assert b.start_time_ns == a.start_time_ns
    assert b.info["channel_map"]["s64l"] == "Bridge/LC64L"  # exported under the channel names
    assert b.info["channel_map"]["s65r"] == ("site-a/LC65R" if fmt == "tdms" else "LC65R")


def test_parquet_export_signals_and_estimates(imported, tmp_path):
    import pyarrow.parquet as pq

    passage, _ = imported
    out = tmp_path / "p.parquet"
    written = export_passage([passage], out, "parquet")
    assert written == [out, tmp_path / "p.estimates.parquet"]
    p = railrec.read(passage)
    t = pq.read_table(out)
    assert t.column_names == ["time_s"] + p.station.ids
    for s in p.signals:
        assert np.array_equal(t.column(s.id).to_numpy(), s.samples / s.sensor.to_si)
    assert t.schema.field("s64l").metadata[b"unit"] == b"kN"
    assert int(t.schema.metadata[b"railrec.start_time_ns"]) == p.start_time_ns
    est = pq.read_table(written[1]).to_pylist()
    rows = [r for r in est if r["analyzer"] == "tda"]
    assert rows and {r["estimate"] for r in rows} == set(p.estimates["tda"])
    summary = next(r for r in rows if r["estimate"] == "summary")
    import json

    assert json.loads(summary["json"])["axle_count"] == p.estimates["tda"]["summary"]["axle_count"]


def test_export_refuses_to_overwrite(imported, tmp_path, cli):
    passage, _ = imported
    out = tmp_path / "x.tdms"
    out.write_bytes(b"old")
    r = cli("export", passage, "--format", "tdms", "-o", out)
    assert r.returncode == 1 and "output exists; use --force" in r.stderr
    assert out.read_bytes() == b"old"
    cli("export", passage, "--format", "tdms", "-o", out, "--force", check=True)
    assert out.read_bytes()[:4] == b"TDSm"
    r = cli("export", passage, "--format", "hdf9", "-o", out)
    assert r.returncode == 2 and "not one of csv, parquet, tdms, mf4" in r.stderr


def test_export_several_passages_to_a_directory(imported, tmp_path):
    passage, _ = imported
    other = tmp_path / "q.mcap"
    other.write_bytes(passage.read_bytes())
    with pytest.raises(RailrecError, match="several passages need an existing output directory"):
        export_passage([passage, other], tmp_path / "nodir", "mf4")
    d = tmp_path / "out"
    d.mkdir()
    assert export_passage([passage, other], d, "mf4") == [d / "p.mf4", d / "q.mf4"]


# ------------------------------------------------------------------ station keys
GOOD = (SAMPLES / "site-a.toml").read_text()


def test_station_keys_parse_and_round_trip(tmp_path):
    text = files.station_text({"s64l": {"channel": "Bridge/LC 64 L", "scale": 25.0,
                                        "offset": -0.5}})
    p = tmp_path / "s.toml"
    p.write_text(text)
    st = load_station(p)
    s = st.sensor("s64l")
    assert (s.channel, s.scale, s.offset, s.channel_name) == ("Bridge/LC 64 L", 25.0, -0.5,
                                                              "Bridge/LC 64 L")
    assert st.sensor("s64r").channel_name == "s64r"
    p.write_text(st.to_toml())
    assert load_station(p) == st


def test_station_without_the_keys_is_unchanged():
    st = load_station(SAMPLES / "site-a.toml")
    assert all(set(s.to_dict()) & {"channel", "scale", "offset"} == set() for s in st.sensors)
    assert Station.from_dict(st.to_dict()).to_toml() == st.to_toml()


@pytest.mark.parametrize("extra, match", [
    ('channel = ""', "key 'channel' must be a non-empty string"),
    ("channel = 3", "key 'channel' must be a non-empty string"),
    ('scale = "x"', "key 'scale': 'x' is not a number"),
    ("scale = 0.0", "key 'scale': 0.0 is zero"),
    ("offset = nan", "key 'offset': nan is not finite"),
    ('channel = "s64r"', "key 'channel' = 's64r' is the channel of another sensor too"),
])
def test_station_key_errors(tmp_path, extra, match):
    p = tmp_path / "s.toml"
    p.write_text(GOOD.replace('unit = "kN"', 'unit = "kN"\n' + extra, 1))
    with pytest.raises(StationError, match=match):
        load_station(p)
