"""Batch re-analysis of passage archives, on one machine or on a Dask cluster.

:func:`run_batch` finds every passage file under an archive directory
(:func:`discover`), runs a :class:`railrec.analysis.Pipeline` on each of them
and collects one :class:`~railrec.analysis.AnalyzeOutcome` per file.

Engines
-------
``local``
    ``jobs == 1`` runs in this process; ``jobs > 1`` uses a process pool whose
    workers each build one ``Pipeline`` at start-up and then process many files
    (no interpreter start per file).
``dask``
    ``dask.distributed``: a ``Client`` connected to ``scheduler`` (a real
    cluster) or, without an address, a ``LocalCluster`` with ``jobs`` worker
    processes. Workers open the files by path, so every worker must see the
    archive at the same path (shared filesystem). Each worker process caches
    one ``Pipeline`` per configuration. Tasks are chunks of files; the workers
    report each file as it is done on a Dask event topic
    (:data:`DASK_PROGRESS_TOPIC`), so the progress moves per file.

Both engines call the same ``Pipeline.process`` on the same files, so their
results are identical. ``Pipeline.process`` holds a per-file lock while it
reads, decides and rewrites a file, and writes through a temporary file +
``fsync`` + ``os.replace``: concurrent batches never double-write a file and a
killed batch leaves every file in its old or its new state.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Literal, Mapping, Sequence

from railrec.executor import pid_alive
from railrec.errors import RailrecError
from railrec.log import logger
from railrec.files import open_regular
from railrec.executor import watch_parent
from railrec.executor import pool_context as _context

if TYPE_CHECKING:  # pragma: no cover
    from railrec.analysis import AnalyzeOutcome, Pipeline

PASSAGE_SUFFIX = ".mcap"
#: prefix of the temporary files written by :func:`railrec.mcapio.atomic_output`
TMP_PREFIX = ".railrec-tmp-"
#: a temporary file older than this is stale even if its writer's pid looks alive (s)
TMP_MAX_AGE_S = 3600.0

Engine = Literal["local", "dask"]
ENGINES: tuple[str, ...] = ("local", "dask")


class BatchError(RailrecError):
    """Invalid batch request (no such archive, unknown engine, bad scheduler address, ...)."""


# ================================================================ discovery
def iter_passage_files(root: str | Path) -> Iterator[str]:
    """Yield every passage file (``*.mcap``) under ``root``, recursively, in sorted order.

    Hidden files and directories (name starting with ``.``) are skipped; the
    temporary files of crash-safe writes are hidden and never end in ``.mcap``.

    Parameters
    ----------
    root : str or Path — archive directory, or a single passage file

    Raises
    ------
    BatchError — ``root`` does not exist
    """
    root = os.path.abspath(os.fspath(root))
    if os.path.isfile(root):
        yield root
        return
    if not os.path.isdir(root):
        if os.path.lexists(root):  # a FIFO, a device, a broken link: say what it is

            os.close(open_regular(root, BatchError))
        raise BatchError("no such archive directory", root)
    stack = [root]
    while stack:
        d = stack.pop()
        try:
            with os.scandir(d) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError as err:
            logger.warning("cannot list %s: %s", d, err.strerror)
            continue
        subdirs = []
        for e in entries:
            if e.name.startswith("."):
                continue
            try:
                if e.is_dir(follow_symlinks=False):
                    subdirs.append(e.path)
                elif e.name.endswith(PASSAGE_SUFFIX) and e.is_file():
                    yield e.path
            except OSError:
                continue
        stack.extend(reversed(subdirs))


def discover(root: str | Path) -> list[str]:
    """All passage files under ``root`` (absolute paths, sorted). See :func:`iter_passage_files`."""
    return list(iter_passage_files(root))


def _lock_free(path: str) -> bool:
    """True if nobody holds the ``flock`` of ``path`` right now (False if held or unreadable)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno in (errno.EAGAIN, errno.EACCES):
            return False
        raise
    finally:
        os.close(fd)  # releases the lock if we got it
    return True


def stale_temp_files(root: str | Path, now: float | None = None) -> list[str]:
    """Temporary files of interrupted railrec writes under ``root`` that nobody owns any more.

    A temp file ``.railrec-tmp-<name>.<pid>.<ns>`` is stale when its writer
    process is gone and the lock of its target ``<name>`` is free, or when it
    is older than :data:`TMP_MAX_AGE_S` (writes take milliseconds).
    """
    root = os.path.abspath(os.fspath(root))
    now = time.time() if now is None else now
    out: list[str] = []
    if os.path.isfile(root):
        root = os.path.dirname(root)
    for d, dirs, files in os.walk(root):
        dirs[:] = [x for x in dirs if not x.startswith(".")]
        for name in files:
            if not name.startswith(TMP_PREFIX):
                continue
            full = os.path.join(d, name)
            try:
                age = now - os.stat(full).st_mtime
            except OSError:
                continue
            parts = name[len(TMP_PREFIX):].rsplit(".", 2)
            target, pid = (parts[0], int(parts[1])) if len(parts) == 3 and parts[1].isdigit() \
                else (None, None)
            if age > TMP_MAX_AGE_S:
                out.append(full)
            elif pid is not None and not pid_alive(pid) and target is not None:
                tpath = os.path.join(d, target)
                if not os.path.exists(tpath) or _lock_free(tpath):
                    out.append(full)
    return sorted(out)


def _temp_dirs(roots: Sequence[str | Path]) -> list[str]:
    """The directory trees :func:`clean_temp_files` must search for the given batch roots.

    A directory root is searched as a whole, a file root through its directory (as
    :func:`stale_temp_files` does); each tree once, and none that lies inside another one
    (the search is recursive): a batch given a list of 1000 files in 10 directories
    searches 10 directories, not 1000 times.
    """
    dirs = set()
    for r in roots:
        full = os.path.abspath(os.fspath(r))
        if os.path.isfile(full):
            full = os.path.dirname(full)
        elif not os.path.isdir(full):
            continue
        dirs.add(full)
    def covered(d: str, k: str) -> bool:  # the walk of k reaches d (it skips hidden dirs)
        if d == k:
            return True
        rel = os.path.relpath(d, k)
        return not rel.startswith("..") and not any(x.startswith(".") for x in rel.split(os.sep))

    out: list[str] = []
    for d in sorted(dirs, key=lambda x: (len(x), x)):
        if not any(covered(d, k) for k in out):
            out.append(d)
    return sorted(out)


