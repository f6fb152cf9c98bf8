"""``railrec catalog``: index an archive into SQLite, query it, export it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import List, Optional

import typer

catalog_app = typer.Typer(help="Passage catalog: build (incremental), query (SQL), export.",
                          no_args_is_help=True)


@catalog_app.command("build")
def build(
    archive: List[Path] = typer.Argument(..., help="Archive directory (recursive) or files.",
                                         show_default=False),
    output: Path = typer.Option(..., "-o", "--output", help="Catalog file (SQLite), created or "
                                "updated incrementally."),
    full: bool = typer.Option(False, "--full", help="Re-read every file, changed or not."),
) -> None:
    """Index every passage (headline estimates + analyzer versions); only changed files are read."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.catalog import build as do_build
    from railrec.safety import printable

    rep = do_build([str(a) for a in archive], output, full=full)
    for path, reason in rep.error_paths:
        msg = reason if reason.startswith(path) else f"{path}: {reason}"
        typer.echo(f"railrec: warning: unreadable: {printable(msg)}", err=True)
    typer.echo(f"{output}: {rep.files} passages ({rep.indexed} indexed, {rep.unchanged} "
               f"unchanged, {rep.removed} removed, {rep.errors} unreadable) in "
               f"{rep.seconds:.2f} s ({rep.rate:.0f} passages/s)")


def _cell(v: object) -> str:
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.safety import printable

    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else str(v)
    if isinstance(v, (bytes, bytearray, memoryview)):
        return bytes(v).hex()
    return printable(v)


def _json_value(v: object) -> object:
    """A query value as strict JSON: NaN/±inf -> null, BLOBs -> lowercase hex strings."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (bytes, bytearray, memoryview)):
        return bytes(v).hex()
    return v


def _json_rows(cols: list[str], rows: list[tuple]) -> str:
    return json.dumps([{c: _json_value(v) for c, v in zip(cols, r)} for r in rows], indent=2,
                      allow_nan=False)


@catalog_app.command("query")
def query(
    catalog: Path = typer.Argument(..., help="Catalog file.", show_default=False),
    sql: Optional[str] = typer.Argument(
        None, help='SQL, e.g. "SELECT path, speed_mps FROM passages" (with --verdict it may be '
        'left out: every column of the selected passages).', show_default=False),
    json_out: bool = typer.Option(False, "--json", help="Print rows as a JSON list of objects."),
    verdict: Optional[List[str]] = typer.Option(
        None, "--verdict", help="Only rows of passages whose verdicts match: ok, degraded, "
        "uncertain, failed (the passage's worst) or ANALYZER:VERDICT; repeatable or a comma "
        "list, any term matches (as `railrec batch --verdict`; the result needs a path column)."),
) -> None:
    """Run a read-only SQL query (tables: passages, estimates) and print the result."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.catalog import CatalogError
    from railrec.catalog import query as do_query
    from railrec.verdicts import parse_verdicts

    selection = parse_verdicts(verdict)
    if sql is None:
        if selection is None:
            raise CatalogError("give an SQL query or --verdict", catalog)
        sql = "SELECT * FROM passages ORDER BY path"
    cols, rows = do_query(catalog, sql, verdicts=selection)
    if json_out:
        typer.echo(_json_rows(cols, rows))
        return
    # lazy: start-up (rich.console)
    from rich.console import Console
    from rich.table import Table

    t = Table(show_header=True)
    for c in cols:
        t.add_column(c)
    for r in rows:
        t.add_row(*(_cell(v) for v in r))
    Console().print(t)
    typer.echo(f"{len(rows)} rows", err=True)


@catalog_app.command("export")
def export(
    catalog: Path = typer.Argument(..., help="Catalog file.", show_default=False),
    output: Path = typer.Option(..., "-o", "--output", help="FILE.parquet or FILE.csv."),
    table: str = typer.Option("passages", "--table", help="passages or estimates."),
    sql: Optional[str] = typer.Option(None, "--sql", help="Export this query's result instead."),
    verdict: Optional[List[str]] = typer.Option(
        None, "--verdict", help="Only rows of passages whose verdicts match (as `catalog query "
        "--verdict`)."),
) -> None:
    """Export the catalog to Parquet or CSV for pandas/polars/DuckDB/spreadsheets."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.catalog import export as do_export
    from railrec.verdicts import parse_verdicts

    n = do_export(catalog, output, table=table, sql=sql, verdicts=parse_verdicts(verdict))
    typer.echo(f"{output}: {n} rows")


@catalog_app.command("compare")
def compare(
    catalog: Path = typer.Argument(..., help="Catalog file.", show_default=False),
    analyzer: Optional[str] = typer.Option(
        None, "--analyzer", help="Analyzer name (default: the best source of the catalog "
        "column named --key, e.g. speed_mps)."),
    key: str = typer.Option("speed_mps", "--key", help="Summary value to compare."),
    old: str = typer.Option(..., "--old", help="Old analyzer version."),
    new: str = typer.Option(..., "--new", help="New analyzer version."),
    json_out: bool = typer.Option(False, "--json", help="Print rows as JSON."),
) -> None:
    """Old vs new value of one estimate per passage (two analyzer versions over an archive)."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.catalog import CatalogError
    from railrec.catalog import compare as do_compare

    if analyzer is None:
        # lazy: CLI start-up (loaded when the command runs)
        from railrec.plugins import catalog_columns

        best = catalog_columns().get(key)
        if not best:
            raise CatalogError(f"--key {key} is not a headline column of an installed "
                               "analyzer: give --analyzer", catalog)
        analyzer = best[0][0]
    cols, rows = do_compare(catalog, analyzer, key, old, new)
    if json_out:
        typer.echo(_json_rows(cols, rows))
        return
    # lazy: start-up (rich.console)
    from rich.console import Console
    from rich.table import Table

    t = Table(show_header=True, title=f"{analyzer}.{key}: {old} -> {new}")
    for c in cols:
        t.add_column(c)
    for r in rows:
        t.add_row(*(_cell(v) for v in r))
    Console().print(t)


def register(app: typer.Typer) -> None:
    """Add the ``railrec catalog`` command group to the CLI."""
    app.add_typer(catalog_app, name="catalog")
