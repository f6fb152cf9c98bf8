"""CSV import: ``time_s`` + one column per sensor id → Passage (SI units).

Contract (SPEC.md "CSV import"): first column ``time_s`` (seconds, strictly
increasing, uniform within 1 %), then one column per sensor id of the
station. Missing or extra columns, NaN or empty cells, non-numeric text,
non-monotonic time and fewer than 2 rows are one-line errors naming the file
and the row/column.
"""

from __future__ import annotations

import codecs
import csv
import io
import itertools
import os
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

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
    header = _check_header(path, first_line, station)
    ncol = len(header)
    values = _parse_body(path, body, ncol, header)
    if values.shape[0] < 2:
        raise ImportDataError(f"needs at least 2 data rows, got {values.shape[0]}", path)
    t = values[:, 0]
    _check_steps(path, t)
    t0_ns, fs = _start_and_rate(path, float(t[0]), float(t[-1]), len(t), start_time_ns)
    column = {c: j for j, c in enumerate(header)}
    signals = []
    for sensor in station.sensors:
        j = column[sensor.id]
        samples = _si_samples(path, values[:, j], sensor)
        signals.append(Signal(sensor=sensor, fs=fs, t0_ns=t0_ns, samples=samples))
    info = {"start_time_ns": t0_ns, "source": "imported", "imported_from": path.name}
    return Passage(station=station, signals=signals, info=info)


def _check_header(path: Path, first_line: str, station: Station) -> list[str]:
    """The header's columns: ``time_s`` then one column per sensor id (one-line errors)."""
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
    return header


def _check_steps(path: Path, t: np.ndarray) -> None:
    """Time strictly increasing and uniform within 1 % of the median step."""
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


def _start_and_rate(path: Path, t_first: float, t_last: float, n: int,
                    start_time_ns: int | None) -> tuple[int, float]:
    """(start ns, rate Hz) of ``n`` rows from ``t_first`` to ``t_last`` s (one-line errors)."""
    t = (t_first, t_last)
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
    fs = (n - 1) / span_s
    if not MIN_RATE_HZ <= fs <= MAX_RATE_HZ:
        raise ImportDataError(f"column 'time_s': sample rate {fs:.6g} Hz is outside "
                              f"{MIN_RATE_HZ:g} Hz - {MAX_RATE_HZ / 1e6:g} MHz", path)
    return t0_ns, fs


def _si_samples(path: Path, values: np.ndarray, sensor, first_row: int = 0) -> np.ndarray:
    """``values * to_si`` (float64), refused beyond the float32 range of passage files."""
    with np.errstate(over="ignore"):  # an overflow to inf is reported just below
        samples = values * sensor.to_si
    over = np.flatnonzero(~(np.abs(samples) <= MAX_SAMPLE_SI))
    if over.size:
        i = int(over[0])
        raise ImportDataError(
            f"line {first_row + i + 2}, column {sensor.id!r}: {float(values[i])!r} {sensor.unit} "
            f"overflows the float32 range of passage files (|value| <= "
            f"{MAX_SAMPLE_SI:.4g} {sensor.si_unit})", path)
    return samples


class _Blocks:
    """The bytes of a CSV file in ``_BLOCK`` blocks, with the checks every reader of it makes:
    a regular file, readable, no line longer than ``MAX_LINE_BYTES`` (refused after reading
    at most that much of it). ``n_lf``, ``n_cr``: the line ends (LF, CR) of the blocks so far."""

    def __init__(self, path: Path):
        self.path = path
        self.n_lf = self.n_cr = 0

    def __iter__(self) -> Iterator[bytes]:
        fd = open_regular(self.path, ImportDataError, what="CSV file")
        run = 0  # bytes since the last line end
        with os.fdopen(fd, "rb") as f:
            while True:
                try:
                    block = f.read(_BLOCK)
                except OSError as err:
                    raise ImportDataError(f"cannot read: {err.strerror or err}",
                                          self.path) from None
                if not block:
                    return
                last = max(block.rfind(b"\n"), block.rfind(b"\r"))
                if last < 0:
                    run += len(block)
                else:
                    first = min(i for i in (block.find(b"\n"), block.find(b"\r")) if i >= 0)
                    if run + first > MAX_LINE_BYTES:  # the line ending in this block
                        self._too_long()
                    run = len(block) - last - 1
                self.n_lf += block.count(b"\n")
                self.n_cr += block.count(b"\r")
                if run > MAX_LINE_BYTES:  # the line still running
                    self._too_long()
                yield block

    def _too_long(self) -> None:
        """Refuse the line after the line ends counted so far (LF, or CR in a CR-only file)."""
        raise ImportDataError(f"line {(self.n_lf or self.n_cr) + 1}: longer than "
                              f"{MAX_LINE_BYTES} bytes (the longest line railrec reads)", self.path)


