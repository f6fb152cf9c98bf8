"""TDA ``marginal_peak``: the margin is the analyzer's configuration (``marginal_sigma``,
``miss_sigma``), SPEC "Signal quality"."""

from __future__ import annotations

import numpy as np
import pytest

from railrec.analyzers.tda import TDA
from railrec.analyzers.tda_kernels import TDAResult


def test_near_miss_count_lowers_the_threshold():
    x = np.zeros(300)
    x[50], x[150], x[250] = 10.0, 5.5, 3.0           # thresholds 6 (sigma 1): one axle misses
    r = TDAResult(present=True, speed_mps=10.0, direction=1, axle_count=1, stack_count=1)
    r.stack_decision = (x, np.full(300, 6.0), 10.0, 1.0, True)
    assert r.near_miss_count(0.4) == 1                # 5.5 misses 6 by 0.5 sigma
    assert r.near_miss_count(0.6) == 2
    assert r.near_miss_count(3.5) == 3
    assert TDAResult(present=False, speed_mps=None, direction=None, axle_count=0
                     ).near_miss_count(3.0) == 0


def test_marginal_sigma_is_the_configured_margin():
    sim = pytest.importorskip("railrec.simulate")
    p = sim.add_noise(sim.simulate(layout="L5", speed_mps=20.0, seed=2), 14.0, 3)
    ok = TDA().run(p, {})
    assert ok.summary["axle_count"] == 4 and "marginal_peak" not in ok.quality
    # every accepted pulse lies within 10^4 noise sigmas of its threshold
    assert "marginal_peak" in TDA(marginal_sigma=1e4).run(p, {}).quality
    assert "marginal_peak" not in TDA(marginal_sigma=None).run(p, {}).quality
    # the rejected side: the count changes with the threshold lowered to (almost) zero
    assert "marginal_peak" in TDA(miss_sigma=1e4).run(p, {}).quality


def test_marginal_config_validated_and_digest_neutral():
    with pytest.raises(ValueError, match="marginal_sigma"):
        TDA(marginal_sigma=0.0)
    with pytest.raises(ValueError, match="miss_sigma"):
        TDA(miss_sigma=-1.0)
    d = TDA().config_dict()
    assert "marginal_sigma" not in d and "miss_sigma" not in d
    assert TDA(marginal_sigma=2.0).config_dict()["marginal_sigma"] == 2.0


# ----------------------------------------------------------------------------- one-sensor spikes
@pytest.mark.parametrize("layout", ["L3", "L7"])
def test_spikes_on_one_sensor_are_not_axles(layout):
    """Issue #15 (task 4): spikes 10/s on one sensor that the health stage does not remove (it
    repaired 1 of 8 in the passage that failed: 2-3-sample spikes survive its 3-point median)
    were axles in the delay-and-sum stack at 80 m/s (5-7 of 4 axles). A pulse must stand above
    its threshold without its strongest position too (``all_positions_test``)."""
    sim = pytest.importorskip("railrec.simulate")
    from railrec.simulate.faults import apply_faults

    clean = sim.simulate(layout=layout, speed_mps=80.0, seed=7)
    sid = clean.signals[0].sensor.id
    new, old = TDA(), TDA(all_positions_test=False)
    wrong_old = 0
    for snr, it in [(8.0, 0), (8.0, 1), (20.0, 0)]:
        p = apply_faults(sim.add_noise(clean, snr, 100 * it + int(snr)), [f"spikes:{sid}:10"],
                         seed=it)
        assert new.run(p, {}).summary["axle_count"] == 4, (layout, snr, it)
        wrong_old += old.run(p, {}).summary["axle_count"] != 4
    assert wrong_old >= 2          # the test without the check fails


def test_all_positions_test_keeps_healthy_counts():
    sim = pytest.importorskip("railrec.simulate")
    for layout, v in [("L1", 80.0), ("L5", 5.0), ("L16", 40.0)]:
        clean = sim.simulate(layout=layout, speed_mps=v, seed=4)
        for snr, seed in [(None, 0), (8.0, 1)]:
            p = clean if snr is None else sim.add_noise(clean, snr, seed)
            a = TDA().run(p, {}).summary
            b = TDA(all_positions_test=False).run(p, {}).summary
            assert a == b and a["axle_count"] == 4
    assert "all_positions_test" not in TDA().config_dict()
