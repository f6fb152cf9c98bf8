"""``railrec repair``: recover what a truncated/crashed recording still holds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def repair(
    file: Path = typer.Argument(..., help="Damaged passage file (.mcap).", show_default=False),
    output: Optional[Path] = typer.Option(
        None, "-o", "--output", help="Output file (default: <name>.repaired.mcap next to it)."),
    in_place: bool = typer.Option(False, "--in-place",
                                  help="Replace the input file itself (atomically)."),
    json_out: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Copy every intact record (linear scan, CRC-checked) into a new valid MCAP file."""
    # lazy: start-up (mcap.records, mcap.stream_reader, mcap.writer, numpy)
    from railrec.repair import repair as do_repair

    out = file if in_place and output is None else output
    report = do_repair(file, out, overwrite=in_place)
    if json_out:
        typer.echo(json.dumps(report.to_dict(), indent=2))
    else:
        typer.echo(report.summary())


def register(app: typer.Typer) -> None:
    """Add ``railrec repair`` to the CLI."""
    app.command("repair")(repair)
