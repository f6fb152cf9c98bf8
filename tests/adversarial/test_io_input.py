"""CSV import and station file under hostile input (issue #18, files and input).

Each test fails on the main of 2026-12-17 (inf stored, absurd rates accepted, quadratic
duplicate check, GBs for one long line, ``_csv.Error`` and ``struct.error`` tracebacks,
control characters in sensor ids and station names).
"""

from __future__ import annotations

import os
import subprocess
import time

import numpy as np
import pytest

from railrec.csvimport import MAX_LINE_BYTES, read_csv
from railrec.errors import ImportDataError, StationError
from railrec.station import ID_RULE, Station, is_sensor_id, load_station

from tests.adversarial._io_helpers import one_line_error, run
from tests.conftest import railrec_exe

HEAD = "time_s,s64l,s64r,s65l,s65r\n"


@pytest.fixture
def station(samples):
    return load_station(samples / "site-a.toml")


def rows(n=5, fs=1000.0, t0=0.0, value="1.0"):
    return "".join(f"{t0 + i / fs!r},{value},2.0,3.0,4.0\n" for i in range(n))


@pytest.mark.parametrize("value, match", [
    ("1e39", r"line 2, column 's64l': 1e\+39 kN overflows the float32 range"),
    ("1e308", r"line 2, column 's64l': 1e\+308 kN overflows"),  # * 1e3 -> inf in float64
    ("-3.5e35", r"line 2, column 's64l': -3.5e\+35 kN overflows"),  # -3.5e38 N < -f32 max
])
def test_values_that_overflow_after_conversion(tmp_path, station, value, match):
    p = tmp_path / "d.csv"
    p.write_text(HEAD + rows(value=value))
    with pytest.raises(ImportDataError, match=match):
        read_csv(p, station)


def test_largest_storable_value_is_accepted(tmp_path, station):
    p = tmp_path / "d.csv"
    p.write_text(HEAD + rows(value="3.4e35"))  # 3.4e38 N: just inside float32
    q = read_csv(p, station)
    assert np.isfinite(q["s64l"].samples.astype(np.float32)).all()


@pytest.mark.parametrize("fs, ok", [(1e-300, False), (0.5, False), (1.0, True), (1e6, True),
                                    (2e6, False), (1e300, False)])
def test_sample_rate_range(tmp_path, station, fs, ok):
    p = tmp_path / "d.csv"
    p.write_text(HEAD + rows(fs=fs, t0=0.0))
    if ok:
        assert read_csv(p, station, start_time_ns=0).fs == pytest.approx(fs)
    else:
        # (1e-300 Hz: a 4e300 s record, refused for its end time first)
        with pytest.raises(ImportDataError,
                           match=r"sample rate .* Hz is outside 1 Hz - 1 MHz|4e\+300 s record"):
            read_csv(p, station, start_time_ns=0)


def _header_seconds(tmp_path, station, n):
    cols = [f"c{i}" for i in range(n)] + ["c0"]  # a duplicate at the very end
    p = tmp_path / f"h{n}.csv"
    p.write_text("time_s," + ",".join(cols) + "\n0,1\n")
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        with pytest.raises(ImportDataError, match="line 1: duplicate column 'c0'"):
            read_csv(p, station)
        best = min(best, time.perf_counter() - t0)
    return best


@pytest.mark.timeout(120)
def test_duplicate_column_check_is_linear(tmp_path, station):
    """100 000 columns: main does not finish in 120 s. Linear: 4x the columns ~ 4x the
    time; quadratic would be ~16x (ratio within one run, no absolute time)."""
    # the fastest of three interleaved runs each: one run of the small case takes ~0.02 s, and
    # on a loaded machine a single run can be descheduled for longer than that (18x once)
    small, big = float("inf"), float("inf")
    for _ in range(3):
        small = min(small, _header_seconds(tmp_path, station, 25_000))
        big = min(big, _header_seconds(tmp_path, station, 100_000))
    assert big / small < 10, (small, big)


