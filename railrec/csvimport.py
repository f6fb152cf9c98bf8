"""CSV import: ``time_s`` + one column per sensor id → Passage (SI units).

Contract (SPEC.md "CSV import"): first column ``time_s`` (seconds, strictly
increasing, uniform within 1 %), then one column per sensor id of the
station. Missing or extra columns, NaN or empty cells, non-numeric text,
non-monotonic time and fewer than 2 rows are one-line errors naming the file
and the row/column.
"""

from __future__ import annotations

import csv
import io
import os
import re
from collections import Counter
from pathlib import Path

import numpy as np

from railrec.errors import ImportDataError
from railrec.files import open_regular
from railrec.passage import Passage, Signal
from railrec.station import Station

UNIFORM_TOLERANCE = 0.01
#: MCAP log times are unsigned 64-bit ns since the Unix epoch: they end in July 2554
MAX_TIME_NS = 2**64 - 1
MAX_TIME_S = MAX_TIME_NS / 1e9
#: accepted sample rates (Hz)
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1e6
#: longest accepted line in bytes (a 100 000-sensor row fits; a runaway line is refused
#: after reading at most this much of it)
MAX_LINE_BYTES = 16 << 20
#: largest magnitude a passage file stores (samples are float32, in SI units)
MAX_SAMPLE_SI = float(np.finfo(np.float32).max)
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_BLOCK = 1 << 20


