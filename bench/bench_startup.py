#!/usr/bin/env python3
"""Start-up benchmark (issue 17): wall time of a warm ``railrec analyze`` of one passage.

Hyperfine-like: simulate one passage (default vehicle, L1, 20 m/s), run ``railrec analyze``
once to warm numba's cache and the WIM basis cache, then N timed runs of the real console
script in a fresh process each. Prints the median / min / max wall time, the analyzers' own
time (the ``(NNN ms)`` the command prints), the difference (process start-up: interpreter,
imports, numba cache loading) and the import time of the heavy modules measured in separate
fresh interpreters (``python -c "import X"``; each includes numpy and what X imports).

    python bench/bench_startup.py [--runs 10] [--stages 5] [--keep DIR] [--compare RAILREC]

``--compare RAILREC`` times a second ``railrec`` console script (e.g. main's, in its own venv) on
a copy of the same passage, interleaved run by run with this one, so both see the same load.
The warm-up runs write Python's bytecode caches even when ``PYTHONDONTWRITEBYTECODE`` is set
(without them every process compiles railrec's modules from source: ~0.28 s CPU).

``--stages N`` (default 5; 0: off) also runs the steps of a warm ``railrec analyze`` one by one
in N fresh interpreters (the command's own calls, in its order) and prints the median CPU
(user+sys of the process) and wall time of each: importing the CLI, building the pipeline
(the analyzer modules), the first-run check (imports numba), reading the passage, each
analyzer (FDA's first call loads its numba kernel from the cache: NRT and the object code,
without numba's target-context refresh, ``fda_kernels._light_cache_load``), writing the
estimates back, and FDA run again in the same process (its algorithm alone,
the kernel loaded). Like the command, the steps run with one BLAS thread
(``railrec.executor.one_blas_thread`` before numpy loads).

``--serve N`` (default 10; 0: off) then starts ``railrec serve`` (a resident warmed worker, in a
private temporary runtime directory) and times N warm ``railrec analyze`` runs through it:
wall time, the client's CPU and the server's forked workers' CPU (``cutime+cstime`` of the
server from ``/proc``), and checks that every run went through the server (its log).
The floor of a fresh process (``--floor``, default on) is measured too: ``python -c pass``,
``import numpy``, ``import numba`` and numpy + numba + the FDA kernel's cache load (its
warm-up; and the same through numba's own loader, which refreshes the target context), each
CPU median of 3 fresh interpreters.

Quote the load average (printed) beside every number: the machine is shared.
"""

from __future__ import annotations

import argparse
import json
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


def timed(cmd: list[str], cwd: Path, env: dict | None = None) -> tuple[float, str]:
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=True, env=env)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    CPU.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
    return wall, r.stdout


STAGES = r"""
import json, os, sys, time
from railrec.executor import one_blas_thread
one_blas_thread()  # as `railrec analyze` does, before numpy loads
T, W = time.process_time, time.perf_counter
res, t, w = {}, T(), W()
def mark(name):
    global t, w
    res[name] = (T() - t, W() - w)
    t, w = T(), W()
import railrec.cli
mark("import railrec.cli (typer, commands)")
from railrec.analysis import Pipeline
import railrec.analysis as A
pipe = Pipeline(None, {}, None)
mark("Pipeline: analyzer modules (numpy, kernels)")
from railrec.plugins import compile_pending
compile_pending(list(pipe.order))
mark("first-run check (imports numba)")
from railrec import mcapio
mcapio.read_passage(sys.argv[1])
mark("read the passage (not reused: process reads it again)")
orig = A.run_analyzer
def timed(an, passage, upstream, *a, **k):
    t0, w0 = T(), W()
    r = orig(an, passage, upstream, *a, **k)
    res["analyzer " + an.name + (" (+ numba cache load)" if an.name == "fda" else "")] =         (T() - t0, W() - w0)
    return r
A.run_analyzer = timed
t1, w1 = T(), W()
pipe.process(sys.argv[1], force=True)
mark("process (all analyzers + read + write)")
an = [v for k, v in res.items() if k.startswith("analyzer ")]
res["process minus analyzers (read, health, write)"] = (
    res["process (all analyzers + read + write)"][0] - sum(c for c, _ in an),
    res["process (all analyzers + read + write)"][1] - sum(x for _, x in an))
res["total in process"] = (T(), None)
again = {}
A.run_analyzer = lambda an, *a, **k: (again.setdefault(an.name, T()), orig(an, *a, **k),
                                      again.__setitem__(an.name, T() - again[an.name]))[1]
pipe.process(sys.argv[1], force=True)
res["fda again in the same process (kernel loaded: the algorithm)"] = (again["fda"], None)
print(json.dumps(res))
"""