def clean_temp_files(root: str | Path) -> list[str]:
    """Remove the stale temp files under ``root`` (see :func:`stale_temp_files`); return them."""
    removed = []
    for p in stale_temp_files(root):
        try:
            os.unlink(p)
            removed.append(p)
            logger.info("removed stale temporary file %s", p)
        except FileNotFoundError:
            pass
        except OSError as err:
            logger.warning("cannot remove stale temporary file %s: %s", p, err.strerror)
    return removed


# ============================================================ up-to-date cache
CACHE_NAME = ".railrec-batch-cache.sqlite"


class UpToDateCache:
    """Remembers which files were up to date for which pipeline, by file identity.

    Like git's index: an entry (path, pipeline key) -> (inode, size, mtime_ns, ctime_ns) is
    written only after ``Pipeline.process`` confirmed (or made) the file up to date. A
    re-run skips a file whose identity still matches without opening it; any rewrite of a
    file (``os.replace`` gives a new inode and ctime) or another pipeline (versions,
    configuration, calibration, railrec version) misses the cache and gets the full
    provenance check. One SQLite file per archive directory, hidden
    (``.railrec-batch-cache.sqlite``); ``--verify`` ignores it; deleting it is always safe.

    A second table maps a *request key* (analyzer names, settings, calibration file and
    the identity of every installed railrec/analyzer source file) to the pipeline key, so
    that a re-run of an unchanged archive need not even import the analyzers.

    A third table remembers *known-bad* files: (path, pipeline key) -> the identity the file
    had when it failed and the error. A re-run skips such a file while its identity (inode,
    size, mtime, ctime) is unchanged and reports it as failed with the remembered error
    (``--retry-failed``, ``--force`` and ``--verify`` retry it; any change of the file does
    too). Failures that may be passing (a lost worker, a failed commit, an OS error) are not
    remembered (:func:`_remember_failure`).
    """

    def __init__(self, root: str):
        self.path = os.path.join(root, CACHE_NAME)
        self.key: str | None = None
        self.entries: dict[str, tuple[int, int, int, int]] = {}
        self.updates: dict[str, tuple[int, int, int, int] | None] = {}
        self.bad: dict[str, tuple[tuple[int, int, int, int], str]] = {}
        self.bad_updates: dict[str, tuple[tuple[int, int, int, int], str]] = {}
        self.ok = True

    def _connect(self) -> Any:
        # lazy: start-up (sqlite3)
        import sqlite3

        from railrec.safety import refuse_symlinked_db

        refuse_symlinked_db(self.path, "batch cache")  # a planted link must not be written
        con = sqlite3.connect(self.path, timeout=30)
        try:
            refuse_symlinked_db(self.path, "batch cache")  # swapped in while SQLite opened it
        except RailrecError:
            con.close()
            raise
        con.execute("CREATE TABLE IF NOT EXISTS files (path TEXT NOT NULL, pipeline TEXT NOT "
                    "NULL, ino INTEGER, size INTEGER, mtime_ns INTEGER, ctime_ns INTEGER, "
                    "PRIMARY KEY (path, pipeline))")
        con.execute("CREATE TABLE IF NOT EXISTS requests (request TEXT PRIMARY KEY, "
                    "pipeline TEXT NOT NULL, fingerprint TEXT)")
        con.execute("CREATE TABLE IF NOT EXISTS failed (path TEXT NOT NULL, pipeline TEXT NOT "
                    "NULL, ino INTEGER, size INTEGER, mtime_ns INTEGER, ctime_ns INTEGER, "
                    "error TEXT, PRIMARY KEY (path, pipeline))")
        return con

    def _safe(self, fn: Callable[[Any], Any], what: str) -> Any:
        # lazy: start-up (sqlite3)
        import sqlite3

        if not self.ok:
            return None
        for attempt in (0, 1):
            try:
                con = self._connect()
                try:
                    with con:
                        return fn(con)
                finally:
                    con.close()
            except sqlite3.DatabaseError as err:
                if attempt == 0 and "not a database" in str(err):
                    with contextlib.suppress(OSError):  # a damaged cache is rebuilt
                        os.unlink(self.path)
                    continue
                logger.warning("batch cache %s: cannot %s (%s); checking files instead",
                               self.path, what, err)
            except Exception as err:  # noqa: BLE001 - a broken cache only costs speed
                logger.warning("batch cache %s: cannot %s (%s); checking files instead",
                               self.path, what, err)
            self.ok = False
            return None
        return None

    def load(self, key: str) -> None:
        """Load the entries recorded for pipeline ``key``."""
        self.key = key
        rows = self._safe(lambda con: con.execute(
            "SELECT path, ino, size, mtime_ns, ctime_ns FROM files WHERE pipeline = ?",
            (key,)).fetchall(), "read") or []
        self.entries = {p: (a, b, c, d) for p, a, b, c, d in rows}
        bad = self._safe(lambda con: con.execute(
            "SELECT path, ino, size, mtime_ns, ctime_ns, error FROM failed WHERE pipeline = ?",
            (key,)).fetchall(), "read") or []
        self.bad = {p: ((a, b, c, d), e or "") for p, a, b, c, d, e in bad}

    def request(self, request: str) -> tuple[str, Any] | None:
        """(pipeline key, fingerprint) recorded for a request key, or None."""
        row = self._safe(lambda con: con.execute(
            "SELECT pipeline, fingerprint FROM requests WHERE request = ?",
            (request,)).fetchone(), "read")
        return None if row is None else (row[0], json.loads(row[1] or "null"))

    def fresh(self, path: str) -> bool:
        ident = self.entries.get(path)
        return ident is not None and ident == _identity(path)

    def known_bad(self, path: str) -> str | None:
        """The remembered error if ``path`` failed before and has not changed since, else None."""
        hit = self.bad.get(path)
        return hit[1] if hit is not None and hit[0] == _identity(path) else None

    def record(self, path: str, ident: tuple[int, int, int, int] | None) -> None:
        self.updates[path] = ident

    def record_bad(self, path: str, ident: tuple[int, int, int, int], error: str) -> None:
        """Remember that ``path`` (with identity ``ident``) failed with ``error``."""
        self.updates[path] = None
        self.bad_updates[path] = (ident, error)

    def save(self, request: str | None = None, fingerprint: Any = None) -> None:
        key = self.key

        def write(con: Any) -> None:
            con.executemany("DELETE FROM files WHERE path = ?", [(p,) for p in self.updates])
            con.executemany("DELETE FROM failed WHERE path = ?", [(p,) for p in self.updates])
            con.executemany("INSERT INTO files VALUES (?, ?, ?, ?, ?, ?)",
                            [(p, key, *i) for p, i in self.updates.items() if i is not None])
            con.executemany("INSERT INTO failed VALUES (?, ?, ?, ?, ?, ?, ?)",
                            [(p, key, *i, e) for p, (i, e) in self.bad_updates.items()])
            if request is not None:
                con.execute("INSERT OR REPLACE INTO requests VALUES (?, ?, ?)",
                            (request, key, json.dumps(fingerprint, default=str)))

        if key is not None and (self.updates or request is not None):
            self._safe(write, "update")


