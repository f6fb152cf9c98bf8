"""railrec batch: progress counts and rates, and known-bad files remembered in the batch cache."""

from __future__ import annotations

import io
import os
from pathlib import Path

import pytest

import railrec
from railrec import analysis
from railrec.batch import Progress, _remember_failure, run_batch
from tests.conftest import run_cli
from tests.synthetic import synthetic_passage
from tests.test_batch import BAD, _make_archive


def _bad_paths(root: Path) -> list[str]:
    return sorted(str(p) for p in root.rglob("*.mcap")
                  if p.name in BAD and ".hidden" not in p.parts)


@pytest.fixture
def counting(monkeypatch):
    """Record every Pipeline built and every file it was asked to process."""
    built: list[int] = []
    opened: list[str] = []
    real = analysis.Pipeline

    class Counting(real):
        def __init__(self, *a, **k):
            built.append(1)
            super().__init__(*a, **k)

        def process_many(self, paths, force=False, **kw):
            opened.extend(str(p) for p in paths)
            return super().process_many(paths, force=force, **kw)

    monkeypatch.setattr(analysis, "Pipeline", Counting)
    return built, opened


def test_known_bad_files_are_not_retried_until_they_change(tmp_path: Path, counting):
    built, opened = counting
    root = tmp_path / "archive"
    good = _make_archive(root, 4)
    bad = _bad_paths(root)
    first = run_batch(root, names=["tda"], progress=False)
    assert (first.processed, first.failed, first.known_bad) == (len(good), 3, [])
    errors = dict(first.failures)
    # unchanged archive: decided from the cache alone, the bad files reported with their error
    built.clear(), opened.clear()
    again = run_batch(root, names=["tda"], progress=False)
    assert built == [] and opened == []
    assert (again.skipped, again.failed, sorted(again.known_bad)) == (len(good), 3, bad)
    assert dict(again.failures) == errors
    # a good file changed behind the batch's back: the pipeline runs, the bad files stay skipped
    os.utime(good[1])
    again = run_batch(root, names=["tda"], progress=False)
    assert built == [1] and opened == [str(good[1])]
    assert sorted(again.known_bad) == bad and dict(again.failures) == errors
    # --retry-failed opens them again (and they fail again)
    opened.clear()
    retried = run_batch(root, names=["tda"], progress=False, retry_failed=True)
    assert sorted(opened) == bad and retried.known_bad == [] and retried.failed == 3
    # --verify (no cache) and --force retry them too
    for kw in ({"use_cache": False}, {"force": True}):
        opened.clear()
        r = run_batch(root, names=["tda"], progress=False, **kw)
        assert set(bad) <= set(opened) and r.known_bad == [] and r.failed == 3
    # a bad file that changes is retried: a truncated file completed, a corrupt one rewritten
    trunc = next(p for p in bad if p.endswith("truncated.mcap"))
    Path(trunc).write_bytes(good[0].read_bytes())
    opened.clear()
    r = run_batch(root, names=["tda"], progress=False)
    assert opened == [trunc] and r.failed == 2 and r.processed + r.skipped == len(good) + 1
    assert sorted(r.known_bad) == [p for p in bad if p != trunc]
    # another pipeline (other settings) does not inherit the known-bad list
    opened.clear()
    r = run_batch(root, names=["tda"], settings={"tda": {"v_max_mps": "100"}}, progress=False)
    assert r.known_bad == [] and set(p for p in bad if p != trunc) <= set(opened)


def test_known_bad_identity_comes_from_the_pool_workers(tmp_path: Path, counting):
    built, opened = counting
    root = tmp_path / "archive"
    good = _make_archive(root, 4)
    first = run_batch(root, names=["tda"], jobs=2, progress=False)
    assert first.failed == 3 and first.processed == len(good)
    built.clear()
    again = run_batch(root, names=["tda"], jobs=2, progress=False)
    assert built == [] and sorted(again.known_bad) == _bad_paths(root)


