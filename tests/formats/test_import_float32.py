"""The float32 import path (issue 14): the rows the passage writer gets are float32, and the
passage bytes are those of the float64 rows (what import wrote before), for every kind of
source: float32 with a float32-exact factor to SI (one float32 multiply), float32 with an
inexact factor (ustrain), float64, integers with scale/offset, MDF4 converted integers."""

from __future__ import annotations

import numpy as np
import pytest

from railrec.errors import ImportDataError
from railrec.formats import import_file, open_reader, plan
from railrec.formats._writer import write_passage_chunks
from railrec.station import Station, load_station
from tests.conftest import SAMPLES
from tests.formats import files


def _float64_import(src, station, out):
    """Import as before the float32 path: float64 SI rows, rounded by the writer."""
    with open_reader(src) as reader:
        pl = plan(reader, station)
        write_passage_chunks(out, station, pl.passage_info(), pl.fs, pl.t0_ns, pl.n, pl.rows)


def _station(tmp_path, unit="kN", kind="load_cell", mapping=None) -> Station:
    text = files.station_text(mapping).replace('unit = "kN"', f'unit = "{unit}"')
    text = text.replace('kind = "load_cell"', f'kind = "{kind}"')
    p = tmp_path / "st.toml"
    p.write_text(text)
    return load_station(p)


@pytest.fixture(scope="module")
def rec():
    return files.site_a()


def _noisy(rec, scale, seed=1):
    """Values with every float32 mantissa bit in use (not just the CSV's 4 decimals)."""
    rng = np.random.default_rng(seed)
    return rec.cols * scale + rng.normal(0, scale, rec.cols.shape)


CASES = {
    "tdms-f32-kN": lambda p, rec: files.write_tdms(p / "x.tdms", rec, dtype=np.float32,
                                                   values=_noisy(rec, 1.0)),
    "tdms-f32-ustrain": lambda p, rec: files.write_tdms(p / "x.tdms", rec, dtype=np.float32,
                                                        values=_noisy(rec, 37.0),
                                                        units=["ustrain"] * 4),
    "tdms-f64-kN": lambda p, rec: files.write_tdms(p / "x.tdms", rec, dtype=np.float64,
                                                   values=_noisy(rec, 1.0)),
    "h5-f32-N": lambda p, rec: files.write_h5(p / "x.h5", rec, dtype=np.float32,
                                              values=_noisy(rec, 900.0), units=["N"] * 4),
    "h5-f32-kN": lambda p, rec: files.write_h5(p / "x.h5", rec, dtype=np.float32,
                                               values=_noisy(rec, 1.0)),
    "h5-f32be-kN": lambda p, rec: files.write_h5(p / "x.h5", rec, dtype=">f4",
                                                 values=_noisy(rec, 1.0)),
    "h5-int16-scaled": lambda p, rec: files.write_h5(p / "x.h5", rec, dtype=np.int16,
                                                     values=np.round(rec.cols / 0.01),
                                                     units=["V"] * 4),
    "mf4-int32": lambda p, rec: files.write_mf4(p / "x.mf4", rec),
    "mf4-f32": lambda p, rec: files.write_mf4(p / "x.mf4", rec, raw_int=False,
                                              values=_noisy(rec, 1.0)),
}
UNITS = {"tdms-f32-ustrain": ("ustrain", "strain_gauge"), "h5-f32-N": ("N", "load_cell")}


@pytest.mark.parametrize("case", sorted(CASES))
def test_float32_rows_write_the_float64_bytes(case, rec, tmp_path):
    CASES[case](tmp_path, rec)
    src = next(f for f in tmp_path.iterdir() if f.stem == "x")
    unit, kind = UNITS.get(case, ("kN", "load_cell"))
    mapping = ({s: {"scale": 0.01, "offset": 0.25} for s in rec.ids}
               if case == "h5-int16-scaled" else None)
    station = _station(tmp_path, unit, kind, mapping)
    new, old = tmp_path / "new.mcap", tmp_path / "old.mcap"
    import_file(src, station, new)
    _float64_import(src, station, old)
    assert new.read_bytes() == old.read_bytes()
    with open_reader(src) as reader:  # and the float32 rows are the float64 rows rounded
        pl = plan(reader, station)
        r32 = pl.rows(0, pl.n, np.float32)
    with open_reader(src) as reader:
        r64 = plan(reader, station).rows(0, pl.n)
    assert r32.dtype == np.float32
    assert np.array_equal(r32, r64.astype(np.float32))
    assert np.unique(r32).size > 100  # real data, not a constant


