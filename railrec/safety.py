"""Guards against hostile or careless data: symlinked databases, control characters on a
terminal, formula cells in CSV, names that would become paths.

Threat model and tests: ``docs/security.md``.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Any

from railrec.errors import RailrecError

#: files SQLite opens next to a database (rollback journal, write-ahead log, shared memory)
SQLITE_SIDE_FILES = ("", "-journal", "-wal", "-shm")


def refuse_symlinked_db(path: str | Path, what: str = "database") -> None:
    """Raise :class:`RailrecError` if ``path`` or one of SQLite's side files is a symlink
    or not a regular file.

    SQLite follows symbolic links when it opens (or creates) a database and its journal, so a
    link planted in a shared directory would make us write into the link's target. Called
    before and after opening; a missing file is fine (SQLite creates a regular file).
    """
    for suffix in SQLITE_SIDE_FILES:
        p = f"{os.fspath(path)}{suffix}"
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            continue
        except OSError as err:
            raise RailrecError(f"cannot check {what}: {err.strerror}", p) from None
        if stat.S_ISLNK(st.st_mode):
            raise RailrecError(f"{what} is a symbolic link; refusing to open it (remove the "
                               "link or give the real path)", p)
        if not stat.S_ISREG(st.st_mode):
            raise RailrecError(f"{what} is not a regular file", p)


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")


def printable(text: Any) -> str:
    """``text`` with control characters escaped (``\\x1b``, ``\\n``, ``\\u202e``) so that it
    cannot move the cursor, recolour or retitle a terminal, or fake a line of output."""
    s = str(text)
    if not _CONTROL.search(s):
        return s
    return _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), s)


_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
_NUMBER = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")


def csv_cell(value: Any) -> Any:
    """A CSV cell that a spreadsheet will not run as a formula (OWASP "CSV injection").

    Text starting with ``= + - @``, a tab or a carriage return gets a leading ``'``; numbers
    (Python numbers, and text that is a plain decimal number such as ``-1.5``) are unchanged.
    """
    if not isinstance(value, str) or not value.startswith(_FORMULA_START):
        return value
    if _NUMBER.fullmatch(value):
        return value
    return "'" + value


def check_jobs(jobs: int, option: str = "--jobs") -> int:
    """``jobs`` if it is a worker count ≥ 1, else a one-line :class:`RailrecError`."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise RailrecError(f"{option}={jobs!r} must be an integer >= 1 (number of worker "
                           "processes)")
    return jobs


__all__ = ["SQLITE_SIDE_FILES", "check_jobs", "csv_cell", "printable", "refuse_symlinked_db"]
