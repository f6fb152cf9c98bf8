"""Property-based tests of the readers of untrusted files (issue #18, files and input).

CSV reader, station parser and MCAP passage reader get generated and mutated inputs:
each call either succeeds with a valid result or raises a one-line ``RailrecError`` that
names the file; never another exception, never a hang; and nothing is written (the
directory listing and the input bytes are unchanged). Deterministic (``derandomize``),
no deadline, each test well under 20 s.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from railrec.csvimport import MAX_RATE_HZ, MIN_RATE_HZ, read_csv
from railrec.errors import RailrecError
from railrec.station import is_sensor_id, load_station

from tests.adversarial._io_helpers import make_passage
from tests.conftest import SAMPLES

pytestmark = pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisWarning")

SETTINGS = dict(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
F32_MAX = float(np.finfo(np.float32).max)


def check_error(err: RailrecError, path: Path) -> None:
    msg = str(err)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg and "\r" not in msg, msg
    assert "\x1b" not in msg, msg


def listing(d: Path) -> list[str]:
    return sorted(os.listdir(d))


# ------------------------------------------------------------------------ CSV
STATION = load_station(SAMPLES / "site-a.toml")
IDS = STATION.ids

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**40, max_value=10**40).map(str),
    st.sampled_from(["1e39", "-1e39", "1e308", "1e-320", "nan", "inf", "-inf", "", " ", "1_0",
                     '"1.5"', '"', "0x10", "1,5", "\x00", "１", "1e", "e5", ".", "-"]),
)
eols = st.sampled_from(["\n", "\r\n", "\r"])


@st.composite
def csv_texts(draw):
    cols = draw(st.one_of(st.just(IDS), st.just(IDS), st.permutations(IDS),
                          st.lists(st.sampled_from(IDS + ["time_s", "x", "", "s64l "]),
                                   max_size=6)))
    header = list(cols) if draw(st.integers(0, 9)) == 0 and cols else ["time_s"] + list(cols)
    n = draw(st.integers(min_value=0, max_value=6))
    fs = draw(st.sampled_from([1000.0, 1000.0, 0.5, 1.0, 1e6, 3e6, 1e-300, 1e300]))
    t0 = draw(st.sampled_from([0.0, 0.0, 1.7e9, -1.0, 1.9e10, 1e300]))
    rows = []
    for i in range(n):
        if draw(st.integers(0, 9)) == 0:
            row = draw(st.lists(numbers, max_size=len(header) + 1))
        else:
            row = [repr(t0 + i / fs)] + [draw(numbers) if draw(st.integers(0, 20)) == 0 else
                                         draw(st.sampled_from(["1.5", "-2", "3e35", "0"]))
                                         for _ in header[1:]]
        rows.append(",".join(row))
    eol = draw(eols)
    text = eol.join([",".join(header)] + rows) + (eol if draw(st.booleans()) else "")
    raw = text.encode("utf-8", "surrogatepass")
    if draw(st.integers(0, 12)) == 0:  # a byte-level mutation (invalid UTF-8, NUL, BOM)
        pos = draw(st.integers(0, len(raw)))
        raw = raw[:pos] + draw(st.sampled_from([b"\xff", b"\x00", b"\xef\xbb\xbf", b"\xc3"])) \
            + raw[pos:]
    return raw


@settings(max_examples=300, **SETTINGS)
@given(raw=csv_texts())
def test_csv_reader_never_crashes(tmp_path_factory, raw):
    d = tmp_path_factory.mktemp("csv")
    p = d / "d.csv"
    p.write_bytes(raw)
    before = listing(d)
    try:
        passage = read_csv(p, STATION)
    except RailrecError as err:
        check_error(err, p)
    else:
        assert MIN_RATE_HZ <= passage.fs <= MAX_RATE_HZ
        assert [s.id for s in passage.signals] == IDS
        for s in passage.signals:
            assert np.all(np.abs(s.samples) <= F32_MAX)  # finite, storable as float32
        assert 0 <= passage.start_time_ns <= 2**64 - 1
    assert listing(d) == before and p.read_bytes() == raw


# -------------------------------------------------------------------- station
GOOD_STATION = (SAMPLES / "site-a.toml").read_text()

text_values = st.one_of(st.text(max_size=12), st.sampled_from(
    ["s64l", "a\x1b[2J", "x\u202ey", "time_s", "a/b", " s", "left", "kN", "load_cell", ""]))
toml_scalars = st.one_of(st.integers(-10**20, 10**20), st.floats(allow_nan=True),
                         st.booleans(), text_values)


def toml_str(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else
                                            "-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    return '"' + "".join(c if c.isprintable() and c not in '"\\' else f"\\u{ord(c):04x}"
                         for c in v) + '"'


@st.composite
def station_texts(draw):
    if draw(st.booleans()):  # a mutated good file
        raw = GOOD_STATION.encode()
        for _ in range(draw(st.integers(1, 4))):
            if not raw:
                break
            pos = draw(st.integers(0, len(raw) - 1))
            op = draw(st.integers(0, 2))
            if op == 0:
                raw = raw[:pos] + bytes([raw[pos] ^ draw(st.integers(1, 255))]) + raw[pos + 1:]
            elif op == 1:
                raw = raw[:pos] + draw(st.binary(min_size=1, max_size=8)) + raw[pos:]
            else:
                raw = raw[:pos]
        return raw
    lines = [f"name = {toml_str(draw(text_values))}"]
    for key in draw(st.lists(st.sampled_from(["sleeper_pitch_m", "sleeper_origin_m", "colour"]),
                             max_size=2, unique=True)):
        lines.append(f"{key} = {toml_str(draw(toml_scalars))}")
    for _ in range(draw(st.integers(0, 3))):
        lines.append("[[sensor]]")
        fields = {"id": draw(text_values), "kind": draw(st.sampled_from(
                      ["load_cell", "strain_gauge", "fbg", "x"])),
                  "position_m": draw(toml_scalars), "rail": draw(st.sampled_from(
                      ["left", "right", "up"])), "unit": draw(st.sampled_from(
                      ["kN", "N", "strain", "ustrain", "nm", "pm", "m"]))}
        for k in draw(st.lists(st.sampled_from(sorted(fields)), max_size=1)):
            del fields[k]
        if draw(st.integers(0, 4)) == 0:
            fields["gauge_factor"] = draw(toml_scalars)
        lines += [f"{k} = {toml_str(v)}" for k, v in fields.items()]
    return ("\n".join(lines) + "\n").encode()


@settings(max_examples=200, **SETTINGS)
@given(raw=station_texts())
def test_station_parser_never_crashes(tmp_path_factory, raw):
    d = tmp_path_factory.mktemp("station")
    p = d / "s.toml"
    p.write_bytes(raw)
    try:
        station = load_station(p)
    except RailrecError as err:
        check_error(err, p)
    else:
        assert station.sensors and all(is_sensor_id(s.id) for s in station.sensors)
        assert station.name.isprintable()
        assert len(set(station.ids)) == len(station.ids)
        assert load_station_round_trip(station, d) == station
    assert listing(d) == sorted(["s.toml"] + (["rt.toml"] if (d / "rt.toml").exists() else []))


def load_station_round_trip(station, d: Path):
    (d / "rt.toml").write_text(station.to_toml())
    return load_station(d / "rt.toml")


# ----------------------------------------------------------------------- MCAP
def _analyzed_passage() -> bytes:
    import tempfile

    from railrec.mcapio import append_estimates

    d = Path(tempfile.mkdtemp(prefix="railrec-props-"))
    p = make_passage(d / "p.mcap")
    append_estimates(p, "x", {"times/s64l": np.arange(4.0), "summary": {"n": 4, "v": [1, 2]}},
                     {"version": "1.0", "config": {"a": 1}})
    data = p.read_bytes()
    p.unlink()
    d.rmdir()
    return data


def _without_crcs(data: bytes) -> bytes:
    """The same file with every CRC set to 0 ("not computed" in MCAP): mutations then get
    past the CRC checks into decompression, protobuf, JSON and station parsing."""
    import struct

    out = bytearray(data)
    pos = 8
    while pos + 9 <= len(out) - 8:
        op, length = struct.unpack_from("<BQ", out, pos)
        body = pos + 9
        if op == 0x06:  # Chunk: start, end, uncompressed_size, uncompressed_crc
            struct.pack_into("<I", out, body + 24, 0)
        elif op == 0x0F:  # DataEnd: data_section_crc
            struct.pack_into("<I", out, body, 0)
        elif op == 0x02:  # Footer: summary_start, summary_offset_start, summary_crc
            struct.pack_into("<I", out, body + 16, 0)
        pos = body + length
    return bytes(out)


def _raw_passage() -> bytes:
    import tempfile

    from railrec.mcapio import read_passage, write_passage

    d = Path(tempfile.mkdtemp(prefix="railrec-props-"))
    (d / "z.mcap").write_bytes(PASSAGE_ZSTD)
    write_passage(read_passage(d / "z.mcap"), d / "raw.mcap", compression="")
    data = (d / "raw.mcap").read_bytes()
    for f in d.iterdir():
        f.unlink()
    d.rmdir()
    return data


PASSAGE = PASSAGE_ZSTD = _analyzed_passage()
BASES = [PASSAGE_ZSTD, _without_crcs(PASSAGE_ZSTD), _without_crcs(_raw_passage())]


@st.composite
def mutated_passages(draw):
    data = bytearray(draw(st.sampled_from(BASES)))
    kind = draw(st.sampled_from(["truncate", "flip", "insert", "duplicate", "zero", "mixed"]))
    n = len(data)
    if kind == "truncate":
        return bytes(data[:draw(st.integers(0, n - 1))])
    if kind in ("flip", "mixed"):
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, n - 1))
            data[i] ^= draw(st.integers(1, 255))
    if kind in ("insert", "mixed"):
        i = draw(st.integers(8, n))
        data[i:i] = draw(st.binary(min_size=1, max_size=32))
    if kind == "duplicate":  # a copied byte range: duplicated or misaligned records
        i = draw(st.integers(8, n - 2))
        j = draw(st.integers(i + 1, min(n, i + 4096)))
        k = draw(st.integers(8, n))
        data[k:k] = data[i:j]
    if kind == "zero":
        i = draw(st.integers(0, n - 9))
        data[i:i + 8] = b"\xff" * 8  # an absurd length or size field
    return bytes(data)


@settings(max_examples=500, **SETTINGS)
@given(raw=mutated_passages())
def test_mcap_reader_never_crashes(tmp_path_factory, raw):
    from railrec.mcapio import append_estimates, read_passage
    from railrec.report import info, report

    d = tmp_path_factory.mktemp("mcap")
    p = d / "p.mcap"
    p.write_bytes(raw)
    for f in (lambda: read_passage(p), lambda: read_passage(p, signals=False),
              lambda: info(p), lambda: report(p)):
        try:
            f()
        except RailrecError as err:
            check_error(err, p)
    try:  # a rewrite of a damaged file is refused and leaves it as it was
        append_estimates(p, "y", {"v": 1.0}, {"version": "1"})
    except RailrecError as err:
        check_error(err, p)
        assert p.read_bytes() == raw
    else:
        assert "y" in read_passage(p, signals=False).estimates
    assert listing(d) == ["p.mcap"]  # no temp file, no side output


def test_mutations_really_damage():
    """The strategy is not vacuous: the pristine file reads, most mutations do not."""
    import tempfile

    from railrec.mcapio import read_passage

    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / "p.mcap"
        for base in BASES:
            p.write_bytes(base)
            assert read_passage(p).estimates["x"]["summary"] == {"n": 4, "v": [1, 2]}
        p.write_bytes(PASSAGE[:-1])
        with pytest.raises(RailrecError):
            read_passage(p)
