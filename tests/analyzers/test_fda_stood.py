"""FDA's count of a train that stood with an axle on the middle sensor of L13 (issue #15, FDA 1.4.4).

One real simulated passage per test (``railrec.simulate.simulate`` with the bench's stop-and-go
profile: an axle stands exactly on the middle sensor for 20 s, 10 m/s cruising). On L13
(positions 0.6 m apart) the positions free of the standing load (the outermost ones, 1.2 m
from the standing axle, 0.01-0.03 of their range) see, besides each axle's crossing, the far
field of an axle 1.2-1.8 m away: before it arrives, and after the standing axle left. Those
pulses lie 22.7-23.4 dB below the position's strongest (just inside the -24 dB threshold), an
axle's own crossings within 1.5 dB of it. FDA 1.4.3 counted them (or the free positions
disagreed and the aligned count stood): 1 of 2 (20 dB, seeds 1 and 3), 5 of 4 (4-axle wagon,
20 dB seed 2), 3 and 4 of 2 (8 dB, seeds 1, 2). Each test fails on FDA 1.4.3.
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


def _stood(layout: str, vehicle: str, snr: float, seed: int):
    spec = VEHICLES[vehicle]
    prof = f"stop-and-go:stop={stop_on_sensor(spec, layout):.6f},dwell=20,decel=1,accel=0.8"
    return simulate(layout=layout, speed_mps=10.0, snr_db=snr, seed=seed, profile=prof, **spec)


def _run(p):
    from railrec.analyzers.fda import FDA

    f = FDA()
    cap = {}
    orig = f._standing_times

    def spy(*a, **k):        # the arguments of the standing path, to look at its pulses
        cap["args"] = a
        return orig(*a, **k)

    f._standing_times = spy
    return f, f.run(p), cap


def _truth_by_position(p) -> dict[float, np.ndarray]:
    pos = {s.sensor.id: s.sensor.position_m for s in p.signals}
    return {pos[k]: np.asarray(v, float) for k, v in p.truth["axle_times_s"].items()
            if k.endswith("l")}


@pytest.mark.parametrize("vehicle,snr,seed", [("2-axle", 20.0, 1), ("4-axle", 20.0, 2),
                                              ("2-axle", 8.0, 1)])
def test_free_positions_do_not_count_the_far_field(vehicle, snr, seed):
    p = _stood("L13", vehicle, snr, seed)
    f, r, cap = _run(p)
    n = p.truth["axle_count"]
    assert r.summary["axle_count"] == n
    assert r.estimates["crossing_time_method"].endswith(":standing_free_positions")
    assert "stopped" in r.quality and r.verdict == "uncertain"
    # the free positions' times are the axles' crossings (within 60 ms)
    from railrec.analyzers.tda_kernels import standing_intervals, standing_loads

    X, fs, t_off = f._raw
    load = standing_loads(X, fs, standing_intervals(X, fs))
    xs = cap["args"][9]
    truth = _truth_by_position(p)
    for j in np.flatnonzero(load < 0.1):
        sid = next(s.sensor.id for s in p.signals
                   if s.sensor.id.endswith("l") and abs(s.sensor.position_m - xs[j]) < 1e-9)
        est = np.asarray(r.estimates[f"axle_times_s/{sid}"], float)
        assert np.all(np.abs(est - truth[float(xs[j])]) < 0.06), (sid, est, truth[float(xs[j])])


def test_the_far_field_is_far_below_the_crossings_on_a_free_position():
    """The measurement STANDING_FREE_LEVEL_DB rests on (2-axle wagon, 20 dB, seed 1): on the
    free positions every pulse within 60 ms of a true crossing is within 3 dB of the strongest,
    every other pulse above the -24 dB threshold is below -20 dB."""
    from railrec.analyzers.fda import STANDING_FREE_LEVEL_DB
    from railrec.analyzers.tda_kernels import standing_intervals, standing_loads

    assert STANDING_FREE_LEVEL_DB == pytest.approx(-20.0)
    p = _stood("L13", "2-axle", 20.0, 1)
    f, r, cap = _run(p)
    C, hop_d, B, pc, Lc, Xd, fsd, X_raw, fs_raw, xs, _ = cap["args"]
    times, levels = f._position_pulses(C, hop_d, B, pc, Lc, Xd, fsd)
    t_dec = (f._q - 1) / (2.0 * fs_raw)
    load = standing_loads(X_raw, fs_raw, standing_intervals(X_raw, fs_raw))
    truth = _truth_by_position(p)
    free = np.flatnonzero(load < 0.1)
    assert free.size == 2
    n_far = 0
    for j in free:
        t = times[j] + t_dec + f._raw[2]
        near = np.array([np.min(np.abs(truth[float(xs[j])] - x)) < 0.06 for x in t])
        assert near.sum() == 2
        assert np.all(levels[j][near] > -3.0)
        assert np.all(levels[j][~near] < -20.0)
        n_far += int((~near).sum())
    assert n_far >= 4        # FDA 1.4.3 counted these: 5 and 4 pulses for 2 axles


def test_a_constant_speed_passage_is_untouched():
    """No stand, no standing path: the far-field rule never runs (the count and the times as
    without it)."""
    p = simulate(layout="L13", speed_mps=10.0, snr_db=20.0, seed=1, vehicle="wagon_2axle")
    f, r, cap = _run(p)
    assert r.summary["axle_count"] == 2
    assert not f._stood
    assert "args" not in cap or not standing_intervals_found(cap)


def standing_intervals_found(cap) -> bool:
    from railrec.analyzers.tda_kernels import standing_intervals

    X_raw, fs_raw = cap["args"][7], cap["args"][8]
    return bool(standing_intervals(X_raw, fs_raw))