def _read_text(path: Path) -> str:
    """The file as text with ``\\n`` line ends; a regular file, lines <= MAX_LINE_BYTES.

    Read in blocks (:class:`_Blocks`): a runaway line is refused after at most
    ``MAX_LINE_BYTES`` of it.
    """
    data = b"".join(_Blocks(path))
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ImportDataError(f"not UTF-8 text: {err}", path) from None
    del data
    if "\r" in text:  # CRLF (Windows) or CR-only (classic Mac) line ends
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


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


def _locate_problem(path: Path, body: str, ncol: int, header: list[str], first_line: int = 2,
                    whole: bool = True) -> None:
    """Raise the first problem of ``body`` (lines from ``first_line``); with ``whole=False``
    (a chunk of the file) return when there is none."""
    try:
        _locate_rows(path, body, ncol, header, first_line, whole)
    except csv.Error as err:
        raise ImportDataError(f"invalid CSV: {err}", path) from None


def _locate_rows(path: Path, body: str, ncol: int, header: list[str], first_line: int = 2,
                 whole: bool = True) -> None:
    for lineno, row in enumerate(csv.reader(io.StringIO(body)), start=first_line):
        if not row or (len(row) == 1 and not row[0].strip()):
            if whole and lineno == 2 and not body.strip():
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
    if whole:
        raise ImportDataError("needs at least 2 data rows, got 0", path)


def write_csv(passage: Passage, path: str | Path) -> None:
    """Write a passage as CSV in the import contract (units of the station file).

    ``time_s`` starts at 0; import it back with ``start_time_ns=passage.start_time_ns``.
    """
    # lazy: start-up (mcap.records)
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


# ------------------------------------------------------------- streaming import (issue 14)
#: rows parsed per step of the streaming import (the passage writer's read step)
STREAM_ROWS = 64_000
_BOM = b"\xef\xbb\xbf"


class _Fallback(Exception):
    """The streaming import cannot vouch for read_csv's result: import in memory instead."""


@dataclass
class _Scan:
    """What one pass over the bytes tells (the checks of ``_read_text``, without the text)."""

    header: str        # the first line, decoded
    n_rows: int        # data rows (line ends before the trailing run of line ends)
    last_line: str     # the last data row, decoded ("" if it could not be told)
    cr_only: bool      # classic Mac line ends (no LF at all)
    content: bool      # anything but whitespace


def _decode_error(err: UnicodeDecodeError, pos: int) -> str:
    """``str(err)`` of decoding the whole text, for an error at byte ``pos`` of it."""
    n = err.end - err.start
    if n == 1:
        return (f"'utf-8' codec can't decode byte 0x{err.object[err.start]:02x} in position "
                f"{pos}: {err.reason}")
    return f"'utf-8' codec can't decode bytes in position {pos}-{pos + n - 1}: {err.reason}"


