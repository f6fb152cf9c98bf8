"""TDA's axle count when the speed varies strongly (issue #15; TDA 1.2.2).

The chapter-4 train (12 axles) accelerating at +1 m/s² from 5 m/s: its own speeds run from
6.9 to 12 m/s over the layout. Before 1.2.2 TDA counted 10 of 12 on L7 and 11 of 12 on L3 and
L13 (all ``uncertain``): two mechanisms, one passage each.

* L7 (3.6 m): the one-delay stack puts an axle's pulses at the positions up to
  ``|delay| · |v/v_axle − 1|`` apart (0.05 s at the last bogie, a third of its axle gap), the
  two axles of the last bogies merge.
* L3 (1.8 m, misalignment 0.02 s): the stack's low-pass from the mean speed (12 Hz at 8 m/s)
  merges the last bogie at 12 m/s; with the cut-off of the fastest axle it is resolved.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from railrec.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_speed_profile import VEHICLES, accel_profile  # noqa: E402


def _accelerating(layout: str):
    spec = VEHICLES["chapter4"]
    return simulate(layout=layout, speed_mps=5.0, snr_db=20.0, seed=1,
                    profile=accel_profile(5.0, 1.0, spec, layout), **spec)


@pytest.mark.parametrize("layout", ["L7", "L3"])
def test_tda_counts_the_accelerating_train(layout):
    from railrec.analyzers.tda import TDA

    p = _accelerating(layout)
    r = TDA().run(p)
    assert r.summary["axle_count"] == p.truth["axle_count"] == 12
    assert r.summary["count_method"] == "varying_delays"
    # the line through the axles' own speeds: the true acceleration within 15 %
    t_c, v_c, a = r.estimates["varying_delays_line"]
    assert a == pytest.approx(1.0, rel=0.15)
    # the speed still varies beyond what TDA's constant speed describes: not a confident result
    assert "speed_varies" in r.quality and r.verdict == "uncertain"
    # the stack's axle times are the first position's crossings
    first = min(p.signals, key=lambda s: s.sensor.position_m).sensor.id
    est = np.sort(np.asarray(r.estimates["axle_times_s"], float))
    assert np.max(np.abs(est - np.sort(p.truth["axle_times_s"][first]))) < 0.03


def test_varying_delays_kinematics():
    from railrec.analyzers.tda_kernels import varying_delays

    t = np.linspace(0.0, 4.0, 9)
    dx = np.array([0.0, 1.8, 3.6])
    d0 = varying_delays(t, dx, 1, 2.0, 8.0, 0.0)
    assert np.allclose(d0, dx[:, None] / 8.0)
    assert np.allclose(varying_delays(t, dx, -1, 2.0, 8.0, 0.0), -dx[:, None] / 8.0)
    for a in (1.0, -1.0):
        tau = varying_delays(t, dx, 1, 2.0, 8.0, a)
        v = 8.0 + a * (t - 2.0)
        # distance covered from the reference in tau at acceleration a equals dx
        assert np.allclose(v * tau + 0.5 * a * tau ** 2, dx[:, None])
    # backwards (the positions lie behind the reference): the axle was there earlier
    tau = varying_delays(t, -dx, 1, 2.0, 8.0, 1.0)
    assert np.all(tau[1:] < 0)
    assert np.allclose((8.0 + (t - 2.0)) * tau + 0.5 * tau ** 2, -dx[:, None])


def test_axle_speeds_from_pulse_peaks():
    from railrec.analyzers.tda_kernels import axle_speeds

    fs = 1000.0
    tt = np.arange(0, 6.0, 1 / fs)
    t_a = np.array([1.0, 1.4, 3.0, 3.3])
    v = np.array([6.0, 6.5, 9.0, 9.5])
    D = 3.6
    pulse = lambda t0: np.exp(-0.5 * ((tt - t0) / 0.03) ** 2)  # noqa: E731
    xa = sum(pulse(t0) for t0 in t_a)
    xb = sum(pulse(t0 + D / vk) for t0, vk in zip(t_a, v))
    est = axle_speeds(xa, xb, fs, D, t_a, 7.5, 1)
    assert np.allclose(est, v, rtol=2e-3)
    # a pulse missing at the second position: NaN, not a neighbour's speed
    xb2 = sum(pulse(t0 + D / vk) for t0, vk in zip(t_a[:3], v[:3]))
    assert np.isnan(axle_speeds(xa, xb2, fs, D, t_a, 7.5, 1)[3])


def test_constant_speed_passage_keeps_the_one_delay_stack():
    from railrec.analyzers.tda import TDA

    p = simulate("manchester", layout="L7", speed_mps=20.0, snr_db=20.0, seed=1)
    r = TDA().run(p)
    assert "count_method" not in r.summary and "varying_delays_line" not in r.estimates
    assert r.summary["axle_count"] == 4 and r.verdict is None