#: failures that may pass on a retry of the unchanged file (not remembered as known-bad)
_PASSING_FAILURES = ("commit failed", "worker failed", "dask task failed", "[Errno",
                     "MemoryError", "OSError", "LockedError", "locked by", "Timeout")


def _remember_failure(error: str | None) -> bool:
    """True if a failure says something about the file itself (corrupt, truncated, foreign,
    an analyzer that fails on its content), False if it may pass on a retry (a lost worker,
    a failed commit, a full disk, a lock, an OS error)."""
    return bool(error) and not any(m in error for m in _PASSING_FAILURES)


def pipeline_key(pipe: "Pipeline") -> str:
    """Digest of everything that decides up-to-date-ness besides the file itself."""
    # lazy: start-up (hashlib)
    import hashlib

    from railrec import __version__

    text = json.dumps([pipe.fingerprint(), getattr(pipe, "calibration_digest", None),
                       getattr(pipe, "explicit", None), list(getattr(pipe, "order", [])),
                       __version__], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _source_dirs() -> list[str] | None:
    """Directories of railrec and of every installed analyzer plugin (found without importing
    the plugins), or None if one cannot be located."""
    # lazy: start-up (importlib.metadata, array, base64 and 18 more)
    import importlib.util
    from importlib.metadata import entry_points

    mods = {"railrec", "railrec.analyzers", "railrec.simulate", "railrec.schemas"}
    for ep in entry_points(group="railrec.analyzers"):
        mod = ep.value.split(":")[0]
        mods.add(mod.rpartition(".")[0] or mod)
    dirs: set[str] = set()
    for m in sorted(mods):
        try:
            spec = importlib.util.find_spec(m)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            if m.startswith("railrec."):
                continue
            return None
        locs = list(spec.submodule_search_locations or [])
        if not locs and spec.origin:
            locs = [spec.origin]
        dirs.update(os.path.abspath(x) for x in locs)
    return sorted(dirs)


def request_key(names: Sequence[str] | None, settings: Mapping[str, Any],
                calibration: str | None) -> str | None:
    """Digest of a batch request and of the installed code (every file's size and mtime),
    or None when the code cannot be located. Any change of code, names, settings or the
    calibration file gives another key."""
    # lazy: start-up (hashlib, importlib.metadata, array and 19 more)
    import hashlib
    from importlib.metadata import entry_points

    from railrec import __version__

    dirs = _source_dirs()
    if dirs is None:
        return None
    code: list[Any] = [sorted((ep.name, ep.value) for ep in
                              entry_points(group="railrec.analyzers"))]
    for d in dirs:
        if os.path.isfile(d):
            st = os.stat(d)
            code.append((d, st.st_size, st.st_mtime_ns))
            continue
        for base, sub, files in os.walk(d):
            sub[:] = sorted(x for x in sub if x != "__pycache__")
            for f in sorted(files):
                if f.endswith((".pyc", ".pyo")):
                    continue
                full = os.path.join(base, f)
                try:
                    st = os.stat(full)
                except OSError:
                    continue
                code.append((full, st.st_size, st.st_mtime_ns))
    calib = None
    if calibration is not None:
        try:
            calib = hashlib.sha256(Path(calibration).read_bytes()).hexdigest()
        except OSError:
            return None
    text = json.dumps([list(names) if names is not None else None, settings, calib,
                       __version__, sys.version, code], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


# ================================================================== results
@dataclass
class BatchResult:
    """Outcome of a batch run.

    Parameters
    ----------
    outcomes : list of AnalyzeOutcome — one per file, in discovery order
    seconds : float — wall-clock time of the run in s (discovery included)
    engine : str — ``local`` or ``dask``
    jobs : int — worker processes
    pipeline : dict — ``Pipeline.fingerprint()`` (analyzer versions and configs)
    removed_temp_files : list of str — stale temp files cleaned up before/after the run
    known_bad : list of str — failed files not retried: unchanged since they failed with
        the same pipeline (they are also among the failed outcomes, with the remembered error)
    """

    outcomes: list[Any]
    seconds: float
    engine: str = "local"
    jobs: int = 1
    pipeline: dict[str, Any] = field(default_factory=dict)
    removed_temp_files: list[str] = field(default_factory=list)
    known_bad: list[str] = field(default_factory=list)
    #: the ``--verdict`` selection (railrec/verdicts.py), None without one: ``verdict`` (the
    #: terms), ``candidates`` (files found), ``selected``, ``unreadable`` (paths, not selected)
    selection: dict[str, Any] | None = None

    def _count(self, status: str) -> int:
        return sum(1 for o in self.outcomes if o.status == status)

    @property
    def processed(self) -> int:
        return self._count("processed")

    @property
    def skipped(self) -> int:
        return self._count("skipped")

    @property
    def failed(self) -> int:
        return self._count("failed")

    @property
    def total(self) -> int:
        return len(self.outcomes)

    @property
    def rate(self) -> float:
        """Passages per second over the whole run."""
        return self.total / self.seconds if self.seconds > 0 else float("inf")

    @property
    def analysed_rate(self) -> float:
        """Analysed (processed) passages per second of the run; skipped files do not count."""
        return self.processed / self.seconds if self.seconds > 0 else 0.0

    @property
    def failures(self) -> list[tuple[str, str]]:
        """(path, reason) of every failed file."""
        return [(o.path, o.error or "unknown error") for o in self.outcomes if o.status == "failed"]

    @property
    def ok(self) -> bool:
        return self.failed == 0

    def to_dict(self) -> dict[str, Any]:
        return {"processed": self.processed, "skipped": self.skipped, "failed": self.failed,
                "total": self.total, "seconds": round(self.seconds, 6),
                "passages_per_s": round(self.rate, 3) if self.seconds > 0 else None,
                "analysed_per_s": round(self.analysed_rate, 3),
                "known_bad": self.known_bad,
                "engine": self.engine, "jobs": self.jobs, "pipeline": self.pipeline,
                "failures": [{"path": p, "reason": r} for p, r in self.failures],
                "removed_temp_files": self.removed_temp_files,
                "outcomes": [asdict(o) for o in self.outcomes],
                **({"selection": self.selection} if self.selection is not None else {})}


# ================================================================= progress
class Progress:
    """Progress with ETA: a rich bar on a terminal, plain log lines otherwise.

    The bar counts the files that are checked in this run, one step per file as a worker
    finishes it (:meth:`file_done`, sent before its pool chunk's group commit; the chunk's
    results, :meth:`update`, then only correct a status that changed, e.g. a failed commit).
    Files decided from the archive's cache
    without opening them (up to date, or known bad) are counted apart (:meth:`cached`): they
    are neither on the bar nor in the rate. The rate is *analysed* passages per second
    (files an analyzer ran on); files found up to date count as done but not in the rate.

    Parameters
    ----------
    total : int — number of files
    stream : file — where to draw/print (default ``sys.stderr``)
    tty : bool or None — force the mode (None: ``stream.isatty()``)
    interval_s : float or None — minimum time between plain lines in s (None:
        ``RAILREC_PROGRESS_INTERVAL_S`` from the environment, else 2)
    enabled : bool — False: print nothing
    on_change : callable, optional — called with :meth:`snapshot` after every update
    """

    def __init__(self, total: int, stream: Any = None, tty: bool | None = None,
                 interval_s: float | None = None, enabled: bool = True,
                 on_change: Callable[[dict[str, Any]], None] | None = None):
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(self.stream.isatty()) if tty is None else tty
        if interval_s is None:
            try:
                interval_s = float(os.environ.get("RAILREC_PROGRESS_INTERVAL_S", "2"))
            except ValueError:
                interval_s = 2.0
        self.interval_s = interval_s
        self.enabled = enabled and total > 0
        self.on_change = on_change
        self.done = 0
        self.counts = {"processed": 0, "skipped": 0, "failed": 0}
        self.from_cache = 0  # up to date by the cache
        self.known_bad = 0  # failed before, unchanged, not retried
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._early: dict[str, str] = {}  # path -> status counted by file_done, no result yet
        self._final: set[str] = set()  # paths whose result (update) was counted
        self._rich: Any = None
        self._task: Any = None

    @property
    def work_total(self) -> int:
        """Files checked in this run (the bar's length)."""
        return self.total - self.from_cache - self.known_bad

    @property
    def work_done(self) -> int:
        return self.done - self.from_cache - self.known_bad

    def snapshot(self) -> dict[str, Any]:
        """Counts, analysed passages/s and ETA (s; None before the first checked file)."""
        elapsed = time.perf_counter() - self.t0
        rate = self.counts["processed"] / elapsed if elapsed > 0 else 0.0
        left = self.work_total - self.work_done
        eta = (left * elapsed / self.work_done if self.work_done > 0 else None) if left else 0.0
        return {"done": self.done, "total": self.total, "checked": self.work_done,
                "to_check": self.work_total, "processed": self.counts["processed"],
                "skipped": self.counts["skipped"], "failed": self.counts["failed"],
                "from_cache": self.from_cache, "known_bad": self.known_bad,
                "elapsed_s": elapsed, "analysed_per_s": rate, "eta_s": eta}

    def __enter__(self) -> "Progress":
        self.t0 = time.perf_counter()
        if self.enabled and self.tty:
            # lazy: start-up (rich.console)
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress,
                                       TextColumn, TimeElapsedColumn, TimeRemainingColumn)

            self._rich = RichProgress(
                TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[note]}"),
                TextColumn("{task.fields[processed]} analysed, {task.fields[rate]:.1f}/s"),
                TextColumn("{task.fields[skipped]} up to date"),
                TextColumn("[red]{task.fields[failed]} failed"),
                TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                console=Console(file=self.stream), transient=False)
            self._rich.start()
            self._task = self._rich.add_task("batch", total=self.total, rate=0.0, failed=0,
                                             processed=0, skipped=0, note="starting…")
        return self

    def cached(self, outcome: Any, known_bad: bool = False) -> None:
        """Count a file decided from the cache (up to date, or ``known_bad``) without opening it."""
        self.done += 1
        self.counts[outcome.status] = self.counts.get(outcome.status, 0) + 1
        if known_bad:
            self.known_bad += 1
        else:
            self.from_cache += 1
        self._changed(None)

    def file_done(self, path: str, status: str) -> None:
        """Count a file as a worker finishes it (``status`` processed/skipped/failed), before
        its result arrives with its pool chunk; ignored once its result was counted."""
        if path in self._final or path in self._early:
            return
        self._early[path] = status
        self.done += 1
        self.counts[status] = self.counts.get(status, 0) + 1
        self._changed(None, early=True)

    def update(self, outcome: Any) -> None:
        """Count the result of a file checked (analysed, up to date, or failed) in this run."""
        self._final.add(outcome.path)
        early = self._early.pop(outcome.path, None)
        if early is None:
            self.done += 1
        elif early == outcome.status:  # already on the bar: only a failure's message to print
            if outcome.status == "failed":
                self._changed(outcome, notify=False)
            return
        else:
            self.counts[early] -= 1
        self.counts[outcome.status] = self.counts.get(outcome.status, 0) + 1
        self._changed(outcome)

    def _note(self) -> str:
        parts = []
        if self.from_cache:
            parts.append(f"{self.from_cache} up to date (cache)")
        if self.known_bad:
            parts.append(f"{self.known_bad} known bad")
        return f"[dim]+{', '.join(parts)}[/dim]" if parts else ""

    def _changed(self, outcome: Any, early: bool = False, notify: bool = True) -> None:
        snap = self.snapshot()
        if self.on_change is not None and notify:
            self.on_change(snap)
        if not self.enabled:
            return
        if self._rich is not None:
            if not notify:
                return
            note = self._note() if self.work_done > 0 or not self.work_total else \
                f"starting… {self._note()}"
            self._rich.update(self._task, total=self.work_total, completed=self.work_done,
                              rate=snap["analysed_per_s"], failed=self.counts["failed"],
                              processed=self.counts["processed"],
                              skipped=self.counts["skipped"] - self.from_cache, note=note)
            return
        if outcome is None and not early:  # decided from the cache: in the next/last line
            return
        if outcome is not None and outcome.status == "failed":
            err = outcome.error or "unknown error"
            msg = err if err.startswith(outcome.path) else f"{outcome.path}: {err}"
            print(f"batch: failed {msg}", file=self.stream, flush=True)
        if not notify:
            return
        now = time.perf_counter()
        if now - self._last >= self.interval_s or self.work_done == self.work_total:
            self._last = now
            self._line(snap)

    def _line(self, snap: dict[str, Any]) -> None:
        eta = snap["eta_s"]
        n, m = snap["checked"], snap["to_check"]
        extra = []
        if self.from_cache:
            extra.append(f"{self.from_cache} up to date by cache")
        if self.known_bad:
            extra.append(f"{self.known_bad} known bad")
        if m == 0:
            print(f"batch: nothing to check ({', '.join(extra)})", file=self.stream, flush=True)
            return
        print(f"batch: {n}/{m} checked ({100 * n / m if m else 100:.0f} %) "
              f"analysed={snap['processed']} up-to-date={snap['skipped'] - self.from_cache} "
              f"failed={snap['failed'] - self.known_bad} "
              f"{snap['analysed_per_s']:.1f} analysed/s "
              f"ETA {'-' if eta is None else f'{eta:.0f}'} s"
              + (f" (+{', '.join(extra)})" if extra else ""), file=self.stream, flush=True)

    def __exit__(self, *exc: Any) -> None:
        if self._rich is not None:
            self._rich.update(self._task, note=self._note())
            self._rich.stop()
        elif self.enabled and self.work_total == 0 and self.done:  # all decided by the cache
            self._line(self.snapshot())


