"""CSV files in the import contract (SPEC.md "CSV import"), read in row chunks.

First column ``time_s`` (seconds since the epoch unless a start time is
given), then one column per channel. The file is read sequentially, one chunk
of rows at a time (numpy's ``loadtxt``); a problem is located to its line and
column with the messages of :mod:`railrec.csvimport`.
"""

from __future__ import annotations

import csv
import io
import itertools
from pathlib import Path

import numpy as np

from railrec.csvimport import NUMBER as _NUMBER
from railrec.formats.base import ChannelInfo, FormatReader

TIME_COLUMN = "time_s"
_SCAN = 1 << 24


class CsvReader(FormatReader):
    format = "csv"

    def __init__(self, path: str | Path):
        super().__init__(path)
        try:
            self._fh = open(self.path, "r", encoding="utf-8-sig", newline="")
            first = self._fh.readline()
        except FileNotFoundError:
            raise self.error("CSV file not found") from None
        except UnicodeDecodeError as err:
            raise self.error(f"not UTF-8 text: {err}") from None
        except OSError as err:
            raise self.error(f"cannot read: {err.strerror}") from None
        header = [h.strip() for h in next(csv.reader([first]))] if first.strip() else []
        if not header:
            raise self.error("empty file")
        if header[0] != TIME_COLUMN:
            raise self.error(f"line 1: first column must be 'time_s', got {header[0]!r}")
        cols = header[1:]
        dup = sorted({c for c in cols if cols.count(c) > 1})
        if dup:
            raise self.error(f"line 1: duplicate column {dup[0]!r}")
        self.header = header
        self._col = {c: j for j, c in enumerate(header)}
        self._data_start = self._fh.tell()
        self.n_rows = self._count_rows()
        if self.n_rows < 2:
            raise self.error(f"needs at least 2 data rows, got {self.n_rows}")
        self._pos = 0          # next row the file handle is at
        self._cache = (0, 0, np.empty((0, len(header))))

    def _count_rows(self) -> int:
        """Data rows = newlines before the trailing run of line ends (as read_csv counts)."""
        newlines = 0
        tail = b""
        with open(self.path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(0)
            head = f.readline()  # the header line and its newline
            while True:
                b = f.read(_SCAN)
                if not b:
                    break
                newlines += b.count(b"\n")
                tail = (tail + b)[-4096:]
        stripped = tail.rstrip(b"\r\n")
        trailing = tail[len(stripped):].count(b"\n")
        if size == len(head) or not (tail.strip(b"\r\n")):
            return 0
        return newlines - trailing + 1

    def names(self) -> list[str]:
        return self.header[1:]

    def info(self, name: str) -> ChannelInfo:
        if name not in self._col or name == TIME_COLUMN:
            raise KeyError(name)
        return ChannelInfo(name, self.n_rows, None, time_key=TIME_COLUMN)

    def _rows(self, start: int, stop: int) -> np.ndarray:
        c0, c1, arr = self._cache
        if c0 <= start and stop <= c1:
            return arr[start - c0:stop - c0]
        if start != self._pos:
            self._fh.seek(self._data_start)
            for _ in itertools.islice(self._fh, start):
                pass
            self._pos = start
        lines = list(itertools.islice(self._fh, stop - start))
        self._pos += len(lines)
        arr = self._parse(lines, start)
        if arr.shape[0] != stop - start:
            raise self.error(f"needs at least {stop} data rows, got {start + arr.shape[0]}")
        self._cache = (start, stop, arr)
        return arr

    def _parse(self, lines: list[str], first_row: int) -> np.ndarray:
        ncol = len(self.header)
        text = "".join(lines)
        if any(not ln.strip() for ln in lines):
            self._locate(lines, first_row)
        try:
            arr = np.loadtxt(io.StringIO(text), delimiter=",", dtype=np.float64, ndmin=2,
                             quotechar='"', comments=None)
            ok = arr.shape == (len(lines), ncol) and bool(np.isfinite(arr).all())
        except ValueError:
            ok = False
        if not ok:
            self._locate(lines, first_row)
            raise self.error("invalid CSV data")  # pragma: no cover - _locate raises
        return arr

    def _locate(self, lines: list[str], first_row: int) -> None:
        ncol = len(self.header)
        for k, row in enumerate(csv.reader(lines)):
            lineno = first_row + k + 2
            if not row or (len(row) == 1 and not row[0].strip()):
                if first_row + k < self.n_rows:
                    raise self.error(f"line {lineno}: empty row")
                continue
            if len(row) != ncol:
                raise self.error(f"line {lineno}: expected {ncol} cells, got {len(row)}")
            for j, cell in enumerate(row):
                c = cell.strip()
                if not c:
                    raise self.error(f"line {lineno}, column {self.header[j]!r}: empty cell")
                if not _NUMBER.match(c) or not np.isfinite(float(c)):
                    if c.lower().lstrip("+-") in ("nan", "inf", "infinity") or _NUMBER.match(c):
                        raise self.error(f"line {lineno}, column {self.header[j]!r}: {c!r} is not "
                                         "a finite number")
                    raise self.error(f"line {lineno}, column {self.header[j]!r}: not a number: "
                                     f"{c!r}")

    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        return self._rows(start, stop)[:, self._col[name]]

    def read_times(self, key: str, start: int, stop: int) -> np.ndarray:
        return self._rows(start, stop)[:, 0]

    def time_bounds(self, key: str, n: int) -> tuple[float, float]:
        first = float(self._rows(0, 1)[0, 0])
        with open(self.path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 65536))
            tail = f.read().rstrip(b"\r\n")
        line = tail.rsplit(b"\n", 1)[-1].decode("utf-8", "replace")
        cell = line.split(",", 1)[0].strip().strip('"')
        if not _NUMBER.match(cell) or not np.isfinite(float(cell)):
            raise self.error(f"line {self.n_rows + 1}, column 'time_s': not a number: {cell!r}")
        return first, float(cell)

    def close(self) -> None:
        self._fh.close()
