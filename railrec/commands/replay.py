"""``railrec replay``: play passages back in time order, into a recorder (tcp://) or rerun."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def replay(
    paths: List[Path] = typer.Argument(..., help="Archive directories and/or passage files.",
                                       show_default=False),
    rate: str = typer.Option("1", "--rate", help="Speed factor: 1 (real time), 10, ... or max."),
    skip_idle: bool = typer.Option(False, "--skip-idle",
                                   help="Do not wait through the idle time between passages "
                                   "(and do not send idle files of record --keep-idle)."),
    since: Optional[str] = typer.Option(None, "--since", help="Start: ISO 8601 (UTC) or epoch s."),
    until: Optional[str] = typer.Option(None, "--until", help="End: ISO 8601 (UTC) or epoch s."),
    to: str = typer.Option("rerun", "--to", help="'rerun' or tcp://HOST:PORT (a recorder)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output",
                                          help="With --to rerun: write this .rrd file."),
    reconnect: float = typer.Option(
        30.0, "--reconnect", help="With --to tcp://: wait up to S seconds for a receiver that "
        "went away, then go on (0: fail at once)."),
    resend: str = typer.Option(
        "auto", "--resend", help="With --to tcp://: after a reconnect, send the last S seconds "
        "again first (a gateway's retransmit buffer; the recorder drops what it already has); "
        "auto: what the socket buffers and a recorder's memory may hold; 0: nothing."),
    frame: Optional[float] = typer.Option(
        None, "--frame", help="With --to tcp://: seconds of samples per frame (default 0.1 s; "
        "with --rate max 65536 samples)."),
    connect: Optional[str] = typer.Option(
        None, "--connect", help="With --to rerun: a running viewer, e.g. "
        "rerun+http://127.0.0.1:9876/proxy."),
) -> None:
    """Play passages in time order with their original timing (or faster)."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.log import logger
    from railrec.stream import replay as rp

    r = rp.parse_rate(rate)
    resend_v = rp.parse_resend(resend)
    since_ns = rp.parse_time(since, "--since") if since else None
    until_ns = rp.parse_time(until, "--until") if until else None
    # idle files (record --keep-idle) complete the stream, unless idle time is skipped
    items = rp.plan(paths, since_ns, until_ns, idle=not skip_idle and to.startswith("tcp:"))
    if to.startswith("tcp:"):
        host, port = rp.parse_tcp_target(to)
        s = rp.send_tcp(items, host, port, rate=r, skip_idle=skip_idle, frame_s=frame,
                        reconnect_s=reconnect, resend_s=resend_v,
                        on_passage=lambda it: logger.info("sent %s", it.path))
        typer.echo(f"{to}: {s.passages} passage(s), {s.samples} samples per channel in "
                   f"{s.frames} frames over {s.connections} connection(s) "
                   f"({s.reconnects} reconnect(s)), {s.seconds:.1f} s")
    elif to == "rerun":
        if connect is not None and not any(h in connect for h in ("127.0.0.1", "localhost")):
            raise rp.ReplayError(f"--connect {connect!r}: only a viewer on 127.0.0.1")
        n = rp.to_rerun(items, output=output, spawn=output is None and connect is None,
                        connect=connect, rate=r, skip_idle=skip_idle)
        typer.echo(f"{output or connect or 'rerun viewer'}: {n} passage(s) on one timeline")
    else:
        raise rp.ReplayError(f"--to {to!r} must be 'rerun' or tcp://HOST:PORT")


def register(app: typer.Typer) -> None:
    """Add the ``replay`` command to the railrec CLI."""
    app.command("replay")(replay)
