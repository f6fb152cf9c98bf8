"""FDA's axle count when the speed changes strongly unseen by its kinematics (FDA 1.4.3).

The Manchester wagon (4 axles) braking at 1 m/s² from 10 m/s on L7: the first bogie crosses at
about 9 m/s, the second at about 6 m/s. The detection windows (Tab. 2.4) come from the coarse
mean speed and are too long for the first bogie: FDA 1.4.2 merged it (3 of 4, ``uncertain`` by
the halves check). FDA now analyses such a passage once more with the faster half's speed and
keeps that when it counts more axles and every position's own curve agrees.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from railrec.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_speed_profile import VEHICLES, accel_profile  # noqa: E402


def test_fda_counts_the_braking_wagon_with_the_faster_halfs_windows():
    from railrec.analyzers.fda import FDA
    from railrec.campaign.robustness import true_axle_speeds

    spec = VEHICLES["4-axle"]
    p = simulate(layout="L7", speed_mps=10.0, snr_db=20.0, seed=1,
                 profile=accel_profile(10.0, -1.0, spec, "L7"), **spec)
    r = FDA().run(p)
    assert r.summary["axle_count"] == p.truth["axle_count"] == 4          # was 3
    model = r.estimates["crossing_time_model"]
    assert model["fastest_half_speed_mps"] > 7.0
    assert r.estimates["position_axle_counts"] == [4, 4, 4]
    assert "speed_varies" in r.quality and r.verdict in ("degraded", "uncertain")
    v = np.asarray(r.summary["axle_speeds_mps"], float)
    vt = true_axle_speeds(p.truth)[0]
    assert np.max(np.abs(v - vt) / vt) < 0.02


def test_constant_speed_passage_is_analysed_once():
    from railrec.analyzers.fda import FDA

    p = simulate("manchester", layout="L7", speed_mps=20.0, snr_db=8.0, seed=3)
    r = FDA().run(p)
    assert "speed_halves_change" not in r.estimates
    assert "fastest_half_speed_mps" not in r.estimates["crossing_time_model"]
    assert r.summary["axle_count"] == 4
