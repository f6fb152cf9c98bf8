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

Runtime directory: ``$RAILREC_SERVE_DIR``, else ``$XDG_RUNTIME_DIR/railrec``, else
``<tmp>/railrec-<uid>``; socket ``analyze.sock`` in it.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import stat
import struct
import sys
from pathlib import Path

import typer

from railrec.errors import RailrecError

SOCKET_NAME = "analyze.sock"
#: protocol version of the request/reply messages
PROTOCOL = 1
#: environment variables that are not part of the fingerprint (the server's own switches)
OWN_VARS = ("RAILREC_SERVE", "RAILREC_SERVE_DIR")
#: prefixes/names of environment variables read at import time (part of the fingerprint)
IMPORT_TIME_VARS = ("RAILREC_", "NUMBA_", "OPENBLAS_", "OMP_", "MKL_", "PYTHON", "LC_", "LANG",
                    "XDG_CACHE_HOME", "HOME")
_HEADER = struct.Struct("!I")


class ServeError(RailrecError):
    """The analyze server cannot start or stop (runtime directory, socket)."""


def runtime_dir() -> Path:
    """The directory of the server's socket (see the module doc)."""
    if os.environ.get("RAILREC_SERVE_DIR"):
        return Path(os.environ["RAILREC_SERVE_DIR"])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "railrec"
    # lazy: start-up (tempfile imports random, shutil) only where no other directory is set
    import tempfile

    return Path(tempfile.gettempdir()) / f"railrec-{os.getuid()}"


def private_dir_problem(d: Path) -> str | None:
    """Why ``d`` is not a private directory of this user (None: it is)."""
    try:
        st = os.lstat(d)
    except FileNotFoundError:
        return "does not exist"
    if not stat.S_ISDIR(st.st_mode):
        return "is not a directory"
    if st.st_uid != os.getuid():
        return f"belongs to uid {st.st_uid}, not {os.getuid()}"
    if st.st_mode & 0o077:
        return f"has mode {stat.S_IMODE(st.st_mode):04o} (expected 0700)"
    return None


def _package_dirs() -> list[str]:
    # find_spec does not run the subpackages (railrec.simulate would import numpy)
    # lazy: start-up (importlib.util, loaded by the CLI anyway)
    import importlib.util

    out = []
    for name in ("railrec", "railrec.analyzers", "railrec.simulate"):
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            out += list(spec.submodule_search_locations)
    return sorted(set(out))


def _tree_stats(root: str, out: list) -> None:
    with os.scandir(root) as it:
        for e in sorted(it, key=lambda e: e.name):
            if e.name.startswith(".") or e.name == "__pycache__":
                continue
            if e.is_dir(follow_symlinks=False):
                _tree_stats(e.path, out)
            elif e.is_file():
                st = e.stat()
                out.append((e.path, st.st_mtime_ns, st.st_size))


def fingerprint() -> str:
    """What makes a warm server equivalent to a fresh process of this client (module doc)."""
    # lazy: start-up (hashlib; computed only when a server's socket exists)
    import hashlib

    env = {k: v for k, v in os.environ.items()
           if k.startswith(IMPORT_TIME_VARS) and k not in OWN_VARS}
    # lazy: start-up (the executor's module is light; its variables, not its pools)
    from railrec.executor import BLAS_THREAD_VARS

    for var in BLAS_THREAD_VARS:  # `railrec analyze` sets these defaults before numpy loads
        env.setdefault(var, "1")
    files: list = []
    for root in _package_dirs():
        _tree_stats(root, files)
    paths = []
    for entry in sys.path:
        try:
            st = os.stat(entry or ".")
            paths.append((entry, st.st_mtime_ns))
        except OSError:
            paths.append((entry, None))
    blob = json.dumps({"exe": sys.executable, "version": sys.version, "paths": paths,
                       "env": sorted(env.items()), "files": files, "cwd_in_path": "" in sys.path})
    return hashlib.sha256(blob.encode()).hexdigest()


# ------------------------------------------------------------------------------ messages
def _send(conn: socket.socket, msg: dict, fds: list[int] | None = None) -> None:
    data = json.dumps(msg).encode()
    data = _HEADER.pack(len(data)) + data
    if fds:
        n = socket.send_fds(conn, [data], fds)
        data = data[n:]
    conn.sendall(data)


