"""``sim:``: a simulated site that runs continuously, with the ground truth of every train.

Spec: ``sim:`` or ``sim:?key=value&...`` (all optional):

=============  ==================================================================  ==========
key            meaning                                                             default
=============  ==================================================================  ==========
``seed``       seed of everything (trains, headways, noise, drift)                 0
``fs``         sampling rate in Hz                                                 2000
``snr``        SNR in dB, one value or a range ``8-20`` (the site moves through it)  8-20
``headway``    mean idle time in s between two trains (exponential, >= ``gap``)     288
``gap``        minimum idle time in s between two trains                           30
``drift``      slow offset drift amplitude, as a fraction of a 20 t axle's peak     0.2
``mix``        train mix weights ``wagon:3,chapter4:2,freight:2,braking:2,stop:1``  see left
``rate``       ``1`` real time, any factor, or ``max`` (as fast as possible)       1
``duration``   end the stream after this many seconds of stream time               (never)
``start``      UTC of sample index 0 (ISO 8601 or epoch s)                         now
``block``      block length in s                                                   1
=============  ==================================================================  ==========

Physics: the station's sensors become probes of the simulator's FE track model
(``railrec.simulate``; load cells on the model's sleepers like ``simulate()``),
the trains are the catalogue vehicles (their static wheel loads from the
vehicle models' statics) and their signals the quasi-static superposition of
the track's influence lines along each train's speed profile
(:mod:`railrec.simulate.profile`: cruising, braking, stopping on the site for
minutes and starting again). On top: white noise at the train's SNR (relative
to the mean square of a 4-axle passenger coach's standard record at the site,
per channel) that moves slowly through the ``snr`` range (three sinusoids of 1-6 h
periods; each train's truth has the SNR at its time), a constant offset and a slow drift (three sinusoids of 1-8 h
periods) per channel. Values are rounded to float32 (an acquisition's word), so a
recorder that stores float32 keeps every sample exactly.

Mix: ``wagon`` one vehicle (2- or 4-axle wagon, empty to loaded, or a coach),
``chapter4`` the thesis chapter-4 train (12 axles), ``freight`` an 80-axle train
(two b-b-b locomotives + 17 four-axle wagons), ``braking`` a train braking over
the site to 30-60 % of its speed, ``stop`` a train that stops with its middle on
the site for 1-4 minutes and starts again.

Ground truth: :meth:`SimSource.attach` opens
``ARCHIVE/<station>/sim-truth_<start>.jsonl``: a first line with the
parameters, then one line per train as soon as its last sample has been
delivered (append, flush and fsync per line; :func:`read_truth` ignores a
partial last line). Each train line has ``record_index`` — the stream index
range [first, end) of its standard record (first axle 10 m before the first
sensor to the last axle 10 m past the last one) — and ``active_index``, the
range in which any axle is within the influence zone of a sensor. A train that the end of
the stream cuts is written at the end with ``cut_by_stream_end_index``.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator
from urllib.parse import parse_qs
from datetime import datetime, timezone

import numpy as np

from railrec.errors import SourceError
from railrec.log import logger
from railrec.station import Station
from railrec.stream.source import Block, Source

MIX_KINDS = ("wagon", "chapter4", "freight", "braking", "stop")
DEFAULTS: dict[str, str] = {"seed": "0", "fs": "2000", "snr": "8-20", "headway": "288",
                            "gap": "30", "drift": "0.2", "rate": "1", "block": "1",
                            "mix": "wagon:3,chapter4:2,freight:2,braking:2,stop:1"}
KEYS = set(DEFAULTS) | {"duration", "start"}
MARGIN_M = 10.0         # standard record margin (SPEC)
ZONE_M = 14.0           # influence zone half width around the outermost sensors


def _num(spec: str, key: str, value: str, lo: float = -math.inf, lo_open=False) -> float:
    try:
        v = float(value)
    except ValueError:
        raise SourceError(f"source {spec!r}: {key}={value!r} must be a number") from None
    if not math.isfinite(v) or v < lo or (lo_open and v == lo):
        raise SourceError(f"source {spec!r}: {key}={value!r} must be "
                          f"{'>' if lo_open else '>='} {lo:g}")
    return v


def parse_sim_spec(spec: str) -> dict[str, Any]:
    """Validate a ``sim:?...`` spec; returns the typed options."""
    head, _, rest = spec.partition(":")
    if head.lower() != "sim":
        raise SourceError(f"source {spec!r} is not a sim: source")
    query = rest[1:] if rest.startswith("?") else rest
    if query and "=" not in query:
        raise SourceError(f"source {spec!r}: options go after '?', e.g. sim:?seed=1&rate=max")
    raw = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
    unknown = sorted(set(raw) - KEYS)
    if unknown:
        raise SourceError(f"source {spec!r}: unknown option(s) {unknown}; known: {sorted(KEYS)}")
    o = {**DEFAULTS, **raw}
    seed = _num(spec, "seed", o["seed"], 0)
    if seed != int(seed):
        raise SourceError(f"source {spec!r}: seed={o['seed']!r} must be an integer >= 0")
    snr = o["snr"].split("-") if not o["snr"].startswith("-") else [o["snr"]]
    if len(snr) not in (1, 2):
        raise SourceError(f"source {spec!r}: snr={o['snr']!r} must be a number or a range LO-HI")
    snr_lo, snr_hi = (_num(spec, "snr", s) for s in (snr * 2)[:2])
    if snr_hi < snr_lo:
        raise SourceError(f"source {spec!r}: snr={o['snr']!r}: range LO-HI with LO <= HI")
    mix: dict[str, float] = {}
    for part in o["mix"].split(","):
        name, _, w = part.partition(":")
        if name not in MIX_KINDS:
            raise SourceError(f"source {spec!r}: mix kind {name!r} is not one of {MIX_KINDS}")
        mix[name] = _num(spec, f"mix weight of {name}", w or "1", 0)
    if sum(mix.values()) <= 0:
        raise SourceError(f"source {spec!r}: mix weights are all 0")
    rate = math.inf if o["rate"].lower() in ("max", "inf") else _num(spec, "rate", o["rate"], 0, True)
    start = None
    if "start" in raw:
        # lazy: start-up (mcap.records)
        from railrec.stream.replay import ReplayError, parse_time
        try:
            start = parse_time(raw["start"], "start")
        except ReplayError as err:
            raise SourceError(f"source {spec!r}: {err}") from None
    return {
        "seed": int(seed), "fs": _num(spec, "fs", o["fs"], 0, True),
        "snr_db": (snr_lo, snr_hi), "headway_s": _num(spec, "headway", o["headway"], 0, True),
        "gap_s": _num(spec, "gap", o["gap"], 0), "drift": _num(spec, "drift", o["drift"], 0),
        "mix": mix, "rate": rate, "block_s": _num(spec, "block", o["block"], 0, True),
        "duration_s": _num(spec, "duration", raw["duration"], 0, True) if "duration" in raw else None,
        "start_ns": start,
    }


@dataclass
class _Train:
    """One scheduled train (stream times in samples from index 0)."""

    number: int
    kind: str
    name: str
    start: int                  # stream index at which the profile's t = 0
    direction: int
    profile: Any                # SpeedProfile
    offsets: np.ndarray         # axle offsets behind the first axle (m)
    loads: np.ndarray           # (n_axles, 2) static wheel loads (N)
    vehicles: list[dict]
    snr_db: float
    entry_x: float              # model x of the first axle at t = 0
    active: tuple[int, int] = (0, 0)
    record: tuple[int, int] = (0, 0)
    extra: dict = field(default_factory=dict)


class SimSource(Source):
    """A simulated site: trains of a mix with random headways, noise and drift (see module doc)."""

    scheme = "sim"
    description = "simulated site running continuously (sim:?seed=1&rate=max&duration=3600)"

    def __init__(self, spec: str, station: Station, **options: Any):
        super().__init__(spec, station, **options)
        self.opts = parse_sim_spec(spec)
        if options.get("realtime") and "rate" not in spec:
            self.opts["rate"] = 1.0
        if options.get("duration_s") and self.opts["duration_s"] is None:
            self.opts["duration_s"] = float(options["duration_s"])
        kinds = {s.kind for s in station.sensors}
        if not kinds <= {"load_cell", "strain_gauge", "fbg"}:
            raise SourceError(f"source {spec!r}: unsupported sensor kinds {sorted(kinds)}")
        self._closing = threading.Event()
        self.truth_path: Path | None = None
        self.trains_done = 0

    def close(self) -> None:
        self._closing.set()

    def describe(self) -> str:
        return self.spec

    def attach(self, archive: Path) -> None:
        self._archive = Path(archive)

    # ------------------------------------------------------------------ set-up
    def _setup(self) -> None:
        # lazy: start-up (scipy.linalg, scipy.sparse, scipy.sparse.linalg)
        from railrec.simulate.engine import Probe
        from railrec.simulate.profile import InfluenceTable
        from railrec.simulate.scenario import (PROBE_KIND as _PROBE_KIND, model_offset as _model_offset,
                                               resolve_track as _resolve_track)

        st = self.station
        tp = _resolve_track(st, None, None)
        pitch = float(tp.pitch)
        length = (int(tp.n_sleepers) - 1) * pitch
        offset = _model_offset(st, pitch, length, clearance=min(MARGIN_M + 5.0, 0.25 * length))
        xs = np.array([s.position_m for s in st.sensors]) + offset
        probes = []
        for s, x in zip(st.sensors, xs):
            if s.kind == "load_cell":
                x = round(x / pitch) * pitch
            probes.append(Probe(kind=_PROBE_KIND[s.kind], x_m=float(x), rail=s.rail))
        self._xs = xs
        self._table = InfluenceTable(tp, probes, half_width_m=ZONE_M)
        self._fbg = [(i, s) for i, s in enumerate(st.sensors) if s.kind == "fbg"]
        self._rng = np.random.default_rng([self.opts["seed"], 7])
        self._noise_rng = np.random.default_rng([self.opts["seed"], 8])
        # reference: one 4-axle coach (manchester, 32 t) at 20 m/s over the standard record
        # lazy: start-up (railrec.simulate.catalog, numpy, scipy and 43 more)
        from railrec.simulate.catalog import load_vehicle
        from railrec.simulate.params import TrainModel
        from railrec.simulate.profile import SpeedProfile

        ref = TrainModel([load_vehicle("manchester")], [])
        tr = self._make(0, "reference", "manchester", ref, SpeedProfile.constant(20.0), 1, 0.0)
        a, b = tr.record
        ref_sig = self._train_signal(tr, a, b)
        self._ref_ms = np.mean(ref_sig ** 2, axis=1)
        axle = TrainModel([load_vehicle("wagon_2axle", {"carbody_mass": 40000.0 - 2 * 1400})], [])
        tr = self._make(0, "reference", "20 t axle", axle, SpeedProfile.constant(20.0), 1, 0.0)
        peak = np.max(np.abs(self._train_signal(tr, *tr.record)), axis=1)
        # drift: per channel a constant offset and three slow sinusoids
        d = self.opts["drift"] * peak
        self._offset = self._rng.uniform(-1, 1, len(peak)) * d
        self._drift_a = self._rng.uniform(0.2, 1.0, (len(peak), 3)) * d[:, None] / 2
        self._drift_w = 2 * np.pi / self._rng.uniform(3600, 8 * 3600, (len(peak), 3))
        self._drift_p = self._rng.uniform(0, 2 * np.pi, (len(peak), 3))
        # the site's SNR moves slowly through its range: three sinusoids of 1-6 h periods
        self._snr_a = self._rng.uniform(0.5, 1.0, 3)
        self._snr_w = 2 * np.pi / self._rng.uniform(3600, 6 * 3600, 3)
        self._snr_p = self._rng.uniform(0, 2 * np.pi, 3)

    def _snr_at(self, t_s: float) -> float:
        """SNR of the site in dB at stream time ``t_s`` (s)."""
        lo, hi = self.opts["snr_db"]
        u = float(np.sum(self._snr_a * np.sin(self._snr_w * t_s + self._snr_p)) / self._snr_a.sum())
        u = min(1.0, max(-1.0, u / 0.7))  # reach the ends of the range now and then
        return 0.5 * (lo + hi) + 0.5 * (hi - lo) * u

    def _make(self, number, kind, name, tm, profile, direction, snr, start=0,
              lead=0.0) -> _Train:
        """A train whose profile starts ``lead`` m before the zone edge + 1 m; ``start`` is the
        stream index at which its first axle reaches that point."""
        fs = self.opts["fs"]
        offsets = np.asarray(tm.axle_offsets(), dtype=np.float64)
        loads = np.asarray(tm.static_wheel_loads(), dtype=np.float64)
        lo, hi = float(self._xs.min()), float(self._xs.max())
        first = lo if direction > 0 else hi
        # t = 0: the first axle at the zone edge + 1 m (no response yet)
        entry = first - direction * (ZONE_M + 1.0 + lead)
        span = hi - lo
        t_lead = profile.time_at(lead)
        start = start - int(round(t_lead * fs))  # stream index of the profile's t = 0
        tr = _Train(number, kind, name, start, direction, profile, offsets, loads,
                    [{"name": getattr(v, "name", None), "axles": int(v.n_axles),
                      "mass_t": round(float(v.total_mass) / 1000, 4)} for v in tm.vehicles],
                    snr, entry)
        L = float(offsets[-1])
        t_rec0 = profile.time_at(lead + ZONE_M + 1.0 - MARGIN_M)
        t_rec1 = profile.time_at(lead + ZONE_M + 1.0 + span + MARGIN_M + L)
        t_act1 = profile.time_at(lead + 2 * ZONE_M + 1.0 + span + L)
        tr.record = (start + int(math.floor(t_rec0 * fs)), start + int(math.ceil(t_rec1 * fs)) + 1)
        tr.active = (start + int(math.floor(t_lead * fs)), start + int(math.ceil(t_act1 * fs)) + 1)
        return tr

    def _train_signal(self, tr: _Train, a: int, b: int) -> np.ndarray:
        """Noise-free probe signals (n_probes, b - a) of train ``tr`` over stream indices [a, b)."""
        fs = self.opts["fs"]
        t = (np.arange(a, b) - tr.start) / fs
        front = tr.entry_x + tr.direction * tr.profile.position(t)
        axle_x = front[None, :] - tr.direction * tr.offsets[:, None]
        out = self._table.response(axle_x, tr.loads)
        if self._fbg:
            # lazy: start-up (railrec.simulate.sensors)
            from railrec.simulate.sensors import fbg_shift

            for i, s in self._fbg:
                out[i] = fbg_shift(out[i], s.fbg_wavelength_nm, s.fbg_strain_optic)
        return out

    # ------------------------------------------------------------------ trains
    def _next_train(self, number: int, earliest: int) -> _Train:
        # lazy: start-up (railrec.simulate.catalog, numpy, scipy and 43 more)
        from railrec.simulate.catalog import load_train, load_vehicle
        from railrec.simulate.params import TrainModel
        from railrec.simulate.profile import SpeedProfile

        rng, o = self._rng, self.opts
        kinds = list(o["mix"])
        w = np.array([o["mix"][k] for k in kinds], float)
        kind = kinds[int(rng.choice(len(kinds), p=w / w.sum()))]
        direction = int(rng.choice([1, -1]))
        span = float(self._xs.max() - self._xs.min())
        extra: dict[str, Any] = {}
        lead = 0.0
        if kind == "wagon":
            which = str(rng.choice(["wagon_2axle", "wagon_4axle", "manchester"]))
            base = {"wagon_2axle": (8.0, 30.0), "wagon_4axle": (15.0, 70.0),
                    "manchester": (25.0, 45.0)}[which]
            mass = float(rng.uniform(*base))
            tm = TrainModel([load_vehicle(which, {"carbody_mass": mass * 1000.0})], [])
            name = f"{which} {mass:.1f} t"
            profile = SpeedProfile.constant(float(rng.uniform(5.0, 40.0)))
        elif kind == "chapter4":
            tm, name = load_train("chapter4"), "chapter4"
            profile = SpeedProfile.constant(float(rng.uniform(8.0, 60.0)))
        elif kind == "freight":
            loco = load_vehicle("locomotive_bbb")
            wagons = [load_vehicle("wagon_4axle", {"carbody_mass": float(rng.uniform(15, 70)) * 1000})
                      for _ in range(17)]
            tm = TrainModel([loco, loco] + wagons, [5.6] + [4.4] + [3.2] * 16)
            name = "freight 80 axles"
            profile = SpeedProfile.constant(float(rng.uniform(8.0, 25.0)))
        elif kind == "braking":
            tm, name = load_train("chapter4"), "chapter4 braking"
            v0 = float(rng.uniform(15.0, 35.0))
            dec = float(rng.uniform(0.5, 1.5))
            lead = float(rng.uniform(0.0, 50.0))  # braking starts this far before the zone
            v_min = 0.3 * v0
            profile = SpeedProfile(v0, (((v0 - v_min) / dec, -dec),))
            extra = {"v0_mps": v0, "deceleration_mps2": dec, "v_min_mps": v_min}
        else:  # stop
            tm, name = load_train("chapter4"), "chapter4 stop-and-go"
            offs = tm.axle_offsets()
            v0 = float(rng.uniform(6.0, 15.0))
            dec = float(rng.uniform(0.4, 1.0))
            dwell = float(rng.uniform(60.0, 240.0))
            # stands with one of its middle axles over the middle of the site
            k = int(rng.integers(len(offs) // 4, max(len(offs) // 4 + 1, 3 * len(offs) // 4)))
            to_site = ZONE_M + 1.0 + span / 2 + float(offs[k])
            stop_dist = v0 * v0 / (2 * dec)
            lead = max(0.0, stop_dist - to_site)
            profile = SpeedProfile.stop_and_go(v0, lead + to_site, dwell, float(rng.uniform(0.3, 0.8)),
                                               float(rng.uniform(8.0, 15.0)))
            extra = {"v0_mps": v0, "dwell_s": dwell, "standing_axle": k + 1}
        headway = float(rng.exponential(o["headway_s"]))
        start = earliest + int(round(max(headway, o["gap_s"]) * o["fs"]))
        tr = self._make(number, kind, name, tm, profile, direction, 0.0, start, lead)
        tr.snr_db = self._snr_at(0.5 * (tr.record[0] + tr.record[1]) / o["fs"])
        tr.extra = extra
        return tr

    def _truth_line(self, tr: _Train) -> dict[str, Any]:
        fs = self.opts["fs"]
        mid = 0.5 * (self._xs.min() + self._xs.max())
        d_mid = abs(mid - tr.entry_x)
        times = [tr.profile.time_at(d_mid + float(off)) for off in tr.offsets]
        return {
            "train": tr.number, "kind": tr.kind, "name": tr.name, "direction": tr.direction,
            "axle_count": int(len(tr.offsets)), "axle_positions_m": np.round(tr.offsets, 6).tolist(),
            "static_wheel_loads_N": {"left": np.round(tr.loads[:, 0], 3).tolist(),
                                     "right": np.round(tr.loads[:, 1], 3).tolist()},
            "vehicles": tr.vehicles, "snr_db": round(tr.snr_db, 4),
            "record_index": list(tr.record), "active_index": list(tr.active),
            "record_time_ns": [self._t0 + int(round(i * 1e9 / fs)) for i in tr.record],
            "speed_profile": tr.profile.phases, "start_index": tr.start,
            "axle_times_at_site_middle_s": [round(t, 6) if math.isfinite(t) else None
                                            for t in times],
            **tr.extra,
        }

    def _write_truth(self, obj: dict) -> None:
        if self._truth_f is None:
            return
        self._truth_f.write(json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n")
        self._truth_f.flush()
        os.fsync(self._truth_f.fileno())

    # ------------------------------------------------------------------ stream
    def blocks(self) -> Iterator[Block]:
        o = self.opts
        fs = o["fs"]
        self._t0 = o["start_ns"] if o["start_ns"] is not None else \
            (time.time_ns() // 1_000_000) * 1_000_000
        self._setup()
        self._truth_f = None
        archive = getattr(self, "_archive", None)
        if archive is not None:
            stamp = datetime.fromtimestamp(self._t0 / 1e9, timezone.utc).strftime("%Y%m%dT%H%M%S")
            d = archive / self.station.name
            d.mkdir(parents=True, exist_ok=True)
            self.truth_path = d / f"sim-truth_{stamp}Z.jsonl"
            self._truth_f = open(self.truth_path, "a", encoding="utf-8")
            self._write_truth({"sim": {k: (list(v) if isinstance(v, tuple) else v)
                                       for k, v in o.items() if k != "rate"},
                               "station": self.station.name, "t0_ns": self._t0,
                               "channels": self.station.ids, "fs": fs})
        ids = tuple(self.station.ids)
        n_block = max(1, int(round(o["block_s"] * fs)))
        end = None if o["duration_s"] is None else int(round(o["duration_s"] * fs))
        pending: list[_Train] = []
        number = 1
        nxt = self._next_train(number, 0)
        index = 0
        wall0 = time.monotonic()
        try:
            while not self._closing.is_set() and (end is None or index < end):
                b = index + n_block if end is None else min(index + n_block, end)
                while nxt.active[0] < b:
                    pending.append(nxt)
                    number += 1
                    nxt = self._next_train(number, nxt.active[1] + int(round(o["gap_s"] * fs)))
                sigma = np.sqrt(self._ref_ms / 10 ** (self._snr_at(index / fs) / 10))
                n = b - index
                # float32 throughout (the values are rounded to float32 anyway)
                data = self._noise_rng.standard_normal((len(ids), n), dtype=np.float32)
                data *= sigma.astype(np.float32)[:, None]
                t_a, t_b = index / fs, b / fs
                d_a = self._offset + np.sum(self._drift_a * np.sin(self._drift_w * t_a + self._drift_p), 1)
                d_b = self._offset + np.sum(self._drift_a * np.sin(self._drift_w * t_b + self._drift_p), 1)
                data += (d_a[:, None] + (d_b - d_a)[:, None] * (np.arange(n) / n)[None, :]
                         ).astype(np.float32)
                for tr in pending:
                    a0, b0 = max(index, tr.active[0]), min(b, tr.active[1])
                    if a0 < b0:
                        seg = data[:, a0 - index:b0 - index]
                        seg[...] = seg + self._train_signal(tr, a0, b0)
                done = [tr for tr in pending if tr.active[1] <= b]
                data = data.astype(np.float64)
                if o["rate"] != math.inf:
                    delay = wall0 + (b / fs) / o["rate"] - time.monotonic()
                    if delay > 0:
                        self._closing.wait(delay)
                yield Block(ids, fs, self._t0, index, data)
                for tr in done:
                    pending.remove(tr)
                    self._write_truth(self._truth_line(tr))
                    self.trains_done += 1
                index = b
        finally:
            # trains the end of the stream cut: their truth too, flagged
            for tr in pending:
                if tr.active[0] < index:
                    line = self._truth_line(tr)
                    line["cut_by_stream_end_index"] = index
                    self._write_truth(line)
            if self._truth_f is not None:
                self._truth_f.close()
                self._truth_f = None
        logger.info("%s: ended at index %d after %d trains", self.spec, index, self.trains_done)


def read_truth(path: str | Path) -> tuple[dict, list[dict]]:
    """(parameters, trains) of a sim truth file; an incomplete last line is ignored."""
    params: dict = {}
    trains: list[dict] = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.endswith("\n"):
                break
            obj = json.loads(line)
            if "sim" in obj:
                params = obj
            else:
                trains.append(obj)
    return params, trains
