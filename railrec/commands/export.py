"""``railrec export``: passages to CSV, Parquet, TDMS or MDF4 (see railrec.formats.export)."""

from __future__ import annotations

from pathlib import Path
from typing import List

import typer


def export(
    passages: List[Path] = typer.Argument(..., help="Passage file(s) (.mcap).", show_default=False),
    fmt: str = typer.Option(..., "--format", "-f", help="csv, parquet, tdms or mf4."),
    output: Path = typer.Option(..., "--output", "-o",
                                help="Output file, or an existing directory (several passages)."),
    force: bool = typer.Option(False, "--force", help="Replace existing output files."),
) -> None:
    """Export raw signals (station units) and, for parquet, the estimates as a second file."""
    # lazy: start-up (numpy, mcap.records)
    from railrec.formats.export import EXPORT_FORMATS, export_passage

    if fmt not in EXPORT_FORMATS:
        raise typer.BadParameter(f"{fmt!r} is not one of {', '.join(EXPORT_FORMATS)}",
                                 param_hint="--format")
    for path in export_passage(passages, output, fmt, force=force):
        typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add ``railrec export`` to the CLI."""
    app.command("export")(export)
