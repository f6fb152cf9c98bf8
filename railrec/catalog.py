"""Passage catalog: an embedded SQLite index of an archive's passages and estimates.

Why SQLite (and not DuckDB)
---------------------------
The catalog is a *row-oriented, incrementally updated* index: a re-index
touches only the files whose (size, mtime_ns) changed, i.e. a few row upserts
and deletes per file, in one transaction. SQLite is in the Python standard
library (no extra dependency, no native wheel to match), its file format is
stable for decades, it is readable from every language and tool (including
DuckDB itself: ``ATTACH 'catalog.sqlite' (TYPE sqlite)``), and it handles
many readers plus one writer safely. DuckDB shines at columnar scans over
hundreds of millions of rows; an archive catalog holds one row per passage
(10^5-10^7), where SQLite queries take milliseconds, and ``railrec catalog
export -o fleet.parquet`` hands the data to DuckDB/pandas/polars when a
columnar engine is wanted.

Tables
------
``passages`` — one row per passage file (``path`` is the absolute path):
    path, size, mtime_ns, station, source, start_time (ISO 8601 UTC),
    start_time_ns, duration_s, sensors (JSON list of ids), n_sensors,
    speed_mps, speed_source, direction, axle_count, axle_source,
    vehicle_count, total_mass_t, max_wheel_load_kN, flags (JSON list),
    analyzers (JSON {name: version}), error (why the file is unreadable, else NULL),
    indexed_ns, verdict (worst quality verdict over the analyzers: ok, degraded, uncertain,
    failed; NULL before the health stage), verdicts (JSON {analyzer: verdict} of the sections
    with a quality; ``query``/``export`` select by both with ``verdicts=``, railrec/verdicts.py).
    Headline values come from the installed analyzers' ``catalog_columns`` and
    ``catalog_values`` (railrec.analysis.CatalogColumn): per column the analyzer with the
    highest priority that has a value; ``speed_source``/``axle_source`` name it. A column
    an installed analyzer declares that is not listed here is added to the table (ALTER
    TABLE ... ADD COLUMN, after ``indexed_ns``) when the catalog is opened for writing; the
    rows indexed before are then marked stale (``mtime_ns`` -1) and read again by the next
    build of their files.
``estimates`` — scalar estimates of every analyzer version ever indexed:
    path, analyzer, version, config_digest, input_digest, created_ns, key, value,
    current (1 if the file holds this version now). Rows of older versions stay
    when a file is re-analyzed, so old and new versions can be compared with one
    query (see :data:`COMPARE_SQL` and docs/archives.md).
``meta`` — key/value: catalog schema version.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import os
import sqlite3
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence
import re
from urllib.parse import quote

from railrec.digest import config_digest  # one definition (railrec.digest); catalog.config_digest stays importable
from railrec.errors import RailrecError
from railrec.files import keep_identity_of, rewrite_target
from railrec.log import logger

CATALOG_VERSION = "1"

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS passages (
    path TEXT PRIMARY KEY,
    size INTEGER NOT NULL,
    mtime_ns INTEGER NOT NULL,
    station TEXT,
    source TEXT,
    start_time TEXT,
    start_time_ns INTEGER,
    duration_s REAL,
    sensors TEXT,
    n_sensors INTEGER,
    speed_mps REAL,
    speed_source TEXT,
    direction INTEGER,
    axle_count INTEGER,
    axle_source TEXT,
    vehicle_count INTEGER,
    total_mass_t REAL,
    max_wheel_load_kN REAL,
    flags TEXT,
    analyzers TEXT,
    error TEXT,
    indexed_ns INTEGER,
    verdict TEXT,
    verdicts TEXT
);
CREATE INDEX IF NOT EXISTS passages_start ON passages (start_time_ns);
CREATE INDEX IF NOT EXISTS passages_station ON passages (station);
CREATE TABLE IF NOT EXISTS estimates (
    path TEXT NOT NULL,
    analyzer TEXT NOT NULL,
    version TEXT NOT NULL,
    config_digest TEXT NOT NULL,
    input_digest TEXT,
    created_ns INTEGER,
    key TEXT NOT NULL,
    value REAL,
    current INTEGER NOT NULL DEFAULT 1,
    PRIMARY KEY (path, analyzer, version, config_digest, key)
);
CREATE INDEX IF NOT EXISTS estimates_cmp ON estimates (analyzer, key, version);
"""

