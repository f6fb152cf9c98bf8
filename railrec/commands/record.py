"""``railrec record``: cut a live stream into passages, analyze them as they close."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer


def record(
    source: str = typer.Argument(..., help="Stream source: file:PATH, tcp://127.0.0.1:PORT, sim: "
                                           "(the scheme names a plugin of the railrec.sources "
                                           "entry-point group; an unknown one lists them)."),
    station: Path = typer.Option(..., "--station", "-s", help="Station TOML file."),
    output: Path = typer.Option(..., "--output", "-o", help="Archive directory."),
    with_: Optional[str] = typer.Option(None, "--with", help="Analyzers to run on each passage, "
                                                             "comma-separated (default: none)."),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="ANALYZER.PARAM=VALUE (repeatable)."),
    calibration: Optional[Path] = typer.Option(None, "--calibration", help="Site calibration file (for the analyzers with a calibration setting)."),
    catalog: Optional[Path] = typer.Option(None, "--catalog", help="Catalog to update as passages "
                                                                   "and estimates arrive."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Stop after S seconds of stream."),
    keep_idle: bool = typer.Option(False, "--keep-idle", help="Also keep the idle stream "
                                                              "(hourly files in ARCHIVE/<station>/idle/)."),
    realtime: bool = typer.Option(False, "--realtime", help="file: play at the recording's own rate."),
    trigger: Optional[List[str]] = typer.Option(None, "--trigger", help="Segmenter setting KEY=VALUE, "
                                                                         "e.g. max_duration_s=300."),
    option: Optional[List[str]] = typer.Option(None, "--source-option", help="Source option KEY=VALUE."),
    jobs: int = typer.Option(1, "--jobs", "-j", help="Analysis worker processes."),
    status: Optional[str] = typer.Option(None, "--status", help="tty, log or off (default: tty on a "
                                                                "terminal, else log lines)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON at the end."),
    view: bool = typer.Option(False, "--view", help="Show each passage live in a rerun viewer "
                                                    "(spawned on this machine)."),
    connect: Optional[str] = typer.Option(None, "--connect", help="With --view: send to a running "
                                                                  "rerun viewer/server (port or URL; "
                                                                  "host 127.0.0.1 by default)."),
) -> None:
    """Record a stream: every train becomes a passage file in ARCHIVE/<station>/<date>/."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.analysis import parse_settings, parse_value
    from railrec.errors import ConfigError
    from railrec.log import logger
    from railrec.stream.recorder import record as do_record

    def kv(items, what):
        out = {}
        for it in items or []:
            k, sep, v = it.partition("=")
            if not sep or not k.strip():
                raise ConfigError(f"{what} {it!r} is not KEY=VALUE")
            out[k.strip()] = parse_value(v.strip())
        return out

    names = [n.strip() for n in with_.split(",") if n.strip()] if with_ else None
    opts = kv(option, "--source-option")
    if realtime:
        opts["realtime"] = True
    if status not in (None, "tty", "log", "off"):
        raise typer.BadParameter(f"{status!r} is not one of tty, log, off", param_hint="--status")
    mode = status or ("tty" if sys.stderr.isatty() else "log")
    if mode == "log" and logger.level == 30:  # default verbosity (not -q)
        logger.setLevel(20)  # plain log lines on stderr (not on a TTY: the status line)
    summary = do_record(source, station, output, analyzers=names, settings=parse_settings(set_),
                        calibration=calibration, catalog=catalog, duration_s=duration,
                        keep_idle=keep_idle, trigger=kv(trigger, "--trigger"), status=mode,
                        jobs=jobs, source_options=opts,
                        view=(connect or True) if (view or connect) else None)
    if json_out:
        typer.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        typer.echo(f"{output}: {len(summary.passages)} passages ({summary.incomplete} incomplete, "
                   f"{len(summary.recovered)} recovered), {summary.stream_seconds:.1f} s of stream "
                   f"in {summary.seconds:.1f} s ({summary.speed:.0f}x real time)"
                   + (f", stopped by {summary.stopped_by}" if summary.stopped_by else ""))


def register(app: typer.Typer) -> None:
    """Add ``railrec record`` to the CLI."""
    app.command("record")(record)
