"""Shared pieces of the files/input adversarial tests (tests/adversarial/test_io_*.py)."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import signal
import subprocess
import tempfile
import time
from functools import lru_cache
from pathlib import Path

from tests.conftest import SAMPLES, railrec_exe

NOBODY = 65534


@lru_cache(maxsize=4)
def _passage_bytes(long: bool) -> bytes:
    """A real passage file: the sample CSV imported (or a 20 s synthetic passage)."""
    from railrec.csvimport import read_csv
    from railrec.mcapio import write_passage
    from railrec.station import load_station

    d = Path(tempfile.mkdtemp(prefix="railrec-adv-"))
    try:
        if long:
            from tests.synthetic import synthetic_passage

            p = synthetic_passage(speed=1.5, seed=3, snr_db=30)
        else:
            p = read_csv(SAMPLES / "site-a.csv", load_station(SAMPLES / "site-a.toml"))
        write_passage(p, d / "p.mcap")
        return (d / "p.mcap").read_bytes()
    finally:
        shutil.rmtree(d)


def make_passage(path: Path, *, long: bool = False) -> Path:
    """Write a fresh copy of a small real passage (``long``: ~30 s, slower to analyze)."""
    path.write_bytes(_passage_bytes(long))
    return path


def run(*args, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """The real ``railrec`` console script, in a subprocess, with a hard timeout."""
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.run(railrec_exe() + [str(a) for a in args], capture_output=True,
                          text=True, timeout=timeout, env=env, **kw)


def one_line_error(res: subprocess.CompletedProcess, *fragments: str) -> str:
    """Assert a non-zero exit with a one-line ``railrec: error:`` message holding fragments."""
    err = res.stderr.strip()
    assert res.returncode != 0, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in err.splitlines() if ln.startswith("railrec: error:")]
    assert lines, res.stderr
    for ln in lines:
        assert ln.count("\n") == 0
    for frag in fragments:
        assert frag in err, (frag, err)
    return err


def is_locked(path: Path) -> bool:
    """True if another process holds the ``flock`` of the file ``path`` names now."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except OSError as err:
        return err.errno in (errno.EAGAIN, errno.EACCES)
    finally:
        os.close(fd)


def delete_while_locked(args: list, watch: Path, delete: list[Path],
                        attempts: int = 6) -> subprocess.CompletedProcess | None:
    """Start ``railrec *args``; freeze it (SIGSTOP) while it holds the lock of ``watch``
    before its rename; delete ``delete``; let it go on. Returns the finished process, or
    None if no attempt caught the window (the caller fails the test then).

    Deterministic once caught: a stopped process that still holds the lock of the inode
    the path names (the original inode) has not renamed yet.
    """
    original = {p: p.read_bytes() for p in delete}
    for _ in range(attempts):
        for p, data in original.items():
            p.write_bytes(data)
        ino = watch.stat().st_ino
        proc = subprocess.Popen(railrec_exe() + [str(a) for a in args], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True,
                                env=dict(os.environ, RERUN_ANALYTICS="0"))
        caught = False
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            if is_locked(watch):
                os.kill(proc.pid, signal.SIGSTOP)
                if is_locked(watch) and watch.stat().st_ino == ino:
                    for p in delete:
                        p.unlink()
                    caught = True
                os.kill(proc.pid, signal.SIGCONT)
                break
            time.sleep(0.0005)
        out, err = proc.communicate(timeout=300)
        if caught:
            return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    return None


@contextlib.contextmanager
def world_dir():
    """A temp directory every user can enter (pytest's tmp_path is private to root)."""
    d = Path(tempfile.mkdtemp(prefix="railrec-adv-", dir="/tmp"))
    os.chmod(d, 0o777)
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def run_cli_as(uid: int, args: list[str], timeout: float = 120) -> tuple[int, str]:
    """Run ``railrec.cli.main`` with ``args`` in a forked child with uid/gid ``uid``.

    The interpreter lives under /root (not reachable by other users), so the child is a
    fork of this process that drops its privileges for real (setgroups/setgid/setuid)
    before running the CLI. Returns (exit code, stderr).
    """
    import sys

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        code = 70
        try:
            os.close(r)
            os.dup2(w, 2)
            sys.stderr = os.fdopen(w, "w", buffering=1)  # not pytest's capture
            sys.stdout = open(os.devnull, "w")
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
            from railrec.cli import main

            sys.argv = ["railrec", *args]
            try:
                main()
                code = 0
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
        except BaseException:  # noqa: BLE001 - report anything on stderr
            import traceback

            traceback.print_exc()
            code = 71
        finally:
            sys.stderr.flush()
            os._exit(code)
    os.close(w)
    chunks = []
    deadline = time.monotonic() + timeout
    with os.fdopen(r, "rb") as f:
        while True:
            b = f.read(65536)
            if not b:
                break
            chunks.append(b)
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                break
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), b"".join(chunks).decode(errors="replace")


def is_root() -> bool:
    return os.geteuid() == 0
