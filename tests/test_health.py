"""Signal health (railrec/health.py, docs/health.md): every fault kind of the simulator is named
on the faulty sensor, healthy passages stay clean, the healthy view is shallow, and the
pipeline composes the SPEC "Signal quality" object from the decisions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from railrec.analysis import AnalyzerResult, Pipeline, _digested, run_analyzer
from railrec.digest import output_digest as _output_digest
from railrec.health import (REASONS, VERDICTS, assess, compose_quality, mark_disagreement,
                            passage_health, report_lines, verdict_of)
from railrec.simulate.faults import apply_faults
from railrec.simulate.scenario import add_noise, simulate

from tests.conftest import run_cli

_BASE: dict = {}


def base(**kw):
    """Noise-free simulated passage (cached per parameters)."""
    key = tuple(sorted(kw.items()))
    if key not in _BASE:
        _BASE[key] = simulate(seed=3, **kw)
    return _BASE[key]


def flagged(h):
    return {i: x.reasons for i, x in h.sensors.items() if x.reasons}


# ------------------------------------------------------------------ faults are named
#: fault -> the reason the faulty sensor must carry
FAULTS = [
    ("dead:{s}", "dead"),
    ("dead:{s}:mode=noise", "dead"),
    ("clip:{s}:0.6", "clipped"),
    ("spikes:{s}", "spikes"),
    ("hum:{s}", "hum"),
    ("hum:{s}:snr=0,freq=60", "hum"),
    ("drift:{s}", "drift"),
    ("gain:{s}:5", "gain_mismatch"),
    ("gain:{s}:-5", "gain_mismatch"),
    ("gap:{s}", "gap"),
    ("skew:{s}:2", "timing_skew"),
]


@pytest.mark.parametrize("layout,speed,kind", [("L7", 20.0, "load_cell"),
                                               ("L13", 40.0, "strain_gauge"),
                                               ("L7", 80.0, "fbg")])
@pytest.mark.parametrize("fault,reason", FAULTS, ids=[f[0].split(":")[0] + str(i)
                                                      for i, f in enumerate(FAULTS)])
def test_fault_names_the_faulty_sensor(layout, speed, kind, fault, reason):
    p = add_noise(base(layout=layout, speed_mps=speed, kind=kind), 20.0, 5)
    sid = p.signals[len(p.signals) - 2].id
    pf = apply_faults(p, [fault.format(s=sid)], seed=7)
    h = assess(pf)
    assert reason in h.sensors[sid].reasons, (fault, flagged(h), h.sensors[sid].evidence)
    # nobody else is blamed (the skew of a sensor may show as spikes on its partner at most)
    others = {i: r for i, r in flagged(h).items() if i != sid and r != ["spikes"]}
    assert not others, (fault, others)
    assert h.sensors[sid].evidence, "the decision carries its numbers"
    expect_use = {"dead": "excluded", "clipped": "excluded", "gain_mismatch": "excluded",
                  "timing_skew": "excluded", "hum": "repaired", "drift": "repaired",
                  "spikes": "repaired", "gap": "repaired"}[reason]
    if reason == "gap" and h.sensors[sid].evidence["gap_fraction"] > 0.02:
        expect_use = "excluded"  # 20 ms of a fast train's short record: too much to bridge
    assert h.sensors[sid].use == expect_use, (fault, h.sensors[sid])


def test_repairs_restore_the_signal():
    p = add_noise(base(layout="L7", speed_mps=20.0), 20.0, 1)
    sid = p.signals[1].id
    clean = p[sid].samples
    peak = np.abs(clean).max()
    for fault in ("hum:{s}", "drift:{s}", "spikes:{s}", "gap:{s}"):
        pf = apply_faults(p, [fault.format(s=sid)], seed=2)
        h = assess(pf)
        fixed = h.apply(pf)[sid].samples
        assert np.isfinite(fixed).all()
        err = np.sqrt(np.mean((fixed - clean) ** 2)) / peak
        raw = np.sqrt(np.nanmean((pf[sid].samples - clean) ** 2)) / peak
        assert err < 0.02, (fault, err)
        if not fault.startswith("gap"):
            assert err < raw / 3, (fault, err, raw)


def test_big_gap_excludes_and_two_sleeper_skew_is_ambiguous():
    p = add_noise(base(layout="L3", speed_mps=20.0), 20.0, 1)
    sid = p.signals[0].id
    h = assess(apply_faults(p, [f"gap:{sid}:ms=200"]))
    assert h.sensors[sid].use == "excluded" and h.sensors[sid].reasons == ["gap"]
    # two sleepers: which rail is late cannot be told; both keep their data and are named
    h = assess(apply_faults(p, [f"skew:{sid}:2"]))
    partner = p.signals[1].id
    assert h.sensors[sid].reasons == ["timing_skew"] == h.sensors[partner].reasons
    assert h.sensors[sid].use == "used" == h.sensors[partner].use


# ------------------------------------------------------------------ healthy passages stay ok
HEALTHY = [dict(layout="L1", speed_mps=5.0, kind="load_cell"),
           dict(layout="L3", speed_mps=80.0, kind="strain_gauge"),
           dict(layout="L7", speed_mps=80.0, kind="fbg"),
           dict(layout="L13", speed_mps=5.0, kind="fbg"),
           dict(layout="L13", speed_mps=80.0, kind="load_cell"),
           dict(layout="L7", speed_mps=25.0, train="chapter4", fs=2500.0),
           dict(layout="L3", speed_mps=15.0, acceleration_mps2=-0.8)]
# (the bench runs the full grid: bench/bench_health.py, >= 500 healthy passages)


@pytest.mark.parametrize("kw", HEALTHY, ids=lambda kw: "-".join(str(v) for v in kw.values()))
def test_healthy_passages_are_clean(kw):
    p0 = base(**kw)
    for p in (p0, add_noise(p0, 8.0, 11), add_noise(p0, 20.0, 12)):
        h = assess(p)
        assert h.clean, (kw, flagged(h), {i: x.evidence for i, x in h.sensors.items()})
        assert h.apply(p) is p


#: healthy passages of the false-alarm grid (bench_health.py --false-alarms) that the gain test
#: excluded a sensor of, before the test compared standard deviations (the rms about the edge
#: baseline carried the baseline's noise: twice the spread the test assumed) and checked the
#: rail-to-rail ratio at the sleeper (scenario, simulation seed, SNR, noise seed)
GAIN_ALARMS = [
    (dict(layout="L7", kind="load_cell", speed_mps=13.930690415339681, vehicle="locomotive_bbb"),
     602, 15.28, 30201),
    (dict(layout="L5", kind="load_cell", speed_mps=14.470928095014283, vehicle="wagon_4axle"),
     584, 13.363, 28411),
]


@pytest.mark.parametrize("kw,seed,snr,nseed", GAIN_ALARMS, ids=["loco-L7", "wagon4-L5"])
def test_gain_test_holds_its_noise_model(kw, seed, snr, nseed):
    p0 = simulate(seed=seed, **kw)
    for s in (nseed, nseed + 1, nseed + 2):
        h = assess(add_noise(p0, snr, s))
        assert h.clean, (s, flagged(h), {i: x.evidence for i, x in h.sensors.items()})
    # ... and the same passage with a 5 % gain error on one load cell at 20 dB is still named
    pf = apply_faults(add_noise(p0, 20.0, nseed), [f"gain:{p0.signals[2].id}:5"])
    h = assess(pf)
    assert h.sensors[p0.signals[2].id].reasons == ["gain_mismatch"], flagged(h)
    assert h.sensors[p0.signals[2].id].use == "excluded"


def test_a_train_standing_on_a_sleeper_is_not_clipping():
    # noise-free stop-and-go: an axle stands on sleeper 66 for 5 s and both rails there are
    # flat at their extreme, sample for sample (the amplifier of one channel would not be)
    p = simulate(seed=633, layout="L6", kind="strain_gauge", speed_mps=15.439146577146111,
                 vehicle="locomotive_bbb", profile="stop-and-go:dwell=5")
    h = assess(p)
    assert h.clean, flagged(h)
    # one channel saturating while its partner does not is still clipping
    sid = p.signals[0].id
    h = assess(apply_faults(add_noise(p, 20.0, 3), [f"clip:{sid}:0.6"]))
    assert h.sensors[sid].reasons == ["clipped"], flagged(h)


def test_edge_medians_equal_numpy_median():
    from railrec.health import _edge_medians

    rng = np.random.default_rng(4)
    for e in (8, 9, 112, 301):
        X = rng.normal(size=(5, 4 * e)) * 10.0 ** rng.uniform(-9, 9, (5, 1))
        b0, b1 = _edge_medians(X, e)
        assert np.array_equal(b0, np.median(X[:, :e], axis=1))
        assert np.array_equal(b1, np.median(X[:, -e:], axis=1))

def test_apply_is_shallow():
    p = add_noise(base(layout="L7", speed_mps=20.0), 20.0, 1)
    a, b = p.signals[0].id, p.signals[2].id
    pf = apply_faults(p, [f"dead:{a}", f"hum:{b}"], seed=1)
    h = assess(pf)
    view = h.apply(pf)
    ids = [s.id for s in view.signals]
    assert a not in ids and b in ids and len(ids) == len(pf.signals) - 1
    for s in view.signals:
        orig = pf[s.id]
        if s.id == b:
            assert s is not orig and not np.array_equal(s.samples, orig.samples)
        else:
            assert s is orig
    assert view.station is pf.station and view.estimates is pf.estimates
    assert not np.isnan(pf[b].samples).any() and pf[b].samples is pf[b].samples  # untouched


def test_health_is_cached_per_signals():
    p = add_noise(base(layout="L3", speed_mps=20.0), 20.0, 1)
    h1 = passage_health(p)
    assert passage_health(p) is h1
    pf = apply_faults(p, [f"dead:{p.signals[0].id}"])
    assert passage_health(pf) is not h1 and not passage_health(pf).clean


# ------------------------------------------------------------------ verdict rules
def test_compose_quality_rules():
    p = add_noise(base(layout="L3", speed_mps=20.0), 20.0, 1)
    clean = assess(p)
    q = compose_quality(clean, ["load_cell"])
    assert q == {"verdict": "ok", "reasons": [],
                 "sensors": {s.id: {"use": "used", "reasons": []} for s in p.signals}}
    assert compose_quality(clean, ["strain_gauge"])["sensors"] == {}
    assert compose_quality(clean, ["load_cell"], ["few_sensors"])["verdict"] == "degraded"
    assert compose_quality(clean, ["load_cell"], ["speed_varies"])["verdict"] == "degraded"
    assert compose_quality(clean, ["load_cell"], ["marginal_peak"])["verdict"] == "uncertain"
    assert compose_quality(clean, ["load_cell"], ["few_sensors", "marginal_peak"]) == {
        "verdict": "uncertain", "reasons": ["few_sensors", "marginal_peak"],
        "sensors": q["sensors"]}
    assert compose_quality(clean, ["load_cell"], [], "failed")["verdict"] == "failed"
    dead = assess(apply_faults(p, [f"dead:{p.signals[0].id}"]))
    qd = compose_quality(dead, ["load_cell"])
    assert qd["verdict"] == "degraded" and qd["reasons"] == ["dead"]
    assert qd["sensors"][p.signals[0].id] == {"use": "excluded", "reasons": ["dead"]}
    assert set(qd["reasons"]) <= set(REASONS) and qd["verdict"] in VERDICTS


def test_disagreement_marks_axle_counts():
    qa = {"verdict": "ok", "reasons": [], "sensors": {}}
    qb = {"verdict": "degraded", "reasons": ["dead"], "sensors": {}}
    s = {"a": {"axle_count": 4, "quality": qa}, "b": {"axle_count": 5, "quality": qb},
         "c": {"total_mass_t": 3.0, "quality": {"verdict": "ok", "reasons": [], "sensors": {}}}}
    assert mark_disagreement(s, mark=["a", "b", "c"]) == ["a", "b"]
    assert qa["verdict"] == "uncertain" and qa["reasons"] == ["analyzers_disagree"]
    assert qb["verdict"] == "uncertain" and qb["reasons"] == ["dead", "analyzers_disagree"]
    assert s["c"]["quality"]["verdict"] == "ok"
    assert mark_disagreement({"a": {"axle_count": 4}, "b": {"axle_count": 4}}) == []
    assert verdict_of(s) == "uncertain"
    from railrec.health import inherit_uncertainty

    w = {"quality": {"verdict": "degraded", "reasons": ["dead"], "sensors": {}}}
    assert inherit_uncertainty(w, [s["a"], None]) and w["quality"]["verdict"] == "uncertain"
    assert w["quality"]["reasons"] == ["dead", "analyzers_disagree"]
    ok = {"quality": {"verdict": "ok", "reasons": [], "sensors": {}}}
    assert not inherit_uncertainty(ok, [{"quality": qb | {"reasons": ["dead"]}}])
    assert ok["quality"]["verdict"] == "ok"


# ------------------------------------------------------------------ pipeline and analyzers
@pytest.fixture(scope="module")
def pipe():
    return Pipeline(["tda", "fda", "wim"])


def test_clean_passage_quality_ok_and_digest_unchanged(pipe):
    p = add_noise(base(layout="L7", speed_mps=20.0), 20.0, 2)
    res = pipe.run_passage(p)
    for n in ("tda", "fda", "wim"):
        q = p.estimates[n]["summary"]["quality"]
        assert q["verdict"] == "ok", (n, q)
        prov = p.provenance[n]
        assert set(prov["health"]["sensors"]) == {s.id for s in p.signals}
        stored = res[n].stored()
        without = dict(stored, summary={k: v for k, v in stored["summary"].items()
                                        if k != "quality"})
        # the digest of a clean passage is the one it had before the health stage existed
        assert prov["output_digest"] == _output_digest(prov["input_digest"], without)


@pytest.mark.parametrize("fault", ["dead", "gap:{s}:ms=200", "spikes", "hum", "drift"])
def test_faulty_passage_degraded_with_the_sensor(pipe, fault):
    p = add_noise(base(layout="L7", speed_mps=20.0), 20.0, 2)
    sid = p.signals[3].id
    spec = fault.format(s=sid) if "{s}" in fault else f"{fault}:{sid}"
    pf = apply_faults(p, [spec], seed=3)
    errors: dict = {}
    pipe.run_passage(pf, errors=errors)
    assert not errors
    truth = p.truth["axles"] if "axles" in (p.truth or {}) else None
    for n in ("tda", "fda", "wim"):
        q = pf.estimates[n]["summary"]["quality"]
        assert q["verdict"] == "degraded", (n, q)
        assert q["sensors"][sid]["use"] in ("repaired", "excluded")
        assert pf.provenance[n]["health"]["sensors"][sid]["evidence"]
        # the digest covers the decision: it differs from the one without it
        stored = pf.estimates[n]
        assert pf.provenance[n]["output_digest"] != _output_digest(
            pf.provenance[n]["input_digest"], dict(stored, summary={
                k: v for k, v in stored["summary"].items() if k != "quality"}))
    assert pf.estimates["tda"]["summary"]["axle_count"] == \
        pf.estimates["fda"]["summary"]["axle_count"] == 4
    assert abs(pf.estimates["fda"]["summary"]["speed_mps"] - 20.0) < 0.2
    del truth


def test_analyzers_work_down_to_one_sleeper_pair(pipe):
    p = add_noise(base(layout="L7", speed_mps=20.0), 20.0, 2)
    # L7: sleepers 62, 65, 68; kill both sensors of 62 and one of 65
    dead = [s.id for s in p.signals if s.id.startswith("s62")] + ["s65l"]
    pf = apply_faults(p, [f"dead:{i}" for i in dead])
    errors: dict = {}
    pipe.run_passage(pf, errors=errors)
    assert not errors, errors
    for n in ("tda", "fda", "wim"):
        q = pf.estimates[n]["summary"]["quality"]
        assert q["verdict"] == "degraded" and "few_sensors" in q["reasons"], (n, q)
        assert [i for i, s in q["sensors"].items() if s["use"] == "excluded"] == dead
    assert pf.estimates["fda"]["summary"]["axle_count"] == 4
    assert abs(pf.estimates["fda"]["summary"]["speed_mps"] - 20.0) < 0.3
    assert abs(pf.estimates["tda"]["summary"]["speed_mps"] - 20.0) < 0.3
    assert pf.estimates["wim"]["summary"]["total_mass_t"] > 0


def test_every_sensor_excluded_is_one_error(pipe):
    p = add_noise(base(layout="L1", speed_mps=20.0), 20.0, 2)
    pf = apply_faults(p, [f"dead:{s.id}" for s in p.signals[:3]] + [f"gap:{p.signals[3].id}:ms=300"])
    errors: dict = {}
    pipe.run_passage(pf, errors=errors)
    assert "every sensor it can use was excluded" in errors["tda"]
    assert "s64l (dead)" in errors["tda"] and "gap" in errors["tda"]


def test_run_analyzer_on_a_no_train_record_is_failed(pipe):
    p = add_noise(base(layout="L3", speed_mps=20.0), 20.0, 2)
    for s in p.signals:
        s.samples = np.random.default_rng(0).normal(0, 1.0, len(s.samples))
    res = run_analyzer(pipe.analyzers["tda"], p, {})
    assert isinstance(res, AnalyzerResult)
    assert res.summary["speed_mps"] is None and res.summary["quality"]["verdict"] == "failed"


def test_digest_helper_keeps_clean_digests():
    stored = {"a": np.arange(3.0), "summary": {"x": 1, "quality": {"verdict": "ok"}}}
    clean = {"sensors": {"s": {"use": "used", "reasons": []}}}
    assert _digested(stored, clean) == {"a": stored["a"], "summary": {"x": 1}}
    touched = {"sensors": {"s": {"use": "excluded", "reasons": ["dead"]}}}
    assert _digested(stored, touched)["\0health"] == {"s": ["excluded", ["dead"]]}


def test_report_text_and_catalog_verdict(tmp_path):
    import railrec
    from railrec import catalog

    p = add_noise(base(layout="L7", speed_mps=20.0), 20.0, 2)
    pf = apply_faults(p, [f"dead:{p.signals[1].id}"])
    f = tmp_path / "p.mcap"
    railrec.write(pf, f)
    run_cli("analyze", f, "--with", "tda,fda,wim", check=True)
    out = run_cli("report", f, check=True).stdout
    for n in ("tda", "fda", "wim"):
        assert f"{n} quality: degraded (dead, few_sensors); excluded {p.signals[1].id} [dead]" \
            in out, out
    rep = json.loads(run_cli("report", f, "--json", check=True).stdout)
    assert rep["fda"]["quality"]["sensors"][p.signals[1].id]["use"] == "excluded"
    assert report_lines(rep)[0].startswith("  fda quality: degraded")
    import jsonschema

    from railrec.report import report_schema

    jsonschema.validate(rep, report_schema())
    db = tmp_path / "c.db"
    catalog.build(tmp_path, db)
    cols, rows = catalog.query(db, "SELECT verdict FROM passages")
    assert rows == [("degraded",)]
