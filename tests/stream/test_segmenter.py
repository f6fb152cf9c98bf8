"""The passage segmenter on continuous streams: one passage per train, standard record held,
every sample exactly once, gaps, stream changes, long trains, noise-only streams."""

from __future__ import annotations

import numpy as np
import pytest

from railrec.errors import ConfigError
from railrec.stream.segmenter import Close, Data, Gap, Idle, Open, Segmenter, SegmenterConfig, StreamStart
from railrec.stream.source import Block
from tests.stream.streams import (CH4_AXLES, CH4_LOADS, T0_NS, Train, blocks, freight_axles,
                                  kinematic_stream, station)

FS = 2000.0


def run(st, bl, config=None):
    seg = Segmenter(st, config)
    ev = []
    for b in bl:
        ev += seg.feed(b)
    ev += seg.finish()
    return seg, ev


def passages(ev):
    """[(start, end, close event)] in order; checks Open/Close pairing."""
    out, cur = [], None
    for e in ev:
        if isinstance(e, Open):
            assert cur is None, "passage opened inside a passage"
            cur = e
        elif isinstance(e, Close):
            assert cur is not None and e.passage == cur.passage
            out.append((cur.start_index, e.end_index, e, cur))
            cur = None
    assert cur is None
    return out


def check_accounting(ev, data, first=0, gaps=None):
    """Idle + Data events reproduce the stream exactly, each index once, in order."""
    pieces = [e for e in ev if isinstance(e, (Idle, Data))]
    idx = first
    cols = []
    gap_at = {}
    for e in ev:
        if isinstance(e, Gap):
            gap_at[e.index] = e.missing
    for p in pieces:
        if idx in gap_at and p.first_index == idx + gap_at[idx]:
            idx += gap_at.pop(idx)
        assert p.first_index == idx, f"piece at {p.first_index}, expected {idx}"
        idx += p.data.shape[1]
        cols.append(p.data)
    got = np.concatenate(cols, axis=1)
    assert got.shape == data.shape
    assert np.array_equal(got, data)
    # Data events lie inside their passage
    cur = None
    for e in ev:
        if isinstance(e, Open):
            cur = [e.start_index, None]
        elif isinstance(e, Data):
            assert cur is not None and e.first_index >= cur[0]
        elif isinstance(e, Close):
            cur = None
        elif isinstance(e, Idle):
            assert cur is None, "idle samples while a passage is open"


def match(ps, truth):
    """Each train in exactly one passage that holds its standard record; no passage without one."""
    owner = []
    for t in truth:
        inside = [k for k, (s, e, *_r) in enumerate(ps) if s < t["std_end"] and e > t["std_start"]]
        assert len(inside) == 1, f"train {t} overlaps passages {[(ps[k][0], ps[k][1]) for k in inside]}"
        k = inside[0]
        s, e = ps[k][0], ps[k][1]
        assert s <= t["std_start"] and e >= t["std_end"], (
            f"passage [{s}, {e}) misses the standard record [{t['std_start']}, {t['std_end']})")
        owner.append(k)
    assert sorted(set(owner)) == list(range(len(ps))), "a passage without a train"
    return owner


MIX = [Train(speed=20, arrive_s=20),
       Train(speed=80, arrive_s=50, direction=-1),
       Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=1.0, arrive_s=70),
       Train(speed=40, arrive_s=210, direction=-1),
       Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=12, arrive_s=230, profile=[(8, 4.0)]),
       Train(speed=2.5, arrive_s=260)]


@pytest.fixture(scope="module")
def mix():
    st = station()
    data, truth = kinematic_stream(st, MIX, 300, fs=FS, noise=400, drift=800, offsets=2000, seed=3)
    return st, data, truth


def test_mix_one_passage_per_train_and_accounting(mix):
    st, data, truth = mix
    seg, ev = run(st, blocks(data, st, FS, size=1234))
    ps = passages(ev)
    match(ps, truth)
    check_accounting(ev, data)
    assert len(ps) == len(MIX)
    assert seg.stats["idle_samples"] + seg.stats["passage_samples"] == data.shape[1]
    # direction and a speed estimate that never exceeds the true speed by much (margins safe)
    for (s, e, c, o), t in zip(ps, truth):
        assert c.reason == "quiet"
        assert c.info["direction"] == t["direction"]
        assert c.info["speed_in_mps"] <= 1.25 * t["speed"] + 0.5


