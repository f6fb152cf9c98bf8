"""The client side of ``railrec serve`` (:mod:`railrec.commands.serve`): the runtime
directory, the installation fingerprint, the messages, and :func:`forward`, which hands this
process's ``railrec analyze`` command line to a running server.

Light on purpose (standard library only): the console script (:mod:`railrec.commands.entry`)
calls :func:`forward` before it loads the CLI (typer builds its parameters with pydantic:
~0.15-0.3 s CPU per call).
"""

from __future__ import annotations

import json
import os
import socket
import stat
import struct
import sys
from pathlib import Path

from railrec.errors import RailrecError

SOCKET_NAME = "analyze.sock"
#: this process asked a server already (the console script's fast path, then the command)
TRIED = False
#: protocol version of the request/reply messages
PROTOCOL = 1
#: environment variables that are not part of the fingerprint (the server's own switches;
#: the import-time profile of the client)
OWN_VARS = ("RAILREC_SERVE", "RAILREC_SERVE_DIR", "PYTHONPROFILEIMPORTTIME")
#: prefixes/names of environment variables read at import time (part of the fingerprint)
IMPORT_TIME_VARS = ("RAILREC_", "NUMBA_", "OPENBLAS_", "OMP_", "MKL_", "PYTHON", "LC_", "LANG",
                    "XDG_CACHE_HOME", "HOME")
HEADER = struct.Struct("!I")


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


def package_dirs() -> list[str]:
    # find_spec does not run the subpackages (railrec.simulate would import numpy)
    # lazy: start-up (importlib.util, loaded by the CLI anyway)
    import importlib.util

    out = []
    for name in ("railrec", "railrec.analyzers", "railrec.simulate"):
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            out += list(spec.submodule_search_locations)
    return sorted(set(out))


def tree_stats(root: str, out: list) -> None:
    with os.scandir(root) as it:
        for e in sorted(it, key=lambda e: e.name):
            if e.name.startswith(".") or e.name == "__pycache__":
                continue
            if e.is_dir(follow_symlinks=False):
                tree_stats(e.path, out)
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
    for root in package_dirs():
        tree_stats(root, files)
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
def send_msg(conn: socket.socket, msg: dict, fds: list[int] | None = None) -> None:
    data = json.dumps(msg).encode()
    data = HEADER.pack(len(data)) + data
    if fds:
        n = socket.send_fds(conn, [data], fds)
        data = data[n:]
    conn.sendall(data)


def recv_msg(conn: socket.socket, want_fds: int = 0) -> tuple[dict | None, list[int]]:
    """One message (None at end of stream) and the file descriptors that came with it."""
    buf, fds = b"", []
    if want_fds:
        buf, fds, _, _ = socket.recv_fds(conn, 65536, want_fds)
    while len(buf) < HEADER.size or len(buf) < HEADER.size + HEADER.unpack(
            buf[:HEADER.size])[0]:
        chunk = conn.recv(65536)
        if not chunk:
            if buf:
                raise ConnectionError("truncated message")
            return None, fds
        buf += chunk
    n = HEADER.unpack(buf[:HEADER.size])[0]
    return json.loads(buf[HEADER.size:HEADER.size + n]), fds


def recv_msgs(conn: socket.socket):
    """The messages of a connection, one by one, until the peer closes it."""
    buf = b""
    while True:
        while len(buf) >= HEADER.size and len(buf) >= HEADER.size + HEADER.unpack(
                buf[:HEADER.size])[0]:
            n = HEADER.unpack(buf[:HEADER.size])[0]
            yield json.loads(buf[HEADER.size:HEADER.size + n])
            buf = buf[HEADER.size + n:]
        chunk = conn.recv(65536)
        if not chunk:
            return
        buf += chunk


def connect(path: Path) -> socket.socket | None:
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
    global TRIED
    if TRIED or os.environ.get("RAILREC_SERVE", "1") == "0":
        return None
    TRIED = True
    d = runtime_dir()
    sock_path = d / SOCKET_NAME
    if not os.path.exists(sock_path) or private_dir_problem(d) is not None:
        return None
    conn = connect(sock_path)
    if conn is None:
        return None
    # lazy: start-up (signal) on the server path only
    import signal

    with conn:
        try:
            send_msg(conn, {"v": PROTOCOL, "op": "analyze", "fingerprint": fingerprint(),
                         "argv": list(sys.argv), "cwd": os.getcwd(), "env": dict(os.environ)},
                  fds=[0, 1, 2])
        except OSError:
            return None
        sys.stdout.flush()
        sys.stderr.flush()
        pid, code = None, None
        msgs = recv_msgs(conn)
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
            print(f"railrec: error: {sock_path}: the analyze server's worker (pid {pid}) "
                  "ended without an exit code", file=sys.stderr)
            return 1
        return code
