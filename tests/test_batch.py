"""railrec batch: discovery, up-to-date detection, failures, engines, locking, SIGKILL safety."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import railrec
from railrec import analysis
from railrec.analysis import Analyzer, AnalyzerResult
from railrec.batch import clean_temp_files, discover, run_batch, stale_temp_files
from railrec.mcapio import raw_message_bytes
from tests.conftest import railrec_exe, run_cli
from tests.synthetic import synthetic_passage

BAD = ("corrupt.mcap", "truncated.mcap", "foreign.mcap")


def _make_archive(root: Path, n: int, bad: bool = True) -> list[Path]:
    """n good 6-sensor passages in sub-directories (+ a corrupt, a truncated, a foreign MCAP)."""
    good = []
    for i in range(n):
        d = root / f"day{i % 3}"
        d.mkdir(parents=True, exist_ok=True)
        p = synthetic_passage(speed=10.0 + 2.5 * (i % 9), sleepers=(64, 65, 66), snr_db=30,
                              seed=i)
        path = d / f"p{i:03d}.mcap"
        railrec.write(p, path)
        good.append(path)
    if bad:
        (root / "corrupt.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(300))
        data = good[0].read_bytes()
        (root / "day0" / "truncated.mcap").write_bytes(data[: len(data) // 2])
        from mcap.writer import Writer

        with open(root / "day1" / "foreign.mcap", "wb") as f:
            w = Writer(f)
            w.start()
            sid = w.register_schema("x", "jsonschema", b"{}")
            cid = w.register_channel("/odom", "json", sid)
            w.add_message(cid, 1, b"{}", 1)
            w.finish()
        (root / "notes.txt").write_text("ignored")
        (root / ".hidden").mkdir()
        (root / ".hidden" / "skip.mcap").write_bytes(b"x")
    return good


@pytest.fixture
def archive(tmp_path: Path) -> tuple[Path, list[Path]]:
    root = tmp_path / "archive"
    return root, _make_archive(root, 6)


def _state(paths: list[Path]) -> dict[str, tuple]:
    """Per file: (estimate summaries, provenance without timestamps)."""
    out = {}
    for p in paths:
        q = railrec.read(p, estimates=True)
        prov = {k: {kk: vv for kk, vv in v.items() if kk not in ("created_ns", "seconds")}
                for k, v in q.provenance.items()}
        est = {k: {kk: (vv.tolist() if isinstance(vv, np.ndarray) else vv)
                   for kk, vv in v.items()} for k, v in q.estimates.items()}
        out[p.name] = (est, prov)
    return out


def test_discover_finds_passages_recursively(archive):
    root, good = archive
    found = discover(root)
    assert found == discover(root)  # deterministic order
    names = sorted(os.path.basename(p) for p in found)
    assert names == sorted([g.name for g in good] + list(BAD))
    assert all(os.path.isabs(p) for p in found)
    assert discover(good[0]) == [str(good[0])]
    with pytest.raises(railrec.RailrecError, match="no such archive"):
        discover(root / "nope")


def test_batch_skips_up_to_date_and_reports_failures(archive):
    root, good = archive
    raw = {p: raw_message_bytes(p) for p in good}
    res = run_batch(root, names=["tda", "fda"], progress=False)
    assert (res.processed, res.skipped, res.failed, res.total) == (len(good), 0, 3, len(good) + 3)
    failed = dict(res.failures)
    assert sorted(os.path.basename(p) for p in failed) == sorted(BAD)
    for path, reason in failed.items():
        assert path in reason and "\n" not in reason
    assert "truncated" in failed[str(root / "day0" / "truncated.mcap")]
    assert "not a railrec passage" in failed[str(root / "day1" / "foreign.mcap")]
    for p in good:
        q = railrec.read(p)
        assert {"tda", "fda"} <= set(q.estimates) and raw_message_bytes(p) == raw[p]
        assert q.estimates["fda"]["summary"]["axle_count"] == 4
    before = _state(good)
    for use_cache in (True, False):  # by the archive's up-to-date cache, and by provenance
        again = run_batch(root, names=["tda", "fda"], progress=False, use_cache=use_cache)
        assert (again.processed, again.skipped, again.failed) == (0, len(good), 3)
        assert all(o.skipped == ["tda", "fda"] for o in again.outcomes if o.status == "skipped")
        assert _state(good) == before
    assert (root / ".railrec-batch-cache.sqlite").is_file()
    # a file rewritten behind the batch's back (stale estimates) misses the cache
    from railrec.mcapio import append_estimates

    append_estimates(good[0], "fda", {"summary": {"speed_mps": 0.0}},
                     {"analyzer": "fda", "version": "0.0.1", "config": {}, "input_digest": "x"})
    again = run_batch(root, names=["tda", "fda"], progress=False)
    assert again.processed == 1 and [o.path for o in again.outcomes
                                     if o.status == "processed"] == [str(good[0])]
    assert [o.ran for o in again.outcomes if o.status == "processed"] == [["fda"]]
    assert _state(good) == before
    forced = run_batch(root, names=["fda"], force=True, progress=False)
    assert forced.processed == len(good)
    d = res.to_dict()
    assert d["failed"] == 3 and len(d["failures"]) == 3 and d["passages_per_s"] > 0


class _FDADouble(Analyzer):
    """Test plugin depending on fda (stands in for wim so this test needs no calibration)."""

    name = "fdadouble"
    version = "1"
    requires = ("fda",)

    def run(self, passage, upstream):
        return AnalyzerResult(summary={"twice": 2 * upstream["fda"]["summary"]["speed_mps"]})


def test_changed_parameter_reruns_only_dependents(archive, monkeypatch):
    root, good = archive
    real_get, real_avail = analysis.get_analyzer_class, analysis.available
    monkeypatch.setattr(analysis, "get_analyzer_class",
                        lambda n: _FDADouble if n == "fdadouble" else real_get(n))
    monkeypatch.setattr(analysis, "available", lambda: {**real_avail(), "fdadouble": None})
    names = ["tda", "fda", "fdadouble"]
    assert run_batch(good, names=names, progress=False).processed == len(good)
    tda_before = {p.name: railrec.read(p).provenance["tda"]["created_ns"] for p in good}
    res = run_batch(good, names=names, settings={"fda": {"threshold_db": "-21"}}, progress=False)
    assert res.processed == len(good)
    for o in res.outcomes:
        assert o.ran == ["fda", "fdadouble"] and o.skipped == ["tda"]
    for p in good:
        q = railrec.read(p)
        assert q.provenance["tda"]["created_ns"] == tda_before[p.name]
        assert q.provenance["fda"]["config"]["threshold_db"] == -21
        assert q.estimates["fdadouble"]["summary"]["twice"] == pytest.approx(
            2 * q.estimates["fda"]["summary"]["speed_mps"])
    # the same settings again: everything up to date
    res = run_batch(good, names=names, settings={"fda": {"threshold_db": "-21"}}, progress=False)
    assert res.skipped == len(good)
    # a parameter of the dependent analyzer only: fda and tda stay
    assert run_batch(good, names=["tda"], progress=False).skipped == len(good)


def _wim_usable() -> bool:
    try:
        p = synthetic_passage(speed=20.0, sleepers=(64, 65, 66))
        analysis.Pipeline(["fda", "wim"]).run_passage(p)
        return True
    except Exception:  # noqa: BLE001 - wim needs the simulator (basis functions)
        return False


def test_changed_fda_parameter_reruns_wim_not_tda(archive):
    if not _wim_usable():
        pytest.skip("wim cannot run on a synthetic passage in this build")
    root, good = archive
    good = good[:1]
    names = ["tda", "fda", "wim"]
    assert run_batch(good, names=names, progress=False).processed == len(good)
    res = run_batch(good, names=names, settings={"fda": {"threshold_db": "-21"}}, progress=False)
    assert all(o.ran == ["fda", "wim"] and o.skipped == ["tda"] for o in res.outcomes)


def test_engines_give_identical_results(tmp_path: Path):
    from distributed import LocalCluster

    src = tmp_path / "src"
    good = _make_archive(src, 4)
    copies = {}
    for name in ("inproc", "pool", "dask"):
        shutil.copytree(src, tmp_path / name)
        copies[name] = tmp_path / name
    r1 = run_batch(copies["inproc"], names=["tda", "fda"], jobs=1, progress=False)
    r2 = run_batch(copies["pool"], names=["tda", "fda"], jobs=2, progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0", host="127.0.0.1") as cluster:
        r3 = run_batch(copies["dask"], names=["tda", "fda"], engine="dask",
                       scheduler=cluster.scheduler_address, progress=False)
        assert r3.engine == "dask"
        again = run_batch(copies["dask"], names=["tda", "fda"], engine="dask",
                          scheduler=cluster.scheduler_address, progress=False)
        assert again.skipped == len(good) and again.failed == 3

    def summary(r, root):
        return sorted((os.path.relpath(o.path, root), o.status, tuple(o.ran)) for o in r.outcomes)

    assert summary(r1, copies["inproc"]) == summary(r2, copies["pool"]) == \
        summary(r3, copies["dask"])
    states = {k: _state([v / g.relative_to(src) for g in good]) for k, v in copies.items()
              if k != "src"}
    assert states["inproc"] == states["pool"] == states["dask"]
    for g in good:
        raw = raw_message_bytes(g)
        for v in copies.values():
            assert raw_message_bytes(v / g.relative_to(src)) == raw


def test_cli_batch_summary_progress_and_exit_code(archive):
    root, good = archive
    res = run_cli("batch", root, "--with", "tda,fda", "--jobs", "2")
    assert res.returncode == 1, res.stderr
    assert "processed" in res.stdout and "passages/s" in res.stdout
    for b in BAD:
        assert b in res.stdout
    # not a TTY: plain progress lines with an ETA on stderr
    assert "batch:" in res.stderr and "ETA" in res.stderr and "\x1b[" not in res.stderr
    res = run_cli("batch", root, "--with", "tda,fda", "--json")
    assert res.returncode == 1
    d = json.loads(res.stdout)
    assert (d["processed"], d["skipped"], d["failed"]) == (0, len(good), 3)
    ok = run_cli("batch", *good, "--with", "fda", "--json", "--no-progress")
    assert ok.returncode == 0 and json.loads(ok.stdout)["skipped"] == len(good)
    assert ok.stderr == ""
    res = run_cli("batch", root, "--with", "nope")
    assert res.returncode == 1 and "unknown analyzer" in res.stderr
    res = run_cli("batch", root, "--set", "fda.no_such_param=1")
    assert res.returncode == 1 and "no_such_param" in res.stderr


def test_concurrent_batches_never_double_write(tmp_path: Path):
    root = tmp_path / "archive"
    good = _make_archive(root, 12, bad=False)
    raw = {p: raw_message_bytes(p) for p in good}
    cmd = railrec_exe() + ["batch", str(root), "--with", "tda,fda", "--json", "--no-progress"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    results = [json.loads(o[0]) for o in outs]
    assert all(p.returncode == 0 for p in procs), outs
    # each file analyzed exactly once in total; the other run found it up to date
    assert results[0]["processed"] + results[1]["processed"] == len(good)
    assert results[0]["skipped"] + results[1]["skipped"] == len(good)
    for p in good:
        q = railrec.read(p)
        assert set(q.provenance) == {"tda", "fda"} and raw_message_bytes(p) == raw[p]


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


def test_sigkill_leaves_every_file_old_or_new(tmp_path: Path):
    root = tmp_path / "archive"
    distinct = _make_archive(tmp_path / "distinct", 8, bad=False)
    good = []
    for i in range(80):  # enough work that a run outlasts the kill delay
        dst = root / f"d{i % 4}" / f"q{i:03d}.mcap"
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(distinct[i % len(distinct)], dst)
        good.append(dst)
    ref_root = tmp_path / "reference"
    shutil.copytree(tmp_path / "distinct", ref_root)
    assert run_batch(ref_root, names=["fda"], progress=False).processed == len(distinct)
    ref_state = _state([ref_root / d.relative_to(tmp_path / "distinct") for d in distinct])
    reference = {g.name: ref_state[distinct[i % len(distinct)].name] for i, g in enumerate(good)}
    raw = {p: raw_message_bytes(p) for p in good}
    files = discover(root)
    rng = np.random.default_rng(7)
    cmd = railrec_exe() + ["batch", str(root), "--with", "fda", "--force"]
    # how long the rewriting phase of an uninterrupted run takes on this machine, so that
    # the kills land mid-run however fast or loaded the machine is
    # (measured on a copy: the archive under test keeps its "no estimates yet" old state)
    timing_root = tmp_path / "timing"
    shutil.copytree(root, timing_root)
    timing_cmd = railrec_exe() + ["batch", str(timing_root), "--with", "fda", "--force"]
    busy = []
    for jobs in ("1", "2"):
        proc = subprocess.Popen(timing_cmd + ["--jobs", jobs], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, start_new_session=True)
        line = proc.stderr.readline()
        t_first = time.monotonic()
        assert line.startswith(b"batch:"), line
        proc.stderr.read()
        proc.wait(timeout=120)
        busy.append(time.monotonic() - t_first)
    kills_mid_run = 0
    for k in range(3):
        jobs = "2" if k % 2 else "1"
        proc = subprocess.Popen(cmd + ["--jobs", jobs], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, start_new_session=True)
        line = proc.stderr.readline()  # first progress line: files are being rewritten
        assert line.startswith(b"batch:"), line
        time.sleep(float(rng.uniform(0.05, 0.6)) * busy[k % 2])
        if proc.poll() is None:
            kills_mid_run += 1
            with contextlib.suppress(ProcessLookupError):
                if k % 2:
                    os.kill(proc.pid, signal.SIGKILL)  # the main process only: workers follow
                else:
                    os.killpg(proc.pid, signal.SIGKILL)  # the whole process group
        proc.wait(timeout=30)
        proc.stderr.close()
        deadline = time.monotonic() + 15
        while _group_alive(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _group_alive(proc.pid), "orphaned batch workers survived the kill"
        # every file is in its old or its new complete state
        assert discover(root) == files  # temp files never look like passages
        for p in good:
            q = railrec.read(p)
            assert raw_message_bytes(p) == raw[p]
            if "fda" in q.provenance or "fda" in q.estimates:
                est, prov = _state([p])[p.name]
                assert est["fda"] == reference[p.name][0]["fda"]
                assert prov["fda"] == reference[p.name][1]["fda"]
    assert kills_mid_run >= 2
    # a normal run completes and removes the temp files the killed runs left behind
    res = run_batch(root, names=["fda"], progress=False)
    assert res.failed == 0 and res.processed + res.skipped == len(good)
    assert not [f for f in root.rglob(".railrec-tmp-*")]
    assert _state(good) == reference


def test_stale_temp_files_are_cleaned(archive):
    root, good = archive
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = good[0].parent / f".railrec-tmp-{good[0].name}.{dead.pid}.123"
    stale.write_bytes(b"partial")
    live = good[1].parent / f".railrec-tmp-{good[1].name}.{os.getpid()}.456"
    live.write_bytes(b"in progress")
    assert stale_temp_files(root) == [str(stale)]
    res = run_batch(root, names=["fda"], progress=False)
    assert str(stale) in res.removed_temp_files and not stale.exists()
    assert live.exists()  # its writer (this process) is alive
    assert clean_temp_files(root) == []
    live.unlink()


def test_unchanged_rerun_uses_cache_without_loading_analyzers(tmp_path: Path, monkeypatch):
    root = tmp_path / "archive"
    good = _make_archive(root, 4, bad=False)
    first = run_batch(root, names=["fda"], progress=False)
    assert first.processed == len(good)
    built = []
    real = analysis.Pipeline

    class Counting(real):
        def __init__(self, *a, **k):
            built.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(analysis, "Pipeline", Counting)
    again = run_batch(root, names=["fda"], progress=False)
    assert again.skipped == len(good) and built == []  # decided from the cache alone
    assert again.pipeline == first.pipeline
    assert all(o.skipped == ["fda"] for o in again.outcomes)
    # other settings: the request misses the cache, the pipeline is built and files re-run
    other = run_batch(root, names=["fda"], settings={"fda": {"threshold_db": "-22"}},
                      progress=False)
    assert built == [1] and other.processed == len(good)
    # a file touched behind the batch's back gets the full provenance check
    run_batch(root, names=["fda"], progress=False)
    built.clear()
    os.utime(good[1])
    res = run_batch(root, names=["fda"], progress=False)
    assert built == [1] and res.skipped == len(good)
    assert run_batch(root, names=["fda"], progress=False, use_cache=False).skipped == len(good)
    # a corrupt cache only costs speed
    (root / ".railrec-batch-cache.sqlite").write_bytes(b"garbage" * 100)
    assert run_batch(root, names=["fda"], progress=False).skipped == len(good)
    built.clear()
    assert run_batch(root, names=["fda"], progress=False).skipped == len(good)
    assert built == []  # the damaged cache was rebuilt


# ====================================================== start-up and cold-cache costs
def test_batch_cleans_each_directory_once_for_a_file_list(tmp_path: Path, monkeypatch):
    from railrec import batch as B

    root = tmp_path / "archive"
    good = _make_archive(root, 6, bad=False)  # 3 directories
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = good[4].parent / f".railrec-tmp-{good[4].name}.{dead.pid}.123"
    stale.write_bytes(b"partial")
    searched = []
    real = B.clean_temp_files
    monkeypatch.setattr(B, "clean_temp_files", lambda r: searched.append(str(r)) or real(r))
    res = run_batch([str(p) for p in good], names=["tda"], progress=False)
    assert res.processed == len(good)
    dirs = sorted({str(p.parent) for p in good})
    assert len(dirs) == 3 and sorted(searched) == sorted(dirs * 2)  # at start and end only
    assert res.removed_temp_files == [str(stale)] and not stale.exists()
    # a directory root covers the files below it; a hidden directory is searched on its own
    hidden = root / ".h"
    hidden.mkdir()
    assert B._temp_dirs([root, good[0], good[5], hidden / "x.mcap"]) == [str(root)]
    (hidden / "x.mcap").write_bytes(b"x")
    assert B._temp_dirs([root, good[0], hidden / "x.mcap"]) == [str(root), str(hidden)]


_PROBE = '''
import sys
from concurrent.futures import ProcessPoolExecutor


def probe():
    """In a fresh worker, before any passage: was FDA's numba kernel loaded by the preload?"""
    import os
    from railrec.analyzers import fda_kernels as K

    loaded = len(K._GN_KERNEL[0].overloads) if K._GN_KERNEL else 0
    return os.getpid(), "railrec._warm" in sys.modules, loaded