def stages(cmd_python: str, work: Path, runs: int, env: dict | None = None) -> dict:
    """Median (CPU s, wall s) per step of a warm analyze, each run in a fresh interpreter."""
    rows: dict[str, list[tuple[float, float | None]]] = {}
    for _ in range(runs):
        r = subprocess.run([cmd_python, "-c", STAGES, "p.mcap"], cwd=work, capture_output=True,
                           text=True, check=True, env=env)
        for k, v in json.loads(r.stdout.strip().splitlines()[-1]).items():
            rows.setdefault(k, []).append(tuple(v))
    return {k: (statistics.median(c for c, _ in v),
                None if v[0][1] is None else statistics.median(x for _, x in v))
            for k, v in rows.items()}


FLOOR = {
    "python -c pass": "pass",
    "import numpy (one BLAS thread)": "import numpy",
    "import numpy, numba": "import numpy, numba",
    "numpy + numba + FDA kernel cache load (warm-up)":
        "from railrec.analyzers.fda_warm import warm_kernel; warm_kernel()",
    "the same through numba's own loader (target-context refresh)":
        "from railrec.analyzers import fda_kernels as K; k = K.gn_kernel(); "
        "del k._cache.load_overload; from railrec.analyzers.fda_warm import warm_kernel; "
        "warm_kernel()",
}


def floor(work: Path) -> None:
    """CPU of what any fresh `railrec analyze` process must load (median of 3 each)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    print(f"floor of a fresh process, CPU median of 3 (load {os.getloadavg()[0]:.2f}):")
    for label, code in FLOOR.items():
        cpu = []
        for _ in range(3):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run([sys.executable, "-c", code], cwd=work, check=True, env=env)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
        print(f"  {label:<50} {statistics.median(cpu):.3f} s CPU")


def _children_cpu(pid: int) -> float:
    """cutime + cstime (s) of process ``pid``: the CPU of its reaped children."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[13]) + int(fields[14])) / os.sysconf("SC_CLK_TCK")


