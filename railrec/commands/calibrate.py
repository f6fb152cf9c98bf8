"""``railrec calibrate``: the site-calibration command of a built-in analyzer plugin.

The command itself lives with the analyzer it calibrates (the module named in
``railrec.builtin.COMMANDS["calibrate"]``); this module only registers it.
"""

from __future__ import annotations

import importlib

import typer


def register(app: typer.Typer) -> None:
    """Add the ``calibrate`` command to the railrec CLI."""
    # lazy: CLI start-up (loaded when the command runs)
    from railrec.builtin import COMMANDS

    importlib.import_module(COMMANDS["calibrate"]).register(app)