def test_rows_into_a_reused_buffer(rec, tmp_path):
    files.write_tdms(tmp_path / "x.tdms", rec, dtype=np.float32, values=_noisy(rec, 1.0))
    station = load_station(SAMPLES / "site-a.toml")
    with open_reader(tmp_path / "x.tdms") as reader:
        pl = plan(reader, station)
        whole = pl.rows(0, pl.n, np.float32)
    with open_reader(tmp_path / "x.tdms") as reader:
        pl = plan(reader, station)
        buf = np.full((4, 700), np.nan, np.float32)
        parts = [pl.rows(a, min(pl.n, a + 700), np.float32, out=buf).copy()
                 for a in range(0, pl.n, 700)]
    assert np.array_equal(np.concatenate(parts, axis=1), whole)
    with pytest.raises(ValueError, match="does not fit"):
        pl.rows(0, 10, np.float64, out=buf)


def test_float32_overflow_is_refused_not_written_as_inf(rec, tmp_path):
    """A float32 kN value whose N value is beyond float32: an error naming the sample (the
    float64 rows would have passed it and the writer stored inf)."""
    vals = rec.cols.copy()
    vals[2, 123] = 1e37  # kN: 1e40 N
    files.write_tdms(tmp_path / "x.tdms", rec, dtype=np.float32, values=vals)
    out = tmp_path / "p.mcap"
    with pytest.raises(ImportDataError, match=r"channel 'Bridge/s65l' \(sensor 's65l'\): sample "
                                              r"123 .* beyond the float32 range"):
        import_file(tmp_path / "x.tdms", load_station(SAMPLES / "site-a.toml"), out)
    assert not out.exists()
    vals[2, 123] = np.nan  # a NaN is still named as one
    files.write_tdms(tmp_path / "x.tdms", rec, dtype=np.float32, values=vals)
    with pytest.raises(ImportDataError, match=r"1 NaN/inf sample from sample 123"):
        import_file(tmp_path / "x.tdms", load_station(SAMPLES / "site-a.toml"), out)


def test_h5_float32_is_read_into_the_rows(rec, tmp_path):
    """HDF5 float32 datasets are read straight into the float32 rows (read_into) and converted
    there; other dtypes, sizes and byte orders are not (read_many, as before)."""
    files.write_h5(tmp_path / "x.h5", rec, dtype=np.float32, values=_noisy(rec, 1.0))
    files.write_h5(tmp_path / "be.h5", rec, dtype=">f4", values=_noisy(rec, 1.0))
    station = load_station(SAMPLES / "site-a.toml")
    with open_reader(tmp_path / "x.h5") as reader:
        name = reader.names()[0]
        buf = np.full(500, np.nan, np.float32)
        assert reader.read_into(name, 100, 600, buf)
        assert np.array_equal(buf, reader.read(name, 100, 600))
        assert not reader.read_into(name, 100, 600, np.empty(500))  # float64: not the dtype
        assert not reader.read_into(name, 100, 601, buf)  # not the size
        assert not reader.read_into(name, 0, reader.info(name).n + 1,
                                    np.empty(reader.info(name).n + 1, np.float32))
        pl = plan(reader, station)
        reader.read_many = None  # every row read into ``out``: read_many is not called
        buf = np.full((4, 700), np.nan, np.float32)
        parts = [pl.rows(a, min(pl.n, a + 700), np.float32, out=buf).copy()
                 for a in range(0, pl.n, 700)]
    with open_reader(tmp_path / "x.h5") as reader:
        r64 = plan(reader, station).rows(0, pl.n)
    assert np.array_equal(np.concatenate(parts, axis=1), r64.astype(np.float32))
    with open_reader(tmp_path / "be.h5") as reader:
        name = reader.names()[0]
        assert not reader.read_into(name, 0, 500, np.empty(500, np.float32))