def test_failures_that_may_pass_are_not_remembered(tmp_path: Path):
    assert _remember_failure("/a/p.mcap: truncated MCAP file (ends before the footer)")
    assert _remember_failure("/a/p.mcap: fda: no axle found")
    for msg in ("/a/p.mcap: commit failed: [Errno 28] No space left on device",
                "/a/p.mcap: worker failed: BrokenProcessPool: ...",
                "/a/p.mcap: dask task failed: KilledWorker: ...",
                "/a/p.mcap: PermissionError: [Errno 13] Permission denied",
                "/a/p.mcap: locked by another process for 30 s", None, ""):
        assert not _remember_failure(msg), msg
    # an unreadable file (an OS error) is retried every run
    root = tmp_path / "archive"
    _make_archive(root, 1, bad=False)
    p = tmp_path / "archive" / "day0" / "p000.mcap"
    if os.geteuid() == 0:
        pytest.skip("root reads files without read permission")
    p.chmod(0)
    try:
        assert run_batch(root, names=["fda"], progress=False).failed == 1
        assert run_batch(root, names=["fda"], progress=False).known_bad == []
    finally:
        p.chmod(0o644)


def test_progress_counts_increase_and_the_rate_excludes_skipped(tmp_path: Path):
    root = tmp_path / "archive"
    good = _make_archive(root, 6)
    total = len(good) + len(BAD)
    snaps: list[dict] = []
    out = io.StringIO()
    res = run_batch(root, names=["tda", "fda"], jobs=2,
                    progress=Progress(total, stream=out, tty=False, interval_s=0.0,
                                      on_change=snaps.append))
    assert res.processed == len(good)
    assert [s["done"] for s in snaps] == list(range(1, total + 1))  # one step per result
    assert [s["checked"] for s in snaps] == list(range(1, total + 1))
    for s in snaps:
        assert s["analysed_per_s"] == pytest.approx(s["processed"] / s["elapsed_s"])
        assert s["processed"] + s["skipped"] + s["failed"] == s["done"]
    assert snaps[-1]["eta_s"] == 0.0 and snaps[-1]["processed"] == len(good)
    text = out.getvalue()
    assert f"{total}/{total} checked" in text and "analysed/s" in text

    # second run: everything decided from the cache; nothing analysed, so the rate is 0
    # (not "284 333 passages/s"), and the bar has nothing to check
    snaps.clear()
    out = io.StringIO()
    res = run_batch(root, names=["tda", "fda"],
                    progress=Progress(total, stream=out, tty=False, on_change=snaps.append))
    assert len(res.known_bad) == 3 and res.analysed_rate == 0.0
    assert all(s["analysed_per_s"] == 0.0 and s["checked"] == 0 for s in snaps)
    assert snaps[-1]["to_check"] == 0
    assert snaps[-1]["from_cache"] == len(good) and snaps[-1]["known_bad"] == 3
    assert out.getvalue().strip() == \
        f"batch: nothing to check ({len(good)} up to date by cache, 3 known bad)"

    # one changed file among up-to-date ones: the bar is over that one file
    p = synthetic_passage(speed=20.0, sleepers=(64, 65, 66), snr_db=30, seed=99)
    railrec.write(p, good[2])
    snaps.clear()
    res = run_batch(root, names=["tda", "fda"],
                    progress=Progress(total, stream=io.StringIO(), tty=False,
                                      on_change=snaps.append))
    assert res.processed == 1 and snaps[-1]["to_check"] == 1 and snaps[-1]["checked"] == 1
    assert snaps[-1]["analysed_per_s"] > 0


def test_progress_bar_on_a_terminal_shows_analysed_and_up_to_date(tmp_path: Path):
    root = tmp_path / "archive"
    good = _make_archive(root, 3, bad=False)
    out = io.StringIO()
    run_batch(root, names=["fda"], progress=Progress(len(good), stream=out, tty=True))
    text = out.getvalue()
    assert f"{len(good)}/{len(good)}" in text and "analysed" in text and "up to date" in text
    assert "passages/s" not in text