def _scan_bytes(path: Path) -> _Scan:
    """One pass over the file in ``_BLOCK`` blocks (:class:`_Blocks`, as :func:`_read_text`
    reads it): its long-line and UTF-8 checks (same messages, same precedence), line counts,
    first and last line."""
    dec = codecs.getincrementaldecoder("utf-8")()
    blocks = _Blocks(path)
    n_crlf = 0
    fed = 0                          # bytes given to the decoder (after a BOM)
    bad_utf8: str | None = None
    head = bytearray()
    head_done = False
    tail = b""
    prev_cr = False
    content = False
    first = True
    for block in blocks:
        n_crlf += block.count(b"\r\n") + (prev_cr and block[:1] == b"\n")
        prev_cr = block[-1:] == b"\r"
        data = block
        if first:
            data = block[3:] if block.startswith(_BOM) else block
            first = False
        if not head_done:
            cut = [i for i in (data.find(b"\n"), data.find(b"\r")) if i >= 0]
            head += data[:min(cut)] if cut else data
            head_done = bool(cut)
        if bad_utf8 is None:
            try:
                text = dec.decode(data)
                content = content or bool(text.strip())
            except UnicodeDecodeError as err:
                pending = len(err.object) - len(data)  # bytes held from the last block
                bad_utf8 = _decode_error(err, fed - pending + err.start)
        fed += len(data)
        tail = (tail + block)[-65536:]
    n_lf, n_cr = blocks.n_lf, blocks.n_cr
    if bad_utf8 is None:
        try:
            dec.decode(b"", final=True)
        except UnicodeDecodeError as err:
            pending = len(err.object)
            bad_utf8 = _decode_error(err, fed - pending + err.start)
    if bad_utf8 is not None:
        raise ImportDataError(f"not UTF-8 text: {bad_utf8}", path)
    norm = tail.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    body = norm.rstrip(b"\n")
    trailing = len(norm) - len(body)
    n_rows = n_lf + n_cr - n_crlf - trailing
    last_line = body.rsplit(b"\n", 1)[-1] if b"\n" in body else b""
    return _Scan(head.decode("utf-8"), n_rows, last_line.decode("utf-8"),
                 n_lf == 0 and n_cr > 0, content)


class _CsvRows:
    """The rows of a CSV file in the contract, parsed ``STREAM_ROWS`` at a time, with the
    checks and messages of :func:`read_csv`; checks over the whole file (time steps, start,
    rate, float32 range) run after the last row (the passage is then discarded)."""

    def __init__(self, path: Path, station: Station, scan: _Scan, start_time_ns: int | None,
                 step: int):
        self.path, self.station, self.scan, self.step = path, station, scan, step
        self.start_time_ns = start_time_ns
        self.header = _check_header(path, scan.header, station)
        self.ncol = len(self.header)
        self.n = scan.n_rows
        self.t = np.empty(self.n)
        column = {c: j for j, c in enumerate(self.header)}
        self.cols = [column[s.id] for s in station.sensors]
        self.over: dict[int, tuple[int, float]] = {}  # sensor index -> (row, file value)
        fd = open_regular(path, ImportDataError, what="CSV file")
        self._fh = io.TextIOWrapper(os.fdopen(fd, "rb"), encoding="utf-8-sig", newline=None)
        self._fh.readline()  # the header
        self.pos = 0
        self.first = self._parse(min(self.n, step))  # the first rows: the start time

    def close(self) -> None:
        self._fh.close()

    def _parse(self, k: int) -> np.ndarray:
        lines = list(itertools.islice(self._fh, k))
        if len(lines) != k:
            raise _Fallback("fewer rows than counted")
        text = "".join(lines)
        ok = False
        if all(ln.strip() for ln in lines):
            try:
                arr = np.loadtxt(io.StringIO(text), delimiter=",", dtype=np.float64, ndmin=2,
                                 quotechar='"', comments=None)
                ok = arr.shape == (k, self.ncol) and bool(np.isfinite(arr).all())
            except ValueError:
                ok = False
        if not ok:
            if '"' in text:  # a quoted field may run on past this chunk: read_csv tells
                raise _Fallback("quotes")
            _locate_problem(self.path, text, self.ncol, self.header, self.pos + 2, whole=False)
            raise _Fallback("a problem the row scan does not name")
        self.t[self.pos:self.pos + k] = arr[:, 0]
        self.pos += k
        return arr

    def time_base(self) -> tuple[int, float] | None:
        """(start ns, rate Hz) as read_csv will find them, None if its start/rate checks fail
        (the whole file is then checked first: a time step error comes before them)."""
        try:
            return _start_and_rate(self.path, float(self.t[0]), self._t_last(), self.n,
                                   self.start_time_ns)
        except ImportDataError:
            return None

    def _t_last(self) -> float:
        if not self.scan.last_line.strip():
            raise _Fallback("last row")
        try:
            row = np.loadtxt(io.StringIO(self.scan.last_line), delimiter=",", dtype=np.float64,
                             ndmin=2, quotechar='"', comments=None)
        except ValueError:
            raise _Fallback("last row") from None
        if row.shape != (1, self.ncol):
            raise _Fallback("last row")
        return float(row[0, 0])

    def rows(self, a: int, b: int) -> np.ndarray:
        """SI rows ``[a, b)`` as the passage stores them (float32 of the float64 SI values
        read_csv makes), shape (n_sensors, b - a); sequential calls."""
        if self.first is not None and a == 0 and b == len(self.first):
            arr, self.first = self.first, None
        elif a == self.pos and self.first is None:
            arr = self._parse(b - a)
        else:
            raise _Fallback(f"rows {a}..{b} out of order")
        out = np.empty((len(self.cols), b - a), np.float32)
        si = np.empty(b - a)
        for i, (sensor, j) in enumerate(zip(self.station.sensors, self.cols)):
            with np.errstate(over="ignore"):  # an overflow is reported after the last row
                np.multiply(arr[:, j], sensor.to_si, out=si)
                out[i] = si
            if i not in self.over:
                over = np.flatnonzero(~(np.abs(si) <= MAX_SAMPLE_SI))
                if over.size:
                    self.over[i] = (a + int(over[0]), float(arr[over[0], j]))
        if b == self.n:
            self.finish()
        return out

    def finish(self) -> tuple[int, float]:
        """After the last row: the whole-file checks, in read_csv's order."""
        rest = self._fh.read(1 << 16)
        if rest.strip() or self.pos != self.n:
            raise _Fallback("more rows than counted")
        if self.n < 2:
            raise _Fallback("fewer than 2 rows")
        _check_steps(self.path, self.t)
        t0_ns, fs = _start_and_rate(self.path, float(self.t[0]), float(self.t[-1]), self.n,
                                    self.start_time_ns)
        if float(self.t[-1]) != self._t_last():
            raise _Fallback("last time")
        for i, sensor in enumerate(self.station.sensors):
            if i in self.over:
                row, value = self.over[i]
                _si_samples(self.path, np.array([value]), sensor, row)
        return t0_ns, fs

    def drain(self) -> None:
        """Parse and check the whole file without writing (it has an error to find)."""
        for a in range(self.pos, self.n, self.step):
            self._parse(min(self.n, a + self.step) - a)
        self.finish()