PASSAGE_COLUMNS: tuple[str, ...] = (
    "path", "size", "mtime_ns", "station", "source", "start_time", "start_time_ns",
    "duration_s", "sensors", "n_sensors", "speed_mps", "speed_source", "direction",
    "axle_count", "axle_source", "vehicle_count", "total_mass_t", "max_wheel_load_kN",
    "flags", "analyzers", "error", "indexed_ns", "verdict", "verdicts")

#: Old vs new value of one estimate per passage (parameters :analyzer, :key, :old, :new).
COMPARE_SQL = """
SELECT o.path, o.value AS old_value, n.value AS new_value, n.value - o.value AS diff
FROM estimates AS o JOIN estimates AS n ON n.path = o.path AND n.analyzer = o.analyzer
     AND n.key = o.key
WHERE o.analyzer = :analyzer AND o.key = :key AND o.version = :old AND n.version = :new
ORDER BY abs(n.value - o.value) DESC
"""


class CatalogError(RailrecError):
    """Catalog problem: missing/invalid catalog file, bad SQL, unsupported export format."""


@dataclass
class BuildReport:
    """What :func:`build` did.

    Parameters
    ----------
    catalog : str — catalog file
    files : int — passage files found
    indexed : int — files (re-)read because they were new or changed
    unchanged : int — files skipped because (size, mtime_ns) matched
    removed : int — catalog rows of files that no longer exist, deleted
    errors : int — files that could not be read (row kept with ``error`` set)
    seconds : float — wall-clock time in s
    """

    catalog: str
    files: int = 0
    indexed: int = 0
    unchanged: int = 0
    removed: int = 0
    errors: int = 0
    seconds: float = 0.0
    error_paths: list[tuple[str, str]] = field(default_factory=list)

    @property
    def rate(self) -> float:
        """Files per second."""
        return self.files / self.seconds if self.seconds > 0 else float("inf")


# ================================================================ extraction
def _num(v: Any) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def _summary(passage: Any, name: str) -> dict[str, Any]:
    s = passage.estimates.get(name, {}).get("summary")
    return s if isinstance(s, dict) else {}


def _max_wheel_load(summary: Mapping[str, Any]) -> float | None:
    loads = summary.get("wheel_loads_kN")
    vals: list[float] = []
    if isinstance(loads, Mapping):
        for side in loads.values():
            if isinstance(side, (list, tuple)):
                vals.extend(x for x in (_num(v) for v in side) if x is not None)
    return max(vals) if vals else None


def _flags(passage: Any) -> list[str]:
    out: set[str] = set()
    for name, est in passage.estimates.items():
        s = est.get("summary") if isinstance(est, Mapping) else None
        if isinstance(s, Mapping):
            f = s.get("flags")
            if isinstance(f, str):
                out.add(f)
            elif isinstance(f, (list, tuple)):
                out.update(str(x) for x in f)
            elif isinstance(f, Mapping):
                out.update(str(k) for k, v in f.items() if v)
    return sorted(out)


def _scalars(summary: Mapping[str, Any]) -> dict[str, float]:
    """Numeric top-level values of an analyzer summary, plus derived counts."""
    out = {k: v for k, v in ((k, _num(v)) for k, v in summary.items()) if v is not None}
    vehicles = summary.get("vehicles")
    if isinstance(vehicles, list):
        out["vehicle_count"] = float(len(vehicles))
    mw = _max_wheel_load(summary)
    if mw is not None:
        out["max_wheel_load_kN"] = mw
    return out


#: SQLite types a plugin column may have
_COLUMN_TYPES = ("REAL", "INTEGER", "TEXT")


def _typed(v: Any, sql_type: str) -> Any:
    """A headline value as its column's type (None when it is not one)."""
    if sql_type == "TEXT":
        return None if v is None else str(v)
    if _num(v) is None:
        return None
    return int(v) if sql_type == "INTEGER" else _num(v)