def test_block_size_does_not_change_the_passages(mix):
    st, data, truth = mix
    a = [(s, e) for s, e, *_ in passages(run(st, blocks(data, st, FS, size=997))[1])]
    b = [(s, e) for s, e, *_ in passages(run(st, blocks(data, st, FS, size=20000))[1])]
    assert a == b


@pytest.mark.parametrize("speed", [1.0, 3.0, 10.0, 30.0, 80.0])
@pytest.mark.parametrize("direction", [1, -1])
def test_standard_record_at_any_speed(speed, direction):
    st = station((56, 60, 64, 68, 72))  # L16: the widest layout
    dur = 30 + (52 / speed)
    tr = [Train(speed=speed, arrive_s=15, direction=direction)]
    data, truth = kinematic_stream(st, tr, dur, fs=FS, noise=600, seed=int(speed) + direction)
    _, ev = run(st, blocks(data, st, FS))
    ps = passages(ev)
    match(ps, truth)


def test_noise_and_drift_only_make_no_passage():
    st = station((64, 65))
    data, _ = kinematic_stream(st, [], 900, fs=FS, noise=500, drift=3000, offsets=5000, seed=11)
    seg, ev = run(st, blocks(data, st, FS, size=5000))
    assert passages(ev) == []
    assert seg.stats["idle_samples"] == data.shape[1]
    check_accounting(ev, data)


def test_stopped_train_is_one_passage_and_long_passages_are_cut():
    st = station()
    # the chapter-4 train brakes onto the site, stands 90 s, leaves slowly
    tr = [Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=6.0, arrive_s=20,
                profile=[(6.0, 0.0), (90.0, 0.0), (15.0, 4.0)])]
    data, truth = kinematic_stream(st, tr, 200, fs=FS, noise=400, drift=300, seed=5)
    _, ev = run(st, blocks(data, st, FS))
    ps = passages(ev)
    match(ps, truth)
    assert len(ps) == 1
    # the same with a 30 s cap: consecutive parts, linked, nothing between them
    _, ev = run(st, blocks(data, st, FS), {"max_duration_s": 30.0})
    ps = passages(ev)
    assert len(ps) >= 4
    for (s0, e0, c0, o0), (s1, e1, c1, o1) in zip(ps, ps[1:]):
        assert e0 == s1 and c0.reason == "max_duration"
        assert o1.first_part == o0.passage or o1.first_part == o0.first_part
        assert o1.part == o0.part + 1
    assert ps[0][0] <= truth[0]["std_start"] and ps[-1][1] >= truth[0]["std_end"]
    assert ps[-1][2].reason == "quiet"
    check_accounting(ev, data)


def test_long_freight_train_not_split():
    st = station((64, 66))
    tr = [Train(axles=freight_axles(20), loads=90e3, speed=3.0, arrive_s=10)]
    data, truth = kinematic_stream(st, tr, 150, fs=FS, noise=400, seed=2)
    _, ev = run(st, blocks(data, st, FS))
    match(passages(ev), truth)


def test_two_trains_separated_by_the_margins_never_share_a_passage():
    st = station()
    # 20 m/s: margins 15 m before + 25 m after ~ 2.5 s; the second train comes 3 s after
    # the first one's standard record ends
    first = Train(speed=20, arrive_s=10)
    gap_s = 3.0
    end_s = 10 + (10 + 3.6 + 10 + 21.56) / 20
    second = Train(speed=20, arrive_s=end_s + gap_s)
    data, truth = kinematic_stream(st, [first, second], 40, fs=FS, noise=300, seed=8)
    _, ev = run(st, blocks(data, st, FS))
    ps = passages(ev)
    assert len(ps) == 2
    match(ps, truth)