def import_csv(path: str | Path, station: Station, output: str | Path, *,
               start_time_ns: int | None = None, compression: str = "zstd") -> dict:
    """Import a CSV file of the contract into a passage file, streaming: the bytes of
    ``write_passage(read_csv(path, station), output)`` and read_csv's errors, in memory of
    one chunk of rows plus the time column (8 bytes a row).

    The file is read twice: once as bytes (line ends, UTF-8, long lines, first and last
    row), once parsed ``STREAM_ROWS`` rows at a time straight into the passage writer. A file
    the streaming pass cannot vouch for (classic Mac CR-only line ends, a parse problem the
    row scan does not name, a row count that differs) is imported by :func:`read_csv` in
    memory. Returns {"fs_hz", "n_samples", "duration_s", "start_time_ns"}.
    """
    # lazy: the chunked writer lives in railrec.formats, which imports this module's parser
    from railrec.formats import write_passage_chunks

    path, output = Path(path), Path(output)
    try:
        scan = _scan_bytes(path)
        if not scan.content:
            raise ImportDataError("empty file", path)
        if scan.cr_only or scan.n_rows < 2:
            raise _Fallback("line ends")
        blocks = max(1, STREAM_ROWS // 1000)  # SampleBlocks of 1000 samples (write_passage's)
        src = _CsvRows(path, station, scan, start_time_ns, 1000 * blocks)
        try:
            base = src.time_base()
            if base is None:
                src.drain()
                raise _Fallback("no error found")
            t0_ns, fs = base
            info = {"start_time_ns": t0_ns, "source": "imported", "imported_from": path.name}
            write_passage_chunks(output, station, info, fs, t0_ns, src.n, src.rows,
                                 compression=compression, block_samples=1000,
                                 chunk_blocks=blocks)
        finally:
            src.close()
        return {"fs_hz": fs, "n_samples": src.n, "duration_s": src.n / fs,
                "start_time_ns": t0_ns}
    except (_Fallback, UnicodeDecodeError):
        # lazy: the in-memory writer, for the files the streaming pass leaves to read_csv
        from railrec.mcapio import write_passage

        p = read_csv(path, station, start_time_ns=start_time_ns)
        write_passage(p, output, compression=compression)
        return {"fs_hz": p.fs, "n_samples": len(p.signals[0].samples),
                "duration_s": p.duration_s, "start_time_ns": p.start_time_ns}
