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
        ..., help="Passage files (.mcap) to export.", show_default=False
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
    import os

    import railrec
    from railrec.log import logger

    # rerun's Rust logger would print its own multi-line errors (disk full, ...) next to our
    # one-line error; keep it quiet unless the user asked for its logs (before importing rerun)
    user_rust_log = os.environ.get("RUST_LOG")
    os.environ.setdefault("RUST_LOG", "off")
    from railrec.viewer import export

    dec = parse_decimate(decimate)
    loaded = []
    for path in passages:
        if not path.is_file():
            raise railrec.PassageFormatError("passage file not found", path)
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
        _spawn_viewer(result.path, env)


def viewer_command(exe: str, path: Path) -> list[str]:
    """The rerun viewer command line: its gRPC server on 127.0.0.1 only (rerun's default is
    0.0.0.0), on a free port (never hand the file to a viewer someone else already runs)."""
    return [exe, "--bind", "127.0.0.1", "--port", "auto", str(path)]


def _rerun_binary() -> str:
    """The rerun executable itself: the ``rerun`` console script of rerun-sdk is a Python
    wrapper that would survive as an orphan-maker (it does not pass signals on)."""
    import importlib.util
    import os
    import shutil
    import sys

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).with_name("rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def _spawn_viewer(path: Path, env: dict[str, str] | None = None) -> None:
    """Show ``path`` in the rerun viewer and wait until its window is closed.

    The viewer runs in the foreground as a child of railrec: it ends when railrec ends
    (Ctrl-C, SIGTERM, SIGKILL via PR_SET_PDEATHSIG on Linux), so no viewer server is left
    behind. It needs a display; if it cannot start, a one-line error with its reason.
    """
    import signal
    import subprocess
    import sys
    import tempfile

    exe = _rerun_binary()
    sys.stdout.flush()

    def die_with_parent() -> None:  # runs in the child between fork and exec
        if sys.platform.startswith("linux"):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG

    with tempfile.TemporaryFile(mode="w+b") as log:
        try:
            child = subprocess.Popen(viewer_command(exe, path), stdin=subprocess.DEVNULL,
                                     stdout=log, stderr=log, env=env,
                                     preexec_fn=die_with_parent)
        except OSError as err:
            raise RailrecError(f"cannot start the rerun viewer: {err}", path) from err
        try:
            rc = child.wait()
        except BaseException:  # Ctrl-C, SystemExit: take the viewer down with us
            child.terminate()
            try:
                child.wait(5)
            except subprocess.TimeoutExpired:
                child.kill()
            raise
        if rc != 0:
            log.seek(0)
            text = log.read().decode("utf-8", "replace")
            lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
            why = next((ln for ln in reversed(lines) if ln.startswith("Error")),
                       lines[-1] if lines else f"exit code {rc}")
            raise RailrecError(f"the rerun viewer failed: {why[:300]}", path)


def register(app: typer.Typer) -> None:
    """Add the ``view`` command to the railrec CLI."""
    app.command("view")(view)