def test_gaps_are_reported_not_stitched():
    st = station()
    tr = [Train(speed=20, arrive_s=10), Train(speed=20, arrive_s=40)]
    data, truth = kinematic_stream(st, tr, 60, fs=FS, noise=300, seed=9)
    # a gap while idle (at 5 s) and one inside the second passage (1000 samples after its
    # standard record starts)
    g_in = truth[1]["std_start"] + 1000
    gaps = {10000: 777, g_in: 50}
    seg, ev = run(st, blocks(data, st, FS, size=3000, gaps=gaps))
    g = [e for e in ev if isinstance(e, Gap)]
    assert [(e.index, e.missing, e.in_passage) for e in g] == [
        (10000, 777, False), (g_in + 777, 50, True)]
    ps = passages(ev)
    assert len(ps) == 2
    assert ps[1][2].info["gaps"] == [[g_in + 777, 50]]
    check_accounting(ev, data)


def test_stream_change_closes_the_passage():
    st = station()
    data, truth = kinematic_stream(st, [Train(speed=10, arrive_s=5)], 8, fs=FS, noise=300, seed=1)
    bl = list(blocks(data, st, FS))
    other = Block(bl[0].channels, 1000.0, T0_NS, 0, data[:, :1000])
    seg, ev = run(st, bl + [other])
    ps = passages(ev)
    assert ps and ps[-1][2].reason == "stream_change"
    assert sum(isinstance(e, StreamStart) for e in ev) == 2


def test_bad_input():
    st = station()
    with pytest.raises(ConfigError, match="trigger: unknown key .nope."):
        Segmenter(st, {"nope": 1})
    with pytest.raises(ConfigError, match="off_sigma"):
        SegmenterConfig(on_sigma=4, off_sigma=5)
    seg = Segmenter(st)
    seg.feed(Block(("s62l",), FS, T0_NS, 0, np.zeros((1, 100))))
    with pytest.raises(ConfigError, match="before the end"):
        seg.feed(Block(("s62l",), FS, T0_NS, 50, np.zeros((1, 100))))
    with pytest.raises(ConfigError, match="not a sensor"):
        Segmenter(st).feed(Block(("zz",), FS, T0_NS, 0, np.zeros((1, 100))))


def test_physical_simulator_stream():
    """Passages of the vehicle-track simulator in a noisy, drifting stream (SNR 8 dB)."""
    from tests.stream.streams import simulated_stream

    specs = [{"vehicle": "manchester", "speed_mps": 20.0},
             {"train": "chapter4", "speed_mps": 30.0, "direction": -1},
             {"vehicle": "manchester", "carbody_mass_t": 10, "speed_mps": 60.0, "direction": -1}]
    st, data, truth = simulated_stream(specs, fs=1000.0, layout="L1", snr_db=8.0, drift=3.0)
    seg, ev = run(st, blocks(data, st, 1000.0, size=700))
    ps = passages(ev)
    match(ps, truth)
    assert len(ps) == len(specs)
    check_accounting(ev, data)
    for (s, e, c, o), t in zip(ps, truth):
        assert c.info["direction"] in (0, t["direction"])  # never wrong (0: unresolved)


def test_train_at_the_stream_start_is_flagged_short():
    st = station()
    data, truth = kinematic_stream(st, [Train(speed=20, arrive_s=0.2), Train(speed=20, arrive_s=30)],
                                   40, fs=FS, noise=300, seed=2)
    _, ev = run(st, blocks(data, st, FS))
    ps = passages(ev)
    assert len(ps) == 2
    assert ps[0][2].info["pre_margin_short"] is True and ps[1][2].info["pre_margin_short"] is False


def random_day(hours, fs, seed, stops=True):
    """Random traffic: vehicle mix, speeds 1-80 m/s log-uniform, both directions, braking and
    stopping trains, loads x0.5-2 (SNR ~8-20 dB over the standard records), headways above
    the margins; drift and offsets."""
    rng = np.random.default_rng(seed)
    kinds = [(np.array([0.0, 2.56, 19.0, 21.56]), 53.5e3), (CH4_AXLES, CH4_LOADS),
             (np.array([0.0, 9.0]), 39e3), (freight_axles(20), 90e3)]
    trains, t, total = [], 20.0, hours * 3600
    prev_v = 20.0
    while True:
        k = int(rng.integers(len(kinds)))
        v = float(np.exp(rng.uniform(np.log(1.0), np.log(80.0))))
        if k == 3:
            v = min(v, 25.0)
        ax, P = kinds[k]
        profile = []
        r = rng.uniform()
        if stops and r < 0.1 and v < 30:  # stops on the site for 30-120 s, leaves at 2-10 m/s
            profile = [(20.0 / v * 2, 0.0), (float(rng.uniform(30, 120)), 0.0),
                       (10.0, float(rng.uniform(2, 10)))]
        elif r < 0.2:  # brakes over the site to 60 %
            profile = [(30.0 / v, 0.6 * v)]
        t += 1.5 * (25.0 / prev_v + 15.0 / v) + 1.0 + float(rng.exponential(60.0))
        tr = Train(axles=ax, loads=np.asarray(P) * rng.uniform(0.5, 2.0), speed=v,
                   direction=int(rng.choice([-1, 1])), arrive_s=t, profile=profile)
        v_end = profile[-1][1] if profile else v
        length = (20 + 10 + ax[-1]) / max(min(v, v_end), 1.0)
        stop = sum(d for d, _ in profile)
        dur = length + stop + 5
        if t + dur + 30 > total:
            break
        trains.append(tr)
        t += dur
        prev_v = max(min(v, v_end), 1.0)
    return trains


