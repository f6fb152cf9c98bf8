"""``railrec view``: export passages with their estimates to a rerun recording (.rrd)."""

from __future__ import annotations

from pathlib import Path

import typer

from railrec.errors import RailrecError


def parse_decimate(value: str) -> int | str:
    """Parse ``--decimate``: ``auto`` or an integer ≥ 1 (1 = full resolution)."""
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
        False, "--spawn", help="Open the rerun viewer on the file afterwards."
    ),
) -> None:
    """Export passages and everything the analyzers found to a rerun recording for review."""
    import railrec
    from railrec.log import logger
    from railrec.viewer import export

    dec = parse_decimate(decimate)
    loaded = []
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
        _spawn_viewer(result.path)


def _spawn_viewer(path: Path) -> None:
    """Start the rerun viewer on ``path`` in the background (needs a display)."""
    import shutil
    import subprocess
    import sys

    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    try:
        subprocess.Popen([exe, str(path)], start_new_session=True)
    except OSError as err:
        raise RailrecError(f"cannot start the rerun viewer: {err}", path) from err


def register(app: typer.Typer) -> None:
    """Add the ``view`` command to the railrec CLI."""
    app.command("view")(view)
