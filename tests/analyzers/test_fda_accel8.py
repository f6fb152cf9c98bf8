"""FDA's count of the braking wagon at SNR 8 dB (FDA 1.4.6, issue #15).

The Manchester wagon (4 axles) braking at 1 m/s² from 10 m/s on L7 at 8 dB, seed 1: the second
analysis with the faster half's windows (1.4.3) counts the 4 axles, but it was rejected because
the positions' own max-PSD curves showed 5, 4 and 6 maxima: the extra ones are noise just above
the threshold (-22.9 to -23.9 dB at -24 dB; the axles within -1.5 dB of the top). The check now
also accepts the count when every position shows it among the maxima clear of the threshold by
the prominence.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from railrec.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_speed_profile import VEHICLES, accel_profile  # noqa: E402


def test_fda_counts_the_braking_wagon_at_8_db():
    from railrec.analyzers.fda import FDA
    from railrec.campaign.robustness import true_axle_speeds

    spec = VEHICLES["4-axle"]
    p = simulate(layout="L7", speed_mps=10.0, snr_db=8.0, seed=1,
                 profile=accel_profile(10.0, -1.0, spec, "L7"), **spec)
    r = FDA().run(p)
    assert r.summary["axle_count"] == p.truth["axle_count"] == 4          # was 3
    assert r.estimates["crossing_time_model"]["fastest_half_speed_mps"] > 7.0
    # the positions' curves still carry the noise maxima near the threshold: flagged
    assert r.estimates["position_axle_counts"] != [4, 4, 4]
    assert "speed_varies" in r.quality and r.verdict == "uncertain"
    v = np.asarray(r.summary["axle_speeds_mps"], float)
    vt = true_axle_speeds(p.truth)[0]
    print("per-axle speed error %", np.round(100 * (v - vt) / vt, 3))
    assert np.max(np.abs(v - vt) / vt) < 0.02


def test_fda_counts_the_accelerating_chapter4_train_at_8_db():
    """The chapter-4 train, +1 m/s² from 15 m/s on L7 at 8 dB, seed 1: the windows from the
    coarse speed (16.8 m/s) merged the last two bogie pairs (17.6 and 18.6 m/s; 10 of 12,
    ``marginal_peak``, the station model did not fit). With the fastest axle's own speed the
    12 axles are found and the station model fits them (FDA 1.4.6)."""
    from railrec.analyzers.fda import FDA
    from railrec.campaign.robustness import true_axle_speeds

    spec = VEHICLES["chapter4"]
    p = simulate(layout="L7", speed_mps=15.0, snr_db=8.0, seed=1,
                 profile=accel_profile(15.0, 1.0, spec, "L7"), **spec)
    r = FDA().run(p)
    assert r.summary["axle_count"] == p.truth["axle_count"] == 12         # was 10
    model = r.estimates["crossing_time_model"]
    assert model["fastest_axle_speed_mps"] > 18.0
    assert model["method"].startswith("model") and not model.get("fallback")
    assert "speed_varies" in r.quality and r.verdict in ("degraded", "uncertain")
    v = np.asarray(r.summary["axle_speeds_mps"], float)
    vt = true_axle_speeds(p.truth)[0]
    assert np.max(np.abs(v - vt) / vt) < 0.02