if __name__ == "__main__":
    from railrec.batch import pool_context

    ctx = pool_context(sys.argv[1].split(","))
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as ex:
        print(sorted({f.result() for f in [ex.submit(probe) for _ in range(4)]}))
'''


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="forkserver pool on Linux")
def test_forkserver_workers_start_with_a_warm_fda_kernel(tmp_path: Path):
    pytest.importorskip("numba")
    script = tmp_path / "probe.py"
    script.write_text(_PROBE)
    out = {}
    for names in ("tda,fda", "tda"):  # with FDA the preload warms its kernel, else not
        res = subprocess.run([sys.executable, str(script), names], capture_output=True,
                             text=True, timeout=120, cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        out[names] = eval(res.stdout.strip().splitlines()[-1])
    assert out["tda,fda"] and all(warm and n >= 1 for _, warm, n in out["tda,fda"])
    assert out["tda"] and all(not warm and n == 0 for _, warm, n in out["tda"])


def _basis_key():
    from railrec.analyzers.wim_basis import SensorGeometry

    geoms = [SensorGeometry("a", "load_cell", 1.0, "left"),
             SensorGeometry("b", "load_cell", 1.0, "right")]
    return geoms, {"sensors": [g.key() for g in geoms], "test": "lock"}


def _slow_build(counter: Path, seconds: float):
    from railrec.analyzers.wim_basis import tabulate

    geoms, _ = _basis_key()

    def build():
        with open(counter, "a") as f:
            f.write(f"{os.getpid()}\n")
        time.sleep(seconds)
        return tabulate(geoms, lambda k, r, xi: np.exp(-xi ** 2) * (1 + k + 2 * r), 1.0, 0.01)

    return build


def _get_basis(cache_dir, counter, seconds, barrier, queue):
    from railrec.analyzers.wim_basis import BasisCache

    c = BasisCache(cache_dir)
    if barrier is not None:
        barrier.wait(timeout=30)
    b = c.get(_basis_key()[1], _slow_build(counter, seconds))
    if queue is not None:
        queue.put((c.builds, c.waits, c.disk_hits, b.values.tolist()))


def test_basis_cache_two_processes_build_a_new_basis_once(tmp_path: Path):
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    counter = tmp_path / "builds.txt"
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_get_basis, args=(tmp_path / "cache", counter, 1.0, barrier,
                                                  queue)) for _ in range(2)]
    for p in procs:
        p.start()
    got = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    assert len(counter.read_text().split()) == 1  # built by one process only
    # one built it; the other loaded it from disk (normally after waiting on the lock; on a
    # very loaded machine it may arrive only after the build, then without waiting)
    assert sorted((b, h) for b, w, h, _ in got) == [(0, 1), (1, 0)]
    assert got[0][3] == got[1][3]
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1
    assert not list((tmp_path / "cache").glob("*.tmp"))


def test_basis_cache_lock_of_a_killed_builder_is_free(tmp_path: Path):
    import multiprocessing as mp
    import threading

    from railrec.analyzers.wim_basis import BasisCache

    ctx = mp.get_context("fork")
    counter = tmp_path / "builds.txt"
    holder = ctx.Process(target=_get_basis, args=(tmp_path / "cache", counter, 3600, None, None))
    holder.start()
    deadline = time.monotonic() + 30
    while not counter.exists() and time.monotonic() < deadline:  # the holder is building
        time.sleep(0.01)
    assert counter.exists()
    killer = threading.Timer(0.3, os.kill, (holder.pid, signal.SIGKILL))
    killer.start()
    c = BasisCache(tmp_path / "cache", lock_timeout_s=60)
    b = c.get(_basis_key()[1], _slow_build(counter, 0.0))  # waits for the lock, then builds
    killer.join()
    holder.join(timeout=30)
    assert holder.exitcode == -signal.SIGKILL
    # no deadlock: built here after the holder died (waits is 0 only if the kill came first)
    assert c.builds == 1 and c.waits in (0, 1) and len(counter.read_text().split()) == 2
    assert BasisCache(tmp_path / "cache").get(_basis_key()[1], lambda: None).digest == b.digest


def test_basis_cache_builds_anyway_when_the_lock_is_held_too_long(tmp_path: Path):
    import fcntl

    from railrec.analyzers.wim_basis import BasisCache

    counter = tmp_path / "builds.txt"
    c = BasisCache(tmp_path / "cache", lock_timeout_s=0.2)
    c.get({"other": 1}, _slow_build(counter, 0.0))  # creates the directory
    digest = next((tmp_path / "cache").glob("*.npz")).stem
    c._mem.clear()
    # a live holder (another open file description) that never lets go
    from railrec.analyzers.wim_basis import BASIS_FORMAT, _digest

    key = _basis_key()[1]
    lock = tmp_path / "cache" / f"{_digest({'format': BASIS_FORMAT, **key})}.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        b = c.get(key, _slow_build(counter, 0.0))
    finally:
        os.close(fd)
    assert (c.builds, c.waits) == (2, 0) and b.digest != digest
    assert (tmp_path / "cache" / f"{b.digest}.npz").is_file()