def at_snr(st, trains, duration, fs, noise, seed):
    """Scale each train's loads so that its SNR (SPEC: signal power over its standard record /
    noise power) is drawn uniformly from 8-20 dB; returns (trains, SNRs in dB)."""
    rng = np.random.default_rng(seed + 100)
    clean, truth = kinematic_stream(st, trains, duration, fs=fs, noise=0, seed=seed)
    target = rng.uniform(8.0, 20.0, len(trains))
    for tr, t, want in zip(trains, truth, target):
        snr = 10 * np.log10(np.mean(clean[:, t["std_start"]:t["std_end"]] ** 2) / noise ** 2)
        tr.loads = np.asarray(tr.loads, float) * 10 ** ((want - snr) / 20)
    return trains, target


@pytest.mark.parametrize("seed", [1, 2])
def test_random_traffic(seed):
    st = station((60, 63, 66))
    fs = 1000.0
    trains, snr = at_snr(st, random_day(0.5, fs, seed, stops=False), 1800, fs, 800.0, seed)
    data, truth = kinematic_stream(st, trains, 1800, fs=fs, noise=800, drift=1500, offsets=3000,
                                   seed=seed)
    seg, ev = run(st, blocks(data, st, fs, size=1000))
    ps = passages(ev)
    owner = match(ps, truth)  # 0 missed, 0 split, 0 merged, 0 false; standard records held
    assert len(ps) == len(trains) >= 8
    check_accounting(ev, data)


@pytest.mark.slow
def test_random_traffic_long():
    st = station((60, 63, 66))
    fs = 1000.0
    trains, snr = at_snr(st, random_day(2.0, fs, 7, stops=False), 2 * 3600, fs, 800.0, 7)
    data, truth = kinematic_stream(st, trains, 2 * 3600, fs=fs, noise=800, drift=3000,
                                   offsets=3000, seed=7)
    seg, ev = run(st, blocks(data, st, fs, size=4000))
    ps = passages(ev)
    match(ps, truth)
    assert len(ps) == len(trains)
    check_accounting(ev, data)


def test_stop_with_no_axle_near_the_sensors():
    st = station((60, 63, 66))
    # 80-axle freight train braking from 2.3 m/s: it stands 55 s with the 10.2 m gap between
    # the bogies of its first wagon over the sensors, then leaves
    tr = [Train(axles=freight_axles(20), loads=90e3, speed=2.28, arrive_s=10,
                profile=[(17.56, 0.0), (54.7, 0.0), (10.0, 7.26)])]
    data, truth = kinematic_stream(st, tr, 200, fs=1000.0, noise=800, seed=2)
    seg, ev = run(st, blocks(data, st, 1000.0))
    ps = passages(ev)
    assert len(ps) == 1
    match(ps, truth)
    # held by the standing train's static load (the axle 2 m off the first sensor), after the
    # entry and exit speeds said it stops within the axle gap
    assert seg.stats["stops_predicted"] >= 1 and seg.stats["standing_loads"] >= 1
    check_accounting(ev, data)
    # without the standing hold: split (the failure this guards against)
    _, ev = run(st, blocks(data, st, 1000.0), {"stand_sigma": 0})
    assert len(passages(ev)) == 2


