"""The ``railrec`` command line: a thin typer layer over library functions.

User errors (``RailrecError``) are printed as one line on stderr with exit
code 1; usage errors exit with 2. Command groups of other parts of railrec
live in ``railrec/commands/<name>.py`` and register themselves.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import sys
from pathlib import Path
from typing import List, Optional

import typer

from railrec.errors import RailrecError
from railrec.log import configure, logger

app = typer.Typer(
    name="railrec",
    help="Railway wayside measurement passages in MCAP: import, simulate, analyze, review, batch.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

COMMAND_MODULES = ("simulate", "view", "batch", "catalog", "repair", "calibrate", "campaign",
                   "record")
COMMAND_MODULES += ("replay",)
COMMAND_MODULES += ("export",)
COMMAND_MODULES += ("serve",)


def _version_callback(value: bool) -> None:
    if value:
        # lazy: start-up (railrec loads these names' modules on first use)
        from railrec import __version__

        typer.echo(f"railrec {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv: debug)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only errors."),
    version: bool = typer.Option(False, "--version", callback=_version_callback, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    configure(verbose, quiet)


def _echo_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, allow_nan=False, default=_json_default))


def _json_default(o):
    # lazy: start-up (numpy)
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@app.command("import")
def import_cmd(
    csv_file: Path = typer.Argument(
        ..., metavar="DATA_FILE", help="Recording: CSV (time_s + one column per sensor id), TDMS, MDF4 (.mf4/.mdf) or "
                  "HDF5 (.h5/.hdf5); the format is read from the content."),
    station: Path = typer.Option(..., "--station", "-s", help="Station TOML file."),
    output: Path = typer.Option(..., "--output", "-o", help="Passage file to write (.mcap)."),
    start_time: Optional[str] = typer.Option(
        None, "--start-time", help="ISO 8601 time of the first row (default: time_s as epoch seconds)."),
    compression: str = typer.Option("zstd", help="Chunk compression: zstd, lz4 or none."),
    resample: bool = typer.Option(
        False, "--resample", help="Interpolate channels of different rates, non-uniform time or "
                                  "NaN runs linearly onto one uniform grid (stated in the passage)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output file."),
    split: bool = typer.Option(
        False, "--split", help="A continuous recording: cut it into passages with the recorder's "
                               "segmenter; -o is then the archive directory (same code path as "
                               "`railrec record file:DATA_FILE`)."),
) -> None:
    """Turn a recording (CSV, TDMS, MDF4, HDF5) plus a station file into a passage file, or with
    --split into an archive of passages (ARCHIVE/<station>/<date>/<station>_<UTC>Z.mcap)."""
    # lazy: start-up (numpy)
    from railrec.formats import import_file
    from railrec.station import load_station

    if compression not in ("zstd", "lz4", "none"):
        raise typer.BadParameter(f"{compression!r} is not one of zstd, lz4, none",
                                 param_hint="--compression")
    st = load_station(station)
    start_ns = None
    if start_time is not None:
        # lazy: CLI start-up (loaded when the command runs)
        from datetime import datetime, timezone

        try:
            dt = datetime.fromisoformat(start_time)
        except ValueError:
            raise RailrecError(f"--start-time {start_time!r} is not an ISO 8601 time") from None
        if dt.tzinfo is None:
            dt = dt.replace(tzinfo=timezone.utc)
        start_ns = int(round(dt.timestamp() * 1e9))
    if split:
        if resample:
            raise RailrecError("--resample does not go with --split (the recorder reads one "
                               "uniform time base); resample the file first")
        # lazy: start-up (concurrent.futures, numpy)
        from railrec.stream.recorder import record
        from railrec.stream.sources.file import FileSource

        source = FileSource(f"file:{csv_file}", st, start_time_ns=start_ns)
        summary = record(source, st, output, status="off",
                         compression="" if compression == "none" else compression)
        typer.echo(f"{output}: {len(summary.passages)} passages from {csv_file} "
                   f"({summary.stream_seconds:.1f} s of data, {summary.incomplete} incomplete)")
        return
    out = import_file(csv_file, st, output, start_time_ns=start_ns, resample=resample,
                      compression="" if compression == "none" else compression, force=force)
    logger.info("wrote %s", output)
    typer.echo(f"{output}: {out['sensors']} sensors, {out['duration_s']:.3f} s at "
               f"{out['fs_hz']:g} Hz")


@app.command("info")
def info_cmd(
    passage: Path = typer.Argument(..., help="Passage file (.mcap)."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable JSON."),
) -> None:
    """Summarise a passage: station, sensors, rate, duration, channels, estimates."""
    # lazy: start-up (mcap.records, numpy)
    from railrec.report import format_info, info

    d = info(passage)
    if as_json:
        _echo_json(d)
    else:
        typer.echo(_printable_lines(format_info(d)))


@app.command("report")
def report_cmd(
    passages: List[Path] = typer.Argument(..., help="Passage file(s)."),
    as_json: bool = typer.Option(False, "--json", help="JSON (the report contract)."),
) -> None:
    """The report of a passage: duration, sensors and each analyzer's results."""
    # lazy: start-up (mcap.records, numpy)
    from railrec.report import report

    reps = [report(p) for p in passages]
    if as_json:
        _echo_json(reps[0] if len(reps) == 1 else reps)
        return
    for rep in reps:
        typer.echo(_printable_lines(_format_report(rep)))


