"""Signal health on rough track and with short spikes (issue #15; docs/validation/robustness):
the gain test does not take the sleepers' real dynamic-load differences for a gain error, a
gain error on smooth track is still named, and 1-3-sample spikes of 1 x peak in a fast 8 dB
record are found where they are."""

from __future__ import annotations

import numpy as np
import pytest

from railrec.health import assess
from railrec.passage import Signal
from railrec.simulate.faults import apply_faults
from railrec.simulate.scenario import add_noise, simulate

_BASE: dict = {}


def base(seed, **kw):
    key = (seed, tuple(sorted(kw.items())))
    if key not in _BASE:
        _BASE[key] = simulate(seed=seed, carbody_mass_t=30.0, **kw)
    return _BASE[key]


def flagged(h):
    return {i: (x.use, x.reasons, x.evidence) for i, x in h.sensors.items() if x.reasons}


#: healthy rough-track passages where the gain test (health 1.1.0) excluded sensors as
#: gain_mismatch: (layout, speed, irregularity, simulation seed, SNR, noise seed, excluded)
ROUGH_ALARMS = [
    ("L7", 40.0, "ore-high", 908, 20.0, 4008, 4),   # s65l s65r s68l s68r, ratios 0.96-1.23
    ("L7", 40.0, "ore-high", 909, 20.0, 4009, 2),
    ("L13", 40.0, "ore-low", 922, 20.0, 4022, 1),
]


@pytest.mark.slow  # (three dynamic simulations over rough track: minutes on a loaded machine)
@pytest.mark.parametrize("lay,v,irr,seed,snr,nseed,before", ROUGH_ALARMS,
                         ids=[f"{a[0]}-{a[2]}-{a[3]}" for a in ROUGH_ALARMS])
def test_rough_track_dynamic_loads_are_not_a_gain_error(lay, v, irr, seed, snr, nseed, before):
    p = add_noise(base(seed, layout=lay, speed_mps=v, irregularity=irr), snr, nseed)
    h = assess(p)
    gained = [i for i, x in h.sensors.items() if "gain_mismatch" in x.reasons]
    assert not gained, flagged(h)
    # the same test on the same track still finds a gain error well outside that spread: a
    # doubled calibration factor (the sleepers' ratios scatter by 5-18 % rms on these passages
    # and a gain error must stand 4.5 x that apart: a -40 % gain is named on the L13 passage
    # only, docs/validation/robustness/README.md)
    sid = p.signals[0].id
    hf = assess(apply_faults(p, [f"gain:{sid}:100"], seed=1))
    assert hf.sensors[sid].use == "excluded", flagged(hf)
    assert "gain_mismatch" in hf.sensors[sid].reasons


@pytest.mark.parametrize("pct", [5.0, -5.0])
@pytest.mark.parametrize("lay,v", [("L7", 10.0), ("L13", 20.0)])
def test_smooth_track_gain_error_still_named(lay, v, pct):
    # smooth track, 20 dB: the sleepers' spread beyond noise is ~0 and does not hide 5 %
    p = add_noise(base(705, layout=lay, speed_mps=v), 20.0, 3001)
    assert assess(p).clean
    sid = p.signals[0].id
    h = assess(apply_faults(p, [f"gain:{sid}:{pct}"], seed=1))
    assert h.sensors[sid].reasons == ["gain_mismatch"], flagged(h)
    assert h.sensors[sid].use == "excluded"
    assert not [i for i in flagged(h) if i != sid], flagged(h)


def _with_spikes(p, sid, spikes):
    """``p`` with spikes (start, width, sign) of 1 x the clean signal's peak added to ``sid``."""
    out = []
    for s in p.signals:
        if s.id == sid:
            x = s.samples.astype(np.float64).copy()
            peak = float(np.max(np.abs(x)))
            for start, width, sign in spikes:
                x[start:start + width] += sign * peak
            s = Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns, samples=x.astype(s.samples.dtype))
        out.append(s)
    q = p.__class__.__new__(p.__class__)
    q.__dict__.update({k: v for k, v in p.__dict__.items() if not k.startswith("_railrec")})
    q.signals = out
    return q


@pytest.mark.parametrize("width", [1, 2, 3])
@pytest.mark.parametrize("lay,v,nseed", [("L3", 80.0, 3000), ("L7", 60.0, 3001),
                                         ("L13", 80.0, 3002)])
