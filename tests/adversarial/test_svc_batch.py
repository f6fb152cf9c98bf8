"""Adversarial tests of ``railrec batch`` (and the shared Dask cluster and --jobs checks of
``campaign``): worker counts, scheduler addresses, the local Dask cluster, the up-to-date
cache (docs/security.md)."""

from __future__ import annotations

import http.client
import os
import shutil
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import pytest

import railrec
from railrec.batch import CACHE_NAME, run_batch
from railrec.errors import RailrecError
from tests.conftest import run_cli
from tests.synthetic import synthetic_passage


def _archive(root: Path, n: int = 2) -> list[Path]:
    root.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        p = root / f"p{i}.mcap"
        railrec.write(synthetic_passage(speed=15.0 + 5 * i, sleepers=(64, 65), seed=i), p)
        out.append(p)
    return out


def _one_line_error(res: subprocess.CompletedProcess, *needles: str) -> str:
    assert res.returncode != 0, res.stdout + res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("jobs", ["-1", "0"])
def test_batch_jobs_must_be_positive(tmp_path: Path, jobs: str) -> None:
    paths = _archive(tmp_path / "a", 1)
    before = paths[0].read_bytes()
    res = run_cli("batch", tmp_path / "a", "--with", "tda", "--jobs", jobs, "--no-progress")
    _one_line_error(res, "--jobs", jobs)
    assert paths[0].read_bytes() == before
    assert not (tmp_path / "a" / CACHE_NAME).exists()


@pytest.mark.parametrize("jobs", ["-1", "0"])
def test_campaign_jobs_must_be_positive(tmp_path: Path, jobs: str) -> None:
    spec = tmp_path / "c.toml"
    spec.write_text('layouts = ["L1"]\nspeeds_mps = [20.0]\n')
    res = run_cli("campaign", spec, "-o", tmp_path / "out", "--jobs", jobs, "--estimate")
    _one_line_error(res, "--jobs", jobs)
    assert not (tmp_path / "out").exists()


