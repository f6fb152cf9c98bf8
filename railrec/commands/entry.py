"""The ``railrec`` console script.

``railrec analyze ...`` is first offered to a running ``railrec serve``
(:func:`railrec.commands.serve_client.forward`) before the CLI is loaded: typer builds its
parameters with pydantic on every call (~0.15-0.3 s CPU), which a served analyze does not
need (the server's worker runs the full CLI). Everything else, and ``analyze`` without a
usable server, is :func:`railrec.cli.main`.
"""

from __future__ import annotations

import sys


def main() -> None:
    """Console-script entry point."""
    if len(sys.argv) > 1 and sys.argv[1] == "analyze":
        # lazy: CLI start-up (only a light client, no typer, on the analyze fast path)
        from railrec.commands.serve_client import forward

        code = forward()
        if code is not None:
            sys.exit(code)
    # lazy: CLI start-up (typer, the commands)
    from railrec.cli import main as cli_main

    cli_main()
