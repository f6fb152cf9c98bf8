"""Campaign package (issue #16) and robustness grids (issue #15): metrics through the plugin
contract, a plugin's own metric columns, the fault / vehicle-profile axes, the robustness
report, the preset and its size, the executor."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from railrec import campaign as C
from railrec.analysis import Analyzer, AnalyzerResult
from railrec.campaign import execute, store
from tests.test_campaign import synth_add_noise, synth_simulate

BACKEND = (synth_simulate, synth_add_noise)


class FlatCheck(Analyzer):
    """A third-party style analyzer: counts the sensors that are not flat, names flat ones
    in its quality section, and reports metrics of its own (int, float, bool, list)."""

    name = "flatcheck"
    version = "0.1"

    def run(self, passage, upstream):
        flat = [s.sensor.id for s in passage.signals if float(np.ptp(s.samples)) == 0.0]
        used = [s.sensor.id for s in passage.signals if s.sensor.id not in flat]
        q = {"verdict": "degraded" if flat else "ok", "reasons": ["dead"] if flat else [],
             "sensors": {sid: {"use": "excluded" if sid in flat else "used", "reasons": []}
                         for sid in [s.sensor.id for s in passage.signals]}}
        return AnalyzerResult(estimates={}, summary={"good_sensors": len(used), "quality": q})

    @classmethod
    def campaign_metrics(cls, summary, estimates, truth):
        n = summary["good_sensors"]
        return {"good_sensors": n, "good_share": n / 6.0, "all_good": n == 6,
                "faults_seen": [f["kind"] for f in truth.get("faults", [])]}


def _passage():
    return synth_simulate(speed_mps=20.0, layout="L5")  # 6 sensors


# -------------------------------------------------------------------- metrics and columns
def test_metrics_come_from_the_plugin_and_become_typed_columns():
    p = _passage()
    ids = [s.sensor.id for s in p.signals]
    faults, faulty = execute.resolve_faults(["dead:S2"], ids)
    assert faults == [f"dead:{ids[1]}"] and faulty == [ids[1]]
    from railrec.simulate.faults import apply_faults

    bad = apply_faults(p, faults, seed=1)
    an = {"flatcheck": FlatCheck()}
    rows = []
    for passage, fl in ((p, []), (bad, faulty)):
        truth = passage.truth
        for r in C.analyze_iteration(an, ["flatcheck"], passage, truth, False, fl):
            rows.append({"campaign": "x", "it": 0, **r})
    healthy, faulty_row = rows
    assert healthy["good_sensors"] == 6 and faulty_row["good_sensors"] == 5
    assert healthy["verdict"] == "ok" and not healthy["flagged"]
    assert healthy["sensor_named"] is None  # no faulty sensor to name
    assert faulty_row["verdict"] == "degraded" and faulty_row["flagged"]
    assert faulty_row["sensor_named"] is True
    table = store.arrow_table(rows)
    import pyarrow as pa

    sch = table.schema
    assert list(sch.names[:len(C.ROW_COLUMNS)]) == list(C.ROW_COLUMNS)
    assert sch.field("good_sensors").type == pa.int64()
    assert sch.field("good_share").type == pa.float64()
    assert sch.field("all_good").type == pa.bool_()
    assert sch.field("faults_seen").type == pa.string()
    assert json.loads(table.column("faults_seen")[1].as_py()) == ["dead"]
    assert table.column("all_good").to_pylist() == [True, False]
    # count-only iterations run only analyzers that declare count columns
    assert C.analyze_iteration(an, ["flatcheck"], p, p.truth, True) == []


def test_metric_errors_of_a_plugin_are_recorded_not_raised():
    class Broken(FlatCheck):
        name = "broken"

        @classmethod
        def campaign_metrics(cls, summary, estimates, truth):
            raise KeyError("speed")

    p = _passage()
    (row,) = C.analyze_iteration({"broken": Broken()}, ["broken"], p, p.truth, False)
    assert row["status"] == "failed" and "campaign_metrics: KeyError" in row["error"]


def test_extra_columns_of_different_units_are_unified(tmp_path):
    import pyarrow as pa

    a = store.arrow_table([{"campaign": "x", "m": 1}, {"campaign": "x", "m": None}])
    b = store.arrow_table([{"campaign": "x", "m": 2.5}])
    c = store.arrow_table([{"campaign": "x", "m": None}])
    assert a.schema.field("m").type == pa.int64() and c.schema.field("m").type == pa.null()
    t = pa.concat_tables([a, c], promote_options="default")
    assert t.column("m").to_pylist() == [1, None, None]


def test_quality_columns_follow_the_spec_vocabulary():
    q = execute.quality_columns
    assert q({"speed_mps": 20}, ["s1"]) == {"verdict": "ok", "flagged": False, "reasons": "[]",
                                            "sensor_named": False}  # no quality: ok
    s = {"quality": {"verdict": "uncertain", "reasons": ["marginal_peak"],
                     "sensors": {"s1": {"use": "repaired"}, "s2": {"use": "used"}}}}
    assert q(s, ["s1"])["sensor_named"] is True and q(s, ["s1"])["flagged"] is True
    assert q(s, ["s1", "s2"])["sensor_named"] is False
    assert q(None, [])["verdict"] == "failed"


# ----------------------------------------------------------------------- grid and plan
def test_fault_axis_is_checked_when_the_file_is_loaded(tmp_path):
    f = tmp_path / "r.toml"
    f.write_text('layouts = ["L3"]\nfaults = ["none", "melt:S1"]\n')
    with pytest.raises(C.CampaignError,
                       match=r"r\.toml: campaign\.faults: 'melt:S1': unknown fault kind 'melt'"):
        C.load_campaign(f)
    f.write_text('layouts = ["L3"]\nfaults = ["clip:S1:level=2"]\n')
    with pytest.raises(C.CampaignError, match=r"faults"):
        C.load_campaign(f)
    f.write_text('layouts = ["L3"]\nfaults = ["none", "none"]\n')
    with pytest.raises(C.CampaignError, match="duplicate"):
        C.load_campaign(f)


def test_cells_without_the_new_axes_keep_their_keys():
    base = {"name": "k", "layouts": ["L3"], "speeds_mps": [20.0], "snr_db": [8.0],
            "iterations": 2, "analyzers": ["tda"]}
    plain = C.plan_campaign(C.campaign_from_dict(base), {"x": 1})
    explicit = C.plan_campaign(C.campaign_from_dict({**base, "faults": ["none"],
                                                     "accelerations_mps2": [0.0],
                                                     "profiles": ["none"]}), {"x": 1})
    assert [u.key for u in plain.units] == [u.key for u in explicit.units]
    assert list(plain.sims) == list(explicit.sims)
    rob = C.plan_campaign(C.campaign_from_dict({**base, "faults": ["none", "dead:S1"],
                                                "accelerations_mps2": [0.0, 1.0]}), {"x": 1})
    assert len(rob.sims) == 2 and len(rob.units) == 4  # faults share the simulation
    assert not {u.key for u in rob.units} & {u.key for u in plain.units}
    assert {u.faults for u in rob.units} == {(), ("dead:S1",)}
    assert {s.kwargs().get("acceleration_mps2") for s in rob.sims.values()} == {None, 1.0}


def test_robustness_preset_and_its_small_size():
    full = C.get_campaign("robustness")
    small = C.get_campaign("robustness", "small")
    g = {x.name: x for x in full.groups}
    assert {lay.name for lay in g["faults"].layouts} == {"L3", "L7", "L13"}
    assert g["faults"].snrs_db == (20.0, 8.0) and min(g["faults"].speeds_mps) == 5.0
    assert max(g["faults"].speeds_mps) == 80.0 and ((),) != g["faults"].faults
    kinds = {f[0].split(":")[0] for f in g["faults"].faults if f}
    assert kinds == {"dead", "clip", "spikes", "hum", "drift", "gain", "gap", "skew"}
    assert set(g["braking-acceleration"].accelerations_mps2) == {1.0, -1.0}
    n_full = sum(u.it1 - u.it0 for u in C.plan_campaign(full, {}).units)
    n_small = sum(u.it1 - u.it0 for u in C.plan_campaign(small, {}).units)
    assert n_small * 5 < n_full
    with pytest.raises(C.CampaignError, match="no size 'huge'"):
        C.get_campaign("robustness", "huge")


# ----------------------------------------------------------------------- end to end
def test_robust_campaign_end_to_end_with_healthy_twins(tmp_path):
    spec = {"name": "rob", "layouts": ["L5"], "speeds_mps": [20.0], "masses_t": [30.0],
            "snr_db": [20.0], "iterations": 2, "analyzers": ["tda"], "timing": False,
            "faults": ["none", "gain:S1:5", "dead:S2"]}
    c = C.campaign_from_dict(spec)
    C.run_campaign(c, tmp_path / "o", progress=False, backend=BACKEND)
    import pyarrow.parquet as pq

    t = pq.read_table(tmp_path / "o" / "results.parquet").to_pylist()
    assert len(t) == 3 * 2
    by = {(r["fault"], r["it"]): r for r in t}
    assert set(by) == {(f, i) for f in ("none", "gain:S1:5", "dead:S2") for i in (0, 1)}
    for i in (0, 1):  # the same noisy passage under each fault
        assert by[("none", i)]["noise_seed"] == by[("dead:S2", i)]["noise_seed"]
    assert all(r["verdict"] in ("ok", "degraded", "uncertain", "failed") for r in t)
    assert all(r["sensor_named"] is None for r in t if r["fault"] == "none")
    assert all(r["sensor_named"] in (True, False) for r in t if r["fault"] != "none")
    report = (tmp_path / "o" / "report.md").read_text()
    assert "## Robustness: faulty sensors and vehicle profiles" in report
    assert "Unflagged wrong axle counts over the grid" in report
    rows = list(csv.DictReader(open(tmp_path / "o" / "tables" / "robustness.csv")))
    cond = {r["condition"]: r for r in rows}
    assert set(cond) == {"healthy", "gain:S1:5", "dead:S2"}
    assert float(cond["healthy"]["speed_err_vs_healthy"]) == pytest.approx(1.0)
    # the healthy speed errors computed by hand from the rows
    h = np.mean([abs(r["speed_err_pct"]) for r in t if r["fault"] == "none"])
    d = np.mean([abs(r["speed_err_pct"]) for r in t if r["fault"] == "dead:S2"])
    assert float(cond["dead:S2"]["speed_err_vs_healthy"]) == pytest.approx(d / h, rel=1e-5)
    assert int(cond["dead:S2"]["passages"]) == 2
    wrong = sum(1 for r in t if r["fault"] == "dead:S2" and not r["count_ok"])
    assert int(cond["dead:S2"]["wrong_counts"]) == wrong


def test_profiles_are_skipped_when_the_simulator_has_none(tmp_path):
    spec = {"name": "p", "layouts": ["L5"], "speeds_mps": [20.0], "snr_db": [20.0],
            "iterations": 1, "analyzers": ["tda"], "timing": False,
            "profiles": ["none", "stop-and-go:dwell=5"]}
    said = []
    s = C.run_campaign(C.campaign_from_dict(spec), tmp_path / "o", progress=False,
                       backend=BACKEND, echo=said.append, report=False)
    assert any("no speed profiles; skipping 1 simulations" in x for x in said)
    assert s.units_run == 1 and s.sims_total == 1
    assert [e for e in s.sims_failed.values()] == [
        "skipped: the simulator has no speed profiles (profile='stop-and-go:dwell=5')"]


def test_process_pool_results_equal_inline(tmp_path):
    spec = {"name": "pp", "layouts": ["L5"], "speeds_mps": [20.0, 30.0], "snr_db": [20.0],
            "iterations": 3, "chunk": 1, "analyzers": ["tda"], "timing": False,
            "faults": ["none", "spikes:S1:20"]}
    c = C.campaign_from_dict(spec)
    C.run_campaign(c, tmp_path / "a", progress=False, backend=BACKEND, report=False)
    C.run_campaign(c, tmp_path / "b", jobs=2, progress=False, backend=BACKEND, report=False)
    import pyarrow.parquet as pq

    def rows(d):
        out = []
        for r in pq.read_table(d / "results.parquet").to_pylist():
            r.pop("time_ms")
            out.append(json.dumps(r, sort_keys=True, default=str))
        return sorted(out)

    assert rows(tmp_path / "a") == rows(tmp_path / "b")


def test_one_executor_module():
    """batch and campaign build their pools from railrec.executor (no private imports)."""
    import inspect

    from railrec import batch, executor

    src = inspect.getsource(batch) + inspect.getsource(execute)
    assert "ProcessPoolExecutor(" not in src and "get_executor(" not in src
    assert "executor.ProcessPool" in inspect.getsource(execute) or "ProcessPool(" in src
    ctx = executor.pool_context(start="fork")
    with executor.ProcessPool(2, ctx) as pool:
        futs = [pool.submit(math.factorial, n) for n in range(8)]
        assert sorted(f.result() for f in pool.as_completed(futs)) == sorted(
            math.factorial(n) for n in range(8))
    with executor.InlinePool() as pool:
        f = pool.submit(math.sqrt, -1.0)
        with pytest.raises(ValueError):
            f.result()


def test_cli_run_alias_and_size_errors(tmp_path):
    import subprocess
    import sys

    def cli(*args):
        return subprocess.run([sys.executable, "-c", "from railrec.cli import main; main()",
                               "campaign", *args, "-o", str(tmp_path / "o"), "--no-progress"],
                              capture_output=True, text=True, timeout=300)

    r = cli("run", "quick", "--size", "small")
    assert r.returncode == 1 and "preset 'quick' has no size 'small'" in r.stderr
    r = cli("a.toml", "b.toml")
    assert r.returncode == 1 and "one campaign at a time" in r.stderr
    r = cli("run", "robustness", "--size", "tiny")
    assert r.returncode == 1 and "sizes: small" in r.stderr
    assert not (tmp_path / "o").exists()  # nothing written for a bad request


# ------------------------------------------------------------------- per-axle speeds
def test_true_axle_speeds_of_a_constant_acceleration_match_the_profile_truth():
    """The kinematic formula (constant acceleration) against the simulator's own per-axle
    truth of the same motion given as a speed table (the profile code computes it)."""
    from railrec.campaign.robustness import true_axle_speeds
    from railrec.simulate import simulate

    p = simulate(vehicle="wagon_2axle", layout="L3", speed_mps=20.0, profile="0:20,3:17",
                 seed=1)
    assert p.truth["physics"] == "dynamic" and p.truth["acceleration_mps2"] == -1.0
    want = np.asarray(p.truth["axle_speeds_mps"], float)
    assert want[0] > want[1]  # braking: the second axle is slower over the middle
    tr = {k: v for k, v in p.truth.items() if k not in ("axle_speeds_mps", "axle_stopped_on_layout")}
    got, stood = true_axle_speeds(tr)
    assert got == pytest.approx(want, rel=1e-9) and not stood.any()
    # constant speed: every axle at speed_mps
    v, st = true_axle_speeds({"speed_mps": 12.5, "acceleration_mps2": 0.0, "axle_count": 3})
    assert v.tolist() == [12.5] * 3 and not st.any()
    assert true_axle_speeds({"axle_count": 2}) is None


def test_axle_speed_columns_within_two_percent_or_not():
    from railrec.campaign.robustness import axle_speed_columns

    truth = {"axle_speeds_mps": [10.0, 8.0, 0.5, 6.0],
             "axle_stopped_on_layout": [False, False, True, False], "axle_count": 4}
    c = axle_speed_columns({"axle_speeds_mps": [10.1, 8.08, 3.0, 5.94]}, truth)
    assert c["axle_speed_within_2pct"] is True and c["axle_speeds_stood"] == 1
    assert c["axle_speeds_compared"] == 3 and c["axle_speeds_missing"] == 0
    assert c["axle_speed_err_max_pct"] == pytest.approx(1.0)
    c = axle_speed_columns({"axle_speeds_mps": [10.1, 8.2, 0.5, 6.0]}, truth)  # 2.5 % off
    assert c["axle_speed_within_2pct"] is False
    assert c["axle_speed_err_max_pct"] == pytest.approx(2.5)
    c = axle_speed_columns({"axle_speeds_mps": [10.0, None, 0.5, 6.0]}, truth)
    assert c["axle_speed_within_2pct"] is False and c["axle_speeds_missing"] == 1
    c = axle_speed_columns({"axle_speeds_mps": [10.0, 8.0]}, truth)  # another axle count
    assert c["axle_speed_within_2pct"] is None and math.isnan(c["axle_speed_err_max_pct"])
    assert axle_speed_columns({"speed_mps": 10.0}, truth) == {}  # no per-axle estimate
    assert axle_speed_columns(None, truth) == {}


def test_robust_campaign_reports_per_axle_speeds(tmp_path):
    spec = {"name": "rob", "layouts": ["L5"], "speeds_mps": [10.0, 20.0], "masses_t": [30.0],
            "snr_db": [20.0], "iterations": 2, "analyzers": ["tda", "fda"], "timing": False,
            "faults": ["none", "dead:S2"]}
    C.run_campaign(C.campaign_from_dict(spec), tmp_path / "o", progress=False, backend=BACKEND)
    import pyarrow.parquet as pq

    t = pq.read_table(tmp_path / "o" / "results.parquet").to_pylist()
    fda = [r for r in t if r["analyzer"] == "fda"]
    assert fda and all(r["axle_speed_within_2pct"] in (True, False, None) for r in fda)
    assert all(r["axle_speed_within_2pct"] is None for r in t if r["analyzer"] == "tda")
    rows = list(csv.DictReader(open(tmp_path / "o" / "tables" / "robustness.csv")))
    got = {(r["condition"], r["analyzer"]): r for r in rows}
    for cond, fault in (("healthy", "none"), ("dead:S2", "dead:S2")):
        mine = [r for r in fda if r["fault"] == fault]
        within = [r["axle_speed_within_2pct"] for r in mine
                  if r["axle_speed_within_2pct"] is not None]
        g = got[(cond, "fda")]
        assert int(g["axle_speed_passages"]) == len(within) > 0
        assert float(g["axle_speed_within_2pct_pct"]) == pytest.approx(100 * np.mean(within))
        worst = max(r["axle_speed_err_max_pct"] for r in mine
                    if not math.isnan(r["axle_speed_err_max_pct"]))
        assert float(g["axle_speed_err_max_pct"]) == pytest.approx(worst)
        assert got[(cond, "tda")]["axle_speed_passages"] == "0"
    report = (tmp_path / "o" / "report.md").read_text()
    assert "### Per-axle speeds" in report and "every axle ≤ 2 % (%)" in report