def read_csv(path: str | Path, station: Station, *, start_time_ns: int | None = None) -> Passage:
    """Read a CSV recording into a Passage.

    Parameters
    ----------
    path : str or Path — the CSV file (a regular file; LF, CRLF or CR-only line endings)
    station : Station — the site; one CSV column per sensor id
    start_time_ns : int or None — absolute time of the first row in ns since the Unix epoch
        (default: ``time_s`` of the first row taken as seconds since the epoch)

    Limits: sample rate 1 Hz - 1 MHz; lines up to ``MAX_LINE_BYTES``; values finite and,
    in SI units, within the float32 range of passage files; start and end of the record
    within MCAP's time range (1970 - 2554-07-21, unsigned 64-bit ns).

    Raises
    ------
    ImportDataError — naming file, row (1-based line number) and column.
    """
    path = Path(path)
    text = _read_text(path)
    if not text.strip():
        raise ImportDataError("empty file", path)
    first_line, _, body = text.partition("\n")
    try:
        header = [h.strip() for h in next(csv.reader([first_line]))]
    except csv.Error as err:
        raise ImportDataError(f"line 1: invalid CSV header: {err}", path) from None
    if not header or header[0] != "time_s":
        raise ImportDataError(f"line 1: first column must be 'time_s', got {header[0] if header else ''!r}", path)
    cols = header[1:]
    ids = station.ids
    counts = Counter(cols)
    dup = next((c for c in cols if counts[c] > 1), None)
    if dup is not None:
        raise ImportDataError(f"line 1: duplicate column {dup!r}", path)
    id_set = set(ids)
    extra = [c for c in cols if c not in id_set]
    if extra:
        raise ImportDataError(f"line 1: column {extra[0]!r} is not a sensor of station "
                              f"{station.name!r}", path)
    missing = [i for i in ids if i not in counts]
    if missing:
        raise ImportDataError(f"line 1: missing column {missing[0]!r} for sensor {missing[0]!r}", path)
    ncol = len(header)
    values = _parse_body(path, body, ncol, header)
    if values.shape[0] < 2:
        raise ImportDataError(f"needs at least 2 data rows, got {values.shape[0]}", path)
    t = values[:, 0]
    dt = np.diff(t)
    bad = np.flatnonzero(~(dt > 0))
    if bad.size:
        r = int(bad[0]) + 3  # line number of the offending row (header is line 1)
        raise ImportDataError(f"line {r}, column 'time_s': time is not strictly increasing "
                              f"({float(t[bad[0] + 1])!r} after {float(t[bad[0]])!r})", path)
    step = float(np.median(dt))
    dev = np.abs(dt - step) / step
    bad = np.flatnonzero(dev > UNIFORM_TOLERANCE)
    if bad.size:
        r = int(bad[0]) + 3
        raise ImportDataError(f"line {r}, column 'time_s': sampling is not uniform within 1 % "
                              f"(step {dt[bad[0]]:.6g} s vs mean {step:.6g} s)", path)
    span_s = float(t[-1] - t[0])
    if start_time_ns is None:
        ok = 0 <= t[0] and t[-1] < MAX_TIME_S
        t0_ns = int(round(t[0] * 1e9)) if ok else 0
        if not ok or t0_ns + int(round(span_s * 1e9)) > MAX_TIME_NS:
            raise ImportDataError(
                f"line 2, column 'time_s': {float(t[0])!r} s cannot be read as seconds since "
                "1970 (the default start time; MCAP times end in 2554); give the record start "
                "with --start-time", path)
    else:
        t0_ns = int(start_time_ns)
        if not (span_s < MAX_TIME_S and 0 <= t0_ns <= MAX_TIME_NS - int(round(span_s * 1e9))):
            raise ImportDataError(
                f"start time {t0_ns} ns (--start-time) is outside 1970 - 2554-07-21 for this "
                f"{span_s:.6g} s record (MCAP times are unsigned 64-bit ns since the Unix "
                "epoch)", path)
    fs = (len(t) - 1) / span_s
    if not MIN_RATE_HZ <= fs <= MAX_RATE_HZ:
        raise ImportDataError(f"column 'time_s': sample rate {fs:.6g} Hz is outside "
                              f"{MIN_RATE_HZ:g} Hz - {MAX_RATE_HZ / 1e6:g} MHz", path)
    column = {c: j for j, c in enumerate(header)}
    signals = []
    for sensor in station.sensors:
        j = column[sensor.id]
        with np.errstate(over="ignore"):  # an overflow to inf is reported just below
            samples = values[:, j] * sensor.to_si
        over = np.flatnonzero(~(np.abs(samples) <= MAX_SAMPLE_SI))
        if over.size:
            i = int(over[0])
            raise ImportDataError(
                f"line {i + 2}, column {sensor.id!r}: {float(values[i, j])!r} {sensor.unit} "
                f"overflows the float32 range of passage files (|value| <= "
                f"{MAX_SAMPLE_SI:.4g} {sensor.si_unit})", path)
        signals.append(Signal(sensor=sensor, fs=fs, t0_ns=t0_ns, samples=samples))
    info = {"start_time_ns": t0_ns, "source": "imported", "imported_from": path.name}
    return Passage(station=station, signals=signals, info=info)


def _read_text(path: Path) -> str:
    """The file as text with ``\\n`` line ends; a regular file, lines <= MAX_LINE_BYTES.

    Read in blocks: a runaway line is refused after at most ``MAX_LINE_BYTES`` of it.
    """
    fd = open_regular(path, ImportDataError, what="CSV file")
    blocks: list[bytes] = []
    run = 0  # bytes since the last line end
    long_line = 0  # line number of a line longer than MAX_LINE_BYTES
    with os.fdopen(fd, "rb") as f:
        while not long_line:
            try:
                block = f.read(_BLOCK)
            except OSError as err:
                raise ImportDataError(f"cannot read: {err.strerror or err}", path) from None
            if not block:
                break
            last = max(block.rfind(b"\n"), block.rfind(b"\r"))
            if last < 0:
                run += len(block)
            else:
                first = min(i for i in (block.find(b"\n"), block.find(b"\r")) if i >= 0)
                if run + first > MAX_LINE_BYTES:  # the line ending in this block
                    long_line = _count_lines(blocks) + 1
                run = len(block) - last - 1
            blocks.append(block)
            if run > MAX_LINE_BYTES and not long_line:  # the line still running
                long_line = _count_lines(blocks) + 1
    if long_line:
        raise ImportDataError(f"line {long_line}: longer than {MAX_LINE_BYTES} bytes (the "
                              "longest line railrec reads)", path)
    data = b"".join(blocks)
    del blocks
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ImportDataError(f"not UTF-8 text: {err}", path) from None
    del data
    if "\r" in text:  # CRLF (Windows) or CR-only (classic Mac) line ends
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


