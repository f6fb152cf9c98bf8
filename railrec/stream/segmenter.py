"""Passage segmenter: cut a continuous multi-channel stream into train passages.

Pure and incremental: :meth:`Segmenter.feed` takes :class:`~railrec.stream.source.Block` s
and returns events; it does no I/O. Every sample fed comes out exactly once, either in an
:class:`Idle` event or in a :class:`Data` event of an open passage, in stream order, so the
concatenation of all ``Idle`` and ``Data`` events is the input stream.

Detector
--------
- Each channel is reduced to window means (``window_s``, 10 ms). A robust baseline per
  channel (the median of the quiet windows of each processing step, exponentially averaged
  with time constant ``baseline_tau_s``, 10 s) follows offset drift and temperature; a window only
  updates the baseline of a channel when it is quiet on that channel, so a train (even one
  standing on the site for minutes) is never absorbed. The noise scale of the window means
  is tracked the same way (median absolute deviation of quiet windows).
- ``z = |window mean - baseline| / noise`` per channel, maximum over the channels at one
  track position (both rails of a sleeper). A passage opens when any position exceeds
  ``on_sigma``; windows below ``off_sigma`` are the quiet ones the baseline and noise scale
  are learnt from.
- Passage end: only windows above ``on_sigma`` renew the passage's last activity (the
  post-margin below is the hysteresis, in time). A real axle is far above it (the 10 ms
  window peak of an axle at SNR 8 dB is ~25 sigma); single windows between ``off_sigma`` and
  ``on_sigma`` are noise (a scale read a little low), and letting them renew the end and give
  the exit speed held a slow train's passage open until the next train merged in (the 2 h
  stop-heavy simulated day, docs/replay.md).
- Speed: the order and times at which the positions first exceed ``on_sigma`` give the
  entry speed and direction; the times they were last above ``on_sigma`` give the exit
  speed. Every pairwise estimate is ``|dx| / (|dt| + window)`` (a window of quantisation
  can only make it slower, i.e. the margins longer) and the smallest one is used.
- Margins: the passage starts ``margin_factor * standard_m / v_in + pad_s`` before the
  trigger (the pre-trigger samples wait in a ring buffer until the entry speed is known, at
  most ``span / v_min + 1 s``) and ends once no position was active for
  ``max(margin_factor * standard_m, max_axle_gap_m) / v + pad_s`` with
  ``v = min(v_in, v_out)`` clipped to [v_min, v_max]. With the defaults that is 15 m before
  the first and 25 m after the last activity: the SPEC standard record (10 m each side)
  with 50 % to spare, and no passage ends in the gap between two bogies (< 25 m).
  The close is decided as soon as the stream up to that end has been received (after each
  block, ``_early_close``), with the same events as at the next ``step_s`` step.
- During a passage, a channel that has been still for ``stationary_s`` at an offset below
  ``rebase_fraction`` of its peak in that passage or below ``rebase_sigma`` is re-baselined
  (drift under a long or standing train; a wheel standing on a sensor loads it far more).
- A stale baseline after a standing train (``_stale``): during a passage, a channel above
  ``on_sigma`` that is still over a whole step at a level less than ``rebase_sigma`` off its
  baseline when the passage opened is re-baselined at once and its windows of that step are
  not activity (the train it was re-baselined under has left, or it drifted under a load).
- A passage longer than ``max_duration_s`` is cut; the parts follow each other without a
  sample in between and carry ``part`` numbers and the id of their first part.
- Gaps (a block starting after the previous block's end) are reported, never stitched: a gap
  inside a passage up to ``max_fill_s`` is reported as a :class:`Gap` event (the recorder
  fills it with NaN so that times stay true) and counts as activity; a longer gap closes the
  passage. A change of rate or channels closes the passage and restarts the detector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from railrec.errors import ConfigError
from railrec.options import check_fields, check_keys, fail
from railrec.station import Station
from railrec.stream.source import Block

#: Smallest noise scale per SI unit (noise-free simulations would otherwise divide by ~0).
NOISE_FLOOR = {"N": 10.0, "strain": 1e-9, "m": 1e-15}
#: Smallest relative drop from entry to exit speed taken as braking (the pair speeds of
#: window times of a train at constant speed differ by less; see ``Segmenter._stopping``).
STOP_DROP = 0.1
#: Largest deceleration taken as braking (m/s^2; trains brake at <= ~1.5, emergency ~2.5):
#: a faster drop between the entry and exit speeds is their estimation noise.
STOP_DECEL_MAX = 5.0
#: A static load is steady when its step medians move by less than this (window noise
#: units; a step median's own noise is ~0.2) over three steps.
STEADY_SIGMA = 0.5


@dataclass
class SegmenterConfig:
    """Parameters of the segmenter (``record(..., trigger={...})``, ``--trigger KEY=VALUE``)."""

    window_s: float = 0.01
    step_s: float = 0.5
    on_sigma: float = 8.0
    off_sigma: float = 5.0
    baseline_tau_s: float = 10.0
    noise_tau_s: float = 30.0
    standard_m: float = 10.0
    margin_factor: float = 1.5
    max_axle_gap_m: float = 25.0
    pad_s: float = 0.25
    v_min_mps: float = 1.0
    v_max_mps: float = 100.0
    max_duration_s: float = 600.0
    max_fill_s: float = 10.0
    min_positions: int = 2
    stationary_s: float = 10.0
    stationary_sigma: float = 8.0
    rebase_fraction: float = 0.1
    rebase_sigma: float = 10.0
    noise_rise_min: float = 1.25
    noise_rise_max: float = 4.0
    stand_sigma: float = 2.0

    def __post_init__(self) -> None:
        check_fields(self, "trigger")
        for name in ("window_s", "step_s", "on_sigma", "off_sigma", "baseline_tau_s", "noise_tau_s",
                     "standard_m", "margin_factor", "v_min_mps", "v_max_mps", "max_duration_s"):
            if not getattr(self, name) > 0:
                fail(f"trigger.{name}", f"{getattr(self, name)!r} is out of range", "a number > 0")
        if self.off_sigma > self.on_sigma:
            fail("trigger.off_sigma", f"{self.off_sigma!r} is above on_sigma={self.on_sigma!r}",
                 "off_sigma <= on_sigma")
        if self.v_min_mps >= self.v_max_mps:
            fail("trigger.v_min_mps", f"{self.v_min_mps!r} is not below v_max_mps={self.v_max_mps!r}",
                 "v_min_mps < v_max_mps")
        if self.step_s < self.window_s:
            fail("trigger.step_s", f"{self.step_s!r} is below window_s={self.window_s!r}",
                 "step_s >= window_s")
        if self.pad_s < 0 or self.max_fill_s < 0 or self.max_axle_gap_m < 0:
            fail("trigger.pad_s, max_fill_s, max_axle_gap_m", "a negative value", "numbers >= 0")
        if self.stand_sigma < 0:
            fail("trigger.stand_sigma", f"{self.stand_sigma!r} is out of range",
                 "a number >= 0 (0: no standing hold)")
        if self.min_positions < 1:
            fail("trigger.min_positions", f"{self.min_positions!r} is out of range", "an integer >= 1")

    @classmethod
    def from_mapping(cls, d: dict[str, Any] | None) -> "SegmenterConfig":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        check_keys(d, sorted(known), where="trigger")
        return cls(**d)


# ------------------------------------------------------------------ events
@dataclass
class Idle:
    """Samples that belong to no passage."""
    first_index: int
    data: np.ndarray


@dataclass
class Open:
    """A passage starts at ``start_index`` (its first sample)."""
    passage: int
    start_index: int
    trigger_index: int
    part: int = 1
    first_part: int | None = None


@dataclass
class Data:
    """Samples of the open passage (consecutive, starting at ``first_index``)."""
    first_index: int
    data: np.ndarray


@dataclass
class Gap:
    """``missing`` samples are missing at stream ``index``; ``in_passage`` if a passage is open."""
    index: int
    missing: int
    in_passage: bool


@dataclass
class Close:
    """The open passage ends before ``end_index``."""
    passage: int
    end_index: int
    reason: str  # "quiet", "max_duration", "gap", "stream_change", "end"
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class StreamStart:
    """A new stream (first block, or rate/channel change)."""
    channels: tuple[str, ...]
    fs: float
    t0_ns: int
    first_index: int


# ------------------------------------------------------------------ ring buffer
class _Ring:
    """Samples of a contiguous index range [first, end), growable circular storage."""

    def __init__(self, channels: int, capacity: int):
        self.buf = np.empty((channels, max(capacity, 16)), dtype=np.float64)
        self.first = 0
        self.end = 0
        self.head = 0  # buffer column of index ``first``

    def reset(self, index: int) -> None:
        self.first = self.end = index
        self.head = 0

    def __len__(self) -> int:
        return self.end - self.first

    def append(self, data: np.ndarray) -> None:
        n = data.shape[1]
        cap = self.buf.shape[1]
        if len(self) + n > cap:
            new = np.empty((self.buf.shape[0], max(2 * cap, len(self) + n)), dtype=np.float64)
            new[:, :len(self)] = self.get(self.first, self.end)
            self.buf, self.head, cap = new, 0, new.shape[1]
        pos = (self.head + len(self)) % cap
        k = min(n, cap - pos)
        self.buf[:, pos:pos + k] = data[:, :k]
        if k < n:
            self.buf[:, :n - k] = data[:, k:]
        self.end += n

    def get(self, i0: int, i1: int) -> np.ndarray:
        """Copy of samples [i0, i1) (within [first, end))."""
        assert self.first <= i0 <= i1 <= self.end, (self.first, i0, i1, self.end)
        cap = self.buf.shape[1]
        p0 = (self.head + i0 - self.first) % cap
        n = i1 - i0
        if p0 + n <= cap:
            return self.buf[:, p0:p0 + n].copy()
        return np.concatenate([self.buf[:, p0:], self.buf[:, :n - (cap - p0)]], axis=1)

    def drop(self, i1: int) -> None:
        """Forget samples before ``i1``."""
        assert self.first <= i1 <= self.end
        cap = self.buf.shape[1]
        self.head = (self.head + i1 - self.first) % cap
        self.first = i1


# ------------------------------------------------------------------ segmenter
class Segmenter:
    """Incremental passage segmenter for one station (see the module docstring)."""

    def __init__(self, station: Station, config: SegmenterConfig | dict | None = None):
        self.station = station
        self.cfg = config if isinstance(config, SegmenterConfig) else SegmenterConfig.from_mapping(config)
        self._stream: tuple | None = None
        self._prior: tuple | None = None
        self._continue: tuple[int, int] | None = None
        self._next_passage = 1
        self.stats = {"passages": 0, "rejected": 0, "gaps": 0, "samples": 0, "idle_samples": 0,
                      "passage_samples": 0}

    # -- stream set-up ---------------------------------------------------------
    def _start_stream(self, block: Block, out: list) -> None:
        cfg = self.cfg
        by_id = {s.id: s for s in self.station.sensors}
        for c in block.channels:
            if c not in by_id:
                raise ConfigError(f"stream channel {c!r} is not a sensor of station "
                                  f"{self.station.name!r}")
        self._stream = (tuple(block.channels), float(block.fs), int(block.t0_ns))
        self.channels = tuple(block.channels)
        self.fs = float(block.fs)
        self.t0_ns = int(block.t0_ns)
        C = len(self.channels)
        self.W = max(1, int(round(cfg.window_s * self.fs)))
        self.S = self.W * max(1, int(round(cfg.step_s * self.fs / self.W)))
        xs = np.array([by_id[c].position_m for c in self.channels], float)
        self.pos_x, inv = np.unique(xs, return_inverse=True)
        self.pos_rows = [np.flatnonzero(inv == p) for p in range(len(self.pos_x))]
        self.span = float(self.pos_x.max() - self.pos_x.min()) if len(self.pos_x) > 1 else 0.0
        self.floor = np.array([NOISE_FLOOR.get(by_id[c].si_unit, 0.0) for c in self.channels])
        self.baseline: np.ndarray | None = None
        self.stale = False  # the baseline is older than a long gap (set below for a prior)
        self.rough: np.ndarray | None = None  # idle roughness per channel (_roughness)
        self.noise = np.zeros(C)
        prior = self._prior
        if prior is not None and tuple(prior[0]) == self.channels:
            self.baseline = np.array(prior[1], float)
            self.noise = np.maximum(np.array(prior[2], float), self.floor)
            # saved long before this block (a restart after idle time was skipped): the
            # baseline has drifted; take it again unless the stream resumes inside a passage
            at = prior[3] if len(prior) > 3 else None
            self.stale = (at is not None and self._continue is None
                          and block.first_index - at > cfg.baseline_tau_s * self.fs)
        pre_max = self._pre_samples(cfg.v_min_mps)
        self.ring = _Ring(C, pre_max + int((self.span / cfg.v_min_mps + 2) * self.fs) + 4 * self.S)
        self.ring.reset(block.first_index)
        self._before: tuple[int, np.ndarray] | None = None  # see _early_close
        self.proc = block.first_index  # next index the detector processes
        self.emitted = block.first_index  # samples before this are out
        self.state = "idle"
        self.prev_end = block.first_index
        self.prev_is_passage = False
        self._reset_passage()
        out.append(StreamStart(self.channels, self.fs, self.t0_ns, block.first_index))
        cont, self._continue = self._continue, None
        if cont is not None and 0 <= block.first_index - cont[0] <= cfg.max_fill_s * self.fs:
            # a restart after a passage was cut by a crash: its next part opens at once
            # (unknown speed: the post-margin of v_min, so the rest of the train is held)
            self.state = "active"
            self.trigger = self.start = self.last_any = block.first_index
            self.v_hint = cfg.v_min_mps
            self.pid = self._next_passage
            self._next_passage += 1
            self.part, self.first_part = cont[1], self.pid
            self.prev_is_passage = True
            out.append(Open(self.pid, self.start, self.trigger, self.part, self.first_part))

    def _reset_passage(self) -> None:
        P = len(self.pos_x)
        self.pid = 0
        self.part = 1
        self.first_part = None
        self.trigger = -1
        self.start = -1  # fixed start index, -1 while not yet fixed
        self.onset = np.full(P, -1, dtype=np.int64)  # first window start > on, per position
        self.last_on = np.full(P, -1, dtype=np.int64)  # last window end > on, per position
        self.last_any = -1
        self.gaps: list[list[int]] = []
        self.v_in = None
        self.v_hint: float | None = None  # speed to assume while no pair of positions gave one
        self.pre_short = False
        C = len(self.channels)
        self.peak = np.zeros(C)
        self.still = np.zeros(C, dtype=np.int64)
        self.noise0: np.ndarray | None = None  # noise scale when the passage opened
        self.base0: np.ndarray | None = None  # baseline when the passage opened (``_stale``)
        # a train that may stand on the site (``_standing_watch``)
        self.stop_pred = False  # latched: it slowed down to stop within max_axle_gap_m
        self.stop_at = -1  # index at which stop_pred was latched
        self.stop_seen = -1  # last_on when it was latched (latched once per stop)
        self.load: np.ndarray | None = None  # its static load per channel (signed)
        self.prev_static: tuple | None = None  # (static of the last step, of the one before)

    # -- margins ---------------------------------------------------------------
    def _clip_v(self, v: float | None) -> float:
        cfg = self.cfg
        if v is None or not math.isfinite(v):
            return cfg.v_min_mps
        return min(max(v, cfg.v_min_mps), cfg.v_max_mps)

    def _pre_samples(self, v: float) -> int:
        cfg = self.cfg
        return int(math.ceil((cfg.margin_factor * cfg.standard_m / v + cfg.pad_s) * self.fs))

    def _post_samples(self, v: float) -> int:
        cfg = self.cfg
        d = max(cfg.margin_factor * cfg.standard_m, cfg.max_axle_gap_m)
        return int(math.ceil((d / v + cfg.pad_s) * self.fs))

    def _pair_speed(self, t: np.ndarray) -> float | None:
        """Smallest |dx| / (|dt| + window) over position pairs with a time; None if < 2."""
        ok = t >= 0
        if ok.sum() < 2:
            return None
        x = self.pos_x[ok]
        tt = t[ok].astype(float)
        dx = np.abs(x[:, None] - x[None, :])
        dt = np.abs(tt[:, None] - tt[None, :]) / self.fs + self.W / self.fs
        m = dx > 0
        return float((dx[m] / dt[m]).min()) if m.any() else None

    def _direction(self) -> int:
        ok = self.onset >= 0
        if ok.sum() < 2:
            return 0
        x, t = self.pos_x[ok], self.onset[ok]
        if t.max() == t.min():
            return 0
        # slope of onset time against position
        return 1 if np.polyfit(x, t.astype(float), 1)[0] > 0 else -1

    # -- public API ------------------------------------------------------------
    def continue_passage(self, index: int, part: int) -> None:
        """The stream resumes at ``index`` in the middle of a passage (a recorder restarted
        after a crash; its first part was recovered): open part ``part`` at the first sample
        (if the stream resumes within ``max_fill_s`` of ``index``)."""
        self._continue = (int(index), int(part))

    def set_prior(self, channels, baseline, noise, index: int | None = None) -> None:
        """Start the next stream with this baseline and noise scale (a recorder resuming in
        the middle of a train must not take the train for the baseline); ``index``: the
        stream index they are from (a stream resuming more than ``baseline_tau_s`` later
        outside a passage takes its baseline again)."""
        self._prior = (tuple(channels), list(baseline), list(noise),
                       None if index is None else int(index))

    def detector_state(self) -> dict[str, Any] | None:
        """Baseline and noise scale per channel (JSON-able), None before the first step."""
        if self._stream is None or self.baseline is None:
            return None
        return {"channels": list(self.channels), "baseline": [float(v) for v in self.baseline],
                "noise": [float(v) for v in self.noise], "index": int(self.proc)}

    def feed(self, block: Block) -> list:
        """Add a block; return the events it completes."""
        out: list = []
        key = (tuple(block.channels), float(block.fs), int(block.t0_ns))
        if self._stream is None:
            self._start_stream(block, out)
        elif key != self._stream:
            self._end_stream("stream_change", out)
            self._start_stream(block, out)
        elif block.first_index < self.ring.end:
            raise ConfigError(f"block starts at index {block.first_index}, before the end "
                              f"{self.ring.end} of the previous block")
        elif block.first_index > self.ring.end:
            self._gap(block.first_index, out)
        if block.n == 0:
            return out
        data = np.asarray(block.data, dtype=np.float64)
        self.stats["samples"] += data.shape[1]
        self.ring.append(data)
        while self.ring.end - self.proc >= self.S:
            self._step(self.proc, self.proc + self.S, out)
        self._early_close(out)
        self._emit(out)
        return out

    def finish(self) -> list:
        """End of the stream: close the open passage, flush every sample."""
        out: list = []
        if self._stream is not None:
            self._end_stream("end", out)
            self._stream = None
        return out

    def close_now(self, reason: str = "stop") -> list:
        """Same as :meth:`finish` (the recorder stops on a signal)."""
        out: list = []
        if self._stream is not None:
            self._end_stream(reason, out)
            self._stream = None
        return out

    @property
    def in_passage(self) -> bool:
        return self.state == "active"

    @property
    def trigger_index(self) -> int:
        """Trigger of the open (or not yet fixed) passage; -1 when idle."""
        return self.trigger if self.state == "active" else -1

    def provisional_start(self) -> int:
        """While a passage is open: its start if fixed, else the earliest start its entry speed
        can give (the pre-margin at ``v_min``); the passage will start at or after it."""
        if self.start >= 0:
            return self.start
        return max(self.emitted, self.prev_end, self.trigger - self._pre_samples(self.cfg.v_min_mps))

    def received(self, i0: int) -> tuple[int, np.ndarray]:
        """``(first, samples)``: the samples received but not yet emitted from index ``i0`` on
        (``ring[max(i0, first unemitted), newest]``), for a recorder that streams the open
        passage to disk before its samples are decided (crash safety)."""
        a = min(max(i0, self.ring.first), self.ring.end)
        return a, self.ring.get(a, self.ring.end)

    # -- internals -------------------------------------------------------------
    def _flush_detector(self, out: list) -> None:
        """Process the samples not yet seen by the detector (a partial step)."""
        if self.ring.end > self.proc:
            self._step(self.proc, self.ring.end, out)

    def _end_stream(self, reason: str, out: list) -> None:
        self._flush_detector(out)
        if self.state == "active":
            self._fix_start(out)
            self._close(self.ring.end, reason, out)
        self._emit(out, final=True)

    def _gap(self, new_first: int, out: list) -> None:
        missing = new_first - self.ring.end
        self._flush_detector(out)
        self.stats["gaps"] += 1
        at = self.ring.end
        if self.state == "active" and missing <= self.cfg.max_fill_s * self.fs:
            self._fix_start(out)
            self._emit(out)
            out.append(Gap(at, missing, True))
            self.gaps.append([at, missing])
            self.last_any = new_first  # the unknown counts as activity
        else:
            if self.state == "active":
                self._fix_start(out)
                self._close(at, "gap", out)
            self._emit(out, final=True)
            out.append(Gap(at, missing, False))
            self.stale = self.stale or missing > self.cfg.baseline_tau_s * self.fs
            self.prev_end = new_first
            self.prev_is_passage = False
        self.ring.reset(new_first)
        self.proc = self.emitted = new_first

    def _emit(self, out: list, final: bool = False) -> None:
        """Emit decided samples: idle before the ring's pre-margin, passage data up to ``proc``."""
        if self.state == "active":
            if self.start < 0:
                return
            upto = self.proc if not final else self.ring.end
            if upto > self.emitted:
                d = self.ring.get(self.emitted, upto)
                out.append(Data(self.emitted, d))
                self.stats["passage_samples"] += d.shape[1]
                self.emitted = upto
                self.ring.drop(upto)
            return
        keep = 0 if final else self._pre_samples(self.cfg.v_min_mps)
        upto = max(self.emitted, self.proc - keep) if not final else self.ring.end
        # emit idle in pieces of at least a step, to keep event counts low
        if upto > self.emitted and (final or upto - self.emitted >= self.S):
            out.append(Idle(self.emitted, self.ring.get(self.emitted, upto)))
            self.stats["idle_samples"] += upto - self.emitted
            self.emitted = upto
            self.ring.drop(upto)

    def _fix_start(self, out: list) -> None:
        """Decide the passage start (pre-margin from the entry speed) and open it."""
        if self.state != "active" or self.start >= 0:
            return
        v = self._clip_v(self._pair_speed(self.onset))
        self.v_in = v
        want = self.trigger - self._pre_samples(v)
        start = max(self.emitted, self.prev_end, want)
        # the ring did not hold the whole pre-margin (stream start, after a gap)
        self.pre_short = start > want and not (self.prev_is_passage and start == self.prev_end)
        if start > self.emitted:
            out.append(Idle(self.emitted, self.ring.get(self.emitted, start)))
            self.stats["idle_samples"] += start - self.emitted
            self.emitted = start
            self.ring.drop(start)
        self.start = start
        if self.first_part is None:
            self.pid = self._next_passage
            self._next_passage += 1
        out.append(Open(self.pid, start, self.trigger, self.part, self.first_part))

    def _close(self, end: int, reason: str, out: list) -> None:
        """Close the open passage at ``end`` (samples [start, end) are its)."""
        # everything before ``end`` is the passage's
        if end > self.emitted:
            d = self.ring.get(self.emitted, end)
            out.append(Data(self.emitted, d))
            self.stats["passage_samples"] += d.shape[1]
            self.emitted = end
            self.ring.drop(end)
        v_out = self._pair_speed(self.last_on)
        # cut before its quiet end (gap, stream end, stop): does it still hold the end of its
        # standard record, i.e. at least the pre-margin's distance after the last activity?
        v_end = self._clip_v(min(x for x in (self._pair_speed(self.onset), v_out, self.cfg.v_max_mps)
                                 if x is not None))
        held = end - max(self.last_any, self.trigger + self.W) >= self._pre_samples(v_end)
        info = {"trigger_index": int(self.trigger), "start_index": int(self.start),
                "end_index": int(end), "last_activity_index": int(self.last_any),
                "speed_in_mps": None if self.v_in is None else round(float(self.v_in), 3),
                "speed_out_mps": None if v_out is None else round(float(v_out), 3),
                "direction": self._direction(),
                "positions_triggered": int((self.onset >= 0).sum()),
                "gaps": [list(g) for g in self.gaps], "part": self.part,
                "pre_margin_short": bool(self.pre_short) and self.part == 1,
                "post_margin_held": bool(held) or reason in ("quiet", "max_duration"),
                "first_part": self.first_part if self.first_part is not None else self.pid}
        out.append(Close(self.pid, end, reason, info))
        if self.noise0 is not None and self.rough is not None:
            # the noise scale went up under the train: the roughness reference goes with it
            k = np.where(self.noise0 > 0, self.noise / np.where(self.noise0 > 0, self.noise0, 1.0), 1.0)
            self.rough = self.rough * k
        self.stats["passages"] += 1
        self.prev_end = end
        self.prev_is_passage = True
        self.state = "idle"
        self._reset_passage()

    def _reject(self) -> None:
        """Forget an unfixed trigger that did not look like a train (samples stay idle)."""
        self.stats["rejected"] += 1
        self.state = "idle"
        self._reset_passage()

    def _step(self, i0: int, i1: int, out: list) -> None:
        """Run the detector over samples [i0, i1) (whole windows; a tail < window is quiet)."""
        cfg = self.cfg
        W = self.W
        if i0 >= self.ring.first:
            X = self.ring.get(i0, i1)
        else:  # after an early close (``_early_close``)
            a, before = self._before
            assert a == i0 and a + before.shape[1] == self.ring.first, (a, i0, self.ring.first)
            X = np.concatenate([before, self.ring.get(self.ring.first, i1)], axis=1)
        self._before = None
        nW = (i1 - i0) // W
        self.proc = i1
        if nW == 0:
            self._advance_active_tail(i0, i1, out)
            return
        M = X[:, :nW * W].reshape(X.shape[0], nW, W).mean(axis=2)
        if self.baseline is None:
            self.baseline = np.median(M, axis=1)
            mad = np.median(np.abs(M - self.baseline[:, None]), axis=1) * 1.4826
            self.noise = np.maximum(mad, self.floor)
        elif self.stale:
            # after a long gap the baseline has drifted away: take it again from the first
            # step (its median: robust to a train in less than half of it; a --skip-idle
            # replay's passages start with >= 15 m / v + 0.25 s of quiet), keep the noise scale
            self.baseline = np.median(M, axis=1)
        self.stale = False
        z = np.abs(M - self.baseline[:, None]) / self.noise[:, None]
        if self.state == "active":
            self._stale(M, z)
        P = len(self.pos_x)
        if P == 1:
            zp = z.max(axis=0)[None, :]
        else:
            zp = np.stack([z[r].max(axis=0) for r in self.pos_rows])
        on = zp > cfg.on_sigma  # P x nW
        on_any = on.any(axis=0)
        wstart = i0 + np.arange(nW) * W
        k = 0
        while k < nW:
            if self.state == "idle":
                hits = np.flatnonzero(on_any[k:])
                if hits.size == 0:
                    break
                k += int(hits[0])
                if wstart[k] < self.prev_end:  # window straddles the last passage's end
                    k += 1
                    continue
                self.state = "active"
                self.trigger = int(wstart[k])
                self.start = -1
                self.base0 = self.baseline.copy()
            # active from window k
            k = self._active(k, nW, wstart, on, on_any, out)
        H = self._roughness(X, nW)
        if self.state == "active":
            self._standing_watch(M, z)
            self._rebase(M, z)
            self._track_noise(H)
        else:
            self._update_baseline(M, z, H)
        if self.state == "active":
            self._advance_active_tail(i0 + nW * W, i1, out)

    def _advance_active_tail(self, t0: int, t1: int, out: list) -> None:
        """Check the open passage's clocks at ``t1`` (deadline to fix, close, max duration)."""
        if self.state != "active":
            return
        self._check_fix(t1, out)
        self._check_close(t1, out)

    def _check_fix(self, now: int, out: list) -> None:
        if self.state != "active" or self.start >= 0:
            return
        cfg = self.cfg
        deadline = self.trigger + int((self.span / cfg.v_min_mps + 1.0) * self.fs)
        if (self.onset >= 0).all() or now >= deadline:
            if (self.onset >= 0).sum() < min(cfg.min_positions, len(self.pos_x)) and now < deadline:
                return
            self._fix_start(out)

    def _check_close(self, now: int, out: list) -> bool:
        """Close (or reject) if quiet long enough at index ``now``; cut at max duration."""
        if self.state != "active":
            return False
        cfg = self.cfg
        end = self._quiet_end()
        if now >= end and self.stop_pred and self.load is not None and self.start >= 0:
            end = now + 1  # a train standing on the site (its static load is there): held open
        if now >= end:
            end = max(end, self.emitted)  # held open past its quiet end (a standing train left)
            self._resume = end
            if self.start < 0:
                if (self.onset >= 0).sum() < min(cfg.min_positions, len(self.pos_x)):
                    self._reject()
                    return True
                self._fix_start(out)
            self._close(end, "quiet", out)
            return True
        if self.start >= 0 and now - self.start >= cfg.max_duration_s * self.fs:
            cut = self.start + int(cfg.max_duration_s * self.fs)
            first = self.first_part if self.first_part is not None else self.pid
            part, pid = self.part, self.pid
            keep = (self.onset, self.last_on, self.last_any, self.trigger, self.v_in,
                    self.peak, self.still, self.v_hint, self.stop_pred, self.stop_at,
                    self.stop_seen, self.load, self.base0)
            self._close(cut, "max_duration", out)
            # the train goes on: a new part starts at the cut, same detector state
            self.state = "active"
            (self.onset, self.last_on, self.last_any, self.trigger, self.v_in,
             self.peak, self.still, self.v_hint, self.stop_pred, self.stop_at,
             self.stop_seen, self.load, self.base0) = keep
            self.first_part, self.part, self.pid = first, part + 1, pid
            self.start = cut
            out.append(Open(self.pid, cut, self.trigger, self.part, first))
            return False
        return False

    def _quiet_end(self) -> int:
        """Index at which the open passage ends if no window above ``on_sigma`` comes first:
        the post-margin at ``min(v_in, v_out)`` after the last activity."""
        known = [x for x in (self._pair_speed(self.onset), self._pair_speed(self.last_on))
                 if x is not None]
        if not known and self.v_hint is not None:
            known = [self.v_hint]
        v = self._clip_v(min(known + [self.cfg.v_max_mps]))
        return max(self.last_any, self.trigger + self.W) + self._post_samples(v)

    def _early_close(self, out: list) -> None:
        """Close the open passage before the step that holds its quiet end is complete, as soon
        as the samples up to that end are here: the next step would close it at the same index
        (its windows' z come from the baseline and noise scale as they are now, the standing
        hold's state only changes at a step's end), so the events are those of the step-wise
        close, only up to ``step_s`` earlier (the recorder's latency)."""
        if self.state != "active" or self.start < 0 or (self.stop_pred and self.load is not None):
            return
        end = self._quiet_end()
        W = self.W
        n = -(-(end - self.proc) // W)  # windows starting before the end
        if end <= self.proc or self.proc + n * W > self.ring.end:
            return
        X = self.ring.get(self.proc, self.proc + n * W)
        M = X.reshape(X.shape[0], n, W).mean(axis=2)
        z = np.abs(M - self.baseline[:, None]) / self.noise[:, None]
        if (z > self.cfg.on_sigma).any():
            return  # activity before the end: the step decides
        self._resume = end = max(end, self.emitted)
        # the closed passage's samples leave the ring; the next step still needs those of its
        # windows before the end (the idle baseline update goes over the whole step)
        self._before = (self.proc, self.ring.get(self.proc, end))
        self._close(end, "quiet", out)

    def _active(self, k: int, nW: int, wstart: np.ndarray, on: np.ndarray, on_any: np.ndarray,
                out: list) -> int:
        """Advance the open passage over windows k..nW-1; return where idle processing resumes."""
        W = self.W
        # windows that matter: activity above on_sigma (it renews the passage's end; see
        # "Passage end" in the module docstring)
        hot = np.flatnonzero(on_any[k:]) + k
        # candidate ends lie in quiet runs; walk the hot windows in runs separated by quiet
        # stretches longer than the shortest possible post-margin
        min_post = self._post_samples(self.cfg.v_max_mps)
        if hot.size:
            # split points: a gap before hot[j] of at least min_post samples
            prev_end = np.concatenate(([max(self.last_any, -1)], wstart[hot[:-1]] + W))
            gap_ok = wstart[hot] - prev_end >= min_post
            cuts = list(np.flatnonzero(gap_ok)) + [hot.size]
        else:
            cuts = [0]
        j0 = 0
        for c in cuts:
            # absorb a run of activity, then check the quiet stretch after it
            seg = hot[j0:c]
            if seg.size:
                self._absorb(seg, wstart, on)
            j0 = c
            now = int(wstart[hot[c]]) if c < hot.size else int(wstart[-1] + W)
            self._check_fix(now, out)
            if self._check_close(now, out):
                # resume idle detection at the first window at/after the end
                kk = int(np.searchsorted(wstart, self._resume))
                return max(kk, k)
        return nW

    def _absorb(self, seg: np.ndarray, wstart: np.ndarray, on: np.ndarray) -> None:
        """Update onsets and last activity with the hot windows ``seg`` (indices into the step)."""
        W = self.W
        lo, hi = int(seg[0]), int(seg[-1]) + 1
        onw = on[:, lo:hi]
        has_on = onw.any(axis=1)
        first_on = lo + onw.argmax(axis=1)
        new = has_on & (self.onset < 0)
        self.onset[new] = wstart[first_on[new]]
        last_on = hi - 1 - onw[:, ::-1].argmax(axis=1)
        self.last_on[has_on] = wstart[last_on[has_on]] + W
        self.last_any = max(self.last_any, int(wstart[seg[-1]] + W))
    def _stopping(self) -> bool:
        """With the site quiet: did the train slow down from its entry speed (first axle: the
        onset times) to its exit speed (last axle group: the ends of activity above
        ``on_sigma``) so that, decelerating on like this, it stops before covering
        ``max_axle_gap_m``? Then its next bogie may stand off the site (unseen) instead of
        arriving within the post-margin. Only speeds every pair of positions agrees on, a drop
        beyond their window quantisation and a deceleration a train can have count."""
        if self.cfg.stand_sigma <= 0:
            return False
        v0, v1 = self._consistent_speed(self.onset), self._consistent_speed(self.last_on)
        if v0 is None or v1 is None:
            return False
        res = (v0 * v0 + v1 * v1) * (self.W / self.fs) / max(self.span, 1e-9)
        if not v0 - v1 > STOP_DROP * v0 + res:
            return False
        t0 = float(self.onset.mean())
        t1 = float(self.last_on.mean())
        if t1 <= t0:
            return False
        a = (v0 - v1) / ((t1 - t0) / self.fs)
        return a <= STOP_DECEL_MAX and v1 * v1 / (2.0 * a) < self.cfg.max_axle_gap_m

    def _consistent_speed(self, t: np.ndarray) -> float | None:
        """The pair speed of times ``t`` at every position, if all pairs agree within 1.5x and
        the order is one direction of travel; else None."""
        if (t < 0).any() or len(t) < 2:
            return None
        x, tt = self.pos_x, t.astype(float)
        dx = x[:, None] - x[None, :]
        dt = tt[:, None] - tt[None, :]
        m = np.triu(np.ones(dx.shape, bool), 1)
        if not ((dt[m] > 0).all() or (dt[m] < 0).all()):
            return None
        v = np.abs(dx[m]) / (np.abs(dt[m]) / self.fs + self.W / self.fs)
        return float(v.min()) if v.max() <= 1.5 * v.min() else None

    def _standing_watch(self, M: np.ndarray, z: np.ndarray) -> None:
        """During a passage, per step: latch ``stop_pred`` when, with the site quiet, the train
        is found to stop within the axle gap (``_stopping``); then look for its static load: a
        channel at least ``stand_sigma`` off its baseline (which is not re-learnt meanwhile,
        ``_rebase``) and steady over three steps. While such a load stays within half of its
        value the passage is held open (``_check_close``; ``max_duration_s`` still cuts it into
        linked parts). The latch is released when the train moves again (a channel's window
        means in a step spread over ``stationary_sigma``, as in ``_rebase``) or when no load
        has shown for ``stationary_s`` (also counted again after a load went: the train backed
        off, or it was drift)."""
        cfg = self.cfg
        if cfg.stand_sigma <= 0:
            return
        if not self.stop_pred:
            last_on = int(self.last_on.max())
            if self.proc - last_on >= self.W and last_on > self.stop_seen and self._stopping():
                self.stop_pred, self.stop_at, self.load = True, self.proc, None
                self.stop_seen, self.prev_static = last_on, None
                self.stats["stops_predicted"] = self.stats.get("stops_predicted", 0) + 1
            return
        if ((M.max(axis=1) - M.min(axis=1)) >= cfg.stationary_sigma * self.noise).any():
            # a channel not still in this step (the test of ``_rebase``): an axle rolls
            self.stop_pred, self.load = False, None  # moving again
            return
        static = np.median(M, axis=1) - self.baseline
        prev = self.prev_static
        self.prev_static = (static, None if prev is None else prev[0])
        if self.load is None:
            # a load that stays: at least stand_sigma off the baseline and steady over the last
            # three steps (an axle still rolling off the sensors changes; drift is far slower)
            big = np.abs(static) >= cfg.stand_sigma * self.noise
            steady = np.zeros_like(big)
            if prev is not None and prev[1] is not None:
                p1, p2 = prev
                tol = STEADY_SIGMA * self.noise
                steady = (np.abs(static - p1) <= tol) & (np.abs(p1 - p2) <= tol)
            if (big & steady).any():
                self.load = np.where(big & steady, static, 0.0)
                self.stats["standing_loads"] = self.stats.get("standing_loads", 0) + 1
            elif self.proc - self.stop_at >= cfg.stationary_s * self.fs:
                self.stop_pred = False  # nothing standing to be seen
            return
        same = (self.load != 0) & (np.abs(static - self.load) <= 0.5 * np.abs(self.load))
        if not same.any():
            # the load has gone (the train backed off, or it was drift): look for one again
            self.load, self.stop_at = None, self.proc

    def _stale(self, M: np.ndarray, z: np.ndarray) -> None:
        """During a passage, per step (before its windows are walked): a channel above
        ``on_sigma`` that is still over the whole step (its window means spread less than
        ``stationary_sigma``, the test of ``_rebase``) at a level less than ``rebase_sigma``
        off the baseline it had when the passage opened (the pre-train level plus drift: no
        load on it) reads against a stale baseline: the train it was re-baselined under has
        left, or the site drifted while the baseline was not learnt. Its baseline is
        re-learnt at once (the step's median) and its windows of this step are taken against
        it, so they neither renew the passage's end nor give its exit speed. Not while the
        standing hold is latched (its load is measured against the frozen baseline), and a
        load that is not small (a wheel standing on a sensor) is never taken."""
        cfg = self.cfg
        if self.stop_pred or M.shape[1] * self.W * 2 < self.S:
            return
        if self.base0 is None:  # opened at the stream start (a restart inside a passage)
            self.base0 = self.baseline.copy()
        hot = z.max(axis=1) > cfg.on_sigma
        if not hot.any():
            return
        still = (M.max(axis=1) - M.min(axis=1)) < cfg.stationary_sigma * self.noise
        med = np.median(M, axis=1)
        near = np.abs(med - self.base0) < cfg.rebase_sigma * self.noise
        stale = hot & still & near
        if stale.any():
            self.baseline[stale] = med[stale]
            z[stale] = np.abs(M[stale] - med[stale, None]) / self.noise[stale, None]
            self.stats["stale_rebased"] = self.stats.get("stale_rebased", 0) + int(stale.sum())

    def _rebase(self, M: np.ndarray, z: np.ndarray) -> None:
        """During a passage: re-baseline a channel that has been still for ``stationary_s`` at
        a small offset (< ``rebase_fraction`` of its peak in this passage, or < ``rebase_sigma``):
        drift under a long passage, not a wheel standing on the sensor."""
        cfg = self.cfg
        self.peak = np.maximum(self.peak, z.max(axis=1))
        still = (M.max(axis=1) - M.min(axis=1)) < cfg.stationary_sigma * self.noise
        self.still = np.where(still, self.still + M.shape[1] * self.W, 0)
        med = np.median(M, axis=1)
        dev = np.abs(med - self.baseline) / self.noise
        if self.stop_pred:
            return  # a train may stand on the site: its static load is not drift
        re = ((self.still >= cfg.stationary_s * self.fs) & (dev >= 1.0)
              & (dev < np.maximum(cfg.rebase_fraction * self.peak, cfg.rebase_sigma)))
        if re.any():
            self.baseline[re] = med[re]
            self.still[re] = 0

    def _roughness(self, X: np.ndarray, nW: int) -> np.ndarray:
        """Per window and channel: mean |second difference| of the samples. A train's load is
        smooth at the sample scale (an axle takes >= 10 ms to cross a sensor's influence),
        so this measures the noise level even under a train."""
        W = self.W
        n = nW * W
        if W < 3 or n < 3:
            return np.zeros((X.shape[0], nW))
        x = X[:, :n]
        d = np.empty_like(x)
        d[:, 1:-1] = np.abs(x[:, 2:] - 2.0 * x[:, 1:-1] + x[:, :-2])
        d[:, 0] = d[:, 1]
        d[:, -1] = d[:, -2]
        return d.reshape(X.shape[0], nW, W).mean(axis=2)

    def _track_noise(self, H: np.ndarray) -> None:
        """During a passage: scale each channel's noise by how much its roughness rose since
        the passage opened (up only, at most ``noise_rise_max``), so that a noise level rising
        under a long or standing train does not hold the passage open."""
        if self.rough is None or self.cfg.noise_rise_max <= 1.0:
            return
        if self.noise0 is None:
            self.noise0 = self.noise.copy()
        if self.proc - self.trigger < self.cfg.stationary_s * self.fs:
            return  # short passages: nothing to follow (the roughness under a train reads ~10 % high)
        ok = self.rough > 0
        r = np.ones_like(self.noise)
        r[ok] = np.median(H[ok], axis=1) / self.rough[ok]
        r = np.where(r >= self.cfg.noise_rise_min, r, 1.0)
        self.noise = self.noise0 * np.clip(r, 1.0, self.cfg.noise_rise_max)

    def _update_baseline(self, M: np.ndarray, z: np.ndarray, H: np.ndarray | None = None) -> None:
        """Idle: move each channel's baseline towards the median of its quiet windows, and its
        noise scale towards their median absolute deviation (vectorised masked medians)."""
        cfg = self.cfg
        nW = M.shape[1]
        quiet = z < cfg.off_sigma
        nq = quiet.sum(axis=1)
        ok = nq > 0
        if not ok.any():
            return
        dt = self.W / self.fs
        rows = np.arange(M.shape[0])
        lo, hi = np.maximum(nq - 1, 0) // 2, nq // 2
        Ms = np.sort(np.where(quiet, M, np.inf), axis=1)
        med = 0.5 * (Ms[rows, lo] + Ms[rows, hi])
        a = np.minimum(1.0, nq * dt / cfg.baseline_tau_s)
        self.baseline = np.where(ok, self.baseline + a * (med - self.baseline), self.baseline)
        good = (nq >= nW // 2) & (nq >= 8)
        if good.any():
            D = np.sort(np.where(quiet, np.abs(M - med[:, None]), np.inf), axis=1)
            mad = 0.5 * (D[rows, lo] + D[rows, hi]) * 1.4826
            b = np.minimum(1.0, nq * dt / cfg.noise_tau_s)
            self.noise = np.where(good, np.maximum(self.floor, self.noise + b * (mad - self.noise)),
                                  self.noise)
            if H is not None:
                Hs = np.sort(np.where(quiet, H, np.inf), axis=1)
                hmed = 0.5 * (Hs[rows, lo] + Hs[rows, hi])
                if self.rough is None:
                    self.rough = np.where(good, hmed, 0.0)
                else:
                    self.rough = np.where(good, np.where(self.rough > 0, self.rough
                                                         + b * (hmed - self.rough), hmed),
                                          self.rough)
