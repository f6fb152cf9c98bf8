"""Validation campaigns: grid parsing, metrics, the quick preset end to end, resume and the CLI."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from railrec import campaign as C
from railrec.analyzers import campaign_metrics as M
from railrec.passage import Passage, Signal

try:  # the real simulator and analyzers (built by other parts of railrec)
    from railrec.analysis import get_analyzer_class
    from railrec.simulate import add_noise as _sim_add_noise  # noqa: F401
    from railrec.simulate import simulate as _sim_simulate  # noqa: F401

    get_analyzer_class("tda"), get_analyzer_class("fda")
    HAVE_STACK, WHY = True, ""
except Exception as err:  # pragma: no cover - only before the simulator/analyzers exist
    HAVE_STACK, WHY = False, f"simulator/analyzers not importable: {type(err).__name__}: {err}"

needs_stack = pytest.mark.skipif(not HAVE_STACK, reason=WHY)


# ------------------------------------------------------------------ backend hook (synthetic)
def synth_simulate(vehicle="manchester", carbody_mass_t=None, speed_mps=20.0, layout="L1",
                   fs=1000.0, lowpass_hz=None, snr_db=None, xb=0.0, yb=0.0, seed=0, kind="load_cell",
                   train=None):
    """Stand-in for railrec.simulate.simulate built on tests/synthetic.py (quasi-static)."""
    from railrec.simulate.layouts import LAYOUTS
    from tests.synthetic import synthetic_passage

    sleepers = LAYOUTS[layout] if isinstance(layout, str) else tuple(layout)
    w = 9.81e3 * (carbody_mass_t or 30.0) / 8.0 + 20e3
    p = synthetic_passage(speed=speed_mps, sleepers=sleepers, fs=fs, wheel_load=(w, w), seed=seed)
    p.truth["axle_count"] = 4
    p.truth["static_wheel_loads_N"] = {"left": [w] * 4, "right": [w] * 4}
    p.truth["vehicles"] = [{"mass_t": 8 * w / 9.81e3, "cog_m": {"x": 0.0, "y": 0.0}}]
    p.truth["snr_db"] = None
    return p


def synth_add_noise(p, snr_db, seed=0):
    rng = np.random.default_rng(seed)
    sig = [Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns,
                  samples=s.samples + rng.normal(0, math.sqrt(np.mean(s.samples**2) / 10 ** (snr_db / 10)),
                                                 s.samples.shape)) for s in p.signals]
    return Passage(station=p.station, signals=sig, info=dict(p.info), truth=dict(p.truth))


# ------------------------------------------------------------------------------ parsing
def test_campaign_file_parses_layouts_and_defaults(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('name = "mine"\nlayouts = ["L2", [60, 64, 68]]\nspeeds_mps = [10, 20]\n'
                 'masses_t = [20]\nsnr_db = [8, "none"]\niterations = 3\ncount_iterations = 7\n'
                 '[settings.fda]\nthreshold_db = -24\n')
    c = C.load_campaign(f)
    g = c.groups[0]
    assert [lay.name for lay in g.layouts] == ["L2", "S60-64-68"]
    assert g.layouts[1].n_sleepers == 3 and g.layouts[1].spacing == 3
    assert g.layouts[1].length_m == pytest.approx(4.8)
    assert g.snrs_db == (8.0, None)
    assert g.n_iter(8.0) == 7 and g.n_iter(None) == 1
    plan = C.plan_campaign(c, {"x": 1})
    assert len(plan.sims) == 2 * 2 * 1
    # per sim: SNR 8 -> one unit of 7 iterations (chunk 100), noise-free -> one unit of 1
    assert len(plan.units) == 4 * 2
    assert sorted({(u.it0, u.it1) for u in plan.units}) == [(0, 1), (0, 7)]
    # keys are deterministic and change with the analyzer fingerprint (stale results not reused)
    assert [u.key for u in C.plan_campaign(c, {"x": 1}).units] == [u.key for u in plan.units]
    assert {u.key for u in C.plan_campaign(c, {"x": 2}).units}.isdisjoint({u.key for u in plan.units})


@pytest.mark.parametrize("text, match", [
    ('layouts = ["L1"]\nspeeds = [1]\n', r"c\.toml: unknown key 'speeds'"),
    ('layouts = ["L99"]\n', r"c\.toml: .*unknown layout 'L99'"),
    ('layouts = ["L1"]\nspeeds_mps = [-3]\n',
     r"c\.toml: campaign\.speeds_mps: -3\.0 is out of range \(expected speeds > 0\)"),
    ('layouts = ["L1"]\niterations = 0\n',
     r"c\.toml: campaign\.iterations: 0 is out of range \(expected an integer ≥ 1\)"),
    ('layouts = ["L1"]\nsnr_db = ["loud"]\n', r"snr_db: 'loud' is not a number"),
    ('speeds_mps = [10]\n', r"c\.toml: campaign: missing required key 'layouts'"),
    ('layouts = ["L1"]\n[recommendation]\nwim = 1\n',
     r"c\.toml: recommendation: unknown key 'wim' \(expected one of speed_pct, count_pct, "),
    ('layouts = ["L1"]\n[recommendation]\nspeed_pct = "low"\n',
     r"c\.toml: recommendation\.speed_pct: 'low' is not a number"),
    ('layouts = ["L1"]\n[recommendation]\nwim_pct = 1\nweighing_pct = 2\n',
     r"recommendation\.weighing_pct: the same criterion as 'weighing_pct'"),
    ('layouts = ["L1"]\nseed = -1\n', r"c\.toml: seed: -1 is out of range"),
    ('layouts = ["L1"]\nchunk = 1.5\n', r"c\.toml: chunk: 1\.5 is not an integer"),
    ('layouts = ["L1"]\nsettings = 3\n', r"c\.toml: settings: 3 is not a table"),
    ('layouts = [1', r"invalid TOML"),
    ('[[group]]\nlayouts = ["L1"]\nfoo = 1\n', r"group\[0\]: unknown key 'foo'"),
])
def test_campaign_file_errors_name_file_and_key(tmp_path, text, match):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(C.CampaignError, match=match):
        C.load_campaign(f)


def test_recommendation_keys_and_the_older_name(tmp_path):
    """``weighing_pct`` is the criterion's name; ``wim_pct`` (campaign files written before the
    campaign code became name-free) is still read as the same criterion."""
    f = tmp_path / "c.toml"
    f.write_text('layouts = ["L1"]\n[recommendation]\nspeed_pct = 0.4\nwim_pct = 0.7\n')
    rec = C.load_campaign(f).recommendation
    assert (rec.speed_pct, rec.count_pct, rec.weighing_pct) == (0.4, 0.0, 0.7)
    f.write_text('layouts = ["L1"]\n[recommendation]\nweighing_pct = 0.3\n')
    assert C.load_campaign(f).recommendation.weighing_pct == 0.3


def test_presets_have_the_thesis_grids():
    ch3 = C.get_campaign("thesis-ch3")
    g = ch3.groups[0]
    assert len(g.layouts) == 16 and g.speeds_mps == C.SPEEDS_CH3
    assert g.masses_t == (10.0, 20.0, 30.0, 40.0, 50.0) and g.snrs_db == (8.0, 4.0)
    assert g.count_iterations == 1000 and g.iterations >= 40
    plan = C.plan_campaign(ch3, {})
    assert len(plan.sims) == 16 * 9 * 5  # simulated once, shared by both SNRs and all iterations
    assert sum(u.it1 - u.it0 for u in plan.units) == 16 * 9 * 5 * 2 * 1000
    ch6 = C.get_campaign("thesis-ch6")
    names = {g.name: g for g in ch6.groups}
    assert names["wheel-loads"].lowpass_hz == (10.0, 20.0, 30.0, 40.0)
    assert names["layouts"].lowpass_hz == (20.0,) and len(names["layouts"].layouts) == 16
    assert (3.0, 0.0) in names["cog-x"].cog_offsets_m and (0.0, 0.5) in names["cog-y"].cog_offsets_m
    with pytest.raises(C.CampaignError, match="unknown preset 'nope'"):
        C.get_campaign("nope")


def test_reference_tables_are_complete_and_sourced():
    src = C.reference_sources()
    for tab in ("3.4", "3.5", "3.6", "3.8", "3.9", "3.10", "3.11"):
        rows = C.load_reference(f"tab{tab.replace('.', '_')}")
        assert len(rows) == 144, tab
        assert {r["layout"] for r in rows} == {f"L{i}" for i in range(1, 17)}
        assert src[f"tab{tab.replace('.', '_')}.csv"]["table"] == tab
    t34 = {(r["layout"], float(r["speed_mps"])): float(r["value_pct"]) for r in C.load_reference("tab3_4")}
    assert t34[("L1", 70.0)] == 4.69 and t34[("L16", 2.0)] == 0.04  # spot checks against the thesis
    t39 = {(r["layout"], float(r["speed_mps"])): r for r in C.load_reference("tab3_9")}
    assert float(t39[("L2", 30.0)]["value_pct"]) == -0.77 and t39[("L2", 30.0)]["mass_t"] == "20"
    assert len(C.load_reference("tab6_2")) == 32 and len(C.load_reference("tab3_7")) == 36
    assert {r["xb_m"] for r in C.load_reference("tab6_4")} == {"0.0", "1.0", "2.0", "3.0"}


# ------------------------------------------------------------------------------ metrics
def test_speed_table_follows_thesis_definitions():
    import pyarrow as pa

    rows = []
    # two masses; E_v per iteration (signed) -> |.|, MC mean per mass, mean over masses
    for M, errs in ((10.0, [1.0, -3.0]), (50.0, [0.5, 0.5])):
        for it, e in enumerate(errs):
            rows.append({"analyzer": "fda", "snr_db": 8.0, "phase": "speed", "layout": "L1",
                         "speed_mps": 20.0, "mass_t": M, "speed_err_pct": e})
    t = pa.table({k: [r[k] for r in rows] for k in rows[0]})
    st = C.speed_tables(C.Frame(t), "fda", 8.0)
    assert st["E_mv"][("L1", 20.0)] == pytest.approx((2.0 + 0.5) / 2)
    assert st["E_Mv_max"][("L1", 20.0)] == (pytest.approx(2.0), 10.0)
    assert st["E_mv_signed"][("L1", 20.0)] == pytest.approx((-1.0 + 0.5) / 2)


def test_wim_and_crossing_time_metrics():
    truth = {"static_wheel_loads_N": {"left": [50e3, 50e3], "right": [40e3, 40e3]},
             "vehicles": [{"mass_t": 18.0, "cog_m": {"x": 0.1, "y": 0.05}}],
             "axle_times_s": {"a": [1.0, 2.0], "b": [1.5, 2.5]}}
    s = {"wheel_loads_kN": {"left": [50.5, 50.0], "right": [40.0, 39.0]}, "total_mass_t": 18.18,
         "vehicles": [{"cog_m": {"x": 0.1, "y": 0.045}}]}
    m = M.wheel_load_metrics(s, truth)
    assert m["e_max_pct"] == pytest.approx(2.5)  # right wheel 2: 1 kN of 40 kN
    assert m["mass_err_pct"] == pytest.approx(1.0)
    assert m["cog_y_err_m"] == pytest.approx(0.005) and m["cog_x_err_m"] == pytest.approx(0.0)
    assert json.loads(m["wheel_err_pct"])["left"][0] == pytest.approx(1.0)
    pct, ms = M.time_errors({"axle_times_s": {"a": [1.01, 2.0], "b": [1.5, 2.5]}}, truth)
    assert pct == pytest.approx(1.0) and ms == pytest.approx(10.0)
    pct, _ = M.time_errors({"axle_times_s": {"a": [1.0], "b": [1.5, 2.5]}}, truth)
    assert math.isnan(pct)  # wrong count: no axle-to-axle match


def test_thesis_crossing_time_definition():
    """eq. 3.2 + 3.6: per-axle errors on the first sleeper, Monte Carlo mean, then max over axles."""
    truth = {"axle_times_s": {"b": [1.5, 2.5], "a": [1.0, 2.0]}}  # "a" is reached first
    assert M.first_sleeper(truth) == "a"
    e = json.loads(M.first_sleeper_errors({"axle_times_s": {"a": [1.01, 1.98],
                                                                 "b": [9.0, 9.0]}}, truth))
    assert e == pytest.approx([1.0, 1.0])  # sensor b (not first) does not enter
    assert M.first_sleeper_errors({"axle_times_s": {"a": [1.0]}}, truth) == ""
    # mean per axle then max differs from the mean of per-passage maxima
    per_axle = [[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]
    assert C.thesis_time_error(per_axle) == pytest.approx(2 / 3)
    assert np.mean([max(r) for r in per_axle]) == pytest.approx(1.0)
    assert math.isnan(C.thesis_time_error([]))


def test_count_only_units_keep_their_keys_across_metric_versions(monkeypatch):
    """A metrics bump re-runs the speed/crossing-time units only, not the 1000-iteration count units."""
    spec = {"name": "k", "layouts": ["L3"], "speeds_mps": [20.0], "masses_t": [20.0],
            "snr_db": [8.0], "iterations": 4, "count_iterations": 10, "analyzers": ["tda", "fda"],
            "timing": False, "chunk": 2}
    c = C.campaign_from_dict(spec)
    before = {(u.it0, u.it1): u.key for u in C.plan_campaign(c, {}).units}
    from railrec.campaign import plan as planning

    monkeypatch.setattr(planning, "METRICS_VERSION", C.METRICS_VERSION + 1)
    after = {(u.it0, u.it1): u.key for u in C.plan_campaign(c, {}).units}
    changed = {k for k in before if before[k] != after[k]}
    assert changed == {(0, 2), (2, 4)}  # the units holding speed iterations 0..3
    assert len(before) == 5


def test_backend_hook_is_reproducible_and_resumable(tmp_path):
    """Synthetic passages through the documented test hook: same seeds -> same rows; resume."""
    spec = {"name": "syn", "layouts": ["L3"], "speeds_mps": [20.0], "masses_t": [20.0, 40.0],
            "snr_db": [8.0], "iterations": 3, "count_iterations": 5, "analyzers": ["tda", "fda"],
            "timing": False, "chunk": 2}
    c = C.campaign_from_dict(spec)
    backend = (synth_simulate, synth_add_noise)
    s1 = C.run_campaign(c, tmp_path / "a", progress=False, backend=backend)
    assert s1.sims_run == 2 and s1.units_run == 2 * 3  # 5 iterations in chunks of 2
    s2 = C.run_campaign(c, tmp_path / "b", progress=False, backend=backend)
    a = (tmp_path / "a" / "results.csv").read_text()
    b = (tmp_path / "b" / "results.csv").read_text()
    rows_a = list(csv.DictReader(a.splitlines()))
    rows_b = list(csv.DictReader(b.splitlines()))
    assert len(rows_a) == 2 * 5 * 2  # masses × iterations × analyzers
    for ra, rb in zip(rows_a, rows_b):
        ra.pop("time_ms"), rb.pop("time_ms")
        assert ra == rb
    assert {r["phase"] for r in rows_a if int(r["it"]) >= 3} == {"count"}
    seeds = {r["noise_seed"] for r in rows_a}
    assert len(seeds) == 2 * 5  # one noise realisation per cell and iteration, shared by analyzers
    s3 = C.run_campaign(c, tmp_path / "a", progress=False, backend=backend)
    assert s3.sims_run == 0 and s3.units_run == 0
    assert (tmp_path / "a" / "results.csv").read_text().count("\n") == a.count("\n")


def test_dask_engine_matches_local(tmp_path):
    """A real dask LocalCluster (2 worker processes, loopback) gives the same rows as local."""
    spec = {"name": "syn", "layouts": ["L3"], "speeds_mps": [20.0], "masses_t": [20.0, 40.0],
            "snr_db": [8.0], "iterations": 2, "count_iterations": 3, "analyzers": ["tda", "fda"],
            "timing": False, "chunk": 2}
    c = C.campaign_from_dict(spec)
    backend = (synth_simulate, synth_add_noise)
    C.run_campaign(c, tmp_path / "local", progress=False, backend=backend, report=False)
    s = C.run_campaign(c, tmp_path / "dask", jobs=2, progress=False, backend=backend,
                       report=False, engine="dask")
    assert s.units_run == 2 * 2
    import pyarrow.parquet as pq

    def rows(d):
        t = pq.read_table(d / "results.parquet").to_pylist()
        for r in t:
            r.pop("time_ms", None)
            for k, v in r.items():
                if isinstance(v, float) and math.isnan(v):
                    r[k] = None  # NaN != NaN
        return sorted(t, key=lambda r: tuple(str(v) for v in r.values()))

    C.run_campaign(c, tmp_path / "local", progress=False, backend=backend)
    C.run_campaign(c, tmp_path / "dask", progress=False, backend=backend)
    assert rows(tmp_path / "local") == rows(tmp_path / "dask")
    with pytest.raises(C.CampaignError, match="engine='spark'"):
        C.run_campaign(c, tmp_path / "x", progress=False, backend=backend, engine="spark")


# ------------------------------------------------------------------- quick preset (real)
@needs_stack
def test_quick_preset_end_to_end(tmp_path):
    out = tmp_path / "quick"
    c = C.get_campaign("quick")
    stats = C.run_campaign(c, out, jobs=1, progress=False)
    assert stats.estimate_seconds is not None and stats.estimate_seconds > 0
    for name in ("results.parquet", "results.csv", "report.md", "campaign.json",
                 "tables/speed_fda_snr8.csv", "tables/count_tda_snr4.csv", "tables/layouts.csv"):
        assert (out / name).is_file(), name
    import pyarrow.parquet as pq

    t = pq.read_table(out / "results.parquet")
    g = c.groups[0]
    n_cells = len(g.layouts) * len(g.speeds_mps) * len(g.masses_t) * len(g.snrs_db)
    n_speed_rows = n_cells * g.count_iterations * 2  # tda + fda on every iteration
    wim_rows = [r for r in t.to_pylist() if r["group"] == "wim"]
    assert t.num_rows == n_speed_rows + len(wim_rows)
    assert {r["analyzer"] for r in wim_rows} == {"fda", "wim"}
    with open(out / "results.csv") as fh:
        assert sum(1 for _ in fh) == t.num_rows + 1

    report = (out / "report.md").read_text()
    for needle in ("# Validation campaign `quick`", "## Error definitions", "E_mv", "## Speed",
                   "vs thesis Tab. 3.4", "vs thesis Tab. 3.8", "vs thesis Tab. 3.11",
                   "## Axle counting", "## Weigh-in-motion", "## Layout recommendation",
                   "## Computing time: TDA vs FDA", "Tab. 3.14",
                   "## Summary: ours against the thesis and the Cramér–Rao bound"):
        assert needle in report, needle
    assert re.search(r"\*\*(Recommended: L\d+|No layout meets the criteria)", report)
    # every speed cell of the grid is in the Tab. 3.4 comparison: ours, signed, thesis, bound,
    # ours/bound and a verdict (no ✅/❌ marks in the speed tables)
    sect = report.split("vs thesis Tab. 3.4")[1].split("###")[0].split("<details>")[1]
    assert "❌" not in report.split("## Speed")[1].split("## Axle counting")[0]
    for lay in ("L1", "L3", "L7"):
        lines = [x for x in sect.splitlines() if x.startswith(f"| {lay} |")]
        assert len(lines) == 3, lines
        for x in lines:
            cols = [c.strip() for c in x.strip("|").split("|")]
            assert cols[-1] in C.VERDICTS, x
            assert float(cols[5]) > 0 and float(cols[6]) == pytest.approx(  # ours / bound
                float(cols[2]) / float(cols[5]), rel=0.02, abs=0.006), x  # of 3-decimal values
    # the reported numbers are recomputed independently from the tidy rows
    rows = [r for r in t.to_pylist() if r["analyzer"] == "tda" and r["snr_db"] == 8.0
            and r["phase"] == "speed" and r["layout"] == "L3" and r["speed_mps"] == 40.0]
    per_mass = {}
    for r in rows:
        per_mass.setdefault(r["mass_t"], []).append(abs(r["speed_err_pct"]))
    assert all(len(v) == g.iterations for v in per_mass.values())
    e_mv = float(np.mean([np.mean(v) for v in per_mass.values()]))
    tab = {(r["layout"], float(r["speed_mps"])): float(r["E_mv_pct"])
           for r in csv.DictReader(open(out / "tables" / "speed_tda_snr8.csv"))}
    assert tab[("L3", 40.0)] == pytest.approx(e_mv, rel=1e-5)
    line = next(x for x in sect.splitlines() if x.startswith("| L3 | 40 |"))
    assert C._fmt(e_mv, 3) == line.split("|")[3].strip()
    # plots are real PNG files
    pngs = sorted(out.glob("*.png"))
    assert {p.name for p in pngs} >= {"speed_vs_speed_fda_snr8.png", "speed_vs_layout_tda_snr4.png",
                                      "convergence_fda.png"}
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 2000
    # resume: nothing is recomputed, the outputs are the same
    again = C.run_campaign(c, out, jobs=1, progress=False, report=False)
    assert again.sims_run == 0 and again.units_run == 0
    assert pq.read_table(out / "results.parquet").num_rows == t.num_rows


@needs_stack
def test_cli_campaign_small_file(tmp_path):
    from typer.testing import CliRunner

    from railrec.cli import app

    f = tmp_path / "small.toml"
    f.write_text('name = "small"\nlayouts = ["L2"]\nspeeds_mps = [30]\nmasses_t = [30]\n'
                 'snr_db = [8]\niterations = 2\nanalyzers = ["fda"]\ntiming = false\n')
    r = CliRunner().invoke(app, ["campaign", str(f), "-o", str(tmp_path / "o"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "estimated wall time" in r.output and "report:" in r.output
    assert "vs thesis Tab. 3.8" in (tmp_path / "o" / "report.md").read_text()
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", "from railrec.cli import main; main()", "campaign",
                        str(tmp_path / "missing.toml"), "-o", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "cannot read campaign file" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
