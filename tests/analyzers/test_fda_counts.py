"""FDA axle counts that were wrong (issue #15): strain gauge / FBG side lobes at 40-80 m/s."""

from __future__ import annotations

import pytest

from railrec.analyzers.fda import FDA
from railrec.errors import AnalyzerError

# (speed m/s, layout): every speed of the range, short and long layouts
CASES = [(40.0, "L16"), (50.0, "L1"), (60.0, "L5"), (70.0, "L1"), (80.0, "L16")]


@pytest.mark.parametrize("kind", ["strain_gauge", "fbg"])
@pytest.mark.parametrize("speed,layout", CASES)
def test_strain_gauge_and_fbg_counts_equal_truth(kind, speed, layout):
    """The trailing lobe of the rail bending (~2.5 m behind the second axle of a bogie) stood at
    about -20 dB in the max PSD of a strain gauge / FBG at 50-80 m/s and 1 kHz and was counted
    as an axle: 6 axles on the 4-axle Manchester wagon, clean and at 14 dB."""
    sim = pytest.importorskip("railrec.simulate")
    clean = sim.simulate(kind=kind, layout=layout, speed_mps=speed, snr_db=None, seed=0)
    truth = clean.truth["axle_count"]
    assert truth == 4
    fda = FDA()
    for snr, seed in [(None, 0), (14.0, 1), (8.0, 2)]:
        p = clean if snr is None else sim.add_noise(clean, snr, seed)
        s = fda.run(p, {}).summary
        assert s["axle_count"] == truth, (kind, speed, layout, snr, seed, s["axle_count"])
        assert abs(s["speed_mps"] / speed - 1.0) < 0.01


def test_load_check_is_what_removes_the_lobe():
    """Without the load check (min_load_db=None, FDA <= 1.4.0) the lobe is an axle again; with
    it the lobe is rejected because the station model gives it no load."""
    sim = pytest.importorskip("railrec.simulate")
    p = sim.simulate(kind="strain_gauge", layout="L1", speed_mps=70.0, seed=0)
    old = FDA(min_load_db=None).run(p, {})
    new = FDA().run(p, {})
    assert old.summary["axle_count"] == 6
    assert new.summary["axle_count"] == 4
    assert new.estimates["crossing_time_model"]["rejected_no_load"] == 2
    assert new.estimates["crossing_time_method"].startswith("model:")


def test_load_check_leaves_load_cells_alone():
    sim = pytest.importorskip("railrec.simulate")
    p = sim.simulate(kind="load_cell", layout="L1", speed_mps=70.0, seed=0)
    a, b = FDA(min_load_db=None).run(p, {}), FDA().run(p, {})
    assert a.summary == b.summary
    assert "rejected_no_load" not in b.estimates["crossing_time_model"]


def test_min_load_db_validated():
    with pytest.raises(AnalyzerError, match="min_load_db"):
        FDA(min_load_db=3.0)
    assert FDA(min_load_db=None).config.min_load_db is None


def test_min_load_db_default_leaves_the_config_digest():
    """A new field at its default does not change the provenance of existing files."""
    d = FDA().config_dict()
    assert "min_load_db" not in d
    assert FDA(min_load_db=-30.0).config_dict()["min_load_db"] == -30.0


# ----------------------------------------------------------------------------- marginal_peak
def _curve(heights, width=3.0, n=400):
    import numpy as np

    x = np.arange(n, dtype=float)
    c = np.full(n, -40.0)
    for pos, h in heights:
        c = np.maximum(c, h - ((x - pos) / width) ** 2)
    return c