def served(cmd: list[str], work: Path, runs: int) -> None:
    """Warm `railrec analyze` through a `railrec serve` started here (private runtime dir)."""
    rt = Path(tempfile.mkdtemp(prefix="railrec-bench-serve-"))  # mode 0700
    env = dict(os.environ, RAILREC_SERVE_DIR=str(rt))
    env.pop("RAILREC_SERVE", None)
    log = work / "serve.log"
    with open(log, "w") as err:
        srv = subprocess.Popen(cmd + ["serve"], cwd=work, env=env, stdout=subprocess.DEVNULL,
                               stderr=err)
    try:
        t0 = time.perf_counter()
        while "ready on" not in log.read_text():
            if srv.poll() is not None or time.perf_counter() - t0 > 600:
                raise SystemExit(f"railrec serve did not start: {log.read_text()}")
            time.sleep(0.05)
        print(f"railrec serve ready after {time.perf_counter() - t0:.2f} s "
              f"(loads and warms every analyzer once)")
        walls, client, worker, inner = [], [], [], []
        for _ in range(runs):
            c0 = _children_cpu(srv.pid)
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t1 = time.perf_counter()
            r = subprocess.run(cmd + ["analyze", "p.mcap"], cwd=work, env=env, check=True,
                               capture_output=True, text=True)
            walls.append(time.perf_counter() - t1)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            client.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
            time.sleep(1.2)  # the server reaps its worker within 1 s
            worker.append(_children_cpu(srv.pid) - c0)
            m = re.search(r"\((\d+) ms\)", r.stdout)
            inner.append(int(m.group(1)) / 1e3 if m else float("nan"))
        n_served = log.read_text().count("analyze p.mcap in ")
        med = statistics.median(walls)
        print(f"warm `railrec analyze p.mcap` through `railrec serve`, {runs} runs "
              f"({n_served} served): median {med:.3f} s wall (min {min(walls):.3f}, max "
              f"{max(walls):.3f}); analyzers median {statistics.median(inner):.3f} s; CPU median "
              f"client {statistics.median(client):.3f} s + server worker "
              f"{statistics.median(worker):.3f} s; target <= 1 s wall: "
              f"{'met' if med <= 1.0 and n_served == runs else 'NOT met'} "
              f"(load {os.getloadavg()[0]:.2f})")
    finally:
        subprocess.run(cmd + ["serve", "--stop"], cwd=work, env=env, capture_output=True)
        try:
            srv.wait(timeout=30)
        except subprocess.TimeoutExpired:
            srv.kill()
        shutil.rmtree(rt, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--keep", type=Path, default=None, help="work directory to keep")
    ap.add_argument("--stages", type=int, default=5,
                    help="fresh interpreters for the per-step breakdown (0: skip it)")
    ap.add_argument("--serve", type=int, default=10,
                    help="warm analyzes through `railrec serve` (0: skip it)")
    ap.add_argument("--floor", type=int, default=1, help="measure a fresh process' floor (0: no)")
    ap.add_argument("--compare", default=None,
                    help="a second railrec console script, timed interleaved with this one")
    args = ap.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    os.environ["RAILREC_SERVE"] = "0"  # the in-process figures never use a running server
    work = args.keep or Path(tempfile.mkdtemp(prefix="railrec-bench-startup-"))
    work.mkdir(parents=True, exist_ok=True)
    cmd = railrec_cmd()
    print(f"load average before: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} "
          f"{os.getloadavg()[2]:.2f} on {os.cpu_count()} cores")
    subprocess.run(cmd + ["simulate", "--speed", "20", "--seed", "1", "-o", "p.mcap"],
                   cwd=work, check=True, capture_output=True)
    # the warm-up writes the bytecode caches (a normal installation has them)
    env_pyc = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    if "PYTHONDONTWRITEBYTECODE" in os.environ:
        print("PYTHONDONTWRITEBYTECODE is set: the warm-up runs write the bytecode caches anyway")
    cmds = {"this": (cmd, "p.mcap")}
    if args.compare:
        shutil.copy(work / "p.mcap", work / "q.mcap")
        cmds["compare"] = ([args.compare], "q.mcap")
    for key, (c, name) in cmds.items():
        first, _ = timed(c + ["analyze", name], work, env_pyc)
        timed(c + ["analyze", name], work, env_pyc)
        print(f"first analyze ({key}; may compile numba kernels / build a basis): {first:.2f} s")
    res: dict[str, tuple[list, list, list]] = {k: ([], [], []) for k in cmds}
    for _ in range(args.runs):
        for key, (c, name) in cmds.items():
            w, out = timed(c + ["analyze", name], work)
            res[key][0].append(w)
            res[key][2].append(CPU[-1])
            m = re.search(r"\((\d+) ms\)", out)
            res[key][1].append(int(m.group(1)) / 1e3 if m else float("nan"))
    for key, (walls, inner, cpus) in res.items():
        med, med_in = statistics.median(walls), statistics.median(inner)
        label = "" if key == "this" else f" ({args.compare})"
        print(f"warm `railrec analyze p.mcap`{label}, {args.runs} runs: median {med:.3f} s wall "
              f"(min {min(walls):.3f}, max {max(walls):.3f}); analyzers median {med_in:.3f} s; "
              f"process overhead {med - med_in:.3f} s; target <= 1 s wall: "
              f"{'met' if med <= 1.0 else 'NOT met'}; CPU (user+sys) median "
              f"{statistics.median(cpus):.3f} s (min {min(cpus):.3f}); "
              f"load {os.getloadavg()[0]:.2f}")
    t_none = statistics.median(timed([sys.executable, "-c", "pass"], work)[0] for _ in range(3))
    print(f"python -c pass: {t_none:.3f} s")
    for mod in MODULES:
        t = statistics.median(timed([sys.executable, "-c", f"import {mod}"], work)[0]
                              for _ in range(3))
        print(f"  import {mod:<24} {t:.3f} s (median of 3, fresh interpreter)")
    if args.stages > 0:
        print(f"steps of a warm analyze, median of {args.stages} fresh interpreters "
              f"(CPU = user+sys of the process; load {os.getloadavg()[0]:.2f}):")
        st = stages(sys.executable, work, args.stages)
        for k, (c, w) in st.items():
            print(f"  {k:<56} {c:6.3f} s CPU" + ("" if w is None else f" {w:6.3f} s wall"))
    if args.floor:
        floor(work)
    if args.serve > 0:
        served(cmd, work, args.serve)
    print(f"load average after: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} "
          f"{os.getloadavg()[2]:.2f}")
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