def plugin_columns() -> dict[str, str]:
    """Headline columns the installed analyzers declare that the core table does not have:
    {column: SQLite type}, source columns included (TEXT), in analyzer then declaration
    order."""
    # lazy: start-up (railrec.plugins, railrec.analysis)
    from railrec.plugins import classes

    out: dict[str, str] = {}
    for name, cls in classes().items():
        for col, spec in (cls.catalog_columns or {}).items():
            for c, t in ((col, spec.type), (spec.source_column, "TEXT")):
                if c is None or c in PASSAGE_COLUMNS or c in out:
                    continue
                if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,62}", c) or t not in _COLUMN_TYPES:
                    raise CatalogError(f"analyzer {name!r} declares catalog column {c!r} of "
                                       f"type {t!r} (want an identifier and one of "
                                       f"{', '.join(_COLUMN_TYPES)})")
                out[c] = t
    return out


def _headline_types() -> dict[str, str]:
    # lazy: start-up (railrec.plugins, railrec.analysis)
    from railrec.plugins import catalog_columns

    return {col: entries[0][1].type for col, entries in catalog_columns().items()}


def passage_row(passage: Any, path: str, size: int, mtime_ns: int) -> dict[str, Any]:
    """The ``passages`` row of a passage read without its signals (headline estimates from
    the installed analyzers' ``catalog_columns``; see :func:`railrec.plugins.headline`)."""
    # lazy: start-up (railrec.plugins, railrec.analysis)
    from railrec.plugins import catalog_columns, headline

    summaries = {name: _summary(passage, name) for name in passage.estimates}
    values = headline(summaries)
    types = _headline_types()
    start_ns = int(passage.info.get("start_time_ns", 0))
    info_start = passage.info.get("start_time")
    start_iso = info_start if isinstance(info_start, str) else \
        datetime.fromtimestamp(start_ns / 1e9, tz=timezone.utc).isoformat()
    duration = passage.info.get("duration_s")
    if duration is None and passage.signals:
        duration = passage.duration_s
    sensors = [s.id for s in passage.station.sensors]
    versions = {n: str(p.get("version", "")) for n, p in sorted(passage.provenance.items())}
    for n in passage.estimates:
        versions.setdefault(n, "")
    row = {
        "path": path, "size": size, "mtime_ns": mtime_ns, "station": passage.station.name,
        "source": passage.info.get("source"), "start_time": start_iso, "start_time_ns": start_ns,
        "duration_s": _num(duration), "sensors": json.dumps(sensors), "n_sensors": len(sensors),
        "flags": json.dumps(_flags(passage)), "analyzers": json.dumps(versions, sort_keys=True),
        "error": None, "indexed_ns": time.time_ns(),
        "verdict": _verdict(passage),
        "verdicts": _verdicts(passage),
    }
    for col in PASSAGE_COLUMNS:
        row.setdefault(col, None)
    for col, entries in catalog_columns().items():
        v, src = values.get(col, (None, None))
        row[col] = _typed(v, types[col])
        for _, spec in entries:
            if spec.source_column:
                row[spec.source_column] = src if row[col] is not None else None
    return {c: row[c] for c in (*PASSAGE_COLUMNS, *(k for k in row if k not in PASSAGE_COLUMNS))}


def _verdict(passage: Any) -> str | None:
    """Worst quality verdict over the passage's analyzers (SPEC "Signal quality")."""
    # lazy: start-up (numpy)
    from railrec.health import verdict_of

    return verdict_of({n: e.get("summary") for n, e in passage.estimates.items()
                       if isinstance(e, Mapping)})


def _verdicts(passage: Any) -> str:
    """JSON {analyzer: verdict} of the passage's sections with a quality verdict."""
    # lazy: start-up (numpy)
    from railrec.verdicts import passage_verdicts

    return json.dumps(passage_verdicts(passage), sort_keys=True)


