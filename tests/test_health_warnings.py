"""The health stage prints no numpy warning on users' consoles (issue #15 robustness): a
stop-and-go passage whose axle stands on a sensor made the timing test's time-scale estimate
divide by a clamped derivative energy ("RuntimeWarning: overflow encountered in divide",
health.py, ``tau``). The decisions must be what they were: the same passage assessed with
warnings silenced by numpy's own errstate gives the same decisions and repaired samples."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from railrec.health import assess
from railrec.simulate.faults import apply_faults
from railrec.simulate.layouts import layout_station
from railrec.simulate.scenario import simulate


def _stop_on_middle_sensor(layout: str) -> float:
    """``stop`` of the stop-and-go profile that puts the 2-axle wagon's second axle over the
    middle sensor position of ``layout`` (bench/bench_speed_profile.py, ``axle_on_sensor``)."""
    from railrec.simulate.catalog import load_vehicle
    from railrec.simulate.params import TrainModel

    offs = np.asarray(TrainModel([load_vehicle("wagon_2axle")], []).axle_offsets(), float)
    xs = np.unique(np.round([s.position_m for s in layout_station(layout, "load_cell").sensors], 9))
    k = int(np.argmin(np.abs(offs - 0.5 * offs[-1])))
    return float(xs[len(xs) // 2] - xs[0] - 0.5 * (xs[-1] - xs[0]) - 0.5 * offs[-1] + offs[k])


@pytest.fixture(scope="module")
def stop_and_go():
    stop = _stop_on_middle_sensor("L13")
    return simulate(vehicle="wagon_2axle", layout="L13", speed_mps=10.0, snr_db=20.0, seed=3,
                    profile=f"stop-and-go:stop={stop:.6f},dwell=20,decel=1,accel=0.8")


def _decisions(h):
    return ({i: (x.use, x.reasons, x.evidence) for i, x in h.sensors.items()},
            {i: a.tobytes() for i, a in h.repaired.items()})


def test_stop_and_go_passage_gives_no_warning(stop_and_go):
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # any warning fails the test
        with np.errstate(all="warn"):            # (whatever the caller's numpy settings)
            h = assess(stop_and_go)
    with np.errstate(all="ignore"):
        ref = assess(stop_and_go)
    assert _decisions(h) == _decisions(ref)


@pytest.mark.parametrize("fault", ["dead:{s}", "dead:{s}:mode=noise", "clip:{s}:0.6",
                                   "spikes:{s}", "hum:{s}", "drift:{s}", "gain:{s}:5",
                                   "gap:{s}", "skew:{s}:2"])
def test_faulty_stop_and_go_passage_gives_no_warning(stop_and_go, fault):
    sid = stop_and_go.signals[2].id
    p = apply_faults(stop_and_go, [fault.format(s=sid)], seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="warn"):
            h = assess(p)
    if not fault.startswith(("gain", "skew")):   # (+5 % / 2 ms: below this record's limit)
        assert h.sensors[sid].reasons  # the fault is still seen