def test_one_huge_line_is_refused_with_bounded_memory(tmp_path, samples):
    """A 200 MB line (sparse file: no disk used): main peaks at GBs of memory."""
    p = tmp_path / "huge.csv"
    with open(p, "wb") as f:
        f.write(HEAD.encode())
        f.truncate(len(HEAD) + 200_000_000)  # 200 MB of NUL bytes, one line
    proc = subprocess.Popen(railrec_exe() + ["import", str(p), "--station",
                                             str(samples / "site-a.toml"), "-o",
                                             str(tmp_path / "o.mcap")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak memory
    res = subprocess.CompletedProcess(proc.args, os.waitstatus_to_exitcode(status),
                                      proc.stdout.read(), proc.stderr.read())
    peak_mb = usage.ru_maxrss / 1024
    one_line_error(res, f"line 2: longer than {MAX_LINE_BYTES} bytes")
    assert not (tmp_path / "o.mcap").exists()
    print(f"peak memory of railrec import on a 200 MB line: {peak_mb:.0f} MB")
    assert peak_mb < 500, peak_mb  # main: several GB; a normal small import needs ~150 MB


def test_header_line_too_long(tmp_path, station):
    p = tmp_path / "h.csv"
    p.write_bytes(b"time_s," + b"x" * (MAX_LINE_BYTES + 10) + b"\n0,1\n")
    with pytest.raises(ImportDataError, match="line 1: longer than"):
        read_csv(p, station)


def test_a_cell_larger_than_the_csv_field_limit(tmp_path, station):
    p = tmp_path / "d.csv"
    p.write_text("time_s," + "y" * 200_000 + "\n0,1\n")  # csv's field limit is 131 072
    with pytest.raises(ImportDataError, match="line 1"):
        read_csv(p, station)


@pytest.mark.parametrize("eol", ["\r", "\r\n"])
def test_cr_only_and_crlf_line_endings_are_accepted(tmp_path, station, samples, eol):
    text = (samples / "site-a.csv").read_text()
    p = tmp_path / "mac.csv"
    p.write_bytes(text.replace("\n", eol).encode())
    got = read_csv(p, station)
    ref = read_csv(samples / "site-a.csv", station)
    for a, b in zip(got.signals, ref.signals):
        np.testing.assert_array_equal(a.samples, b.samples)
    res = run("import", p, "--station", samples / "site-a.toml", "-o", tmp_path / "o.mcap")
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr  # main: _csv.Error


def test_bare_cr_inside_a_row_is_a_one_line_error(tmp_path, station):
    p = tmp_path / "d.csv"
    p.write_text(HEAD + "0,1,2\r,3,4\n0.001,1,2,3,4\n")
    with pytest.raises(ImportDataError, match=r"line \d+"):
        read_csv(p, station)


@pytest.mark.parametrize("time_s", ["1.9e10", "2.6e10", "2.5e11"])  # 2572, 2793, 9892
def test_time_s_beyond_2554_is_a_one_line_error(tmp_path, samples, time_s):
    p = tmp_path / "d.csv"
    t0 = float(time_s)
    p.write_text(HEAD + "".join(f"{t0 + i * 0.001!r},1,2,3,4\n" for i in range(3)))
    res = run("import", p, "--station", samples / "site-a.toml", "-o", tmp_path / "o.mcap")
    one_line_error(res, "line 2, column 'time_s'", "--start-time")  # main: struct.error
    assert not (tmp_path / "o.mcap").exists()


@pytest.mark.parametrize("start", ["2600-01-01T00:00:00", "9999-12-31T23:59:59",
                                   "1969-12-31T23:59:59"])
def test_start_time_outside_mcap_range_is_a_one_line_error(tmp_path, samples, start):
    out = tmp_path / "o.mcap"
    res = run("import", samples / "site-a.csv", "--station", samples / "site-a.toml",
              "-o", out, "--start-time", start)
    one_line_error(res, "--start-time", "2554")  # main: struct.error traceback
    assert not out.exists()


def test_start_time_just_inside_the_range(tmp_path, samples):
    out = tmp_path / "o.mcap"
    res = run("import", samples / "site-a.csv", "--station", samples / "site-a.toml",
              "-o", out, "--start-time", "2554-07-21T23:30:00")
    assert res.returncode == 0, res.stderr
    assert run("info", out).returncode == 0


# ------------------------------------------------------------------ station file
GOOD = '''name = "site-a"
[[sensor]]
id = "s64l"
kind = "load_cell"
position_m = 37.8
rail = "left"
unit = "kN"
'''


@pytest.mark.parametrize("bad_id", ["s64\\u001b[2Jl", "s\\u0000", "s\\tx", "a\\u202eb", "s\\u0085",
                                    "x\\u2028y", "s 64", "s,64", 'q\\"x'])
def test_station_ids_must_be_identifiers(tmp_path, bad_id):
    p = tmp_path / "s.toml"
    p.write_text(GOOD.replace('id = "s64l"', f'id = "{bad_id}"'))
    with pytest.raises(StationError, match=r"key 'id'") as err:
        load_station(p)
    assert "\x1b" not in str(err.value) and "\n" not in str(err.value)  # printed escaped


@pytest.mark.parametrize("good_id", ["s64l", "x-12.5l", "x1e+03r", "g1", "lc_01", "fbg:3",
                                     "Schwelle.ä1"])
def test_identifier_ids_are_accepted(tmp_path, good_id):
    p = tmp_path / "s.toml"
    p.write_text(GOOD.replace('id = "s64l"', f'id = "{good_id}"'))
    assert load_station(p).ids == [good_id]
    assert is_sensor_id(good_id)


@pytest.mark.parametrize("bad_name", ["site\\u001b]0;pwned\\u0007", "a\\nb", "a\\u202eb", "x\\u0000"])
def test_station_names_without_control_characters(tmp_path, bad_name):
    p = tmp_path / "s.toml"
    p.write_text(GOOD.replace('name = "site-a"', f'name = "{bad_name}"'))
    with pytest.raises(StationError, match="key 'name'.*control character"):
        load_station(p)


def test_control_characters_are_refused_by_the_objects_too():
    from railrec.station import Sensor

    with pytest.raises(StationError, match="control"):
        Sensor("a\x1b[31m", "load_cell", 0.0, "left", "kN")
    with pytest.raises(StationError, match="control"):
        Station("x\x07", (Sensor("a", "load_cell", 0.0, "left", "kN"),))
    assert "letters, digits" in ID_RULE


def test_info_and_report_print_no_escape_sequences(tmp_path):
    """A passage whose stored station carries an ESC in a sensor id (or its name) is refused
    when read, so info/report never print it raw (main printed it)."""
    import json

    from tests.adversarial._io_helpers import make_passage, rewrite_metadata

    src = make_passage(tmp_path / "src.mcap")

    def poison(key):
        def update(d):
            st = json.loads(d["json"])
            if key == "id":
                st["sensor"][0]["id"] = "s64\x1b[2Jl"
            else:
                st["name"] = "site\x1b]0;owned\x07"
            d["json"] = json.dumps(st)
        return update

    for key in ("id", "name"):
        bad = tmp_path / f"bad-{key}.mcap"
        rewrite_metadata(src, bad, "railrec.station", poison(key))
        for command in ("info", "report"):
            res = run(command, bad)
            assert "\x1b" not in res.stdout + res.stderr
            one_line_error(res, "control character")