def estimate_rows(passage: Any, path: str) -> list[tuple[Any, ...]]:
    """``estimates`` rows (path, analyzer, version, config_digest, input_digest, created_ns,
    key, value) for every scalar in every analyzer summary."""
    rows = []
    for name in sorted(passage.estimates):
        prov = passage.provenance.get(name, {})
        version = str(prov.get("version", ""))
        cdig = config_digest(prov.get("config", {}))
        created = prov.get("created_ns")
        try:
            created = int(created) if created is not None else None
        except (TypeError, ValueError):
            created = None
        for key, value in sorted(_scalars(_summary(passage, name)).items()):
            rows.append((path, name, version, cdig, prov.get("input_digest"), created, key,
                         value))
    return rows


# ==================================================================== build
#: read-only introspection pragmas a query may use (their argument is a table or index name)
READ_PRAGMAS = frozenset({"table_info", "table_xinfo", "table_list", "index_list", "index_info",
                          "index_xinfo", "foreign_key_list", "database_list", "collation_list",
                          "function_list", "pragma_list"})
_READ_ACTIONS = frozenset({sqlite3.SQLITE_SELECT, sqlite3.SQLITE_READ, sqlite3.SQLITE_FUNCTION,
                           getattr(sqlite3, "SQLITE_RECURSIVE", 33)})


def _read_only_authorizer(action: int, arg1: str | None, arg2: str | None, db: str | None,
                          trigger: str | None) -> int:
    """SQLite authorizer of ``catalog query``: reads only (no ATTACH, VACUUM INTO, PRAGMA
    writes, CREATE, temp tables, transactions)."""
    if action in _READ_ACTIONS:
        return sqlite3.SQLITE_OK
    if action == sqlite3.SQLITE_PRAGMA and (arg1 or "").lower() in READ_PRAGMAS:
        return sqlite3.SQLITE_OK
    return sqlite3.SQLITE_DENY


def _uri_path(path: Path) -> str:
    return quote(str(path.resolve()), safe="/")


def _refuse_symlink(catalog: Path) -> None:
    # lazy: start-up (railrec.safety)
    from railrec.safety import refuse_symlinked_db

    try:
        refuse_symlinked_db(catalog, "catalog")
    except RailrecError as err:
        raise CatalogError(err.message, err.path) from None


def connect(catalog: str | Path, *, readonly: bool = False) -> sqlite3.Connection:
    """Open (and for writing, create/upgrade) a catalog database."""
    catalog = Path(catalog)
    if readonly:
        if not catalog.is_file():
            raise CatalogError("no such catalog", catalog)
        try:
            con = sqlite3.connect(f"file:{_uri_path(catalog)}?mode=ro", uri=True)
            con.execute("SELECT 1 FROM passages LIMIT 1")
        except sqlite3.DatabaseError as err:
            raise CatalogError(f"not a railrec catalog: {err}", catalog) from None
        con.set_authorizer(_read_only_authorizer)
        return con
    if catalog.parent and not catalog.parent.exists():
        raise CatalogError("directory of the catalog does not exist", catalog.parent)
    _refuse_symlink(catalog)
    existed = os.path.lexists(catalog)
    con = None
    try:
        con = sqlite3.connect(catalog)
        _refuse_symlink(catalog)  # swapped in while SQLite opened it
        con.executescript(SCHEMA)
        have = {r[1] for r in con.execute("PRAGMA table_info(passages)")}
        added = [c for c in plugin_columns() if c not in have]
        for col in added:  # a new plugin's columns (a catalog from before opens the same way)
            con.execute(f'ALTER TABLE passages ADD COLUMN "{col}" {plugin_columns()[col]}')
        if added and have:  # rows indexed before lack them: stale, the next build of their
            con.execute("UPDATE passages SET mtime_ns = -1")  # files reads them again
        if "verdict" not in {r[1] for r in con.execute("PRAGMA table_info(passages)")}:
            con.execute("ALTER TABLE passages ADD COLUMN verdict TEXT")  # catalogs before it
        if "verdicts" not in {r[1] for r in con.execute("PRAGMA table_info(passages)")}:
            con.execute("ALTER TABLE passages ADD COLUMN verdicts TEXT")  # catalogs before it:
            con.execute("UPDATE passages SET mtime_ns = -1")  # the next build fills it in
        con.execute("INSERT OR REPLACE INTO meta VALUES ('catalog_version', ?)",
                    (CATALOG_VERSION,))
        con.commit()
    except sqlite3.DatabaseError as err:
        if con is not None:
            con.close()
        raise _write_error(err, catalog, created=not existed) from None
    return con


