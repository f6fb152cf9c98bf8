"""Tests of the WIM analyzer: kernels on synthetic data, plugin contract, cache, calibration.

Synthetic signals are generated sample by sample from closed-form axle positions and an
analytic beam-on-elastic-foundation influence line (``tests/synthetic.pad_influence``) plus a
cross-rail coupling term of a different shape, independently of the kernels under test.
Simulator-backed tests skip until ``railrec.simulate.single_load_response`` exists.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from railrec.analyzers import wim_kernels as K
from railrec.analyzers.wim_basis import (
    Basis,
    BasisCache,
    SensorGeometry,
    simulator_available,
    tabulate,
)
from railrec.errors import AnalyzerError, ConfigError
from railrec.passage import Passage, Signal
from railrec.station import Sensor, Station
from tests.synthetic import MANCHESTER_AXLES, PITCH, pad_influence

CROSS = 0.08  # cross-rail coupling amplitude (fraction of the direct influence)


def cross_influence(xi: np.ndarray) -> np.ndarray:
    """Cross-rail coupling shape: wider and lower than the direct influence line."""
    return CROSS * pad_influence(0.7 * np.asarray(xi))


def influence(sensor_rail: str, load_rail: str, xi: np.ndarray) -> np.ndarray:
    return pad_influence(xi) if sensor_rail == load_rail else cross_influence(xi)


def make_passage(loads: np.ndarray, *, speed=20.0, accel=0.0, sleepers=(64, 65, 66), fs=2000.0,
                 direction=1, axles=MANCHESTER_AXLES, margin=10.0, snr_db=None, seed=0,
                 lowpass_hz=None):
    """Synthetic passage with cross-rail coupling; returns (passage, fda-like upstream)."""
    loads = np.asarray(loads, float)  # (2, n_axles)
    xs = np.array([(p - 1) * PITCH for p in sleepers])
    travel = xs.max() - xs.min() + 2 * margin + axles[-1]
    dur = travel / speed if accel == 0 else (-speed + np.sqrt(speed**2 + 2 * accel * travel)) / accel
    n = int(np.ceil(dur * fs)) + 1
    t = np.arange(n) / fs
    s = speed * t + 0.5 * accel * t**2
    start = xs.min() - margin if direction > 0 else xs.max() + margin
    sensors, sigs, times = [], [], {}
    for p, x in zip(sleepers, xs):
        for rail in ("left", "right"):
            sid = f"s{p}{rail[0]}"
            sig = np.zeros(n)
            for i, a in enumerate(axles):
                pos = start + direction * (s - a)  # track position of axle i
                xi = direction * (pos - x)
                for r, lr in enumerate(("left", "right")):
                    sig += loads[r, i] * influence(rail, lr, xi)
            d = abs(x - start) + axles
            tc = d / speed if accel == 0 else (-speed + np.sqrt(speed**2 + 2 * accel * d)) / accel
            times[sid] = tc
            sensors.append(Sensor(id=sid, kind="load_cell", position_m=float(x), rail=rail, unit="kN"))
            sigs.append(sig)
    if lowpass_hz is not None:
        from scipy.signal import butter, sosfiltfilt

        sos = butter(4, lowpass_hz, fs=fs, output="sos")
        sigs = [sosfiltfilt(sos, x) for x in sigs]
    rng = np.random.default_rng(seed)
    if snr_db is not None:
        sigs = [x + rng.normal(0, np.sqrt(np.mean(x**2) / 10 ** (snr_db / 10)), n) for x in sigs]
    st = Station(name="synthetic", sensors=tuple(sensors))
    t0 = 1_700_000_000_000_000_000
    passage = Passage(station=st, signals=[Signal(sensor=se, fs=fs, t0_ns=t0, samples=x)
                                           for se, x in zip(sensors, sigs)],
                      info={"source": "simulated"})
    fda = {f"axle_times_s/{k}": np.asarray(v) for k, v in times.items()}
    fda.update(speed_mps=float(speed), acceleration_mps2=0.0, direction=direction,
               axle_count=len(axles), vehicles=[{"first_axle": 1, "axle_count": len(axles)}],
               summary={"axle_count": len(axles), "speed_mps": float(speed)})
    return passage, fda


def synthetic_basis(passage: Passage, coupling: bool = True) -> Basis:
    geoms = [SensorGeometry.from_sensor(s.sensor) for s in passage.signals]

    def fn(k, r, xi):
        lr = ("left", "right")[r]
        if lr != geoms[k].rail and not coupling:
            return np.zeros_like(xi)
        return influence(geoms[k].rail, lr, xi)

    return tabulate(geoms, fn, half_width_m=8.0, dxi=0.005)


def wim(**kw):
    from railrec.analyzers.wim import WIM

    kw.setdefault("cache_dir", "")
    return WIM(**kw)


LOADS = np.array([[50e3, 51e3, 60e3, 58e3],    # left
                  [52e3, 49e3, 55e3, 57e3]])   # right


def max_rel_err(est, truth):
    return float(np.max(np.abs(np.asarray(est) / truth - 1)))


# ============================================================================ kernels
def test_fit_kinematics_recovers_speed_acceleration_and_offsets():
    v0, a, offs = 17.0, 0.8, np.array([5.0, 2.44, -14.0, -16.56])
    u = np.array([38.4, 39.0, 39.6])
    kin_true = K.Kinematics(v0, a, offs)
    T = np.array([kin_true.crossing_times(uk) for uk in u])
    kin = K.fit_kinematics(T, u, speed_hint=10.0)
    assert kin.v0 == pytest.approx(v0, rel=1e-9)
    assert kin.a == pytest.approx(a, abs=1e-8)
    np.testing.assert_allclose(kin.offsets, offs, atol=1e-8)
    np.testing.assert_allclose(kin.axle_positions_m, [0, 2.56, 19.0, 21.56], atol=1e-8)


def test_fit_kinematics_single_position_uses_hints_and_missing_axle_errors():
    kin_true = K.Kinematics(20.0, 0.0, np.array([3.0, 0.44]))
    T = np.array([kin_true.crossing_times(38.4)] * 2)
    kin = K.fit_kinematics(T, np.array([38.4, 38.4]), speed_hint=20.0)
    assert kin.v0 == 20.0 and kin.a == 0.0
    np.testing.assert_allclose(kin.offsets, [3.0, 0.44], atol=1e-9)
    T[:, 1] = np.nan
    with pytest.raises(ValueError, match="axles \\[2\\]"):
        K.fit_kinematics(T, np.array([38.4, 39.0]), speed_hint=20.0)


def test_design_matrix_matches_slow_reference():
    rng = np.random.default_rng(3)
    kin = K.Kinematics(12.0, -0.7, np.array([2.0, -0.5, -6.0]))
    t = np.arange(300) / 200.0
    u = np.array([5.0, 5.6, 7.0])
    basis = rng.normal(size=(3, 2, 801))
    A = K.design_matrix(kin, t, u, -2.0, 0.005, basis)
    R = K.design_matrix_reference(kin, t, u, -2.0, 0.005, basis)
    np.testing.assert_allclose(A, R, atol=1e-12)


def test_solve_lstsq_qr_and_normal_equations_agree_on_well_conditioned_problem():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(600, 8))
    x = rng.normal(size=8)
    b = A @ x + 1e-3 * rng.normal(size=600)
    s1 = K.solve_loads(A, b, 3, 4, method="lstsq")
    s2 = K.solve_loads(A, b, 3, 4, method="qr")
    ref = K.solve_loads_normal_equations(A, b)
    np.testing.assert_allclose(s1.wheel_loads.ravel(), ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(s2.wheel_loads.ravel(), ref, rtol=1e-8, atol=1e-10)
    assert 1 <= s1.condition_number < 10
    with pytest.raises(ValueError, match="method"):
        K.solve_loads(A, b, 3, 4, method="normal")


def test_offsets_are_eliminated_and_recovered():
    rng = np.random.default_rng(1)
    A = np.abs(rng.normal(size=(3 * 200, 4)))
    x = np.array([1.0, 2.0, 3.0, 4.0])
    off = np.array([5.0, -2.0, 0.5])
    b = A @ x + np.repeat(off, 200)
    s = K.solve_loads(A, b, 3, 2, offsets=True, row_weights=np.array([1.0, 2.0, 0.5]))
    np.testing.assert_allclose(s.wheel_loads.ravel(), x, rtol=1e-10)
    np.testing.assert_allclose(s.offsets, off, rtol=1e-10)
    biased = K.solve_loads(A, b, 3, 2, offsets=False)
    assert np.max(np.abs(biased.wheel_loads.ravel() - x)) > 0.1


def test_solve_rejects_axle_never_over_a_sensor():
    A = np.ones((30, 4))
    A[:, 1] = 0.0
    with pytest.raises(ValueError, match="columns are zero"):
        K.solve_loads(A, np.ones(30), 3, 2)


def test_center_of_gravity_moment_equilibrium_and_signs():
    # 4 axles, first axle at +L/2; heavier front and left -> x > 0, y > 0
    W = np.array([[60e3, 60e3, 40e3, 40e3], [50e3, 50e3, 30e3, 30e3]])
    pos = np.array([0.0, 2.56, 19.0, 21.56])
    v = K.vehicle_results(W, pos, [{"first_axle": 1, "axle_count": 4}], s=1.5)[0]
    axle_x = pos.mean() - pos
    x_ref = np.sum(W.sum(0) * axle_x) / W.sum()
    y_ref = 0.75 * (W[0].sum() - W[1].sum()) / W.sum()
    assert v.cog_x_m == pytest.approx(x_ref) and v.cog_x_m > 0
    assert v.cog_y_m == pytest.approx(y_ref) and v.cog_y_m > 0
    assert v.mass_t == pytest.approx(W.sum() / K.G_N_PER_KG / 1e3)
    assert v.front_rear_ratio == pytest.approx(220 / 140)
    assert v.left_right_ratio == pytest.approx(200 / 160)


# ============================================================================ plugin, synthetic
@pytest.mark.parametrize("direction", [1, -1])
def test_wim_recovers_wheel_loads_with_cross_rail_coupling(direction):
    p, fda = make_passage(LOADS, direction=direction)
    res = wim().use_basis(synthetic_basis(p)).run(p, {"fda": fda})
    e = res.estimates
    assert max_rel_err(e["wheel_loads_N/left"], LOADS[0]) < 1e-3
    assert max_rel_err(e["wheel_loads_N/right"], LOADS[1]) < 1e-3
    np.testing.assert_allclose(e["axle_loads_N"], e["wheel_loads_N/left"] + e["wheel_loads_N/right"])
    assert e["residual_rms"] < 1e-3 and e["condition_number"] < 100


def test_ignoring_cross_rail_coupling_biases_the_loads():
    p, fda = make_passage(LOADS)
    good = wim().use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    bad = wim().use_basis(synthetic_basis(p, coupling=False)).run(p, {"fda": fda}).estimates
    err_good = max_rel_err(good["wheel_loads_N/left"], LOADS[0])
    err_bad = max_rel_err(bad["wheel_loads_N/left"], LOADS[0])
    assert err_bad > 0.02 > 10 * err_good


def test_acceleration_is_followed_by_the_basis_shift():
    p, fda = make_passage(LOADS, speed=15.0, accel=2.0)
    good = wim().use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    const = wim(fit_acceleration=False).use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    e_good = max(max_rel_err(good["wheel_loads_N/left"], LOADS[0]),
                 max_rel_err(good["wheel_loads_N/right"], LOADS[1]))
    e_const = max(max_rel_err(const["wheel_loads_N/left"], LOADS[0]),
                  max_rel_err(const["wheel_loads_N/right"], LOADS[1]))
    assert e_good < 1e-3
    assert e_const > 5 * e_good
    assert good["basis"]["kinematics"]["acceleration_mps2"] == pytest.approx(2.0, rel=1e-3)


def test_measurement_chain_lowpass_is_applied_to_the_basis():
    p, fda = make_passage(LOADS, speed=40.0, lowpass_hz=10.0)
    with_f = wim(lowpass_hz=10.0).use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    without = wim(lowpass_hz=0.0).use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    e1 = max_rel_err(with_f["wheel_loads_N/left"], LOADS[0])
    e0 = max_rel_err(without["wheel_loads_N/left"], LOADS[0])
    assert e1 < 2e-3 and e0 > 5 * e1


def test_noise_20db_small_error_and_summary_contract():
    p, fda = make_passage(LOADS, snr_db=20.0, seed=4)
    res = wim().use_basis(synthetic_basis(p)).run(p, {"fda": fda})
    assert max_rel_err(res.estimates["wheel_loads_N/left"], LOADS[0]) < 0.01
    s = res.summary
    assert set(s) >= {"wheel_loads_kN", "axle_loads_kN", "total_mass_t", "vehicles"}
    assert set(s["wheel_loads_kN"]) == {"left", "right"}
    assert len(s["axle_loads_kN"]) == 4
    v = s["vehicles"][0]
    assert set(v) == {"first_axle", "axle_count", "mass_t", "cog_m"} and set(v["cog_m"]) == {"x", "y"}
    assert s["total_mass_t"] == pytest.approx(LOADS.sum() / K.G_N_PER_KG / 1e3, rel=0.005)
    json.dumps(s)
    json.dumps(res.estimates["vehicles"])
    json.dumps(res.estimates["flags"])


def test_flags_for_unbalance_and_overload_and_consist():
    loads = np.array([[60e3, 60e3, 115e3, 50e3], [50e3, 60e3, 115e3, 50e3]])
    p, fda = make_passage(loads)
    res = wim(axle_load_limit_kN=225.0).use_basis(synthetic_basis(p)).run(p, {"fda": fda})
    flags = res.estimates["flags"]
    unb = [f for f in flags if f["code"] == "unbalance"]
    assert [f["axle"] for f in unb] == [1]
    assert [f["axle"] for f in flags if f["code"] == "axle_overload"] == [3]
    assert "unbalance" in res.summary["flags"]
    # consist: two 2-axle vehicles
    res2 = wim(consist=(2, 2)).use_basis(synthetic_basis(p)).run(p, {"fda": fda})
    vs = res2.summary["vehicles"]
    assert [(v["first_axle"], v["axle_count"]) for v in vs] == [(1, 2), (3, 2)]
    assert vs[0]["cog_m"]["y"] > 0 and abs(vs[1]["cog_m"]["y"]) < 1e-3
    with pytest.raises(AnalyzerError, match="consist"):
        wim(consist=(3, 2)).use_basis(synthetic_basis(p)).run(p, {"fda": fda})


def test_cog_estimate_matches_truth_in_spec_conventions():
    # heavier front bogie and left side; both directions give the same vehicle-fixed x, same y
    loads = np.array([[56e3, 56e3, 50e3, 50e3], [52e3, 52e3, 46e3, 46e3]])
    axle_x = MANCHESTER_AXLES.mean() - MANCHESTER_AXLES
    x_true = np.sum(loads.sum(0) * axle_x) / loads.sum()
    y_true = 0.75 * (loads[0].sum() - loads[1].sum()) / loads.sum()
    for d in (1, -1):
        p, fda = make_passage(loads, direction=d)
        v = wim().use_basis(synthetic_basis(p)).run(p, {"fda": fda}).summary["vehicles"][0]
        assert v["cog_m"]["x"] == pytest.approx(x_true, abs=0.005)
        assert v["cog_m"]["y"] == pytest.approx(y_true, abs=0.001)


def test_config_validation_and_settings_from_strings():
    from railrec.analyzers.wim import WIM

    with pytest.raises(ValueError, match="method"):
        WIM(method="magic")
    with pytest.raises(ValueError, match="speed_bucket_ratio"):
        WIM(speed_bucket_ratio=1.0)
    a = WIM.from_settings({"consist": "4,2,4", "unbalance_limit": "0.1", "cache_dir": '""'})
    assert a.config.consist == (4, 2, 4) and a.config.unbalance_limit == 0.1


def test_missing_fda_estimates_is_an_analyzer_error():
    p, fda = make_passage(LOADS)
    with pytest.raises(AnalyzerError, match="fda"):
        wim().use_basis(synthetic_basis(p)).run(p, {})
    bad = {k: v for k, v in fda.items() if not k.startswith("axle_times_s/")}
    with pytest.raises(AnalyzerError, match="crossing times"):
        wim().use_basis(synthetic_basis(p)).run(p, {"fda": bad})


# ============================================================================ basis cache
def test_basis_cache_memory_and_disk(tmp_path):
    geoms = [SensorGeometry("a", "load_cell", 1.0, "left"), SensorGeometry("b", "load_cell", 1.0, "right")]
    calls = []

    def build():
        calls.append(1)
        return tabulate(geoms, lambda k, r, xi: pad_influence(xi) * (1 + r), 2.0, 0.01)

    key = {"sensors": [g.key() for g in geoms], "track": {"pad_k": 2.5e8}}
    c1 = BasisCache(tmp_path, maxsize=2)
    b1 = c1.get(key, build)
    b2 = c1.get(key, build)
    assert b1 is b2 and len(calls) == 1 and c1.builds == 1
    c2 = BasisCache(tmp_path)  # new process: found on disk
    b3 = c2.get(key, build)
    assert len(calls) == 1 and c2.disk_hits == 1
    np.testing.assert_array_equal(b3.values, b1.values)
    assert b3.digest == b1.digest and len(list(tmp_path.glob("*.npz"))) == 1
    c2.get({**key, "track": {"pad_k": 1.25e8}}, build)  # different track: new basis
    assert len(calls) == 2
    (tmp_path / f"{b1.digest}.npz").write_bytes(b"garbage")
    c3 = BasisCache(tmp_path)
    c3.get(key, build)  # corrupt file: rebuilt, no crash
    assert len(calls) == 3


def test_basis_blend_and_buckets():
    from railrec.analyzers.wim_basis import BasisProvider

    geoms = [SensorGeometry("a", "load_cell", 1.0, "left")]
    b1 = tabulate(geoms, lambda k, r, xi: np.ones_like(xi), 1.0, 0.1, speed_mps=10.0)
    b2 = tabulate(geoms, lambda k, r, xi: 3 * np.ones_like(xi), 1.0, 0.1, speed_mps=20.0)
    np.testing.assert_allclose(b1.blend(b2, 0.25).values, 1.5)
    prov = BasisProvider("auto", 5.0, 1.05, 8.0, 0.005, BasisCache(None))
    v1, v2, w = prov.bucket_speeds(23.3)
    assert v1 <= 23.3 < v2 and v2 / v1 == pytest.approx(1.05) and 0 <= w < 1
    assert prov.resolved_method(4.0) == "quasi_static" and prov.resolved_method(6.0) == "dynamic"


# ============================================================================ calibration files
def test_calibration_file_round_trip_and_errors(tmp_path):
    from railrec.analyzers.wim_calibration import Calibration, load_calibration, write_calibration

    cal = Calibration(station="site-a", track={"pad_k": 1.3e8, "ballast_roll_k": 9e6},
                      gains={"s64l": 1.01, "s64r": 0.99}, fit={"max_wheel_load_error_after_pct": 0.2})
    path = tmp_path / "calib.toml"
    digest = write_calibration(cal, path)
    back = load_calibration(path)
    assert back.track == cal.track and back.gains == cal.gains and back.station == "site-a"
    assert back.digest == digest and len(digest) == 32
    path.write_text("bogus = 1\n" + path.read_text())
    with pytest.raises(ConfigError, match="unknown key 'bogus'"):
        load_calibration(path)
    path.write_text('format = "railrec-wim-calibration"\nversion = 1\n[gain]\ns64l = -1\n')
    with pytest.raises(ConfigError, match=r"gain\.s64l: -1 is out of range"):
        load_calibration(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_calibration(tmp_path / "nope.toml")


def test_known_file_parsing(tmp_path):
    from railrec.analyzers.wim_calibration import load_known

    k = tmp_path / "known.toml"
    k.write_text('[[reference]]\nfile = "ref1.mcap"\nleft_kN = [53.5, 53.5]\nright_kN = [50, 50]\n')
    refs, opts = load_known(k)
    assert refs[0].file == tmp_path / "ref1.mcap"
    np.testing.assert_allclose(refs[0].loads, [[53.5e3, 53.5e3], [50e3, 50e3]])
    k.write_text('[[reference]]\nfile = "r.mcap"\nleft_kN = [53.5]\nright_kN = [50, 50]\n')
    with pytest.raises(ConfigError, match="different lengths"):
        load_known(k)
    k.write_text('[[reference]]\nfile = "r.mcap"\nleft_kN = [1]\nright_kN = [1]\nspeed = 3\n')
    with pytest.raises(ConfigError, match="unknown key 'speed'"):
        load_known(k)


def test_wim_uses_calibration_gains(tmp_path):
    from railrec.analyzers.wim_calibration import Calibration, write_calibration

    p, fda = make_passage(LOADS)
    # the site's sensors read 10 % high; the calibration's gains compensate
    for s in p.signals:
        s.samples = s.samples * 1.1
    raw = wim().use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    assert max_rel_err(raw["wheel_loads_N/left"], LOADS[0]) > 0.09
    path = tmp_path / "c.toml"
    write_calibration(Calibration(station="synthetic", track={},
                                  gains={s.id: 1.1 for s in p.signals}), path)
    cal = wim(calibration=str(path)).use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    assert max_rel_err(cal["wheel_loads_N/left"], LOADS[0]) < 1e-3
    assert len(cal["calibration_digest"]) == 32


# ============================================================================ simulator-backed
needs_sim = pytest.mark.skipif(not simulator_available(), reason="simulator not available yet")


@needs_sim
def test_quasi_static_basis_from_simulator_has_cross_coupling_and_unit_area():
    from railrec.analyzers.wim_basis import build_quasi_static

    geoms = [SensorGeometry("s64l", "load_cell", 37.8, "left"),
             SensorGeometry("s64r", "load_cell", 37.8, "right")]
    b = build_quasi_static(geoms, {}, 1, half_width_m=8.0, dxi=0.01)
    direct, cross = b.values[0, 0], b.values[0, 1]
    area = np.sum(direct) * b.dxi / PITCH  # a pad carries ~ its share: sum over sleepers ≈ 1
    assert 0.8 < area + np.sum(cross) * b.dxi / PITCH < 1.2
    assert 0 < np.max(np.abs(cross)) < 0.5 * np.max(direct)
    np.testing.assert_allclose(b.values[1, 1], direct, rtol=1e-6, atol=1e-9 * direct.max())


def test_timing_refinement_corrects_biased_crossing_times():
    p, fda = make_passage(LOADS, speed=20.0, lowpass_hz=20.0)
    biased = dict(fda)
    for k in list(fda):
        if k.startswith("axle_times_s/"):
            tt = np.array(fda[k], float)
            tt[1] += 0.06 / 20.0   # axle 2 placed 6 cm late, as FDA does within a bogie
            tt[3] += 0.04 / 20.0
            biased[k] = tt
    ref = wim(lowpass_hz=20.0).use_basis(synthetic_basis(p))
    e_ref = ref.run(p, {"fda": biased}).estimates
    raw = wim(lowpass_hz=20.0, refine_timing=False).use_basis(synthetic_basis(p))
    e_raw = raw.run(p, {"fda": biased}).estimates
    err_ref = max_rel_err(e_ref["wheel_loads_N/left"], LOADS[0])
    err_raw = max_rel_err(e_raw["wheel_loads_N/left"], LOADS[0])
    assert err_ref < 1e-3 and err_raw > 10 * err_ref
    shift = np.array(ref.last_refinement["offset_change_m"])
    np.testing.assert_allclose(shift - shift[0], [0, 0.06, 0, 0.04], atol=2e-3)


# ============================================================================ simulator: WIM + calibration
def _sim_with_fda(**kw):
    from railrec.analysis import Pipeline
    from railrec.simulate import simulate

    p = simulate("manchester", layout="L5", seed=1, **kw)
    Pipeline(["fda"]).run_passage(p)
    return p


def _static(p):
    s = p.truth["static_wheel_loads_N"]
    return np.array([s["left"], s["right"]])


@needs_sim
def test_wim_on_simulated_passage_quasi_static_fast_path():
    p = _sim_with_fda(carbody_mass_t=40, speed_mps=10, fs=500, yb=-0.2)
    res = wim(method="quasi_static").run(p, p.estimates)
    W = np.array([res.estimates["wheel_loads_N/left"], res.estimates["wheel_loads_N/right"]])
    assert np.max(np.abs(W / _static(p) - 1)) < 0.005
    assert res.summary["vehicles"][0]["cog_m"]["y"] == pytest.approx(
        p.truth["vehicles"][0]["cog_m"]["y"], abs=0.005)
    assert "vehicle_unbalance" in res.summary["flags"]


@needs_sim
@pytest.mark.slow
def test_wim_on_simulated_passage_with_fda_and_dynamic_basis(tmp_path):
    p = _sim_with_fda(carbody_mass_t=30, speed_mps=20, fs=1000, lowpass_hz=20.0, yb=0.3)
    res = wim(cache_dir=str(tmp_path)).run(p, p.estimates)
    W = np.array([res.estimates["wheel_loads_N/left"], res.estimates["wheel_loads_N/right"]])
    assert np.max(np.abs(W / _static(p) - 1)) < 0.005
    v, tv = res.summary["vehicles"][0], p.truth["vehicles"][0]
    assert v["mass_t"] == pytest.approx(tv["mass_t"], rel=0.0025)
    assert v["cog_m"]["y"] == pytest.approx(tv["cog_m"]["y"], abs=0.005)
    assert v["cog_m"]["x"] == pytest.approx(tv["cog_m"]["x"], abs=0.02)
    assert res.estimates["basis"]["method"] == "dynamic"
    assert len(list(tmp_path.glob("*.npz"))) == 2  # two speed buckets cached on disk


@needs_sim
def test_calibration_recovers_a_soft_pad_site(tmp_path):
    """Pads half as stiff: large errors uncalibrated, small after calibrating on references."""
    from railrec.analyzers.wim_calibration import calibrate_passages, write_calibration

    site = {"pad_k": 1.25e8}
    kw = dict(fs=500, track=site)
    refs = [_sim_with_fda(carbody_mass_t=30, speed_mps=10, **kw),
            _sim_with_fda(carbody_mass_t=40, speed_mps=12, yb=0.3, **kw)]  # known unbalance
    tests = [_sim_with_fda(carbody_mass_t=20, speed_mps=11, yb=-0.2, **kw),
             _sim_with_fda(carbody_mass_t=50, speed_mps=9, xb=1.0, **kw)]
    settings = {"method": "quasi_static", "cache_dir": ""}

    def max_err(analyzer):
        out = []
        for p in tests:
            e = analyzer.run(p, p.estimates).estimates
            W = np.array([e["wheel_loads_N/left"], e["wheel_loads_N/right"]])
            out.append(np.max(np.abs(W / _static(p) - 1)))
        return max(out)

    before = max_err(wim(**settings))
    cal = calibrate_passages(refs, [_static(p) for p in refs], wim_settings=settings,
                             names=["r1", "r2"])
    path = tmp_path / "calib.toml"
    write_calibration(cal, path)
    after = max_err(wim(**settings, calibration=str(path)))
    assert before > 0.05
    assert after < 0.005 and after < before / 20
    assert cal.track["pad_k"] == pytest.approx(1.25e8, rel=0.05)
    assert cal.fit["unbalanced_reference"]


@needs_sim
def test_calibrate_cli_end_to_end(tmp_path):
    import railrec
    from typer.testing import CliRunner

    from railrec.commands.calibrate import register
    import typer

    p = _sim_with_fda(carbody_mass_t=30, speed_mps=10, fs=500, yb=0.2)
    railrec.write(p, tmp_path / "ref1.mcap")
    s = _static(p) / 1e3
    (tmp_path / "known.toml").write_text(
        "parameters = []\n[[reference]]\nfile = \"ref1.mcap\"\n"
        f"left_kN = {s[0].tolist()}\nright_kN = {s[1].tolist()}\n")
    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop() -> None:  # typer needs two commands to keep sub-command names
        pass

    r = CliRunner().invoke(app, ["calibrate", str(tmp_path / "known.toml"), "-o",
                                 str(tmp_path / "calib.toml"), "--set", "wim.method=quasi_static",
                                 "--set", 'wim.cache_dir=""'])
    assert r.exit_code == 0, r.output
    from railrec.analyzers.wim_calibration import load_calibration

    cal = load_calibration(tmp_path / "calib.toml")
    assert set(cal.gains) == {s.id for s in p.signals}
    r = CliRunner().invoke(app, ["calibrate", str(tmp_path / "missing.toml"), "-o",
                                 str(tmp_path / "c2.toml")])
    assert r.exit_code != 0


@needs_sim
def test_pipeline_file_round_trip_report_and_calibration_provenance(tmp_path):
    import jsonschema

    import railrec
    from railrec.analysis import Pipeline
    from railrec.analyzers.wim_calibration import Calibration, write_calibration
    from railrec.report import report, report_schema
    from railrec.simulate import simulate

    p = simulate("manchester", carbody_mass_t=30, speed_mps=10, layout="L5", fs=500, seed=2)
    path = tmp_path / "p.mcap"
    railrec.write(p, path)
    cal = tmp_path / "calib.toml"
    write_calibration(Calibration(station="L5", track={}, gains={}), cal)
    pipe = Pipeline(["wim"], {"wim": {"method": "quasi_static", "cache_dir": '""'}}, calibration=cal)
    out = pipe.process(path)
    assert out.status == "processed", out.error
    back = railrec.read(path)
    e = back.estimates["wim"]
    assert e["wheel_loads_N/left"].shape == (4,)
    assert back.provenance["wim"]["calibration_digest"] == e["calibration_digest"]
    rep = report(path)
    jsonschema.validate(rep, report_schema())
    assert rep["wim"]["total_mass_t"] == pytest.approx(p.truth["vehicles"][0]["mass_t"], rel=0.005)


def test_per_axle_design_matches_generic_design_without_filter():
    rng = np.random.default_rng(5)
    kin = K.Kinematics(15.0, 0.3, np.array([3.0, 0.44, -15.56]))
    t = np.arange(400) / 100.0
    u = np.array([38.4, 39.0, 40.2])
    xi = -4.0 + 0.005 * np.arange(1601)
    c = rng.uniform(-1.5, 1.5, size=(3, 2, 1, 3))
    amp = rng.normal(size=(3, 2, 1, 3))
    basis = (amp * np.exp(-((xi[:, None] - c) / 0.6) ** 2)).sum(axis=-1)  # smooth, ~0 at ends
    ab = K.axle_bases(basis, -4.0, 0.005, np.full(3, 15.0), 3000.0, None)  # grid step = 5 mm
    A1, J = K.design_matrix_axles(kin, t, u, ab, np.ones((2, 3)), True, True)
    A0 = K.design_matrix(kin, t, u, -4.0, 0.005, basis)
    np.testing.assert_allclose(A1, A0, atol=1e-9 * np.abs(A0).max())
    # Jacobian against finite differences of the model in axle offset 2
    eps = 1e-6
    kin2 = K.Kinematics(kin.v0, kin.a, kin.offsets + np.array([0.0, eps, 0.0]))
    A2, _ = K.design_matrix_axles(kin2, t, u, ab)
    fd = (A2 - A1) @ np.ones(6) / eps
    # (piecewise-linear interpolant vs interpolated gradient: O(h b'') differences)
    np.testing.assert_allclose(J[:, 1], fd, atol=2e-2 * np.abs(fd).max())


def test_record_without_train_gives_empty_estimates():
    p, fda = make_passage(LOADS)
    empty = {"axle_count": 0, "summary": {"axle_count": 0}, "speed_mps": None, "direction": None}
    res = wim().use_basis(synthetic_basis(p)).run(p, {"fda": empty})
    assert res.summary["axle_loads_kN"] == [] and res.summary["vehicles"] == []
    assert res.estimates["wheel_loads_N/left"].shape == (0,)


def test_prefiltered_axle_bases_agree_with_filtering_every_column():
    p, fda = make_passage(LOADS, speed=30.0, lowpass_hz=15.0, accel=0.5)
    fast = wim(lowpass_hz=15.0).use_basis(synthetic_basis(p)).run(p, {"fda": fda}).estimates
    ref = wim(lowpass_hz=15.0, prefilter_basis=False, decimate=False).use_basis(
        synthetic_basis(p)).run(p, {"fda": fda}).estimates
    np.testing.assert_allclose(fast["wheel_loads_N/left"], ref["wheel_loads_N/left"], rtol=1e-3)
    np.testing.assert_allclose(fast["wheel_loads_N/right"], ref["wheel_loads_N/right"], rtol=1e-3)
    assert max_rel_err(fast["wheel_loads_N/left"], LOADS[0]) < 1e-3


def test_filtered_basis_speed_derivative_matches_finite_difference():
    from scipy.signal import butter

    xi = np.arange(-4.0, 4.0, 0.002)
    basis = np.stack([pad_influence(xi), cross_influence(xi)])[None]  # (1 sensor, 2 rails, n)
    fs, v, dv = 20000.0, 30.0, 0.03
    sos = butter(4, 10.0, fs=fs, output="sos")
    a, b = K.axle_bases(basis, xi[0], 0.002, np.array([v, v + dv]), fs, sos, 0.5)
    assert a.speed == v and b.speed == v + dv
    q = np.linspace(-3.0, 3.0, 601)
    for r in range(2):
        fd = (K.sample_basis(b.xi0, b.dxi, b.values[0, r], q)
              - K.sample_basis(a.xi0, a.dxi, a.values[0, r], q)) / dv
        an = 0.5 * (K.sample_basis(a.xi0, a.dxi, a.dvalues_dv[0, r], q)
                    + K.sample_basis(b.xi0, b.dxi, b.dvalues_dv[0, r], q))
        assert np.linalg.norm(fd - an) < 2e-3 * np.linalg.norm(fd)
        assert np.linalg.norm(fd) > 1e-3 * np.linalg.norm(a.values[0, r])  # not trivially 0
    # without a filter the basis does not depend on the speed
    (c,) = K.axle_bases(basis, xi[0], 0.002, np.array([v]), fs, None)
    assert c.dvalues_dv is None


def _compress_times(fda, factor):
    """FDA-like times of a speed ``factor`` times too high (about the mean crossing time)."""
    out = dict(fda)
    keys = [k for k in fda if k.startswith("axle_times_s/")]
    tm = np.mean([np.mean(fda[k]) for k in keys])
    for k in keys:
        out[k] = tm + (np.asarray(fda[k], float) - tm) / factor
    out["speed_mps"] = fda["speed_mps"] * factor
    return out


def test_refinement_corrects_a_wrong_speed_under_a_strong_lowpass():
    # 40 m/s through f_n = 10 Hz: the filtered basis depends on the speed; a 1.5 % speed
    # error from FDA is corrected and the bases rebuilt at the refined speed
    p, fda = make_passage(LOADS, speed=40.0, lowpass_hz=10.0)
    for sel in ("bic", "always"):
        w = wim(lowpass_hz=10.0, acceleration_selection=sel).use_basis(synthetic_basis(p))
        est = w.run(p, {"fda": _compress_times(fda, 1.015)}).estimates
        err = max(max_rel_err(est["wheel_loads_N/left"], LOADS[0]),
                  max_rel_err(est["wheel_loads_N/right"], LOADS[1]))
        assert err < 1e-3
        kin = est["basis"]["kinematics"]
        assert kin["v0_mps"] + 0.5 * kin["acceleration_mps2"] == pytest.approx(40.0, rel=1e-3)
        if sel == "always":
            assert w.last_refinement["passes"] >= 2  # bases rebuilt at the refined speed


def test_insignificant_acceleration_is_dropped_significant_one_kept():
    p, fda = make_passage(LOADS, speed=30.0, lowpass_hz=20.0, snr_db=20.0, seed=2)
    w = wim(lowpass_hz=20.0).use_basis(synthetic_basis(p))
    est = w.run(p, {"fda": fda}).estimates
    assert w.last_refinement["acceleration_kept"] is False
    assert est["basis"]["kinematics"]["acceleration_mps2"] == 0.0
    p, fda = make_passage(LOADS, speed=15.0, accel=1.0, lowpass_hz=20.0, snr_db=20.0, seed=2)
    w = wim(lowpass_hz=20.0).use_basis(synthetic_basis(p))
    est = w.run(p, {"fda": fda}).estimates
    assert w.last_refinement["acceleration_kept"] is True
    assert est["basis"]["kinematics"]["acceleration_mps2"] == pytest.approx(1.0, abs=0.2)


def test_refinement_reaches_the_same_optimum_from_true_and_biased_timing_in_noise():
    p, fda = make_passage(LOADS, speed=40.0, lowpass_hz=10.0, snr_db=20.0, seed=3)
    w = wim(lowpass_hz=10.0).use_basis(synthetic_basis(p))
    a = w.run(p, {"fda": fda}).estimates
    b = w.run(p, {"fda": _compress_times(fda, 1.01)}).estimates
    for side in ("left", "right"):
        np.testing.assert_allclose(a[f"wheel_loads_N/{side}"], b[f"wheel_loads_N/{side}"],
                                   rtol=2e-4)
    assert a["basis"]["kinematics"]["v0_mps"] == pytest.approx(
        b["basis"]["kinematics"]["v0_mps"], rel=1e-4)


def test_crossing_times_are_accurate_at_tiny_accelerations():
    for a in (0.0, 1e-13, 1e-10, 1e-6, 0.5, -0.5):
        kin = K.Kinematics(40.0, a, np.array([27.78, 6.22]))
        t = kin.crossing_times(38.4)
        np.testing.assert_allclose(kin.position(t).diagonal(), 38.4, atol=1e-9)
