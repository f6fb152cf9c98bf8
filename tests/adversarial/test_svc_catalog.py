"""Adversarial tests of ``catalog query``/``export``: read-only queries, strict JSON,
spreadsheet-safe CSV, no symlinked catalog (docs/security.md)."""

from __future__ import annotations

import csv
import json
import os
import sqlite3
from pathlib import Path

import pytest

import railrec
from railrec.catalog import CatalogError, build, export, query
from railrec.safety import csv_cell
from tests.conftest import run_cli
from tests.synthetic import synthetic_passage


@pytest.fixture
def catalog(tmp_path: Path) -> Path:
    root = tmp_path / "archive"
    root.mkdir()
    railrec.write(synthetic_passage(speed=20.0, sleepers=(64, 65)), root / "p0.mcap")
    cat = tmp_path / "cat.sqlite"
    build(root, cat)
    return cat


def _listing(d: Path) -> list[str]:
    return sorted(os.listdir(d))


@pytest.mark.parametrize("sql", [
    "VACUUM INTO '{d}/copy.db'",
    "ATTACH '{d}/new.db' AS x",
    "ATTACH 'file:{d}/new2.db?mode=rwc' AS x",
    "PRAGMA user_version = 7",
    "PRAGMA journal_mode = DELETE",
    "CREATE TEMP TABLE t (a)",
    "CREATE TABLE t (a)",
    "INSERT INTO passages (path, size, mtime_ns) VALUES ('x', 1, 1)",
    "DELETE FROM passages",
    "UPDATE passages SET station = 'x'",
    "DROP TABLE passages",
    "BEGIN",
])
def test_query_refuses_writes(catalog: Path, sql: str) -> None:
    d = catalog.parent
    before = _listing(d)
    digest = catalog.read_bytes()
    res = run_cli("catalog", "query", catalog, sql.format(d=d))
    assert res.returncode != 0
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "read-only" in err[0] and str(catalog) in err[0], res.stderr
    assert "Traceback" not in res.stderr
    assert _listing(d) == before
    assert catalog.read_bytes() == digest
    with pytest.raises(CatalogError, match="read-only"):
        query(catalog, sql.format(d=d))


def test_query_still_reads(catalog: Path) -> None:
    cols, rows = query(catalog, "SELECT count(*) AS n FROM passages")
    assert (cols, rows) == (["n"], [(1,)])
    cols, rows = query(catalog, "PRAGMA table_info(passages)")
    assert "path" in [r[1] for r in rows]
    cols, rows = query(catalog, "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 "
                                "FROM c WHERE x < 3) SELECT sum(x) FROM c")
    assert rows == [(6,)]


def test_query_json_is_strict(catalog: Path) -> None:
    res = run_cli("catalog", "query", catalog,
                  "SELECT 1e999 AS big, -1e999 AS small, X'00ff' AS blob, 1.5 AS x, 'a' AS s",
                  "--json")
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    rows = json.loads(res.stdout, parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert rows == [{"big": None, "small": None, "blob": "00ff", "x": 1.5, "s": "a"}]
    res = run_cli("catalog", "query", catalog, "SELECT X'00ff' AS blob, 1e999 AS big")
    assert res.returncode == 0 and "00ff" in res.stdout and "Traceback" not in res.stderr


def test_catalog_build_refuses_symlink(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    root.mkdir()
    railrec.write(synthetic_passage(speed=20.0, sleepers=(64, 65)), root / "p0.mcap")
    victim = tmp_path / "victim.db"
    con = sqlite3.connect(victim)
    con.execute("CREATE TABLE precious (x)")
    con.commit()
    con.close()
    before = victim.read_bytes()
    link = tmp_path / "cat.sqlite"
    link.symlink_to(victim)
    res = run_cli("catalog", "build", root, "-o", link)
    assert res.returncode != 0 and "symbolic link" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert victim.read_bytes() == before
    # a planted journal link is refused too (SQLite would write the journal through it)
    link.unlink()
    (tmp_path / "cat.sqlite-journal").symlink_to(victim)
    with pytest.raises(CatalogError, match="symbolic link"):
        build(root, link)
    assert victim.read_bytes() == before


@pytest.mark.parametrize("value, expected", [
    ("=HYPERLINK(\"http://x\")", "'=HYPERLINK(\"http://x\")"),
    ("+cmd|' /C calc'!A0", "'+cmd|' /C calc'!A0"),
    ("-2+3", "'-2+3"),
    ("@SUM(A1)", "'@SUM(A1)"),
    ("\tx", "'\tx"),
    ("\rx", "'\rx"),
    ("-1.5", "-1.5"),
    ("+2e-3", "+2e-3"),
    ("site-a", "site-a"),
    (-1.5, -1.5),
    (None, None),
])
def test_csv_cell(value, expected) -> None:
    assert csv_cell(value) == expected


def test_export_csv_protects_formulas(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    root.mkdir()
    p = synthetic_passage(speed=20.0, sleepers=(64, 65))
    # a station name written by another tool (the station file parser may reject it)
    object.__setattr__(p.station, "name", "=1+1")
    railrec.write(p, root / "p0.mcap")
    cat = tmp_path / "cat.sqlite"
    build(root, cat)
    out = tmp_path / "out.csv"
    res = run_cli("catalog", "export", cat, "-o", out)
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader(out.open(newline="")))
    assert rows[0]["station"] == "'=1+1"
    export(cat, out, sql="SELECT -1.5 AS neg, '-2.5' AS negtext, '-x' AS dash, 7 AS n")
    rows = list(csv.DictReader(out.open(newline="")))
    assert rows == [{"neg": "-1.5", "negtext": "-2.5", "dash": "'-x", "n": "7"}]