#: SQLite result codes of a catalog that cannot be written (not: is not a catalog)
_WRITE_ERRORS = {getattr(sqlite3, n) for n in ("SQLITE_FULL", "SQLITE_CANTOPEN", "SQLITE_READONLY",
                                                "SQLITE_IOERR", "SQLITE_PERM", "SQLITE_BUSY",
                                                "SQLITE_LOCKED") if hasattr(sqlite3, n)}


def _write_error(err: sqlite3.DatabaseError, catalog: Path, *, created: bool) -> CatalogError:
    """The one-line error of a failed catalog write; removes a catalog this call created.

    A full disk says so (not "not a railrec catalog") and leaves no empty catalog behind.
    """
    code = getattr(err, "sqlite_errorcode", None)
    if created:
        for suffix in ("", "-journal", "-wal", "-shm"):
            try:
                os.unlink(f"{catalog}{suffix}")
            except OSError:
                pass
    left = "nothing was written" if created else "the catalog keeps its last committed state"
    if code == getattr(sqlite3, "SQLITE_FULL", -1) or "disk is full" in str(err):
        return CatalogError(f"cannot write the catalog: the disk is full; {left}", catalog)
    if code in _WRITE_ERRORS:
        return CatalogError(f"cannot write the catalog: {err}; {left}", catalog)
    return CatalogError(f"not a railrec catalog: {err}", catalog)


def _stat_files(roots: Iterable[str | Path]) -> dict[str, tuple[int, int]]:
    # lazy: start-up (concurrent.futures)
    from railrec.batch import iter_passage_files

    out: dict[str, tuple[int, int]] = {}
    for root in roots:
        for p in iter_passage_files(root):
            try:
                st = os.stat(p)
            except OSError:
                continue
            out[p] = (st.st_size, st.st_mtime_ns)
    return out


