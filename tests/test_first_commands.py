"""What a new user meets first: one-line usage errors, directories, numbers for people (#17)."""

from __future__ import annotations

import re

import pytest

import railrec
from railrec.station import Sensor


def test_usage_errors_read_like_the_other_errors(cli, tmp_path):
    r = cli("simulate")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines == ["railrec: error: simulate: Missing option '-o' / '--output' "
                     "(see 'railrec simulate --help')"], r.stderr
    r = cli("simulate", "--speed", "fast", "-o", tmp_path / "x.mcap")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert r.stderr.startswith("railrec: error: simulate: Invalid value for '--speed'")
    assert not (tmp_path / "x.mcap").exists()
    r = cli("nosuchcommand")
    assert r.returncode == 2 and r.stderr.startswith("railrec: error: No such command")
    # help and version still work and exit 0; a bare group still shows its help
    assert cli("info", "--help").returncode == 0
    assert cli("--version").stdout.startswith("railrec ")
    r = cli("catalog")
    assert r.returncode == 2 and "Usage" in r.stdout + r.stderr


def _import_sample(cli, samples, out):
    cli("import", samples / "site-a.csv", "-s", samples / "site-a.toml", "-o", out, check=True)


def test_directories_are_expanded_or_refused_in_one_line(cli, samples, tmp_path):
    arch = tmp_path / "arch"
    (arch / "sub").mkdir(parents=True)
    _import_sample(cli, samples, arch / "a.mcap")
    _import_sample(cli, samples, arch / "sub" / "b.mcap")
    r = cli("analyze", arch, "--with", "tda")
    assert r.returncode == 0, r.stderr
    assert [ln.split(":")[0] for ln in r.stdout.splitlines()] == [
        str(arch / "a.mcap"), str(arch / "sub" / "b.mcap")]
    assert all(railrec.read(p).estimates.get("tda")
               for p in (arch / "a.mcap", arch / "sub" / "b.mcap"))
    r = cli("view", arch, "--no-spectrogram", "-o", tmp_path / "arch.rrd")
    assert r.returncode == 0 and "2 passage(s)" in r.stdout, r.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    for args in (("analyze", empty), ("view", empty, "-o", tmp_path / "e.rrd")):
        r = cli(*args)
        assert r.returncode == 1, r.stderr
        assert r.stderr.strip() == (f"railrec: error: {empty}: directory holds no passage files "
                                    "(*.mcap)")
    assert not (tmp_path / "e.rrd").exists()


def test_numbers_for_people_and_report_hints(cli, samples, tmp_path):
    out = tmp_path / "a.mcap"
    _import_sample(cli, samples, out)
    r = cli("info", "--json", out)
    import json

    exact = json.loads(r.stdout)["sample_rate_hz"]
    assert exact != 1000.0 and abs(exact - 1000.0) < 1e-9  # the CSV's 1 ms steps in float
    assert re.search(r"^rate:\s+1000 Hz$", cli("info", out).stdout, re.M)
    r = cli("report", out)
    assert r.returncode == 0 and f"no estimates yet: run `railrec analyze {out}` first" in r.stdout
    assert "no estimates" not in cli("report", "--json", out).stdout


def test_reprs_round_for_display_only():
    s = Sensor("s1", "load_cell", 40.199999999999996, "left", "kN")
    assert "position_m=40.2," in repr(s) and s.position_m == 40.199999999999996
    assert "gauge_factor" not in repr(s)
    st = railrec.Station("site", (s,), sleeper_pitch_m=0.6000000000000001)
    assert "sleeper_pitch_m=0.6," in repr(st) and st.sleeper_pitch_m == 0.6000000000000001
    sig = railrec.passage.Signal(s, 999.9999999999999, 0, [0.0, 1.0])
    assert "x=40.2 m, fs=1000 Hz" in repr(sig) and sig.fs == 999.9999999999999


@pytest.mark.parametrize("code", ["poor_fit", "ill_conditioned", "unbalance", "basis_mismatch"])
def test_wim_flags_are_explained_in_the_text_report(code):
    from railrec.cli import _format_report

    rep = {"file": "p.mcap", "duration_s": 1.0, "sensors": ["a"],
           "wim": {"total_mass_t": 45.59227, "axle_loads_kN": [111.81],
                   "vehicles": [{"first_axle": 1, "mass_t": 45.59227,
                                 "cog_m": {"x": -1e-7, "y": 0.012345}}], "flags": [code]}}
    text = _format_report(rep)
    assert "45.59 t" in text and "45.59227" not in text
    assert "CoG x=0.000 m y=0.012 m" in text
    line = [ln for ln in text.splitlines() if f"flag {code}:" in ln]
    assert len(line) == 1 and len(line[0]) > len(f"    flag {code}: ") + 20


@pytest.mark.slow
def test_first_analysis_says_numba_is_compiling_once(cli, tmp_path):
    """A fresh numba cache: the first analyze says why it is slow, the second says nothing."""
    p = tmp_path / "p.mcap"
    cli("simulate", "--speed", "20", "--seed", "1", "-o", p, check=True, timeout=1800)
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    first = cli("analyze", p, env=env, timeout=1800)
    assert first.returncode == 0, first.stderr
    assert "first run: numba is compiling FDA's crossing-time fit" in first.stderr
    second = cli("analyze", p, env=env, timeout=1800)
    assert second.returncode == 0 and "numba" not in second.stderr, second.stderr
    assert cli("analyze", p, "--with", "tda", env={"NUMBA_CACHE_DIR": str(tmp_path / "other")},
               timeout=1800).stderr == ""  # TDA alone needs no compiled kernel: no notice
