"""End-to-end CLI tests through real subprocess runs of the `railrec` console script."""

import json
import os

import jsonschema
import pytest

from railrec.report import report_schema
from tests.conftest import mcap_check


def test_help_and_version(cli):
    r = cli("--help", check=True)
    for cmd in ("import", "info", "report", "analyze", "demo"):
        assert cmd in r.stdout
    r = cli("--version", check=True)
    assert r.stdout.startswith("railrec ")


def test_import_info_report(cli, samples, tmp_path):
    out = tmp_path / "a.mcap"
    r = cli("import", samples / "site-a.csv", "--station", samples / "site-a.toml", "-o", out,
            check=True)
    assert "4 sensors" in r.stdout
    mcap_check(out)
    r = cli("info", out, check=True)
    assert "site-a" in r.stdout and "s64l" in r.stdout and "load_cell" in r.stdout
    d = json.loads(cli("info", out, "--json", check=True).stdout)
    assert d["station"] == "site-a" and d["sample_rate_hz"] == pytest.approx(1000.0)
    assert [s["id"] for s in d["sensors"]] == ["s64l", "s64r", "s65l", "s65r"]
    assert d["analyzers"] == {}
    rep = json.loads(cli("report", out, "--json", check=True).stdout)
    jsonschema.validate(rep, report_schema())
    assert set(rep) == {"file", "duration_s", "sensors"}
    assert rep["duration_s"] == pytest.approx(2.109, abs=2e-3)


def test_start_time_option(cli, samples, tmp_path):
    out = tmp_path / "a.mcap"
    cli("import", samples / "site-a.csv", "-s", samples / "site-a.toml", "-o", out,
        "--start-time", "2026-12-14T08:00:00+00:00", check=True)
    d = json.loads(cli("info", out, "--json", check=True).stdout)
    assert d["start_time_ns"] == 1797235200 * 10**9


BAD_CSV = "time_s,s64l,s64r,s65l,s65r\n0,1,2,3,4\n0.001,1,x,3,4\n"


@pytest.mark.parametrize("what", ["csv", "station", "missing"])
def test_bad_import_leaves_nothing(cli, samples, tmp_path, what):
    csv = tmp_path / "d.csv"
    csv.write_text(BAD_CSV if what == "csv" else (samples / "site-a.csv").read_text())
    station = tmp_path / "s.toml"
    text = (samples / "site-a.toml").read_text()
    station.write_text(text.replace('kind = "load_cell"', 'kind = "radar"', 1) if what == "station" else text)
    out = tmp_path / "out.mcap"
    args = ["import", csv if what != "missing" else tmp_path / "nope.csv", "-s", station, "-o", out]
    r = cli(*args)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("railrec: error: "), r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()
    assert sorted(os.listdir(tmp_path)) == sorted(["d.csv", "s.toml"])


def test_failed_import_does_not_clobber(cli, samples, tmp_path):
    out = tmp_path / "out.mcap"
    out.write_bytes(b"old")
    csv = tmp_path / "d.csv"
    csv.write_text(BAD_CSV)
    r = cli("import", csv, "-s", samples / "site-a.toml", "-o", out, "--force")
    assert r.returncode == 1 and "line 3, column 's64r': not a number" in r.stderr
    assert out.read_bytes() == b"old"


@pytest.mark.parametrize("content, match", [
    (b"not an mcap", "not an MCAP file"),
    (b"", "not an MCAP file"),
])
def test_bad_passage_file(cli, tmp_path, content, match):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    for cmd in ("info", "report", "analyze"):
        r = cli(cmd, p)
        assert r.returncode == 1, (cmd, r.stdout, r.stderr)
        assert match in r.stderr and str(p) in r.stderr and "Traceback" not in r.stderr


def test_truncated_passage(cli, samples, tmp_path):
    out = tmp_path / "a.mcap"
    cli("import", samples / "site-a.csv", "-s", samples / "site-a.toml", "-o", out, check=True)
    data = out.read_bytes()
    out.write_bytes(data[: len(data) // 2])
    r = cli("info", out)
    assert r.returncode == 1 and "truncated" in r.stderr


def test_unknown_analyzer(cli, samples, tmp_path):
    out = tmp_path / "a.mcap"
    cli("import", samples / "site-a.csv", "-s", samples / "site-a.toml", "-o", out, check=True)
    r = cli("analyze", out, "--with", "nosuch")
    assert r.returncode == 1
    assert "unknown analyzer 'nosuch'; installed:" in r.stderr


def test_bad_set_option(cli, samples, tmp_path):
    out = tmp_path / "a.mcap"
    cli("import", samples / "site-a.csv", "-s", samples / "site-a.toml", "-o", out, check=True)
    r = cli("analyze", out, "--set", "nonsense")
    assert r.returncode == 1 and "expected ANALYZER.PARAM=VALUE" in r.stderr


def test_output_errors_are_one_line(cli, samples, tmp_path):
    args = ["import", samples / "site-a.csv", "-s", samples / "site-a.toml"]
    r = cli(*args, "-o", tmp_path)
    assert r.returncode == 1 and "output path is a directory" in r.stderr, r.stderr
    r = cli(*args, "-o", tmp_path / "nodir" / "a.mcap")
    assert r.returncode == 1 and "output directory does not exist" in r.stderr
    r = cli(*args, "-o", tmp_path / "a.mcap", "--compression", "foo")
    assert r.returncode == 2 and "not one of zstd, lz4, none" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "a.mcap").exists()


def test_calibration_without_wim_is_an_error(cli, samples, tmp_path):
    out = tmp_path / "a.mcap"
    cli("import", samples / "site-a.csv", "-s", samples / "site-a.toml", "-o", out, check=True)
    cal = tmp_path / "c.toml"
    cal.write_text("x = 1\n")
    r = cli("analyze", out, "--with", "tda", "--calibration", cal)
    assert r.returncode == 1 and "--calibration given but none of tda uses one" in r.stderr


def test_usage_errors_have_no_traceback(cli, samples):
    r = cli("import", samples / "site-a.csv")
    assert r.returncode == 2 and "Missing option" in r.stderr and "Traceback" not in r.stderr
    r = cli("nosuchcommand")
    assert r.returncode == 2 and "Traceback" not in r.stderr