def test_cli_mentions_known_bad_files_in_one_line(tmp_path: Path):
    root = tmp_path / "archive"
    _make_archive(root, 2)
    first = run_cli("batch", root, "--with", "fda", "--no-progress")
    assert first.returncode == 1 and first.stdout.count("\nfailed ") + \
        first.stdout.startswith("failed ") == 3
    again = run_cli("batch", root, "--with", "fda", "--no-progress")
    assert again.returncode == 1, again.stderr  # the archive still holds bad files
    lines = [ln for ln in again.stdout.splitlines() if "known-bad" in ln]
    assert lines == ["3 known-bad files skipped (unchanged since they failed); "
                     "--retry-failed to retry"]
    assert "failed /" not in again.stdout
    retry = run_cli("batch", root, "--with", "fda", "--no-progress", "--retry-failed")
    assert retry.returncode == 1 and "known-bad" not in retry.stdout
    assert retry.stdout.count("failed /") == 3
    js = run_cli("batch", root, "--with", "fda", "--no-progress", "--json")
    import json

    d = json.loads(js.stdout)
    assert len(d["known_bad"]) == 3 and d["failed"] == 3 and d["analysed_per_s"] == 0.0


def _progress_with_finals(total: int):
    """A plain Progress whose snapshots also record how many results (outcomes) had arrived."""
    finals: list[str] = []
    snaps: list[tuple[int, int, int]] = []  # (checked, processed, results so far)
    prog = Progress(total, stream=io.StringIO(), tty=False, interval_s=0.0,
                    on_change=lambda s: snaps.append((s["checked"], s["processed"], len(finals))))
    return prog, finals, snaps


def test_progress_moves_per_passage_inside_a_group(tmp_path: Path):
    # in process, files are analysed in groups of 8 committed together: the bar moves as each
    # file is done, before the group's results arrive (they only confirm the statuses)
    root = tmp_path / "archive"
    good = _make_archive(root, 6, bad=False)
    prog, finals, snaps = _progress_with_finals(len(good))
    res = run_batch(root, names=["tda"], jobs=1, progress=prog,
                    on_outcome=lambda o: finals.append(o.path))
    assert res.processed == len(good) and len(finals) == len(good)
    assert [s[0] for s in snaps] == list(range(1, len(good) + 1))  # one step per file
    assert [s[1] for s in snaps] == list(range(1, len(good) + 1))  # each one analysed
    assert all(s[2] == 0 for s in snaps)  # all before the group's commit and results


def test_progress_moves_per_passage_in_a_pool(tmp_path: Path):
    # 2 workers, 34 files: chunks of 2 files (railrec.batch._pool_chunks); the workers report
    # each file as it is done, so the bar runs ahead of the chunks' results
    from railrec.batch import _pool_chunks

    root = tmp_path / "archive"
    good = _make_archive(root, 34, bad=False)
    assert max(len(c) for c in _pool_chunks([str(p) for p in good], 2)) >= 2
    prog, finals, snaps = _progress_with_finals(len(good))
    res = run_batch(root, names=["tda"], jobs=2, progress=prog,
                    on_outcome=lambda o: finals.append(o.path))
    assert res.processed == len(good)
    assert [s[0] for s in snaps] == list(range(1, len(good) + 1))  # one step per file
    # a result is counted (snapshot) before on_outcome sees it: checked == results + 1 when
    # the bar moves with the results, as it did per chunk
    assert any(checked > results + 1 for checked, _, results in snaps)


def test_cli_batch_prints_a_line_per_passage_with_analysed_rates(tmp_path: Path):
    # the real command, output not a terminal: with RAILREC_PROGRESS_INTERVAL_S=0 one line per
    # checked file, in order; the rate counts analysed passages only
    root = tmp_path / "archive"
    good = _make_archive(root, 5)
    n = len(good) + len(BAD)
    env = {"RAILREC_PROGRESS_INTERVAL_S": "0"}
    res = run_cli("batch", root, "--with", "tda", "--jobs", "2", env=env)
    assert res.returncode == 1, res.stderr  # the archive holds bad files
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("batch: ") and "checked" in ln]
    import re

    parsed = [re.match(r"batch: (\d+)/(\d+) checked \(\d+ %\) analysed=(\d+) up-to-date=(\d+) "
                       r"failed=(\d+) ([\d.]+) analysed/s ETA", ln) for ln in lines]
    assert all(parsed), lines
    nums = [tuple(int(g) for g in m.groups()[:5]) for m in parsed]
    assert [x[0] for x in nums] == list(range(1, n + 1)) and {x[1] for x in nums} == {n}
    assert all(a + s + f == k for k, _, a, s, f in nums)
    assert nums[-1][2:] == (len(good), 0, len(BAD))
    assert res.stderr.count("batch: failed ") == len(BAD)
    assert float(parsed[-1].group(6)) > 0
    # again: nothing analysed, nothing to check, no rate
    again = run_cli("batch", root, "--with", "tda", "--jobs", "2", env=env)
    assert [ln for ln in again.stderr.splitlines() if ln.startswith("batch: ")] == \
        [f"batch: nothing to check ({len(good)} up to date by cache, {len(BAD)} known bad)"]


