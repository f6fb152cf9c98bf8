"""``railrec serve``: a resident analyze worker (issue #17; off unless started).

A fresh ``railrec analyze`` process pays ~1.2-1.7 s CPU before and around the analyzers:
numpy, numba and its lowering library, the numba kernel's cache load, the analyzer modules
(docs/startup.md). ``railrec serve`` pays that once: it loads and warms every installed
analyzer (:meth:`~railrec.analysis.Analyzer.warm_up`, as batch's forkserver does) and
listens on a unix socket in a private runtime directory. While it runs, ``railrec analyze``
hands its whole command line to it: the server forks a child that takes over the client's
stdin/stdout/stderr (passed over the socket), its working directory and environment, runs
the same ``railrec analyze`` code there and sends back the exit code. Output, files and exit
codes are those of an in-process run (the same code, warmed only by ``warm_up``, which must
not change an estimate).

The client uses the server only when it is safe to: the runtime directory is the user's own
(mode 0700), the server runs as the same user (``SO_PEERCRED``) and its *fingerprint* equals
the client's: the Python executable and ``sys.path``, the stat of every file of railrec's
packages (an edited source file makes the client run in-process until the server is
restarted) and of every ``sys.path`` entry (a package installed or removed), and the
environment variables read at import time (``RAILREC_*``, ``NUMBA_*``, the BLAS thread
variables, locale, ``PYTHON*``). Otherwise, or when no server runs, ``railrec analyze``
runs in-process as before. ``RAILREC_SERVE=0`` makes it never use a server.

The client side (runtime directory, fingerprint, messages, :func:`forward`) is
:mod:`railrec.commands.serve_client`, which the console script calls before it loads the CLI.

Runtime directory: ``$RAILREC_SERVE_DIR``, else ``$XDG_RUNTIME_DIR/railrec``, else
``<tmp>/railrec-<uid>``; socket ``analyze.sock`` in it.
"""

from __future__ import annotations

import contextlib
import os
import socket
import struct
import sys

import typer

from railrec.commands.serve_client import (
    PROTOCOL,
    SOCKET_NAME,
    ServeError,
    connect,
    fingerprint,
    private_dir_problem,
    recv_msg,
    runtime_dir,
    send_msg,
)

# -------------------------------------------------------------------------------- server
def _warm() -> None:
    """Load what a ``railrec analyze`` of any installed analyzer loads, and warm it."""
    # lazy: CLI start-up (the server loads everything once, here)
    from railrec.executor import one_blas_thread

    one_blas_thread()  # before numpy loads, as `railrec analyze` does
    # lazy: CLI start-up (the server loads everything once, here)
    import railrec.health  # noqa: F401 - every analysis runs the health stage
    import railrec.mcapio  # noqa: F401
    import railrec.paths  # noqa: F401
    from railrec.analysis import Pipeline
    from railrec.plugins import compile_pending, warm_up

    pipe = Pipeline(None, {}, None)
    compile_pending(list(pipe.order))
    warm_up(None)


def _child(listener: socket.socket, conn: socket.socket, fds: list[int], req: dict) -> None:
    """In the forked child: become the client's ``railrec analyze`` and report its exit."""
    # lazy: start-up (signal) only for the server
    import signal

    code = 1
    try:
        listener.close()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        for i, fd in enumerate(fds):
            os.dup2(fd, i)
            os.close(fd)
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        os.environ["RAILREC_SERVE"] = "0"  # the child runs in-process
        for fd, name in ((0, "stdin"), (1, "stdout"), (2, "stderr")):
            if getattr(sys, name) is None:  # a server started with that stream closed
                setattr(sys, name, open(fd, "r" if fd == 0 else "w", closefd=False))
        sys.stdout.reconfigure(line_buffering=os.isatty(1))
        sys.argv = list(req["argv"])
        send_msg(conn, {"accepted": True, "pid": os.getpid()})
        # lazy: CLI start-up (loaded in the server already)
        from railrec.cli import main
        from railrec.commands.entry import fast_analyze_args, fast_path_matches, run_analyze

        argv = sys.argv[2:] if sys.argv[1:2] == ["analyze"] else None
        kwargs = None if argv is None else fast_analyze_args(argv)
        try:
            if kwargs is not None and fast_path_matches():  # as the console script: no typer parse
                code = run_analyze(kwargs)
            else:
                main()
                code = 0
        except SystemExit as e:
            if e.code is None:
                code = 0
            elif isinstance(e.code, int):
                code = e.code
            else:
                print(e.code, file=sys.stderr)
                code = 1
        except KeyboardInterrupt:
            code = 130
    except BaseException:  # noqa: BLE001 - the child must report and end, whatever happened
        # lazy: only on a crash
        import traceback

        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except Exception:  # noqa: BLE001 - the client may have gone
            pass
        try:
            send_msg(conn, {"exit": code})
        except OSError:
            pass
        os._exit(0)