def test_h5_float32_overflow_and_nan_are_refused(rec, tmp_path):
    """The HDF5 rows converted in place: the out-of-range value and the NaN are still named."""
    vals = rec.cols.copy()
    vals[2, 123] = 1e37  # kN: 1e40 N
    files.write_h5(tmp_path / "x.h5", rec, dtype=np.float32, values=vals)
    out = tmp_path / "p.mcap"
    with pytest.raises(ImportDataError, match=r"channel '/bridge/s65l' \(sensor 's65l'\): "
                                              r"sample 123 .* beyond the float32 range"):
        import_file(tmp_path / "x.h5", load_station(SAMPLES / "site-a.toml"), out)
    assert not out.exists()
    vals[2, 123] = np.nan
    files.write_h5(tmp_path / "x.h5", rec, dtype=np.float32, values=vals)
    with pytest.raises(ImportDataError, match=r"'/bridge/s65l'.*1 NaN/inf sample from sample 123"):
        import_file(tmp_path / "x.h5", load_station(SAMPLES / "site-a.toml"), out)
    vals[2, 123] = -np.inf
    files.write_h5(tmp_path / "x.h5", rec, dtype=np.float32, values=vals)
    with pytest.raises(ImportDataError, match=r"'/bridge/s65l'.*1 NaN/inf sample from sample 123"):
        import_file(tmp_path / "x.h5", load_station(SAMPLES / "site-a.toml"), out)


@pytest.mark.parametrize("chunks", [(333,), None])
def test_h5_unfiltered_datasets_without_chunk_cache(chunks, rec, tmp_path):
    """Unfiltered chunked datasets are opened without a chunk cache (read straight into the
    rows), compressed ones keep it; the samples and passage bytes are the same either way."""
    import h5py

    vals = _noisy(rec, 1.0)
    src = tmp_path / "plain.h5"
    with h5py.File(src, "w") as f:
        g = f.create_group("bridge")
        g.attrs["fs"] = rec.fs
        g.attrs["t0"] = files.START_ISO
        for j, name in enumerate(rec.ids):
            g.create_dataset(name, data=vals[j].astype(np.float32), chunks=chunks)
            g[name].attrs["unit"] = rec.unit
    files.write_h5(tmp_path / "gz.h5", rec, dtype=np.float32, values=vals)
    station = load_station(SAMPLES / "site-a.toml")
    with open_reader(src) as reader, open_reader(tmp_path / "gz.h5") as gz:
        _, ds = reader._dataset(rec.ids[0])
        _, dz = gz._dataset(rec.ids[0])
        assert ds.chunks == chunks and dz.compression == "gzip"
        assert (ds.id.get_access_plist().get_chunk_cache()[1] == 0) == (chunks is not None)
        assert dz.id.get_access_plist().get_chunk_cache()[1] > 0  # h5py's default
        assert reader.info(rec.ids[0]).unit == rec.unit and ds.parent.attrs["fs"] == rec.fs
        assert np.array_equal(ds[100:1100], dz[100:1100])
        pl, pz = plan(reader, station), plan(gz, station)
        buf = np.empty((4, 700), np.float32)
        parts = [pl.rows(a, min(pl.n, a + 700), np.float32, out=buf).copy()
                 for a in range(0, pl.n, 700)]
        assert np.array_equal(np.concatenate(parts, axis=1), pz.rows(0, pz.n, np.float32))
    new, old = tmp_path / "new.mcap", tmp_path / "old.mcap"
    import_file(src, station, new)
    _float64_import(src, station, old)  # (the file name is in the passage)
    assert new.read_bytes() != b"" and new.read_bytes() == old.read_bytes()
