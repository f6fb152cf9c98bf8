"""The streaming CSV import (issue 14): ``import_csv`` writes the bytes of
``write_passage(read_csv())`` and raises read_csv's error, for files that span several read
chunks and byte blocks, and its memory does not grow with the file."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import railrec.csvimport as csvimport
from railrec.csvimport import import_csv, read_csv
from railrec.errors import ImportDataError, RailrecError
from railrec.mcapio import write_passage
from railrec.station import load_station
from tests.conftest import SAMPLES, railrec_exe


@pytest.fixture()
def small_chunks(monkeypatch):
    """2000-row parse chunks and 4 kB byte blocks: every case crosses boundaries."""
    monkeypatch.setattr(csvimport, "STREAM_ROWS", 2000)
    monkeypatch.setattr(csvimport, "_BLOCK", 4096)


@pytest.fixture(scope="module")
def station():
    return load_station(SAMPLES / "site-a.toml")


def _text(n=7000, seed=0, t0=1_781_000_000.0, fs=1000.0) -> list[str]:
    rng = np.random.default_rng(seed)
    vals = rng.normal(20, 15, (n, 4))
    lines = ["time_s,s64l,s64r,s65l,s65r"]
    for i in range(n):
        lines.append(f"{t0 + i / fs:.4f}," + ",".join(f"{v:.4f}" for v in vals[i]))
    return lines


def _outcome(fn, path, station, out, **kw):
    """('ok', file bytes) or ('error', message); never a half-written output."""
    try:
        fn(path, station, out, **kw)
    except RailrecError as err:
        assert not out.exists()
        assert not [f for f in out.parent.iterdir() if f.name.startswith(".railrec-tmp")]
        return "error", str(err)
    data = out.read_bytes()
    out.unlink()
    return "ok", data


def _in_memory(path, station, out, **kw):
    write_passage(read_csv(path, station, **kw), out)


def _same(path, station, tmp_path, **kw):
    new = _outcome(import_csv, path, station, tmp_path / "new.mcap", **kw)
    old = _outcome(_in_memory, path, station, tmp_path / "old.mcap", **kw)
    assert new == old
    return new


def _write(tmp_path, lines, *, eol="\n", end="\n", bom=False, raw: bytes | None = None):
    p = tmp_path / "d.csv"
    data = raw if raw is not None else (eol.join(lines) + end.replace("\n", eol)).encode()
    p.write_bytes((b"\xef\xbb\xbf" if bom else b"") + data)
    return p


@pytest.mark.parametrize("variant", ["plain", "crlf-bom", "no-final-eol", "trailing-blank-lines",
                                     "cr-only", "one-chunk", "start-time"])
def test_streaming_writes_write_passage_bytes(variant, station, tmp_path, small_chunks,
                                              monkeypatch):
    lines = _text(2500 if variant == "one-chunk" else 7000)
    kw = {}
    if variant == "one-chunk":
        monkeypatch.setattr(csvimport, "STREAM_ROWS", 64_000)
    p = {"plain": lambda: _write(tmp_path, lines),
         "crlf-bom": lambda: _write(tmp_path, lines, eol="\r\n", bom=True),
         "no-final-eol": lambda: _write(tmp_path, lines, end=""),
         "trailing-blank-lines": lambda: _write(tmp_path, lines, end="\n\n\n"),
         "cr-only": lambda: _write(tmp_path, lines, eol="\r"),
         "one-chunk": lambda: _write(tmp_path, lines),
         "start-time": lambda: _write(tmp_path, lines)}[variant]()
    if variant == "start-time":
        kw["start_time_ns"] = 1_700_000_000_123_456_789
    kind, data = _same(p, station, tmp_path, **kw)
    assert kind == "ok" and data[:5] == b"\x89MCAP"


def test_streaming_does_not_fall_back_to_read_csv(station, tmp_path, small_chunks, monkeypatch):
    p = _write(tmp_path, _text(7000), eol="\r\n", bom=True)

    def boom(*a, **k):
        raise AssertionError("read_csv called")

    monkeypatch.setattr(csvimport, "read_csv", boom)
    r = import_csv(p, station, tmp_path / "o.mcap")
    assert r["n_samples"] == 7000 and abs(r["fs_hz"] - 1000.0) < 1e-3


def _edit(lines, row, col, value):
    """Replace cell ``col`` of data row ``row`` (0-based) in a copy of ``lines``."""
    out = list(lines)
    cells = out[row + 1].split(",")
    cells[col] = value
    out[row + 1] = ",".join(cells)
    return out


ERRORS = {
    "bad-cell-chunk-3": lambda L: _edit(L, 4500, 2, "x1"),
    "nan-chunk-2": lambda L: _edit(L, 2100, 1, "nan"),
    "empty-row-chunk-2": lambda L: L[:2500] + [""] + L[2500:],
    "blank-row-chunk-2": lambda L: L[:2500] + ["  "] + L[2500:],
    "short-row-last-chunk": lambda L: L[:-1] + [L[-1].rsplit(",", 1)[0]],
    "time-back-then-bad-cell": lambda L: _edit(_edit(L, 2300, 0, "1781000000.0000"), 6000, 3, "?"),
    "time-back-chunk-2": lambda L: _edit(L, 2300, 0, "1781000000.0000"),
    "time-gap-chunk-3": lambda L: [ln if i < 4400 else _shift(ln, 0.5) for i, ln in enumerate(L)],
    "time-before-1970": lambda L: [_shift(ln, -1_781_000_001.0) for ln in L],
    "rate-too-low": lambda L: [L[0]] + [f"{1e9 + 2 * i},1,2,3,4" for i in range(3000)],
    "overflow-two-sensors": lambda L: _edit(_edit(L, 6000, 2, "1e40"), 5000, 3, "2e40"),
    "header-extra-column": lambda L: [L[0] + ",zz"] + [ln + ",1" for ln in L[1:]],
    "header-missing-column": lambda L: [L[0].rsplit(",", 1)[0]] + [ln.rsplit(",", 1)[0]
                                                                   for ln in L[1:]],
    "quote-in-cell": lambda L: _edit(L, 3000, 1, '"1.0'),
}


def _shift(line, dt):
    if line.startswith("time_s"):
        return line
    t, rest = line.split(",", 1)
    return f"{float(t) + dt:.4f},{rest}"


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_streaming_errors_are_read_csv_errors(case, station, tmp_path, small_chunks):
    p = _write(tmp_path, ERRORS[case](_text(7000)))
    kind, msg = _same(p, station, tmp_path)
    assert kind == "error", case
    assert str(p) in msg


def test_utf8_and_long_line_errors_keep_their_precedence(station, tmp_path, small_chunks,
                                                         monkeypatch):
    lines = _text(7000)
    body = ("\n".join(lines) + "\n").encode()
    # a valid 3-byte character split across 4 kB blocks, then an invalid byte much later
    cut = 4096 - 1
    good = body[:cut] + "\u20ac".encode() + body[cut:]
    bad = good[:200_000] + b"\xff" + good[200_000:]
    kind, msg = _same(_write(tmp_path, None, raw=bad), station, tmp_path)
    assert kind == "error" and "not UTF-8 text" in msg and "position 200000" in msg
    truncated = good + b"\xe2\x82"  # a character cut by the end of the file
    kind, msg = _same(_write(tmp_path, None, raw=truncated, bom=True), station, tmp_path)
    assert kind == "error" and "unexpected end of data" in msg
    # a line too long after the invalid byte still wins (read_csv checks lines first)
    monkeypatch.setattr(csvimport, "MAX_LINE_BYTES", 3000)
    long = bad + b"1" * 5000 + b"\n"
    kind, msg = _same(_write(tmp_path, None, raw=long), station, tmp_path)
    assert kind == "error" and "longer than 3000 bytes" in msg
    # a bad header with an invalid byte later: the UTF-8 error comes first, as in read_csv
    hdr = b"time_s,s64l,s64r,s65l,zz" + bad[bad.index(b"\n"):]
    kind, msg = _same(_write(tmp_path, None, raw=hdr), station, tmp_path)
    assert kind == "error" and "not UTF-8 text" in msg


def test_empty_and_header_only_files(station, tmp_path, small_chunks):
    for raw in (b"", b"\n\n  \n", b"time_s,s64l,s64r,s65l,s65r\n",
                b"time_s,s64l,s64r,s65l,s65r\n1781000000.0,1,2,3,4\n"):
        kind, msg = _same(_write(tmp_path, None, raw=raw), station, tmp_path)
        assert kind == "error"


_RSS = ("import os, subprocess, sys\n"
        "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
        "_, status, ru = os.wait4(p.pid, 0)\n"
        "print(ru.ru_maxrss // 1024)\n"
        "sys.exit(os.waitstatus_to_exitcode(status))\n")


def _import_rss_mb(src, station_path, out) -> int:
    """Peak RSS (MB) of ``railrec import`` (through a fresh wrapper: see bench_formats)."""
    r = subprocess.run([sys.executable, "-c", _RSS, *railrec_exe(), "import",
                        str(src), "-s", str(station_path), "-o", str(out)],
                       capture_output=True, text=True, env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert r.returncode == 0, r.stderr
    return int(r.stdout.split()[-1])


def test_memory_does_not_grow_with_the_csv(tmp_path):
    """A 40 MB CSV imports in about the memory of a tiny one (the in-memory import took
    ~7x the file size: 2.2 GB for 300 MB)."""
    rng = np.random.default_rng(1)
    n = 800_000
    big = tmp_path / "big.csv"
    with open(big, "w") as f:
        f.write("time_s,s64l,s64r,s65l,s65r\n")
        for a in range(0, n, 100_000):
            k = min(n, a + 100_000) - a
            arr = np.column_stack([1_781_000_000 + (a + np.arange(k)) / 1000.0,
                                   rng.normal(20, 15, (k, 4))])
            np.savetxt(f, arr, delimiter=",", fmt=["%.4f"] + ["%.4f"] * 4)
    assert big.stat().st_size > 35e6
    small = _write(tmp_path, _text(3000))
    st = SAMPLES / "site-a.toml"
    base = _import_rss_mb(small, st, tmp_path / "s.mcap")
    peak = _import_rss_mb(big, st, tmp_path / "b.mcap")
    # streaming: 8 bytes a row of times (6 MB here) + one 64000-row chunk (~15 MB)
    assert peak - base < 60, (base, peak)
    p = read_csv(big, load_station(st))
    write_passage(p, tmp_path / "ref.mcap")
    assert (tmp_path / "b.mcap").read_bytes() == (tmp_path / "ref.mcap").read_bytes()


def test_library_errors_name_the_file(station, tmp_path):
    with pytest.raises(ImportDataError, match="not found|No such file"):
        import_csv(tmp_path / "nope.csv", station, tmp_path / "o.mcap")
