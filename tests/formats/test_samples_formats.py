"""The committed TDMS, MDF4 and HDF5 samples: reproducible by make_samples.py and equal to
the CSV sample when imported with the sample station."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

import railrec
from railrec.formats import import_file
from railrec.station import load_station
from tests.conftest import SAMPLES


def _make_samples():
    spec = importlib.util.spec_from_file_location("make_samples", SAMPLES / "make_samples.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generator_reproduces_format_samples(tmp_path):
    mod = _make_samples()
    mod.write_format_samples(tmp_path, (SAMPLES / "site-a.csv").read_text())
    for suffix in mod.FORMAT_SUFFIXES:
        name = "site-a" + suffix
        assert (tmp_path / name).read_bytes() == (SAMPLES / name).read_bytes(), name


@pytest.mark.parametrize("suffix", [".tdms", ".mf4", ".h5"])
def test_format_sample_equals_csv_sample(suffix, tmp_path):
    mod = _make_samples()
    st = load_station(SAMPLES / "site-a.toml")
    from datetime import datetime

    start = int(datetime.fromisoformat(mod.FORMAT_START).timestamp()) * 10**9
    import_file(SAMPLES / "site-a.csv", st, tmp_path / "csv.mcap", start_time_ns=start)
    import_file(SAMPLES / f"site-a{suffix}", st, tmp_path / "x.mcap")
    a, b = railrec.read(tmp_path / "csv.mcap"), railrec.read(tmp_path / "x.mcap")
    assert a.start_time_ns == b.start_time_ns
    for s, t in zip(a.signals, b.signals):
        assert np.array_equal(s.samples, t.samples)
