"""Signed crossing-time means in the validation report (issue #17): the metric, the tables, the
report sections, reports refreshed from older tables, and a tiny real campaign end to end."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from railrec import campaign as C
from railrec.analyzers import campaign_metrics as M
from railrec.campaign.store import SIGNED_TIME_COLUMNS, time_tables_from_csv
from railrec.campaign.thesis import time_verdict_section

try:  # the real simulator and analyzers
    from railrec.analysis import get_analyzer_class
    from railrec.simulate import simulate as _sim_simulate  # noqa: F401

    get_analyzer_class("fda")
    HAVE_STACK, WHY = True, ""
except Exception as err:  # pragma: no cover
    HAVE_STACK, WHY = False, f"simulator/analyzers not importable: {type(err).__name__}: {err}"

needs_stack = pytest.mark.skipif(not HAVE_STACK, reason=WHY)
REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- the metric
def test_signed_errors_have_the_signs_and_the_magnitudes_of_the_absolute_ones():
    truth = {"axle_times_s": {"b": [1.5, 2.5], "a": [1.0, 2.0]}}  # "a" is reached first
    est = {"axle_times_s": {"a": [0.99, 2.01], "b": [1.5, 2.53]}}
    pct, _ = M.time_errors(est, truth)
    sg = M.signed_time_error(est, truth)
    assert abs(sg) == pct == pytest.approx(1.2)  # b's second axle: +0.03 s of 2.5 s
    assert sg > 0
    late_first = {"axle_times_s": {"a": [0.97, 2.0], "b": [1.5, 2.5]}}
    assert M.signed_time_error(late_first, truth) == pytest.approx(-3.0)
    ab = json.loads(M.first_sleeper_errors(est, truth))
    s = json.loads(M.first_sleeper_signed_errors(est, truth))
    assert s == pytest.approx([-1.0, 0.5]) and [abs(x) for x in s] == ab  # same rounding
    # wrong count: no axle-to-axle match, like the absolute ones
    wrong = {"axle_times_s": {"a": [1.0], "b": [1.5, 2.5]}}
    assert math.isnan(M.signed_time_error(wrong, truth))
    assert M.first_sleeper_signed_errors(wrong, truth) == ""
    row = M.crossing_time_metrics({**est, "speed_mps": 20.0, "axle_count": 2},
                                  {**truth, "speed_mps": 20.0, "axle_count": 2})
    assert row["t_err_max_signed_pct"] == pytest.approx(1.2)
    assert json.loads(row["t_err_first_signed_pct"]) == s


# ---------------------------------------------------------------------------- the tables
def _frame(rows):
    import pyarrow as pa

    return C.Frame(pa.table({k: [r.get(k) for r in rows] for k in rows[0]}))


def _rows(signed: bool):
    """Two masses × 3 passages of L6 at 20 m/s: per passage the first-sleeper per-axle errors
    (signed) and the worst axle/sensor error (signed)."""
    per = {10.0: [([+0.2, -0.1], -0.4), ([+0.4, +0.1], +0.5), ([+0.3, -0.2], -0.3)],
           20.0: [([-0.1, -0.5], -0.6), ([+0.1, -0.3], -0.3), ([-0.2, -0.4], +0.7)]}
    rows = []
    for M_, ps in per.items():
        for first, worst in ps:
            r = {"analyzer": "fda", "snr_db": 8.0, "phase": "speed", "layout": "L6",
                 "speed_mps": 20.0, "mass_t": M_, "t_err_max_pct": abs(worst),
                 "t_err_max_ms": 1.0, "t_err_first_pct": json.dumps([abs(x) for x in first])}
            if signed:
                r["t_err_max_signed_pct"] = worst
                r["t_err_first_signed_pct"] = json.dumps(first)
            rows.append(r)
    return rows


def test_time_tables_signed_means_follow_the_definitions():
    tt = C.time_tables(_frame(_rows(True)), 8.0)
    cell = ("L6", 20.0)
    # thesis definition: per mass the axle with the largest mean |error| (M=10: axle 0, mean
    # 0.3; M=20: axle 1, mean 0.4), then the signed mean of that axle, then the mass mean
    assert tt["E_mTimax_th"][cell] == pytest.approx((0.3 + 0.4) / 2)
    assert tt["E_mTimax_th_signed"][cell] == pytest.approx((0.3 + (-0.4)) / 2)
    assert tt["E_MTimax_th_max"][cell] == (pytest.approx(0.4), 20.0)
    assert tt["E_MTimax_th_max_signed"][cell] == pytest.approx(-0.4)
    # conservative: the signed worst error, Monte Carlo mean, mass mean
    m10, m20 = np.mean([-0.4, 0.5, -0.3]), np.mean([-0.6, -0.3, 0.7])
    assert tt["E_mTimax_signed"][cell] == pytest.approx((m10 + m20) / 2)
    assert tt["E_MTimax_max"][cell][1] == 20.0  # mean |.| 0.533 > 0.4
    assert tt["E_MTimax_max_signed"][cell] == pytest.approx(m20)
    # rows of metrics version 3 (no signed columns): the same absolute values, no signed keys
    old = C.time_tables(_frame(_rows(False)), 8.0)
    assert not any(k in old for k in SIGNED_TIME_COLUMNS)
    for k in ("E_mTimax", "E_MTimax_max", "E_mTimax_th", "E_MTimax_th_max"):
        assert old[k] == tt[k]


def test_mixed_versions_give_no_signed_mean_from_part_of_the_passages():
    rows = _rows(True)
    for r in rows[:2]:  # two passages of M=10 from an older unit
        r["t_err_max_signed_pct"] = float("nan")
        r["t_err_first_signed_pct"] = ""
    tt = C.time_tables(_frame(rows), 8.0)
    cell = ("L6", 20.0)
    # the M=10 signed means are NaN, so the mass means are of M=20 alone
    assert tt["E_mTimax_th_signed"][cell] == pytest.approx(-0.4)
    assert tt["E_mTimax_signed"][cell] == pytest.approx(np.mean([-0.6, -0.3, 0.7]))


def test_old_tables_refresh_to_the_same_section():
    """A committed report's tables without the signed columns give the old section (refresh
    keeps it byte-identical); with them, our signed mean stands beside each absolute mean."""
    tables = REPO / "docs" / "validation" / "thesis-ch3" / "tables"
    p = tables / "crossing_times_fda_snr8.csv"
    with open(p, newline="", encoding="utf-8") as fh:
        has_new = "E_mTimax_thesis_signed_pct" in fh.readline()
    tts = {8.0: time_tables_from_csv(p)}
    text = time_verdict_section(tts, {}, {}, [])
    tab = [x for x in text.splitlines() if x.startswith("| metric |")][0]
    if has_new:
        assert tab.count("ours signed %") == 2
    else:
        assert "ours signed" not in tab and "no signed crossing-time mean" in text
    # synthetic new-style table: signed columns read back and shown
    tt = C.time_tables(_frame(_rows(True)), 8.0)
    text = time_verdict_section({8.0: tt}, {("L6", 20.0): {"mean": {"times_8": 0.3},
                                                           "max": {"times_8": 0.35}}}, {}, [])
    tab = [x for x in text.splitlines() if x.startswith("| metric |")][0].split("|")
    row = [x for x in text.splitlines() if x.startswith("| E_mTimax | 20 |")][0].split("|")
    assert tab[4].strip() == "ours signed %" and row[4].strip() == "-0.050"
    assert tab[11].strip() == "ours signed %"
    assert float(row[11]) == pytest.approx(tt["E_mTimax_signed"][("L6", 20.0)], abs=5e-4)
    grid = [x for x in text.split("<details>")[1].splitlines() if x.startswith("| L6 |")]
    assert [g.split("|")[2].strip() for g in grid] == [
        "E_mTimax thesis", "signed", "B", "ours/B", "E_mTimax conservative", "signed", "max \\"]
    assert grid[2].split("|")[3].strip() == "0.300" and grid[3].split("|")[3].strip() == "1.17"


# ------------------------------------------------------------------- a tiny real campaign
@needs_stack
def test_tiny_campaign_reports_signed_crossing_time_means(tmp_path):
    spec = {"name": "signed", "layouts": ["L6"], "speeds_mps": [20.0, 60.0], "masses_t": [20.0, 40.0],
            "snr_db": [8.0, 4.0], "iterations": 6, "count_iterations": 6, "analyzers": ["fda"],
            "timing": False, "chunk": 6}
    out = tmp_path / "out"
    C.run_campaign(C.campaign_from_dict(spec), out, jobs=1, progress=False)
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert rows and all("t_err_max_signed_pct" in r for r in rows)
    ok = [r for r in rows if r["t_err_first_pct"]]
    assert ok, "no passage with a crossing-time match"
    for r in ok:  # the signed errors are the absolute ones with a sign
        assert [abs(x) for x in json.loads(r["t_err_first_signed_pct"])] == \
            json.loads(r["t_err_first_pct"])
        assert abs(r["t_err_max_signed_pct"]) == pytest.approx(r["t_err_max_pct"], rel=1e-12)
    # the table's signed means, recomputed from the tidy rows
    for snr in (8.0, 4.0):
        with open(out / "tables" / f"crossing_times_fda_snr{snr:g}.csv", newline="") as fh:
            tab = {(r["layout"], float(r["speed_mps"])): r for r in csv.DictReader(fh)}
        assert set(SIGNED_TIME_COLUMNS.values()) <= set(next(iter(tab.values())))
        for v in (20.0, 60.0):
            sel = [r for r in ok if r["snr_db"] == snr and r["speed_mps"] == v]
            th, sg, cons = [], [], []
            for M_ in (20.0, 40.0):
                a = np.array([json.loads(r["t_err_first_pct"]) for r in sel if r["mass_t"] == M_])
                s = np.array([json.loads(r["t_err_first_signed_pct"]) for r in sel if r["mass_t"] == M_])
                i = int(np.argmax(a.mean(axis=0)))
                th.append(a.mean(axis=0)[i])
                sg.append(s[:, i].mean())
                cons.append(np.mean([r["t_err_max_signed_pct"] for r in sel if r["mass_t"] == M_]))
            t = tab[("L6", v)]
            assert float(t["E_mTimax_thesis_pct"]) == pytest.approx(np.mean(th), abs=1e-6)
            assert float(t["E_mTimax_thesis_signed_pct"]) == pytest.approx(np.mean(sg), abs=1e-6)
            assert float(t["E_mTimax_signed_pct"]) == pytest.approx(np.mean(cons), abs=1e-6)
            assert abs(float(t["E_mTimax_thesis_signed_pct"])) <= float(t["E_mTimax_thesis_pct"]) + 1e-6
    # verdicts.csv: every Tab. 3.7 row has our signed mean; the report shows it beside ours
    with open(out / "tables" / "verdicts.csv", newline="") as fh:
        t37 = [r for r in csv.DictReader(fh) if r["table"] == "3.7"]
    assert len(t37) == 2 * 2 * 2 * 2  # SNR × speeds × (E_mTimax, max over masses) × definitions
    assert all(r["ours_signed_pct"] != "" for r in t37)
    report = (out / "report.md").read_text()
    sect = report.split("## FDA crossing times")[1].split("\n## ")[0]
    assert "no signed crossing-time mean" not in sect and "metrics version 4" in sect
    hdr = [x for x in sect.splitlines() if x.startswith("| metric |")]
    assert len(hdr) == 2 and all(h.count("ours signed %") == 2 for h in hdr)
    # the speed tables of the max over masses have our signed mean too (not "–")
    speed = report.split("## Speed (")[1].split("\n## ")[0]
    mx = speed.split("max over masses of E_Mv")[1].split("<details>")[1].split("</details>")[0]
    cells = [x.split("|") for x in mx.splitlines() if x.startswith("| L6 |")]
    assert cells and all(c[4].strip() not in ("", "–") for c in cells)


@needs_stack
def test_refresh_from_new_tables_is_stable(tmp_path):
    """refresh_report rebuilds the same crossing-time section from the tables of a run (the
    signed columns survive the CSV round trip)."""
    spec = {"name": "signed2", "layouts": ["L6"], "speeds_mps": [40.0], "masses_t": [30.0],
            "snr_db": [8.0], "iterations": 4, "count_iterations": 4, "analyzers": ["fda"],
            "timing": False, "chunk": 4}
    out = tmp_path / "o"
    C.run_campaign(C.campaign_from_dict(spec), out, jobs=1, progress=False)
    before = (out / "report.md").read_text()
    copy = tmp_path / "copy"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("cache", "results.*"))
    (copy / "tables" / "bounds.csv").unlink(missing_ok=True)
    from railrec.bounds import bounds_of, cell_bounds
    from railrec.campaign.report import refresh_report
    from railrec.campaign.store import write_bounds_csv
    from railrec.npzpassage import load_npz

    # the run's bounds, as bench/bench_bounds.py writes them
    plan = C.plan_campaign(C.campaign_from_dict(spec), {})

    items = [((s.layout.name, s.speed_mps), bounds_of(load_npz(out / "cache" / "sims" / f"{s.key}.npz"), [8.0]))
             for s in plan.sims.values()]
    write_bounds_csv(copy / "tables" / "bounds.csv", cell_bounds(items))
    refresh_report(copy)
    after = (copy / "report.md").read_text()
    sect = lambda t: t.split("## FDA crossing times")[1].split("\n## ")[0]  # noqa: E731
    assert sect(after) == sect(before) and "ours signed %" in sect(after)


def test_splice_adds_signed_means_only_where_the_rerun_has_the_same_values(tmp_path):
    from railrec.campaign.report import splice_time_columns

    old_hdr = ["layout", "speed_mps", "E_mTimax_pct", "E_MTimax_max_pct", "mass_t", "max_abs_ms",
               "excluded_wrong_count", "E_mTimax_thesis_pct", "E_MTimax_thesis_max_pct",
               "thesis_mass_t"]
    same = ["L6", "20.0", "0.06", "0.07", "20.0", "1.2", "0", "0.04", "0.05", "20.0"]
    differs = ["L6", "2.0", "0.03", "0.033", "10.0", "4.2", "0", "0.021", "0.023", "10.0"]
    other = ["L1", "2.0", "0.02", "0.025", "50.0", "3.4", "0", "0.015", "0.017", "50.0"]
    dest, rerun = tmp_path / "dest", tmp_path / "rerun"
    dest.mkdir(), rerun.mkdir()
    name = "crossing_times_fda_snr4.csv"
    with open(dest / name, "w", newline="") as fh:
        csv.writer(fh).writerows([old_hdr, other, same, differs])
    signed = list(SIGNED_TIME_COLUMNS.values())
    with open(rerun / name, "w", newline="") as fh:
        csv.writer(fh).writerows([old_hdr + signed, same + ["0.001", "0.002", "-0.003", "0.004"],
                                  differs[:6] + ["5"] + differs[7:] + ["0.1", "0.2", "0.3", "0.4"]])
    assert splice_time_columns(dest, rerun) == {name: [1, 3]}
    with open(dest / name, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["E_mTimax_thesis_signed_pct"] for r in rows] == ["", "-0.003", ""]
    assert [r["E_mTimax_pct"] for r in rows] == ["0.02", "0.06", "0.03"]  # old columns kept
    tt = time_tables_from_csv(dest / name)
    assert tt["E_mTimax_th_signed"] == {("L6", 20.0): -0.003}
    with pytest.raises(ValueError, match="already has signed columns"):
        splice_time_columns(dest, rerun)
