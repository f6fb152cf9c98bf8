"""The validation report's parts: the thesis re-implementations (``thesis()`` configurations)
and the per-cell verdict against the thesis and the Cramér–Rao bound."""

from __future__ import annotations

import numpy as np
import pytest

from railrec.analyzers.fda import FDA, FDAConfig
from railrec.analyzers.tda import TDA, TDAConfig


@pytest.fixture(scope="module")
def l3_10mps():
    from railrec.simulate import simulate

    return simulate("manchester", carbody_mass_t=30, speed_mps=10.0, layout="L3")


def test_thesis_fda_finds_every_axle_and_a_speed_at_10_mps(l3_10mps):
    """Thesis FDA on noisy 10 m/s passages (L3, SNR 4 dB, 20 noise seeds).

    Measured (8 layouts L1–L16 × 20 seeds × SNR 8/4 dB, 320 passages): the fixed thesis variant
    returned a speed and 4 axles in 320/320, speed MAE 0.08–2.6 %; the variant before the fix
    (threshold below each curve's peak) returned no speed in 18/20 of these very passages
    (81/160 over the 8 layouts at 4 dB) and never 4 axles at 8 dB. N = 95 % leaves one miss
    in 20 for a noise draw the 320 did not meet; the old behaviour fails it by far.
    """
    from railrec.simulate import add_noise

    fda = FDA(FDAConfig.thesis())
    n, speeds, fours = 20, [], 0
    for seed in range(n):
        s = fda.run(add_noise(l3_10mps, 4.0, seed=1000 + seed), {}).summary
        fours += s["axle_count"] == 4
        if s["speed_mps"] is not None:
            speeds.append(s["speed_mps"])
    assert len(speeds) >= 0.95 * n
    assert fours >= 0.95 * n
    mae = np.mean(np.abs(np.array(speeds) / 10.0 - 1.0)) * 100
    assert mae < 3.0  # measured 0.97 %; the old variant: 213 % on the 2 passages with a speed


def test_thesis_fda_threshold_is_a_psd_level(l3_10mps):
    """The same passage read with the old rule (−24 dB below the peak) merges the bogie axles
    even without noise; the PSD-level rule separates them. The default analyzer's
    configuration digest does not change (``threshold_ref`` left out at its default)."""
    assert FDA(FDAConfig.thesis()).run(l3_10mps, {}).summary["axle_count"] == 4
    old = FDAConfig.thesis(threshold_ref="peak", decimate="auto", smooth_windows=3)
    assert FDA(old).run(l3_10mps, {}).summary["axle_count"] == 2
    assert "threshold_ref" not in FDA().config_dict()
    assert FDA(FDAConfig.thesis()).config_dict()["threshold_ref"] == "psd"


def test_max_psd_density_is_matlab_psd_scaling():
    """density=True is |STFT|² / (fs Σw²), doubled off DC and Nyquist (MATLAB one-sided PSD):
    a unit constant through a window of N samples gives (Σw)² / (fs Σw²) at DC."""
    from railrec.analyzers import fda_kernels as K

    st = K.make_stft("taylor", 83, 0.4, 1000.0)
    x = np.ones((1, 2000))
    d = K.max_psd_db(st, x, density=True)[0]
    w = st.win
    expect = 10 * np.log10(np.sum(w) ** 2 / (1000.0 * np.sum(w ** 2)))
    assert d[len(d) // 2] == pytest.approx(expect, abs=1e-9)
    u = K.max_psd_db(st, x)[0]
    assert d[len(d) // 2] - u[len(u) // 2] == pytest.approx(-10 * np.log10(1000.0 * np.sum(w ** 2)))


def test_thesis_tda_uses_integer_lags_and_tab22_pairs():
    from railrec.simulate import add_noise, simulate

    p = simulate("manchester", carbody_mass_t=30, speed_mps=40.0, layout="L2")
    tda = TDA(TDAConfig.thesis())
    fs = p.signals[0].fs
    for seed in range(3):
        est = tda.run(add_noise(p, 8.0, seed=seed), {}).estimates
        delays = np.asarray(est["pair_delays_s"], float)
        np.testing.assert_allclose(delays * fs, np.round(delays * fs), atol=1e-9)
    cfg = TDAConfig.thesis()
    assert (cfg.interpolation, cfg.combine, cfg.count_method, cfg.cutoff_mode, cfg.max_pair_span) \
        == ("integer", "mean", "thesis", "tab2.1", 3)
