"""Benchmark of the archive workflow (issue 7 targets).

Measures on an archive of N single-wagon passages (Manchester wagon, 6 sensors =
layout L5 [64 65 66] on both rails, 1 kHz):

1. the pure read+decode rate of the archive in one process (``railrec.read`` of
   every file, signals and estimates decoded) — the ceiling;
2. ``railrec batch ARCHIVE --with tda,fda`` (the real CLI, in a subprocess, wall
   clock including interpreter start-up) with ``--jobs 1`` and ``--jobs 2`` on
   fresh copies of the archive — target: 2 jobs >= 50 % of the ceiling;
3. the unchanged re-run (everything up to date) — target: >= 20x faster;
4. ``railrec catalog build``: first build and incremental no-change re-build —
   target: >= 2000 passages/s;
5. start-up and steady state (``--jobs 1`` and ``--jobs 2``, warm basis cache, fresh
   copies): ``run_batch`` in a fresh interpreter with a timestamp per outcome; the time from
   the interpreter's launch to the first result, and the steady-state rate = the results
   after the first 10 % over the time between the 10 % mark and the last result (the
   one-time start-up — imports, forkserver, first calls — excluded).

Usage::

    python bench/bench_batch.py [--n 1000] [--distinct 20] [--workdir DIR] [--json]
    python bench/bench_batch.py --dask --n 200 [--jobs 2] [--code DIR]  # Dask progress

``--dask`` measures only ``--engine dask`` (a LocalCluster of ``--jobs`` workers, warm basis
cache) on fresh copies of one archive, with this tree and each ``--code`` tree (e.g. main's
code, ``git archive main railrec | tar -x -C DIR``), alternating, twice each: wall time, first
result, steady rate, and how the progress bar moved (moves = progress snapshots more than
10 ms apart; the most files counted in one move; the longest still time between moves).

The archive holds ``--distinct`` different simulated passages (speeds 10–40 m/s,
noise at 20 dB SNR, different seeds), each replicated to reach ``--n`` files
(replicas are ordinary, independent passage files). Without the simulator the
synthetic influence-line passages of tests/synthetic.py are used (stated in the output).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
if os.environ.get("RAILREC_BENCH_CODE"):  # the child of a --code run: that tree's railrec
    sys.path.insert(0, os.environ["RAILREC_BENCH_CODE"])


def _railrec() -> list[str]:
    exe = Path(sys.executable).parent / "railrec"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "railrec.cli"]


def make_passages(distinct: int):
    """``distinct`` single-wagon passages with 6 sensors at 1 kHz, and where they came from."""
    import numpy as np

    speeds = np.linspace(10.0, 40.0, distinct)
    try:
        from railrec.simulate import add_noise, simulate

        out = []
        for i, v in enumerate(speeds):
            clean = simulate("manchester", speed_mps=float(v), layout="L5", seed=i)
            out.append(add_noise(clean, snr_db=20, seed=i))
        return out, "railrec.simulate (Manchester wagon, layout L5, 20 dB SNR)"
    except Exception as err:  # noqa: BLE001 - the simulator may be unavailable
        from tests.synthetic import synthetic_passage

        return ([synthetic_passage(speed=float(v), sleepers=(64, 65, 66), snr_db=20, seed=i)
                 for i, v in enumerate(speeds)],
                f"tests/synthetic.py influence lines (simulator unavailable: {err})")


def build_archive(root: Path, n: int, distinct: int) -> str:
    import railrec

    passages, origin = make_passages(distinct)
    src = []
    for i, p in enumerate(passages):
        path = root / "_src" / f"s{i:03d}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        railrec.write(p, path)
        src.append(path)
    for i in range(n):
        dst = root / "archive" / f"day{i // 100:03d}" / f"p{i:05d}.mcap"
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src[i % len(src)], dst)
    shutil.rmtree(root / "_src")
    return origin


def read_rate(archive: Path) -> tuple[float, int]:
    import railrec
    from railrec.batch import discover

    files = discover(archive)
    t0 = time.perf_counter()
    samples = 0
    for f in files:
        p = railrec.read(f)
        samples += sum(len(s.samples) for s in p.signals)
    dt = time.perf_counter() - t0
    return len(files) / dt, samples // max(1, len(files))


def run_cli(*args: str, cache_home: Path | None = None) -> tuple[float, dict]:
    """Run the CLI; ``cache_home`` = XDG_CACHE_HOME (FDA/WIM response bases on disk)."""
    env = dict(os.environ)
    if cache_home is not None:
        env["XDG_CACHE_HOME"] = str(cache_home)
    t0 = time.perf_counter()
    res = subprocess.run(_railrec() + list(args), capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if res.returncode not in (0, 1):
        raise RuntimeError(f"railrec {' '.join(args)} failed: {res.stderr}")
    out = json.loads(res.stdout) if "--json" in args else {"stdout": res.stdout}
    return wall, out


def _stamps_child(archive: str, jobs: int, engine: str = "local") -> None:
    """``--stamps``: run the batch in this (fresh) process, print the outcome times and the
    progress snapshots ``(time, checked)`` as JSON."""
    from railrec.batch import Progress, discover, run_batch

    stamps: list[float] = []
    ticks: list[tuple[float, int]] = []
    prog = Progress(len(discover(archive)), enabled=False,
                    on_change=lambda s: ticks.append((time.time(), s["checked"])))
    r = run_batch(archive, names=["tda", "fda"], jobs=jobs, progress=prog, engine=engine,
                  on_outcome=lambda o: stamps.append(time.time()))
    print(json.dumps({"t": stamps, "ticks": ticks, "end": time.time(), "failed": r.failed,
                      "code": str(Path(sys.modules["railrec.batch"].__file__).parent.parent)}))


def _moves(ticks: list[tuple[float, int]], t0: float, gap_s: float = 0.01) -> dict:
    """How the bar moved: ``moves`` (snapshots more than ``gap_s`` after the previous one), the
    most files counted in one move, the longest still time between two moves (s), the first
    move after ``t0`` (s)."""
    moves: list[tuple[float, int]] = []  # (time, checked at the end of the move)
    for t, checked in ticks:
        if moves and t - moves[-1][0] <= gap_s:
            moves[-1] = (moves[-1][0], checked)
        else:
            moves.append((t, checked))
    steps = [b[1] - a[1] for a, b in zip([(0.0, 0)] + moves, moves)]
    gaps = [b[0] - a[0] for a, b in zip(moves, moves[1:])]
    return {"moves": len(moves), "max_step": max(steps, default=0),
            "max_still_s": round(max(gaps, default=0.0), 2),
            "first_move_s": round(moves[0][0] - t0, 2) if moves else None}


def stamped_run(archive: Path, jobs: int, cache_home: Path, engine: str = "local",
                code: Path | None = None) -> dict:
    """Time to the first result (from the interpreter launch) and the steady-state rate;
    ``code``: run with that source tree first on PYTHONPATH (e.g. main's, from git archive)."""
    env = dict(os.environ, XDG_CACHE_HOME=str(cache_home))
    if code is not None:
        env["PYTHONPATH"] = env["RAILREC_BENCH_CODE"] = str(code.resolve())
    t_launch = time.time()
    res = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--stamps", str(archive),
                          str(jobs), "--engine", engine], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"stamped batch failed: {res.stderr}")
    d = json.loads(res.stdout.strip().splitlines()[-1])
    if code is not None and not d["code"].startswith(str(code.resolve())):
        raise RuntimeError(f"--code {code}: railrec came from {d['code']}")
    t = d["t"]
    n, k = len(t), len(t) // 10
    return {"first_result_s": round(t[0] - t_launch, 2), "wall_s": round(d["end"] - t_launch, 2),
            "steady_per_s": round((n - 1 - k) / (t[-1] - t[k]), 1) if t[-1] > t[k] else None,
            "overall_per_s": round(n / (d["end"] - t_launch), 1), "failed": d["failed"],
            "progress": _moves(d["ticks"], t_launch)}


