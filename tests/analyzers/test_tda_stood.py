"""TDA 1.2.3: axle counts of stood trains (issue #15), one real simulated passage per test.

The bench's stop-and-go profile (``bench/bench_speed_profile.py``: cruise 10 m/s, 20 s standing)
through ``railrec.simulate.simulate``; TDA as installed. Each passage was counted wrong by
TDA 1.2.2 (``before``):

* the 2-axle wagon with its first axle standing on L13's middle sensor: the positions free of
  the standing load (0.03 of their range) see the noise on that small load as 10-15 pulses
  while the train stands (it lifts the noise above the height threshold), so the free positions
  disagreed and the stack's count (3 of 2; 14 of 2 at 8 dB) stood. No axle crosses a free
  position while the train stands: those pulses do not count;
* the chapter-4 train stopping with its middle over L3 (no axle on a sensor: no stand is found,
  the speed goes 6 -> 0 -> 6 m/s): the stack, one constant acceleration or not, merges two
  axles (11 of 12); each position alone counts 12, the same axles in order;
* the same train over L7 (8 dB, seed 3, cruise 12 m/s: 10 of 12): its outer position carries a
  small load while the train stands (too small for a stand), 25 pulses there alone, and at
  105 Hz (one position has no speed) a noise bump on a slow pulse's flank counts (13): pulses
  inside a still stretch do not count, the low-pass follows twice the faster half's speed;
* the 2-axle wagon stopping 30 s with its middle over L13 (20 dB seed 1, cruise 6 m/s): the
  stack splits a pulse (3 of 2, ``marginal_peak``), every position alone counts 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from railrec.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_speed_profile import VEHICLES, stop_on_sensor  # noqa: E402


def _passage(layout: str, vehicle: str, snr: float, seed: int, on_sensor: bool = True,
             cruise: float = 10.0, dwell: float = 20.0):
    spec = VEHICLES[vehicle]
    stop = stop_on_sensor(spec, layout) if on_sensor else 0.0
    prof = f"stop-and-go:stop={stop:.6f},dwell={dwell:g},decel=1,accel=0.8"
    return simulate(layout=layout, speed_mps=cruise, snr_db=snr, seed=seed, profile=prof, **spec)


@pytest.mark.parametrize("snr,seed,before", [(20.0, 1, 3), (8.0, 2, 14)])
def test_tda_free_positions_ignore_pulses_while_the_train_stands(snr, seed, before):
    from railrec.analyzers.tda import TDA

    p = _passage("L13", "2-axle", snr, seed)
    r = TDA().run(p)
    n = p.truth["axle_count"]
    assert r.summary["axle_count"] == n != before
    assert r.summary["count_method"] == "standing_free_positions"
    assert "stopped" in r.quality and r.verdict == "uncertain"
    ref = r.estimates["reference"]
    est = np.sort(np.asarray(r.estimates["axle_times_s"], float))
    assert np.max(np.abs(est - np.sort(p.truth["axle_times_s"][ref]))) < 0.06


def test_tda_single_positions_count_a_train_that_stopped_off_the_sensors():
    from railrec.analyzers.tda import TDA

    p = _passage("L3", "chapter4", 8.0, 2, on_sensor=False)
    r = TDA().run(p)
    assert "stopped" not in r.quality            # no axle stood on the site: no stand
    assert r.summary["axle_count"] == p.truth["axle_count"] == 12   # TDA 1.2.2: 11
    assert r.summary["count_method"] == "single_positions"
    assert r.verdict == "uncertain"
    ref = r.estimates["reference"]
    est = np.sort(np.asarray(r.estimates["axle_times_s"], float))
    assert np.max(np.abs(est - np.sort(p.truth["axle_times_s"][ref]))) < 0.06


def test_tda_single_positions_still_stretches_and_low_pass():
    from railrec.analyzers.tda import TDA

    p = _passage("L7", "chapter4", 8.0, 3, on_sensor=False, cruise=12.0)
    r = TDA().run(p)
    assert "stopped" not in r.quality
    assert r.summary["axle_count"] == p.truth["axle_count"] == 12   # TDA 1.2.2: 10
    assert r.summary["count_method"] == "single_positions" and r.verdict == "uncertain"


def test_tda_single_positions_when_the_stack_splits_a_pulse():
    from railrec.analyzers.tda import TDA

    p = _passage("L13", "2-axle", 20.0, 1, on_sensor=False, cruise=6.0, dwell=30.0)
    r = TDA().run(p)
    assert "stopped" not in r.quality
    assert r.summary["axle_count"] == p.truth["axle_count"] == 2   # TDA 1.2.2: 3
    assert r.summary["count_method"] == "single_positions" and r.verdict == "uncertain"


def test_outside_intervals_and_crossings_ordered_kernels():
    from railrec.analyzers.tda_kernels import crossings_ordered, outside_intervals

    t = np.array([1.0, 4.4, 4.6, 10.0, 25.2, 25.3, 26.0])
    assert outside_intervals(t, [(4.5, 25.0)]).tolist() == [True, True, False, False, False,
                                                             True, True]
    assert outside_intervals(t, []).all()
    assert crossings_ordered([np.array([3.2, 29.1]), np.array([26.4, 29.8])])
    assert crossings_ordered([np.array([2.0, 5.0]), np.array([1.0, 4.0])])   # direction -1
    assert not crossings_ordered([np.array([3.2, 29.9]), np.array([26.4, 29.8])])
    assert not crossings_ordered([np.zeros(0), np.zeros(0)])
    assert crossings_ordered([np.array([1.0])])
