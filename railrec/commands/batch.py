"""``railrec batch``: re-analyze every passage of an archive (local processes or Dask)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer


def batch(
    archive: List[Path] = typer.Argument(..., help="Archive directory (searched recursively for "
                                         "*.mcap) or passage files.", show_default=False),
    with_: Optional[str] = typer.Option(
        None, "--with", help="Comma-separated analyzers (`railrec analyzers` lists them; default: "
        "all whose inputs are present)."),
    set_: Optional[List[str]] = typer.Option(
        None, "--set", help="ANALYZER.PARAM=VALUE (repeatable; `railrec analyzers` lists the analyzers)."),
    jobs: int = typer.Option(1, "--jobs", "-j", help="Worker processes (>= 1)."),
    engine: str = typer.Option("local", "--engine", help="local (process pool) or dask."),
    scheduler: Optional[str] = typer.Option(
        None, "--scheduler", help="Dask scheduler address tls://HOST:PORT or tcp://HOST:PORT "
        "(default: a local TLS cluster with --jobs workers)."),
    dashboard: bool = typer.Option(False, "--dashboard", help="Serve the Dask dashboard of the "
                                   "local cluster on 127.0.0.1:8787."),
    force: bool = typer.Option(False, "--force", help="Re-run even up-to-date analyzers."),
    verify: bool = typer.Option(False, "--verify", help="Check every file's provenance; ignore "
                                "the archive's up-to-date cache (.railrec-batch-cache.sqlite)."),
    retry_failed: bool = typer.Option(
        False, "--retry-failed", help="Retry known-bad files (failed before and unchanged "
        "since; otherwise reported as failed without being opened again)."),
    calibration: Optional[Path] = typer.Option(None, "--calibration", help="Site calibration file (for the analyzers with a calibration setting)."),
    verdict: Optional[List[str]] = typer.Option(
        None, "--verdict", help="Only passages whose stored verdicts match: ok, degraded, "
        "uncertain, failed (the passage's worst over its analyzers) or ANALYZER:VERDICT; "
        "repeatable or a comma list, any term matches. Passages without a verdict are not "
        "selected."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
    progress: bool = typer.Option(True, "--progress/--no-progress",
                                  help="Progress bar on a terminal, plain lines otherwise."),
) -> None:
    """Run analyzers over a whole archive; skip what is up to date; never stop on a bad file.

    Exit code 0 if every file was processed or up to date, 1 if any file failed.
    """
    # lazy: start-up (rich.console)
    from rich.console import Console

    from railrec.analysis import parse_settings
    from railrec.batch import known_bad_line, run_batch, selection_line, summary_table
    from railrec.verdicts import parse_verdicts

    names = [n.strip() for n in with_.split(",") if n.strip()] if with_ else None
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.safety import check_jobs, printable

    n_jobs = check_jobs(jobs)
    selection = parse_verdicts(verdict)
    result = run_batch([str(a) for a in archive], names=names, settings=parse_settings(set_),
                       calibration=calibration, force=force, jobs=n_jobs,
                       engine=engine,  # type: ignore[arg-type]
                       scheduler=scheduler, progress=None if progress else False,
                       use_cache=not verify, dashboard=dashboard,
                       retry_failed=retry_failed, verdicts=selection)
    if json_out:
        typer.echo(json.dumps(result.to_dict(), indent=2, default=str))
    else:
        console = Console()
        console.print(summary_table(result))
        known = set(result.known_bad)
        for path, reason in result.failures:  # plain lines: never wrapped, easy to grep
            if path in known:  # reported when they failed; one line below
                continue
            msg = reason if reason.startswith(path) else f"{path}: {reason}"
            typer.echo(f"failed {printable(msg)}")
        line = known_bad_line(result)
        if line:
            typer.echo(line)
        line = selection_line(result)
        if line:
            typer.echo(line)
    if result.failed:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``railrec batch`` to the CLI."""
    app.command("batch")(batch)
