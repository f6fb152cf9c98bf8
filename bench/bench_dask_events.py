"""What a per-file progress event of ``railrec batch --engine dask`` costs.

A task on railrec's own LocalCluster (one TLS worker on 127.0.0.1) logs ``--n`` events
``[run id, path, status]`` on :data:`railrec.batch.DASK_PROGRESS_TOPIC`, as
:func:`railrec.batch.dask_process` does once per file; this process subscribes to the topic
as ``run_batch`` does. Printed: the worker's wall and CPU time per event, when the last
event reached the client, and this (client) process's CPU per event, with the load average.

    python bench/bench_dask_events.py [--n 2000]
"""

from __future__ import annotations

import argparse
import os
import time


def emit(n: int) -> tuple[float, float]:
    """Dask task: log ``n`` progress events like a batch worker; (wall s, CPU s)."""
    from distributed import get_worker

    from railrec.batch import DASK_PROGRESS_TOPIC

    w = get_worker()
    t, c = time.perf_counter(), time.process_time()
    for i in range(n):
        w.log_event(DASK_PROGRESS_TOPIC, ["bench", f"/archive/day{i // 100:03d}/p{i:05d}.mcap",
                                          "processed"])
    return time.perf_counter() - t, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="events")
    args = ap.parse_args()
    from railrec.batch import DASK_PROGRESS_TOPIC
    from railrec.daskcluster import local_cluster

    with local_cluster(1) as client:
        got: list[float] = []
        client.subscribe_topic(DASK_PROGRESS_TOPIC, lambda e: got.append(time.perf_counter()))
        client.submit(emit, 100, pure=False).result()  # warm-up
        time.sleep(1.0)
        got.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        wall, cpu = client.submit(emit, args.n, pure=False).result()
        while len(got) < args.n and time.perf_counter() - t0 < 60:
            time.sleep(0.01)
        n = args.n
        print(f"{n} events: worker {1e6 * wall / n:.1f} us wall, {1e6 * cpu / n:.1f} us CPU per "
              f"event; {len(got)} at the client after {time.perf_counter() - t0:.2f} s; client "
              f"process CPU {1e6 * (time.process_time() - c0) / n:.1f} us per event; load avg "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
