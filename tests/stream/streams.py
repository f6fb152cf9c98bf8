"""Continuous test streams: trains moving over a station, noise, drift, gaps.

Two builders:

- :func:`kinematic_stream` moves trains (axle offsets, loads, any speed profile: constant,
  braking, stopping on the site and leaving) over the station and evaluates the quasi-static
  rail-pad influence line of ``tests.synthetic`` (fast; every kind of motion);
- :func:`simulated_stream` concatenates passages of the physical simulator
  (``railrec.simulate.simulate``) with noise gaps between them.

Both return the stream (channels x samples, SI units) and the ground truth of every train:
the stream indices of its SPEC standard record (first axle 10 m before the first sensor in
the direction of travel, to the last axle 10 m past the last).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from railrec.station import Sensor, Station
from railrec.stream.source import Block
from tests.synthetic import MANCHESTER_AXLES, pad_influence

PITCH = 0.6
T0_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z
CH4_AXLES = np.array([0, 2.15, 5.25, 7.40, 10.50, 12.65,  # locomotive b-b-b
                      16.65, 25.65,  # 2-axle wagon
                      29.65, 31.45, 45.45, 47.25])  # 4-axle wagon
CH4_LOADS = np.array([17.7] * 6 + [8.0] * 2 + [7.8] * 4) * 9.81e3 / 2  # N per wheel


def station(sleepers=(62, 65, 68), kind="load_cell", name="site-t") -> Station:
    sensors = []
    for p in sleepers:
        for rail in ("left", "right"):
            sensors.append(Sensor(id=f"s{p}{rail[0]}", kind=kind, position_m=(p - 1) * PITCH,
                                  rail=rail, unit="kN"))
    return Station(name=name, sensors=tuple(sensors))


def freight_axles(n_wagons=20) -> np.ndarray:
    """An 80-axle freight train: 20 four-axle wagons (bogie wheelbase 1.8 m, pivots 12 m)."""
    ax = []
    for w in range(n_wagons):
        o = w * 15.0
        ax += [o, o + 1.8, o + 12.0, o + 13.8]
    return np.array(ax)


@dataclass
class Train:
    """A train: axle offsets behind the first axle (m), wheel load per axle (N), motion.

    ``arrive_s``: time at which the first axle is 10 m before the first sensor (travel order).
    Motion: ``speed`` (m/s) constant, or ``profile``: list of (duration_s, v_end) ramps after
    ``arrive_s`` starting from ``speed`` (a ramp to 0 and a (duration, 0) hold = a stop).
    """

    axles: np.ndarray = field(default_factory=lambda: MANCHESTER_AXLES.copy())
    loads: np.ndarray | float = 53.5e3
    speed: float = 20.0
    direction: int = 1
    arrive_s: float = 0.0
    profile: list = field(default_factory=list)

    def distance(self, t: np.ndarray) -> np.ndarray:
        """Distance travelled by the first axle since ``arrive_s`` (negative before)."""
        tt = np.asarray(t, float) - self.arrive_s
        if not self.profile:
            return self.speed * tt
        # piecewise-linear speed: breakpoints
        ts, vs = [0.0], [self.speed]
        for dur, v_end in self.profile:
            ts.append(ts[-1] + dur)
            vs.append(v_end)
        ts, vs = np.array(ts), np.array(vs)
        seg_d = np.concatenate(([0.0], np.cumsum(np.diff(ts) * (vs[:-1] + vs[1:]) / 2)))
        out = np.empty_like(tt)
        before = tt < 0
        out[before] = self.speed * tt[before]
        after = tt >= ts[-1]
        out[after] = seg_d[-1] + vs[-1] * (tt[after] - ts[-1])
        mid = ~before & ~after
        i = np.clip(np.searchsorted(ts, tt[mid], side="right") - 1, 0, len(ts) - 2)
        dt = tt[mid] - ts[i]
        acc = (vs[i + 1] - vs[i]) / (ts[i + 1] - ts[i])
        out[mid] = seg_d[i] + vs[i] * dt + 0.5 * acc * dt * dt
        return out


def kinematic_stream(st: Station, trains: list[Train], duration_s: float, fs: float = 2000.0,
                     noise: float = 300.0, drift: float = 0.0, seed: int = 0,
                     offsets: float = 0.0):
    """(data C x N, truth list) of trains over ``st`` with white noise ``noise`` (N rms) and a
    slow drift of amplitude ``drift`` (N, periods of 20-60 min, per channel)."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs))
    C = len(st.sensors)
    data = rng.normal(0.0, noise, (C, n)) if noise > 0 else np.zeros((C, n))
    t = np.arange(n) / fs
    if drift:
        for c in range(C):
            per = rng.uniform(1200, 3600)
            data[c] += drift * np.sin(2 * np.pi * t / per + rng.uniform(0, 2 * np.pi))
    if offsets:
        data += rng.uniform(-offsets, offsets, (C, 1))
    xs = np.array([s.position_m for s in st.sensors])
    x_lo, x_hi = xs.min(), xs.max()
    truth = []
    for tr in trains:
        ax = np.asarray(tr.axles, float)
        loads = np.broadcast_to(np.asarray(tr.loads, float), ax.shape)
        d = tr.distance(t)
        # first axle position along the direction of travel, relative to the first sensor
        first_sensor = x_lo if tr.direction > 0 else x_hi
        entry = first_sensor - tr.direction * 10.0
        span = x_hi - x_lo
        # standard record: first axle at -10 m -> last axle 10 m past the last sensor
        std_end_d = 10.0 + span + 10.0 + ax[-1]
        i0 = int(np.searchsorted(d, 0.0))
        i1 = int(np.searchsorted(d, std_end_d))
        # only evaluate where some axle is within 15 m of a sensor
        lo = int(np.searchsorted(d, 10.0 - 15.0))
        hi = int(np.searchsorted(d, std_end_d - 10.0 + 15.0))
        dd = d[lo:hi]
        for c, s in enumerate(st.sensors):
            rel = tr.direction * (s.position_m - entry)  # sensor position in travel coordinates
            for a, P in zip(ax, loads):
                j0, j1 = np.searchsorted(dd, [rel + a - 8.0, rel + a + 8.0])
                if j1 > j0:
                    data[c, lo + j0:lo + j1] += P * pad_influence(rel - (dd[j0:j1] - a))
        truth.append({"std_start": i0, "std_end": i1, "speed": tr.speed, "direction": tr.direction,
                      "n_axles": len(ax)})
    return data, truth