def _count_lines(blocks: list[bytes]) -> int:
    """Line ends in ``blocks`` (LF, or CR in a CR-only file)."""
    return sum(b.count(b"\n") for b in blocks) or sum(b.count(b"\r") for b in blocks)


def _parse_body(path: Path, body: str, ncol: int, header: list[str]) -> np.ndarray:
    """Fast parse with numpy; on any problem, a slow scan finds the exact row/column."""
    if not body.strip():
        return np.empty((0, ncol))
    stripped = body.rstrip("\r\n")
    if "\n\n" in stripped.replace("\r\n", "\n") or stripped.startswith(("\n", "\r")):
        _locate_problem(path, body, ncol, header)  # an empty row inside the data
    try:
        arr = np.loadtxt(io.StringIO(body), delimiter=",", dtype=np.float64, ndmin=2, quotechar='"',
                         comments=None)
        if arr.size == 0:
            arr = arr.reshape(0, ncol)
        ok = arr.shape[1] == ncol and bool(np.isfinite(arr).all())
    except ValueError:
        ok = False
    if ok:
        return arr
    _locate_problem(path, body, ncol, header)
    raise ImportDataError("invalid CSV data", path)  # pragma: no cover - _locate_problem raises


def _locate_problem(path: Path, body: str, ncol: int, header: list[str]) -> None:
    try:
        _locate_rows(path, body, ncol, header)
    except csv.Error as err:
        raise ImportDataError(f"invalid CSV: {err}", path) from None


def _locate_rows(path: Path, body: str, ncol: int, header: list[str]) -> None:
    for lineno, row in enumerate(csv.reader(io.StringIO(body)), start=2):
        if not row or (len(row) == 1 and not row[0].strip()):
            if lineno == 2 and not body.strip():
                break
            raise ImportDataError(f"line {lineno}: empty row", path)
        if len(row) != ncol:
            raise ImportDataError(f"line {lineno}: expected {ncol} cells, got {len(row)}", path)
        for j, cell in enumerate(row):
            c = cell.strip()
            if not c:
                raise ImportDataError(f"line {lineno}, column {header[j]!r}: empty cell", path)
            if not _NUMBER.match(c):
                if c.lower().lstrip("+-") in ("nan", "inf", "infinity"):
                    raise ImportDataError(f"line {lineno}, column {header[j]!r}: {c!r} is not a "
                                          "finite number", path)
                raise ImportDataError(f"line {lineno}, column {header[j]!r}: not a number: {c!r}",
                                      path)
            v = float(c)
            if not np.isfinite(v):
                raise ImportDataError(f"line {lineno}, column {header[j]!r}: {c!r} is not a finite "
                                      "number", path)
    raise ImportDataError("needs at least 2 data rows, got 0", path)


def write_csv(passage: Passage, path: str | Path) -> None:
    """Write a passage as CSV in the import contract (units of the station file).

    ``time_s`` starts at 0; import it back with ``start_time_ns=passage.start_time_ns``.
    """
    from railrec.mcapio import atomic_output

    n = min(len(s.samples) for s in passage.signals)
    fs = passage.fs
    cols = [np.arange(n) / fs] + [s.samples[:n] / s.sensor.to_si for s in passage.signals]
    arr = np.column_stack(cols)
    buf = io.StringIO()
    buf.write(",".join(["time_s"] + [s.sensor.id for s in passage.signals]) + "\n")
    np.savetxt(buf, arr, delimiter=",", fmt="%.9g")
    with atomic_output(path) as f:
        f.write(buf.getvalue().encode())

#: a number cell of the CSV import (also the formats' CSV reader)
NUMBER = _NUMBER