def dask_main(args: argparse.Namespace, tmp: Path) -> None:
    """``--dask``: how the progress of a Dask batch (LocalCluster of ``--jobs`` workers) moves,
    and its rates, with this tree and with each ``--code`` tree, on copies of one archive."""
    t0 = time.perf_counter()
    origin = build_archive(tmp, args.n, args.distinct)
    setup_s = time.perf_counter() - t0
    base, cache = tmp / "archive", tmp / "cache"
    trees: list[Path | None] = [None, *args.code]
    runs = []
    # the first run (local pool) fills the basis cache; then every tree, twice, alternating
    for i, (engine, code) in enumerate([("local", None)] + [("dask", c) for c in trees] * 2):
        a = tmp / f"run{i}"
        shutil.copytree(base, a)
        r = stamped_run(a, args.jobs, cache, engine=engine, code=code)
        r.update(engine=engine, code=str(code) if code else "this tree",
                 load_avg=[round(x, 2) for x in os.getloadavg()])
        runs.append(r)
        shutil.rmtree(a)
    res = {"passages": args.n, "distinct": args.distinct, "origin": origin, "jobs": args.jobs,
           "setup_s": round(setup_s, 1), "runs": runs, "cpus": os.cpu_count()}
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(f"archive: {args.n} passages ({args.distinct} distinct, {origin}); built in "
          f"{setup_s:.1f} s; --jobs {args.jobs}; the first run fills the basis cache")
    for r in runs:
        m = r["progress"]
        print(f"{r['engine']:>5} {r['code']}: wall {r['wall_s']} s, first result "
              f"{r['first_result_s']} s, steady {r['steady_per_s']} passages/s, overall "
              f"{r['overall_per_s']}/s, failed {r['failed']}; progress: {m['moves']} moves, "
              f"at most {m['max_step']} files in one, still for at most {m['max_still_s']} s, "
              f"first move {m['first_move_s']} s; load avg {r['load_avg']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="passages in the archive")
    ap.add_argument("--distinct", type=int, default=20, help="distinct simulated passages")
    ap.add_argument("--workdir", type=Path, default=None, help="where to build the archive")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--dask", action="store_true",
                    help="only the Dask progress bench (LocalCluster of --jobs workers)")
    ap.add_argument("--jobs", type=int, default=2, help="workers of the --dask runs")
    ap.add_argument("--code", type=Path, action="append", default=[],
                    help="with --dask: also run with this source tree (PYTHONPATH), e.g. "
                    "main's code from git archive (repeatable)")
    ap.add_argument("--stamps", nargs=2, metavar=("ARCHIVE", "JOBS"), default=None,
                    help=argparse.SUPPRESS)  # internal: the timed child of stamped_run
    ap.add_argument("--engine", default="local", help=argparse.SUPPRESS)  # with --stamps
    args = ap.parse_args()
    if args.stamps:
        _stamps_child(args.stamps[0], int(args.stamps[1]), args.engine)
        return

    tmp = Path(args.workdir or tempfile.mkdtemp(prefix="railrec-bench-"))
    tmp.mkdir(parents=True, exist_ok=True)
    if args.dask:
        try:
            dask_main(args, tmp)
        finally:
            if args.workdir is None:
                shutil.rmtree(tmp, ignore_errors=True)
        return
    t0 = time.perf_counter()
    origin = build_archive(tmp, args.n, args.distinct)
    setup_s = time.perf_counter() - t0
    base = tmp / "archive"
    a1, a2, a3 = tmp / "jobs1", tmp / "jobs2", tmp / "jobs2-warm"
    s1, s2 = tmp / "stamps-jobs1", tmp / "stamps-jobs2"
    for a in (a1, a2, a3, s1, s2):
        shutil.copytree(base, a)
    # FDA's crossing model builds a response basis per speed bucket on first use and keeps it
    # on disk: the first runs start from an empty cache (a fresh machine), "warm" reuses it
    c1, c2 = tmp / "cache-jobs1", tmp / "cache-jobs2"

    ceiling, n_samples = read_rate(base)
    ceiling_2, _ = read_rate(base)  # warm page cache: take the better of two
    ceiling = max(ceiling, ceiling_2)

    w1, r1 = run_cli("batch", str(a1), "--with", "tda,fda", "--jobs", "1", "--json",
                     "--no-progress", cache_home=c1)
    w2, r2 = run_cli("batch", str(a2), "--with", "tda,fda", "--jobs", "2", "--json",
                     "--no-progress", cache_home=c2)
    w3, r3 = run_cli("batch", str(a3), "--with", "tda,fda", "--jobs", "2", "--json",
                     "--no-progress", cache_home=c2)
    wr, rr = run_cli("batch", str(a2), "--with", "tda,fda", "--jobs", "2", "--json",
                     "--no-progress", cache_home=c2)
    wr1, rr1 = run_cli("batch", str(a1), "--with", "tda,fda", "--jobs", "1", "--json",
                       "--no-progress", cache_home=c1)
    # start-up vs steady state (warm basis caches, fresh copies of the archive)
    st1 = stamped_run(s1, 1, c1)
    st2 = stamped_run(s2, 2, c2)
    cat = tmp / "catalog.sqlite"
    from railrec.catalog import build

    first = build(a2, cat)
    again = build(a2, cat)
    again2 = build(a2, cat)
    inc_rate = max(again.rate, again2.rate)

    res = {
        "passages": args.n, "distinct": args.distinct, "origin": origin,
        "samples_per_passage": n_samples, "setup_s": round(setup_s, 1),
        "read_decode_ceiling_per_s": round(ceiling, 1),
        "batch_jobs1": {"wall_s": round(w1, 2), "internal_s": r1["seconds"],
                        "per_s_wall": round(args.n / w1, 1), "processed": r1["processed"],
                        "failed": r1["failed"]},
        "batch_jobs2": {"wall_s": round(w2, 2), "internal_s": r2["seconds"],
                        "per_s_wall": round(args.n / w2, 1), "processed": r2["processed"],
                        "failed": r2["failed"]},
        "batch_jobs2_warm": {"wall_s": round(w3, 2), "internal_s": r3["seconds"],
                             "per_s_wall": round(args.n / w3, 1), "processed": r3["processed"],
                             "failed": r3["failed"]},
        "jobs2_fraction_of_ceiling": round(args.n / w2 / ceiling, 3),
        "jobs2_warm_fraction_of_ceiling": round(args.n / w3 / ceiling, 3),
        "rerun_jobs2": {"wall_s": round(wr, 2), "skipped": rr["skipped"],
                        "speedup_vs_first": round(w2 / wr, 1)},
        "rerun_jobs1": {"wall_s": round(wr1, 2), "skipped": rr1["skipped"],
                        "speedup_vs_first": round(w1 / wr1, 1)},
        "startup_jobs1": st1, "startup_jobs2": st2,
        "catalog_first_per_s": round(first.rate, 1),
        "catalog_incremental_no_change_per_s": round(inc_rate, 1),
        "cpus": os.cpu_count(), "load_avg": [round(x, 2) for x in os.getloadavg()],
    }
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"archive: {args.n} passages ({args.distinct} distinct, {origin}), "
              f"{n_samples} samples each; built in {setup_s:.1f} s; load avg {res['load_avg']}")
        print(f"read+decode ceiling (1 process): {ceiling:8.1f} passages/s")
        for k in ("batch_jobs1", "batch_jobs2", "batch_jobs2_warm"):
            r = res[k]
            print(f"{k:>12}: {r['per_s_wall']:8.1f} passages/s (wall {r['wall_s']} s incl. "
                  f"start-up, internal {r['internal_s']:.2f} s, processed {r['processed']}, "
                  f"failed {r['failed']})")
        print(f"jobs=2 / ceiling: {100 * res['jobs2_fraction_of_ceiling']:.0f} % cold basis cache, "
              f"{100 * res['jobs2_warm_fraction_of_ceiling']:.0f} % warm (target >= 50 %)")
        print(f"unchanged re-run: jobs=2 {wr:.2f} s ({res['rerun_jobs2']['speedup_vs_first']}x "
              f"faster), jobs=1 {wr1:.2f} s ({res['rerun_jobs1']['speedup_vs_first']}x faster) "
              f"(target >= 20x)")
        for k in ("startup_jobs1", "startup_jobs2"):
            r = res[k]
            print(f"{k:>12}: first result {r['first_result_s']} s after launch, steady state "
                  f"{r['steady_per_s']} passages/s (after the first 10 %), overall "
                  f"{r['overall_per_s']} passages/s (wall {r['wall_s']} s, warm basis cache, "
                  f"failed {r['failed']})")
        print(f"catalog build: first {first.rate:.0f} passages/s, incremental no-change "
              f"{inc_rate:.0f} passages/s (target >= 2000)")
    if args.workdir is None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
