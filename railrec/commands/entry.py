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

    if sys.argv[1:2] != ["analyze"]:
        cli_main()
        return
    try:
        cli_main()
    except SystemExit as e:
        quick_exit(e.code)
    quick_exit(0)


def quick_exit(code) -> None:
    """End an in-process ``railrec analyze`` without the interpreter's teardown.

    Finalizing the modules and objects of numba and llvmlite takes ~0.4 s CPU after the work
    is done (``bench/bench_startup.py``; docs/startup.md). Every file the command wrote is
    already durable and closed (temp file, fsync, rename), so: flush stdout/stderr, run the
    ``atexit`` handlers (logging, temp-file finalizers), then ``os._exit``.
    """
    # lazy: only on the analyze path
    import atexit
    import os

    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # sys.exit("message"): printed as the interpreter would
        print(code, file=sys.stderr)
        status = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except Exception:  # noqa: BLE001 - e.g. a closed pipe: the status still counts
            pass
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except Exception:  # noqa: BLE001
            pass
    os._exit(status)
