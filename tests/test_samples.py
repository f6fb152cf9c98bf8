"""Sample files: listed in the manifest with checksums and reproducible from their generator."""

import hashlib
import importlib.util

from railrec.station import load_station
from tests.conftest import SAMPLES


def test_manifest_checksums():
    lines = (SAMPLES / "MANIFEST.sha256").read_text().split("\n")
    entries = dict(reversed(line.split("  ", 1)) for line in lines if line.strip())
    listed = set(entries)
    present = {p.relative_to(SAMPLES).as_posix() for p in SAMPLES.rglob("*")
               if p.is_file() and p.suffix in (".toml", ".csv", ".mcap", ".tdms", ".mf4", ".h5")}
    assert listed == present
    for rel, digest in entries.items():
        assert hashlib.sha256((SAMPLES / rel).read_bytes()).hexdigest() == digest, rel


def test_generator_reproduces_samples():
    spec = importlib.util.spec_from_file_location("make_samples", SAMPLES / "make_samples.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.station_toml() == (SAMPLES / "site-a.toml").read_text()
    assert mod.passage_csv() == (SAMPLES / "site-a.csv").read_text()
    assert load_station(SAMPLES / "site-a.toml").ids == ["s64l", "s64r", "s65l", "s65r"]