def test_short_spikes_at_8_db_are_found(lay, v, nseed, width):
    p = add_noise(base(706, layout=lay, speed_mps=v), 8.0, nseed)
    assert assess(p).clean
    sid = p.signals[0].id
    n = len(p.signals[0].samples)
    # three spikes of this width away from the record's ends, of both signs
    spikes = [(n // 5, width, 1.0), (n // 2 + 7, width, -1.0), (4 * n // 5 + 3, width, 1.0)]
    pf = _with_spikes(p, sid, spikes)
    h = assess(pf)
    assert h.sensors[sid].reasons == ["spikes"], flagged(h)
    assert h.sensors[sid].use == "repaired"
    assert not [i for i in flagged(h) if i != sid], flagged(h)
    # the repair touched the spikes: the repaired samples are closer to the healthy record there
    rep = h.repaired[sid].astype(np.float64)
    clean = p[sid].samples.astype(np.float64)
    spiky = pf[sid].samples.astype(np.float64)
    hit = 0
    for start, w, _ in spikes:
        sl = slice(start, start + w)
        hit += np.abs(rep[sl] - clean[sl]).max() < 0.5 * np.abs(spiky[sl] - clean[sl]).max()
    assert hit >= 2, (hit, h.sensors[sid].evidence)


#: healthy rough-track passages where the skew test (health 1.2.0) gave left/right pairs
#: timing_skew (lags 0.5-1.6 ms against a noise sigma of 0.07-0.08 ms at 20 dB):
#: (layout, speed, irregularity, simulation seed, SNR, noise seed, pairs flagged by 1.2.0)
ROUGH_SKEWS = [
    ("L7", 40.0, "ore-high", 908, 20.0, 4008, 2),    # s62 0.96 ms, s65 0.54 ms
    ("L13", 40.0, "ore-high", 921, 20.0, 4021, 3),   # s64 -1.40, s65 -0.83, s66 1.64 ms
]


@pytest.mark.slow  # (dynamic simulations over rough track)
@pytest.mark.parametrize("lay,v,irr,seed,snr,nseed,before", ROUGH_SKEWS,
                         ids=[f"{a[0]}-{a[2]}-{a[3]}" for a in ROUGH_SKEWS])
def test_rough_track_lag_scatter_is_not_a_timing_skew(lay, v, irr, seed, snr, nseed, before):
    p = add_noise(base(seed, layout=lay, speed_mps=v, irregularity=irr), snr, nseed)
    h = assess(p)
    assert not [i for i, x in h.sensors.items() if "timing_skew" in x.reasons], flagged(h)
    if lay == "L7":
        # a skew well outside the pairs' scatter (there ~0.5 ms rms) is still found and
        # assigned on the same track
        sid = p.signals[0].id
        hf = assess(apply_faults(p, [f"skew:{sid}:5"], seed=1))
        assert hf.sensors[sid].use == "excluded", flagged(hf)
        assert "timing_skew" in hf.sensors[sid].reasons


def test_lag_spread_is_the_scatter_beyond_noise():
    from railrec.health import _lag_spread

    rng = np.random.default_rng(7)
    # smooth track: the other pairs' lags are noise only (sigma 1 sample): no spread in
    # nearly every draw, and never more than a fraction of the noise
    sp = [_lag_spread([(2 * k, 2 * k + 1, float(x), 1.0, 0.9)
                       for k, x in enumerate(rng.normal(0.0, 1.0, 5))], 0, 1)
          for _ in range(400)]
    assert np.mean(np.array(sp) == 0.0) > 0.9
    # rough track: a real scatter of 8 samples rms over noise 1 sample is seen (~8)
    sp = [_lag_spread([(2 * k, 2 * k + 1, float(x), 1.0, 0.9)
                       for k, x in enumerate(rng.normal(0.0, np.hypot(8.0, 1.0), 9))], 0, 1)
          for _ in range(400)]
    assert 6.0 < np.median(sp) < 10.0
    # the candidate pair's own lag, pairs sharing one of its sensors and uncorrelated pairs
    # do not count; fewer than two others give 0
    lags = [(0, 1, 50.0, 1.0, 0.9), (1, 3, 40.0, 1.0, 0.9), (4, 5, 30.0, 1.0, 0.2),
            (6, 7, 9.0, 1.0, 0.9), (8, 9, -9.0, 1.0, 0.9)]
    assert _lag_spread(lags, 0, 1) == pytest.approx(
        np.sqrt(81.0 - 1.0 * (1.0 + 2.0 * np.sqrt(2.0 / 2))))
    assert _lag_spread(lags[:4], 0, 1) == 0.0
