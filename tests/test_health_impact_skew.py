"""Health 1.4.0 (issue #15, robustness; docs/health.md "Health 1.4.0"): a wheel flat's impact is
not an EMI spike (another sensor sees it within a few ms; interference is one channel's), and a
left/right lag that does not show in one sensor's rail (shared along the site, or disturbing
both rails at that sleeper) is not one sensor's clock. Each test was written against health
1.3.0 first and failed there (the 1.3.0 decisions are quoted)."""

from __future__ import annotations

import numpy as np
import pytest

from railrec.health import DEFAULT, _shared_events, assess
from railrec.simulate.faults import apply_faults
from railrec.simulate.scenario import add_noise, simulate

_BASE: dict = {}


def base(seed, **kw):
    key = (seed, tuple(sorted(kw.items())))
    if key not in _BASE:
        _BASE[key] = simulate(seed=seed, **kw)
    return _BASE[key]


def flagged(h):
    return {i: (x.use, x.reasons, x.evidence) for i, x in h.sensors.items() if x.reasons}


def test_a_wheel_flat_impact_is_not_repaired_as_spikes_but_emi_still_is():
    # a 100 mm flat on axle 2, left wheel, hitting the rail at x = 37.5 m (between sleepers 62
    # and 65 of L7), smooth track, 20 m/s, 20 dB. Health 1.3.0: s62l, s65l, s65r, s68l
    # repaired as `spikes` (the impacts) and s68l/s68r `timing_skew` (noise seed 1)
    p0 = base(3, layout="L7", speed_mps=20.0, flat=(2, "left", 0.1, 37.5))
    for nseed in (1, 2):
        p = add_noise(p0, 20.0, nseed)
        h = assess(p)
        assert h.clean, flagged(h)
        # EMI on one sensor of the same passage: still named and repaired, nothing else blamed
        sid = p.signals[1].id
        hf = assess(apply_faults(p, [f"spikes:{sid}:10"], seed=5))
        assert hf.sensors[sid].reasons == ["spikes"], flagged(hf)
        assert hf.sensors[sid].use == "repaired"
        assert hf.sensors[sid].evidence["spike_count"] >= 20
        assert not [i for i in flagged(hf) if i != sid], flagged(hf)


def test_impacts_kernel_one_channel_is_interference_two_are_an_impact():
    n, m = 400, 4
    sigma = np.ones(m)
    ares = np.zeros((m, n))
    alive = np.ones(m, bool)
    fs = 1000.0
    # sensor 0: a candidate at 100 that sensor 2 sees 3 samples later (an impact), and one at
    # 300 that nobody sees (interference)
    ares[0, 100] = ares[0, 300] = 40.0
    ares[2, 103] = 7.0
    flags = {0: ares[0] > 8.0}
    seen = _shared_events(flags, ares, sigma, alive, DEFAULT, fs)
    assert np.flatnonzero(seen[0]).tolist() == [100]
    # farther than shared_window_s (5 ms): not the same event
    ares[2, 103], ares[2, 107] = 0.0, 7.0
    assert _shared_events(flags, ares, sigma, alive, DEFAULT, fs) == {}
    # below spike_pair_k (6) noise sigmas, or on an excluded sensor: does not count
    ares[2, 107], ares[2, 102] = 0.0, 5.5
    assert _shared_events(flags, ares, sigma, alive, DEFAULT, fs) == {}
    ares[2, 102] = 7.0
    assert 0 in _shared_events(flags, ares, sigma, alive, DEFAULT, fs)
    dead = alive.copy()
    dead[2] = False
    assert _shared_events(flags, ares, sigma, dead, DEFAULT, fs) == {}
    # a spiky channel (most of its candidates seen by nobody) corroborates nobody: two
    # interfering channels that happen to coincide once are not an impact
    ares[:] = 0.0
    for t in (50, 120, 200, 260, 330):
        ares[1, t] = 30.0
    ares[0, 200] = 30.0
    flags = {0: ares[0] > 8.0, 1: ares[1] > 8.0}
    assert _shared_events(flags, ares, sigma, alive, DEFAULT, fs) == {}


def test_l8_rough_track_rail_to_rail_lag_is_not_a_timing_skew():
    # L8 (sleepers 60/64/68, 2.4 m apart), ore-high, 20 m/s, 20 dB. Health 1.3.0: s68l/s68r
    # `timing_skew` (0.51 ms, kept): the pair's lag is not off either rail's arrival line
    p = add_noise(base(5, layout="L8", speed_mps=20.0, irregularity="ore-high",
                       carbody_mass_t=30.0), 20.0, 1)
    h = assess(p)
    assert not [i for i, x in h.sensors.items() if "timing_skew" in x.reasons], flagged(h)
    # a real skew on the same passage is still found and assigned to its sensor
    hf = assess(apply_faults(p, ["skew:s64l:3"], seed=1))
    assert hf.sensors["s64l"].use == "excluded", flagged(hf)
    assert "timing_skew" in hf.sensors["s64l"].reasons
    assert not [i for i, x in hf.sensors.items() if i != "s64l" and x.use == "excluded"]


@pytest.mark.parametrize("lay", ["L7", "L13"])
def test_smooth_track_skew_still_named(lay):
    # smooth track, 20 dB: a 2 ms skew on the first sensor is excluded as in 1.3.0
    p = add_noise(base(705, layout=lay, speed_mps=20.0, carbody_mass_t=30.0), 20.0, 3001)
    assert assess(p).clean
    sid = p.signals[0].id
    h = assess(apply_faults(p, [f"skew:{sid}:2"], seed=1))
    assert h.sensors[sid].use == "excluded", flagged(h)
    assert h.sensors[sid].reasons == ["timing_skew"]
    assert not [i for i in flagged(h) if i != sid], flagged(h)


#: healthy rough-track passages (bench_health.py --rough grid) where health 1.3.0 kept a pair
#: with `timing_skew`: (layout, speed, irregularity, simulation seed, SNR, noise seed)
ROUGH_SKEWS_13 = [
    ("L7", 10.0, "ore-high", 901, 20.0, 4001),   # s62 1.20 ms; misfits 0.20 / 0.15 ms: both rails
    ("L16", 20.0, "ore-low", 931, 20.0, 4031),   # s72 -0.71 ms; misfits 0.25 / 0.28 ms: both
]


@pytest.mark.slow  # (dynamic simulations over rough track)
@pytest.mark.parametrize("lay,v,irr,seed,snr,nseed", ROUGH_SKEWS_13,
                         ids=[f"{a[0]}-{a[2]}-{a[3]}" for a in ROUGH_SKEWS_13])
def test_rough_track_lag_on_both_rails_is_not_a_timing_skew(lay, v, irr, seed, snr, nseed):
    p = add_noise(base(seed, layout=lay, speed_mps=v, carbody_mass_t=30.0, irregularity=irr),
                  snr, nseed)
    h = assess(p)
    assert not [i for i, x in h.sensors.items() if "timing_skew" in x.reasons], flagged(h)