def test_run_campaign_rejects_bad_jobs(tmp_path: Path) -> None:
    from railrec.campaign import campaign_from_dict, run_campaign

    c = campaign_from_dict({"layouts": ["L1"], "speeds_mps": [20.0]})
    with pytest.raises(RailrecError, match="jobs"):
        run_campaign(c, tmp_path / "out", jobs=-1, progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("address", ["notaurl", "http://127.0.0.1:8786", "tcp://host",
                                     "tcp://127.0.0.1:99999", "tcp://127.0.0.1:1/x"])
def test_bad_scheduler_is_a_one_line_error(tmp_path: Path, address: str) -> None:
    root = tmp_path / "a"
    _archive(root, 1)
    # every file up to date: the address used to be ignored silently (exit 0)
    run_cli("batch", root, "--with", "tda", "--no-progress", check=True)
    for extra in ([], ["--force"]):
        res = run_cli("batch", root, "--with", "tda", "--engine", "dask", "--scheduler", address,
                      "--no-progress", *extra)
        _one_line_error(res, "--scheduler", repr(address))
    with pytest.raises(RailrecError, match="scheduler"):
        run_batch(root, names=["tda"], engine="dask", scheduler=address, progress=False)


def test_good_scheduler_addresses() -> None:
    from railrec.daskcluster import check_scheduler

    assert check_scheduler("tls://10.0.0.5:8786") == "tls://10.0.0.5:8786"
    assert check_scheduler("127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert check_scheduler("tcp://[::1]:8786") == "tcp://[::1]:8786"


def test_batch_cache_does_not_follow_symlinks(tmp_path: Path) -> None:
    root = tmp_path / "a"
    _archive(root, 1)
    victim = tmp_path / "victim.db"
    con = sqlite3.connect(victim)
    con.execute("CREATE TABLE precious (x)")
    con.commit()
    con.close()
    before = victim.read_bytes()
    (root / CACHE_NAME).symlink_to(victim)
    res = run_cli("batch", root, "--with", "tda", "--no-progress")
    assert res.returncode == 0, res.stderr  # the batch runs, without its cache
    assert victim.read_bytes() == before
    assert (root / CACHE_NAME).is_symlink()
    # the journal SQLite would create next to the cache is not followed either
    (root / CACHE_NAME).unlink()
    (root / f"{CACHE_NAME}-journal").symlink_to(victim)
    res = run_cli("batch", root, "--with", "tda", "--no-progress", "--force")
    assert res.returncode == 0, res.stderr
    assert victim.read_bytes() == before


# ---------------------------------------------------------------- the local Dask cluster
def _tree(pid: int) -> set[int]:
    """pid and all its descendants (from /proc)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    out, todo = {pid}, [pid]
    while todo:
        p = todo.pop()
        for c, pp in parent.items():
            if pp == p and c not in out:
                out.add(c)
                todo.append(c)
    return out


def _listeners(pids: set[int]) -> set[tuple[str, int]]:
    """(address, port) of the TCP sockets the given processes listen on (``ss -ltnp``)."""
    res = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True)
    out = set()
    for line in res.stdout.splitlines():
        if any(f"pid={p}," in line for p in pids):
            host, port = line.split()[3].rsplit(":", 1)
            out.add((host, int(port)))
    return out


def _http_status(host: str, port: int) -> int | None:
    try:
        c = http.client.HTTPConnection(host.strip("[]"), port, timeout=2)
        c.request("GET", "/")
        return c.getresponse().status
    except (OSError, http.client.HTTPException):
        return None


def test_local_cluster_is_tls_loopback_without_dashboard() -> None:
    from distributed import Client

    from railrec.daskcluster import local_cluster

    with local_cluster(1) as client:
        addr = client.scheduler.address
        assert addr.startswith("tls://127.0.0.1:"), addr
        assert client.submit(sum, [1, 2]).result() == 3
        seen = _listeners(_tree(os.getpid()))
        assert seen and all(h == "127.0.0.1" for h, _ in seen), seen
        assert 8787 not in {p for _, p in seen}
        # nothing answers plain HTTP with content (no dashboard, no info/metrics pages)
        assert all((_http_status(h, p) or 404) >= 400 for h, p in seen), seen
        # a local process without the cluster's key cannot connect, so cannot run code
        for other in (addr.replace("tls://", "tcp://"), addr):
            with pytest.raises(Exception):
                Client(other, timeout="3s").submit(os.getpid).result(timeout=3)


def test_batch_dask_local_cluster_has_no_open_port(tmp_path: Path) -> None:
    """run_batch --engine dask (no --scheduler): no dashboard port, no plain-HTTP answers
    while it runs; same results as the local engine."""
    _archive(tmp_path / "local", 2)
    shutil.copytree(tmp_path / "local", tmp_path / "dask")
    seen: set[tuple[str, int]] = set()
    answers: dict[int, int | None] = {}
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            for h, p in _listeners(_tree(os.getpid())) - seen:
                seen.add((h, p))
                answers[p] = _http_status(h, p)
            time.sleep(0.05)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    try:
        rd = run_batch(tmp_path / "dask", names=["tda"], engine="dask", jobs=1, progress=False)
    finally:
        done.set()
        t.join(10)
    rl = run_batch(tmp_path / "local", names=["tda"], jobs=1, progress=False)
    assert seen, "the cluster's ports were not observed"
    assert all(h == "127.0.0.1" for h, _ in seen), seen
    assert 8787 not in {p for _, p in seen}
    assert all((s or 404) >= 400 for s in answers.values()), answers
    assert [(Path(o.path).name, o.status, o.ran) for o in rd.outcomes] == \
        [(Path(o.path).name, o.status, o.ran) for o in rl.outcomes]
    for a, b in zip(sorted((tmp_path / "dask").glob("*.mcap")),
                    sorted((tmp_path / "local").glob("*.mcap"))):
        assert railrec.read(a).estimates["tda"]["summary"] == \
            railrec.read(b).estimates["tda"]["summary"]
