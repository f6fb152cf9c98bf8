"""Axle counts of a train that stood loaded on the site (issue #15: an axle standing on a sensor).

One real simulated passage per mechanism (``railrec.simulate.simulate`` with the bench's
stop-and-go profile: the train's middle axle stands exactly on the layout's middle sensor for
20 s), FDA and TDA as installed. Before FDA 1.4.3 every one of these counted wrong:

* the stand's plateaus: a position carrying load while the train stands sees the load's arrival
  and departure as pulses of their own (L7 4-axle: 5 of 4; L13 chapter-4 train: 7 of 12, its
  middle positions saw 20 pulses each); the positions free of load see each axle once;
* the coarse speed from the outermost positions' correlation over the whole record: the plateau
  dominates it (a 2-axle wagon at 3.8 m/s: 1.3 m/s; the chapter-4 train on L3 at 1-7 m/s:
  0.5 m/s), so the windows were far too long and bogies merged (2 of 12);
* the model-based resolution of merged axles (meant for low-bandwidth measurement chains)
  started because the plateau made the aligned mean's bandwidth low (L3 2-axle: 1 of 2).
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


def _stood(layout: str, vehicle: str, seed: int = 1):
    spec = VEHICLES[vehicle]
    prof = f"stop-and-go:stop={stop_on_sensor(spec, layout):.6f},dwell=20,decel=1,accel=0.8"
    return simulate(layout=layout, speed_mps=10.0, snr_db=20.0, seed=seed, profile=prof, **spec)


def _fda(p):
    from railrec.analyzers.fda import FDA

    f = FDA()
    return f, f.run(p)


@pytest.mark.parametrize("layout,vehicle", [("L7", "4-axle"), ("L13", "chapter4")])
def test_fda_counts_on_the_positions_free_of_the_standing_load(layout, vehicle):
    p = _stood(layout, vehicle)
    f, r = _fda(p)
    n = p.truth["axle_count"]
    assert r.summary["axle_count"] == n
    assert r.estimates["crossing_time_method"].endswith(":standing_free_positions")
    # still not a confident result: the loaded positions' times are matched, not measured
    assert "stopped" in r.quality and r.verdict == "uncertain"
    # the free positions' times are the axles' crossings (within 60 ms at 1-7 m/s)
    from railrec.analyzers.tda_kernels import standing_intervals, standing_loads

    X, fs, t_off = f._raw
    load = standing_loads(X, fs, standing_intervals(X, fs))
    ids = [g for g in sorted({s.sensor.position_m: s.sensor.id for s in p.signals
                              if s.sensor.id.endswith("l")}.items())]
    free = [sid for (x, sid), ld in zip(ids, load) if ld < 0.1]
    assert free and len(free) < len(ids)
    for sid in free:
        est = np.asarray(r.estimates[f"axle_times_s/{sid}"], float)
        assert np.max(np.abs(est - np.asarray(p.truth["axle_times_s"][sid]))) < 0.06


def test_fda_coarse_speed_of_a_stood_train_from_its_moving_stretches():
    p = _stood("L7", "2-axle")          # axle 1 stands on s65, axle 2 crosses at 3.79 m/s
    f, r = _fda(p)
    v = np.asarray(p.truth["axle_speeds_mps"], float)
    moving = v[v > 0]
    assert 0.5 * moving.min() <= f._v0 <= 2.0 * moving.max()     # was 1.33 m/s
    assert r.summary["axle_count"] == p.truth["axle_count"]      # was 3 of 2


def test_fda_no_merged_axle_resolution_for_a_stood_train():
    p = _stood("L3", "2-axle")
    f, r = _fda(p)
    assert r.estimates["crossing_time_method"] != "resolve"
    assert r.summary["axle_count"] == p.truth["axle_count"]      # was 1 of 2 (resolve)
    assert "stopped" in r.quality and r.verdict == "uncertain"


def test_standing_loads_kernel():
    from railrec.analyzers.tda_kernels import standing_loads

    fs = 100.0
    x = np.zeros((3, 1000))
    x[0, 200:800] = 1.0          # loaded through the stand
    x[1, 100:150] = 1.0          # a pulse before it, idle while standing
    x[2, 300:700] = 0.05         # a little load, range from a pulse
    x[2, 900:910] = 1.0
    ld = standing_loads(x, fs, [(3.0, 6.0)])
    assert ld[0] == pytest.approx(1.0) and ld[1] == 0.0 and ld[2] == pytest.approx(0.05)
    assert np.all(standing_loads(np.zeros((2, 100)), fs, [(0.1, 0.5)]) == 0.0)
    assert np.all(standing_loads(x, fs, []) == 0.0)


def test_constant_speed_passage_takes_none_of_the_stood_paths():
    p = simulate("manchester", layout="L7", speed_mps=20.0, snr_db=20.0, seed=1)
    f, r = _fda(p)
    assert f._stood == [] and r.verdict is None and r.quality == []
    assert "standing" not in r.estimates["crossing_time_method"]


@pytest.mark.parametrize("layout,vehicle,before", [("L3", "chapter4", 0), ("L7", "chapter4", 10)])
def test_tda_counts_on_the_positions_free_of_the_standing_load(layout, vehicle, before):
    """TDA (1.2.2): its one-delay correlations and stack mix the standing load into every lag
    (``before``: the count of TDA 1.2.1); each free position's own pulses count the axles."""
    from railrec.analyzers.tda import TDA

    p = _stood(layout, vehicle)
    r = TDA().run(p)
    assert r.summary["axle_count"] == p.truth["axle_count"] != before
    assert r.summary["count_method"] == "standing_free_positions"
    assert "stopped" in r.quality and r.verdict in ("uncertain", "failed")
    ref = r.estimates["reference"]
    est = np.sort(np.asarray(r.estimates["axle_times_s"], float))
    assert np.max(np.abs(est - np.sort(p.truth["axle_times_s"][ref]))) < 0.06


@pytest.mark.parametrize("layout,vehicle", [("L3", "2-axle"), ("L13", "4-axle")])
def test_a_stand_is_found_at_8_db(layout, vehicle):
    """``standing_intervals`` compared a block mean's distance from the idle level with 6 noise
    sigmas of one sample: at SNR 8 dB that exceeds a standing axle's whole load, no stand was
    found and FDA 1.4.2 counted these passages wrong with verdict ``ok`` (1 of 2, 1 of 4). Now the
    block mean's standard error: the stand is found, the count is never presented as certain."""
    from railrec.analyzers.tda import extract
    from railrec.analyzers.tda_kernels import standing_intervals

    spec = VEHICLES[vehicle]
    prof = f"stop-and-go:stop={stop_on_sensor(spec, layout):.6f},dwell=20,decel=1,accel=0.8"
    p = simulate(layout=layout, speed_mps=10.0, snr_db=8.0, seed=1, profile=prof, **spec)
    inp = extract(p)
    (a, b), = standing_intervals(inp.x, inp.fs)
    t0, t1 = p.truth["stop_and_go"]["stop_time_s"]
    assert a <= t0 + 0.5 and b >= t1 - 0.5 and b - a < (t1 - t0) + 3.0
    f, r = _fda(p)
    assert "stopped" in r.quality
    assert r.summary["axle_count"] == p.truth["axle_count"] or r.verdict == "uncertain"