def blocks(data: np.ndarray, st: Station, fs: float = 2000.0, size: int = 2000, first: int = 0,
           gaps: dict[int, int] | None = None, t0_ns: int = T0_NS):
    """Slice ``data`` into Blocks of ``size``; ``gaps`` {data column: missing samples}:
    the samples from that column on are shifted by ``missing`` indices (not sent)."""
    ch = tuple(s.id for s in st.sensors)
    gaps = dict(gaps or {})
    cuts = sorted(set(list(range(0, data.shape[1], size)) + list(gaps)))
    shift = 0
    for k, c0 in enumerate(cuts):
        c1 = cuts[k + 1] if k + 1 < len(cuts) else data.shape[1]
        if c0 in gaps:
            shift += gaps[c0]
        if c1 > c0:
            yield Block(ch, fs, t0_ns, first + c0 + shift, data[:, c0:c1])


def standard_indices(truth, index_of=lambda i: i):
    return [(index_of(t["std_start"]), index_of(t["std_end"])) for t in truth]


def simulated_stream(specs, fs: float = 1000.0, layout="L7", gap_s: float = 15.0,
                     snr_db: float = 8.0, drift: float = 0.0, seed: int = 0):
    """Physical-simulator passages (``railrec.simulate.simulate`` kwargs per spec) laid end to
    end with ``gap_s`` of noise between them; white noise at ``snr_db`` of the mean passage
    power over the whole stream. Returns (station, data, truth): each simulated record is the
    SPEC standard record of its train."""
    from railrec.simulate import simulate

    rng = np.random.default_rng(seed)
    ps = [simulate(**dict(spec, fs=fs, layout=layout, seed=seed + k)) for k, spec in enumerate(specs)]
    st = ps[0].station
    gap = int(gap_s * fs)
    C = len(st.sensors)
    pieces, truth, i = [np.zeros((C, gap))], [], gap
    for spec, p in zip(specs, ps):
        x = np.stack([s.samples for s in p.signals])
        pieces.append(x)
        truth.append({"std_start": i, "std_end": i + x.shape[1], "speed": spec.get("speed_mps", 20.0),
                      "direction": spec.get("direction", 1)})
        i += x.shape[1]
        pieces.append(np.zeros((C, gap)))
        i += gap
    data = np.concatenate(pieces, axis=1)
    power = np.mean([np.mean(np.stack([s.samples for s in p.signals]) ** 2) for p in ps])
    sigma = np.sqrt(power / 10 ** (snr_db / 10))
    data += rng.normal(0, sigma, data.shape)
    if drift:
        t = np.arange(data.shape[1]) / fs
        data += drift * sigma * np.sin(2 * np.pi * t / 1800.0 + rng.uniform(0, 6, (C, 1)))
    return st, data, truth


class ListSource:
    """Factory of an in-memory Source over prepared blocks (a real Source subclass)."""

    def __new__(cls, st, bl, spec="mem:test"):
        from railrec.stream.source import Source

        class _Mem(Source):
            scheme = "mem"

            def __init__(self):
                super().__init__(spec, st)
                self._bl = list(bl)
                self._stop = False

            def blocks(self):
                for b in self._bl:
                    if self._stop:
                        return
                    yield b

            def close(self):
                self._stop = True

        return _Mem()
