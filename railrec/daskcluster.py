"""Dask clusters for ``batch`` and ``campaign`` (``--engine dask``), closed to other users.

A Dask scheduler runs whatever a connected client sends, so whoever can connect can run
code as the user of the batch. The local cluster (no ``--scheduler``) is therefore started
with mutual TLS from :meth:`distributed.security.Security.temporary` — a fresh CA, scheduler,
worker and client key that exist only in the memory of this process and its workers — on
127.0.0.1, and without the HTTP dashboard (its port would answer any local process) unless
``dashboard=True``. A real cluster (``--scheduler tls://HOST:PORT``) uses the TLS
configuration of dask (``distributed.comm.tls.*``, see docs/archives.md). Threat model:
docs/security.md.
"""

from __future__ import annotations

import contextlib
import re
from typing import Any, Iterator

from railrec.errors import RailrecError
from railrec.log import logger

#: protocols a ``--scheduler`` address may use (dask.distributed's TCP and TLS comms)
SCHEDULER_PROTOCOLS = ("tcp", "tls")
_ADDRESS = re.compile(r"(?:(?P<proto>[A-Za-z][A-Za-z0-9+.-]*)://)?"
                      r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})")
#: dashboard address when asked for (``--dashboard``): loopback only
DASHBOARD_ADDRESS = "127.0.0.1:8787"


class SchedulerError(RailrecError):
    """A ``--scheduler`` address that is not ``tcp://HOST:PORT`` or ``tls://HOST:PORT``."""


def check_scheduler(address: str, option: str = "--scheduler") -> str:
    """Validate a scheduler address; returns it with an explicit protocol.

    Raises
    ------
    SchedulerError — one line naming the option and the bad value
    """
    m = _ADDRESS.fullmatch(address.strip()) if isinstance(address, str) else None
    proto = (m.group("proto") or "tcp").lower() if m else None
    if m is None or proto not in SCHEDULER_PROTOCOLS or not 1 <= int(m.group("port")) <= 65535:
        raise SchedulerError(f"{option}={address!r} is not a Dask scheduler address "
                             "(tls://HOST:PORT or tcp://HOST:PORT)")
    if proto == "tcp":
        logger.warning("%s %s: unencrypted and unauthenticated; anyone who can reach it can "
                       "run code as its workers' user (use tls://, see docs/archives.md)",
                       option, address)
    return f"{proto}://{m.group('host')}:{m.group('port')}"


def _quiet_http_config(dashboard: bool) -> dict[str, Any]:
    """dask config: no HTTP routes (health, metrics, info pages) on scheduler and workers."""
    cfg: dict[str, Any] = {"distributed.worker.http.routes": []}
    if not dashboard:
        cfg["distributed.scheduler.http.routes"] = []
    return cfg


@contextlib.contextmanager
def local_cluster(jobs: int, *, dashboard: bool = False) -> Iterator[Any]:
    """A ``distributed.Client`` on a LocalCluster of ``jobs`` single-threaded worker processes,
    mutual TLS on 127.0.0.1, no dashboard unless ``dashboard`` (then on 127.0.0.1:8787).

    The scheduler still opens its HTTP port (dask always does); without the dashboard it has
    no routes (every request is a 404) and listens on a random loopback port.
    """
    # lazy: start-up (dask)
    import dask
    from distributed import Client, LocalCluster
    from distributed.security import Security

    try:
        security = Security.temporary()
    except ImportError as err:  # cryptography missing
        raise RailrecError(f"--engine dask needs the 'cryptography' package for TLS: {err}") \
            from None
    with dask.config.set(_quiet_http_config(dashboard)):
        cluster = LocalCluster(
            n_workers=max(1, jobs), threads_per_worker=1, processes=True, host="127.0.0.1",
            protocol="tls://", security=security,
            dashboard_address=DASHBOARD_ADDRESS if dashboard else None,
            scheduler_kwargs={"dashboard": dashboard,
                              "dashboard_address": DASHBOARD_ADDRESS if dashboard
                              else "127.0.0.1:0"})
        try:
            client = Client(cluster, security=security)
            try:
                if dashboard:
                    logger.warning("Dask dashboard: %s (answers every local user)",
                                   client.dashboard_link)
                yield client
            finally:
                client.close()
        finally:
            cluster.close()


@contextlib.contextmanager
def connect(scheduler: str | None, jobs: int, *, dashboard: bool = False,
            timeout: str = "15s") -> Iterator[Any]:
    """A client of the scheduler at ``scheduler``, or of a :func:`local_cluster`."""
    if not scheduler:
        with local_cluster(jobs, dashboard=dashboard) as client:
            yield client
        return
    # lazy: start-up (distributed)
    from distributed import Client

    address = check_scheduler(scheduler)
    try:
        client = Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError, TypeError) as err:
        raise SchedulerError(f"cannot connect to Dask scheduler {scheduler!r}: "
                             f"{type(err).__name__}: {err}".splitlines()[0]) from None
    try:
        yield client
    finally:
        client.close()


__all__ = ["SchedulerError", "check_scheduler", "connect", "local_cluster"]