def build(archive: str | Path | Sequence[str | Path], catalog: str | Path, *,
          full: bool = False, prune: bool = True, commit_every: int = 500,
          on_file: Any = None) -> BuildReport:
    """Index (incrementally) every passage file of an archive into a catalog.

    Parameters
    ----------
    archive : str or Path or list — archive directory (recursive), file, or several
    catalog : str or Path — SQLite catalog file (created if missing)
    full : bool — re-read every file even if (size, mtime_ns) is unchanged
    prune : bool — delete rows of files under ``archive`` that no longer exist
    commit_every : int — files per transaction (progress survives an interruption)
    on_file : callable, optional — called with (path, status) for each file read

    Returns
    -------
    BuildReport — counts and time
    """
    # lazy: start-up (mcap.records, numpy)
    from railrec.mcapio import read_passage

    t0 = time.perf_counter()
    roots = [archive] if isinstance(archive, (str, Path)) else list(archive)
    report = BuildReport(catalog=str(catalog))
    files = _stat_files(roots)
    report.files = len(files)
    created = not os.path.lexists(catalog)
    con = connect(catalog)
    try:
        known = {p: (s, m) for p, s, m in con.execute("SELECT path, size, mtime_ns FROM passages")}
        todo = [p for p, sm in files.items() if full or known.get(p) != sm]
        report.unchanged = report.files - len(todo)
        if prune:
            prefixes = [os.path.abspath(os.fspath(r)) for r in roots]
            gone = [p for p in known if p not in files and any(
                p == pre or p.startswith(pre.rstrip(os.sep) + os.sep) for pre in prefixes)]
            if gone:
                con.executemany("DELETE FROM passages WHERE path = ?", [(p,) for p in gone])
                con.executemany("UPDATE estimates SET current = 0 WHERE path = ?",
                                [(p,) for p in gone])
                report.removed = len(gone)
        all_cols = (*PASSAGE_COLUMNS, *plugin_columns())
        cols = ", ".join(f'"{c}"' for c in all_cols)
        marks = ", ".join("?" for _ in all_cols)
        for i, p in enumerate(todo):
            size, mtime = files[p]
            try:
                passage = read_passage(p, signals=False, estimates=True)
                row = passage_row(passage, p, size, mtime)
                est = estimate_rows(passage, p)
                status = "indexed"
            except RailrecError as err:
                row = {c: None for c in all_cols}
                row.update(path=p, size=size, mtime_ns=mtime, error=str(err),
                           indexed_ns=time.time_ns())
                est = []
                report.errors += 1
                report.error_paths.append((p, str(err)))
                status = "error"
            except Exception as err:  # noqa: BLE001 - one odd file must not stop the index
                row = {c: None for c in all_cols}
                row.update(path=p, size=size, mtime_ns=mtime,
                           error=f"{p}: {type(err).__name__}: {err}", indexed_ns=time.time_ns())
                est = []
                report.errors += 1
                report.error_paths.append((p, row["error"]))
                status = "error"
            con.execute(f"INSERT OR REPLACE INTO passages ({cols}) VALUES ({marks})",
                        [row.get(c) for c in all_cols])
            con.execute("UPDATE estimates SET current = 0 WHERE path = ?", (p,))
            con.executemany(
                "INSERT OR REPLACE INTO estimates (path, analyzer, version, config_digest, "
                "input_digest, created_ns, key, value, current) VALUES (?, ?, ?, ?, ?, ?, ?, ?, 1)",
                est)
            report.indexed += 1
            if on_file is not None:
                on_file(p, status)
            if (i + 1) % commit_every == 0:
                con.commit()
        con.commit()
    except sqlite3.DatabaseError as err:  # full disk, I/O error: say so, leave no empty catalog
        with contextlib.suppress(sqlite3.Error):
            con.rollback()
        con.close()
        raise _write_error(err, Path(catalog), created=created) from None
    finally:
        con.close()
    report.seconds = time.perf_counter() - t0
    logger.info("catalog %s: %d files, %d indexed, %d unchanged, %d removed, %d errors "
                "in %.2f s", catalog, report.files, report.indexed, report.unchanged,
                report.removed, report.errors, report.seconds)
    return report


# ============================================================ query/export
def query(catalog: str | Path, sql: str,
          params: Sequence[Any] | Mapping[str, Any] = (), *,
          verdicts: Any = None) -> tuple[list[str], list[tuple]]:
    """Run a read-only SQL query on a catalog.

    With ``verdicts`` (a :class:`railrec.verdicts.VerdictSelection`) only the result rows whose
    ``path`` is a passage whose verdicts match are kept (the query's result needs a ``path``
    column); the same rule as ``railrec batch --verdict``, from the ``verdict`` and
    ``verdicts`` columns.

    Returns
    -------
    (columns, rows) — column names and result rows

    Raises
    ------
    CatalogError — missing catalog or an SQL error (message from SQLite)
    """
    con = connect(catalog, readonly=True)
    try:
        if verdicts is not None:
            sql = _select_by_verdict(con, sql, params, verdicts, catalog)
        cur = con.execute(sql, params)
        cols = [d[0] for d in cur.description] if cur.description else []
        rows = cur.fetchall()
    except sqlite3.Error as err:
        if "not authorized" in str(err) or "authorization denied" in str(err):
            raise CatalogError("SQL error: query refused: catalog queries are read-only "
                               "(SELECT and read-only PRAGMAs such as table_info; no ATTACH, "
                               "VACUUM, CREATE, INSERT, UPDATE, DELETE or PRAGMA writes)",
                               catalog) from None
        raise CatalogError(f"SQL error: {err}", catalog) from None
    finally:
        con.close()
    return cols, rows