def _summary(res, root: Path) -> list[tuple]:
    return sorted((os.path.relpath(o.path, root), o.status, tuple(o.ran), tuple(o.skipped))
                  for o in res.outcomes)


def test_progress_moves_per_passage_on_dask_and_results_match_local(tmp_path: Path):
    # a real LocalCluster (railrec's own: 2 TLS workers on 127.0.0.1), 34 files in tasks of 2
    # (railrec.batch._chunk_size): the workers report each file as it is done, so the bar runs
    # ahead of the tasks' results; the files and outcomes are those of the local path
    import shutil

    from railrec.batch import _chunk_size
    from railrec.mcapio import raw_message_bytes
    from tests.test_batch import _state

    src = tmp_path / "src"
    good = _make_archive(src, 34, bad=False)
    assert _chunk_size(len(good), 2) >= 2
    local, dask = tmp_path / "local", tmp_path / "dask"
    shutil.copytree(src, local)
    shutil.copytree(src, dask)
    ref = run_batch(local, names=["tda"], jobs=1, progress=False)
    prog, finals, snaps = _progress_with_finals(len(good))
    res = run_batch(dask, names=["tda"], engine="dask", jobs=2, progress=prog,
                    on_outcome=lambda o: finals.append(o.path))
    assert res.engine == "dask" and res.processed == len(good) and len(finals) == len(good)
    assert len(snaps) > 1
    assert [s[0] for s in snaps] == list(range(1, len(good) + 1))  # monotonic, one per file
    assert [s[1] for s in snaps] == list(range(1, len(good) + 1))  # each one analysed
    # per chunk, checked would be at most results + 1 (the result counted before on_outcome)
    assert any(checked > results + 1 for checked, _, results in snaps)
    assert _summary(res, dask) == _summary(ref, local)
    rel = [g.relative_to(src) for g in good]
    assert _state([dask / r for r in rel]) == _state([local / r for r in rel])
    for r in rel:
        assert raw_message_bytes(dask / r) == raw_message_bytes(local / r) == \
            raw_message_bytes(src / r)


def test_dask_progress_ignores_other_batches_events(tmp_path: Path):
    # a scheduler shared with another batch (same event topic, another run id): its events —
    # here one naming a file of this archive as failed, sent while this batch runs — are not
    # counted; failures still reach the bar (early, then confirmed by the task's results)
    from distributed import Client, LocalCluster

    from railrec.batch import DASK_PROGRESS_TOPIC

    root = tmp_path / "archive"
    good = _make_archive(root, 16)
    total = len(good) + len(BAD)
    paths = sorted(str(p) for p in root.rglob("*.mcap") if ".hidden" not in p.parts)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0", host="127.0.0.1") as cluster, \
            Client(cluster.scheduler_address) as other:
        sent: list[int] = []

        def on_change(s: dict) -> None:
            if not sent:  # the other batch reports every file of this archive as failed
                for p in paths:
                    other.log_event(DASK_PROGRESS_TOPIC, ["other-run", p, "failed"])
                sent.append(s["checked"])
            snaps.append(s)

        snaps: list[dict] = []
        res = run_batch(root, names=["tda"], engine="dask", scheduler=cluster.scheduler_address,
                        progress=Progress(total, stream=io.StringIO(), tty=False, interval_s=0.0,
                                          on_change=on_change))
        assert len(other.get_events(DASK_PROGRESS_TOPIC)) >= len(paths) + len(good)
    assert sent and (res.processed, res.failed) == (len(good), len(BAD))
    assert [s["checked"] for s in snaps] == list(range(1, total + 1))
    assert (snaps[-1]["processed"], snaps[-1]["failed"]) == (len(good), len(BAD))
    assert all(s["failed"] <= len(BAD) for s in snaps)
