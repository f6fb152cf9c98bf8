"""FDA 1.4.5: per-position crossing times refined at each axle's own speed (issue #15).

Real simulated passages (``railrec.simulate.simulate``, the bench's stop-and-go profile: the
chapter-4 train's middle stops over the middle of L3, 20 s standing, 12 m/s cruising, 8 dB).
Axles 7-10 cross L3 at 2-3.7 m/s while FDA's coarse speed is 5.9 m/s: FDA 1.4.4 smoothed and fit
their pulses with windows of a third of the track length (1 m at v0), and their speed errors
over noise draws had 1.7-3.0 x the Cramér-Rao bound (``bench_speed_profile.axle_speed_crb``);
axle 8 was 2.31 % off in the bench's passage (seed 3). The comparison runs both refinements
in one process (``OWN_SPEED_POLISH`` = 1e9 turns the new step off: FDA 1.4.4's path).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from railrec.simulate import simulate
from railrec.simulate.scenario import add_noise

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_speed_profile import VEHICLES  # noqa: E402

PROFILE = "stop-and-go:stop=0.000000,dwell=20,decel=1,accel=0.8"


def _clean(cruise: float = 12.0, seed: int = 3):
    return simulate(layout="L3", speed_mps=cruise, snr_db=None, seed=seed, profile=PROFILE,
                    **VEHICLES["chapter4"])


def _errors(p, vt: np.ndarray) -> np.ndarray:
    from railrec.analyzers.fda import FDA

    s = FDA().run(p).summary
    assert s["axle_count"] == len(vt)
    est = np.array([np.nan if v is None else v for v in s["axle_speeds_mps"]], float)
    return 100.0 * (est - vt) / vt


def test_bench_passage_every_axle_within_2_percent():
    clean = _clean()
    vt = np.asarray(clean.truth["axle_speeds_mps"], float)
    e = _errors(add_noise(clean, 8.0, 3), vt)      # == simulate(..., snr_db=8, seed=3)
    assert not np.any(clean.truth["axle_stopped_on_layout"])
    assert np.nanmax(np.abs(e)) <= 2.0, np.round(e, 2)


def test_slow_axles_closer_to_the_truth_than_with_the_coarse_windows(monkeypatch):
    import railrec.analyzers.fda as fda

    clean = _clean()
    vt = np.asarray(clean.truth["axle_speeds_mps"], float)
    slow = np.abs(vt.max() * 0.85 / vt - 1.0) > 0.25          # axles 7-10 (2.0-3.7 m/s)
    assert slow.sum() >= 3
    noisy = [add_noise(clean, 8.0, 600 + k) for k in range(6)]
    new = np.array([_errors(p, vt) for p in noisy])
    monkeypatch.setattr(fda, "OWN_SPEED_POLISH", 1e9)
    old = np.array([_errors(p, vt) for p in noisy])
    rms = lambda e: float(np.sqrt(np.nanmean(e[:, slow] ** 2)))  # noqa: E731
    # the other axles: the same windows (their middle speeds move by < 0.01 % through the
    # neighbours' acceleration in the chord-to-middle step)
    np.testing.assert_allclose(new[:, ~slow], old[:, ~slow], rtol=0, atol=0.01)
    assert rms(new) < 0.8 * rms(old), (rms(new), rms(old))


@pytest.mark.parametrize("speed", [10.0, 40.0])
def test_constant_speed_never_takes_the_new_step(speed, monkeypatch):
    from railrec.analyzers.fda import FDA

    calls = []
    orig = FDA._polish_own_speeds

    def spy(self, *a, **k):
        calls.append(1)
        return orig(self, *a, **k)

    monkeypatch.setattr(FDA, "_polish_own_speeds", spy)
    p = simulate(layout="L3", speed_mps=speed, snr_db=8.0, seed=1, **VEHICLES["chapter4"])
    assert FDA().run(p).summary["axle_count"] == p.truth["axle_count"]
    assert calls == []