def test_peak_decisions_marginal_heights_and_prominences():
    import numpy as np
    from railrec.analyzers import fda_kernels as K

    thr, prom, m = -24.0, 3.0, 1.0
    # clear axle, accepted 0.5 dB above threshold, rejected 0.5 dB below, far below
    c = _curve([(50, 0.0), (150, -23.5), (250, -24.5), (350, -30.0)])
    pk, above, pr = K.peak_decisions(c, thr, prom, m)
    near = K.marginal_decisions(above, pr, prom, m)
    assert pk.tolist() == [50, 150, 250]                 # -30 dB is not within the margin
    assert near.tolist() == [False, True, True]
    peaks, _, _ = K.detect_peaks(c, thr, prom)
    assert peaks.tolist() == [50, 150]                   # the accepted ones are detect_peaks'
    # a second peak 0.5 dB lower whose dip is 2.9 dB (rejected, marginal) or 6 dB (accepted)
    for dip, acc, marg in [(2.9, False, True), (6.0, True, False), (1.0, False, False)]:
        c = np.full(200, -40.0)
        c[94:107] = -0.5 - dip
        c[95], c[105] = 0.0, -0.5
        pk, above, pr = K.peak_decisions(c, thr, prom, m)
        near = K.marginal_decisions(above, pr, prom, m)
        assert pk.tolist() == [95, 105]
        assert abs(pr[1] - dip) < 1e-9
        assert bool(pr[1] >= prom) == acc
        assert bool(near[1]) == marg
        assert not near[0]


def test_marginal_peak_flags_the_chapter4_l13_accelerating_miss():
    """Task 2: the chapter-4 train on L13 accelerating at +1 m/s2 from 40 m/s: the last bogie's
    dip in the aligned curve is 2.98 dB, the prominence threshold 3 dB. FDA <= 1.4.1 counted 11
    of 12 axles (flagged marginal_peak). 1.4.2: the station model does not fit the signals with
    11 axles (5 windows, residual up to 11 % of the range beyond the noise) and fits them with
    the rejected marginal maximum as the 12th: the count is right and stays marginal_peak."""
    import sys
    from pathlib import Path

    sim = pytest.importorskip("railrec.simulate")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from bench_speed_profile import accel_profile
    from railrec.analysis import run_analyzer

    spec = dict(train="chapter4")
    p = sim.simulate(layout="L13", speed_mps=40.0, snr_db=20.0, seed=1,
                     profile=accel_profile(40.0, 1.0, spec, "L13"), **spec)
    r = FDA().run(p, {})
    assert r.summary["axle_count"] == p.truth["axle_count"] == 12
    assert "marginal_peak" in r.quality
    model = r.estimates["crossing_time_model"]
    assert model["accepted_marginal"] == 1 and model["fallback"] is None
    # the axle's crossing times are the model's: within 1 ms of the truth at every sensor
    for sid, tt in r.summary["axle_times_s"].items():
        assert max(abs(a - b) for a, b in zip(tt, p.truth["axle_times_s"][sid])) < 1e-3, sid
    # without the marginal candidates (marginal_db=None) nothing is retried: 11 of 12
    old = FDA(marginal_db=None).run(p, {})
    assert old.summary["axle_count"] == 11
    assert "marginal_peak" not in old.quality
    res = run_analyzer(FDA(), p, {})
    assert res.summary["quality"]["verdict"] != "ok"


def test_marginal_retry_leaves_a_fitting_model_alone():
    """The retry runs only when the model does not fit: on the same train at constant speed
    (dip 3.05 dB: accepted, the model fits) nothing is retried."""
    sim = pytest.importorskip("railrec.simulate")
    p = sim.simulate(layout="L13", speed_mps=40.0, snr_db=20.0, seed=1, train="chapter4")
    r = FDA().run(p, {})
    assert r.summary["axle_count"] == 12
    assert "accepted_marginal" not in r.estimates["crossing_time_model"]


