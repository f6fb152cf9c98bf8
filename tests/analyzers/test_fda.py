"""Tests of the FDA analyzer: fast kernels against slow references, then end to end."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from railrec.analyzers import fda_kernels as K
from railrec.analyzers.fda import FDA, FDAConfig
from railrec.errors import AnalyzerError
from railrec.passage import Passage, Signal
from tests.synthetic import synthetic_passage

CH4_AXLES = np.array([0.0, 2.15, 5.25, 7.40, 10.50, 12.65,      # locomotive b-b-b
                      18.35, 27.35,                              # wagon, 2 axles 9.0 m apart
                      32.55, 34.35, 48.35, 50.15])               # wagon, 4 axles (0, 1.8, 15.8, 17.6)


# ----------------------------------------------------------------------------- kernels
@pytest.mark.parametrize("kind,L,overlap,fmax", [("taylor", 43, 0.4, None), ("taylor", 13, 0.4, 100.0),
                                                 ("bartlett", 44, 0.9, None), ("bartlett", 120, 0.9, 50.0)])
def test_max_psd_matches_shorttimefft(kind, L, overlap, fmax):
    rng = np.random.default_rng(1)
    X = rng.normal(size=(3, 997))
    st = K.make_stft(kind, L, overlap, 1000.0)
    fast = K.max_psd_db(st, X, fmax)
    S = st.spectrogram(X, p0=0, p1=-(-997 // st.hop), axis=-1)  # reference: scipy, slice by slice
    if fmax is not None:
        S = S[:, st.f <= fmax, :]
    np.testing.assert_allclose(fast, 10 * np.log10(S.max(axis=1)), atol=1e-9)


@pytest.mark.parametrize("kind,L,overlap", [("bartlett", 12, 0.9), ("bartlett", 43, 0.9),
                                             ("taylor", 20, 0.7)])
def test_max_psd_at_slices_matches_full_curve(kind, L, overlap):
    rng = np.random.default_rng(2)
    X = rng.normal(size=(3, 501))
    st = K.make_stft(kind, L, overlap, 1000.0)
    full = K.max_psd_db(st, X)
    rows = rng.integers(0, 3, size=(7, 5))
    sl = rng.integers(0, full.shape[1], size=(7, 5))
    sl[0, :2] = [0, full.shape[1] - 1]                 # both ends (zero padding)
    np.testing.assert_allclose(K.max_psd_db_at(st, X, rows, sl), full[rows, sl], rtol=0,
                               atol=1e-9)


def test_taylor_window_side_lobes():
    st = K.make_stft("taylor", 64, 0.4, 1000.0, taylor_sll_db=50.0)
    W = np.abs(np.fft.rfft(st.win, 64 * 64))
    W_db = 20 * np.log10(W / W.max() + 1e-300)
    first_null = np.argmax(np.diff(W_db) > 0)  # end of the main lobe
    assert W_db[first_null:].max() <= -49.5
    assert st.hop == round(64 * 0.6)


def test_window_samples_table_and_fs_scaling():
    for v, n in K.TAB_2_4:
        assert K.window_samples(v, 1000.0) == n
        assert K.window_samples(v, 2500.0) == round(n * 2.5)
    assert K.window_samples(15.0, 1000.0) == round((83 + 43) / 2)
    assert K.window_samples(200.0, 1000.0) == 13 and K.window_samples(0.5, 1000.0) == 120


def test_moving_average_matches_loop():
    c = np.random.default_rng(2).normal(size=(2, 50))
    for k in (1, 3, 5):
        ref = np.array([[row[max(i - k // 2, 0): i + k // 2 + 1].mean() for i in range(50)] for row in c])
        np.testing.assert_allclose(K.moving_average(c, k), ref)


def test_runs_above_matches_loop():
    c = np.random.default_rng(3).normal(size=200)
    ref, cur = [], None
    for i, v in enumerate(c):
        if v > 0.5 and cur is None:
            cur = i
        if v <= 0.5 and cur is not None:
            ref.append((cur, i))
            cur = None
    if cur is not None:
        ref.append((cur, len(c)))
    a, b = K.runs_above(c, 0.5)
    assert list(zip(a.tolist(), b.tolist())) == ref


def _slow_prominences(c):
    """Reference: for each strict local maximum, height above the higher of the two side minima
    reached before a higher point (or the edge)."""
    out = {}
    for i in range(len(c)):
        left = c[i - 1] if i > 0 else -np.inf
        right = c[i + 1] if i < len(c) - 1 else -np.inf
        if not (c[i] > left and c[i] >= right):
            continue
        lmin = c[i]
        j = i - 1
        while j >= 0 and c[j] <= c[i]:
            lmin = min(lmin, c[j])
            j -= 1
        lmin = -np.inf if j < 0 else lmin
        rmin = c[i]
        j = i + 1
        while j < len(c) and c[j] <= c[i]:
            rmin = min(rmin, c[j])
            j += 1
        rmin = -np.inf if j == len(c) else rmin
        out[i] = c[i] - max(lmin, rmin)
    return out


def test_detect_peaks_matches_slow_prominence():
    rng = np.random.default_rng(4)
    c = np.convolve(rng.normal(size=300), np.ones(5) / 5, "same") * 10
    thr, prom = 0.0, 3.0
    peaks, st, sp = K.detect_peaks(c, thr, prom)
    ref = sorted(i for i, p in _slow_prominences(c).items() if p >= prom and c[i] > thr)
    assert peaks.tolist() == ref
    assert np.all(st <= peaks) and np.all(peaks < sp) and np.all(sp[:-1] <= st[1:])
    # thesis rule: one peak per run
    peaks_t, st_t, sp_t = K.detect_peaks(c, thr, None)
    a, b = K.runs_above(c, thr)
    assert len(peaks_t) == len(a) and np.all((peaks_t >= a) & (peaks_t < b))


def test_triangle_filter_matches_convolution():
    x = np.random.default_rng(5).normal(size=(2, 101))
    for m in (1, 2, 5, 8):
        ker = np.convolve(np.ones(m), np.ones(m)) / m**2
        ref = np.array([np.convolve(r, ker, "same") for r in x])
        np.testing.assert_allclose(K.triangle_filter(x, m), ref, atol=1e-12)


def test_parabola_vertex_matches_polyfit():
    rng = np.random.default_rng(6)
    Y = rng.normal(size=(5, 40))
    i0 = np.array([10, 20, 5, 30, 15])
    for h in (1, 2, 4):
        fast = K.parabola_vertex(Y, i0, h)
        for r in range(5):
            u = np.arange(-h, h + 1)
            c2, c1, _ = np.polyfit(u, Y[r, i0[r] + u], 2)
            ref = i0[r] + np.clip(-c1 / (2 * c2), -h, h) if c2 < 0 else i0[r]
            assert fast[r] == pytest.approx(ref, abs=1e-9)
    # exact on a sampled parabola
    t = np.arange(30.0)
    assert K.parabola_vertex(-(t - 12.3) ** 2, np.array([12]), 3)[0] == pytest.approx(12.3)


def test_xcorr_lag_matches_direct():
    rng = np.random.default_rng(7)
    a = rng.normal(size=400)
    b = np.roll(a, 37) + 0.1 * rng.normal(size=400)
    lag, peak = K.xcorr_lag(a, b, 5, 100)
    direct = {k: float(np.sum(a[max(0, -k): 400 - max(0, k)] * b[max(0, k): 400 - max(0, -k)]))
              for k in range(-100, 101) if abs(k) >= 5}
    kbest = max(direct, key=direct.get)
    assert round(lag) == kbest == 37
    assert peak >= direct[kbest] - 1e-6
    lag2, _ = K.xcorr_lag(b, a, 5, 100)
    assert round(lag2) == -37


def test_align_mean_db_matches_loop():
    rng = np.random.default_rng(8)
    C = rng.normal(size=(3, 50))
    d = np.array([0.0, 0.013, -0.021])
    fast = K.align_mean_db(C, 0.01, d)
    t = np.arange(50) * 0.01
    for i in (0, 7, 25, 49):
        vals = [np.interp(t[i] + d[j], t, 10 ** (C[j] / 10)) for j in range(3)]
        assert fast[i] == pytest.approx(10 * np.log10(np.mean(vals)))


def test_fit_constant_speed_and_acceleration_exact():
    x = np.array([0.0, 1.2, 3.6])
    d = np.array([0.0, 2.56, 19.0, 21.56])
    v = 25.0
    T = (d[:, None] + x[None, :] + 10) / v
    p, tau, rms = K.fit_constant_speed(T, x)
    assert p == pytest.approx(1 / v) and rms < 1e-12
    np.testing.assert_allclose(np.diff(tau) * v, np.diff(d))
    # braking: s(t) = v0 t + a t^2/2 reaches dist at t = (-v0 + sqrt(v0^2 + 2 a dist)) / a
    v0, a = 30.0, -1.5
    dist = d[:, None] + x[None, :] + 10
    T = (-v0 + np.sqrt(v0**2 + 2 * a * dist)) / a
    v0f, af, se, dfit, _ = K.fit_accelerating(T, x, +1)
    assert v0f == pytest.approx(v0) and af == pytest.approx(a)
    np.testing.assert_allclose(dfit, d, atol=1e-9)
    # reversed direction
    T2 = (-v0 + np.sqrt(v0**2 + 2 * a * (d[:, None] - x[None, :] + 10))) / a
    v0f, af, _, dfit, _ = K.fit_accelerating(T2, x, -1)
    assert af == pytest.approx(a) and np.allclose(dfit, d)


def _brute_force_vehicles(s, bogie_max, pen):
    starts = [0] + [i + 1 for i in range(len(s)) if not s[i] <= bogie_max]
    counts = [b - a for a, b in zip(starts, starts[1:] + [len(s) + 1])]
    gaps = [s[st - 1] for st in starts[1:]]
    nu = len(starts)
    best, best_part = -np.inf, None
    for cuts in itertools.product([0, 1], repeat=nu - 1):  # 1 = vehicle boundary after unit k
        vehicles, cur = [], [0]
        for k, c in enumerate(cuts):
            if c:
                vehicles.append(cur)
                cur = [k + 1]
            else:
                cur.append(k + 1)
        vehicles.append(cur)
        if any(len(v) > 2 for v in vehicles):
            continue
        score = sum(gaps[k] * (-1 if c else 1) for k, c in enumerate(cuts))
        score -= sum(pen[counts[v[0]] - 1] if counts[v[0]] <= 3 else 0 for v in vehicles if len(v) == 1)
        if score > best:
            best = score
            best_part = [(starts[v[0]], sum(counts[u] for u in v)) for v in vehicles]
    return best_part


def test_group_vehicles_known_trains_and_brute_force():
    assert K.group_vehicles(np.diff([0, 2.56, 19.0, 21.56])) == [(0, 4)]
    assert K.group_vehicles(np.diff(CH4_AXLES)) == [(0, 6), (6, 2), (8, 4)]
    two = np.concatenate([[0, 2.56, 19.0, 21.56], 21.56 + 5.0 + np.array([0, 2.56, 19.0, 21.56])])
    assert K.group_vehicles(np.diff(two)) == [(0, 4), (4, 4)]
    rng = np.random.default_rng(9)
    pen = (40.0, 20.0, 10.0)
    for _ in range(200):
        s = rng.choice([1.8, 2.5, 4.0, 6.0, 9.0, 15.0], size=rng.integers(1, 9))
        assert K.group_vehicles(s, 3.5, pen) == _brute_force_vehicles(list(s), 3.5, pen)


# ----------------------------------------------------------------------------- analyzer
def _err_pct(est, true):
    return abs(est - true) / true * 100


@pytest.mark.parametrize("speed", [2.0, 20.0, 80.0])
def test_clean_manchester_all_estimates(speed):
    # synthetic quasi-static BOEF signals are not the station's track model (the simulator's
    # dynamic response lags by ~1.2 ms): test the peak-based times here, the model-based ones
    # on simulator passages below
    p = synthetic_passage(speed=speed, sleepers=(62, 65, 68))
    r = FDA(crossing_model="never").run(p, {})
    s = r.summary
    assert s["axle_count"] == 4 and s["direction"] == 1
    assert _err_pct(s["speed_mps"], speed) < 0.05
    for sid, tt in p.truth["axle_times_s"].items():
        assert np.max(np.abs(np.array(s["axle_times_s"][sid]) - tt)) < max(0.5e-3, 0.02 / speed)
        assert r.estimates[f"axle_times_s/{sid}"].dtype == np.float64
    np.testing.assert_allclose(s["axle_spacing_m"], np.diff(p.truth["axle_positions_m"]), atol=0.03)
    assert s["vehicles"] == [{"first_axle": 1, "axle_count": 4}]
    assert s["acceleration_mps2"] == 0.0
    assert set(s) >= {"speed_mps", "direction", "axle_count", "axle_times_s", "axle_speeds_mps",
                      "axle_spacing_m", "vehicles"}
    est = r.estimates
    for sid in p.station.ids:
        assert est[f"max_psd_db/{sid}"].shape == est[f"max_psd_t_s/{sid}"].shape
    assert est["threshold_db"] <= -1.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_sample_names_the_signal(bad):
    p = synthetic_passage(speed=20.0, sleepers=(64, 65), snr_db=8, seed=0)
    k = len(p.signals) - 1
    x = p.signals[k].samples.copy()
    x[len(x) // 2] = bad
    sigs = list(p.signals)
    sigs[k] = Signal(sigs[k].sensor, sigs[k].fs, sigs[k].t0_ns, x)
    with pytest.raises(AnalyzerError, match=repr(sigs[k].sensor.id)):
        FDA().run(Passage(p.station, sigs, truth=p.truth), {})


def test_direction_minus_one():
    p = synthetic_passage(speed=30.0, sleepers=(60, 64, 68), direction=-1, snr_db=8, seed=3)
    s = FDA().run(p, {}).summary
    assert s["direction"] == -1 and s["axle_count"] == 4
    assert _err_pct(s["speed_mps"], 30.0) < 1.0
    # axle 1 crosses the highest x first
    assert s["axle_times_s"]["s68l"][0] < s["axle_times_s"]["s60l"][0]


@pytest.mark.parametrize("speed", [2.0, 10.0, 40.0, 70.0, 80.0])
def test_noisy_counts_snr4(speed):
    fda = FDA()
    for seed in range(8):
        p = synthetic_passage(speed=speed, sleepers=(62, 65, 68), snr_db=4, seed=seed)
        s = fda.run(p, {}).summary
        assert s["axle_count"] == 4, (speed, seed)
        assert _err_pct(s["speed_mps"], speed) < 3.0


def test_no_train_reports_nothing():
    fda = FDA()
    rng = np.random.default_rng(11)
    base = synthetic_passage(speed=20.0, sleepers=(64, 66))
    for k in range(30):
        sigs = [Signal(s.sensor, s.fs, s.t0_ns, rng.normal(size=len(s.samples)) * 1e3)
                for s in base.signals]
        r = fda.run(Passage(base.station, sigs), {})
        assert r.summary["axle_count"] == 0 and r.summary["speed_mps"] is None, k
        assert r.summary["vehicles"] == [] and r.summary["direction"] is None
        assert all(len(v) == 0 for v in r.summary["axle_times_s"].values())
    flat = [Signal(s.sensor, s.fs, s.t0_ns, np.zeros(len(s.samples))) for s in base.signals]
    assert fda.run(Passage(base.station, flat), {}).summary["axle_count"] == 0


def _as_kind(p, kind, unit, scale):
    """The same passage with sensors of another kind (samples scaled to a plausible SI size)."""
    from railrec.station import Sensor, Station

    sens = [Sensor(id=s.id, kind=kind, position_m=s.sensor.position_m, rail=s.sensor.rail, unit=unit)
            for s in p.signals]
    sigs = [Signal(se, s.fs, s.t0_ns, s.samples * scale) for se, s in zip(sens, p.signals)]
    return Passage(Station(name="x", sensors=tuple(sens)), sigs, truth=p.truth)


@pytest.mark.parametrize("kind,unit", [("strain_gauge", "ustrain"), ("fbg", "pm")])
def test_chapter4_train_strain(kind, unit):
    v = 15.4 / 3.6
    p = synthetic_passage(speed=v, sleepers=(64, 72), fs=2500.0, axles=CH4_AXLES,
                          wheel_load=(40e3, 40e3), snr_db=20, seed=1)
    # strain-like: a negative offset and sign (gauge on the rail head) must not matter
    p = _as_kind(p, kind, unit, -1e-9)
    s = FDA().run(p, {}).summary
    assert s["axle_count"] == 12
    assert _err_pct(s["speed_mps"], v) <= 0.2
    np.testing.assert_allclose(s["axle_spacing_m"], np.diff(CH4_AXLES), atol=0.05)
    assert [vh["axle_count"] for vh in s["vehicles"]] == [6, 2, 4]
    assert [vh["first_axle"] for vh in s["vehicles"]] == [1, 7, 9]


def test_one_rail_and_fs_500():
    p = synthetic_passage(speed=50.0, sleepers=(64, 67), fs=500.0, snr_db=8, seed=2)
    one = Passage(p.station, p.select(rail="right"))
    s = FDA().run(one, {}).summary
    assert s["axle_count"] == 4 and _err_pct(s["speed_mps"], 50.0) < 3.0
    assert set(s["axle_times_s"]) == {"s64r", "s67r"}


def test_single_position_counts_axles_without_speed():
    p = synthetic_passage(speed=20.0, sleepers=(64,), snr_db=8, seed=2)
    s = FDA().run(p, {}).summary
    assert s["axle_count"] == 4 and s["speed_mps"] is None and s["direction"] is None


def test_braking_train_acceleration():
    p = synthetic_passage(speed=30.0, sleepers=(56, 60, 64, 68, 72), acceleration=-2.0,
                          snr_db=8, seed=4)
    s = FDA().run(p, {}).summary
    assert s["axle_count"] == 4
    assert s["acceleration_mps2"] == pytest.approx(-2.0, rel=0.25)
    assert s["axle_speeds_mps"][0] > s["axle_speeds_mps"][-1]
    np.testing.assert_allclose(s["axle_spacing_m"], np.diff(p.truth["axle_positions_m"]), atol=0.1)


def test_thesis_variant_runs_on_clean_signal():
    p = synthetic_passage(speed=20.0, sleepers=(64, 66, 68))
    s = FDA(FDAConfig.thesis()).run(p, {}).summary
    assert s["speed_mps"] is None or s["axle_count"] in (2, 4)  # runs may merge bogie axles


def test_plans_are_cached_and_reused():
    fda = FDA()
    p = synthetic_passage(speed=20.0, sleepers=(64, 66))
    fda.run(p, {})
    plans = dict(fda._plans)
    fda.run(p, {})
    assert fda._plans.keys() == plans.keys()
    assert all(fda._plans[k] is plans[k] for k in plans)


@pytest.mark.parametrize("bad,match", [
    (dict(refine="cubic"), "refine='cubic'"),
    (dict(threshold_db=3.0), "threshold_db=3.0 must be < 0"),
    (dict(detect_overlap=1.0), "detect_overlap=1.0"),
    (dict(smooth_windows=2), "smooth_windows=2"),
    (dict(window_table=((10, 80), (5, 40))), "window_table"),
    (dict(min_speed_mps=100.0, max_speed_mps=50.0), "min_speed_mps=100.0"),
    (dict(decimate="always"), "decimate='always'"),
    (dict(decimate_min_window=2), "decimate_min_window=2"),
    (dict(amplitude_margin_db=-1.0), "amplitude_margin_db=-1.0"),
])
def test_config_validation(bad, match):
    with pytest.raises(AnalyzerError, match=match):
        FDAConfig(**bad)


def test_mixed_sampling_rates_is_an_error():
    p = synthetic_passage(speed=20.0, sleepers=(64, 66))
    sigs = list(p.signals)
    sigs[0] = Signal(sigs[0].sensor, 2000.0, sigs[0].t0_ns, sigs[0].samples)
    with pytest.raises(AnalyzerError, match="different sampling rates"):
        FDA().run(Passage(p.station, sigs), {})


# ----------------------------------------------------------------------------- decimation (v1.2)
def test_block_mean_matches_loop_and_keeps_white_noise_white():
    rng = np.random.default_rng(12)
    X = rng.normal(size=(3, 1003))
    for q in (1, 2, 7):
        ref = np.array([[row[k * q:(k + 1) * q].mean() for k in range(1003 // q)] for row in X])
        np.testing.assert_allclose(K.block_mean(X, q), ref, atol=1e-12)
    y = K.block_mean(rng.normal(size=200_000), 10)
    assert abs(y.var() * 10 - 1) < 0.03 and abs(np.corrcoef(y[:-1], y[1:])[0, 1]) < 0.02


def test_decimation_factor_rules():
    assert K.decimation_factor(1.0, 1000.0, 120) == 12      # window rule: 120 / 10
    assert K.decimation_factor(10.0, 1000.0, 400) == 5      # bandwidth rule: 1000 / (20 * 10)
    assert K.decimation_factor(0.0, 1000.0, 400) == 1       # unknown bandwidth (noise)
    assert K.decimation_factor(40.0, 1000.0, 13) == 1


def test_fit_accelerating_matches_full_lstsq():
    """Reference: one least-squares problem with a column per axle offset (v1.1 implementation)."""
    rng = np.random.default_rng(14)
    na, npos = 12, 4
    x = np.array([0.0, 2.4, 4.8, 9.6])
    d = np.concatenate([[0], np.cumsum(rng.uniform(1, 10, na - 1))])
    T = (x[None, :] + d[:, None]) / 20.0 + rng.normal(scale=1e-3, size=(na, npos))
    T[3, 1] = np.nan
    ii, jj = np.nonzero(np.isfinite(T))
    t = T[ii, jj]
    A = np.zeros((len(t), 3 + na - 1))
    A[:, 0], A[:, 1], A[:, 2] = 1.0, t, 0.5 * t * t
    A[np.flatnonzero(ii > 0), 3 + ii[ii > 0] - 1] = -1.0
    y = -x[jj]
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    rms = np.sqrt(((y - A @ coef) ** 2).sum() / (len(y) - A.shape[1]))
    a_se = np.sqrt(np.linalg.inv(A.T @ A)[2, 2]) * rms
    v0, a, se, dd, r = K.fit_accelerating(T, x, -1)
    np.testing.assert_allclose([v0, a, se, r], [coef[1], coef[2], a_se, rms], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(dd, np.concatenate([[0], coef[3:]]), atol=1e-9)


def test_local_triangle_peak_matches_whole_rows():
    rng = np.random.default_rng(13)
    t = np.arange(3000)
    X = np.stack([np.exp(-0.5 * ((t - c) / 60.0) ** 2) for c in (500, 1500, 2980)])
    X = X + rng.normal(scale=0.05, size=X.shape)
    rows = np.array([0, 1, 2, 0])
    i_c = np.array([510, 1490, 2990, 20])      # near the edges too
    m, h, w = 40, 30, 12
    F = K.triangle_filter(X, m)
    ref = []
    for r, c in zip(rows, i_c):
        lo, hi = max(c - w, 0), min(c + w + 1, X.shape[1])
        i0 = lo + int(np.argmax(F[r, lo:hi]))
        ref.append(K.parabola_vertex(F[r:r + 1], np.array([i0]), h)[0])
    np.testing.assert_allclose(K.local_triangle_peak(X, rows, i_c, m, h, w), ref, atol=1e-9)


@pytest.mark.parametrize("speed", [2.0, 10.0, 20.0])
def test_decimated_matches_full_rate(speed):
    """Decimation (block mean + time of block centres) changes crossing times by far less than
    the accuracy target."""
    p = synthetic_passage(speed=speed, sleepers=(62, 65, 68), snr_db=8, seed=5)
    fast, full = FDA(), FDA(decimate="never")
    a, b = fast.run(p, {}).summary, full.run(p, {}).summary
    assert fast._q > 1 and full._q == 1
    assert a["axle_count"] == b["axle_count"] == 4
    for sid in a["axle_times_s"]:
        np.testing.assert_allclose(a["axle_times_s"][sid], b["axle_times_s"][sid],
                                   atol=max(0.5e-3, 0.004 / speed))
    assert _err_pct(a["speed_mps"], b["speed_mps"]) < 0.1


def test_uplift_lobes_are_not_axles():
    """Issue 4: at 2-10 m/s the track uplift ~2 m beside a bogie reached -24 dB in the sign-blind
    max PSD and was counted as a fifth axle (seeds that failed in v1.1)."""
    sim = pytest.importorskip("railrec.simulate")
    fda = FDA()
    for v, layout, snr, seed in [(2, "L6", 8, 27), (2, "L6", 8, 35), (2, "L16", 4, 13),
                                 (10, "L1", 8, 93), (10, "L6", 8, 40)]:
        clean = sim.simulate(vehicle="manchester", carbody_mass_t=30, speed_mps=v, layout=layout,
                             fs=1000.0, seed=0)
        s = fda.run(sim.add_noise(clean, snr, seed), {}).summary
        assert s["axle_count"] == 4, (v, layout, snr, seed)
        assert _err_pct(s["speed_mps"], v) < 1.0


# ----------------------------------------------------------------------------- model-based resolution
def test_resolve_pulses_recovers_merged_synthetic_pulses():
    """Two pulses closer than the low-pass resolution plus a lone one: count and times recovered."""
    fs, w, fc = 200.0, 0.02, 8.0
    tg, g = K.pulse_template(w, fc, fs, 1.0)
    tt = np.arange(400) / fs
    true = np.array([0.60, 0.66, 1.30])
    y = sum(np.interp(tt - t, tg, g, left=0, right=0) for t in true)
    y = y + np.random.default_rng(7).normal(scale=1e-3, size=len(tt))
    tau, w_fit, fc_fit = K.resolve_pulses(y, tt, 0.025, 9.0, fs, 1e-6, 10, min_sep_s=0.03)
    assert len(tau) == 3
    np.testing.assert_allclose(tau, true, atol=1.5e-3)


def test_signal_bandwidth_ignores_white_noise():
    fs = 1000.0
    t = np.arange(4000) / fs
    x = np.exp(-0.5 * ((t - 2) / 0.05) ** 2)  # Gaussian pulse: 99 % of power below ~7.3 Hz
    rng = np.random.default_rng(3)
    clean = K.signal_bandwidth_hz(x, fs)
    noisy = K.signal_bandwidth_hz(x + rng.normal(scale=0.05, size=len(x)), fs)
    assert 4.0 < clean < 10.0 and abs(noisy - clean) < 2.0


@pytest.mark.slow
def test_lowpass_10hz_40mps_four_axles():
    """Issue 4 / thesis Tab. 6.2 worst cell: f_n = 10 Hz merges the bogie axles at 40 m/s."""
    sim = pytest.importorskip("railrec.simulate")
    for mass in (20, 50):
        p = sim.simulate("manchester", carbody_mass_t=mass, speed_mps=40, layout=[56, 58, 65],
                         fs=2000.0, lowpass_hz=10, seed=1)
        s = FDA().run(p).summary
        assert s["axle_count"] == 4
        for sid, tr in p.truth["axle_times_s"].items():
            np.testing.assert_allclose(s["axle_times_s"][sid], tr, atol=2e-3)


# ----------------------------------------------------------------------------- model-based crossing times (v1.3)
def _bump_table(xi: np.ndarray) -> np.ndarray:
    """A pad-force-like single-load template with an uplift tail (m -> 1)."""
    return np.exp(-np.abs(xi) / 0.8) * (np.cos(xi / 0.8) + np.sin(np.abs(xi) / 0.8)) \
        * (np.abs(xi) <= 4.0)


def test_interp_table_matches_np_interp():
    rng = np.random.default_rng(5)
    xi0, dxi = -4.0, 0.005
    grid = xi0 + dxi * np.arange(1601)
    G = np.stack([_bump_table(grid), rng.normal(size=1601)])
    dG = np.gradient(G, dxi, axis=-1)
    xi = rng.uniform(-5.0, 5.0, size=(2, 40, 3))
    A, D = K.interp_table(xi0, dxi, G, xi, dG)
    for r in range(2):
        ref = np.interp(xi[r], grid, G[r], left=0.0, right=0.0)
        ref_d = np.interp(xi[r], grid, dG[r], left=0.0, right=0.0)
        inside = (xi[r] >= grid[0]) & (xi[r] < grid[-1])
        np.testing.assert_allclose(A[r][inside], ref[inside], atol=1e-12)
        np.testing.assert_allclose(D[r][inside], ref_d[inside], atol=1e-9)
        assert np.all(A[r][~inside] == 0)
    np.testing.assert_allclose(K.interp_table(xi0, dxi, G, xi), A)


def _pulse_train(T, a, v, tt, c):
    return c + sum(ai * _bump_table(v * (tt - ti)) for ti, ai in zip(T, a))


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_fit_crossing_times_recovers_overlapping_pulses(noise, backend):
    from scipy.optimize import least_squares

    fs, v = 500.0, 20.0
    tt = np.arange(600) / fs
    true = np.array([[0.40, 0.45], [0.528, 0.578]])       # 2 axles 2.56 m apart, 2 positions
    amps = np.array([[1.0, 0.9], [1.1, 1.0]])
    rng = np.random.default_rng(7)
    Y = np.stack([_pulse_train(true[:, j], amps[:, j], v, tt, 0.1 * j) for j in range(2)])
    Y = Y + noise * rng.normal(size=Y.shape)
    xi0, dxi = -4.0, 0.005
    grid = xi0 + dxi * np.arange(1601)
    G = np.tile(_bump_table(grid), (2, 1))
    dG = np.gradient(G, dxi, axis=-1)
    T0 = true + 0.0015                                    # the damping lag the peak shows
    if backend == "numba":
        pytest.importorskip("numba")
    T, info = K.fit_crossing_times(Y, 0.0, 1 / fs, T0, np.full(2, v), xi0, dxi, G, dG, 4.0,
                                   iterations=20, tol_s=1e-9, backend=backend)
    assert np.all(info["rss"] <= info["rss0"])
    if noise == 0.0:
        np.testing.assert_allclose(T, true, atol=2e-6)
        np.testing.assert_allclose(info["amplitudes"], amps, rtol=1e-3)
    # reference: scipy least squares of the full model (times, amplitudes, offset) per position,
    # on the samples the kernel fits (the axles' windows ± the template half width)
    hw = 4.0 / v
    s0 = np.floor((T0.min(0) - hw) * fs).astype(int)
    nw = int(np.max(np.ceil((T0.max(0) + hw) * fs).astype(int) + 1 - s0))
    for j in range(2):
        sl = slice(s0[j], s0[j] + nw)

        def res(p):  # same tabulated template as the kernel: the identical objective
            xi = v * (tt[sl][None, :, None] - p[None, None, :2])
            return p[4] + K.interp_table(xi0, dxi, G[:1], xi)[0] @ p[2:4] - Y[j, sl]
        sol = least_squares(res, np.r_[T0[:, j], 1.0, 1.0, 0.0], xtol=1e-12, ftol=1e-12)
        # linear interpolation of the table makes the objective piecewise smooth (kinks where
        # samples sit on grid points) and the kernel stops at a step that no longer lowers it:
        # require a minimum within 0.5 % of scipy's and times within half a sample of it
        assert info["rss"][j] <= 2.0 * sol.cost * 1.005
        np.testing.assert_allclose(T[:, j], sol.x[:2], atol=0.5 / fs)


def _random_fit_problem(rng, n_rows, n_axles, noise):
    """Rows = (cluster, position) batches as FDA builds them: random times, speeds, amplitudes."""
    xi0, dxi = -4.0, 0.005
    grid = xi0 + dxi * np.arange(1601)
    n_tpl = 3
    G = np.stack([_bump_table(grid * s) for s in rng.uniform(0.8, 1.25, n_tpl)])
    dG = np.gradient(G, dxi, axis=-1)
    rows = rng.integers(0, n_tpl, n_rows)
    fs = float(rng.choice([250.0, 500.0, 1000.0]))
    tt = np.arange(int(1.6 * fs)) / fs
    v = rng.uniform(5.0, 40.0, n_axles)
    gaps = rng.uniform(1.5, 3.0, n_axles - 1) / v[1:] if n_axles > 1 else np.zeros(0)
    base = 0.6 + np.concatenate([[0.0], np.cumsum(gaps)])
    true = base[:, None] + rng.uniform(0.0, 0.05, (1, n_rows))
    amps = rng.uniform(0.5, 1.5, (n_axles, n_rows))
    Y = np.stack([rng.normal() * 0.1 + sum(amps[i, j] * _bump_table(v[i] * (tt - true[i, j]))
                                           for i in range(n_axles)) for j in range(n_rows)])
    Y = Y + noise * rng.normal(size=Y.shape)
    T0 = true + rng.uniform(-0.15, 0.15, true.shape) / v[:, None]
    return Y, 1.0 / fs, T0, v, xi0, dxi, G, dG, rows


@pytest.mark.parametrize("seed", range(6))
def test_fit_crossing_times_numba_matches_numpy_reference(seed):
    """The numba row loop takes the same Gauss-Newton path as the batched numpy reference."""
    pytest.importorskip("numba")
    rng = np.random.default_rng(100 + seed)
    n_rows, n_axles = int(rng.integers(1, 7)), int(rng.integers(1, 4))
    Y, dt, T0, v, xi0, dxi, G, dG, rows = _random_fit_problem(rng, n_rows, n_axles,
                                                             noise=[0.0, 0.05, 0.3][seed % 3])
    kw = dict(iterations=int(rng.integers(1, 9)), tol_s=1e-3 / v.max(), template_rows=rows)
    Tn, fn = K.fit_crossing_times(Y, 0.0, dt, T0, v, xi0, dxi, G, dG, 4.0, backend="numba", **kw)
    Tr, fr = K.fit_crossing_times(Y, 0.0, dt, T0, v, xi0, dxi, G, dG, 4.0, backend="numpy", **kw)
    assert fn["iterations"] == fr["iterations"]
    assert np.abs(Tn - T0).max() > 1e-6                       # the fit did move the times
    np.testing.assert_allclose(Tn, Tr, rtol=0, atol=1e-9)    # s (1e-6 ms)
    np.testing.assert_allclose(fn["rss0"], fr["rss0"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fn["rss"], fr["rss"], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(fn["amplitudes"], fr["amplitudes"], rtol=1e-6, atol=1e-9)
    # per-row templates given explicitly are the same problem
    Te, _ = K.fit_crossing_times(Y, 0.0, dt, T0, v, xi0, dxi, G[rows], dG[rows], 4.0,
                                 backend="numba", iterations=kw["iterations"], tol_s=kw["tol_s"])
    np.testing.assert_array_equal(Te, Tn)


def test_fit_crossing_times_backend_checked():
    with pytest.raises(ValueError):
        K.fit_crossing_times(np.zeros((1, 10)), 0.0, 1e-3, np.zeros((1, 1)), np.ones(1), -4.0,
                             0.005, np.zeros((1, 5)), np.zeros((1, 5)), 4.0, backend="gpu")


def test_axle_slownesses_match_per_axle_fit():
    rng = np.random.default_rng(3)
    for _ in range(100):
        na, npos = int(rng.integers(1, 8)), int(rng.integers(1, 6))
        x = np.sort(rng.uniform(0.0, 5.0, npos))
        if rng.random() < 0.2:
            x[:] = x[0]                               # one position only: no slowness
        T = rng.normal(size=(na, npos))
        T[rng.random(T.shape) < 0.25] = np.nan
        ref = np.array([K.fit_constant_speed(T[i:i + 1], x)[0] for i in range(na)])
        np.testing.assert_array_equal(K.axle_slownesses(T, x), ref)


def test_axle_clusters_split_at_wide_gaps():
    T = np.array([[0.0, 0.1], [0.128, np.nan], [1.0, 1.1], [1.2, 1.3], [5.0, 5.1]])
    v = np.full(5, 20.0)                               # gaps: 1.6, 18.4, 4.0, 76 m (2 hw = 8 m)
    got = K.axle_clusters(T, v, 4.0)
    assert [c.tolist() for c in got] == [[0, 1], [2, 3], [4]]
    assert K.axle_clusters(np.zeros((0, 2)), np.zeros(0), 4.0) == []


def test_accelerating_times_exact():
    x = np.array([0.0, 1.2, 2.4, 3.6])
    v0, a, d = 10.0, -1.5, np.array([0.0, 2.56])
    # dir x = b_i + v0 t + a t^2 / 2, b_i = -d_i - 5 m
    b = -d - 5.0
    T = np.array([[(-v0 + np.sqrt(v0 * v0 - 2 * a * (bi - xj))) / a for xj in x] for bi in b])
    np.testing.assert_allclose(K.accelerating_times(T, x, 1, v0, a), T, atol=1e-12)


@pytest.fixture(scope="module")
def sim_l3():
    sim = pytest.importorskip("railrec.simulate")
    return sim, sim.simulate("manchester", carbody_mass_t=30.0, speed_mps=40.0, layout="L3")


def _max_dt(summary, truth):
    return max(np.max(np.abs(np.array(summary["axle_times_s"][k]) - np.array(t)))
               for k, t in truth["axle_times_s"].items())


def test_model_crossing_times_unbiased_on_simulated_passage(sim_l3):
    _, p = sim_l3
    new = FDA(model_cache_dir="").run(p, {})
    old = FDA(crossing_model="never", crossing_times="measured").run(p, {})
    assert new.estimates["crossing_time_method"] == "model:dynamic+fit"
    assert new.estimates["crossing_time_model"]["fallback"] is None
    assert old.estimates["crossing_time_method"] == "signal"
    # the peak lags (track damping, neighbouring wheel) by ~1-2 ms; the model removes it
    assert _max_dt(old.summary, p.truth) > 0.8e-3
    assert _max_dt(new.summary, p.truth) < 0.05e-3
    assert abs(new.summary["speed_mps"] - 40.0) / 40.0 < 1e-4
    assert new.summary["axle_count"] == 4


def test_model_that_does_not_fit_the_site_falls_back(sim_l3):
    """Signals the station model cannot describe (here: quasi-static synthetic pulses read as
    rail strain) keep the signal estimate; matched noisy passages keep the model."""
    from railrec.passage import Passage, Signal
    from railrec.station import Sensor, Station

    sim, clean = sim_l3
    for snr in (None, 8):
        p = synthetic_passage(speed=15.4 / 3.6, sleepers=(64, 72), fs=2500.0, snr_db=snr, seed=1)
        sens = [Sensor(id=s.id, kind="strain_gauge", position_m=s.sensor.position_m,
                       rail=s.sensor.rail, unit="ustrain") for s in p.signals]
        q = Passage(Station("site", tuple(sens)),
                    [Signal(se, s.fs, s.t0_ns, s.samples * 1e-9) for se, s in zip(sens, p.signals)],
                    truth=p.truth)
        r = FDA(model_cache_dir="").run(q, {})
        ref = FDA(crossing_model="never").run(q, {})
        assert "does not fit" in r.estimates["crossing_time_model"]["fallback"]
        assert r.estimates["crossing_time_method"] == "signal+fit"
        for k in q.truth["axle_times_s"]:
            np.testing.assert_array_equal(r.estimates[f"axle_times_s/{k}"],
                                          ref.estimates[f"axle_times_s/{k}"])
    for seed in range(4):
        r = FDA(model_cache_dir="").run(sim.add_noise(clean, 4.0, seed), {})
        assert r.estimates["crossing_time_model"]["fallback"] is None
        assert r.estimates["crossing_time_model"]["residual_chi2"] < 2.0


def test_model_crossing_times_noisy_better_than_peak(sim_l3):
    sim, p = sim_l3
    new, old = FDA(model_cache_dir=""), FDA(crossing_model="never", crossing_times="measured")
    e_new, e_old = [], []
    for seed in range(6):
        q = sim.add_noise(p, 8.0, seed)
        e_new.append(_max_dt(new.run(q, {}).summary, p.truth))
        e_old.append(_max_dt(old.run(q, {}).summary, p.truth))
    assert np.mean(e_new) < 0.5 * np.mean(e_old)


def test_model_times_same_without_numba(sim_l3, monkeypatch):
    """The numpy reference (used when numba is missing) gives the times of the numba kernel."""
    pytest.importorskip("numba")
    sim, p = sim_l3
    q = sim.add_noise(p, 8.0, 1)
    fast = FDA(model_cache_dir="").run(q, {})
    assert K._GN_KERNEL                                  # the numba kernel was used
    monkeypatch.setattr(K, "_gn_kernel", lambda required=False: None)
    ref = FDA(model_cache_dir="").run(q, {})
    assert ref.estimates["crossing_time_method"] == fast.estimates["crossing_time_method"] \
        == "model:dynamic+fit"
    for k in p.truth["axle_times_s"]:
        np.testing.assert_allclose(fast.estimates[f"axle_times_s/{k}"],
                                   ref.estimates[f"axle_times_s/{k}"], rtol=0, atol=1e-9)


def test_model_falls_back_without_simulator(sim_l3, monkeypatch):
    from railrec.analyzers import wim_basis

    _, p = sim_l3
    monkeypatch.setattr(wim_basis, "simulator_available", lambda: False)
    r = FDA(model_cache_dir="").run(p, {})
    ref = FDA(crossing_model="never").run(p, {})
    assert r.estimates["crossing_time_method"] == "signal+fit"
    assert "simulator" in r.estimates["crossing_time_model"]["fallback"]
    for k in p.truth["axle_times_s"]:
        np.testing.assert_array_equal(r.estimates[f"axle_times_s/{k}"],
                                      ref.estimates[f"axle_times_s/{k}"])


@pytest.mark.parametrize("bad", [dict(crossing_model="maybe"), dict(model_basis="x"),
                                 dict(crossing_times="x"), dict(model_iterations=0),
                                 dict(model_halfwidth_m=0.0), dict(model_bucket_ratio=1.0)])
def test_model_config_validation(bad):
    with pytest.raises(AnalyzerError):
        FDAConfig(**bad)