def _printable_lines(text: str) -> str:
    """Text output with the control characters of ids and names read from a file escaped
    (ESC sequences could recolour, retitle or rewrite the terminal; docs/security.md)."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.safety import printable

    return "\n".join(printable(line) for line in text.split("\n"))


def _format_report(rep: dict) -> str:
    # lazy: start-up (mcap.records, numpy)
    from railrec.report import report_lines

    from railrec.health import report_lines as quality_lines  # lazy: as the report

    return "\n".join(report_lines(rep) + quality_lines(rep))


@app.command("analyze")
def analyze_cmd(
    passages: List[Path] = typer.Argument(
        ..., help="Passage file(s) to analyze in place; a directory means every *.mcap under it."),
    with_: Optional[str] = typer.Option(
        None, "--with", help="Comma-separated analyzers (default: all whose inputs are present)."),
    set_: Optional[List[str]] = typer.Option(
        None, "--set", help="ANALYZER.PARAM=VALUE (repeatable; `railrec analyzers` lists the analyzers)."),
    calibration: Optional[Path] = typer.Option(None, "--calibration", help="Site calibration file (for the analyzers with a calibration setting)."),
    force: bool = typer.Option(True, "--force/--skip-up-to-date",
                               help="Re-run even if the estimates are up to date (default)."),
) -> None:
    """Run analyzers and append their estimates to the passage files (crash-safe)."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.commands.serve_client import forward

    code = forward()  # a running `railrec serve` runs this command line (same results)
    if code is not None:
        raise typer.Exit(code)
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.executor import one_blas_thread

    one_blas_thread()  # before numpy loads: the same numbers as batch's workers, no idle spinning
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.analysis import Pipeline, parse_settings
    from railrec.paths import expand_passage_paths

    passages = expand_passage_paths(passages)
    names = [n.strip() for n in with_.split(",") if n.strip()] if with_ else None
    pipe = Pipeline(names, parse_settings(set_), calibration)
    failed = 0
    for k, p in enumerate(passages):
        with first_run_notice(pipe if k == 0 else None):
            out = pipe.process(p, force=force)
        if out.status == "failed":
            failed += 1
            typer.echo(f"railrec: error: {_printable_lines(out.error)}", err=True)
        elif out.status == "skipped":
            typer.echo(f"{p}: up to date ({', '.join(out.skipped)})")
        else:
            typer.echo(f"{p}: {', '.join(out.ran)} ({out.seconds * 1e3:.0f} ms)")
    if failed:
        raise typer.Exit(1)


