#!/usr/bin/env python3
"""Recording benchmark (issue 13): segmentation + writing speed of ``record()`` (analyzers off,
one process) in x real time for 12 channels at 2 kHz, and memory over a long stream.

Speed is quoted per wall second and per CPU second of the recording process (on a shared
machine the CPU figure is the one-core speed).

The stream: white noise (SNR ~12 dB over the passages), a slow offset drift per channel and a
train every ``--headway`` s on average (random), whose signals are physical-simulator passages
(``railrec.simulate``: Manchester wagon and the chapter-4 train at several speeds, both
directions) added into the noise. Blocks of 0.5 s come from an in-memory source; the time the
source spends making them is measured and subtracted (reported as well).

    python bench/bench_record.py                       # 2 h of stream
    python bench/bench_record.py --hours 24            # a day (long)
    python bench/bench_record.py --channels 24 --fs 5000 --hours 0.5 --headway 60
    python bench/bench_record.py --latency [--jobs 2]  # real time: passage -> catalog delay
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from railrec.station import Sensor, Station
from railrec.stream.source import Block, Source

FS = 2000.0
T0_NS = 1_767_225_600_000_000_000
SLEEPERS = (60, 62, 64, 66, 68, 70)  # 12 channels


def bench_station() -> Station:
    return Station("bench", tuple(Sensor(id=f"s{p}{r[0]}", kind="load_cell",
                                         position_m=(p - 1) * 0.6, rail=r, unit="kN")
                                  for p in SLEEPERS for r in ("left", "right")))


def templates(st: Station) -> list[np.ndarray]:
    from railrec.simulate import simulate

    out = []
    for k, (veh, train, v, d) in enumerate([("manchester", None, 20.0, 1), ("manchester", None, 60.0, -1),
                                            (None, "chapter4", 8.0, 1), (None, "chapter4", 30.0, -1),
                                            ("manchester", None, 3.0, -1)]):
        p = simulate(veh or "manchester", train=train, speed_mps=v, direction=d, layout=st, fs=FS,
                     seed=k)
        out.append(np.stack([s.samples for s in p.signals]))
    return out


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


class BenchSource(Source):
    scheme = "bench"

    def __init__(self, st, hours, headway_s, seed=0):
        super().__init__("bench:", st)
        self.n = int(hours * 3600 * FS)
        self.rng = np.random.default_rng(seed)
        self.tpl = templates(st)
        peak_power = np.mean([np.mean(t ** 2) for t in self.tpl])
        self.sigma = float(np.sqrt(peak_power / 10 ** 1.2))
        self.bank = self.rng.normal(0, self.sigma, (len(st.sensors), int(20 * FS)))
        self.drift_amp = self.rng.uniform(-3, 3, len(st.sensors)) * self.sigma
        self.drift_per = self.rng.uniform(1800, 7200, len(st.sensors))
        t, self.trains = 30.0, []
        while True:
            t += self.rng.exponential(headway_s) + 60.0
            i0 = int(t * FS)
            k = int(self.rng.integers(len(self.tpl)))
            if i0 + self.tpl[k].shape[1] >= self.n:
                break
            self.trains.append((i0, k))
            t += self.tpl[k].shape[1] / FS
        self.gen_s = 0.0
        self.gen_cpu = 0.0
        self.block = int(0.5 * FS)
        self._stop = False

    def blocks(self):
        ch = tuple(s.id for s in self.station.sensors)
        nb = self.bank.shape[1]
        ti = 0
        for i in range(0, self.n, self.block):
            if self._stop:
                return
            t = time.perf_counter()
            c = time.process_time()
            m = min(self.block, self.n - i)
            j = (i * 7919) % (nb - m)
            x = self.bank[:, j:j + m].copy()
            x += (self.drift_amp * np.sin(2 * np.pi * (i / FS) / self.drift_per))[:, None]
            while ti < len(self.trains) and self.trains[ti][0] + self.tpl[self.trains[ti][1]].shape[1] <= i:
                ti += 1
            for i0, k in self.trains[ti:ti + 2]:
                tp = self.tpl[k]
                a, b = max(i, i0), min(i + m, i0 + tp.shape[1])
                if a < b:
                    x[:, a - i:b - i] += tp[:, a - i0:b - i0]
            self.gen_s += time.perf_counter() - t
            self.gen_cpu += time.process_time() - c
            yield Block(ch, FS, T0_NS, i, x)

    def close(self):
        self._stop = True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--headway", type=float, default=240.0, help="mean s between trains")
    ap.add_argument("--keep", help="archive directory to keep (default: a temp dir)")
    ap.add_argument("--channels", type=int, default=12, help="even number: 2 per sleeper")
    ap.add_argument("--fs", type=float, default=2000.0)
    ap.add_argument("--with", dest="with_", default=None,
                    help="analyzers per passage, e.g. tda,fda,wim (worker processes)")
    ap.add_argument("--jobs", type=int, default=2, help="analysis workers (with --with)")
    ap.add_argument("--warm", action="store_true",
                    help="with --with: record 0.05 h (1 train) first (WIM basis cache, "
                    "worker start-up)")
    a = ap.parse_args()
    global FS, SLEEPERS
    FS = a.fs
    SLEEPERS = tuple(56 + 2 * k for k in range(a.channels // 2))
    from railrec.stream.recorder import record

    st = bench_station()
    names = [n for n in (a.with_ or "").split(",") if n] or None
    if names and a.warm:
        with tempfile.TemporaryDirectory() as tmp:
            w = record(BenchSource(st, 0.05, 5.0, seed=9), st, Path(tmp) / "arch",
                       status="off", analyzers=names, jobs=a.jobs)
            print(f"warm-up: {len(w.passages)} passages, {w.analyzed} analyzed, "
                  f"{w.seconds:.1f} s", file=sys.stderr)
    src = BenchSource(st, a.hours, a.headway)
    rss = []
    cpu_tree = _TreeCPU() if names else None

    def on_passage(path, info):
        rss.append(rss_mb())

    with tempfile.TemporaryDirectory() as tmp:
        arch = Path(a.keep or tmp) / "arch"
        rss0 = rss_mb()
        t = time.perf_counter()
        c = time.process_time()
        s = record(src, st, arch, status="off", on_passage=on_passage, log_file=True,
                   analyzers=names, jobs=a.jobs)
        wall = time.perf_counter() - t
        cpu = time.process_time() - c
        workers_cpu = cpu_tree.stop() if cpu_tree is not None else 0.0
        size = sum(f.stat().st_size for f in arch.rglob("*.mcap"))
    rec_s = wall - src.gen_s
    stream_s = src.n / FS
    q = [rss[int(f * (len(rss) - 1))] for f in (0.1, 0.5, 1.0)] if rss else []
    out = {"channels": len(st.sensors), "fs_hz": FS, "stream_h": round(stream_s / 3600, 3),
           "trains": len(src.trains), "passages": len(s.passages), "incomplete": s.incomplete,
           "wall_s": round(wall, 2), "source_s": round(src.gen_s, 2), "record_s": round(rec_s, 2),
           "x_real_time": round(stream_s / rec_s, 1),
           "cpu_s": round(cpu, 2), "source_cpu_s": round(src.gen_cpu, 2),
           "x_real_time_per_cpu_s": round(stream_s / (cpu - src.gen_cpu), 1),
           "x_real_time_incl_source": round(stream_s / wall, 1),
           "archive_mb": round(size / 1e6, 1),
           "rss_mb_start": round(rss0, 1),
           "rss_mb_at_10_50_100pct_of_passages": [round(v, 1) for v in q],
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3, 1),
           "loadavg": os.getloadavg()}
    if names:
        # analysis included: wall from the first block to the last estimate (record() waits
        # for the queued analyses); CPU of this process plus every worker process
        total = cpu + workers_cpu
        out.update({"analyzers": names, "jobs": a.jobs, "analyzed": s.analyzed,
                    "analysis_failed": s.analysis_failed,
                    "x_real_time_wall_incl_analysis": round(stream_s / wall, 1),
                    "workers_cpu_s": round(workers_cpu, 1), "total_cpu_s": round(total, 1),
                    "x_real_time_on_2_cores_by_cpu": round(2 * stream_s / total, 1)})
    print(json.dumps(out))


class _TreeCPU:
    """CPU seconds of this process's descendants (analysis workers under the forkserver),
    sampled from /proc every 0.2 s (the workers are not our direct children, so
    RUSAGE_CHILDREN does not see them)."""

    def __init__(self):
        import threading

        self.seen: dict[int, float] = {}
        self.me = os.getpid()
        self.tick = os.sysconf("SC_CLK_TCK")
        self._stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _sample(self) -> None:
        parent = {}
        cpu = {}
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parent[int(d)] = int(fields[1])
            cpu[int(d)] = (int(fields[11]) + int(fields[12])) / self.tick
        for pid in cpu:
            p, k = pid, 0
            while p in parent and p != self.me and k < 20:
                p, k = parent[p], k + 1
            if p == self.me and pid != self.me:
                self.seen[pid] = max(self.seen.get(pid, 0.0), cpu[pid])

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            time.sleep(0.2)

    def stop(self) -> float:
        self._sample()
        self._stop.set()
        self.th.join()
        return sum(self.seen.values())


if __name__ == "__main__" and "--latency" not in sys.argv:
    main()


# ------------------------------------------------------------------ real-time latency
class PacedSource(Source):
    """Live-like: sample times are wall-clock times; blocks of 50 ms at the stream's pace."""

    scheme = "paced"

    def __init__(self, st, plan, gap_s=12.0, seed=1):
        super().__init__("paced:", st)
        rng = np.random.default_rng(seed)
        self.tpl = [t for t, _ in plan]
        power = np.mean([np.mean(t ** 2) for t in self.tpl])
        sigma = np.sqrt(power / 10 ** 1.2)
        pieces, self.trains, i = [], [], int(gap_s * FS)
        pieces.append(rng.normal(0, sigma, (len(st.sensors), i)))
        for (tp, label) in plan:
            pieces.append(tp + rng.normal(0, sigma, tp.shape))
            self.trains.append((i, i + tp.shape[1], label))
            i += tp.shape[1]
            g = rng.normal(0, sigma, (len(st.sensors), int(gap_s * FS)))
            pieces.append(g)
            i += g.shape[1]
        self.data = np.concatenate(pieces, axis=1)
        self._stop = False
        self.t_wall0 = None

    def blocks(self):
        ch = tuple(s.id for s in self.station.sensors)
        n = int(0.05 * FS)
        self.t_wall0 = time.time()
        t0_ns = int(self.t_wall0 * 1e9)
        for i in range(0, self.data.shape[1], n):
            due = self.t_wall0 + min(i + n, self.data.shape[1]) / FS
            while not self._stop and time.time() < due:
                time.sleep(min(0.01, max(0.0, due - time.time())))
            if self._stop:
                return
            yield Block(ch, FS, t0_ns, i, self.data[:, i:i + n])

    def close(self):
        self._stop = True


