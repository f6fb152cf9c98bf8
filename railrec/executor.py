"""One executor for the applications that fan work out (``railrec batch``, campaigns, recording).

Three pools with one interface — ``submit(fn, *args) -> future``, ``as_completed(futures)``,
``with pool: ...`` — so that an application chooses where its work runs without knowing how:

- :class:`InlinePool` — in this process, serially (one job, tests);
- :class:`ProcessPool` — a local process pool; :func:`pool_context` gives its multiprocessing
  context: a forkserver (Linux) started early with a preload list, so that every worker starts
  with the heavy imports done (batch), or ``fork`` for a parent that has already loaded and
  warmed everything (campaigns, after their pilot runs);
- :class:`DaskPool` — a Dask cluster: a scheduler address, or a LocalCluster of single-threaded
  workers with mutual TLS on 127.0.0.1 (:mod:`railrec.daskcluster`, docs/security.md).

An ``initializer(*initargs)`` runs once in every worker before its first task (the pools of
:class:`ProcessPool` and :class:`DaskPool`; in this process for :class:`InlinePool`). Workers
of a local pool may watch their parent (:func:`watch_parent`) and exit when it is gone.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from typing import Any, Callable, Iterable, Iterator, Sequence

from railrec.log import logger

#: environment variables that limit BLAS/OpenMP threads to one per worker
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """One BLAS thread per worker: N workers × M BLAS threads on N cores only thrash (the weighing
    least-squares solve took 0.78 s instead of 15 ms that way). Set before a forkserver starts
    (it passes its environment on to every worker); existing settings are kept."""
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


def pool_context(preload: Sequence[str] | None = None, start: str = "forkserver") -> Any:
    """The multiprocessing context of a local worker pool.

    start : ``"forkserver"`` (Linux; elsewhere ``spawn``): the server is started now without
        waiting for it, and imports ``preload`` (modules; one that cannot be imported is
        skipped) while the caller goes on. Calling it again is cheap (the server of this
        process keeps running; its preload list is the first one set).
        ``"fork"`` (``spawn`` on Windows): workers inherit the parent's memory, e.g. a
        campaign's loaded and compiled analyzers.
    """
    # lazy: start-up (multiprocessing)
    import multiprocessing as mp

    one_blas_thread()
    if start == "fork":
        return mp.get_context("spawn") if os.name == "nt" else mp.get_context("fork")
    if start != "forkserver":
        raise ValueError(f"start={start!r} must be 'forkserver' or 'fork'")
    ctx = mp.get_context("forkserver" if sys.platform.startswith("linux") else "spawn")
    if ctx.get_start_method() == "forkserver":
        # lazy: start-up (multiprocessing)
        from multiprocessing import forkserver

        if preload:
            ctx.set_forkserver_preload(list(preload))
        try:
            forkserver.ensure_running()
        except Exception as err:  # noqa: BLE001 - the pool starts it (or reports) later
            logger.debug("cannot start the forkserver early: %s", err)
    return ctx


def pid_alive(pid: int) -> bool:
    """True if a process with this pid exists (also when it is not ours to signal)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    return True


def _watch(parent_pid: int, ppid: int) -> None:
    while True:
        time.sleep(0.2)
        if not pid_alive(parent_pid) or os.getppid() != ppid:
            os._exit(70)


def watch_parent(parent_pid: int) -> None:
    """Exit this worker soon after the process ``parent_pid`` is gone (e.g. SIGKILLed).

    Runs a daemon thread. Writes in progress are atomic (temp file + rename), so exiting at
    any moment is safe; a leftover temp file is cleaned by the next batch.
    """
    threading.Thread(target=_watch, args=(parent_pid, os.getppid()), daemon=True,
                     name="railrec-parent-watch").start()


class InlinePool:
    """A serial stand-in for a pool: runs each task at ``submit`` in this process."""

    def __init__(self, initializer: Callable[..., Any] | None = None, initargs: Sequence[Any] = ()):
        if initializer is not None:
            initializer(*initargs)

    def submit(self, fn: Callable[..., Any], *args: Any):
        # lazy: start-up (concurrent.futures)
        from concurrent.futures import Future

        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as err:  # noqa: BLE001 - forwarded to the caller
            f.set_exception(err)
        return f

    @staticmethod
    def as_completed(futures: Iterable[Any]) -> Iterator[Any]:
        # lazy: start-up (concurrent.futures)
        from concurrent.futures import as_completed

        return as_completed(list(futures))

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass

    def __enter__(self) -> "InlinePool":
        return self

    def __exit__(self, *exc: Any) -> None:
        pass


class ProcessPool:
    """A local process pool of ``jobs`` workers in ``context`` (:func:`pool_context`)."""

    def __init__(self, jobs: int, context: Any, initializer: Callable[..., Any] | None = None,
                 initargs: Sequence[Any] = ()):
        # lazy: start-up (concurrent.futures)
        from concurrent.futures import ProcessPoolExecutor

        self.executor = ProcessPoolExecutor(max_workers=jobs, mp_context=context,
                                            initializer=initializer, initargs=tuple(initargs))

    def submit(self, fn: Callable[..., Any], *args: Any):
        return self.executor.submit(fn, *args)

    @staticmethod
    def as_completed(futures: Iterable[Any]) -> Iterator[Any]:
        # lazy: start-up (concurrent.futures)
        from concurrent.futures import as_completed

        return as_completed(list(futures))

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        self.executor.shutdown(wait=wait, cancel_futures=cancel_futures)

    def __enter__(self) -> "ProcessPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.executor.shutdown(wait=True)


class DaskPool:
    """Work on a Dask cluster: ``scheduler`` address, or a LocalCluster of ``jobs``
    single-threaded worker processes with mutual TLS on 127.0.0.1, no dashboard unless asked
    (docs/security.md). Workers see files by path (shared filesystem). ``initializer`` runs
    once in every worker connected when the pool starts (workers joining later are not
    initialised: tasks that need it must not rely on it, or start all workers first)."""

    def __init__(self, jobs: int, scheduler: str | None = None,
                 initializer: Callable[..., Any] | None = None, initargs: Sequence[Any] = (),
                 dashboard: bool = False):
        # lazy: start-up (railrec.daskcluster)
        from railrec.daskcluster import connect

        self._stack = contextlib.ExitStack()
        try:
            self.client = self._stack.enter_context(connect(scheduler, jobs, dashboard=dashboard))
            if initializer is not None:
                self.client.run(initializer, *initargs)
        except BaseException:
            self._stack.close()
            raise

    def n_workers(self, default: int = 1) -> int:
        """Workers connected to the scheduler now (``default`` when none is reported)."""
        return max(1, len(self.client.scheduler_info().get("workers", {})) or default)

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any):
        return self.client.submit(fn, *args, pure=False, **kwargs)

    @staticmethod
    def as_completed(futures: Iterable[Any]) -> Iterator[Any]:
        # lazy: start-up (distributed)
        from distributed import as_completed

        return iter(as_completed(list(futures)))

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        self._stack.close()

    def __enter__(self) -> "DaskPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stack.close()
