#!/usr/bin/env python3
"""Start-up benchmark (issue 17): wall time of a warm ``railrec analyze`` of one passage.

Hyperfine-like: simulate one passage (default vehicle, L1, 20 m/s), run ``railrec analyze``
once to warm numba's cache and the WIM basis cache, then N timed runs of the real console
script in a fresh process each. Prints the median / min / max wall time, the analyzers' own
time (the ``(NNN ms)`` the command prints), the difference (process start-up: interpreter,
imports, numba cache loading) and the import time of the heavy modules measured in separate
fresh interpreters (``python -c "import X"``; each includes numpy and what X imports).

    python bench/bench_startup.py [--runs 10] [--keep DIR]

Quote the load average (printed) beside every number: the machine is shared.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODULES = ["numpy", "scipy.fft", "scipy.ndimage", "scipy.signal", "numba", "typer", "railrec.cli",
           "railrec.analysis", "railrec.analyzers.fda", "railrec.analyzers.wim"]


def railrec_cmd() -> list[str]:
    exe = shutil.which("railrec", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "railrec.cli"]


CPU: list[float] = []  # user + sys CPU seconds of each timed child


def timed(cmd: list[str], cwd: Path) -> tuple[float, str]:
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    CPU.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
    return wall, r.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--keep", type=Path, default=None, help="work directory to keep")
    args = ap.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    work = args.keep or Path(tempfile.mkdtemp(prefix="railrec-bench-startup-"))
    work.mkdir(parents=True, exist_ok=True)
    cmd = railrec_cmd()
    print(f"load average before: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} "
          f"{os.getloadavg()[2]:.2f} on {os.cpu_count()} cores")
    subprocess.run(cmd + ["simulate", "--speed", "20", "--seed", "1", "-o", "p.mcap"],
                   cwd=work, check=True, capture_output=True)
    first, _ = timed(cmd + ["analyze", "p.mcap"], work)
    print(f"first analyze (may compile numba kernels / build a basis): {first:.2f} s")
    walls, inner, cpus = [], [], []
    for _ in range(args.runs):
        w, out = timed(cmd + ["analyze", "p.mcap"], work)
        walls.append(w)
        cpus.append(CPU[-1])
        m = re.search(r"\((\d+) ms\)", out)
        inner.append(int(m.group(1)) / 1e3 if m else float("nan"))
    med, med_in = statistics.median(walls), statistics.median(inner)
    print(f"warm `railrec analyze p.mcap`, {args.runs} runs: median {med:.3f} s wall "
          f"(min {min(walls):.3f}, max {max(walls):.3f}); analyzers median {med_in:.3f} s; "
          f"process overhead {med - med_in:.3f} s; target <= 1 s wall: "
          f"{'met' if med <= 1.0 else 'NOT met'}; CPU (user+sys) median "
          f"{statistics.median(cpus):.3f} s")
    t_none = statistics.median(timed([sys.executable, "-c", "pass"], work)[0] for _ in range(3))
    print(f"python -c pass: {t_none:.3f} s")
    for mod in MODULES:
        t = statistics.median(timed([sys.executable, "-c", f"import {mod}"], work)[0]
                              for _ in range(3))
        print(f"  import {mod:<24} {t:.3f} s (median of 3, fresh interpreter)")
    print(f"load average after: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} "
          f"{os.getloadavg()[2]:.2f}")
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
