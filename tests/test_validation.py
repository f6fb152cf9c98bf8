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


# ------------------------------------------------------------------ verdicts
def test_verdict_logic():
    from railrec.campaign import verdict

    assert verdict(0.30, 0.40, 0.50) == "beats thesis"
    assert verdict(0.40, -0.50, 0.10) == "beats thesis"          # thesis by magnitude
    assert verdict(0.05, 0.0, 0.30) == "beats thesis"            # the 0.05 % floor
    assert verdict(0.0501, 0.0, 0.01) == "behind"
    assert verdict(0.31, 0.01, 0.27) == "at the bound"           # 0.31 <= 1.15 x 0.27 = 0.3105
    assert verdict(0.32, 0.01, 0.27) == "behind"
    assert verdict(0.20, 0.01, 0.27) == "at the bound"           # below the bound: at it
    assert verdict(0.32, 0.01, None) == "behind"                 # no bound, no excuse
    assert verdict(0.32, 0.01, float("nan")) == "behind"
    assert verdict(float("nan"), 0.5, 0.3) is None
    assert verdict(None, 0.5, 0.3) is None


def _st(cells):
    return {"E_mv": {k: v[0] for k, v in cells.items()},
            "E_Mv_max": {k: (v[0] * 1.2, 30.0) for k, v in cells.items()},
            "E_mv_signed": {k: v[1] for k, v in cells.items()},
            "E_Mv_max_signed": {k: v[1] for k, v in cells.items()}, "n_iter": {}, "no_speed": {}}


def test_speed_section_counts_verdicts_against_thesis_and_bound(tmp_path):
    from railrec.campaign import (load_reference, read_bounds_csv, speed_verdict_section,
                                  write_bounds_csv)

    th = {(r["layout"], float(r["speed_mps"])): float(r["value_pct"]) for r in load_reference("tab3_4")}
    c1, c2, c3 = ("L1", 2.0), ("L2", 40.0), ("L3", 40.0)   # thesis 0.26, 0.01, 0.17
    assert (th[c1], th[c2], th[c3]) == (0.26, 0.01, 0.17)
    st = _st({c1: (0.20, -0.01), c2: (0.50, 0.02), c3: (0.60, 0.3)})
    bounds = {c1: {"mean": {"speed_8": 0.3}, "max": {"speed_8": 0.3}},
              c2: {"mean": {"speed_8": 0.45}, "max": {"speed_8": 0.45}},
              c3: {"mean": {"speed_8": 0.40}, "max": {"speed_8": 0.40}}}
    write_bounds_csv(tmp_path / "b.csv", bounds)
    back = read_bounds_csv(tmp_path / "b.csv")
    assert back[c2]["mean"]["speed_8"] == pytest.approx(0.45)
    score, rows = {}, []
    md = speed_verdict_section({("tda", 8.0): st}, back, score, rows)
    s = score["Tab. 3.4 (TDA E_mv, SNR 8 dB)"]
    assert (s["beats thesis"], s["at the bound"], s["behind"], s["cells"]) == (1, 1, 1, 3)
    assert "❌" not in md and "+0.020" in md and "1.11" in md     # signed mean, ours/B of c2
    assert {r[-1] for r in rows if r[0] == "3.4"} == {"beats thesis", "at the bound", "behind"}


def test_refresh_report_replaces_the_comparison_sections(tmp_path):
    """A committed report rebuilt from its tables: the ✅/❌ speed section becomes verdicts."""
    import csv

    from railrec.campaign import refresh_report, write_bounds_csv

    (tmp_path / "tables").mkdir()
    with open(tmp_path / "tables" / "speed_tda_snr8.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["layout", "speed_mps", "E_mv_pct", "E_Mv_max_pct", "E_Mv_max_mass_t",
                    "E_mv_signed_pct", "n_iter", "no_speed"])
        w.writerow(["L2", 40.0, 0.5, 0.6, 30.0, 0.02, 50, 0])
    with open(tmp_path / "tables" / "layouts.csv", "w", newline="") as fh:
        fh.write("layout,n_sleepers,length_m\nL2,2,1.2\n")
    write_bounds_csv(tmp_path / "tables" / "bounds.csv",
                     {("L2", 40.0): {"mean": {"speed_8": 0.45}, "max": {"speed_8": 0.5}}})
    (tmp_path / "report.md").write_text("# R\n\n## Error definitions (old)\n\nold\n\n## Summary: where "
                                        "we beat the thesis\n\n| x | 0 / 1 | ❌ |\n\n## Layout "
                                        "recommendation\n\nkeep me\n\n## Speed (thesis Tab. 3.4)"
                                        "\n\n| L2 | 0.50 / 0.01 ❌ |\n")
    text = refresh_report(tmp_path).read_text()
    assert "❌" not in text and "keep me" in text and "at the bound" in text
    assert "## Error definitions" in text and "old\n" not in text
    assert (tmp_path / "tables" / "verdicts.csv").exists()
    assert (tmp_path / "speed_vs_speed_tda_snr8.png").exists()
