"""Wheel impact analyzer (``impact``): kernels, the simulator's flats, the plugin end to end
(in memory and through the CLI), its report/catalog/campaign/viewer hooks."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from railrec.analysis import Pipeline, get_analyzer_class, make_config
from railrec.analyzers import impact_kernels as K
from railrec.analyzers.impact import Impact, score
from railrec.errors import ConfigError, SimulationError
from railrec.simulate.scenario import simulate

X64 = 63 * 0.6  # sleeper 64 (station coordinates)


# ------------------------------------------------------------------------- kernels
def test_half_widths_follow_the_nearest_axle_and_the_cap():
    hw = K.half_widths_s(np.array([0.0, 2.56, 19.0, 21.56]), 10.0, 0.75)
    assert np.allclose(hw, 0.075)
    hw = K.half_widths_s(np.array([0.0, 1.0, 10.0]), 10.0, 0.75)
    assert np.allclose(hw, [0.05, 0.05, 0.075])


def test_window_peaks_take_the_largest_sample_of_each_window():
    t = np.arange(1000) / 1000.0
    y = np.zeros(1000)
    y[100], y[300], y[500] = 5.0, 7.0, 99.0  # 500 lies outside both windows
    T = np.array([[0.1, 0.3]])
    wp = K.window_peaks(y[None], t, T, np.array([0.05, 0.05]), np.array([1.0]))
    assert wp.peak.tolist() == [[5.0, 7.0]]
    assert np.allclose(wp.time_s, [[0.1, 0.3]])
    wp = K.window_peaks(-y[None], t, T, np.array([0.05, 0.05]), np.array([-1.0]))
    assert wp.peak.tolist() == [[5.0, 7.0]]  # polarity: a load is negative in this signal
    T = np.array([[np.nan, 0.3]])
    assert np.isnan(K.window_peaks(y[None], t, T, np.array([0.05, 0.05]), np.array([1.0])).peak[0, 0])


def test_gains_are_robust_to_one_impact_and_dynamic_factor_is_relative():
    static = np.full((1, 4), 50e3)
    peak = np.array([[26e3, 27e3, 80e3, 26.5e3]])  # wheel 3 hits hard
    g = K.sensor_gains(peak, static)
    assert g[0] == pytest.approx(26.75e3 / 50e3)
    df = K.dynamic_factors(peak, g, static)
    assert df[0, 2] == pytest.approx(80 / 26.75)
    assert abs(df[0, 0] - 1) < 0.03


def test_flags_one_wheel_per_axle_and_peak_limit():
    f = np.array([[2.5, 1.0, 2.2], [2.1, 1.1, 2.6]])
    peak = f * 50.0
    both = K.flag_wheels(f, peak, 2.0, None)
    assert both.tolist() == [[True, False, True], [True, False, True]]
    one = K.flag_wheels(f, peak, 2.0, None, rail=np.array([0, 0, 0]))
    assert one.tolist() == [[True, False, True], [False, False, False]]
    kn = K.flag_wheels(np.array([[1.5], [1.0]]), np.array([[450.0], [300.0]]), 2.0, 400.0,
                       np.array([1]))
    assert kn.tolist() == [[False], [True]]


def test_rail_is_the_one_that_peaks_first():
    # two sleepers (rows 0/1 left/right at x0, rows 2/3 at x1), one axle
    df = np.array([[1.8], [2.1], [1.5], [1.6]])
    when = np.array([[1.000], [1.002], [1.0005], [1.003]])  # left leads at both sleepers
    factor = np.array([[1.8], [2.1]])
    assert K.impact_rail(df, when, [(0, 1), (2, 3)], factor).tolist() == [0]
    when_r = np.array([[1.002], [1.000], [1.003], [1.001]])
    assert K.impact_rail(df, when_r, [(0, 1), (2, 3)], factor).tolist() == [1]
    assert K.impact_rail(df, when, [], factor).tolist() == [1]  # no pair: larger factor
    same = np.array([[1.0], [1.0], [1.0], [1.0]])
    assert K.impact_rail(df, same, [(0, 1), (2, 3)], factor).tolist() == [1]  # tie


def test_impact_positions_repetition_and_length_law():
    # impacts 2.89 m apart seen by sensors at 0, 0.6 (same impact) and 2.9
    df = np.array([2.0, 1.8, 2.2, 1.02])
    T = np.array([1.0, 1.06, 1.29, 1.5])
    when = np.array([1.01, 1.01, 1.30, 1.5])
    x = np.array([0.0, 0.6, 2.9, 5.0])
    pos = K.impact_positions(df, when, T, x, 1, 10.0, 0.5, 0.4)
    assert np.allclose(pos, [0.1, 3.0])
    assert K.repetition_distance(pos, (2.2, 3.5)) == pytest.approx(2.9)
    assert K.repetition_distance(np.array([0.0, 5.8]), (2.2, 3.5)) == pytest.approx(2.9)
    assert K.repetition_distance(np.array([0.0]), (2.2, 3.5)) is None
    assert K.flat_length_m(2.0, 20.0, (0.03, 0.5, 0.0)) == pytest.approx(0.03)
    assert K.flat_length_m(0.9, 20.0, (0.03, 0.5, 0.0)) is None


def test_highpass_removes_the_quasi_static_response_and_keeps_an_impact():
    fs, v = 1000.0, 10.0
    t = np.arange(3000) / fs
    quasi = 50.0 * np.exp(-0.5 * ((t - 1.5) * v / 0.5) ** 2)  # a wheel passing (0.5 m wide)
    spike = np.zeros_like(t)
    spike[1600], spike[1601] = -8.0, 12.0  # the flat: unloading, then the impact
    r0 = K.highpass(quasi, fs, v / 0.33)
    r1 = K.highpass(quasi + spike, fs, v / 0.33)
    assert np.max(np.abs(r0)) < 0.01 * 50.0  # the passing wheel is gone
    assert 0.7 * 12.0 < r1[1601] < 1.1 * 12.0 and int(np.argmax(r1)) == 1601
    assert np.max(np.abs(r1[:1400])) < 0.02 * 12.0  # no ringing far away, no wrap-around
    assert np.max(np.abs(r1[-200:])) < 0.02 * 12.0
    rng = np.random.default_rng(0)
    assert K.noise_sigma(rng.normal(0, 2.0, 20000)) == pytest.approx(2.0, rel=0.03)
    assert K.noise_sigma(np.full(10, np.nan)) != K.noise_sigma(np.zeros(10))  # NaN: nan


def test_increment_flags_and_relative_loads():
    f = np.array([[1.2, 1.0], [1.1, 1.0]])
    inc = np.array([[0.4, 0.05], [0.3, 0.2]])
    got = K.flag_wheels(f, f * 50.0, 2.0, None, np.array([0, 1]), inc, 0.15)
    assert got.tolist() == [[True, False], [False, True]]
    assert not K.flag_wheels(f, f * 50.0, 2.0, None, None, inc, 1.0).any()
    # an impact of axle 0 (at t = 1.000) reaches a sensor in axle 1's window: an echo
    inc2 = np.array([[0.9, 0.3], [0.2, 0.25]])
    when2 = np.array([[1.000, 1.002], [0.990, 1.300]])
    m = K.mask_echoes(inc2, when2, 0.004)
    assert m.tolist() == [[0.9, 0.0], [0.2, 0.25]]
    # ... and its next impact one revolution (0.289 s) later, seen in axle 1's window
    when3 = np.array([[1.000, 1.291], [0.930, 1.450]])
    assert K.mask_echoes(inc2, when3, 0.004).tolist() == inc2.tolist()
    assert K.mask_echoes(inc2, when3, 0.004, 0.289).tolist() == [[0.9, 0.0], [0.2, 0.25]]
    # rank one: gains (sensor) x loads (wheel); wheel 3 hits hard at one sensor
    g = np.array([1.0, 2.0, 0.7, 0.5, 1.5])
    w = np.array([1.0, 1.2, 0.8, 1.0])
    peak = g[:, None] * w[None, :]
    peak[1, 2] *= 2.5
    rel = K.relative_loads(peak, np.array([0, 0, 0, 1, 1]))
    assert np.allclose(rel[0], w / np.median(w), rtol=0.02)
    assert np.allclose(rel[1], w / np.median(w), rtol=1e-9)


# ------------------------------------------------------------------------- simulator
def test_flat_is_physical_depth_and_one_impact_per_revolution():
    from railrec.simulate.catalog import load_vehicle
    from railrec.simulate.engine import Probe, run_passage
    from railrec.simulate.params import TrackParams, TrainModel

    veh = load_vehicle("manchester")
    radius = veh.wheelset.wheel_radius
    circ = 2 * math.pi * radius
    x0 = 60 * 0.6
    v = 20.0
    res = run_passage(TrackParams(), TrainModel([veh], []), [Probe("pad_force", x0, "left")],
                      v, margin_m=4.0, wheel_flats=[(0, "left", 0.05, x0)])
    smooth = run_passage(TrackParams(), TrainModel([veh], []),
                         [Probe("pad_force", x0, "left")], v, margin_m=4.0)
    f = res.contact_force[0, 0]
    f0 = smooth.contact_force[0, 0]
    # the contact force departs from the smooth run only around the places x0 + k·2πR
    xa = res.axle_x[0]
    hit = np.abs(f - f0) > 0.2 * np.abs(f0).max()
    phase = (xa[hit] - x0 + 0.5 * circ) % circ - 0.5 * circ
    assert hit.sum() > 3 and np.all(np.abs(phase) < 0.35)
    k = np.round((xa[hit] - x0) / circ)
    assert len(np.unique(k)) >= 2  # at least two revolutions inside the record
    # depth l²/(16R): the truth reports it, and a flat twice as long hits harder
    p = simulate(speed_mps=20.0, layout="L5", flat=(1, "left", 0.05, X64), seed=0)
    (wf,) = p.truth["wheel_flats"]
    assert wf["depth_m"] == pytest.approx(0.05 ** 2 / (16 * radius))
    assert wf["circumference_m"] == pytest.approx(circ)
    xs = [i["x_m"] for i in wf["impacts"]]
    assert np.allclose(np.diff(xs), circ) and np.isclose(xs, X64).any()
    healthy = simulate(speed_mps=20.0, layout="L5", seed=0)
    assert "wheel_flats" not in healthy.truth  # unchanged when there is no flat


@pytest.mark.slow
def test_flat_impact_is_resolved_by_the_time_step():
    """30 mm at 10 m/s (issue #16's smallest case): the contact-force peak with the default step
    (1/8 of the flat's passage time) equals the one with a step four times smaller within 3 %,
    and the 1 kHz output does not cut it (docs/impact.md "Physics check": 1.77-1.79 x static)."""
    from railrec.simulate.catalog import load_vehicle
    from railrec.simulate.engine import Probe, run_passage
    from railrec.simulate.params import TrackParams, TrainModel

    veh = load_vehicle("manchester")
    x0 = 60 * 0.6
    args = (TrackParams(), TrainModel([veh], []), [Probe("pad_force", x0, "left")], 10.0)
    kw = dict(margin_m=3.0, wheel_flats=[(0, "left", 0.03, x0)])
    coarse = run_passage(*args, **kw)
    fine = run_passage(*args, fs_out=4000.0, dt=coarse.info["dt"] / 4, **kw)
    assert fine.info["dt"] < coarse.info["dt"] / 3.9
    f0 = coarse.info["static_contact_force"][0, 0]
    pk_c = coarse.contact_force[0, 0].max() / f0
    pk_f = fine.contact_force[0, 0].max() / f0
    assert pk_c == pytest.approx(pk_f, rel=0.03)
    assert 1.4 < pk_f < 2.3  # an impact well above static, but no numerical blow-up


def test_flat_position_errors_are_one_line():
    with pytest.raises(SimulationError, match="impact_x_m"):
        simulate(speed_mps=20.0, layout="L5", flat=(1, "left", 0.05, float("nan")))
    with pytest.raises(SimulationError, match=r"impact_x_m\]"):
        simulate(speed_mps=20.0, layout="L5", flat=(1, "left", 0.05, 1.0, 2.0))
    from railrec.commands.simulate import parse_flat

    assert parse_flat("2:left:60mm:37.8") == (2, "left", pytest.approx(0.06), 37.8)
    assert parse_flat("2:r:0.04") == (2, "right", 0.04)
    with pytest.raises(SimulationError, match="AXLE:RAIL:LENGTH"):
        parse_flat("2:left:60mm:here")


# ------------------------------------------------------------------------- analyzer
@pytest.fixture(scope="module")
def flat_passage():
    p = simulate(speed_mps=20.0, layout="L13", flat=(2, "left", 0.06, X64),
                 irregularity="ore-high", snr_db=20.0, seed=3)
    Pipeline(["impact"]).run_passage(p)
    return p


def test_flat_wheel_is_flagged_and_no_other(flat_passage):
    import jsonschema

    sec = flat_passage.estimates["impact"]["summary"]
    jsonschema.validate(sec, Impact.report_schema)
    wheels = sec["wheels"]
    assert [(w["axle"], w["rail"]) for w in wheels] == [
        (a, r) for a in (1, 2, 3, 4) for r in ("left", "right")]
    flagged = [(w["axle"], w["rail"]) for w in wheels if w["flag"]]
    assert flagged == [(2, "left")]
    w = wheels[2]
    static_kN = flat_passage.estimates["wim"]["summary"]["wheel_loads_kN"]["left"][1]
    # the axle is over the limit (the partner wheel's sleeper peak may be the larger one)
    assert max(w["dynamic_factor"], wheels[3]["dynamic_factor"]) > 2.0
    assert w["dynamic_factor"] > 1.5
    assert w["peak_kN"] == pytest.approx(w["dynamic_factor"] * static_kN, rel=1e-3)
    assert w["flat_length_mm"] is not None and 20 < w["flat_length_mm"] < 180
    for o in wheels:
        if (o["axle"], o["rail"]) not in ((2, "left"), (2, "right")):
            assert 0.85 < o["dynamic_factor"] < 1.3
    m = score(sec, flat_passage.truth)
    assert m["impact_detected"] == 1 and m["impact_false_flags"] == 0
    assert m["impact_healthy_wheels"] == 7
    assert Impact.campaign_metrics(sec, flat_passage.estimates["impact"], flat_passage.truth) == m
    est = flat_passage.estimates["impact"]
    assert est["flag/left"].tolist() == [0, 1, 0, 0]
    assert len(est["impacts"]) == 1 and est["impacts"][0]["axle"] == 2


def test_healthy_passage_on_rough_track_has_no_flag():
    p = simulate(speed_mps=40.0, layout="L16", irregularity="ore-high", snr_db=20.0, seed=4)
    Pipeline(["impact"]).run_passage(p)
    sec = p.estimates["impact"]["summary"]
    assert not any(w["flag"] for w in sec["wheels"])
    dfs = [w["dynamic_factor"] for w in sec["wheels"]]
    assert all(0.8 < d < 1.4 for d in dfs)
    assert score(sec, p.truth) == {"impact_flat_wheels": 0, "impact_detected": 0,
                                   "impact_healthy_wheels": 8, "impact_false_flags": 0,
                                   "impact_flat_length_rel_error": None}
    # a lower limit is a configuration, not code: it flags the roughest wheel
    top = max(dfs)
    low = Pipeline(["impact"], settings={"impact": {"dynamic_factor_limit": str(top - 1e-3)}})
    q = copy.deepcopy(p)
    low.run_passage(q, names=["impact"])  # fda and wim estimates are already there
    assert sum(w["flag"] for w in q.estimates["impact"]["summary"]["wheels"]) == 1


def test_small_flat_is_found_by_the_increment_not_by_the_peak():
    """Issue #16's hard case: 30 mm at 10 m/s. Its contact force peaks at ~1.8 x static and the
    sleepers read a dynamic factor of ~1.0-1.5, below any peak limit that spares healthy wheels;
    the dynamic increment (the load above the quasi-static response) is ~0.3-0.6 against
    <= 0.11 for healthy wheels (docs/impact.md), so the default detector flags the flat wheel."""
    p = simulate(speed_mps=10.0, layout="L13", flat=(3, "right", 0.03, X64 + 0.3),
                 irregularity="ore-high", snr_db=20.0, seed=5)
    Pipeline(["impact"], settings={"wim": {"refine_timing": "false"}}).run_passage(p)
    sec = p.estimates["impact"]["summary"]
    assert [(w["axle"], w["rail"]) for w in sec["wheels"] if w["flag"]] == [(3, "right")]
    flat = sec["wheels"][5]
    assert flat["dynamic_factor"] < 2.0 and flat["dynamic_increment"] > 0.25
    for w in sec["wheels"]:
        if w["axle"] != 3:
            assert w["dynamic_increment"] < 0.15
    assert flat["flat_length_mm"] is not None and 15 < flat["flat_length_mm"] < 60
    q = copy.deepcopy(p)
    Pipeline(["impact"], settings={"impact": {"detector": "peak"}}).run_passage(q, names=["impact"])
    assert not any(w["flag"] for w in q.estimates["impact"]["summary"]["wheels"])
    # without WIM's loads (a passage WIM refuses): relative loads from the signals, same flag
    up = {k: dict(v) for k, v in p.estimates.items()}
    for r in ("left", "right"):
        up["wim"][f"wheel_loads_N/{r}"] = np.zeros(0)
    res = Impact().run(p, up)
    assert [(w["axle"], w["rail"]) for w in res.summary["wheels"] if w["flag"]] == [(3, "right")]
    assert all(w["peak_kN"] is None for w in res.summary["wheels"])


def test_hooks_report_catalog(flat_passage):
    sec = flat_passage.estimates["impact"]["summary"]
    lines = Impact.report_lines(sec)
    assert lines[0].startswith("impact: 8 wheels, max dynamic factor") and "1 flagged" in lines[0]
    assert lines[1].startswith("  axle 2 left: peak")
    vals = Impact.catalog_values(sec)
    assert set(vals) == set(Impact.catalog_columns)
    assert vals["impact_flags"] == 1
    assert vals["max_dynamic_factor"] == max(w["dynamic_factor"] for w in sec["wheels"])
    assert Impact.catalog_values({"wheels": []}) == {"max_dynamic_factor": None,
                                                      "impact_flags": None}


class _Panel:
    """The part of ``railrec.viewer.PanelContext`` (contract branch) the hook uses, over a real
    rerun recording: ``root``, ``rr``/``rrb``, ``EST_COLOR``, ``bars``, ``log_line``, ``column``."""

    EST_COLOR = (30, 120, 220, 255)

    def __init__(self, rec):
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr, self.rrb, self.rec, self.root = rr, rrb, rec, "/passage"
        self.lines, self.shares = [], {}

    def bars(self, entity, values, x, width, color):
        self.rec.log(entity, self.rr.BarChart(values, abscissa=x,
                                              widths=np.full(len(values), width), color=color),
                     static=True)

    def log_line(self, msg, level="INFO", t=0.0, after_panels=False):
        self.lines.append((level, msg))

    def column(self, view, share=2.0):
        self.shares[id(view)] = share
        return view


def test_viewer_panel_logs_a_bar_chart(flat_passage, tmp_path):
    import rerun as rr
    import rerun.blueprint as rrb

    rec = rr.RecordingStream("railrec-test-impact")
    out = tmp_path / "impact.rrd"
    rec.save(out)
    panel = _Panel(rec)
    views = Impact.viewer_panels(panel, flat_passage.estimates["impact"])
    rec.flush()
    assert [type(v) for v in views] == [rrb.BarChartView]
    assert panel.lines == [("WARN", panel.lines[0][1])] and "axle 2 left" in panel.lines[0][1]
    assert out.stat().st_size > 0
    assert Impact.viewer_panels(panel, {}) == []


def test_config_validation_and_applicability():
    with pytest.raises(ConfigError, match="dynamic_factor_limit"):
        make_config(Impact, {"dynamic_factor_limit": "0.5"})
    with pytest.raises(ConfigError, match="event_fraction"):
        make_config(Impact, {"event_fraction": "2"})
    with pytest.raises(ConfigError, match="detector"):
        make_config(Impact, {"detector": "magic"})
    with pytest.raises(ConfigError, match="increment_limit"):
        make_config(Impact, {"increment_limit": "-1"})
    assert make_config(Impact, {"detector": "peak"}).detector == "peak"
    assert make_config(Impact, {"peak_limit_kN": "none"}).peak_limit_kN is None
    assert get_analyzer_class("impact") is Impact
    one_rail = simulate(speed_mps=20.0, layout="L5", seed=1)
    one_rail.signals = [s for s in one_rail.signals if s.sensor.rail == "left"]
    assert not Impact().applicable(one_rail)
    assert Impact().applicable(simulate(speed_mps=20.0, layout="L5", seed=1))


def test_cli_default_analyze_runs_impact(tmp_path):
    p = tmp_path / "p.mcap"
    subprocess.run([sys.executable, "-m", "railrec.cli", "simulate", "--speed", "20",
                    "--layout", "L13", "--seed", "3", "--snr", "20", "--flat", "2:left:60mm:37.8",
                    "-o", str(p)], check=True, capture_output=True)
    r = subprocess.run([sys.executable, "-m", "railrec.cli", "analyze", str(p)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = subprocess.run([sys.executable, "-m", "railrec.cli", "report", str(p), "--json"],
                         capture_output=True, text=True, check=True)
    sec = json.loads(rep.stdout)["impact"]
    assert [(w["axle"], w["rail"]) for w in sec["wheels"] if w["flag"]] == [(2, "left")]
    bad = subprocess.run([sys.executable, "-m", "railrec.cli", "analyze", str(p), "--with",
                          "impact", "--set", "impact.dynamic_factor_limit=1"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "dynamic_factor_limit" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_repetition_distance_is_the_circumference_on_a_long_layout():
    """L16 spans 9.6 m: two impacts of a 100 mm flat are seen, 2πR = 2.89 m apart."""
    p = simulate(speed_mps=20.0, layout="L16", flat=(2, "left", 0.1, 37.5),
                 irregularity="ore-low", snr_db=20.0, seed=7)
    Pipeline(["impact"], settings={"wim": {"refine_timing": "false"}}).run_passage(p)
    est = p.estimates["impact"]
    circ = p.truth["wheel_flats"][0]["circumference_m"]
    assert est["repetition_m/left"][1] == pytest.approx(circ, rel=0.01)
    assert np.isnan(est["repetition_m/left"][[0, 2, 3]]).all()
    true_x = [i["x_m"] for i in p.truth["wheel_flats"][0]["impacts"]]
    for x in est["impacts"][0]["x_m"]:
        assert min(abs(x - t) for t in true_x) < 0.05


def test_spike_repair_of_the_health_stage_does_not_hide_the_impact():
    """Issue #16 (impact4): the signal-health ``spikes`` check takes a flat's impact on the flat
    wheel's rail for an outlier and repairs it away, leaving the partner wheel's smaller
    response the larger one: the partner was flagged. The analyzer declares ``spikes`` its
    own signal (``Analyzer.health_keeps``), so those sensors reach it as recorded."""
    from railrec import health as H
    from railrec.analysis import run_analyzer

    p = simulate(speed_mps=20.0, layout="L7", flat=(2, "left", 0.03, X64 + 0.46), seed=0)
    h = H.passage_health(p)
    spiky = [i for i, s in h.sensors.items() if s.reasons == ["spikes"] and i.endswith("l")]
    assert spiky and all(i in h.repaired for i in spiky)  # the health stage repairs the impact
    view = h.apply(p, keep=Impact.health_keeps)
    rec = {s.sensor.id: s for s in p.signals}
    for s in view.signals:  # kept sensors as recorded, the same objects
        if s.sensor.id in spiky:
            assert s is rec[s.sensor.id]
    assert h.apply(p) is not p and h.apply(p, keep=("hum",)) is not p  # other analyzers: repaired
    Pipeline(["impact"], settings={"wim": {"refine_timing": "false"}}).run_passage(p)
    sec = p.estimates["impact"]["summary"]
    assert [(w["axle"], w["rail"]) for w in sec["wheels"] if w["flag"]] == [(2, "left")]
    inc = {(w["axle"], w["rail"]): w["dynamic_increment"] for w in sec["wheels"]}
    assert inc[(2, "left")] > 1.5 * inc[(2, "right")]
    # the same analyzer on the repaired passage: health 1.3 repaired the impact away and 1.1
    # named the partner wheel; health 1.4 leaves an impact that a neighbour also sees as
    # recorded (``health._shared_events``), so even the repaired view names the flat wheel
    up = {k: v for k, v in p.estimates.items() if k in ("fda", "wim")}
    old = Impact().run(h.apply(p), up)
    assert [(w["axle"], w["rail"]) for w in old.summary["wheels"] if w["flag"]] == [(2, "left")]
    assert run_analyzer(Impact(), p, up).summary["wheels"] == sec["wheels"]


# ------------------------------------------------------------------------- electrical spikes
def test_lone_spikes_are_one_sensor_an_impact_is_seen_by_its_neighbours():
    t = np.arange(400) / 1000.0
    rng = np.random.default_rng(5)
    U = [rng.normal(0, 0.02, 400) for _ in range(3)]
    U[0][100] += 0.9           # spikes on sensor 0 only: one in a wheel window, one outside
    U[0][300] -= 0.7
    U[1][200:202] += 0.6       # an impact: sensor 1, sensor 2 2 ms later at 0.4 of it
    U[2][203] += 0.25
    inside = [np.zeros(400, bool) for _ in range(3)]
    for m in inside:
        m[80:220] = True       # a wheel's window
    z, zc = np.full(3, 0.12), np.full(3, 0.08)
    bad, spiky = K.lone_spikes(U, [t, t, t], z, zc, 0.004, 0.25, 0.0, inside)
    assert spiky.tolist() == [True, False, False]
    assert np.flatnonzero(bad[0]).tolist() == [99, 100, 101, 299, 300, 301]
    assert not bad[1].any() and not bad[2].any()
    # the impact's corroborator must clear its own noise gate and be a quarter of it; if not,
    # it is still not repaired: the sensor has no lone event where no wheel is
    U[2][203] = 0.1
    bad, spiky = K.lone_spikes(U, [t, t, t], z, np.full(3, 0.12), 0.004, 0.25, 0.0, inside)
    assert spiky.tolist() == [True, False, False] and not bad[1].any()
    # ... unless it is known to be spiky (an earlier pass) or the windows are not given
    bad, _ = K.lone_spikes(U, [t, t, t], z, np.full(3, 0.12), 0.004, 0.25, 0.0, inside,
                           np.array([False, True, False]))
    assert bad[1][200] and bad[1][201]
    assert K.lone_spikes(U, [t, t, t], z, zc, 0.004, 0.5)[0][1][200]
    # two spiky sensors at the same time do not corroborate each other
    U[2][203], U[2][100], U[2][350] = 0.0, 0.8, 0.9
    bad, spiky = K.lone_spikes(U, [t, t, t], z, zc, 0.004, 0.25, 0.0, inside)
    assert spiky.tolist() == [True, False, True] and bad[0][100] and bad[2][100]
    y = np.arange(10.0)
    y[4] = 99.0
    m = np.zeros(10, bool)
    m[4] = True
    assert K.fill_masked(y, m).tolist() == list(np.arange(10.0))


def _spiky(p, sensors, seed, rate=10.0, amp=1.0):
    from railrec.simulate.faults import apply_faults

    return apply_faults(p, [f"spikes:{s}:rate={rate:g},amp={amp:g}" for s in sensors], seed)


def _flags(p):
    return [(w["axle"], w["rail"]) for w in p.estimates["impact"]["summary"]["wheels"]
            if w["flag"]]


def test_electrical_spikes_do_not_flag_a_healthy_wheel_and_keep_the_flat():
    """Issue #16 (impact7): health keeps ``spikes`` for impact, so EMI spikes (1-3 samples of
    one sensor, at any time) reach it; a spike inside a wheel's window read as an impact. The
    analyzer repairs, on sensors that have lone spikes, the residual samples no other sensor
    sees."""
    settings = {"wim": {"refine_timing": "false"}}
    p = simulate(speed_mps=20.0, layout="L13", irregularity="ore-high", snr_db=20.0, seed=3)
    off = Pipeline(["impact"], settings={**settings, "impact": {"despike": "false"}})
    on = Pipeline(["impact"], settings=settings)
    for fault_seed, sensors in ((0, ["s64l"]), (3, ["s64l"]), (1, ["s64l", "s65r"])):
        q = _spiky(p, sensors, fault_seed)
        raw = copy.deepcopy(q)
        off.run_passage(raw)
        on.run_passage(q)
        assert _flags(raw), "the spikes must be able to flag a wheel when not repaired"
        assert _flags(q) == []
        assert set(q.estimates["impact"]["spike_samples"]) == set(sensors)
    f = simulate(speed_mps=20.0, layout="L13", irregularity="ore-high", snr_db=20.0, seed=3,
                 flat=(2, "left", 0.03, X64 + 0.3))
    fq = _spiky(f, ["s64l", "s65r"], 1)
    on.run_passage(fq)
    assert _flags(fq) == [(2, "left")]
    clean = copy.deepcopy(f)
    on.run_passage(clean)  # no spikes: nothing repaired, the same result as without the repair
    assert clean.estimates["impact"]["spike_samples"] == {}
    ref = copy.deepcopy(f)
    off.run_passage(ref)
    assert clean.estimates["impact"]["summary"] == ref.estimates["impact"]["summary"]


def test_a_rail_with_twice_the_partner_increment_is_the_impact_rail():
    """impact7: the timing vote named the partner wheel in cases where the flat rail's
    increment was 2.9-34 x the partner's; a dominant rail now wins (``rail_dominance``)."""
    df = np.array([[1.9], [1.4], [1.8], [1.3]])                  # increments 0.9/0.4, 0.8/0.3
    when = np.array([[1.002], [1.000], [1.003], [1.001]])        # the right rail peaks first
    inc = np.array([[0.9], [0.4]])
    assert K.impact_rail(df, when, [(0, 1), (2, 3)], inc).tolist() == [1]
    assert K.impact_rail(df, when, [(0, 1), (2, 3)], inc, 0.5, 2.0).tolist() == [0]
    assert K.impact_rail(df, when, [(0, 1), (2, 3)], np.array([[0.7], [0.4]]), 0.5,
                         2.0).tolist() == [1]                    # 1.75 x: the vote decides
    with pytest.raises(ConfigError, match="rail_dominance"):
        make_config(Impact, {"rail_dominance": "0.5"})
    assert make_config(Impact, {"rail_dominance": "none"}).rail_dominance is None


def test_swing_is_a_dip_then_an_impact_in_that_order():
    """impact8: the swing is the rise from a trough at most ``lag`` before it, so a dip then a
    peak gives their sum; a peak then a dip, or a trough too early, only the larger of the two
    (the dip's own recovery is a rise)."""
    t = np.arange(1000) / 1000.0
    y = np.zeros(1000)
    y[100], y[103] = -0.3, 0.15        # dip, then the impact 3 ms later
    y[300], y[303] = 0.15, -0.3        # the other order
    y[500], y[540] = -0.3, 0.15        # a trough 40 ms before: farther than the lag
    T = np.array([[0.1, 0.3, 0.52]])
    half = np.array([0.05, 0.05, 0.05])
    sw, when, dip = K.window_swings(y[None], t, T, half, np.array([1.0]), 0.005)
    assert np.allclose(sw, [[0.45, 0.3, 0.3]])
    assert np.allclose(when, [[0.103, 0.304, 0.501]])
    assert np.allclose(dip, [[0.3, 0.3, 0.3]])
    sw, _, _ = K.window_swings(-y[None], t, T, half, np.array([-1.0]), 0.005)
    assert np.allclose(sw, [[0.45, 0.3, 0.3]])  # polarity: a load is negative in the signal
    with pytest.raises(ConfigError, match="swing_limit"):
        make_config(Impact, {"swing_limit": "0"})
    assert make_config(Impact, {"swing_limit": "none"}).swing_limit is None


def test_a_30mm_flat_at_40mps_is_found_by_its_dip_and_impact():
    """impact8 (issue #16): at 40 m/s a 30 mm flat's landing reads under the increment limit
    at the sleepers (here 0.135 < 0.15), but its unloading dip comes just before it; the swing
    (dip + impact, ~0.48 here against <= 0.18 for the wheels of healthy passages in the reduced
    grid) flags it, on its own wheel, and nothing else."""
    p = simulate(speed_mps=40.0, layout="L9", flat=(2, "right", 0.03, X64 + 0.35),
                 irregularity="ore-high", snr_db=20.0, seed=1)
    Pipeline(["impact"], settings={"wim": {"refine_timing": "false"}}).run_passage(p)
    est = p.estimates["impact"]
    assert _flags(p) == [(2, "right")]
    wheels = est["summary"]["wheels"]
    assert wheels[3]["dynamic_increment"] < 0.15 < est["swing/right"][1]
    assert est["dip/right"][1] > wheels[3]["dynamic_increment"]  # the dip is the larger part
    assert est["limits"]["swing_limit"] == 0.30
    others = [est[f"swing/{r}"][i] for r in ("left", "right") for i in range(4)
              if (i, r) != (1, "right")]
    assert max(others) < 0.30
    q = copy.deepcopy(p)
    Pipeline(["impact"], settings={"impact": {"swing_limit": "none"}}).run_passage(
        q, names=["impact"])
    assert _flags(q) == []  # version 1.3's detector misses it


# ------------------------------------------------------------------------- impact9 (1.5)
def test_crossing_times_of_an_untimed_sensor_come_from_its_nearest_neighbours():
    T = np.array([[1.0, 2.0], [np.nan, np.nan], [1.06, 2.06], [1.12, np.nan]])
    x = np.array([0.0, 0.6, 0.6, 1.2])
    out = K.fill_crossing_times(T, x, 10.0, 1)
    assert np.allclose(out[1], [1.06, 2.06])            # the timed sensor at the same position
    assert np.isnan(out[3, 1])                           # a timed row is left as it is
    assert np.allclose(out[[0, 2, 3]], T[[0, 2, 3]], equal_nan=True)
    T2 = np.array([[np.nan], [1.0], [1.12]])
    assert np.allclose(K.fill_crossing_times(T2, np.array([0.6, 0.0, 1.2]), 10.0, 1), [[1.06], [1.0], [1.12]])
    # the nearest one alone, the direction of travel respected
    assert np.allclose(K.fill_crossing_times(T2, np.array([0.5, 0.0, 1.2]), 10.0, 1)[0], [1.05])
    assert np.allclose(K.fill_crossing_times(T2, np.array([0.5, 0.0, 1.2]), 10.0, -1)[0], [0.95])


def test_an_impact_a_metre_from_the_nearest_sleeper_is_found_in_the_residual_window():
    """impact9 (issue #16): on L8 (sleepers 2.4 m apart) a 30 mm flat at 20 m/s hits 1.0-1.4 m
    from every instrumented sleeper: outside the ±0.75 m load windows, so version 1.4 saw an
    increment of 0.08 (noise). Its impact still reaches the sleeper 1.0 m away (0.23-0.25 there
    noise-free); the residual windows now reach the midpoint between axles."""
    p = simulate(speed_mps=20.0, layout="L8", flat=(3, "left", 0.03, 36.444),
                 irregularity="ore-high", snr_db=20.0, seed=0)
    q = copy.deepcopy(p)
    Pipeline(["impact"], settings={"wim": {"refine_timing": "false"}}).run_passage(p)
    assert _flags(p) == [(3, "left")]
    wheels = p.estimates["impact"]["summary"]["wheels"]
    assert wheels[4]["dynamic_increment"] > 0.15 > wheels[5]["dynamic_increment"]
    assert p.estimates["impact"]["limits"]["residual_window_m"] == pytest.approx(1.445)
    Pipeline(["impact"], settings={"wim": {"refine_timing": "false"},
                                   "impact": {"residual_window_m": "none"}}).run_passage(q)
    assert _flags(q) == []  # version 1.4's windows: not seen
    assert q.estimates["impact"]["summary"]["wheels"][4]["dynamic_increment"] < 0.15
    with pytest.raises(ConfigError, match="residual_window_m"):
        make_config(Impact, {"residual_window_m": "-1"})


def test_a_sensor_excluded_as_gain_mismatch_still_reaches_impact():
    """impact9 (issue #16): the health stage excludes the sensor nearest to a 100 mm flat's
    impact as ``spikes`` + ``gain_mismatch`` (the impact lifts its gain estimate), so FDA does
    not time it and impact read the flat rail at a farther sleeper (seed 1 of the reduced grid:
    the partner was flagged). The analyzer calibrates every sensor's gain on the passage itself,
    so a gain mismatch is no harm to it: it keeps ``gain_mismatch`` sensors as recorded and
    times them from their neighbours."""
    import dataclasses

    from railrec import health as H
    from railrec.analysis import run_analyzer

    def gain(passage, factor):  # a calibration error of s66l (as after maintenance)
        sig = [dataclasses.replace(s, samples=np.asarray(s.samples) * factor)
               if s.sensor.id == "s66l" else s for s in passage.signals]
        return dataclasses.replace(passage, signals=sig, estimates={})

    # health 1.3 excluded s66l here for the impact itself; health 1.4 keeps a clean s66l, so the
    # exclusion comes from a real gain error of +30 % on that sensor
    p = gain(simulate(speed_mps=20.0, layout="L6", flat=(3, "left", 0.1, 38.695), snr_db=20.0,
                      seed=1), 1.3)
    h = H.passage_health(p)
    assert h.sensors["s66l"].use == "excluded" and "gain_mismatch" in h.sensors["s66l"].reasons
    Pipeline(["impact"], settings={"wim": {"refine_timing": "false"}}).run_passage(p)
    est = p.estimates["impact"]
    assert "s66l" in est["sensor_gains"] and p.estimates["fda"].get("axle_times_s/s66l") is None
    assert _flags(p) == [(3, "left")]
    inc = [w["dynamic_increment"] for w in est["summary"]["wheels"]]
    up = {k: v for k, v in p.estimates.items() if k in ("fda", "wim")}

    class Spikes(Impact):  # version 1.4's health_keeps
        health_keeps = ("spikes",)

    old = [w["dynamic_increment"] for w in run_analyzer(Spikes(), p, up).summary["wheels"]]
    assert inc[4] > inc[5] > old[4]  # with s66l the flat rail reads larger than its partner
    # a larger gain error on that sensor changes nothing: its gain is calibrated on the passage
    scaled = run_analyzer(Impact(), gain(p, 1.5 / 1.3), up)
    assert [w["dynamic_increment"] for w in scaled.summary["wheels"]] == pytest.approx(inc, rel=1e-6)