def latency(jobs: int, names: list[str]) -> None:
    import sqlite3
    import threading

    from railrec.simulate import simulate
    from railrec.stream.recorder import record
    from railrec.mcapio import read_passage

    st = bench_station()
    plan = []
    for veh, train, v, d in [("manchester", None, 20.0, 1), ("manchester", None, 80.0, -1),
                             (None, "chapter4", 40.0, 1), ("manchester", None, 10.0, -1),
                             ("manchester", None, 5.0, 1)]:
        p = simulate(veh or "manchester", train=train, speed_mps=v, direction=d, layout=st, fs=FS)
        plan.append((np.stack([s.samples for s in p.signals]), f"{train or veh} {v:g} m/s"))
    src = PacedSource(st, plan)
    seen: dict[str, float] = {}
    stop = threading.Event()

    with tempfile.TemporaryDirectory() as tmp:
        cat = Path(tmp) / "cat.db"

        def poll():
            while not stop.is_set():
                if cat.exists():
                    try:
                        con = sqlite3.connect(f"file:{cat}?mode=ro", uri=True, timeout=0.1)
                        rows = con.execute("SELECT path, COUNT(DISTINCT analyzer) FROM estimates "
                                           "GROUP BY path").fetchall()
                        con.close()
                        now = time.time()
                        for path, n in rows:
                            if n >= len(names) and path not in seen:
                                seen[path] = now
                    except sqlite3.Error:
                        pass
                time.sleep(0.02)

        th = threading.Thread(target=poll, daemon=True)
        th.start()
        s = record(src, st, Path(tmp) / "arch", analyzers=names, catalog=cat,
                   status="off", jobs=jobs)
        time.sleep(0.5)
        stop.set()
        th.join()
        rows = []
        for f in s.passages:
            info = read_passage(f, signals=False).info
            i0 = info["stream"]["first_index"]
            i1 = i0 + info["stream"]["n_samples"]
            for a, b, label in src.trains:
                if i0 <= a and b <= i1:
                    t_leave = src.t_wall0 + b / FS  # last axle 10 m past the last sensor
                    lat = seen.get(str(Path(f).resolve()), seen.get(f, float("nan"))) - t_leave
                    rows.append({"train": label, "latency_s": round(lat, 2),
                                 "passage_end_after_leave_s": round((i1 - b) / FS, 2)})
    print(json.dumps({"mode": "realtime latency (estimates of every analyzer in the catalog "
                              "after the last axle is 10 m past the last sensor)", "jobs": jobs,
                      "analyzers": names,
                      "passages": len(s.passages), "trains": len(src.trains), "rows": rows,
                      "loadavg": os.getloadavg()}))


if __name__ == "__main__" and "--latency" in sys.argv:
    latency(int(sys.argv[sys.argv.index("--jobs") + 1]) if "--jobs" in sys.argv else 2,
            (sys.argv[sys.argv.index("--with") + 1] if "--with" in sys.argv else "tda,fda,wim").split(","))
