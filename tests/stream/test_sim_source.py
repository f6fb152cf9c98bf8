"""sim: source — spec, determinism, physics against the simulator's reference, ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from railrec.errors import SourceError
from railrec.simulate.layouts import layout_station
from railrec.stream.source import open_source
from railrec.stream.sources.sim import parse_sim_spec, read_truth

ST = layout_station("L7")
START = "2025-12-06T00:00:00Z"


def _run(spec, tmp_path=None):
    src = open_source(spec, ST)
    if tmp_path is not None:
        src.attach(tmp_path)
    blocks = list(src.blocks())
    return src, blocks


def test_spec_options_and_errors():
    o = parse_sim_spec("sim:")
    assert o["seed"] == 0 and o["fs"] == 2000 and o["snr_db"] == (8, 20) and o["rate"] == 1
    o = parse_sim_spec("sim:?seed=3&snr=12&rate=max&duration=60&mix=stop:1,wagon:0")
    assert o["snr_db"] == (12, 12) and math.isinf(o["rate"]) and o["duration_s"] == 60
    assert o["mix"] == {"stop": 1.0, "wagon": 0.0}
    for bad, match in [("sim:?foo=1", r"unknown option\(s\) \['foo'\]"),
                       ("sim:?seed=-1", "seed='-1' must be >= 0"),
                       ("sim:?seed=1.5", "must be an integer"),
                       ("sim:?snr=20-8", "LO <= HI"),
                       ("sim:?mix=tram:1", "mix kind 'tram'"),
                       ("sim:?mix=wagon:0", "all 0"),
                       ("sim:?rate=0", "rate='0' must be > 0"),
                       ("sim:?start=noon", "not an ISO 8601"),
                       ("sim:seed=1", None)]:
        if match is None:
            parse_sim_spec(bad)
            continue
        with pytest.raises(SourceError, match=match):
            parse_sim_spec(bad)
    with pytest.raises(SourceError, match="options go after"):
        parse_sim_spec("sim:fast")


def test_speed_profile_stops_and_inverts():
    from railrec.simulate.profile import SpeedProfile

    p = SpeedProfile.stop_and_go(10.0, 50.0, 120.0, 0.5, 12.0)
    t = np.array([0.0, 5.0, 10.0, 11.0, 60.0, 130.0, 200.0])
    s = p.position(t)
    assert s[0] == 0 and s[2] == pytest.approx(50.0) and s[3] == s[4] == pytest.approx(50.0)
    assert np.all(np.diff(s) >= -1e-9)
    assert p.speed(np.array([60.0]))[0] == pytest.approx(0.0, abs=1e-9)
    for d in (1.0, 25.0, 49.0, 60.0, 500.0):
        assert p.position(np.array([p.time_at(d)]))[0] == pytest.approx(d, rel=1e-9)
    assert p.time_at(50.0) == pytest.approx(10.0)       # reached when braking ends
    assert p.time_at(50.001) > 130.0                    # only after the dwell
    with pytest.raises(Exception, match="speed .* < 0"):
        SpeedProfile(5.0, ((10.0, -1.0),))


def test_influence_table_matches_the_simulators_quasi_static_response():
    """Reference: simulate.response.single_load_response(method='quasi_static')."""
    from railrec.simulate.engine import Probe
    from railrec.simulate.params import TrackParams
    from railrec.simulate.profile import InfluenceTable
    from railrec.simulate.response import single_load_response

    tp = TrackParams()
    probes = [Probe("pad_force", 37.8, "left"), Probe("pad_force", 37.8, "right"),
              Probe("strain", 38.1, "left")]
    ref = single_load_response(tp, probes, "left", 20.0, fs_out=2000.0, load_N=1e5,
                               method="quasi_static")
    tab = InfluenceTable(tp, probes)
    got = tab.response(ref.load_x[None, :], np.array([[1e5, 0.0]]))
    for i in range(3):
        peak = np.max(np.abs(ref.probes[i]))
        assert np.max(np.abs(got[i] - ref.probes[i])) < 1e-4 * peak


def test_same_seed_same_stream_and_values_are_float32(tmp_path):
    spec = f"sim:?seed=5&rate=max&duration=30&headway=5&gap=2&start={START}"
    _, a = _run(spec)
    _, b = _run(spec)
    _, c = _run(spec.replace("seed=5", "seed=6"))
    da = np.concatenate([x.data for x in a], axis=1)
    assert da.shape == (6, 60000)
    np.testing.assert_array_equal(da, np.concatenate([x.data for x in b], axis=1))
    assert not np.array_equal(da, np.concatenate([x.data for x in c], axis=1))
    np.testing.assert_array_equal(da, da.astype(np.float32).astype(np.float64))
    assert [x.first_index for x in a] == list(range(0, 60000, 2000))
    assert {x.t0_ns for x in a} == {1764979200 * 10**9}


def test_truth_ranges_hold_the_trains_and_idle_is_noise(tmp_path):
    src, blocks = _run(f"sim:?seed=2&rate=max&duration=900&headway=40&gap=10&snr=14&drift=0"
                       f"&start={START}", tmp_path)
    data = np.concatenate([b.data for b in blocks], axis=1)
    params, trains = read_truth(src.truth_path)
    assert src.truth_path.parent == tmp_path / ST.name
    assert params["fs"] == 2000 and params["channels"] == ST.ids
    assert len(trains) >= 5
    # completed trains, plus one cut by the end of the stream (flagged)
    assert len([t for t in trains if "cut_by_stream_end_index" not in t]) == src.trains_done
    busy = np.zeros(data.shape[1], bool)
    for tr in trains:
        a, b = tr["active_index"]
        busy[a:b] = True
    noise = np.std(data[:, ~busy], axis=1)
    for tr in trains:
        if "cut_by_stream_end_index" in tr:
            assert tr["active_index"][0] < tr["cut_by_stream_end_index"] <= data.shape[1]
            continue
        a, b = tr["active_index"]
        r0, r1 = tr["record_index"]
        assert a <= r0 < r1 <= b
        # the axles load the sensors: the peak of every channel is far above the noise
        assert np.all(np.max(data[:, r0:r1], axis=1) > 6 * noise)
        # and nothing of the train is outside its active range
        assert tr["axle_count"] == len(tr["axle_positions_m"]) == len(tr["static_wheel_loads_N"]["left"])
    for t1, t2 in zip(trains, trains[1:]):
        assert t2["active_index"][0] - t1["active_index"][1] >= 10 * 2000   # the gap option
    idle = data[:, ~busy]
    # idle is white noise around a constant offset (drift=0): no train energy leaks out
    resid = idle - idle.mean(axis=1, keepdims=True)
    kurt = np.mean(resid**4, axis=1) / np.mean(resid**2, axis=1) ** 2
    assert np.all(np.abs(kurt - 3) < 0.2)


def test_mix_kinds_are_what_the_truth_says(tmp_path):
    src, blocks = _run(f"sim:?seed=4&rate=max&duration=1500&headway=10&gap=5&snr=20"
                       f"&mix=freight:1,stop:1&start={START}", tmp_path)
    _, trains = read_truth(src.truth_path)
    kinds = {tr["kind"] for tr in trains}
    assert kinds == {"freight", "stop"}
    for tr in trains:
        if tr["kind"] == "freight":
            assert tr["axle_count"] == 80
        else:
            assert tr["axle_count"] == 12 and 60 <= tr["dwell_s"] <= 240
            # standing on the site: the record lasts longer than the dwell
            r0, r1 = tr["record_index"]
            assert (r1 - r0) / 2000 > tr["dwell_s"]
            assert any(ph["v_mps"] < 1e-6 for ph in tr["speed_profile"])


def test_close_ends_the_stream_and_realtime_paces():
    import threading
    import time

    src = open_source(f"sim:?seed=1&rate=1&block=0.1&start={START}", ST)
    got = []

    def run():
        for b in src.blocks():
            got.append((time.monotonic(), b.end_index))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    while len(got) < 5:
        time.sleep(0.02)
    src.close()
    th.join(10)
    assert not th.is_alive()
    # real time: stream time advances with wall time (ratio, not an absolute time)
    (w0, i0), (w1, i1) = got[1], got[-1]
    assert (i1 - i0) / 2000 == pytest.approx(w1 - w0, rel=0.5)
