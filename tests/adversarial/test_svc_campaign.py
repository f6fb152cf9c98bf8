"""Adversarial tests of campaigns: names from the campaign file, the simulation cache
(data, not code), outputs inside ``-o`` (docs/security.md)."""

from __future__ import annotations

import csv
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from railrec import campaign as C
from railrec.errors import PassageFormatError
from railrec.npzpassage import load_npz, save_npz
from tests.conftest import run_cli
from tests.synthetic import synthetic_passage
from tests.test_campaign import synth_add_noise, synth_simulate

BACKEND = (synth_simulate, synth_add_noise)
SPEC = {"name": "syn", "layouts": ["L3"], "speeds_mps": [20.0], "masses_t": [20.0],
        "snr_db": [8.0], "iterations": 2, "count_iterations": 0, "analyzers": ["tda"],
        "timing": False}


def _tree(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


@pytest.mark.parametrize("name", ["x/../../ESCAPED", "a/b", "..", ".hidden", "x\x1b[31m",
                                  "tab\there", "new\nline", "", " lead", "trail ", "a" * 81,
                                  "back\\slash", 5, ["x"]])
def test_bad_names_rejected_at_load(tmp_path: Path, name) -> None:
    for spec in ({**SPEC, "group": [{"name": name}]}, {**SPEC, "name": name}):
        with pytest.raises(C.CampaignError, match="not a valid name") as info:
            C.campaign_from_dict(spec, "c.toml")
        assert "\n" not in str(info.value) and "\x1b" not in str(info.value)


@pytest.mark.parametrize("name", ["speed-count", "wheel loads (ch6)", "Zürich_2", "L7+L9",
                                  "group1"])
def test_good_names_accepted(name: str) -> None:
    c = C.campaign_from_dict({**SPEC, "group": [{"name": name}]})
    assert c.groups[0].name == name


def test_escaping_group_name_stops_before_any_work(tmp_path: Path) -> None:
    spec = tmp_path / "c.toml"
    spec.write_text('layouts = ["L1"]\nspeeds_mps = [20.0]\nmasses_t = [30.0]\n'
                    'analyzers = ["tda", "fda", "wim"]\ntiming = false\n'
                    '[[group]]\nname = "x/../../ESCAPED"\n')
    out = tmp_path / "a" / "b" / "out"
    res = run_cli("campaign", spec, "-o", out, "--no-progress")
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "group[0].name" in lines[0] and str(spec) in lines[0], res.stderr
    assert not (tmp_path / "a").exists()  # nothing simulated, nothing written
    assert "ESCAPED" not in " ".join(_tree(tmp_path))


def test_names_from_cached_rows_stay_inside_the_output(tmp_path: Path) -> None:
    """A group name read back from a tampered unit file cannot make a plot path escape."""
    assert C._file_part("x/../../ESCAPED") == "x_.._.._ESCAPED"
    assert C._file_part("..") == "_" and C._file_part("\x1b]0;t\x07") == "__0_t_"
    for bad in ("x/../../ESCAPED", "..", "a\x00b", "/etc/passwd"):
        name = f"wim_{C._file_part(bad)}.png"
        assert os.sep not in name and "\x00" not in name
        assert (tmp_path / name).resolve().parent == tmp_path.resolve()


def _marker_pickle(marker: Path) -> bytes:
    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    return pickle.dumps(Evil())


def _run(c, out: Path):
    return C.run_campaign(c, out, progress=False, backend=BACKEND, report=False)


def _rows(out: Path) -> list[dict]:
    rows = list(csv.DictReader((out / "results.csv").open()))
    for r in rows:
        r.pop("time_ms")
    return rows


def test_resume_never_unpickles_the_cache(tmp_path: Path) -> None:
    c = C.campaign_from_dict(SPEC)
    out = tmp_path / "out"
    _run(c, out)
    first = _rows(out)
    sims = out / "cache" / "sims"
    keys = sorted({p.name.split(".")[0] for p in sims.iterdir()})
    assert keys and not list(sims.glob("*.pkl"))
    marker = tmp_path / "PWNED"
    # an attacker who can write into the output directory plants pickles under every name
    # the cache ever used, and an .npz whose arrays need pickle
    for k in keys:
        (sims / f"{k}.pkl").write_bytes(_marker_pickle(marker))
        evil = np.empty(1, dtype=object)
        evil[0] = type("E", (), {"__reduce__": lambda self: (open, (str(marker), "w"))})()
        with open(sims / f"{k}.npz", "wb") as f:
            np.savez(f, passage_json=evil)
    for u in (out / "cache" / "units").iterdir():
        u.unlink()  # so that the resume reads the simulation cache
    stats = _run(c, out)
    assert not marker.exists()
    assert stats.units_run > 0
    assert _rows(out) == first  # the tampered entries were simulated again, same numbers


def test_garbage_cache_is_recomputed(tmp_path: Path) -> None:
    c = C.campaign_from_dict(SPEC)
    out = tmp_path / "out"
    _run(c, out)
    first = _rows(out)
    for p in (out / "cache" / "sims").glob("*.npz"):
        p.write_bytes(b"PK\x03\x04 not a zip")
    for u in (out / "cache" / "units").iterdir():
        u.unlink()
    _run(c, out)
    assert _rows(out) == first


def test_npz_passage_round_trip_is_exact(tmp_path: Path) -> None:
    p = synthetic_passage(speed=20.0, sleepers=(64, 65))
    p.truth["tuple"] = (1, 2.5, "x")
    p.truth["scalar"] = np.float32(1.25)
    p.estimates = {"tda": {"summary": {"speed_mps": 19.5}, "x": np.arange(3, dtype=np.int64)}}
    save_npz(p, tmp_path / "p.npz")
    q = load_npz(tmp_path / "p.npz")
    assert q.station == p.station and q.info == p.info
    assert q.truth["tuple"] == (1, 2.5, "x") and type(q.truth["scalar"]) is np.float32
    assert q.estimates["tda"]["x"].dtype == np.int64
    for a, b in zip(p.signals, q.signals):
        assert a.sensor == b.sensor and a.fs == b.fs and a.t0_ns == b.t0_ns
        assert a.samples.dtype == b.samples.dtype and np.array_equal(a.samples, b.samples)
    for k in p.truth:
        v, w = p.truth[k], q.truth[k]
        assert type(v) is type(w), k


@pytest.mark.parametrize("payload", [
    {"format": "railrec-passage-npz", "version": 1},
    {"format": "railrec-passage-npz", "version": 2},
    {"format": "other"},
])
def test_npz_passage_rejects_bad_documents(tmp_path: Path, payload) -> None:
    import json

    with open(tmp_path / "x.npz", "wb") as f:
        np.savez(f, passage_json=np.frombuffer(json.dumps(payload).encode(), np.uint8))
    with pytest.raises(PassageFormatError, match="x.npz"):
        load_npz(tmp_path / "x.npz")