@pytest.mark.parametrize("v, v_end", [(3.0, 1.2), (2.0, 0.8)])
def test_braking_train_that_leaves_is_not_held_open(v, v_end):
    """A 2-axle wagon braking over the site (its exit speed says it would stop within the axle
    gap) that rolls on and leaves: no steady static load stays, so its passage is not held
    (drift and offsets on every channel); the next train 30 s after its margins is its own."""
    st = station((60, 63, 66))
    ramp = 30.0 / v
    tr = [Train(axles=np.array([0.0, 9.0]), loads=60e3, speed=v, arrive_s=10,
                profile=[(ramp, v_end)]),
          Train(speed=20, arrive_s=10 + ramp + 45 / v_end + 30)]
    data, truth = kinematic_stream(st, tr, tr[1].arrive_s + 20, fs=1000.0, noise=800,
                                   drift=1500, offsets=3000, seed=4)
    seg, ev = run(st, blocks(data, st, 1000.0))
    ps = passages(ev)
    assert len(ps) == 2
    match(ps, truth)
    assert seg.stats["stops_predicted"] >= 1 and seg.stats.get("standing_loads", 0) == 0
    check_accounting(ev, data)


def test_noise_rising_under_an_open_passage_does_not_hold_it_open():
    """The site's noise rises 11 dB (x3.5) in 20 s while a slow train is on the site (the 24 h
    simulated day's merges): the passage still ends after the train, the next train is its own
    passage. Without tracking the noise inside the passage (noise_rise_max=1) it never ends."""
    st = station()
    trains = [Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=1.5, arrive_s=30),
              Train(speed=20, arrive_s=150)]
    data, truth = kinematic_stream(st, trains, 200, fs=FS, noise=0, seed=5)
    t = np.arange(data.shape[1]) / FS
    sigma = 300.0 * np.clip(1 + (t - 40) / 20 * 2.5, 1, 3.5)
    data += np.random.default_rng(9).standard_normal(data.shape) * sigma
    seg, ev = run(st, blocks(data, st, FS, size=1000))
    ps = passages(ev)
    match(ps, truth)
    assert len(ps) == 2 and all(c.reason == "quiet" for _s, _e, c, _o in ps)
    check_accounting(ev, data)
    seg, ev = run(st, blocks(data, st, FS, size=1000), {"noise_rise_max": 1.0})
    assert len(passages(ev)) == 1  # the failure this guards against


def test_passages_separated_by_index_gaps_are_whole_and_not_held_open(mix):
    """A --skip-idle replay sends only the passages, idle time as index gaps: each passage then
    ends with a gap right after its quiet end. They are not flagged as cut short
    (post_margin_held), and the baseline is taken again after each long gap (drift moved it:
    the old baseline held passages open to the next gap)."""
    st, data, truth = mix
    ps = passages(run(st, blocks(data, st, FS, size=1234))[1])
    ch = tuple(s.id for s in st.sensors)
    pieces = []
    for s, e, *_ in ps:  # only the passages, at their stream indices, in 0.1 s frames
        pieces += [Block(ch, FS, T0_NS, a, data[:, a:min(a + 200, e)]) for a in range(s, e, 200)]
    _, ev = run(st, pieces)
    ps2 = passages(ev)
    assert len(ps2) == len(ps)
    match(ps2, truth)  # one passage per train, each standard record held
    for (s, e, *_), (s2, e2, c, _o) in zip(ps, ps2):
        assert s2 == s and e - 2 * FS <= e2 <= e, ((s, e), (s2, e2))  # ends in its own piece
    # the last one is cut by the end of the stream (its detector saw activity 8.6 s later than
    # the first run's in its tail, so it is not known to be whole); the others are
    assert all(c.info["post_margin_held"] for _s, _e, c, _o in ps2[:-1])
    assert ps2[-1][2].reason == "end"



def _detector_state(st, data, upto):
    """Baseline and noise scale per channel of a segmenter fed ``data[:, :upto]``."""
    seg = Segmenter(st)
    for b in blocks(data[:, :upto], st, FS, size=1000):
        seg.feed(b)
    d = seg.detector_state()
    return np.array(d["baseline"]), np.array(d["noise"])