def _select_by_verdict(con: sqlite3.Connection, sql: str,
                       params: Sequence[Any] | Mapping[str, Any], verdicts: Any,
                       catalog: str | Path) -> str:
    """``sql`` wrapped to keep the rows of the passages whose verdicts match (a Python
    function ``railrec_selected(path)`` registered on this connection)."""
    have = {r[1] for r in con.execute("PRAGMA table_info(passages)")}
    if "verdict" not in have:
        raise CatalogError("--verdict: this catalog has no verdict column (built by an older "
                           "railrec: run `railrec catalog build` again)", catalog)
    per = "verdicts" if "verdicts" in have else "NULL"
    selected = set()
    for path, worst, per_json in con.execute(f"SELECT path, verdict, {per} FROM passages"):
        try:
            per_analyzer = json.loads(per_json) if per_json else {}
        except ValueError:
            per_analyzer = {}
        if not isinstance(per_analyzer, dict):
            per_analyzer = {}
        if verdicts.matches(per_analyzer, worst):
            selected.add(path)
    con.create_function("railrec_selected", 1, lambda p: p in selected, deterministic=True)
    inner = sql.strip().rstrip(";").strip()
    try:
        con.execute(f"SELECT path FROM ({inner}) LIMIT 0", params)
    except sqlite3.Error as err:
        if "no such column" in str(err) and "path" in str(err):
            raise CatalogError("--verdict: the query's result has no path column (select "
                               "passages.path, or leave the SQL out)", catalog) from None
        raise CatalogError(f"SQL error: {err}", catalog) from None
    return f"SELECT * FROM ({inner}) WHERE railrec_selected(path)"


def compare(catalog: str | Path, analyzer: str, key: str, old: str,
            new: str) -> tuple[list[str], list[tuple]]:
    """Old vs new value of ``analyzer``'s estimate ``key`` per passage (:data:`COMPARE_SQL`)."""
    return query(catalog, COMPARE_SQL, {"analyzer": analyzer, "key": key, "old": old,
                                        "new": new})


EXPORT_FORMATS = (".parquet", ".csv")


def export(catalog: str | Path, out: str | Path, *, table: str = "passages",
           sql: str | None = None, verdicts: Any = None) -> int:
    """Export a table (or a query result) of a catalog to Parquet or CSV (by file suffix).

    Parameters
    ----------
    catalog : str or Path — catalog file
    out : str or Path — ``*.parquet`` (pyarrow) or ``*.csv``; written atomically
    table : str — table to export (``passages`` or ``estimates``) when ``sql`` is None
    sql : str or None — a query whose result is exported instead
    verdicts : VerdictSelection or None — only the rows of matching passages (:func:`query`)

    Returns
    -------
    int — number of rows written
    """
    # lazy: start-up (railrec.safety)
    from railrec.safety import csv_cell

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in EXPORT_FORMATS:
        raise CatalogError(f"unsupported export format {out.suffix!r} (use "
                           f"{' or '.join(EXPORT_FORMATS)})", out)
    if sql is None:
        if table not in ("passages", "estimates"):
            raise CatalogError(f"table={table!r} must be 'passages' or 'estimates'", catalog)
        sql = f"SELECT * FROM {table} ORDER BY path"
    cols, rows = query(catalog, sql, verdicts=verdicts)
    if not out.parent.is_dir():
        raise CatalogError("output directory does not exist", out.parent)
    out, old = rewrite_target(out, CatalogError)  # a symlink's target; refuses read-only
    tmp = out.with_name(f".railrec-tmp-{out.name}.{os.getpid()}.{time.monotonic_ns()}")
    try:
        if suffix == ".csv":
            with open(tmp, "w", newline="", encoding="utf-8") as f:
                w = csv.writer(f)
                w.writerow([csv_cell(c) for c in cols])
                w.writerows([csv_cell(v) for v in r] for r in rows)
                f.flush()
                os.fsync(f.fileno())
        else:
            # lazy: start-up (pyarrow)
            import pyarrow as pa
            import pyarrow.parquet as pq

            data = {c: [r[i] for r in rows] for i, c in enumerate(cols)}
            tbl = pa.table(data) if rows else pa.table({c: pa.array([], pa.null())
                                                        for c in cols})
            pq.write_table(tbl, tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        keep_identity_of(tmp, old)  # the mode (and owner/group) of the file it replaces
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return len(rows)


__all__ = ["BuildReport", "COMPARE_SQL", "CatalogError", "PASSAGE_COLUMNS", "build", "compare",
           "connect", "estimate_rows", "export", "passage_row", "query"]
