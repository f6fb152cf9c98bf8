"""``railrec view``: export passages with their estimates to a rerun recording (.rrd)."""

from __future__ import annotations

from pathlib import Path

import typer



def parse_decimate(value: str) -> int | str:
    """Parse ``--decimate``: ``auto`` or an integer ≥ 1 (1 = full resolution)."""
    # lazy: start-up (numpy)
    from railrec.viewer import ViewerError

    if value.strip().lower() == "auto":
        return "auto"
    try:
        n = int(value)
    except ValueError:
        raise ViewerError(f"--decimate={value!r} must be 'auto' or an integer >= 1") from None
    if n < 1:
        raise ViewerError(f"--decimate={value!r} must be 'auto' or an integer >= 1")
    return n


def view(
    passages: list[Path] = typer.Argument(
        ..., help="Passage files (.mcap) or directories of them to export.", show_default=False
    ),
    output: Path = typer.Option(..., "-o", "--output", help="Output rerun recording (.rrd)."),
    decimate: str = typer.Option(
        "auto", "--decimate", help="Display decimation: 'auto' or a factor N (1 = full resolution)."
    ),
    max_points: int = typer.Option(
        10_000, "--max-points", help="Points per channel kept by 'auto'."
    ),
    no_spectrogram: bool = typer.Option(
        False, "--no-spectrogram", help="Do not compute spectrograms."
    ),
    spawn: bool = typer.Option(
        False, "--spawn", help="Open the rerun viewer on the file afterwards and wait until it "
        "is closed (its server listens on 127.0.0.1 only)."
    ),
) -> None:
    """Export passages and everything the analyzers found to a rerun recording for review."""
    # lazy: CLI start-up (loaded when the command runs)
    import os

    import railrec
    from railrec.log import logger

    # rerun's Rust logger would print its own multi-line errors (disk full, ...) next to our
    # one-line error; keep it quiet unless the user asked for its logs (before importing rerun)
    user_rust_log = os.environ.get("RUST_LOG")
    os.environ.setdefault("RUST_LOG", "off")
    # lazy: start-up (numpy)
    from railrec.viewer import export, spawn_viewer

    dec = parse_decimate(decimate)
    loaded = []
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.paths import expand_passage_paths

    passages = expand_passage_paths(passages)  # a directory: every passage under it
    for path in passages:
        loaded.append(railrec.read(path))
    names = [p.stem for p in passages]
    result = export(
        loaded,
        output,
        names=names,
        decimate=dec,
        max_points=max_points,
        spectrogram=not no_spectrogram,
    )
    logger.info("wrote %s (%d passages, %.1f MB)", result.path, len(loaded), result.bytes / 1e6)
    typer.echo(f"{result.path}: {len(loaded)} passage(s), {result.bytes / 1e6:.2f} MB")
    if spawn:
        env = dict(os.environ)
        if user_rust_log is None:
            env.pop("RUST_LOG", None)
        spawn_viewer(result.path, env)


def register(app: typer.Typer) -> None:
    """Add the ``view`` command to the railrec CLI."""
    app.command("view")(view)