@pytest.mark.parametrize("stale_offset", [False, True])
def test_stray_windows_after_a_slow_departure_do_not_extend_the_passage(stale_offset):
    """The 2 h stop-heavy simulated day's merge (docs/replay.md, record3): after a slow train,
    single windows between ``off_sigma`` and ``on_sigma`` at one position (noise read against a
    scale a little low) must neither renew the passage's end nor give its exit speed (a pair of
    a noise window and a real last axle gives a speed far below the train's, clipped to v_min:
    25 m / 1 m/s of margin, long enough for the next stray window, until the next train merged
    in). Each stray window's mean is set to 6.5 of the detector's own noise units off its
    baseline (as read at the train's end). ``stale_offset``: before them, a steady offset of
    -6 noise units on one channel for 8 s after the train (a baseline re-learnt only after the
    standing hold let go, as in that day; its noise peaks above on_sigma still renew the end,
    and the exit speed is then v_min: the strays must not extend that 25 s margin)."""
    st = station()
    noise = 400.0
    W = int(0.01 * FS)
    first = Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=5.0, arrive_s=10)
    # its last axle is 10 m past the last sensor (std_end) at t_end
    t_end = 10 + (10 + 3.6 + 10 + 47.25) / 5.0
    second = Train(speed=20, arrive_s=t_end + 75.0)
    data, truth = kinematic_stream(st, [first, second], t_end + 90, fs=FS, noise=noise, seed=12)
    base, scale = _detector_state(st, data, int(t_end * FS) // 1000 * 1000)
    strays = [t_end + 1.5, t_end + 16.5, t_end + 34.0, t_end + 52.0, t_end + 70.0]
    if stale_offset:
        a, b = int((t_end - 2.0) * FS), int((t_end + 6.0) * FS)
        data[5, a:b] -= 6.0 * scale[5]
        strays = [t_end + 6.0 + d for d in (15.0, 33.0, 51.0, 68.0)]
    for k, t in enumerate(strays):
        c = (2 * k + 1) % data.shape[0]  # one channel at one position each time
        i = int(round(t * FS)) // W * W
        data[c, i:i + W] += base[c] + 6.5 * scale[c] - data[c, i:i + W].mean()
    seg, ev = run(st, blocks(data, st, FS, size=1000))
    ps = passages(ev)
    assert len(ps) == 2, [(s, e, c.info["speed_out_mps"]) for s, e, c, _o in ps]
    match(ps, truth)
    check_accounting(ev, data)
    c = ps[0][2]
    if stale_offset:
        # renewed by the offset's peaks up to its end, then 25 m / v_min + 0.25 s
        assert ps[0][1] <= int((t_end + 6.0 + 25.25 + 0.5) * FS)
    else:
        # ends within the margin of the train's real exit (25 m / 5 m/s + 0.25 s after the
        # last axle left), not 25 m / 1 m/s after a stray window
        assert c.info["speed_out_mps"] >= 2.5
        assert ps[0][1] <= truth[0]["std_end"] + 8.0 * FS


def _events_with_feed_end(st, bl, stepwise=False):
    """Events of a run and, per Close, the end index of the block whose feed returned it;
    ``stepwise``: without the early close (the close decided by the 0.5 s step only)."""
    seg = Segmenter(st)
    if stepwise:
        seg._early_close = lambda out: None
    ev, at = [], {}
    for b in bl:
        new = seg.feed(b)
        for e in new:
            if isinstance(e, Close):
                at[e.passage] = b.first_index + b.n
        ev += new
    ev += seg.finish()
    return ev, at


def _same_events(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert type(x) is type(y)
        if isinstance(x, (Idle, Data)):
            assert x.first_index == y.first_index and np.array_equal(x.data, y.data)
        else:
            assert x == y


def test_quiet_close_is_decided_as_soon_as_its_end_is_received(mix):
    """The quiet end of a passage is decided from the first block that holds it (plus the
    window it falls in), not at the next 0.5 s step of the detector (<= 0.5 s of recorder
    latency won, docs/recording.md "What the 2 s target allows"); every event (passages,
    idle pieces, their samples) is exactly that of the step-wise close."""
    st, data, truth = mix
    W = int(0.01 * FS)
    ev, at = _events_with_feed_end(st, blocks(data, st, FS, size=100))
    ev_step, at_step = _events_with_feed_end(st, blocks(data, st, FS, size=100), stepwise=True)
    closes = [e for e in ev if isinstance(e, Close)]
    assert len(closes) == len(MIX) and all(c.reason == "quiet" for c in closes)
    delay = [at[c.passage] - c.end_index for c in closes]
    delay_step = [at_step[c.passage] - c.end_index for c in closes]
    assert all(0 <= d <= W + 100 for d in delay), delay
    assert max(delay_step) > W + 100  # the step-wise close waits for the step (up to 0.5 s)
    # the events are those of the step-wise close, and of other block sizes
    _same_events(ev, ev_step)
    check_accounting(ev, data)
    ev_big, _ = _events_with_feed_end(st, blocks(data, st, FS, size=1234))
    assert [(s, e) for s, e, *_ in passages(ev_big)] == [(s, e) for s, e, *_ in passages(ev)]


@pytest.mark.parametrize("seed", [1])
def test_early_close_gives_the_events_of_the_step_wise_close_on_random_traffic(seed):
    """Random traffic (stops, braking, freight, drift): identical events with and without the
    early close, in 0.05 s blocks."""
    st = station((60, 63, 66))
    fs = 1000.0
    trains, _snr = at_snr(st, random_day(0.5, fs, seed), 1800, fs, 800.0, seed)
    data, truth = kinematic_stream(st, trains, 1800, fs=fs, noise=800, drift=1500, offsets=3000,
                                   seed=seed)
    ev, at = _events_with_feed_end(st, blocks(data, st, fs, size=50))
    ev_step, _ = _events_with_feed_end(st, blocks(data, st, fs, size=50), stepwise=True)
    _same_events(ev, ev_step)
    match(passages(ev), truth)
    check_accounting(ev, data)


@pytest.mark.parametrize("drift_sigma", [0.0, -7.0, 7.0])
def test_stop_and_go_passage_ends_soon_after_the_train_leaves(drift_sigma):
    """The slack after stop-and-go trains (docs/replay.md, seg8): the chapter-4 train brakes
    onto the site, stands 2 min (an axle 0.6 m off the middle sensors: ~50 noise units there,
    below 10 % of their peak, so re-baselined as drift after 10 s of stillness) and leaves at
    4 m/s; ``drift_sigma``: that channel's offset drifts by so many noise units while the
    train stands on it (not learnable under a load). After the departure the channel reads
    its pre-train level (plus the drift) against a baseline learnt under the train: ~50 noise
    units off, still. Until seg8 its windows renewed the passage's end and, as the last
    activity of its position, gave an exit speed of 0.1 m/s (v_min: 25.25 s of margin) until
    it was re-baselined after 10 s of stillness: the passage ended 38 s after the standard
    record and the next train, 30 s behind, merged in. Now a still channel near the level it
    had when the passage opened is re-learnt at once, and the passage ends within the 25 m
    margin of the real exit."""
    st = station()
    first = Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=6.0, arrive_s=20,
                  profile=[(6.0, 0.0), (120.0, 0.0), (15.0, 4.0)])
    std_end = 166.7125  # s (first's standard record end, asserted below)
    second = Train(speed=20, arrive_s=std_end + 30.0)
    data, truth = kinematic_stream(st, [first, second], std_end + 60, fs=FS, noise=400, seed=7)
    assert truth[0]["std_end"] == int(std_end * FS)
    t = np.arange(data.shape[1]) / FS
    data[2] += drift_sigma * 400 / np.sqrt(0.01 * FS) * np.clip((t - 30) / 110, 0, 1)
    seg, ev = run(st, blocks(data, st, FS))
    ps = passages(ev)
    assert len(ps) == 2, [((s - truth[0]["std_end"]) / FS, (e - truth[0]["std_end"]) / FS,
                           c.info["speed_out_mps"]) for s, e, c, _o in ps]
    match(ps, truth)
    check_accounting(ev, data)
    # 25 m / min(v_in 3.7, v_out >= 3) + 0.25 s after the last axle's activity, which is
    # ~2.5 s before the standard record's end (10 m past the last sensor at 4 m/s)
    assert ps[0][1] <= truth[0]["std_end"] + 8.0 * FS
    assert ps[0][2].info["speed_out_mps"] >= 3.0
    assert seg.stats["stale_rebased"] >= 1