def _recv(conn: socket.socket, want_fds: int = 0) -> tuple[dict | None, list[int]]:
    """One message (None at end of stream) and the file descriptors that came with it."""
    buf, fds = b"", []
    if want_fds:
        buf, fds, _, _ = socket.recv_fds(conn, 65536, want_fds)
    while len(buf) < _HEADER.size or len(buf) < _HEADER.size + _HEADER.unpack(
            buf[:_HEADER.size])[0]:
        chunk = conn.recv(65536)
        if not chunk:
            if buf:
                raise ConnectionError("truncated message")
            return None, fds
        buf += chunk
    n = _HEADER.unpack(buf[:_HEADER.size])[0]
    return json.loads(buf[_HEADER.size:_HEADER.size + n]), fds


def _recv_lines(conn: socket.socket):
    """The messages of a connection, one by one, until the peer closes it."""
    buf = b""
    while True:
        while len(buf) >= _HEADER.size and len(buf) >= _HEADER.size + _HEADER.unpack(
                buf[:_HEADER.size])[0]:
            n = _HEADER.unpack(buf[:_HEADER.size])[0]
            yield json.loads(buf[_HEADER.size:_HEADER.size + n])
            buf = buf[_HEADER.size + n:]
        chunk = conn.recv(65536)
        if not chunk:
            return
        buf += chunk


def _connect(path: Path) -> socket.socket | None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(str(path))
    except OSError:
        s.close()
        return None
    creds = s.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    if struct.unpack("3i", creds)[1] != os.getuid():  # another user's socket: never
        s.close()
        return None
    return s


# -------------------------------------------------------------------------------- client
def forward() -> int | None:
    """Run this process's ``railrec analyze`` command line in a running server: its exit code,
    or None when no usable server runs (then the caller runs in-process)."""
    if os.environ.get("RAILREC_SERVE", "1") == "0":
        return None
    d = runtime_dir()
    sock_path = d / SOCKET_NAME
    if not os.path.exists(sock_path) or private_dir_problem(d) is not None:
        return None
    conn = _connect(sock_path)
    if conn is None:
        return None
    # lazy: start-up (signal) on the server path only
    import signal

    with conn:
        try:
            _send(conn, {"v": PROTOCOL, "op": "analyze", "fingerprint": fingerprint(),
                         "argv": list(sys.argv), "cwd": os.getcwd(), "env": dict(os.environ)},
                  fds=[0, 1, 2])
        except OSError:
            return None
        sys.stdout.flush()
        sys.stderr.flush()
        pid, code = None, None
        msgs = _recv_lines(conn)
        while True:
            try:
                msg = next(msgs, None)
            except KeyboardInterrupt:  # Ctrl-C: the child gets it, as a local run would
                if pid is not None:
                    os.kill(pid, signal.SIGINT)
                continue
            except OSError:
                msg = None
            if msg is None:
                break
            if "accepted" in msg and not msg["accepted"]:
                return None  # e.g. another fingerprint: run in-process
            pid = msg.get("pid", pid)
            if "exit" in msg:
                code = int(msg["exit"])
        if code is None:
            if pid is None:
                return None  # nothing ran: run in-process
            typer.echo(f"railrec: error: {sock_path}: the analyze server's worker (pid {pid}) "
                       "ended without an exit code", err=True)
            return 1
        return code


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
        sys.stdout.reconfigure(line_buffering=os.isatty(1))
        sys.argv = list(req["argv"])
        _send(conn, {"accepted": True, "pid": os.getpid()})
        # lazy: CLI start-up (loaded in the server already)
        from railrec.cli import main

        try:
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
            _send(conn, {"exit": code})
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
    existing = _connect(sock_path) if os.path.exists(sock_path) else None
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
        req, fds = _recv(conn, want_fds=3)
        if req is None or req.get("v") != PROTOCOL:
            _send(conn, {"accepted": False, "reason": "protocol"})
            return
        if req.get("op") == "stop":
            stopping.append("stop")
            _send(conn, {"stopping": True, "pid": os.getpid()})
            return
        if req.get("op") != "analyze" or len(fds) != 3:
            _send(conn, {"accepted": False, "reason": "bad request"})
            return
        if req.get("fingerprint") != mine:
            echo("railrec serve: a client with another installation/environment: it runs "
                 "in-process", err=True)
            _send(conn, {"accepted": False, "reason": "fingerprint"})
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
    conn = _connect(sock_path) if os.path.exists(sock_path) else None
    if conn is None:
        return None
    with conn:
        _send(conn, {"v": PROTOCOL, "op": "stop"})
        msg, _ = _recv(conn)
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