def test_healthy_passages_not_marginal():
    sim = pytest.importorskip("railrec.simulate")
    fda = FDA()
    for kind, layout, v in [("load_cell", "L5", 20.0), ("strain_gauge", "L7", 60.0)]:
        clean = sim.simulate(kind=kind, layout=layout, speed_mps=v, seed=3)
        for snr, seed in [(None, 0), (20.0, 1), (8.0, 2)]:
            p = clean if snr is None else sim.add_noise(clean, snr, seed)
            r = fda.run(p, {})
            assert r.summary["axle_count"] == 4
            assert "marginal_peak" not in r.quality, (kind, layout, v, snr)


def test_marginal_db_validated():
    with pytest.raises(AnalyzerError, match="marginal_db"):
        FDA(marginal_db=0.0)
    assert "marginal_db" not in FDA().config_dict()


def test_peak_decisions_agree_with_detect_peaks():
    """The maxima and prominences behind marginal_peak are detect_peaks' (plateaus included)."""
    import numpy as np
    from railrec.analyzers import fda_kernels as K

    rng = np.random.default_rng(0)
    for t in range(200):
        c = np.round(rng.normal(size=200).cumsum(), 1) if t % 2 else rng.normal(size=200)
        thr, m, prom = float(np.percentile(c, 60)), 0.5, 0.3
        pk, above, pr = K.peak_decisions(c, thr, prom, m)
        ref = K.find_peaks_prominent(np.concatenate([[-np.inf], c, [-np.inf]]), thr - m, 0.0) - 1
        assert pk.tolist() == ref.tolist()
        acc = pk[(above >= 0) & (pr >= prom)]
        assert acc.tolist() == K.detect_peaks(c, thr, prom)[0].tolist()


def test_theil_sen_ignores_one_outlier():
    import numpy as np

    from railrec.analyzers import fda_kernels as K

    t = np.arange(10.0)
    v = 7.0 + 0.5 * t
    v[-1] = 3.0        # a merged axle's own speed
    c0, c1 = K.theil_sen(t, v)
    assert abs(c1 - 0.5) < 1e-12 and abs(c0 - 7.0) < 1e-12
    ls = np.polyfit(t, v, 1)
    assert abs(ls[0] - 0.5) > 0.1         # least squares is pulled away


def test_realignment_by_axle_speeds_counts_the_accelerating_train():
    """Task 2 (1.4.2, step 6a): the chapter-4 train accelerating at +1 m/s2 from 5 m/s (axle
    speeds 6.9-12 m/s over the layout): step 4's one-speed alignment puts an axle's pulses at
    the five positions of L13 up to ~0.1 s apart, as long as the detection window, and the two
    axles of the last bogies merge (10 of 12). Re-aligned with the delays of a robust line
    through the axles' own speeds the count is right."""
    import sys
    from pathlib import Path

    sim = pytest.importorskip("railrec.simulate")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from bench_speed_profile import accel_profile

    spec = dict(train="chapter4")
    p = sim.simulate(layout="L13", speed_mps=5.0, snr_db=20.0, seed=1,
                     profile=accel_profile(5.0, 1.0, spec, "L13"), **spec)
    r = FDA().run(p, {})
    assert r.summary["axle_count"] == p.truth["axle_count"] == 12
    assert r.estimates["crossing_time_model"]["aligned_by_axle_speeds_s"] > 0.05
    assert r.verdict != "ok" or r.quality      # speed_varies stays


def test_realignment_leaves_constant_speed_alone():
    """Per-axle speed noise never reaches half a detection window: no re-alignment on
    constant-speed passages at 8 dB (short layout, high speed: the noisiest own speeds)."""
    sim = pytest.importorskip("railrec.simulate")
    for lay, v in [("L3", 80.0), ("L13", 5.0), ("L7", 40.0)]:
        clean = sim.simulate(layout=lay, speed_mps=v, seed=2)
        for seed in (1, 2):
            r = FDA().run(sim.add_noise(clean, 8.0, seed), {})
            assert r.summary["axle_count"] == 4
            assert "aligned_by_axle_speeds_s" not in r.estimates["crossing_time_model"], (lay, v)
