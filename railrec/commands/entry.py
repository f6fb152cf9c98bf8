"""The ``railrec`` console script.

``railrec analyze ...`` is first offered to a running ``railrec serve``
(:func:`railrec.commands.serve_client.forward`) before the CLI is loaded: typer builds its
parameters with pydantic on every call (~0.15-0.3 s CPU), which a served analyze does not
need (the server's worker runs the full CLI). Without a usable server, a plain
``railrec analyze`` command line (:func:`fast_analyze_args`: passages and the long options
written out) runs the CLI's own ``analyze`` command function without typer's parser: parsing
builds a pydantic ``TypeAdapter`` per parameter, ~0.15 s CPU of a ~0.8 s warm analyze (issue
17). Everything else (help, global options, anything the grammar below does not know, usage
errors) is :func:`railrec.cli.main`.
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
    if sys.argv[1:2] != ["analyze"]:
        # lazy: CLI start-up (typer, the commands)
        from railrec.cli import main as cli_main

        cli_main()
        return
    kwargs = fast_analyze_args(sys.argv[2:])
    if kwargs is not None and fast_path_matches():
        quick_exit(run_analyze(kwargs))
    # lazy: CLI start-up (typer, the commands)
    from railrec.cli import main as cli_main

    try:
        cli_main()
    except SystemExit as e:
        quick_exit(e.code)
    quick_exit(0)


#: the options of ``railrec analyze`` the fast path knows (keyword of ``analyze_cmd``, takes a
#: value); keep in step with ``railrec.cli.analyze_cmd`` (tests/test_entry.py compares the two)
VALUE_OPTIONS = {"--with": "with_", "--set": "set_", "--calibration": "calibration"}
FLAGS = {"--force": True, "--skip-up-to-date": False}


def fast_analyze_args(args: list[str]) -> dict | None:
    """The keyword arguments typer would pass to ``railrec.cli.analyze_cmd`` for the command
    line ``railrec analyze ARGS``, or None when this small grammar is not sure (typer decides).

    Known: passages (not starting with ``-``), ``--with V``/``--with=V`` (the last one counts),
    ``--set V`` (repeatable), ``--calibration V``, ``--force``/``--skip-up-to-date`` (the last
    one counts). None for anything else: ``--``, ``-h``/``--help``, another or a new option, an
    option value that starts with ``-`` or is empty, no passage.
    """
    # lazy: CLI start-up (pathlib is loaded by railrec's package anyway)
    from pathlib import Path

    out: dict = {"passages": [], "with_": None, "set_": None, "calibration": None,
                 "force": True}
    it = iter(args)
    for tok in it:
        if not tok.startswith("-"):
            out["passages"].append(Path(tok))
            continue
        name, eq, value = tok.partition("=")
        if name in FLAGS and not eq:
            out["force"] = FLAGS[name]
            continue
        if name not in VALUE_OPTIONS:
            return None
        if not eq:
            value = next(it, "")
        if not value or value.startswith("-"):
            return None
        key = VALUE_OPTIONS[name]
        if key == "set_":
            out["set_"] = (out["set_"] or []) + [value]
        else:
            out[key] = Path(value) if key == "calibration" else value
    return out if out["passages"] else None


def fast_path_matches() -> bool:
    """True if ``railrec.cli.analyze_cmd`` has exactly the parameters the fast path fills (a
    new option of the command: typer parses every command line until this module knows it)."""
    # lazy: CLI start-up (typer, the commands; inspect is loaded by dataclasses anyway)
    import inspect

    from railrec import cli

    params = set(inspect.signature(cli.analyze_cmd).parameters)
    return params == {"passages", "force", *VALUE_OPTIONS.values()}


def run_analyze(kwargs: dict) -> int:
    """Run ``railrec.cli.analyze_cmd(**kwargs)`` as :func:`railrec.cli.main` (through typer's
    ``_main``) runs a command: the root callback's logging set-up (no ``-v``/``-q``),
    ``typer.Exit`` codes, Ctrl-C exit code 130, end of input "aborted" (1), a broken pipe 1, a
    ``RailrecError`` as one line on stderr with exit code 1. Returns the exit code."""
    # lazy: CLI start-up (typer, the commands: the command's own code)
    import errno

    import typer

    from railrec import cli
    from railrec.errors import RailrecError
    from railrec.log import configure

    try:
        try:
            configure(0, False)
            cli.analyze_cmd(**kwargs)
        except EOFError:
            typer.echo("", err=True)
            typer.echo("railrec: aborted", err=True)
            return 1
        except KeyboardInterrupt:
            return 130
        except OSError as e:
            if e.errno != errno.EPIPE:
                raise
            return 1
    except typer.Exit as e:
        return e.exit_code
    except RailrecError as e:
        # lazy: CLI start-up (as railrec.cli.main)
        from railrec.safety import printable

        typer.echo(f"railrec: error: {printable(e)}", err=True)
        return 1
    return 0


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
