"""Shared pieces of the files/input adversarial tests (tests/adversarial/test_io_*.py)."""

from __future__ import annotations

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


#: run a command as root without the capabilities that bypass file permissions, so that
#: a 0000-mode file is unreadable (the interpreter under /root stays reachable)
NO_DAC = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


def can_drop_dac() -> bool:
    return os.geteuid() == 0 and shutil.which("setpriv") is not None


def run_without_dac(args: list, timeout: float = 300) -> subprocess.CompletedProcess:
    """``args`` (a full command line) as root without CAP_DAC_OVERRIDE/READ_SEARCH."""
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.run(NO_DAC + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def rewrite_metadata(src: Path, dst: Path, name: str, update) -> None:
    """Copy a passage record by record with the mcap library; ``update(d)`` changes the
    string map of the metadata record ``name`` in place."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metas = list(reader.iter_metadata())
        msgs = list(reader.iter_messages())
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start(profile="", library="test")
        sid = {k: w.register_schema(s.name, s.encoding, s.data)
               for k, s in summary.schemas.items()}
        cid = {k: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id],
                                     dict(c.metadata)) for k, c in summary.channels.items()}
        for md in metas:
            d = dict(md.metadata)
            if md.name == name:
                update(d)
            w.add_metadata(md.name, d)
        for _, ch, m in msgs:
            w.add_message(cid[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()


def is_root() -> bool:
    return os.geteuid() == 0
