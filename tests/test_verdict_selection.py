"""Selecting passages by quality verdict (issue #15): ``railrec batch --verdict`` and
``railrec catalog query|export --verdict`` through real CLI runs on a small archive of simulated
passages, healthy and faulty (a dead load cell; a train that stops on the site)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from railrec.verdicts import VerdictSelectionError, parse_verdicts
from tests.conftest import run_cli

ANALYZERS = "tda,fda"


# ------------------------------------------------------------------------------- parsing
def test_parse_terms_worst_and_per_analyzer():
    s = parse_verdicts(["degraded,fda:uncertain", " failed "])
    assert s.worst == {"degraded", "failed"} and s.per_analyzer == {("fda", "uncertain")}
    assert s.describe() == "degraded,failed,fda:uncertain"
    assert parse_verdicts(None) is None and parse_verdicts([]) is None
    # any term matches; the worst verdict is over the analyzers given
    assert s.matches({"tda": "ok", "fda": "degraded"})            # worst degraded
    assert s.matches({"tda": "ok", "fda": "uncertain"})           # fda:uncertain
    assert not s.matches({"tda": "uncertain", "fda": "ok"})       # worst uncertain, fda ok
    assert not s.matches({})                                      # no verdict: nothing
    assert parse_verdicts(["wim:FAILED"]).matches({"wim": "failed"})
    for bad in ("good", "fda:", ":ok", "fda:okay", ",", "a b:ok"):
        with pytest.raises(VerdictSelectionError, match="--verdict"):
            parse_verdicts([bad])


# ----------------------------------------------------------------------------- archive
@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """Four simulated passages analysed by ``railrec batch --with tda,fda`` (CLI)."""
    from railrec.mcapio import write_passage
    from railrec.simulate import simulate
    from railrec.simulate.faults import apply_faults, parse_fault

    root = tmp_path_factory.mktemp("verdicts") / "archive"
    (root / "day1").mkdir(parents=True)
    cases = [("day1/h1", dict(speed_mps=20.0, seed=1), []),
             ("day1/h2", dict(speed_mps=30.0, seed=2), []),
             ("dead", dict(speed_mps=20.0, seed=3), ["dead:s65l"]),
             ("stop", dict(speed_mps=10.0, seed=4, profile="stop-and-go:dwell=2"), [])]
    for name, kw, faults in cases:
        p = simulate(layout="L5", snr_db=20.0, **kw)
        if faults:
            p = apply_faults(p, [parse_fault(f) for f in faults], seed=1)
        write_passage(p, root / f"{name}.mcap")
    run_cli("batch", root, "--with", ANALYZERS, "--no-progress", check=True, timeout=600)
    return root


def _stored(root: Path) -> dict[str, dict[str, str]]:
    """{path: {analyzer: verdict}} as `railrec report --json` shows them (independent of the
    selection code)."""
    out = {}
    for f in sorted(root.rglob("*.mcap")):
        rep = json.loads(run_cli("report", "--json", f, check=True).stdout)
        out[str(f.resolve())] = {k: v["quality"]["verdict"] for k, v in rep.items()
                                 if isinstance(v, dict) and isinstance(v.get("quality"), dict)}
    return out


RANK = ("ok", "degraded", "uncertain", "failed")


def _expect(stored, worst=(), pairs=()):
    return {p for p, v in stored.items()
            if (v and max(v.values(), key=RANK.index) in worst)
            or any(v.get(a) == x for a, x in pairs)}


def test_batch_and_catalog_select_by_verdict(archive: Path, tmp_path: Path):
    stored = _stored(archive)
    assert all(set(v) == {"tda", "fda"} for v in stored.values())
    worst = {p: max(v.values(), key=RANK.index) for p, v in stored.items()}
    assert len(set(worst.values())) >= 2, worst  # the archive is not all one verdict

    def batch(*terms):
        args = ["batch", archive, "--with", ANALYZERS, "--no-progress", "--json", "--force"]
        for t in terms:
            args += ["--verdict", t]
        res = run_cli(*args, check=True, timeout=600)
        return json.loads(res.stdout)

    # the passages with a healthy worst verdict, re-run (--force): only those are touched
    want = _expect(stored, worst=("ok",))
    out = batch("ok")
    assert {o["path"] for o in out["outcomes"]} == want and out["processed"] == len(want)
    assert out["selection"] == {"verdict": "ok", "candidates": 4, "selected": len(want),
                                "unreadable": []}
    # a comma list and a repeated option: any term matches; per analyzer
    terms = ("degraded,failed", "tda:uncertain")
    want2 = _expect(stored, worst=("degraded", "failed"), pairs=[("tda", "uncertain")])
    out = batch(*terms)
    assert {o["path"] for o in out["outcomes"]} == want2
    assert out["selection"]["verdict"] == "degraded,failed,tda:uncertain"
    # the plain output says what was selected
    res = run_cli("batch", archive, "--with", ANALYZERS, "--no-progress", "--verdict",
                  "fda:degraded", check=True, timeout=600)
    n = len(_expect(stored, pairs=[("fda", "degraded")]))
    assert f"--verdict fda:degraded: {n} of 4 passages selected" in res.stdout
    # a bad term: one line naming it, non-zero exit, nothing run
    res = run_cli("batch", archive, "--verdict", "fine")
    assert res.returncode != 0 and "'fine' is not a verdict" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1

    # the catalog: the same rule from its verdict/verdicts columns
    cat = tmp_path / "cat.sqlite"
    run_cli("catalog", "build", archive, "-o", cat, check=True)

    def query(*args):
        res = run_cli("catalog", "query", cat, *args, "--json", check=True)
        return json.loads(res.stdout)

    rows = query("SELECT path, verdict, verdicts FROM passages ORDER BY path")
    assert {r["path"]: json.loads(r["verdicts"]) for r in rows} == stored
    assert {r["path"]: r["verdict"] for r in rows} == worst
    assert {r["path"] for r in query("--verdict", "ok")} == want
    got = query("SELECT path, speed_mps FROM passages ORDER BY path", "--verdict",
                "degraded,failed", "--verdict", "tda:uncertain")
    assert {r["path"] for r in got} == want2 and all(set(r) == {"path", "speed_mps"} for r in got)
    for v in RANK:  # every verdict: catalog == batch's rule == the reports
        assert {r["path"] for r in query("--verdict", f"fda:{v}")} == \
            _expect(stored, pairs=[("fda", v)])
    res = run_cli("catalog", "query", cat, "SELECT count(*) AS n FROM passages", "--verdict", "ok")
    assert res.returncode != 0 and "has no path column" in res.stderr
    out = tmp_path / "sel.csv"
    run_cli("catalog", "export", cat, "-o", out, "--verdict", "tda:uncertain", check=True)
    with open(out, newline="") as f:
        assert {r["path"] for r in csv.DictReader(f)} == _expect(stored,
                                                                 pairs=[("tda", "uncertain")])
