"""Tests of the TDA kernels (against slow references) and of the TDA plugin."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import fft as sfft

from railrec.analyzers import tda_kernels as K
from railrec.analyzers.tda import TDA, TDAConfig, extract
from railrec.passage import Passage, Signal
from railrec.station import Sensor, Station
from tests.synthetic import synthetic_passage

RNG = np.random.default_rng(12345)


def _arrays(p: Passage):
    inp = extract(p)
    return inp.x, inp.fs, inp.positions_m


# ------------------------------------------------------------------ kernels vs references
@pytest.mark.parametrize("n", [5, 64, 301])
def test_xcorr_fft_matches_direct(n):
    a, b = RNG.normal(size=n), RNG.normal(size=n)
    np.testing.assert_allclose(K.xcorr_fft(a, b), K.xcorr_direct(a, b), atol=1e-9 * n)


def test_xcorr_sign_convention_delay_of_b():
    a = np.zeros(50)
    a[10] = 1.0
    b = np.roll(a, 7)  # b is a delayed by 7 samples
    c = K.xcorr_fft(a, b)
    assert np.argmax(c) - 49 == 7


@pytest.mark.parametrize("distance", [1, 2.5, 7, 40])
def test_peaks_min_distance_matches_reference(distance):
    for _ in range(20):
        x = np.round(RNG.normal(size=300), 1)  # ties and plateaus on purpose
        thr = RNG.uniform(-0.5, 0.5, size=300)
        np.testing.assert_array_equal(K.peaks_min_distance(x, thr, distance),
                                      K.peaks_min_distance_reference(x, thr, distance))


def test_peaks_min_distance_matches_scipy_find_peaks():
    from scipy.signal import find_peaks
    x = RNG.normal(size=2000)  # continuous values: no plateaus, scipy semantics apply
    got = K.peaks_min_distance(x, 0.3, 11)
    ref, _ = find_peaks(x, height=np.nextafter(0.3, 1), distance=11)
    np.testing.assert_array_equal(got, ref)


def _local_maxima(x):
    mid = x[1:-1]
    return np.nonzero((mid > x[:-2]) & (mid >= x[2:]))[0] + 1


@pytest.mark.filterwarnings("ignore:some peaks have a prominence of 0")
@pytest.mark.parametrize("shape", ["noise", "ties", "walk"])
def test_peak_prominences_matches_reference_and_scipy(shape):
    from scipy.signal import peak_prominences
    for _ in range(30):
        x = RNG.normal(size=int(RNG.integers(3, 400)))
        if shape == "ties":
            x = np.round(x, 1)  # plateaus and equal peaks
        elif shape == "walk":
            x = np.cumsum(x)
        pk = _local_maxima(x)
        sub = pk[RNG.random(pk.size) < 0.5]  # any subset of the local maxima
        got = K.peak_prominences(x, sub)
        np.testing.assert_allclose(got, K.peak_prominences_reference(x, sub), atol=1e-12)
        if sub.size:
            np.testing.assert_allclose(got, peak_prominences(x, sub)[0], atol=1e-12)


@pytest.mark.parametrize("distance", [1, 2.5, 7, 40])
def test_peaks_min_distance_with_prominence_matches_reference(distance):
    for _ in range(20):
        x = np.round(np.cumsum(RNG.normal(size=300)), 1)
        thr = RNG.uniform(-5, 5, size=300)
        prom = RNG.uniform(0, 3, size=300)
        np.testing.assert_array_equal(K.peaks_min_distance(x, thr, distance, prom),
                                      K.peaks_min_distance_reference(x, thr, distance, prom))


def test_prominence_rejects_a_bump_on_a_pulse_flank_and_keeps_close_axles():
    t = np.arange(400.0)
    pulse = lambda c, w=6.0: np.exp(-0.5 * ((t - c) / w) ** 2)  # noqa: E731
    # strong pulse, and a small bump 22 samples before it, on its rising flank: a local maximum
    # 0.73 high (above a threshold of 0.3), but only 0.08 above the valley before the pulse
    x = 10.0 * pulse(150.0, 8.0) + 0.5 * pulse(128.0, 1.5)
    np.testing.assert_array_equal(K.peaks_min_distance(x, 0.3, 5), [128, 150])
    assert x[128] > 0.3 and K.peak_prominences(x, [128])[0] < 0.1
    np.testing.assert_array_equal(K.peaks_min_distance(x, 0.3, 5, prominence=0.3), [150])
    # two equal axles 30 samples apart (valley ~0.04 of the peak): both kept
    y = pulse(100.0) + pulse(130.0) + 0.2 * pulse(300.0)
    np.testing.assert_array_equal(K.peaks_min_distance(y, 0.12, 5, prominence=0.12),
                                  [100, 130, 300])


#: one of the 15 wrong counts of TDA 1.1.0 in the thesis-ch3 campaign (5 axles instead of 4):
#: layout, speed m/s, car-body mass t, SNR dB, iteration, noise seed (bench/bench_tda_count.py)
CH3_FAILURES = [("L1", 30.0, 20.0, 4.0, 128, 322131673), ("L8", 50.0, 40.0, 4.0, 998, 2122277808),
                ("L4", 80.0, 10.0, 8.0, 747, 826067031)]


@pytest.mark.parametrize("case", CH3_FAILURES, ids=lambda c: f"{c[0]}-{c[1]:g}")
def test_campaign_flank_bump_is_not_an_axle(case):
    campaign = pytest.importorskip("railrec.campaign")
    sim = pytest.importorskip("railrec.simulate")
    lay, v, m, snr, _, seed = case
    plan = campaign.plan_campaign(campaign.get_campaign("thesis-ch3"), {})
    task = next(s for s in plan.sims.values()
                if s.layout.name == lay and s.speed_mps == v and s.mass_t == m)
    p = sim.add_noise(_simulate(**task.kwargs()), snr, seed)
    new = TDA().run(p, {}).summary
    assert new["axle_count"] == 4 and new["direction"] == 1
    old = TDA(axle_peak_test="height").run(p, {}).summary
    assert old["speed_mps"] == new["speed_mps"]  # the count test does not touch the speed
    if old["axle_count"] != 5:
        pytest.skip("the simulator changed: this passage no longer shows the 1.1.0 failure")


@pytest.mark.parametrize("half", [0, 1, 5, 200])
def test_sliding_max_matches_reference(half):
    x = RNG.normal(size=257)
    np.testing.assert_array_equal(K.sliding_max(x, half), K.sliding_max_reference(x, half))


def test_parabolic_offset_exact_on_parabola():
    for x0 in (-0.4, -0.1, 0.0, 0.23, 0.49):
        y = [-(t - x0) ** 2 + 3.0 for t in (-1.0, 0.0, 1.0)]
        assert K.parabolic_offset(*map(np.float64, y)) == pytest.approx(x0, abs=1e-12)


def _bandlimited_pair(shift: float, n: int = 512, seed: int = 0):
    """Two smooth band-limited signals, b = a delayed by ``shift`` samples (exact Fourier shift)."""
    rng = np.random.default_rng(seed)
    nfft = 2 * n
    k = np.arange(nfft // 2 + 1)
    A = rng.normal(size=k.size) + 1j * rng.normal(size=k.size)
    A *= np.exp(-((k / 25.0) ** 2))  # smooth
    A[0] = 0
    a = sfft.irfft(A, nfft)
    b = sfft.irfft(A * np.exp(-2j * np.pi * k * shift / nfft), nfft)
    return a, b, nfft


def _R_slow(C, tau, nfft):
    """Band-limited correlation at fractional lag ``tau`` by the direct sum (reference)."""
    k = np.arange(C.size)
    wgt = np.where((k == 0) | (2 * k == nfft), 1.0, 2.0)
    return float(np.sum(wgt * np.real(C * np.exp(2j * np.pi * k * tau / nfft))))


@pytest.mark.parametrize("shift", [3.0, 7.5, 8.571428, -12.3, 0.37])
def test_fourier_refine_matches_grid_search(shift):
    a, b, nfft = _bandlimited_pair(shift)
    C = np.conj(sfft.rfft(a, nfft)) * sfft.rfft(b, nfft)
    c = sfft.irfft(C, nfft)
    k0 = int(np.argmax(c))
    k0 = k0 - nfft if k0 > nfft // 2 else k0
    got = K.fourier_refine(C, float(k0), nfft)
    grid = np.linspace(k0 - 1, k0 + 1, 4001)
    ref = grid[np.argmax([_R_slow(C, t, nfft) for t in grid])]
    assert got == pytest.approx(ref, abs=1e-3)
    assert got == pytest.approx(shift, abs=1e-6)


def test_beam_refine_matches_grid_search():
    rng = np.random.default_rng(3)
    n, nfft = 800, 1600
    k = np.arange(nfft // 2 + 1)
    S = (rng.normal(size=k.size) + 1j * rng.normal(size=k.size)) * np.exp(-((k / 30.0) ** 2))
    pos = np.array([0.0, 1.2, 3.0, 4.2])
    slowness, fs = 1 / 23.7, 1000.0
    X = np.array([S * np.exp(-2j * np.pi * k * (slowness * x * fs) / nfft) for x in pos])
    env = np.exp(-((k / 60.0) ** 2))  # band-limited noise, as after the low-pass
    X += 0.05 * env * (rng.normal(size=X.shape) + 1j * rng.normal(size=X.shape))
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    C = np.array([np.conj(X[i]) * X[j] for i, j in pairs])
    D = np.array([(pos[j] - pos[i]) * fs for i, j in pairs])
    got = K.beam_refine(C, D, slowness * 1.001, nfft)
    grid = np.linspace(slowness * 0.99, slowness * 1.01, 2001)
    F = [sum(_R_slow(C[p], s * D[p], nfft) for p in range(len(pairs))) for s in grid]
    assert got == pytest.approx(grid[int(np.argmax(F))], rel=2e-5)


def test_window_argmax_matches_brute_force():
    c = RNG.normal(size=100)
    lo, hi = 3, 20
    lags = [k for k in range(-49, 50) if lo <= abs(k) <= hi]
    ref = max(lags, key=lambda k: c[k % 100])
    assert K.window_argmax(c, lo, hi)[0] == ref


def test_cutoff_table_2_1():
    for v, fc in zip(K.TAB21_SPEED_MPS, K.TAB21_CUTOFF_HZ):
        assert K.cutoff_for_speed(v) == fc
    assert K.cutoff_for_speed(15.0) == 40.0
    assert K.cutoff_for_speed(0.5) == 27.0
    assert K.cutoff_for_speed(100.0) == 125.0


def test_noise_power_gain_matches_empirical():
    rng = np.random.default_rng(7)
    nfft, fs = 4096, 1000.0
    w = K.lowpass_weight(nfft, fs, 45.0, 4)
    x = rng.normal(size=(200, nfft))
    y = sfft.irfft(sfft.rfft(x, axis=-1) * w, nfft, axis=-1)
    assert y.var() == pytest.approx(K.noise_power_gain(w, nfft), rel=0.03)


def test_robust_noise_sigma_white_noise_with_pulses():
    rng = np.random.default_rng(8)
    t = np.arange(20000) / 1000.0
    pulses = 50 * np.exp(-(((t[:, None] - np.array([3.0, 9.0, 14.0])) / 0.05) ** 2)).sum(axis=1)
    x = pulses + rng.normal(0, 2.0, t.size)
    assert K.robust_noise_sigma(x) == pytest.approx(2.0, rel=0.05)


def test_remove_baseline_uses_record_edges():
    x = np.full((1, 1000), 5.0)
    x[0, 100:900] += 100.0  # a long train loading most of the record
    assert np.median(K.remove_baseline(x)[0, :40]) == 0.0


# ------------------------------------------------------------------ tda_core on synthetic signals
@pytest.mark.parametrize("speed", [2.0, 10.0, 33.3, 45.0, 70.0, 80.0])
@pytest.mark.parametrize("fs", [500.0, 1000.0])
def test_noise_free_speed_fourier_exact(speed, fs):
    x, fs_, pos = _arrays(synthetic_passage(speed=speed, sleepers=(64, 65), fs=fs))
    r = K.tda_core(x, fs, pos, K.TDAParams(interpolation="fourier"))
    assert r.speed_mps == pytest.approx(speed, rel=2e-5)
    assert r.direction == 1 and r.axle_count == 4


def test_thesis_quantisation_error_at_70_mps_reproduced_and_removed():
    x, fs, pos = _arrays(synthetic_passage(speed=70.0, sleepers=(64, 65), fs=1000.0))
    thesis = K.tda_core(x, fs, pos, K.TDAParams(interpolation="integer", combine="mean"))
    assert abs(thesis.speed_mps - 70) / 70 == pytest.approx(0.0476, abs=5e-4)  # 0.6 m / 9 ms
    para = K.tda_core(x, fs, pos, K.TDAParams(interpolation="parabolic"))
    four = K.tda_core(x, fs, pos, K.TDAParams(interpolation="fourier"))
    assert abs(four.speed_mps - 70) < abs(para.speed_mps - 70) < abs(thesis.speed_mps - 70)
    assert abs(four.speed_mps - 70) / 70 < 1e-6


@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize("sleepers", [(64, 65), (62, 65, 68), (56, 60, 64, 68, 72)])
def test_noisy_speed_direction_and_axles(direction, sleepers):
    errs = []
    for seed in range(4):
        p = synthetic_passage(speed=25.0, sleepers=sleepers, snr_db=4, seed=seed,
                              direction=direction)
        r = TDA().run(p, {})
        assert r.summary["direction"] == direction
        assert r.summary["axle_count"] == 4
        errs.append(abs(r.summary["speed_mps"] - 25.0) / 25.0)
    assert np.mean(errs) < 0.02


def test_pair_delays_sign_and_all_pairs():
    p = synthetic_passage(speed=20.0, sleepers=(60, 64, 68))
    r = TDA().run(p, {})
    e = r.estimates
    assert e["pairs"] == [["s60l", "s64l"], ["s60l", "s68l"], ["s64l", "s68l"]]
    np.testing.assert_allclose(e["pair_delays_s"], e["pair_distance_m"] / 20.0, rtol=1e-5)
    np.testing.assert_allclose(e["pair_speeds_mps"], 20.0, rtol=1e-5)
    # the truth: first sleeper's crossing times
    np.testing.assert_allclose(e["axle_times_s"], p.truth["axle_times_s"]["s60l"], atol=2e-3)


def test_noise_only_records_report_nothing():
    rng = np.random.default_rng(99)
    bad = 0
    for trial in range(60):
        n_pos = 2 + trial % 4
        n = int(rng.integers(600, 6000))
        x = rng.normal(size=(n_pos, n)) * 1e4
        r = K.tda_core(x, 1000.0, 0.6 * np.arange(n_pos) * (1 + trial % 3))
        bad += r.axle_count + (r.speed_mps is not None) + r.present
    assert bad == 0


def test_noise_only_passage_plugin_summary():
    p = synthetic_passage(speed=20.0, sleepers=(64, 66), snr_db=4, seed=5)
    rng = np.random.default_rng(1)
    for s in p.signals:
        s.samples = rng.normal(0, 1e3, s.samples.size)
    r = TDA().run(p, {})
    assert r.summary["speed_mps"] is None and r.summary["direction"] is None
    assert r.summary["axle_count"] == 0
    assert r.estimates["speed_mps"].size == 0 and r.estimates["train_present"] is False


def test_zero_signal_reports_nothing():
    x = np.zeros((2, 1000))
    r = K.tda_core(x, 1000.0, np.array([0.0, 0.6]))
    assert not r.present and r.axle_count == 0


def _composite():
    loco = [0, 2.15, 5.25, 7.40, 10.50, 12.65]
    axles = np.array(loco + [17.65, 26.65] + [31.65 + a for a in (0, 1.8, 15.8, 17.6)])
    g = 9.81 / 2
    loads = np.array([[17.7e3 * g] * 2] * 6 + [[8.0e3 * g] * 2] * 2 + [[7.8e3 * g] * 2] * 4)
    return axles, loads


@pytest.mark.parametrize("snr", [None, 4])
def test_composite_train_12_axles_strain_gauges(snr):
    axles, loads = _composite()
    v = 15.4 / 3.6
    p = synthetic_passage(speed=v, sleepers=(64, 72), fs=2500.0, axles=axles, wheel_load=loads,
                          snr_db=snr, seed=2, kind="strain_gauge")
    r = TDA().run(p, {})
    assert r.summary["axle_count"] == 12
    assert abs(r.summary["speed_mps"] - v) / v < 2e-3


def test_thesis_count_on_manchester_wagon():
    p = synthetic_passage(speed=30.0, sleepers=(64, 66), snr_db=8, seed=3)
    r = TDA(count_method="thesis").run(p, {})
    assert r.summary["axle_count"] == 4
    # positive-lag peaks at the axle distances 2.56, 16.44, 19.0, 21.56 m
    np.testing.assert_allclose(r.estimates["peaks/lag_s"] * 30.0, [2.56, 16.44, 19.0, 21.56],
                               atol=0.1)


def _flip(p: Passage, kind: str, scale: float, rails=("left", "right")) -> Passage:
    sensors, sigs = [], []
    for s in p.signals:
        if s.sensor.rail not in rails:
            continue
        unit = {"load_cell": "N", "strain_gauge": "strain", "fbg": "nm"}[kind]
        sen = dataclasses.replace(s.sensor, kind=kind, unit=unit)
        sensors.append(sen)
        sigs.append(Signal(sensor=sen, fs=s.fs, t0_ns=s.t0_ns, samples=s.samples * scale))
    return Passage(station=Station(name="t", sensors=tuple(sensors)), signals=sigs)


@pytest.mark.parametrize("kind,scale", [("strain_gauge", -1e-9), ("fbg", 2e-14)])
def test_other_kinds_negative_polarity_one_rail(kind, scale):
    p = synthetic_passage(speed=35.0, sleepers=(62, 65, 68), fs=500.0, snr_db=4, seed=4)
    q = _flip(p, kind, scale, rails=("right",))
    r = TDA().run(q, {})
    assert r.estimates["kind"] == kind
    assert r.summary["axle_count"] == 4 and r.summary["direction"] == 1
    assert abs(r.summary["speed_mps"] - 35.0) / 35.0 < 0.02


def test_single_position_counts_axles_without_speed():
    p = synthetic_passage(speed=20.0, sleepers=(64,), snr_db=8, seed=1)
    r = TDA().run(p, {})
    assert r.summary["speed_mps"] is None and r.summary["axle_count"] == 4


def test_curves_are_short_and_named():
    p = synthetic_passage(speed=2.0, sleepers=(56, 60, 64), snr_db=8, seed=0)  # 21 s record
    r = TDA().run(p, {})
    e = r.estimates
    assert len(e["autocorr/lag_s"]) <= 2000 and len(e["autocorr/value"]) == len(e["autocorr/lag_s"])
    for a, b in e["pairs"]:
        lag, val = e[f"xcorr/{a}-{b}/lag_s"], e[f"xcorr/{a}-{b}/value"]
        assert len(lag) <= 2000 and len(val) == len(lag) and np.max(val) <= 1.0 + 1e-9


def test_summary_matches_report_schema():
    jsonschema = pytest.importorskip("jsonschema")
    from railrec.report import report_schema  # the core schema + the analyzers' fragments
    schema = report_schema()
    sub = schema["properties"]["tda"]
    for p in (synthetic_passage(speed=20.0, snr_db=8, seed=1),):
        jsonschema.validate(TDA().run(p, {}).summary, sub)
    q = synthetic_passage(speed=20.0)
    for s in q.signals:
        s.samples = np.random.default_rng(0).normal(size=s.samples.size)
    jsonschema.validate(TDA().run(q, {}).summary, sub)


# ------------------------------------------------------------------ plugin / framework
def test_config_validation_messages():
    with pytest.raises(ValueError, match="interpolation='cubic' must be one of"):
        TDAConfig(interpolation="cubic")
    with pytest.raises(ValueError, match="v_max_mps=0.4 must exceed"):
        TDAConfig(v_max_mps=0.4)
    with pytest.raises(ValueError, match="axle_peak_test='area' must be one of"):
        TDAConfig(axle_peak_test="area")


def test_framework_registry_and_settings():
    analysis = pytest.importorskip("railrec.analysis")
    from railrec.errors import ConfigError
    cls = analysis.get_analyzer_class("tda")
    assert cls is TDA
    a = cls.from_settings({"interpolation": "integer", "axle_sigma": "5"})
    assert a.config.interpolation == "integer" and a.config.axle_sigma == 5.0
    with pytest.raises(ConfigError, match="tda.interpolation"):
        cls.from_settings({"interpolation": "cubic"})
    p = synthetic_passage(speed=20.0, snr_db=8, seed=1)
    res = analysis.analyze(p, ["tda"])
    assert res["tda"].summary["axle_count"] == 4
    assert p.estimates["tda"]["summary"]["direction"] == 1


def test_different_sampling_rates_are_an_error():
    from railrec.errors import AnalyzerError
    p = synthetic_passage(speed=20.0)
    p.signals[1] = Signal(sensor=p.signals[1].sensor, fs=500.0, t0_ns=p.signals[1].t0_ns,
                          samples=p.signals[1].samples[::2])
    with pytest.raises(AnalyzerError, match="different sampling rates"):
        TDA().run(p, {})


def test_adaptive_cutoff_is_tab21_capped():
    assert K.adaptive_cutoff(2.0) == 3.0
    assert K.adaptive_cutoff(80.0) == 105.0
    assert K.adaptive_cutoff(50.0) == 75.0
    for mode, fc in (("tab2.1", 27.0), ("adaptive", 3.0)):
        x, fs, pos = _arrays(synthetic_passage(speed=2.0, sleepers=(64, 66), snr_db=8, seed=0))
        r = K.tda_core(x, fs, pos, K.TDAParams(cutoff_mode=mode))
        assert r.cutoff_hz == pytest.approx(fc, rel=0.02)


# ------------------------------------------------------------------ on the real simulator
def _simulate(**kw):
    sim = pytest.importorskip("railrec.simulate")
    try:
        return sim.simulate(**kw)
    except ImportError as err:  # simulator still incomplete
        pytest.skip(f"simulator unavailable: {err}")


@pytest.mark.parametrize("kind", ["load_cell", "strain_gauge", "fbg"])
def test_simulated_passage_each_kind(kind):
    p = _simulate(vehicle="manchester", carbody_mass_t=30, speed_mps=40, layout="L7", snr_db=4,
                  seed=1, fs=1000, kind=kind, direction=-1)
    r = TDA().run(p, {})
    assert r.summary["axle_count"] == 4 and r.summary["direction"] == -1
    assert abs(r.summary["speed_mps"] - 40) / 40 < 0.01
    # crossing times at the reference position (smallest x) match the truth
    ref = r.estimates["reference"]
    truth = np.sort(p.truth["axle_times_s"][ref])
    np.testing.assert_allclose(np.sort(r.estimates["axle_times_s"]), truth, atol=3e-3)


@pytest.mark.slow
def test_simulated_chapter4_train():
    v = 15.4 / 3.6
    p = _simulate(train="chapter4", speed_mps=v, layout=[30.0, 34.8], fs=2500,
                  kind="strain_gauge", snr_db=8, seed=3)
    r = TDA().run(p, {})
    assert r.summary["axle_count"] == 12
    assert abs(r.summary["speed_mps"] - v) / v < 2e-3


# ------------------------------------------------------------------ reduced-rate correlations
@pytest.mark.parametrize("nfft,n_bins,fs,rate", [
    (4000, 100, 1000.0, 0.0), (4000, 100, 1000.0, 300.0), (4000, 1990, 1000.0, 0.0),
    (1000, 600, 500.0, 0.0)])
def test_reduced_length_holds_the_bins(nfft, n_bins, fs, rate):
    m = K.reduced_length(nfft, n_bins, fs, rate)
    assert m <= nfft
    assert m == nfft or (m // 2 >= n_bins and m * fs / nfft >= rate - 1e-9)


def test_truncated_inverse_fft_is_the_band_limited_correlation_at_the_reduced_rate():
    rng = np.random.default_rng(11)
    nfft = 3000
    kb = 120
    C = (rng.normal(size=kb) + 1j * rng.normal(size=kb))
    C[0] = C[0].real
    m = K.reduced_length(nfft, kb, 1000.0)
    c = sfft.irfft(C, m) * (m / nfft)
    r = nfft / m
    for j in (0, 1, 7, m // 3, m - 5):
        assert c[j] == pytest.approx(_R_slow(C, j * r, nfft) / nfft, abs=1e-12)
    taus = np.array([0.0, 3.3, -17.25])
    np.testing.assert_allclose(K.bandlimited_value(np.broadcast_to(C, (3, kb)), taus, nfft),
                               [_R_slow(C, t, nfft) / nfft for t in taus], atol=1e-12)


@pytest.mark.parametrize("shift", [37.3, -80.61])
def test_fourier_refine_from_a_coarse_start_with_wide_basin(shift):
    a, b, nfft = _bandlimited_pair(shift)
    C = np.conj(sfft.rfft(a, nfft)) * sfft.rfft(b, nfft)
    start = shift + 2.6  # as from a peak on a grid 8 samples wide
    assert K.fourier_refine(C, start, nfft) == start          # default basin: +-1 sample
    got = K.fourier_refine(C, start, nfft, iters=8, max_shift=8.0)
    assert got == pytest.approx(shift, abs=1e-6)


@pytest.mark.parametrize("speed,snr", [(2.0, 4), (2.0, None), (7.0, 8), (45.0, 4)])
def test_decimated_delays_equal_full_rate_band_limited_peaks(speed, snr):
    """Slow reference: full-rate correlation, integer peak, fine grid of the exact interpolant."""
    x, fs, pos = _arrays(synthetic_passage(speed=speed, sleepers=(60, 64, 66), snr_db=snr,
                                           seed=5))
    res = K.tda_core(x, fs, pos, K.TDAParams(combine="lsq"))
    xb = K.remove_baseline(x)
    n = xb.shape[1]
    nfft = sfft.next_fast_len(2 * n, real=True)
    X = sfft.rfft(xb, nfft, axis=-1)
    w = K.lowpass_weight(nfft, fs, res.cutoff_hz, 4)
    kb = int(min(w.size, np.ceil(K.BAND_LIMIT * res.cutoff_hz * nfft / fs) + 1))
    for (i, j), d, got in zip(res.pairs, res.pair_distance_m, res.pair_delay_s):
        C = (np.conj(X[i]) * X[j] * w * w)[:kb]
        c = sfft.irfft(C, nfft)
        lo, hi = max(1, int(np.floor(d / 120.0 * fs))), int(np.ceil(d / 0.5 * fs))
        k0 = K.window_argmax(c, lo, min(hi, n - 1))[0]
        grid = np.linspace(k0 - 1, k0 + 1, 2001)
        vals = K.bandlimited_value(np.broadcast_to(C, (grid.size, kb)), grid, nfft)
        assert got * fs == pytest.approx(grid[int(np.argmax(vals))], abs=2e-3)
    assert res.axle_count == 4


def test_low_speed_axle_times_and_curves_at_reduced_rate():
    p = synthetic_passage(speed=2.0, sleepers=(62, 65, 68), snr_db=8, seed=2)
    r = TDA().run(p, {})
    e = r.estimates
    truth = np.sort(p.truth["axle_times_s"][e["reference"]])
    np.testing.assert_allclose(np.sort(e["axle_times_s"]), truth, atol=5e-3)
    lag = e["autocorr/lag_s"]
    assert lag[0] == 0 and np.all(np.diff(lag) > 0) and lag[-1] <= len(p.signals[0].samples) / 1e3
    a, b = e["pairs"][0]
    xl = e[f"xcorr/{a}-{b}/lag_s"]
    assert xl[0] == pytest.approx(-xl[-1]) and np.max(e[f"xcorr/{a}-{b}/value"]) <= 1 + 1e-9


def test_fourier_refine_many_matches_scalar_refine():
    rng = np.random.default_rng(21)
    Cs, starts, refs = [], [], []
    for s, shift in enumerate((3.0, -12.3, 40.7, 0.37, 15.2)):
        a, b, nfft = _bandlimited_pair(shift, seed=s)
        C = (np.conj(sfft.rfft(a, nfft)) * sfft.rfft(b, nfft))[:200]
        t0 = shift + rng.uniform(-3, 3) if s != 4 else shift + 30.0  # last: outside the basin
        Cs.append(C)
        starts.append(t0)
        refs.append(K.fourier_refine(C, t0, nfft, iters=8, max_shift=4.0))
    tau, val = K.fourier_refine_many(np.array(Cs), np.array(starts), nfft, iters=8, max_shift=4.0)
    np.testing.assert_allclose(tau, refs, atol=1e-9)
    assert tau[-1] == starts[-1]
    np.testing.assert_allclose(val, [_R_slow(C, t, nfft) / nfft for C, t in zip(Cs, tau)],
                               atol=1e-12)