def serve_forever(echo=typer.echo) -> None:
    """Warm up, listen on the socket and serve until ``railrec serve --stop``/SIGTERM/SIGINT."""
    # lazy: start-up (signal) only for the server
    import signal

    d = runtime_dir()
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    problem = private_dir_problem(d)
    if problem:
        raise ServeError(f"{d}: runtime directory {problem}; not serving")
    sock_path = d / SOCKET_NAME
    existing = connect(sock_path) if os.path.exists(sock_path) else None
    if existing is not None:
        existing.close()
        raise ServeError(f"{sock_path}: an analyze server is already running")
    _warm()
    mine = fingerprint()
    with contextlib.suppress(FileNotFoundError):
        os.unlink(sock_path)  # a dead server's socket
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(sock_path))
    os.chmod(sock_path, 0o600)
    listener.listen(16)
    listener.settimeout(1.0)
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append("SIGTERM"))
    echo(f"railrec serve: ready on {sock_path} (pid {os.getpid()}); `railrec analyze` uses it",
         err=True)
    try:
        while not stopping:
            _reap()
            try:
                conn, _ = listener.accept()
            except (TimeoutError, socket.timeout):
                continue
            except InterruptedError:
                continue
            _handle(listener, conn, mine, stopping, echo)
    except KeyboardInterrupt:
        pass
    finally:
        listener.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(sock_path)
        echo("railrec serve: stopped", err=True)


def _reap() -> None:
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def _handle(listener: socket.socket, conn: socket.socket, mine: str, stopping: list,
            echo) -> None:
    fds: list[int] = []
    try:
        conn.settimeout(10.0)
        creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        if struct.unpack("3i", creds)[1] != os.getuid():
            return
        req, fds = recv_msg(conn, want_fds=3)
        if req is None or req.get("v") != PROTOCOL:
            send_msg(conn, {"accepted": False, "reason": "protocol"})
            return
        if req.get("op") == "stop":
            stopping.append("stop")
            send_msg(conn, {"stopping": True, "pid": os.getpid()})
            return
        if req.get("op") != "analyze" or len(fds) != 3:
            send_msg(conn, {"accepted": False, "reason": "bad request"})
            return
        if req.get("fingerprint") != mine:
            echo("railrec serve: a client with another installation/environment: it runs "
                 "in-process", err=True)
            send_msg(conn, {"accepted": False, "reason": "fingerprint"})
            return
        conn.settimeout(None)
        pid = os.fork()
        if pid == 0:
            _child(listener, conn, fds, req)  # never returns
        args = req["argv"][1:]
        shown = " ".join(args[:8]) + (f" ... ({len(args) - 8} more)" if len(args) > 8 else "")
        echo(f"railrec serve: {shown} in {req['cwd']} (pid {pid})", err=True)
    except (OSError, ValueError) as err:
        echo(f"railrec serve: a request failed: {type(err).__name__}: {err}", err=True)
    finally:
        for fd in fds:
            os.close(fd)
        conn.close()


def stop_server() -> int | None:
    """Ask the running server to stop: its pid, or None when none runs."""
    sock_path = runtime_dir() / SOCKET_NAME
    conn = connect(sock_path) if os.path.exists(sock_path) else None
    if conn is None:
        return None
    with conn:
        send_msg(conn, {"v": PROTOCOL, "op": "stop"})
        msg, _ = recv_msg(conn)
    return None if msg is None else int(msg["pid"])


def serve(
    stop: bool = typer.Option(False, "--stop", help="Stop the running server."),
) -> None:
    """Keep the analyzers loaded: `railrec analyze` hands its work to this process (same
    results; ~1 s less per call). Runs in the foreground until Ctrl-C or `--stop`."""
    if stop:
        pid = stop_server()
        if pid is None:
            raise ServeError(f"{runtime_dir() / SOCKET_NAME}: no analyze server is running")
        typer.echo(f"railrec serve: asked the server (pid {pid}) to stop", err=True)
        return
    serve_forever()


def register(app: typer.Typer) -> None:
    """Add ``railrec serve`` to the CLI."""
    app.command("serve")(serve)
