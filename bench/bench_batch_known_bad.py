"""Benchmark: an up-to-date ``railrec batch`` with and without corrupt files (issue 17).

Builds an archive of ``--n`` passages (the synthetic 6-sensor passages of tests/synthetic.py,
10 distinct ones copied) plus ``--bad`` corrupt files, analyses it once
(``railrec batch --with tda,fda --jobs 2``), then times, interleaved ``--repeat`` times, the
real CLI in a subprocess (wall clock including interpreter start-up) on the up-to-date archive:

* ``clean``: a copy of the archive without the corrupt files;
* ``known-bad``: with the corrupt files, remembered as known bad (the default);
* ``retry``: with the corrupt files and ``--retry-failed`` (what every run did before: the
  corrupt files retried in a freshly started worker pool).

Target: ``known-bad`` as fast as ``clean``. Prints the load average beside the numbers (the
machine is shared).

Usage::

    python bench/bench_batch_known_bad.py [--n 200] [--bad 2] [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _railrec() -> list[str]:
    exe = Path(sys.executable).parent / "railrec"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "railrec.cli"]


def build(root: Path, n: int, bad: int) -> None:
    import railrec
    from tests.synthetic import synthetic_passage

    src = []
    for i in range(10):
        p = synthetic_passage(speed=10.0 + 2.5 * i, sleepers=(64, 65, 66), snr_db=30, seed=i)
        s = root / "_src" / f"s{i}.mcap"
        s.parent.mkdir(parents=True, exist_ok=True)
        railrec.write(p, s)
        src.append(s)
    for i in range(n):
        d = root / "archive" / f"day{i // 50:02d}"
        d.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src[i % len(src)], d / f"p{i:04d}.mcap")
    shutil.rmtree(root / "_src")
    shutil.copytree(root / "archive", root / "clean")
    for k in range(bad):
        (root / "archive" / f"corrupt{k}.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(300))


def run(*args: str) -> tuple[float, dict]:
    t0 = time.perf_counter()
    res = subprocess.run(_railrec() + ["batch", *args, "--with", "tda,fda", "--jobs", "2",
                                       "--json", "--no-progress"],
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode not in (0, 1):
        raise RuntimeError(res.stderr)
    return wall, json.loads(res.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--bad", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="railrec-bench-kb-"))
    try:
        build(tmp, args.n, args.bad)
        a, c = str(tmp / "archive"), str(tmp / "clean")
        w_first, r_first = run(a)
        run(c)
        run(a)  # the first re-run records nothing new; from here on every run is up to date
        times: dict[str, list[float]] = {"clean": [], "known-bad": [], "retry": []}
        loads = [os.getloadavg()[0]]
        for _ in range(args.repeat):
            for name, argv in (("clean", (c,)), ("known-bad", (a,)),
                               ("retry", (a, "--retry-failed"))):
                w, r = run(*argv)
                assert r["skipped"] == args.n and r["failed"] == (0 if name == "clean"
                                                                   else args.bad), r
                assert len(r["known_bad"]) == (args.bad if name == "known-bad" else 0), r
                times[name].append(w)
            loads.append(os.getloadavg()[0])
        res = {"passages": args.n, "corrupt": args.bad, "first_run_s": round(w_first, 2),
               "first_run_failed": r_first["failed"],
               **{k: {"median_s": round(statistics.median(v), 3),
                      "min_s": round(min(v), 3), "runs_s": [round(x, 3) for x in v]}
                  for k, v in times.items()},
               "known_bad_over_clean": round(statistics.median(times["known-bad"]) /
                                             statistics.median(times["clean"]), 2),
               "retry_over_clean": round(statistics.median(times["retry"]) /
                                         statistics.median(times["clean"]), 2),
               "load_avg_1min": [round(x, 2) for x in loads], "cpus": os.cpu_count()}
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            print(f"archive: {args.n} up-to-date passages (+{args.bad} corrupt); first run "
                  f"{w_first:.1f} s; load avg (1 min) {res['load_avg_1min']}")
            for k in times:
                print(f"{k:>10}: median {res[k]['median_s']:.2f} s, min {res[k]['min_s']:.2f} s "
                      f"(runs {res[k]['runs_s']})")
            print(f"known-bad / clean = {res['known_bad_over_clean']}, "
                  f"retry / clean = {res['retry_over_clean']} (target: known-bad ~ clean)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