# ================================================================== workers
_WORKER: dict[str, Any] = {}
_LOCAL = threading.local()


def _pipeline_key(names: Sequence[str] | None, settings: Mapping[str, Any] | None,
                  calibration: str | None) -> str:
    return json.dumps([list(names) if names is not None else None, settings or {}, calibration],
                      sort_keys=True, default=str)


def _watch_parent(parent_pid: int) -> None:
    """Exit this worker when the batch process is gone (:func:`railrec.executor.watch_parent`)."""
    watch_parent(parent_pid)


def _init_worker(names: list[str] | None, settings: dict[str, dict[str, Any]] | None,
                 calibration: str | None, parent_pid: int, progress_queue: Any = None) -> None:
    """Pool initializer: this worker's ``Pipeline``; ``progress_queue`` (a multiprocessing
    queue, optional) receives ``(path, status)`` as each file of a task is done."""
    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import Pipeline

    _watch_parent(parent_pid)
    _WORKER["pipeline"] = Pipeline(names, settings, calibration)
    _WORKER["progress"] = progress_queue


def _identity(path: str) -> tuple[int, int, int, int] | None:
    """(inode, size, mtime_ns, ctime_ns) of a file, or None."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _process_one(pipe: "Pipeline", path: str, force: bool) -> tuple[Any, Any]:
    """Process one file; also return its identity if it is now up to date for ``pipe``.

    A skipped file counts only if it did not change while it was checked; a processed
    file's identity is taken right after its rewrite (the lock is just released; another
    writer would first have to re-analyse it).
    """
    before = _identity(path)
    o = pipe.process(path, force=force)
    after = _identity(path)  # of a failed file: remembered as known-bad (run_batch)
    if o.status == "skipped" and before != after:
        after = None
    return o, after


def _process_group(pipe: "Pipeline", paths: list[str], force: bool,
                   on_file: Callable[[str, str], None] | None = None) -> list[tuple[Any, Any]]:
    """Like :func:`_process_one` for a group committed with one filesystem sync
    (:meth:`Pipeline.process_many`); ``on_file(path, status)`` as each file is done."""
    before = {p: _identity(p) for p in paths}
    outs = pipe.process_many(paths, force=force) if on_file is None else \
        pipe.process_many(paths, force=force, on_file=on_file)
    pairs = []
    for o in outs:
        after = _identity(o.path)  # of a failed file: remembered as known-bad (run_batch)
        if o.status == "skipped" and before.get(o.path) != after:
            after = None
        pairs.append((o, after))
    return pairs


def worker_process(paths: list[str], force: bool) -> list[Any]:
    """Pool task: process ``paths`` with this worker's ``Pipeline`` (built by the pool's
    initializer :func:`init_worker`); (outcome, identity) pairs."""
    pipe = _WORKER["pipeline"]
    q = _WORKER.get("progress")
    return _process_group(pipe, paths, force,
                          None if q is None else (lambda p, status: q.put((p, status))))




#: the Dask event topic on which workers report each file as it is done (``[run id, path,
#: status]``): concurrent batches on one scheduler share it, each reads its own run id; the
#: scheduler keeps the last ``distributed.admin.low-level-log-length`` events of a topic
DASK_PROGRESS_TOPIC = "railrec-batch-progress"


def dask_process(paths: list[str], names: list[str] | None,
                 settings: dict[str, dict[str, Any]] | None, calibration: str | None,
                 force: bool, progress: str | None = None) -> list[dict[str, Any]]:
    """Dask task: process ``paths`` with this worker's cached ``Pipeline``; outcomes as dicts.

    ``progress`` (a run id, optional): log ``[progress, path, status]`` on
    :data:`DASK_PROGRESS_TOPIC` as each file is done (the batch's bar moves per file, not per
    task)."""
    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import Pipeline

    key = _pipeline_key(names, settings, calibration)
    cache = getattr(_LOCAL, "pipelines", None)
    if cache is None:
        cache = _LOCAL.pipelines = {}
    pipe = cache.get(key)
    if pipe is None:
        pipe = cache[key] = Pipeline(names, settings, calibration)
    on_file = None
    if progress is not None:
        # lazy: start-up (distributed)
        from distributed import get_worker

        worker = get_worker()

        def on_file(path: str, status: str) -> None:
            worker.log_event(DASK_PROGRESS_TOPIC, [progress, path, status])

    return [(asdict(o), ident) for o, ident in _process_group(pipe, list(paths), force, on_file)]


def _chunks(items: Sequence[str], size: int) -> list[list[str]]:
    return [list(items[i:i + size]) for i in range(0, len(items), size)]


def _pool_chunks(items: Sequence[str], workers: int) -> list[list[str]]:
    """Chunks for the pool: each worker's first chunk is small (at most 4 files), so that the
    first results (and the progress line) arrive after a few passages instead of 16; the
    rest as :func:`_chunk_size` says. Every file is in exactly one chunk, in order."""
    size = _chunk_size(len(items), workers)
    first = min(size, 4)
    head = list(items[: first * workers])
    return _chunks(head, first) + _chunks(items[len(head):], size)


def _chunk_size(n: int, workers: int, max_size: int = 16) -> int:
    """Files per task: big enough to amortise task overhead, small enough to balance load."""
    return max(1, min(max_size, n // max(1, workers * 8)))


def _known_bad(path: str, error: str) -> Any:
    """The outcome of a known-bad file: failed, with the error it failed with, not retried."""
    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import AnalyzeOutcome

    return AnalyzeOutcome(path=path, status="failed", error=error or f"{path}: failed before")


def _failed(path: str, reason: str) -> Any:
    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import AnalyzeOutcome

    return AnalyzeOutcome(path=path, status="failed", error=f"{path}: {reason}")


# ================================================================== engines
def _run_inprocess(pipe: "Pipeline", paths: Sequence[str], force: bool,
                   on_outcome: Callable[[Any], None],
                   on_file: Callable[[str, str], None] | None = None) -> list[Any]:
    out = []
    for group in _chunks(paths, 8):
        for o, ident in _process_group(pipe, group, force, on_file):
            out.append((o, ident))
            on_outcome(o)
    return out


def _preload_modules(names: list[str] | None) -> list[str]:
    """Modules the forkserver imports once, so that every worker starts with them loaded.

    railrec's I/O and framework, numpy/scipy, numba (analyzers' compiled kernels), the
    module of every requested (None: installed) analyzer and :mod:`railrec._forkserver`, which
    imports :mod:`railrec._warm` there when one of them has a
    :meth:`~railrec.analysis.Analyzer.warm_up` (e.g. a numba kernel run once on a tiny dummy
    problem, so that workers inherit the loaded machine code). The analyzers go to the
    forkserver in ``RAILREC_WARM_UP``; their classes are loaded there, not here (the forkserver
    imports them while this process goes on). A module that cannot be imported is skipped by
    the forkserver.
    """
    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import available

    mods = ["numpy", "scipy.fft", "scipy.signal", "scipy.linalg", "numba", "railrec.analysis",
            "railrec.mcapio", "railrec.batch"]
    eps = available()
    wanted = names if names is not None else list(eps)
    warm = []
    for name in wanted:
        ep = eps.get(name)
        if ep is not None:
            mods.append(ep.value.split(":")[0].strip())
            warm.append(name)
    if warm:
        os.environ["RAILREC_WARM_UP"] = ",".join(warm)  # read by railrec._forkserver
        mods.append("railrec._forkserver")
    return list(dict.fromkeys(mods))


def pool_context(names: list[str] | None) -> Any:
    """The multiprocessing context of the worker pool; starts its forkserver (Linux) now
    (:func:`railrec.executor.pool_context` with the preload list :func:`_preload_modules`).

    The forkserver is started without waiting for it: it imports and warms the preload
    modules (~1 s) while the caller goes on (discovery, up-to-date checks, building its own
    ``Pipeline``). Calling it again is cheap (the server of this process keeps running; its
    preload list is the first one set). One BLAS thread per worker (set before the server
    starts, which passes its environment on to every worker).
    """
    return _context(_preload_modules(names), start="forkserver")




def _run_pool(paths: Sequence[str], jobs: int, names: list[str] | None,
              settings: dict[str, dict[str, Any]] | None, calibration: str | None,
              force: bool, on_outcome: Callable[[Any], None],
              on_file: Callable[[str, str], None] | None = None) -> list[Any]:
    # lazy: start-up (queue, heapq)
    import queue as _queue

    from railrec.executor import ProcessPool

    ctx = pool_context(names)
    results: dict[str, Any] = {}
    chunks = _pool_chunks(paths, jobs)
    # the workers report every file as it is done (progress moves per passage, not per chunk)
    q = ctx.Queue() if on_file is not None else None

    def drain() -> None:
        while q is not None:
            try:
                path, status = q.get_nowait()
            except (_queue.Empty, OSError, EOFError, ValueError):
                return
            on_file(path, status)

    with ProcessPool(jobs, ctx, initializer=_init_worker,
                     initargs=(names, settings, calibration, os.getpid(), q)) as ex:
        pending = {ex.submit(worker_process, c, force): c for c in chunks}
        while pending:
            done, _ = wait(pending, timeout=None if q is None else 0.1,
                           return_when=FIRST_COMPLETED)
            drain()
            for fut in done:
                chunk = pending.pop(fut)
                try:
                    outs = fut.result()
                except Exception as err:  # a worker died (BrokenProcessPool, MemoryError, ...)
                    outs = [(_failed(p, f"worker failed: {type(err).__name__}: {err}"), None)
                            for p in chunk]
                for o, ident in outs:
                    results[o.path] = (o, ident)
                    on_outcome(o)
    if q is not None:
        q.close()
    return [results[p] for p in paths]


def _run_dask(paths: Sequence[str], jobs: int, scheduler: str | None, names: list[str] | None,
              settings: dict[str, dict[str, Any]] | None, calibration: str | None,
              force: bool, on_outcome: Callable[[Any], None],
              dashboard: bool = False,
              on_file: Callable[[str, str], None] | None = None) -> list[Any]:
    """The batch as Dask tasks of :func:`_chunk_size` files; ``on_file(path, status)`` as each
    file is done (the workers' events on :data:`DASK_PROGRESS_TOPIC`), ``on_outcome`` with
    each result as its task's results arrive."""
    try:
        # lazy: start-up (distributed)
        import distributed  # noqa: F401 - the engine's dependency, checked here
    except ImportError as err:  # pragma: no cover - dask is a dependency
        raise BatchError(f"--engine dask needs dask.distributed: {err}") from None
    # lazy: start-up (queue, heapq, uuid)
    import queue as _queue
    import uuid

    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import AnalyzeOutcome
    from railrec.executor import DaskPool

    # one queue in this thread: the workers' per-file events (from the client's event loop)
    # and the finished tasks (their done callbacks); the bar moves as each file is done
    inbox: _queue.SimpleQueue = _queue.SimpleQueue()
    run_id = None if on_file is None else f"{os.getpid()}-{uuid.uuid4().hex}"

    def on_event(event: Any) -> None:  # (scheduler time, [run id, path, status])
        msg = event[1] if isinstance(event, (list, tuple)) and len(event) == 2 else None
        if isinstance(msg, (list, tuple)) and len(msg) == 3 and msg[0] == run_id:
            inbox.put((str(msg[1]), str(msg[2])))

    # a local cluster: mutual TLS on 127.0.0.1, no dashboard unless asked (docs/security.md)
    with DaskPool(jobs, scheduler, dashboard=dashboard) as pool:
        if run_id is not None:  # subscribed before the first task is sent
            pool.client.subscribe_topic(DASK_PROGRESS_TOPIC, on_event)
        try:
            nworkers = pool.n_workers(jobs)
            chunks = _chunks(paths, _chunk_size(len(paths), nworkers))
            pending = {pool.submit(dask_process, c, names, settings, calibration, force,
                                   run_id): c for c in chunks}
            for fut in list(pending):
                fut.add_done_callback(inbox.put)
            results: dict[str, Any] = {}
            while pending:
                try:
                    item = inbox.get(timeout=0.5)  # a timeout: Ctrl-C is seen while waiting
                except _queue.Empty:
                    continue
                if isinstance(item, tuple):
                    on_file(*item)  # type: ignore[misc]
                    continue
                chunk = pending.pop(item, None)
                if chunk is None:
                    continue
                try:
                    outs = [(AnalyzeOutcome(**d), None if ident is None else tuple(ident))
                            for d, ident in item.result()]
                except Exception as err:  # worker lost, task error
                    outs = [(_failed(p, f"dask task failed: {type(err).__name__}: {err}"), None)
                            for p in chunk]
                for o, ident in outs:
                    results[o.path] = (o, ident)
                    on_outcome(o)
        finally:
            if run_id is not None:
                with contextlib.suppress(Exception):  # the client may be closing already
                    pool.client.unsubscribe_topic(DASK_PROGRESS_TOPIC)
        return [results[p] for p in paths]


def run_batch(archive: str | Path | Sequence[str | Path], *, names: list[str] | None = None,
              settings: Mapping[str, Mapping[str, Any]] | None = None,
              calibration: str | Path | None = None, force: bool = False, jobs: int = 1,
              engine: Engine = "local", scheduler: str | None = None,
              progress: bool | Progress | None = None,
              on_outcome: Callable[[Any], None] | None = None,
              use_cache: bool = True, dashboard: bool = False,
              retry_failed: bool = False, verdicts: Any = None) -> BatchResult:
    """Run analyzers over every passage file of an archive.

    Parameters
    ----------
    archive : str or Path, or a list of them — archive directory (searched recursively
        for ``*.mcap``), a single file, or an explicit list of files/directories
    names : list of str or None — analyzers to run (None: every applicable installed one)
    settings : dict — ``{analyzer: {param: value}}`` overrides (``--set``)
    calibration : str or Path or None — site calibration file
    force : bool — re-run even up-to-date analyzers
    jobs : int — worker processes (local engine; LocalCluster size for dask without scheduler)
    engine : ``"local"`` or ``"dask"``
    scheduler : str or None — ``tcp://HOST:PORT`` of a Dask scheduler (dask engine)
    progress : bool, Progress or None — show progress (None: only on a terminal)
    on_outcome : callable, optional — called with each AnalyzeOutcome as it arrives
    use_cache : bool — skip files recorded as up to date in the archive's
        :class:`UpToDateCache` without opening them (False: check every file's provenance)
    dashboard : bool — serve the Dask dashboard of the local cluster on 127.0.0.1:8787
    retry_failed : bool — retry known-bad files (files that failed before with the same
        pipeline and have not changed since); False: report them as failed with the
        remembered error without opening them (``BatchResult.known_bad``)
    verdicts : VerdictSelection or None — only the passages whose stored quality verdicts
        match (:func:`railrec.verdicts.parse_verdicts`; read before the run; files without a
        verdict or unreadable are not selected); ``BatchResult.selection`` says what was kept

    Returns
    -------
    BatchResult — per-file outcomes and counts; never raises for a bad file

    Raises
    ------
    BatchError — no such archive, bad engine/jobs; AnalyzerError/ConfigError — bad analyzer
        names or settings (validated once, before any file is touched)
    """
    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import Pipeline

    if engine not in ENGINES:
        raise BatchError(f"engine={engine!r} must be one of {ENGINES}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise BatchError(f"jobs={jobs!r} must be an integer >= 1")
    if scheduler and engine != "dask":
        raise BatchError("--scheduler needs --engine dask")
    if scheduler:  # checked before anything else, even when every file is up to date
        # lazy: start-up (railrec.daskcluster)
        from railrec.daskcluster import check_scheduler

        check_scheduler(scheduler)
    t0 = time.perf_counter()
    roots = [archive] if isinstance(archive, (str, Path)) else list(archive)
    paths: list[str] = []
    for r in roots:
        paths.extend(iter_passage_files(r))
    paths = list(dict.fromkeys(paths))  # no file twice
    selection = None
    if verdicts is not None:
        # lazy: start-up (numpy)
        from railrec.verdicts import file_verdicts

        kept, unreadable = [], []
        for p in paths:
            v = file_verdicts(p)
            if v is None:
                unreadable.append(p)
            elif verdicts.matches(v):
                kept.append(p)
        selection = {"verdict": verdicts.describe(), "candidates": len(paths),
                     "selected": len(kept), "unreadable": unreadable}
        logger.info("batch: --verdict %s selects %d of %d files (%d unreadable)",
                    selection["verdict"], len(kept), len(paths), len(unreadable))
        paths = kept
    calib = None if calibration is None else os.path.abspath(os.fspath(calibration))
    settings_d = {k: dict(v) for k, v in (settings or {}).items()}
    removed: list[str] = []
    clean_dirs = _temp_dirs(roots)
    for d in clean_dirs:
        removed.extend(clean_temp_files(d))
    # lazy: start-up (railrec.analysis, railrec.digest, hashlib and 1 more)
    from railrec.analysis import AnalyzeOutcome

    caches: dict[str, UpToDateCache] = {}
    cache_of: dict[str, UpToDateCache] = {}
    request = None
    if use_cache:
        for r in roots:
            rd = os.path.abspath(os.fspath(r))
            if os.path.isdir(rd):
                caches[rd] = UpToDateCache(rd)
        for p in paths:  # the innermost archive root that holds the file
            for rd in sorted(caches, key=len, reverse=True):
                if p.startswith(rd.rstrip(os.sep) + os.sep):
                    cache_of[p] = caches[rd]
                    break
        request = request_key(names, settings_d, calib)

    # fast path: the same request on unchanged code, every file recorded as up to date
    if use_cache and not force and request is not None and paths and \
            len(cache_of) == len(paths):
        found = [c.request(request) for c in caches.values()]
        keys = {f[0] if f else None for f in found}
        hit = found[0] if len(keys) == 1 and None not in keys else None
        if hit is not None:
            key, fingerprint = hit
            for c in caches.values():
                c.load(key)
            order = list(fingerprint) if isinstance(fingerprint, dict) else []
            fast: list[tuple[Any, bool]] = []
            for p in paths:
                c = cache_of[p]
                fresh = c.fresh(p)
                bad = None if fresh or retry_failed else c.known_bad(p)
                if not fresh and bad is None:
                    break
                fast.append((_known_bad(p, bad) if bad is not None else AnalyzeOutcome(
                    path=p, status="skipped", ran=[], skipped=order if names is not None
                    else [], seconds=0.0), bad is not None))
            else:
                prog = progress if isinstance(progress, Progress) else Progress(
                    len(paths), enabled=progress is not False)
                with prog:
                    for o, bad in fast:
                        prog.cached(o, known_bad=bad)
                        if on_outcome is not None:
                            on_outcome(o)
                known = [o.path for o, bad in fast if bad]
                logger.info("batch: %d files up to date, %d known bad (cache, analyzers not "
                            "loaded)", len(paths) - len(known), len(known))
                return BatchResult(outcomes=[o for o, _ in fast],
                                   seconds=time.perf_counter() - t0, engine=engine, jobs=jobs,
                                   pipeline=fingerprint or {}, removed_temp_files=removed,
                                   known_bad=known, selection=selection)

    if engine == "local" and jobs > 1 and len(paths) > 1:
        # start the pool's forkserver now: its imports and warm-up (~1 s) overlap with the
        # Pipeline built here and the up-to-date checks below
        pool_context(names)
    pipe = Pipeline(names, settings_d, calib)  # validates names and settings once, up front
    if caches:
        key = pipeline_key(pipe)
        for c in caches.values():
            if c.key != key:
                c.load(key)

    cached: dict[str, Any] = {}
    known: dict[str, Any] = {}
    if not force:
        for p in paths:
            c = cache_of.get(p)
            if c is not None and c.fresh(p):
                cached[p] = AnalyzeOutcome(path=p, status="skipped", ran=[],
                                           skipped=list(pipe.order) if pipe.explicit else [],
                                           seconds=0.0)
            elif c is not None and not retry_failed:
                bad = c.known_bad(p)
                if bad is not None:
                    known[p] = _known_bad(p, bad)
    todo = [p for p in paths if p not in cached and p not in known]

    prog = progress if isinstance(progress, Progress) else Progress(
        len(paths), enabled=progress is not False)

    def cb(o: Any) -> None:
        prog.update(o)
        if on_outcome is not None:
            on_outcome(o)

    logger.info("batch: %d files (%d up to date by cache, %d known bad), engine=%s, jobs=%d, "
                "pipeline=%s", len(paths), len(cached), len(known), engine, jobs,
                json.dumps(pipe.fingerprint(), default=str))
    with prog:
        for group, bad in ((cached, False), (known, True)):
            for o in group.values():
                prog.cached(o, known_bad=bad)
                if on_outcome is not None:
                    on_outcome(o)
        if not todo:
            pairs = []
        elif engine == "local" and (jobs == 1 or len(todo) <= 1):
            pairs = _run_inprocess(pipe, todo, force, cb, prog.file_done)
        elif engine == "local":
            pairs = _run_pool(todo, jobs, names, settings_d, calib, force, cb, prog.file_done)
        else:
            pairs = _run_dask(todo, jobs, scheduler, names, settings_d, calib, force, cb,
                              dashboard, prog.file_done if prog.enabled or
                              prog.on_change is not None else None)
    done = {o.path: o for o, _ in pairs}
    for o, ident in pairs:
        c = cache_of.get(o.path)
        if c is None:
            continue
        if o.status != "failed":
            c.record(o.path, ident)
        elif ident is not None and _remember_failure(o.error):
            c.record_bad(o.path, ident, o.error or "")
        else:
            c.record(o.path, None)
    for c in caches.values():
        c.save(request, pipe.fingerprint())
    outcomes = [cached.get(p) or known.get(p) or done[p] for p in paths]
    for d in clean_dirs:
        removed.extend(clean_temp_files(d))
    return BatchResult(outcomes=outcomes, seconds=time.perf_counter() - t0, engine=engine,
                       jobs=jobs, pipeline=pipe.fingerprint(), removed_temp_files=removed,
                       known_bad=list(known), selection=selection)


def summary_table(result: BatchResult) -> Any:
    """A rich Table with processed / skipped / failed counts, time and throughput."""
    # lazy: start-up (rich.table)
    from rich.table import Table

    t = Table(title="railrec batch", show_header=True)
    t.add_column("processed", justify="right")
    t.add_column("skipped (up to date)", justify="right")
    t.add_column("failed", justify="right")
    t.add_column("total", justify="right")
    t.add_column("time (s)", justify="right")
    t.add_column("analysed passages/s", justify="right")
    t.add_row(str(result.processed), str(result.skipped),
              f"[red]{result.failed}[/red]" if result.failed else "0", str(result.total),
              f"{result.seconds:.2f}",
              f"{result.analysed_rate:.1f}" if result.processed and result.seconds > 0 else "-")
    return t


def selection_line(result: BatchResult) -> str | None:
    """The one-line summary of a ``--verdict`` selection, or None without one."""
    sel = result.selection
    if sel is None:
        return None
    line = (f"--verdict {sel['verdict']}: {sel['selected']} of {sel['candidates']} passages "
            "selected")
    if sel["unreadable"]:
        line += f" ({len(sel['unreadable'])} unreadable, not selected)"
    return line


def known_bad_line(result: BatchResult) -> str | None:
    """The one-line mention of the known-bad files a run did not retry, or None."""
    n = len(result.known_bad)
    if not n:
        return None
    files, they = ("files", "they") if n != 1 else ("file", "it")
    return f"{n} known-bad {files} skipped (unchanged since {they} failed); --retry-failed to retry"


__all__ = ["BatchError", "BatchResult", "ENGINES", "Progress", "clean_temp_files", "discover",
           "dask_process", "iter_passage_files", "known_bad_line", "run_batch",
           "selection_line", "stale_temp_files", "summary_table"]

#: public name of the worker initialiser (the recorder's analysis workers start with it)
init_worker = _init_worker