@contextlib.contextmanager
def first_run_notice(pipe=None):
    """Say so while the analyzers of ``pipe`` compile their kernels on the very first analysis
    (:meth:`~railrec.analysis.Analyzer.compile_pending`; numba: ~10-25 s, once).

    A spinner on a terminal, one line on stderr otherwise; nothing when nothing is pending
    (compiled kernels in numba's cache: every later run).
    """
    todo: list[str] = []
    if pipe is not None and getattr(pipe, "order", ()):
        # lazy: CLI start-up (loaded when the command runs)
        from railrec.plugins import compile_pending

        todo = compile_pending(list(pipe.order))
    if not todo:
        yield
        return
    msg = (f"first run: numba is compiling {' and '.join(todo)} (once; cached for later runs; "
           f"10-30 s)")
    if sys.stderr.isatty():
        # lazy: start-up (rich.console)
        from rich.console import Console

        with Console(stderr=True).status(msg + " ..."):
            yield
    else:
        typer.echo(f"railrec: {msg}", err=True)
        yield


@app.command("analyzers")
def analyzers_cmd() -> None:
    """List the installed analyzer plugins."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.analysis import available, get_analyzer_class

    for name in available():
        cls = get_analyzer_class(name)
        req = f" (requires {', '.join(cls.requires)})" if cls.requires else ""
        typer.echo(f"{name} {cls.version}{req}: {((cls.__doc__ or '').strip().splitlines() or [''])[0]}")


@app.command("demo")
def demo_cmd(
    out_dir: Path = typer.Option(Path("railrec-demo"), "--out", "-o", help="Output directory."),
    spawn: bool = typer.Option(False, "--spawn", help="Open the rerun viewer on the result."),
) -> None:
    """Simulate (or load) a sample passage, analyze it, write a report and a .rrd review file."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.demo import run_demo

    run_demo(out_dir, spawn=spawn, echo=typer.echo)


def _register_commands() -> None:
    for name in COMMAND_MODULES:
        modname = f"railrec.commands.{name}"
        if importlib.util.find_spec(modname) is None:
            continue
        mod = importlib.import_module(modname)
        mod.register(app)


_register_commands()


def main() -> None:
    """Console-script entry point.

    Usage errors are handled by click (message + usage, exit code 2); a ``RailrecError``
    becomes one line on stderr with exit code 1.
    """
    # lazy: CLI start-up (loaded when the command runs)
    from typer import Abort
    from typer._click.exceptions import ClickException, NoArgsIsHelpError

    try:
        rv = app(standalone_mode=False)  # click exceptions come here instead of being printed
    except RailrecError as e:
        # lazy: CLI start-up (loaded when the command runs)
        from railrec.safety import printable

        typer.echo(f"railrec: error: {printable(e)}", err=True)  # one line, whatever the data
        sys.exit(1)
    except BrokenPipeError:
        sys.exit(1)
    except NoArgsIsHelpError as e:  # bare `railrec` / `railrec catalog`: the help, exit 2
        e.show()
        sys.exit(e.exit_code)
    except ClickException as e:  # usage errors (exit 2) read like the other errors: one line
        typer.echo(f"railrec: error: {format_usage_error(e)}", err=True)
        sys.exit(e.exit_code)
    except Abort:
        typer.echo("railrec: aborted", err=True)
        sys.exit(1)
    sys.exit(rv if isinstance(rv, int) else 0)


def format_usage_error(e) -> str:
    """One line for a click usage error: ``COMMAND: message (see 'railrec COMMAND --help')``."""
    msg = " ".join(e.format_message().split())
    ctx = getattr(e, "ctx", None)
    path = ctx.command_path if ctx is not None else ""
    sub = path.split(" ", 1)[1] if " " in path else ""
    where = f"{sub}: " if sub else ""
    return f"{where}{msg.rstrip('.')} (see '{path or 'railrec'} --help')"


if __name__ == "__main__":
    main()
